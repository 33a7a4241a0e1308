"""The paper re-run in silico (`diffmuscle reproduce`): identification,
the four controllers of Table II and their closed-loop trials.

Pipeline, as pure functions returning data (files and figures are the
command's, `diffmuscle/commands/reproduce.py`):

1. the truth: `io.shipped_params(config.truth)` (cat_soleus_default: the
   paper's experiment III means, dynamic velocity factor);
2. the identification experiment (`protocols.identification_experiment`)
   with measurement noise (angle sd 0.02 deg on load trials, torque sd 1 %
   of the maximal isometric torque);
3. identification: the classical procedure (`identify.classical`) for a
   dynamic and a two_line model, each polished by the gradient fit
   (`identify.fit`);
4. the trials: every Table I-A load of the grid (C, zeta, f_n) against
   `n_perturbations` plants, the truth perturbed within Table I-B's spreads
   (see [`TABLE_I_B_SPREADS`][]), on the continuous plant (n_sub 10: the
   paper's 100 Hz load); the paper-like reference (`control.paper_reference`)
   from the plant's own rest angle; white noise on the measured angle;
5. the controllers, built once per model (vmapped over the trials, the
   PID gains tuned once per load): A the compensator of the two_line fit,
   B the compensator of the dynamic fit, C the PID tuned by the paper's rule
   on the dynamic fit, D B + PID;
6. every controller's trials in ONE vmapped closed-loop batch
   (`control.batch_closed_loop`), the rms error of each trial, Table II's
   mean and s.d. and the paper's pairwise sign tests (`stats`).

Choices made here (the paper does not give them):
- Perturbation: each Table I-B parameter of the plant is ``truth + sd*z``
  with ``z ~ N(0, 1)`` clipped to ``[-clip_sd, clip_sd]`` (default 2), the
  activation pole through ``f_an``; ``spread_scale`` multiplies every sd.
  f_angle, the recruitment curve and thr have no spread in Table I-B and
  are not perturbed (the identification error still changes them in the
  models).
- The loads' nominal angles put the *truth's* rest angle at
  `rest_angle_deg` (90 deg: the ramp to 115 deg stays inside f_angle's
  knots); a perturbed plant rests a few degrees away, and the reference
  starts from its own rest angle, measured before the trial as in the paper.
- The passive line turns about `passive_pivot_deg` (100 deg) when C_p is
  perturbed (see [`perturb_truth`][]): Table I-B's C_p spread (40 % in
  experiment III) applied independently of M_p0 changes the passive torque
  at the working angles by up to 0.04 N*m (16 % of the maximal active
  torque), which alone gives the open-loop compensators 3-5 deg rms;
  ``passive_pivot_deg=None`` restores independent errors.
- Excursion: the truth's maximal torque (0.25 N*m, times h1 = 0.6 while
  shortening) cannot hold 25 deg against the stiffest loads (C = 100 needs
  0.26 N*m at the top): per load the excursion is reduced in 2.5 deg steps
  until the compensator's input on the dynamic model stays <= 0.9 (10 deg
  for C = 100, 25 deg elsewhere), so saturation does not mask the controllers.
- The controllers know the load exactly (C, zeta, f_n, phi_nom). Their model
  discretises it gain-matched by default (`model_transform`): the paper's
  impulse-invariant transform has a static gain of only 0.6-0.83 C at
  3-4 Hz, an error that then dominates both compensators (A and B tie at
  about 1.6 deg rms). ``model_transform="impulse"`` runs the paper's.
- Noise on the measured angle is drawn once per trial and shared by the
  four controllers, so the sign test compares them on the same trials.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .control import batch_closed_loop, build_controller, compensate, paper_reference, tune
from .control.closed_loop import ClosedLoopTrial
from .control.pid import pid_zeros
from .errors import InputError
from .experiment import Experiment
from .io import params_to_dict, shipped_params
from .load import DiscreteLoad, SecondOrderLoad, discretise
from .params import MuscleParams
from .plant import ContinuousPlant
from .stats import ALPHA, SignTest, pairwise_sign_tests
from .variants import parameter_value, perturb_plant, plant_problems

__all__ = [
    "CONTROLLERS",
    "PAPER_TABLE_II",
    "TABLE_I_B_SPREADS",
    "ReproduceConfig",
    "Identification",
    "TrialGrid",
    "ReproduceResult",
    "identify",
    "perturb_truth",
    "trial_grid",
    "model_loads",
    "choose_excursions",
    "build_controllers",
    "run_closed_loops",
    "summarise",
    "run_reproduce",
    "format_table",
]

# Table II of the paper: rms error (deg), mean and s.d. over the cat experiments.
PAPER_TABLE_II: dict[str, dict[str, Any]] = {
    "A": {"label": "original compensator", "mean_deg": 2.7, "sd_deg": 1.0},
    "B": {"label": "modified compensator", "mean_deg": 1.6, "sd_deg": 0.8},
    "C": {"label": "PID", "mean_deg": 1.5, "sd_deg": 0.4},
    "D": {"label": "modified compensator + PID", "mean_deg": 1.0, "sd_deg": 0.3},
}
CONTROLLERS = ("A", "B", "C", "D")

# Table I-B, experiment III (the truth cat_soleus_default is its means): s.d.
# of each parameter over that experiment's identifications.
TABLE_I_B_SPREADS: dict[str, float] = {
    "M_p0_Nm": 0.006,
    "C_p_deg_per_Nm": 800.0,
    "h1": 0.01,
    "h2_s_per_deg": 0.002,
    "h3_s_per_deg": 0.01,
    "f_an_hz": 0.2,
    "tau_s": 0.05,
}


def _tuple(x) -> tuple:
    return tuple(float(v) for v in x)


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Everything `run_reproduce` needs; `ReproduceConfig.full()` (the default
    of the command) and `ReproduceConfig.quick()` (the test suite's) fix the sizes.

    **Fields:**
    - `seed`: seeds the identification noise, the perturbations and the
      closed-loop noise (independent streams).
    - `truth`: name of a shipped parameter set (`io.shipped_params`).
    - `noise_angle_deg`, `noise_torque_frac`: identification noise (deg; fraction
      of the maximal isometric torque).
    - `ident_loads`, `ident_ramp_velocities_deg_per_s`, `ident_u_levels`: the
      identification protocol's loads (experiment.json load dicts), ramp
      velocities and loaded-train levels (None: the protocol's defaults).
    - `fit_max_iter`: L-BFGS steps per phase of the gradient fits.
    - `C_deg_per_Nm`, `zeta`, `f_n_hz`: the grid of Table I-A loads (crossed).
    - `rest_angle_deg`: the truth's rest angle on every load (sets phi_nom).
    - `n_perturbations`: perturbed plants per load (the same plants on every load).
    - `spreads`: parameter -> s.d. (Table I-B units), `spread_scale`, `clip_sd`.
    - `control_noise_deg`: sd of the noise on the angle the controllers see.
    - `n_sub`: continuous-plant substeps per stimulus period.
    - `N`: samples of the paper-like reference (150: 15 s).
    - `figure_load`: the load (C, zeta, f_n) whose trial (unperturbed plant 0)
      Figs. 11-14 show; the nearest of the grid is used.
    - `burst_loads`: loads of the Fig. 7 burst responses.
    - `model_transform`: how the controllers' model discretises the load:
      ``"gain_matched"`` (default; see the module docstring) or ``"impulse"``
      (the paper's impulse-invariant transform, static gain 0.6-0.97 C).
    - `excursion_deg`, `excursion_step_deg`, `max_u_feedforward`: the ramp's
      excursion, reduced in steps per load until the compensator's input on
      the model stays <= `max_u_feedforward` (see [`choose_excursions`][]).
    - `perturbation_draw`: ``"uniform"`` (z uniform in [-1, 1]: within the
      spreads) or ``"normal"`` (clipped at `clip_sd`).
    - `passive_pivot_deg`: see [`perturb_truth`][].
    - `quick`: a label only (recorded in results.json).
    - `threads`: run the two fits, and the four closed-loop batches, in two threads.
    """

    seed: int = 0
    truth: str = "cat_soleus_default"
    noise_angle_deg: float = 0.02
    noise_torque_frac: float = 0.01
    ident_loads: tuple | None = None
    ident_ramp_velocities_deg_per_s: tuple | None = None
    ident_u_levels: tuple | None = None
    fit_max_iter: int = 3000
    C_deg_per_Nm: tuple = (100.0, 200.0, 300.0, 400.0)
    zeta: tuple = (1.0, 2.0)
    f_n_hz: tuple = (1.0, 2.0, 3.0, 4.0)
    rest_angle_deg: float = 90.0
    n_perturbations: int = 8
    spreads: tuple = tuple(TABLE_I_B_SPREADS.items())
    spread_scale: float = 1.0
    perturbation_draw: str = "uniform"
    passive_pivot_deg: float | None = 100.0
    clip_sd: float = 2.0
    control_noise_deg: float = 0.02
    n_sub: int = 10
    N: int = 150
    model_transform: str = "gain_matched"
    excursion_deg: float = 25.0
    excursion_step_deg: float = 2.5
    max_u_feedforward: float = 0.9
    figure_load: tuple = (200.0, 1.0, 2.0)
    burst_loads: tuple = ((100.0, 1.0, 1.0), (200.0, 2.0, 2.0), (400.0, 1.0, 4.0))
    quick: bool = False
    threads: bool = True

    def __post_init__(self):
        def bad(field, msg):
            raise InputError(f"reproduce config: {field}: {msg}")

        if self.n_perturbations < 1:
            bad("n_perturbations", f"must be >= 1, got {self.n_perturbations}")
        for name in ("C_deg_per_Nm", "zeta", "f_n_hz"):
            vals = getattr(self, name)
            if len(vals) < 1 or any(not (math.isfinite(v) and v > 0) for v in vals):
                bad(name, f"needs at least one value, all finite and > 0; got {list(vals)}")
        for name in ("noise_angle_deg", "noise_torque_frac", "control_noise_deg", "spread_scale", "clip_sd"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                bad(name, f"must be finite and >= 0, got {v}")
        unknown = sorted(set(dict(self.spreads)) - set(TABLE_I_B_SPREADS))
        if unknown:
            bad("spreads", f"unknown parameter(s) {', '.join(unknown)}; choose from {', '.join(TABLE_I_B_SPREADS)}")
        if self.n_sub < 1:
            bad("n_sub", f"must be >= 1, got {self.n_sub}")
        if self.N < 60:
            bad("N", f"the paper-like reference needs at least 60 samples (two ramps and holds), got {self.N}")
        if self.perturbation_draw not in ("uniform", "normal"):
            bad("perturbation_draw", f"must be uniform or normal, got {self.perturbation_draw!r}")
        if self.model_transform not in ("impulse", "gain_matched"):
            bad("model_transform", f"must be impulse or gain_matched, got {self.model_transform!r}")
        if not (0 < self.excursion_step_deg <= self.excursion_deg):
            bad("excursion_step_deg", f"must lie in (0, excursion_deg], got {self.excursion_step_deg}")
        if not (0 < self.max_u_feedforward <= 1):
            bad("max_u_feedforward", f"must lie in (0, 1], got {self.max_u_feedforward}")
        if self.fit_max_iter < 1:
            bad("fit_max_iter", f"must be >= 1, got {self.fit_max_iter}")

    @classmethod
    def full(cls, seed: int = 0, **changes) -> ReproduceConfig:
        """The default run: 32 loads (C 100-400, zeta 1 and 2, f_n 1-4 Hz) x 8
        perturbed plants = 256 trials per controller; the full identification set."""
        return cls(seed=seed, quick=False, **changes)

    @classmethod
    def quick_config(cls, seed: int = 0, **changes) -> ReproduceConfig:
        """A smaller run (`--quick`, the test suite's): 8 loads (C 100 and
        400, zeta 1 and 2, f_n 1 and 4 Hz) x 3 plants = 24 trials per
        controller; a reduced identification set (3 loads, 6 ramps, 3 trains)."""
        from .protocols import PAPER_LOADS

        base = dict(
            seed=seed,
            quick=True,
            ident_loads=tuple(PAPER_LOADS[:3]),
            ident_ramp_velocities_deg_per_s=(-10.0, 3.0, 6.0, 12.0, 20.0, 40.0),
            ident_u_levels=(0.3, 0.5, 0.7),
            fit_max_iter=400,
            C_deg_per_Nm=(100.0, 400.0),
            zeta=(1.0, 2.0),
            f_n_hz=(1.0, 4.0),
            n_perturbations=3,
            burst_loads=((100.0, 1.0, 1.0), (400.0, 1.0, 4.0)),
        )
        base.update(changes)
        return cls(**base)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["spreads"] = dict(self.spreads)
        for k in ("ident_loads",):
            d[k] = None if d[k] is None else [dict(x) for x in d[k]]
        return d


# --------------------------------------------------------------------------- identification


@dataclasses.dataclass(frozen=True)
class Identification:
    """The identified models.

    **Fields:** `classical_dynamic`, `classical_two_line` (the classical
    procedure's [`ClassicalResult`][diffmuscle.identify.classical.ClassicalResult]),
    `dynamic`, `two_line` (the gradient fits' `FitResult`), `experiment` (the
    synthetic recordings).
    """

    experiment: Experiment
    classical_dynamic: Any
    classical_two_line: Any
    dynamic: Any
    two_line: Any


Progress = Callable[[str], None]


class _Stages:
    """Stage timings, reported through `progress` (start and end of each)."""

    def __init__(self, progress: Progress | None):
        self.say = progress or (lambda msg: None)
        self.timings: dict[str, float] = {}
        self.t0 = time.perf_counter()

    def run(self, name: str, fn, *args, **kwargs):
        self.say(f"{name} ...")
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        jax.block_until_ready(jax.tree.leaves(eqx.filter(out, eqx.is_array)))
        dt = time.perf_counter() - t
        self.timings[name] = dt
        self.say(f"{name}: {dt:.1f} s (total {time.perf_counter() - self.t0:.1f} s)")
        return out


def identify(truth: MuscleParams, config: ReproduceConfig, stages: _Stages | None = None) -> Identification:
    """Synthesise the identification experiment from `truth` and identify a
    dynamic and a two_line model (classical procedure, then gradient fit)."""
    from .identify.classical import classical_fit
    from .identify.fit import fit
    from .protocols import identification_experiment

    st = stages or _Stages(None)
    kw = {}
    if config.ident_loads is not None:
        kw["loads"] = [dict(x) for x in config.ident_loads]
    if config.ident_ramp_velocities_deg_per_s is not None:
        kw["ramp_velocities_deg_per_s"] = config.ident_ramp_velocities_deg_per_s
    if config.ident_u_levels is not None:
        kw["u_levels"] = config.ident_u_levels
    exp = st.run(
        "synthesise identification experiment",
        identification_experiment,
        truth,
        noise_angle_deg=config.noise_angle_deg,
        noise_torque_frac=config.noise_torque_frac,
        seed=config.seed,
        **kw,
    )
    cl_dyn = st.run("classical identification (dynamic)", classical_fit, exp, velocity="dynamic")
    cl_two = st.run("classical identification (two_line)", classical_fit, exp, velocity="two_line")
    opts = dict(max_iter=config.fit_max_iter, quiet=True)

    def both():
        # The two fits are independent and their time is mostly XLA compilation,
        # which releases the GIL: two threads use both cores.
        with ThreadPoolExecutor(max_workers=2 if config.threads else 1) as ex:
            dyn = ex.submit(fit, exp, cl_dyn.params, velocity="dynamic", **opts)
            two = ex.submit(fit, exp, cl_two.params, velocity="two_line", **opts)
            return dyn.result(), two.result()

    fit_dyn, fit_two = st.run("gradient fits (dynamic and two_line)", both)
    return Identification(exp, cl_dyn, cl_two, fit_dyn, fit_two)


# --------------------------------------------------------------------------- plants and loads


def perturb_truth(
    truth: MuscleParams, z: dict[str, float], spreads: dict[str, float], passive_pivot_deg: float | None = None
) -> MuscleParams:
    """The truth with each Table I-B parameter moved by ``spreads[name]*z[name]``
    (units of Table I-B; ``f_an_hz`` moves the activation pole,
    ``a = exp(-2*pi*f_an*T_sp)``). Parameters the velocity factor lacks are
    skipped; h2 is kept >= 0.

    `passive_pivot_deg`: None moves M_p0 and C_p independently. An angle
    (deg) moves M_p0 with C_p so that the passive torque ``M_p0 - phi/C_p``
    at that angle changes by M_p0's own error only: the C_p error turns the
    passive line about the pivot (the identification's correlation: a
    passive sinusoid fixes the torque in the middle of its range far better
    than the slope).

    ```python
    perturb_truth(truth, {"C_p_deg_per_Nm": 1.0}, TABLE_I_B_SPREADS)   # C_p + 800
    ```
    """
    errors = {
        k: float(spreads.get(k, 0.0)) * float(z.get(k, 0.0)) for k in TABLE_I_B_SPREADS if parameter_value(truth, k) is not None
    }
    # A muscle's force does not rise with shortening velocity; h2 < 0 adds
    # negative damping and runs a light load away (MODEL.md, "Stability").
    plant = perturb_plant(
        truth,
        errors,
        dict.fromkeys(errors, True),
        bounds={"h2_s_per_deg": (0.0, math.inf)},
        passive_pivot_deg=passive_pivot_deg,
    )
    bad = plant_problems(plant)
    if bad:
        raise InputError(f"reproduce: the perturbation makes the plant invalid ({', '.join(bad)}); lower spread_scale or clip_sd")
    return plant


@dataclasses.dataclass(frozen=True)
class TrialGrid:
    """The trials, one row per (perturbation, load), loads varying fastest.

    **Fields:**
    - `C_deg_per_Nm`, `zeta`, `f_n_hz`, `phi_nom_deg`: the load of each trial, shape `(T,)`.
    - `load_index`: index into the unique loads, `(T,)`; `perturbation`: `(T,)`.
    - `z`: the perturbations' standard normal draws, name -> `(P,)`.
    - `plants`: the P perturbed plants (a list of `MuscleParams`).
    - `rest_angle_deg`: each trial's plant rest angle, `(T,)`.
    - `noise_deg`: measured-angle noise, `(T, N)`.
    """

    C_deg_per_Nm: np.ndarray
    zeta: np.ndarray
    f_n_hz: np.ndarray
    phi_nom_deg: np.ndarray
    load_index: np.ndarray
    perturbation: np.ndarray
    z: dict
    plants: list
    rest_angle_deg: np.ndarray
    noise_deg: np.ndarray

    @property
    def n_trials(self) -> int:
        return int(self.C_deg_per_Nm.size)

    @property
    def n_loads(self) -> int:
        return int(self.load_index.max()) + 1

    @property
    def first_of_load(self) -> np.ndarray:
        """Index of each unique load's first trial, shape `(L,)`."""
        return np.array([np.nonzero(self.load_index == i)[0][0] for i in range(self.n_loads)])


def _phi_nom_for_rest(truth: MuscleParams, C, rest_deg):
    """phi_nom that puts the truth at rest at `rest_deg` on a load of compliance C:
    rest = (phi_nom + C*M_p0)/(1 + C/C_p) solved for phi_nom."""
    M_p0, C_p = float(truth.passive.M_p0_Nm), float(truth.passive.C_p_deg_per_Nm)
    return rest_deg * (1.0 + C / C_p) - C * M_p0


def trial_grid(truth: MuscleParams, config: ReproduceConfig) -> TrialGrid:
    """The loads x perturbed plants of the closed-loop trials (see [`TrialGrid`][])."""
    loads = [(C, z, f) for C in config.C_deg_per_Nm for z in config.zeta for f in config.f_n_hz]
    spreads = {k: v * config.spread_scale for k, v in dict(config.spreads).items()}
    rng = np.random.default_rng([config.seed, 1])
    P = config.n_perturbations
    if config.perturbation_draw == "uniform":
        z = {k: rng.uniform(-1.0, 1.0, P) for k in TABLE_I_B_SPREADS}
    else:
        z = {k: np.clip(rng.standard_normal(P), -config.clip_sd, config.clip_sd) for k in TABLE_I_B_SPREADS}
    plants = [perturb_truth(truth, {k: float(v[p]) for k, v in z.items()}, spreads, config.passive_pivot_deg) for p in range(P)]
    pert = np.repeat(np.arange(P), len(loads))
    li = np.tile(np.arange(len(loads)), P)
    C = np.array([loads[i][0] for i in li])
    zeta = np.array([loads[i][1] for i in li])
    f_n = np.array([loads[i][2] for i in li])
    phi_nom = np.array([_phi_nom_for_rest(truth, c, config.rest_angle_deg) for c in C])
    rest = np.empty(C.size)
    for t in range(C.size):
        p = plants[pert[t]]
        M_p0, C_p = float(p.passive.M_p0_Nm), float(p.passive.C_p_deg_per_Nm)
        rest[t] = (phi_nom[t] + C[t] * M_p0) / (1.0 + C[t] / C_p)  # the continuous plant's rest (gain C)
    noise = np.random.default_rng([config.seed, 2]).normal(0.0, config.control_noise_deg, (C.size, config.N))
    return TrialGrid(C, zeta, f_n, phi_nom, li, pert, z, plants, rest, noise)


def _stack(items):
    return jax.tree.map(lambda *x: jnp.stack(x), *items)


def _loads(C, zeta, f_n, phi_nom) -> SecondOrderLoad:
    return jax.vmap(SecondOrderLoad.from_natural)(jnp.asarray(C), jnp.asarray(zeta), jnp.asarray(f_n), jnp.asarray(phi_nom))


def model_loads(C, zeta, f_n, phi_nom, transform: str, T_sp_s: float) -> DiscreteLoad:
    """The loads as the controllers' model knows them: (C, zeta, f_n, phi_nom)
    discretised by `transform` (``"impulse"``, the paper's, or
    ``"gain_matched"``), a batched `DiscreteLoad` (one structure for both)."""
    T = jnp.asarray(T_sp_s)
    return jax.vmap(lambda c, z, f, p: discretise(SecondOrderLoad.from_natural(c, z, f, p, transform), T))(
        jnp.asarray(C), jnp.asarray(zeta), jnp.asarray(f_n), jnp.asarray(phi_nom)
    )


@eqx.filter_jit
def _max_feedforward(model: MuscleParams, loads: DiscreteLoad, rest_deg, candidates, T_sp_s, N: int):
    """Largest compensator u (preview 0) on the model, shape `(L, E)`."""

    def one(load, rest, E):
        r = paper_reference(rest, T_sp_s, N, E)
        return jnp.max(compensate(model, load, r, 0, check=False).u_raw)

    per_load = jax.vmap(lambda ld, r0: jax.vmap(lambda E: one(ld, r0, E))(candidates))
    return per_load(loads, rest_deg)


def choose_excursions(model: MuscleParams, loads: DiscreteLoad, rest_deg, config: ReproduceConfig, T_sp_s: float) -> np.ndarray:
    """Per load, the largest excursion (deg) on the grid ``excursion_deg,
    excursion_deg - step, ...`` whose compensator input on the model stays
    at or below `max_u_feedforward` (the muscle can follow it with a margin);
    the smallest candidate where none does. **Returns:** shape `(L,)`."""
    n = int(math.floor(config.excursion_deg / config.excursion_step_deg + 1e-9))
    cand = config.excursion_deg - config.excursion_step_deg * np.arange(n)
    umax = np.asarray(_max_feedforward(model, loads, jnp.asarray(rest_deg), jnp.asarray(cand), T_sp_s, config.N))
    ok = np.nan_to_num(umax, nan=np.inf) <= config.max_u_feedforward
    idx = np.where(ok.any(axis=1), np.argmax(ok, axis=1), n - 1)
    return cand[idx]


# --------------------------------------------------------------------------- controllers and closed loops


@eqx.filter_jit
def _tune_per_load(model: MuscleParams, loads: DiscreteLoad):
    """PID gains of the paper's rule for every load: zeros at the model's
    slowest poles, K for 20 % (PID alone) and 10 % (the combined controller's
    gain, MODEL.md) overshoot of the 5 deg step test."""

    def one(load):
        zeros = pid_zeros(model, load)
        t20 = tune(model, load, 0.20, zeros=zeros)
        t10 = tune(model, load, 0.10, zeros=zeros)
        return zeros, t20, t10

    return jax.vmap(one)(loads)


@eqx.filter_jit
def _build(kind: str, model: MuscleParams, loads: DiscreteLoad, refs, K, z1, z2):
    if kind == "compensator":
        return jax.vmap(lambda ld, r: build_controller(kind, model, ld, r))(loads, refs)
    return jax.vmap(lambda ld, r, k, a, b: build_controller(kind, model, ld, r, K=k, zeros=(a, b)))(loads, refs, K, z1, z2)


def build_controllers(models: dict[str, MuscleParams], grid: TrialGrid, refs, config: ReproduceConfig, T_sp_s: float):
    """The four controllers for every trial, each kind one vmapped build.

    **Arguments:** `models`: ``{"two_line": .., "dynamic": ..}`` (the fits);
    `grid`; `refs`: the references, shape `(T, N)`; the config (the model's
    load transform).

    **Returns:** ``(controllers, tuning)``: name -> batched controller
    (leading axis T), and the per-load tuning (``K_pid``, ``K_combined``,
    ``z1``, ``z2``, ``overshoot_pid``, ``reached_pid``, ...), NumPy arrays of
    shape `(L,)`.
    """
    first = grid.first_of_load
    uloads = model_loads(
        grid.C_deg_per_Nm[first], grid.zeta[first], grid.f_n_hz[first], grid.phi_nom_deg[first], config.model_transform, T_sp_s
    )
    (z1, z2), t20, t10 = _tune_per_load(models["dynamic"], uloads)
    li = jnp.asarray(grid.load_index)
    tloads = jax.tree.map(lambda x: x[li], uloads)
    z1t, z2t = z1[li], z2[li]
    dummy = jnp.zeros(grid.n_trials)
    ctrls = {
        "A": _build("compensator", models["two_line"], tloads, refs, dummy, dummy, dummy),
        "B": _build("compensator", models["dynamic"], tloads, refs, dummy, dummy, dummy),
        "C": _build("pid", models["dynamic"], tloads, refs, t20.K[li], z1t, z2t),
        "D": _build("combined", models["dynamic"], tloads, refs, t10.K[li], z1t, z2t),
    }
    tuning = {
        "z1": z1,
        "z2": z2,
        "K_pid": t20.K,
        "overshoot_pid": t20.overshoot,
        "reached_pid": t20.reached,
        "K_combined": t10.K,
        "overshoot_combined": t10.overshoot,
        "reached_combined": t10.reached,
    }
    return ctrls, {k: np.asarray(v) for k, v in tuning.items()}


def run_closed_loops(controllers: dict, grid: TrialGrid, refs, n_sub: int, threads: bool = True) -> dict[str, ClosedLoopTrial]:
    """Every controller's trials, one vmapped batch per controller, on the
    continuous plant (the batches in two threads: each compiles its own scan).

    **Returns:** name -> batched `ClosedLoopTrial` (leading axis T)."""
    plants = _stack([grid.plants[p] for p in grid.perturbation])
    loads = _loads(grid.C_deg_per_Nm, grid.zeta, grid.f_n_hz, grid.phi_nom_deg)
    noise = jnp.asarray(grid.noise_deg)

    def one(name):
        out = batch_closed_loop(controllers[name], plants, loads, refs, plant=ContinuousPlant(n_sub), noise_deg=noise)
        return jax.block_until_ready(out)

    # A and B share one compiled scan (same controller structure): B goes last.
    order = sorted(controllers, key=lambda k: k == "B")
    with ThreadPoolExecutor(max_workers=2 if threads else 1) as ex:
        futures = {name: ex.submit(one, name) for name in order}
        return {name: futures[name].result() for name in controllers}


def summarise(rms: dict[str, np.ndarray], alpha: float = ALPHA) -> tuple[dict, list[SignTest]]:
    """Table II: per controller n, mean and s.d. (ddof 1) of the rms errors, and
    the pairwise sign tests over the trials where every controller's rms is finite."""
    finite = np.all(np.stack([np.isfinite(v) for v in rms.values()]), axis=0)
    table = {}
    for name, v in rms.items():
        x = v[finite]
        table[name] = {
            "n": int(x.size),
            "n_nonfinite": int(np.sum(~np.isfinite(v))),
            "mean_deg": float(np.mean(x)) if x.size else float("nan"),
            "sd_deg": float(np.std(x, ddof=1)) if x.size > 1 else float("nan"),
        }
    tests = pairwise_sign_tests({k: v[finite] for k, v in rms.items()}, alpha)
    return table, tests


# --------------------------------------------------------------------------- the whole run


@dataclasses.dataclass(frozen=True)
class ReproduceResult:
    """What [`run_reproduce`][] returns (data only; the command writes it).

    **Fields:**
    - `config`, `truth`, `identification` ([`Identification`][]), `grid` ([`TrialGrid`][]).
    - `references_deg`: `(T, N)`.
    - `trials`: controller name -> batched `ClosedLoopTrial` (NumPy leaves, leading axis T).
    - `rms_deg`: controller name -> `(T,)`.
    - `table`: controller name -> ``{n, n_nonfinite, mean_deg, sd_deg}``.
    - `sign_tests`: the pairwise [`SignTest`][diffmuscle.stats.SignTest]s.
    - `tuning`: per-load PID gains (see [`build_controllers`][]).
    - `figure_trial`: index of the trial Figs. 11-14 show.
    - `timings_s`: stage name -> seconds.
    """

    config: ReproduceConfig
    truth: MuscleParams
    identification: Identification
    grid: TrialGrid
    references_deg: np.ndarray
    trials: dict
    rms_deg: dict
    table: dict
    sign_tests: list
    tuning: dict
    excursion_deg: np.ndarray
    figure_trial: int
    timings_s: dict

    def trial(self, controller: str, index: int) -> ClosedLoopTrial:
        """One trial of one controller, unbatched (for `plots.plot_controller_trial`)."""
        return jax.tree.map(lambda x: x[index], self.trials[controller])

    def ordering_holds(self) -> bool:
        """The paper's Table II ordering of the means: D lowest, A highest, B and C between."""
        m = {k: v["mean_deg"] for k, v in self.table.items()}
        return m["D"] < min(m["B"], m["C"]) and max(m["B"], m["C"]) < m["A"]

    def to_json(self) -> dict:
        """`results.json`'s content (see the command); a NaN or infinite
        number (the mean of no finite trial, say) is null."""
        ctrl = {}
        for name in CONTROLLERS:
            t = self.table[name]
            ctrl[name] = {
                "label": PAPER_TABLE_II[name]["label"],
                "rms_deg": [float(x) if math.isfinite(x) else None for x in self.rms_deg[name]],
                "n": t["n"],
                "n_nonfinite": t["n_nonfinite"],
                "mean_deg": t["mean_deg"],
                "sd_deg": t["sd_deg"],
            }
        g = self.grid
        ident = self.identification

        def fit_info(res):
            return {"params": params_to_dict(res.params), "loss": res.loss, "converged": res.converged, "message": res.message}

        out = {
            "controllers": ctrl,
            "paper": {k: dict(v) for k, v in PAPER_TABLE_II.items()},
            "sign_tests": [t.as_dict() for t in self.sign_tests],
            "ordering_as_paper": self.ordering_holds(),
            "trials": {
                "C_deg_per_Nm": g.C_deg_per_Nm.tolist(),
                "zeta": g.zeta.tolist(),
                "f_n_hz": g.f_n_hz.tolist(),
                "phi_nom_deg": g.phi_nom_deg.tolist(),
                "perturbation": g.perturbation.tolist(),
                "rest_angle_deg": g.rest_angle_deg.tolist(),
                "excursion_deg": self.excursion_deg.tolist(),
            },
            "perturbations": {
                "z": {k: v.tolist() for k, v in g.z.items()},
                "plants": [params_to_dict(p) for p in g.plants],
            },
            "tuning": {k: v.tolist() for k, v in self.tuning.items()},
            "truth": params_to_dict(self.truth),
            "identified": {
                "classical_dynamic": params_to_dict(ident.classical_dynamic.params),
                "classical_two_line": params_to_dict(ident.classical_two_line.params),
                "gradient_dynamic": fit_info(ident.dynamic),
                "gradient_two_line": fit_info(ident.two_line),
            },
            "figure_trial": self.figure_trial,
            "config": self.config.as_dict(),
            "timings_s": dict(self.timings_s),
        }
        return _finite_or_none(out)


def _finite_or_none(x):
    """`x` (decoded JSON) with every NaN or infinite float replaced by None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    return x


def _nearest_load(grid: TrialGrid, target: tuple, perturbation: int = 0) -> int:
    C, z, f = target
    cost = (
        np.abs(np.log(grid.C_deg_per_Nm / C))
        + np.abs(grid.zeta - z)
        + np.abs(np.log(grid.f_n_hz / f))
        + 1e3 * (grid.perturbation != perturbation)
    )
    return int(np.argmin(cost))


def run_reproduce(config: ReproduceConfig | None = None, progress: Progress | None = None) -> ReproduceResult:
    """The paper in silico: identification, controllers A-D, their trials,
    Table II and the sign tests (see the module docstring).

    **Arguments:** `config` (default `ReproduceConfig.full()`); `progress`:
    called with one line per stage start and end (stage name, seconds).
    Needs float64 (``jax.config.update("jax_enable_x64", True)``).

    **Returns:** a [`ReproduceResult`][].

    ```python
    result = run_reproduce(ReproduceConfig.quick_config(), progress=print)
    result.table["D"]["mean_deg"], result.ordering_holds()
    ```
    """
    if not jax.config.jax_enable_x64:
        raise InputError("reproduce needs float64: call jax.config.update('jax_enable_x64', True) first")
    config = ReproduceConfig.full() if config is None else config
    st = _Stages(progress)
    truth = shipped_params(config.truth)
    ident = identify(truth, config, st)
    models = {"dynamic": ident.dynamic.params, "two_line": ident.two_line.params}
    T = float(truth.T_sp_s)
    grid = st.run("trials: loads x perturbed plants", trial_grid, truth, config)
    first = grid.first_of_load
    uloads = model_loads(
        grid.C_deg_per_Nm[first], grid.zeta[first], grid.f_n_hz[first], grid.phi_nom_deg[first], config.model_transform, T
    )
    excursion = st.run(
        "reference excursions",
        choose_excursions,
        models["dynamic"],
        uloads,
        np.full(first.size, config.rest_angle_deg),
        config,
        T,
    )
    exc_t = excursion[grid.load_index]
    refs = jax.vmap(lambda r, e: paper_reference(r, T, config.N, e))(jnp.asarray(grid.rest_angle_deg), jnp.asarray(exc_t))
    ctrls, tuning = st.run("build controllers (compensators, PID tuning)", build_controllers, models, grid, refs, config, T)
    trials = st.run(
        f"closed loops ({grid.n_trials} trials x {len(ctrls)} controllers, continuous plant n_sub {config.n_sub})",
        run_closed_loops,
        ctrls,
        grid,
        refs,
        config.n_sub,
        config.threads,
    )
    trials = {k: jax.tree.map(np.asarray, v) for k, v in trials.items()}
    rms = {k: np.asarray(v.rms_deg, dtype=float) for k, v in trials.items()}
    table, tests = summarise(rms)
    return ReproduceResult(
        config=config,
        truth=truth,
        identification=ident,
        grid=grid,
        references_deg=np.asarray(refs),
        trials=trials,
        rms_deg=rms,
        table=table,
        sign_tests=tests,
        tuning=tuning,
        excursion_deg=exc_t,
        figure_trial=_nearest_load(grid, config.figure_load),
        timings_s=dict(st.timings),
    )


def format_table(result: ReproduceResult) -> str:
    """Table II beside the paper's values, and the sign tests, as text."""
    lines = [
        "Table II (in silico)                    n    rms mean  s.d. (deg)   paper mean  s.d. (deg)",
    ]
    for name in CONTROLLERS:
        t, p = result.table[name], PAPER_TABLE_II[name]
        label = f"{name} {p['label']}"
        extra = f"  ({t['n_nonfinite']} non-finite left out)" if t["n_nonfinite"] else ""
        ours = f"{t['n']:4d}    {t['mean_deg']:6.2f}  {t['sd_deg']:5.2f}"
        lines.append(f"{label:<36s} {ours}        {p['mean_deg']:6.1f}  {p['sd_deg']:5.1f}{extra}")
    lines.append(f"ordering as in the paper (D lowest, A highest): {'yes' if result.ordering_holds() else 'no'}")
    lines.append(f"pairwise sign tests (two-sided exact binomial, alpha {ALPHA:g}); n+ = trials where the first is worse:")
    for t in result.sign_tests:
        verdict = "significant" if t.significant else "not significant"
        ties = f", {t.n_ties} ties" if t.n_ties else ""
        lines.append(f"  {t.a} vs {t.b}: n+ {t.n_plus:4d}, n- {t.n_minus:4d}{ties}, p = {t.p_value:.3g}  {verdict}")
    return "\n".join(lines)
