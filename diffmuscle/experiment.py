"""Experiments and trials as data (docs/model.md, "Files"), and their simulation.

A `Trial` holds one recording as NumPy arrays plus its JSON description
(protocol, load, plant); an `Experiment` is a stimulus period and a list of
trials. Reading and writing them is `diffmuscle.io`; this module has no I/O.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .load import AnyLoad, DiscreteLoad, SecondOrderLoad
from .params import MuscleParams
from .plant import AbstractPlant, ContinuousPlant, DiscretePlant
from .simulate import simulate_imposed, simulate_load

__all__ = [
    "PROTOCOLS",
    "Trial",
    "Experiment",
    "load_from_spec",
    "plant_from_spec",
    "simulate_trial",
    "simulate_experiment",
    "non_finite_samples",
]

PROTOCOLS = ("isometric", "imposed", "load")


def load_from_spec(spec: dict[str, Any]) -> AnyLoad:
    """Build a load Module from a (validated) experiment.json load object."""
    transform = spec.get("transform", "impulse")
    if "l1" in spec:
        return DiscreteLoad(spec["l1"], spec["l2"], spec["l3"], spec["phi_nom_deg"])
    if "zeta" in spec:
        return SecondOrderLoad.from_natural(spec["C_deg_per_Nm"], spec["zeta"], spec["f_n_hz"], spec["phi_nom_deg"], transform)
    return SecondOrderLoad(spec["I_Nm_s2_per_deg"], spec["B_Nm_s_per_deg"], spec["C_deg_per_Nm"], spec["phi_nom_deg"], transform)


def plant_from_spec(spec: dict[str, Any] | None) -> AbstractPlant:
    """Build a plant from a trial's ``plant`` object (None: the discrete model)."""
    if spec is None or spec.get("kind", "discrete") == "discrete":
        return DiscretePlant()
    return ContinuousPlant(int(spec.get("n_sub", 10)))


@dataclasses.dataclass(frozen=True)
class Trial:
    """One recorded or simulated trial.

    **Fields:**
    - `name`, `protocol` (``"isometric"``, ``"imposed"`` or ``"load"``), `file`
      (the CSV's name in its experiment folder).
    - `t_s`, `angle_deg`, `torque_Nm`: arrays of shape `(N,)`.
    - `pulse_width_us` or `u`: the stimulation, shape `(N,)`; exactly one is set.
    - `load`: the experiment.json load object (load trials), else None.
    - `plant`: the experiment.json plant object, or None (the discrete model).
    """

    name: str
    protocol: str
    file: str
    t_s: np.ndarray
    angle_deg: np.ndarray
    torque_Nm: np.ndarray
    pulse_width_us: np.ndarray | None = None
    u: np.ndarray | None = None
    load: dict[str, Any] | None = None
    plant: dict[str, Any] | None = None

    def __post_init__(self):
        if (self.pulse_width_us is None) == (self.u is None):
            raise ValueError(f"trial {self.name!r}: give exactly one of pulse_width_us and u")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"trial {self.name!r}: protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.protocol == "load" and self.load is None:
            raise ValueError(f"trial {self.name!r}: a load trial needs a load")

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    def recruitment(self, params: MuscleParams) -> jnp.ndarray:
        """u_k of this trial: the `u` column as given, else R_c(pulse width)."""
        if self.u is not None:
            return jnp.asarray(self.u)
        return _recruit(params.recruitment, jnp.asarray(self.pulse_width_us))

    def load_model(self) -> AnyLoad:
        if self.load is None:
            raise ValueError(f"trial {self.name!r} ({self.protocol}) has no load")
        return load_from_spec(self.load)

    def replace(self, **changes) -> Trial:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A stimulus period (s) and its trials, in file order.

    `angle_noise_deg`: the sd (deg) of the noise of the measured (load-trial)
    angles where the recording says it (an import from a high-rate rig,
    `diffmuscle.recording`), else None; the gradient fit's error bars use it.
    """

    T_sp_s: float
    trials: tuple[Trial, ...]
    angle_noise_deg: float | None = None

    def trial(self, name: str) -> Trial:
        for t in self.trials:
            if t.name == name:
                return t
        raise KeyError(f"no trial named {name!r}; trials: {[t.name for t in self.trials]}")

    def by_protocol(self, protocol: str) -> list[Trial]:
        return [t for t in self.trials if t.protocol == protocol]


@jax.jit
def _recruit(recruitment, pulse_width_us):
    """R_c(pulse width), one compiled program per trial length: called
    eagerly, its dozen small operations are each compiled (and, from the
    command line, looked up in the compilation cache) on their own."""
    return recruitment(pulse_width_us)


# Imposed trials are simulated padded (their last sample repeated) to a
# multiple of this many samples and cut back: the scan is causal, so the
# first N samples are the same numbers, and trials of different lengths share
# one compiled program (the paper's protocol: 7 lengths, 1 program).
PAD_IMPOSED = 128


def _pad_last(x, n: int) -> np.ndarray:
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)]) if n > x.shape[0] else x


def _simulate_imposed_trial(params: MuscleParams, trial: Trial) -> Trial:
    n = trial.n_samples
    m = -(-n // PAD_IMPOSED) * PAD_IMPOSED if n else 0
    padded = trial.replace(
        t_s=_pad_last(trial.t_s, m),
        angle_deg=_pad_last(trial.angle_deg, m),
        torque_Nm=_pad_last(trial.torque_Nm, m),
        pulse_width_us=None if trial.pulse_width_us is None else _pad_last(trial.pulse_width_us, m),
        u=None if trial.u is None else _pad_last(trial.u, m),
    )
    out = simulate_imposed(params, jnp.asarray(padded.angle_deg), padded.recruitment(params))
    return trial.replace(torque_Nm=np.asarray(out.torque_Nm, dtype=float)[:n])


def simulate_trial(params: MuscleParams, trial: Trial, plant: AbstractPlant | None = None) -> Trial:
    """Simulate a trial with its own inputs; returns it with the simulated
    torque and (load trials) angle. `plant` overrides the trial's own plant.

    A warning of the simulation (a `StabilityWarning`) is issued again with
    the trial's name in front, so that a user of many trials knows which."""
    if trial.protocol != "load":
        return _simulate_imposed_trial(params, trial)
    u = trial.recruitment(params)
    chosen = plant if plant is not None else plant_from_spec(trial.plant)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = simulate_load(params, trial.load_model(), u, chosen)
    for w in caught:
        warnings.warn(f"trial {trial.name!r}: {w.message}", w.category, stacklevel=2)
    angle = np.asarray(out.angle_deg, dtype=float)
    return trial.replace(angle_deg=angle, torque_Nm=np.asarray(out.torque_Nm, dtype=float))


def simulate_experiment(params: MuscleParams, experiment: Experiment, plant: AbstractPlant | None = None) -> Experiment:
    """Simulate every trial (trials have different lengths and protocols, so
    this loops over trials; each trial is one jitted scan)."""
    if not np.isclose(float(params.T_sp_s), experiment.T_sp_s, rtol=0, atol=1e-12):
        raise ValueError(f"T_sp_s disagrees: parameters {float(params.T_sp_s)} s, experiment {experiment.T_sp_s} s")
    return Experiment(experiment.T_sp_s, tuple(simulate_trial(params, t, plant) for t in experiment.trials))


def non_finite_samples(experiment: Experiment) -> list[tuple[str, str, int]]:
    """Where an experiment holds NaN or infinite numbers: one
    ``(trial name, column, first sample index)`` per trial that does (its
    first such column), in trial order; empty if every number is finite.
    A simulation that diverged shows here before anything is written."""
    found = []
    for t in experiment.trials:
        for column in ("angle_deg", "torque_Nm", "pulse_width_us", "u"):
            x = getattr(t, column)
            if x is None:
                continue
            bad = np.flatnonzero(~np.isfinite(np.asarray(x, dtype=float)))
            if bad.size:
                found.append((t.name, column, int(bad[0])))
                break
    return found
