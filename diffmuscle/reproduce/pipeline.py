"""The pipeline of `diffmuscle reproduce`, as functions returning data (files
and figures: `reproduce.output`).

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
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._dtypes import as_array, take_rows
from .._xla_flags import brief_options
from ..control import batch_closed_loop, build_controller, compensate, paper_reference, scheduled, tune
from ..control.closed_loop import ClosedLoopTrial
from ..control.pid import pid_zeros
from ..errors import InputError
from ..experiment import Experiment
from ..identify.classical import classical_fit
from ..identify.fit import fit
from ..io import shipped_params
from ..load import DiscreteLoad, SecondOrderLoad, discretise
from ..params import MuscleParams
from ..plant import ContinuousPlant
from ..protocols import identification_experiment
from ..stats import ALPHA, SignTest, pairwise_sign_tests
from ..variants import parameter_value, perturb_plant, plant_problems
from .config import TABLE_I_B_SPREADS, ReproduceConfig

__all__ = [
    "Identification",
    "TrialGrid",
    "ReproduceResult",
    "Progress",
    "Stages",
    "identify",
    "perturb_truth",
    "phi_nom_for_rest",
    "trial_grid",
    "model_loads",
    "choose_excursions",
    "build_controllers",
    "run_closed_loops",
    "summarise",
    "run_reproduce",
]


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


class Stages:
    """Runs the stages of a reproduce run and reports them through `progress`:
    a line at the start and end of each (stage name, seconds), and while a
    stage runs, one every `heartbeat_s` seconds (a compilation or a fit
    gives no other sign of life). The totals count from `t0` (a
    `time.perf_counter` value; default now)."""

    def __init__(self, progress: Progress | None, heartbeat_s: float = 2.0, t0: float | None = None):
        self.say = progress or (lambda msg: None)
        self.heartbeat_s = heartbeat_s
        self.timings: dict[str, float] = {}
        self.t0 = time.perf_counter() if t0 is None else t0

    def run(self, name: str, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``, its arrays ready, timed as stage `name`."""
        self.say(f"{name} ...")
        t = time.perf_counter()
        done = threading.Event()

        def beat():
            while not done.wait(self.heartbeat_s):
                self.say(f"{name}: {time.perf_counter() - t:.0f} s so far")

        beater = threading.Thread(target=beat, daemon=True)
        beater.start()
        try:
            out = fn(*args, **kwargs)
            jax.block_until_ready(jax.tree.leaves(eqx.filter(out, eqx.is_array)))
        finally:
            done.set()
            beater.join()
        dt = time.perf_counter() - t
        self.timings[name] = dt
        self.say(f"{name}: {dt:.1f} s (total {time.perf_counter() - self.t0:.1f} s)")
        return out


def identify(truth: MuscleParams, config: ReproduceConfig, stages: Stages | None = None) -> Identification:
    """Synthesise the identification experiment from `truth` and identify a
    dynamic and a two_line model (classical procedure, then gradient fit)."""
    st = stages or Stages(None)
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
    plant = _perturbed(truth, _errors(truth, z, spreads), passive_pivot_deg)
    _check_plant(plant)
    return plant


def _errors(truth: MuscleParams, z: dict, spreads: dict) -> dict:
    """``spreads[name]*z[name]`` for each Table I-B parameter the truth has
    (`z` values scalars, or arrays of one per plant)."""
    return {
        k: float(spreads.get(k, 0.0)) * np.asarray(z.get(k, 0.0))
        for k in TABLE_I_B_SPREADS
        if parameter_value(truth, k) is not None
    }


def _perturbed(truth: MuscleParams, errors: dict, passive_pivot_deg):
    # A muscle's force does not rise with shortening velocity; h2 < 0 adds
    # negative damping and runs a light load away (docs/model.md, "Two plants, and why").
    return perturb_plant(
        truth,
        errors,
        dict.fromkeys(errors, True),
        bounds={"h2_s_per_deg": (0.0, math.inf)},
        passive_pivot_deg=passive_pivot_deg,
    )


@eqx.filter_jit
def _perturbed_batch(truth: MuscleParams, errors: dict, passive_pivot_deg):
    """[`perturb_truth`][]'s plants for error arrays of shape `(P,)`, batched."""
    return jax.vmap(lambda e: _perturbed(truth, e, passive_pivot_deg))(errors)


def _check_plant(plant: MuscleParams) -> None:
    bad = plant_problems(plant)
    if bad:
        raise InputError(f"reproduce: the perturbation makes the plant invalid ({', '.join(bad)}); lower spread_scale or clip_sd")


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


def phi_nom_for_rest(truth: MuscleParams, C, rest_deg):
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
    # one compiled program for all P plants; NumPy leaves, so that taking them apart runs no JAX
    batch = jax.tree.map(np.asarray, _perturbed_batch(truth, _errors(truth, z, spreads), config.passive_pivot_deg))
    plants = [jax.tree.map(lambda x, p=p: x[p], batch) for p in range(P)]
    for plant in plants:
        _check_plant(plant)
    pert = np.repeat(np.arange(P), len(loads))
    li = np.tile(np.arange(len(loads)), P)
    C = np.array([loads[i][0] for i in li])
    zeta = np.array([loads[i][1] for i in li])
    f_n = np.array([loads[i][2] for i in li])
    phi_nom = np.array([phi_nom_for_rest(truth, c, config.rest_angle_deg) for c in C])
    rest = np.empty(C.size)
    for t in range(C.size):
        p = plants[pert[t]]
        M_p0, C_p = float(p.passive.M_p0_Nm), float(p.passive.C_p_deg_per_Nm)
        rest[t] = (phi_nom[t] + C[t] * M_p0) / (1.0 + C[t] / C_p)  # the continuous plant's rest (gain C)
    noise = np.random.default_rng([config.seed, 2]).normal(0.0, config.control_noise_deg, (C.size, config.N))
    return TrialGrid(C, zeta, f_n, phi_nom, li, pert, z, plants, rest, noise)


def _stack(items):
    """Stack NumPy-leaved pytrees (no JAX programs)."""
    return jax.tree.map(lambda *x: np.stack(x), *items)


@eqx.filter_jit
def _loads(C, zeta, f_n, phi_nom) -> SecondOrderLoad:
    return jax.vmap(SecondOrderLoad.from_natural)(jnp.asarray(C), jnp.asarray(zeta), jnp.asarray(f_n), jnp.asarray(phi_nom))


@eqx.filter_jit
def model_loads(C, zeta, f_n, phi_nom, transform: str, T_sp_s: float) -> DiscreteLoad:
    """The loads as the controllers' model knows them: (C, zeta, f_n, phi_nom)
    discretised by `transform` (``"impulse"``, the paper's, or
    ``"gain_matched"``), a batched `DiscreteLoad` (one structure for both)."""
    T = jnp.asarray(T_sp_s)
    return jax.vmap(lambda c, z, f, p: discretise(SecondOrderLoad.from_natural(c, z, f, p, transform), T))(
        jnp.asarray(C), jnp.asarray(zeta), jnp.asarray(f_n), jnp.asarray(phi_nom)
    )


@eqx.filter_jit(compiler_options=brief_options())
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
    umax = np.asarray(_max_feedforward(model, loads, as_array(rest_deg), as_array(cand), T_sp_s, config.N))
    ok = np.nan_to_num(umax, nan=np.inf) <= config.max_u_feedforward
    idx = np.where(ok.any(axis=1), np.argmax(ok, axis=1), n - 1)
    return cand[idx]


# --------------------------------------------------------------------------- controllers and closed loops


@eqx.filter_jit(compiler_options=brief_options())
def _tune_per_load(model: MuscleParams, loads: DiscreteLoad):
    """PID gains of the paper's rule for every load: zeros at the model's
    slowest poles, K for 20 % (PID alone) and 10 % (the combined controller's
    gain, docs/model.md) overshoot of the 5 deg step test."""

    def one(load):
        zeros = pid_zeros(model, load)
        t20 = tune(model, load, 0.20, zeros=zeros)
        t10 = tune(model, load, 0.10, zeros=zeros)
        return zeros, t20, t10

    return jax.vmap(one)(loads)


@eqx.filter_jit(compiler_options=brief_options())
def _build(kind: str, model: MuscleParams, loads: DiscreteLoad, refs, K, z1, z2):
    if kind == "compensator":
        return jax.vmap(lambda ld, r: build_controller(kind, model, ld, r))(loads, refs)
    return jax.vmap(lambda ld, r, k, a, b: build_controller(kind, model, ld, r, K=k, zeros=(a, b)))(loads, refs, K, z1, z2)


def build_controllers(
    models: dict[str, MuscleParams], grid: TrialGrid, refs, config: ReproduceConfig, T_sp_s: float, threads: bool = True
):
    """The four controllers for every trial, each kind one vmapped build (the
    compensators and the PID tuning in two threads when `threads`).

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
    li = as_array(grid.load_index)
    tloads = take_rows(uloads, li)
    dummy = as_array(np.zeros(grid.n_trials), jnp.result_type(float))  # on the device, no program compiled

    def compensators():
        return {
            name: _build("compensator", models[m], tloads, refs, dummy, dummy, dummy)
            for name, m in (("A", "two_line"), ("B", "dynamic"))
        }

    def feedback():
        (z1, z2), t20, t10 = _tune_per_load(models["dynamic"], uloads)
        z1t, z2t, K20, K10 = take_rows((z1, z2, t20.K, t10.K), li)  # one program, not an eager gather each
        ctrls = {
            "C": _build("pid", models["dynamic"], tloads, refs, K20, z1t, z2t),
            "D": _build("combined", models["dynamic"], tloads, refs, K10, z1t, z2t),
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
        return ctrls, tuning

    # compilation releases the GIL: the compensators compile on one core while the tuning compiles on the other
    with ThreadPoolExecutor(max_workers=2 if threads else 1) as ex:
        comp, fb = ex.submit(compensators), ex.submit(feedback)
        ctrls_fb, tuning = fb.result()
        ctrls = {**comp.result(), **ctrls_fb}
    ctrls = {k: ctrls[k] for k in ("A", "B", "C", "D")}
    return ctrls, {k: np.asarray(v) for k, v in tuning.items()}


@eqx.filter_jit
def _closed_loops(controllers: tuple, plants, loads, refs, noise, n_sub: int):
    """The trials of every controller in one scan: each controller batch as
    `Scheduled` (one structure for all three kinds), concatenated, against
    the trials' plants, loads, references and noise repeated per controller."""
    n, T = len(controllers), refs.shape[0]
    mixed = jax.tree.map(lambda *x: jnp.concatenate(x), *[jax.vmap(scheduled)(c, refs) for c in controllers])
    rep = lambda tree: jax.tree.map(lambda x: jnp.concatenate([x] * n), tree)  # noqa: E731
    out = batch_closed_loop(mixed, rep(plants), rep(loads), rep(refs), plant=ContinuousPlant(n_sub), noise_deg=rep(noise))
    return [jax.tree.map(lambda x, i=i: x[i * T : (i + 1) * T], out) for i in range(n)]


def run_closed_loops(controllers: dict, grid: TrialGrid, refs, n_sub: int) -> dict[str, ClosedLoopTrial]:
    """Every controller's trials in one compiled, vmapped closed loop on the
    continuous plant (the controllers as `control.Scheduled`, which gives
    each kind's own numbers).

    **Returns:** name -> batched `ClosedLoopTrial` (leading axis T)."""
    plants = _stack([grid.plants[p] for p in grid.perturbation])
    loads = _loads(grid.C_deg_per_Nm, grid.zeta, grid.f_n_hz, grid.phi_nom_deg)
    names = list(controllers)
    out = _closed_loops(tuple(controllers[k] for k in names), plants, loads, refs, as_array(grid.noise_deg), n_sub)
    return dict(zip(names, out, strict=True))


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


def _nearest_load(grid: TrialGrid, target: tuple, perturbation: int = 0) -> int:
    C, z, f = target
    cost = (
        np.abs(np.log(grid.C_deg_per_Nm / C))
        + np.abs(grid.zeta - z)
        + np.abs(np.log(grid.f_n_hz / f))
        + 1e3 * (grid.perturbation != perturbation)
    )
    return int(np.argmin(cost))


def run_reproduce(
    config: ReproduceConfig | None = None,
    progress: Progress | None = None,
    on_identification: Callable[[MuscleParams, ReproduceConfig, Identification], None] | None = None,
) -> ReproduceResult:
    """The paper in silico: identification, controllers A-D, their trials,
    Table II and the sign tests (see the module docstring).

    **Arguments:** `config` (default `ReproduceConfig.full()`); `progress`:
    called with one line per stage start and end (stage name, seconds);
    `on_identification`: called with the truth, the config and the
    [`Identification`][] as soon as they are known, before the controllers
    are built (the command line starts drawing Figs. 7 and 10 there:
    `output.FigureDrawing`); it should return at once.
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
    st = Stages(progress)
    truth = shipped_params(config.truth)
    ident = identify(truth, config, st)
    if on_identification is not None:
        on_identification(truth, config, ident)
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
    refs = jax.vmap(lambda r, e: paper_reference(r, T, config.N, e))(as_array(grid.rest_angle_deg), as_array(exc_t))
    ctrls, tuning = st.run(
        "build controllers (compensators, PID tuning)", build_controllers, models, grid, refs, config, T, config.threads
    )
    trials = st.run(
        f"closed loops ({grid.n_trials} trials x {len(ctrls)} controllers, continuous plant n_sub {config.n_sub})",
        run_closed_loops,
        ctrls,
        grid,
        refs,
        config.n_sub,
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
