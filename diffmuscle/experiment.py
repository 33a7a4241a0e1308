"""Experiments and trials as data (docs/model.md, "Files"), and their simulation.

A `Trial` holds one recording as NumPy arrays, its protocol, and its load
and plant as the core's objects (`diffmuscle.load`, `diffmuscle.plant`),
converted from and to the file's JSON objects by `load_from_spec` /
`load_to_spec` and `plant_from_spec` / `plant_to_spec`; an `Experiment` is
a stimulus period and a list of trials. Reading and writing them is
`diffmuscle.io`; this module has no I/O.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .load import AnyLoad, DiscreteLoad, NaturalLoad, SecondOrderLoad
from .params import MuscleParams
from .plant import AbstractPlant, ContinuousPlant, DiscretePlant
from .simulate import simulate_imposed, simulate_load

__all__ = [
    "PROTOCOLS",
    "Trial",
    "Experiment",
    "load_from_spec",
    "load_to_spec",
    "plant_from_spec",
    "plant_to_spec",
    "trial_plant",
    "simulate_trial",
    "simulate_experiment",
    "non_finite_samples",
    "padded_length",
    "pad_last",
]

PROTOCOLS = ("isometric", "imposed", "load")


def load_from_spec(spec: dict[str, Any]) -> AnyLoad:
    """The load of a (validated) experiment.json load object (docs/model.md,
    "Files"): a [`NaturalLoad`][] for (C, zeta, f_n, phi_nom), a
    [`SecondOrderLoad`][] for (I, B, C, phi_nom), a [`DiscreteLoad`][] for
    (l1, l2, l3, phi_nom). The inverse of [`load_to_spec`][]."""
    transform = spec.get("transform", "impulse")
    if "l1" in spec:
        return DiscreteLoad(spec["l1"], spec["l2"], spec["l3"], spec["phi_nom_deg"])
    if "zeta" in spec:
        return NaturalLoad(spec["C_deg_per_Nm"], spec["zeta"], spec["f_n_hz"], spec["phi_nom_deg"], transform)
    return SecondOrderLoad(spec["I_Nm_s2_per_deg"], spec["B_Nm_s_per_deg"], spec["C_deg_per_Nm"], spec["phi_nom_deg"], transform)


# The fields each load is written with, in the order docs/model.md gives them.
_LOAD_FIELDS = {
    NaturalLoad: ("C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg"),
    SecondOrderLoad: ("I_Nm_s2_per_deg", "B_Nm_s_per_deg", "C_deg_per_Nm", "phi_nom_deg"),
    DiscreteLoad: ("l1", "l2", "l3", "phi_nom_deg"),
}


def load_to_spec(load: AnyLoad) -> dict[str, Any]:
    """The experiment.json object of a load (one load, scalar fields): its
    own form's fields as floats, and ``"transform"`` where it is not the
    default ``"impulse"``. The inverse of [`load_from_spec`][]."""
    fields = _LOAD_FIELDS.get(type(load))
    if fields is None:
        raise TypeError(f"expected a NaturalLoad, SecondOrderLoad or DiscreteLoad, got {type(load).__name__}")
    spec = {k: float(getattr(load, k)) for k in fields}
    if not isinstance(load, DiscreteLoad) and load.transform != "impulse":
        spec["transform"] = load.transform
    return spec


def plant_from_spec(spec: dict[str, Any] | None) -> AbstractPlant | None:
    """The plant of a (validated) trial ``plant`` object; None stays None
    (no plant given: the trial runs on the discrete model). The inverse of
    [`plant_to_spec`][]."""
    if spec is None:
        return None
    if spec["kind"] == "discrete":
        return DiscretePlant()
    return ContinuousPlant(int(spec.get("n_sub", ContinuousPlant.n_sub)))


def plant_to_spec(plant: AbstractPlant) -> dict[str, Any]:
    """The experiment.json object of a plant: ``{"kind": "discrete"}`` or
    ``{"kind": "continuous", "n_sub": n}``."""
    if isinstance(plant, ContinuousPlant):
        return {"kind": plant.kind, "n_sub": plant.n_sub}
    if isinstance(plant, DiscretePlant):
        return {"kind": plant.kind}
    raise TypeError(f"expected a DiscretePlant or ContinuousPlant, got {type(plant).__name__}")


def trial_plant(trial: Trial) -> AbstractPlant:
    """The plant a trial runs on: its own, else the discrete model."""
    return DiscretePlant() if trial.plant is None else trial.plant


@dataclasses.dataclass(frozen=True)
class Trial:
    """One recorded or simulated trial.

    **Fields:**
    - `name`, `protocol` (``"isometric"``, ``"imposed"`` or ``"load"``), `file`
      (the CSV's name in its experiment folder).
    - `t_s`, `angle_deg`, `torque_Nm`: arrays of shape `(N,)`.
    - `pulse_width_us` or `u`: the stimulation, shape `(N,)`; exactly one is set.
    - `load`: the load (load trials: a [`NaturalLoad`][],
      [`SecondOrderLoad`][] or [`DiscreteLoad`][]), else None.
    - `plant`: the plant it was recorded or simulated on (a
      [`DiscretePlant`][] or [`ContinuousPlant`][]), or None: none given, the
      discrete model ([`trial_plant`][]).
    """

    name: str
    protocol: str
    file: str
    t_s: np.ndarray
    angle_deg: np.ndarray
    torque_Nm: np.ndarray
    pulse_width_us: np.ndarray | None = None
    u: np.ndarray | None = None
    load: AnyLoad | None = None
    plant: AbstractPlant | None = None

    def __post_init__(self):
        if (self.pulse_width_us is None) == (self.u is None):
            raise ValueError(f"trial {self.name!r}: give exactly one of pulse_width_us and u")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"trial {self.name!r}: protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.protocol == "load" and self.load is None:
            raise ValueError(f"trial {self.name!r}: a load trial needs a load")
        if self.load is not None and not isinstance(self.load, AnyLoad):
            raise TypeError(f"trial {self.name!r}: load must be a load object (load_from_spec reads a JSON one)")
        if self.plant is not None and not isinstance(self.plant, AbstractPlant):
            raise TypeError(f"trial {self.name!r}: plant must be a plant object (plant_from_spec reads a JSON one)")

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    def recruitment(self, params: MuscleParams) -> jnp.ndarray:
        """u_k of this trial: the `u` column as given, else R_c(pulse width)."""
        if self.u is not None:
            return jnp.asarray(self.u)
        return _recruit(params.recruitment, jnp.asarray(self.pulse_width_us))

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


def padded_length(n: int, bucket: int = PAD_IMPOSED) -> int:
    """`n` samples rounded up to a multiple of `bucket` (0 stays 0): the
    length a causal scan is run at so that trials of different lengths share
    one compiled program."""
    return -(-n // bucket) * bucket if n else 0


def _pad_last(x, n: int) -> np.ndarray:
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)]) if n > x.shape[0] else x


def pad_last(x, n: int | None = None) -> np.ndarray:
    """`x` (shape `(N, ...)`) with its last sample repeated up to `n`
    samples (default `padded_length(N)`)."""
    x = np.asarray(x)
    return _pad_last(x, padded_length(x.shape[0]) if n is None else n)


def _padded_trial(trial: Trial, m: int) -> Trial:
    """The trial with every column run on to `m` samples by its last value
    (`padded_length`: one program for trials of different lengths)."""
    return trial.replace(
        t_s=_pad_last(trial.t_s, m),
        angle_deg=_pad_last(trial.angle_deg, m),
        torque_Nm=_pad_last(trial.torque_Nm, m),
        pulse_width_us=None if trial.pulse_width_us is None else _pad_last(trial.pulse_width_us, m),
        u=None if trial.u is None else _pad_last(trial.u, m),
    )


def _simulate_imposed_trial(params: MuscleParams, trial: Trial) -> Trial:
    n = trial.n_samples
    padded = _padded_trial(trial, padded_length(n))
    out = simulate_imposed(params, jnp.asarray(padded.angle_deg), padded.recruitment(params))
    return trial.replace(torque_Nm=np.asarray(out.torque_Nm, dtype=float)[:n])


def simulate_trial(params: MuscleParams, trial: Trial, plant: AbstractPlant | None = None) -> Trial:
    """Simulate a trial with its own inputs; returns it with the simulated
    torque and (load trials) angle. `plant` overrides the trial's own plant.

    A warning of the simulation (a `StabilityWarning`) is issued again with
    the trial's name in front, so that a user of many trials knows which."""
    if trial.protocol != "load":
        return _simulate_imposed_trial(params, trial)
    chosen = plant if plant is not None else trial_plant(trial)
    # on the continuous plant (the costly one to trace), run at the bucket's length like the imposed
    # trials, so that load trials of different lengths share one program: the scan is causal, the
    # samples kept do not see the padding, and its warning depends on the parameters alone (the
    # discrete plant's looks at the whole trajectory, so it runs at the trial's own length)
    n = trial.n_samples
    m = padded_length(n) if isinstance(chosen, ContinuousPlant) else n
    u = _padded_trial(trial, m).recruitment(params)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = simulate_load(params, trial.load, u, chosen)
    for w in caught:
        warnings.warn(f"trial {trial.name!r}: {w.message}", w.category, stacklevel=2)
    angle = np.asarray(out.angle_deg, dtype=float)[:n]
    return trial.replace(angle_deg=angle, torque_Nm=np.asarray(out.torque_Nm, dtype=float)[:n])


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
