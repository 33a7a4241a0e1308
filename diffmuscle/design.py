"""Identification experiments designed by their predicted Fisher information.

A protocol here is a list of trials, each one of the synthetic protocols of
[`protocols`][diffmuscle.protocols] with rig settings (pulse width, angle,
ramp velocity, load, duration) and a number of repetitions. Its predicted
information about the parameters ``theta`` is

``I = sum_trials J^T J / sigma_M^2``,

with ``J = d r / d theta`` the Jacobian of the fit's own teacher-forced
residuals ([`identify.fit.residuals`][diffmuscle.identify.fit.residuals],
in N*m) along the trial's noise-free recording under a parameter guess, and
``sigma_M`` the torque noise sd (N*m). Its inverse is the Gauss-Newton
covariance the fit reports, so the predicted standard errors are the fit's
at the guess.

**Criteria** (over the chosen parameters, in relative units: every
parameter divided by its scale, `parameter_scales`): ``"D"`` maximises
``log det I``; ``"A"`` minimises ``trace(I^-1)``, the sum of the squared
relative standard errors. With several guesses (draws of the truth family,
a Bayesian design robust to a wrong guess) these are averaged over them.
``"R"`` (minimax ratio) aims at "no parameter worse than the reference":
with every parameter in units of the reference protocol's predicted
standard error (Methods B at its full length, per guess), it minimises a
smooth maximum (log-sum-exp, its sharpness annealed from 2 to 100 over the
relaxation) of the log ratios of the design's predicted variances to the
reference's, over the parameters and over the guesses (the worst guess
counts). D and A trade parameters against each other: a design can gain
log det on the easy parameters and lose on the one that matters.

**Families: the recruitment knots move with the muscle.** A knot is only
informed by trains whose pulse width lies inside its support, so a design
over a few draws can leave a member it was not designed for unidentified.
With several guesses the rounded design keeps its submaximal trains' pulse
widths at most 30 us apart (`design_protocol`'s `max_pulse_width_gap_us`),
which puts a train inside every knot's support of every family member.

**Discrete choices: a candidate library with relaxed weights.** The rig's
ranges are gridded into candidate trials (`candidate_specs`); each gets a
continuous number of repetitions ``w_c >= 0`` with ``sum_c w_c n_c`` equal to
the sample budget (``n_c`` the candidate's samples), and the criterion of
``I(w) = sum_c w_c I_c`` is maximised by gradient (Adam on a softmax of the
budget shares). Why weights rather than gradients on the settings: ``I(w)``
is linear in ``w``, so both criteria are concave in the weights and the
relaxed optimum is global (approximate design theory, Kiefer-Wolfowitz),
while the settings enter nonconvexly (the recruitment and angle curves are
piecewise linear; the loads act through the continuous plant) and a
gradient there stops at the nearest local optimum. The weights are then
rounded to whole trials: floors first, then the remaining samples filled
greedily by the largest criterion gain per sample, then single exchanges
(one trial out, one in) while they improve the criterion (`round_design`).
The grid step bounds what the continuous settings lose. Under the
relaxation the information scales with the budget, so R's worst variance
ratio is inversely proportional to it: the budget that reaches ratio 1 is
the budget times the relaxed optimum's worst ratio.

**The threshold thr is not in the criterion** (nor in R's ratios). The teacher-forced residual is
piecewise constant in thr (it changes only when thr crosses a recorded
velocity), so its Jacobian column is zero; the fit handles thr by a global
search over velocity gaps (and, with angle noise, the errors-in-variables
likelihood). The design keeps thr identified by construction instead: the
candidates whose recorded velocities straddle thr (ramps at several speeds,
loaded bursts) are what also informs h1, h2 and tau, and `design_protocol`
keeps at least `min_load_trials` load trials so that the fit's search sees
densely spaced velocities. The other parameters' information is conditional
on thr, as the fit's standard errors are.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from collections.abc import Callable, Iterable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import protocols
from .experiment import Experiment, Trial
from .identify.data import MIN_SAMPLES
from .identify.fit import pack_experiment, residuals
from .params import Dynamic, MuscleParams
from .simulate import StabilityWarning

__all__ = [
    "DESIGN_NAMES",
    "RigLimits",
    "TrialSpec",
    "candidate_specs",
    "spec_trial",
    "parameter_labels",
    "parameter_vector",
    "parameter_scales",
    "trial_information",
    "criterion",
    "relaxed_design",
    "round_design",
    "DesignResult",
    "design_protocol",
    "design_experiment",
    "specs_from_dict",
    "predicted_standard_errors",
]

# The parameters a design can target: the fit's free parameters of the dynamic
# factor, thr excepted (see the module docstring).
DESIGN_NAMES = ("a", "tau_s", "h1", "h2_s_per_deg", "M_p0_Nm", "C_p_deg_per_Nm", "f_angle", "recruitment")
_LEAF = {
    "a": lambda p: p.a,
    "tau_s": lambda p: p.f_velocity.tau_s,
    "h1": lambda p: p.f_velocity.h1,
    "h2_s_per_deg": lambda p: p.f_velocity.h2_s_per_deg,
    "M_p0_Nm": lambda p: p.passive.M_p0_Nm,
    "C_p_deg_per_Nm": lambda p: p.passive.C_p_deg_per_Nm,
    "f_angle": lambda p: p.f_angle.torque_Nm,
    "recruitment": lambda p: p.recruitment.u,
}
# Relative units of the criterion: floors for parameters that may be near 0.
_SCALE_FLOOR = {"h2_s_per_deg": 1e-3, "M_p0_Nm": 0.01}
_RIDGE = 1e-10  # added to the scaled information: a finite criterion for a singular start
# The rest angle the loads' phi_nom is chosen for (deg): just above f_angle's
# first knot, as protocols.PAPER_LOADS.
_REST_ANGLE_DEG = 85.0


# --------------------------------------------------------------------------- the rig and the candidates


@dataclasses.dataclass(frozen=True)
class RigLimits:
    """What the rig allows, and the grid of candidate settings within it.

    **Fields** (ranges ``(lo, hi)``, natural units):
    - `pulse_width_us`: stimulation pulse widths; the largest is the maximal
      stimulation of bursts and ramps (it must saturate the muscle).
    - `angle_deg`: imposed angles (isometric trials, ramps, the sinusoid).
    - `ramp_speed_deg_per_s`: isokinetic ramp speeds (both directions); the
      upper end is also the motor's speed limit for shaped sequences.
    - `C_deg_per_Nm`, `zeta`, `f_n_hz`: the loads' compliance, damping ratio
      and natural frequency.
    - `load_angle_deg`: the angles a load trial may reach (predicted under
      every guess); candidates beyond it are dropped.
    - `n_pulse_widths`, `n_angles`, `n_speeds`, `n_C`, `n_zeta`, `n_f_n`,
      `n_load_levels`: grid points per range.
    - `durations_s`: the stimulation durations offered to trains, bursts and
      loaded trials (s).
    - `rest_s`: the rest before and after each stimulation (s); a ramp holds
      its start angle for 1 s of stimulation and its end angle for 1.5 s.
    """

    pulse_width_us: tuple[float, float] = (40.0, 230.0)
    angle_deg: tuple[float, float] = (80.0, 130.0)
    ramp_speed_deg_per_s: tuple[float, float] = (3.0, 80.0)
    C_deg_per_Nm: tuple[float, float] = (100.0, 400.0)
    zeta: tuple[float, float] = (1.0, 2.0)
    f_n_hz: tuple[float, float] = (1.0, 4.0)
    load_angle_deg: tuple[float, float] = (60.0, 160.0)
    n_pulse_widths: int = 11
    n_angles: int = 11
    n_speeds: int = 7
    n_C: int = 4
    n_zeta: int = 2
    n_f_n: int = 4
    n_load_levels: int = 4
    durations_s: tuple[float, ...] = (1.0, 2.0, 5.0)
    rest_s: float = 0.5

    def __post_init__(self):
        for name in ("pulse_width_us", "angle_deg", "ramp_speed_deg_per_s", "C_deg_per_Nm", "zeta", "f_n_hz", "load_angle_deg"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"rig limit {name}: need finite lo <= hi, got ({lo}, {hi})")
        positive = ("pulse_width_us", "ramp_speed_deg_per_s", "C_deg_per_Nm", "zeta", "f_n_hz")
        for name in positive:
            if getattr(self, name)[0] <= 0:
                raise ValueError(f"rig limit {name}: must be > 0, got {getattr(self, name)}")
        if not self.durations_s or min(self.durations_s) < 0.5:
            raise ValueError(f"durations_s: need at least one duration >= 0.5 s, got {self.durations_s}")
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0.1):
            raise ValueError(f"rest_s: need a rest of at least 0.1 s, got {self.rest_s}")


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One candidate trial: a protocol function of [`protocols`][] and its
    keyword arguments (rig settings, JSON-ready), with its trial name.

    `kind` is one of ``"isometric_train"``, ``"passive_sinusoid"``,
    ``"isokinetic_ramp"``, ``"loaded_burst"`` (a constant train against a
    load; submaximal with a smaller pulse width), ``"imposed_sequence"`` (a
    sequence shaped by [`design_sequences`][diffmuscle.design_sequences];
    its settings are the per-sample ``angle_deg`` and ``pulse_width_us``
    lists)."""

    kind: str
    name: str
    settings: dict

    def to_dict(self) -> dict:
        return {"kind": self.kind, "name": self.name, "settings": dict(self.settings)}


_KINDS = ("isometric_train", "passive_sinusoid", "isokinetic_ramp", "loaded_burst", "imposed_sequence")


def _lin(lo: float, hi: float, n: int) -> np.ndarray:
    return np.linspace(lo, hi, max(int(n), 1)) if hi > lo else np.array([lo])


def _phi_nom(reference: MuscleParams, C: float) -> float:
    """phi_nom (deg) that puts the reference's rest angle at 85 deg (docs/model.md's
    static equilibrium with the continuous load's gain C)."""
    M_p0, C_p = float(reference.passive.M_p0_Nm), float(reference.passive.C_p_deg_per_Nm)
    return _REST_ANGLE_DEG * (1.0 + C / C_p) - C * M_p0


def candidate_specs(limits: RigLimits, reference: MuscleParams) -> list[TrialSpec]:
    """The candidate library on the grid of `limits`.

    - isometric trains at `n_pulse_widths` pulse widths (and the reference's knots), at 90 deg (clipped to
      the angle range), for each duration;
    - the passive sinusoid (0.5 Hz, 30 deg or the angle range) for 5 and 10 s;
    - maximal isometric bursts at `n_angles` angles (and the reference's knots), for each duration;
    - maximal isokinetic ramps at `n_speeds` geometric speeds, shortening and
      lengthening, over 30 deg (or the angle range) from 10 deg above its low end;
    - maximal loaded bursts on the load grid, for each duration;
    - submaximal loaded trains at `n_load_levels` pulse widths inside the
      range on the stiffest and the most compliant loads of the grid (zeta 1,
      the lowest f_n), for each duration.

    `reference` sets the loads' phi_nom (rest angle 85 deg), and its
    recruitment and f_angle knots (within the ranges) join the pulse-width
    and angle grids; the settings are absolute, the same whatever the guess.
    """
    pw_lo, pw_hi = limits.pulse_width_us
    ang_lo, ang_hi = limits.angle_deg
    T = float(reference.T_sp_s)
    specs: list[TrialSpec] = []
    iso_angle = float(np.clip(90.0, ang_lo, ang_hi))
    rest = {"rest_before_s": float(limits.rest_s), "rest_after_s": float(limits.rest_s)}
    ramp_timing = {"rest_s": float(limits.rest_s), "isometric_s": 1.0, "hold_s": 1.5}
    # the reference's recruitment knots join the grid: a train at a knot informs that knot alone
    knots = np.asarray(reference.recruitment.pulse_width_us, float)
    pws = np.unique(
        np.round(np.concatenate([_lin(pw_lo, pw_hi, limits.n_pulse_widths), knots[(knots >= pw_lo) & (knots <= pw_hi)]]), 6)
    )
    for d in limits.durations_s:
        for pw in pws:
            settings = {"pulse_width_us": float(pw), "angle_deg": iso_angle, "duration_s": float(d), **rest}
            specs.append(TrialSpec("isometric_train", f"train_{pw:.0f}us_{d:g}s", settings))
    center = 0.5 * (ang_lo + ang_hi)
    amp = min(15.0, 0.5 * (ang_hi - ang_lo))
    if amp > 0:
        for d in (5.0, 10.0):
            specs.append(
                TrialSpec(
                    "passive_sinusoid", f"passive_sine_{d:g}s", {"center_deg": center, "amplitude_deg": amp, "duration_s": d}
                )
            )
    a_knots = np.asarray(reference.f_angle.angle_deg, float)
    angles = np.unique(
        np.round(np.concatenate([_lin(ang_lo, ang_hi, limits.n_angles), a_knots[(a_knots >= ang_lo) & (a_knots <= ang_hi)]]), 6)
    )
    for d in limits.durations_s:
        for ang in angles:
            settings = {"pulse_width_us": float(pw_hi), "angle_deg": float(ang), "duration_s": float(d), **rest}
            specs.append(TrialSpec("isometric_train", f"burst_{ang:.0f}deg_{d:g}s", settings))
    low = min(ang_lo + 10.0, ang_hi)
    excursion = min(30.0, ang_hi - low)
    if excursion > 0:
        s_lo, s_hi = limits.ramp_speed_deg_per_s
        speeds = np.geomspace(s_lo, s_hi, max(limits.n_speeds, 1)) if s_hi > s_lo else np.array([s_lo])
        for sign in (1.0, -1.0):
            for s in speeds:
                v = float(sign * s)
                # a whole number of samples that stays inside the range (the protocol rounds it)
                n_r = math.floor(excursion / (s * T) + 1e-9)
                if n_r < 1:
                    continue
                settings = {
                    "velocity_deg_per_s": v,
                    "low_angle_deg": low,
                    "excursion_deg": n_r * s * T,
                    "pulse_width_us": float(pw_hi),
                    **ramp_timing,
                }
                specs.append(TrialSpec("isokinetic_ramp", f"ramp_{'short' if v > 0 else 'length'}_{abs(v):.3g}dps", settings))
    loads = []
    for C in _lin(*limits.C_deg_per_Nm, limits.n_C):
        for z in _lin(*limits.zeta, limits.n_zeta):
            for f in _lin(*limits.f_n_hz, limits.n_f_n):
                loads.append(
                    {"C_deg_per_Nm": float(C), "zeta": float(z), "f_n_hz": float(f), "phi_nom_deg": _phi_nom(reference, C)}
                )

    def load_tag(spec):
        return f"C{spec['C_deg_per_Nm']:.0f}_z{spec['zeta']:.3g}_f{spec['f_n_hz']:.3g}"

    for d in limits.durations_s:
        for spec in loads:
            settings = {"load_spec": spec, "pulse_width_us": float(pw_hi), "duration_s": float(d), **rest}
            specs.append(TrialSpec("loaded_burst", f"load_burst_{load_tag(spec)}_{d:g}s", settings))
    C_lo, C_hi = limits.C_deg_per_Nm
    train_loads = {
        C: {
            "C_deg_per_Nm": C,
            "zeta": float(limits.zeta[0]),
            "f_n_hz": float(limits.f_n_hz[0]),
            "phi_nom_deg": _phi_nom(reference, C),
        }
        for C in (float(C_lo), float(C_hi))
    }
    levels = _lin(pw_lo, pw_hi, limits.n_load_levels + 2)[1:-1]
    for d in limits.durations_s:
        for spec in train_loads.values():
            for pw in levels:
                settings = {"load_spec": spec, "pulse_width_us": float(pw), "duration_s": float(d), **rest}
                specs.append(TrialSpec("loaded_burst", f"load_train_{pw:.0f}us_{load_tag(spec)}_{d:g}s", settings))
    return specs


def spec_trial(spec: TrialSpec, truth: MuscleParams, name: str | None = None) -> Trial:
    """Simulate one candidate from `truth` (noise-free), by its protocol function."""
    if spec.kind not in _KINDS:
        raise ValueError(f"trial spec {spec.name!r}: unknown kind {spec.kind!r}; choose from {', '.join(_KINDS)}")
    return getattr(protocols, spec.kind)(truth, name=name or spec.name, **spec.settings)


# --------------------------------------------------------------------------- information


def parameter_labels(guess: MuscleParams, free: Sequence[str]) -> list[str]:
    """One label per scalar of the chosen parameters, in `DESIGN_NAMES` order,
    as the fit labels them (``"f_angle.torque_Nm[2]"``, ``"recruitment.u[1]"``)."""
    out = []
    for name in DESIGN_NAMES:
        if name not in free:
            continue
        if name == "f_angle":
            out += [f"f_angle.torque_Nm[{i}]" for i in range(int(guess.f_angle.torque_Nm.shape[0]))]
        elif name == "recruitment":
            out += [f"recruitment.u[{i}]" for i in range(1, int(guess.recruitment.u.shape[0]) - 1)]
        else:
            out.append(name)
    return out


def _check_free(free: Iterable[str]) -> tuple[str, ...]:
    chosen = tuple(free)
    unknown = sorted(set(chosen) - set(DESIGN_NAMES))
    if "thr_deg_per_s" in unknown:
        raise ValueError("thr_deg_per_s cannot be designed for: the teacher-forced residual is piecewise constant in it")
    if unknown:
        raise ValueError(f"unknown design parameter(s) {', '.join(unknown)}; choose from {', '.join(DESIGN_NAMES)}")
    if not chosen:
        raise ValueError("choose at least one parameter to design for")
    return tuple(n for n in DESIGN_NAMES if n in chosen)


def parameter_vector(params: MuscleParams, free: Sequence[str]) -> jax.Array:
    """The chosen parameters of `params` as one vector (natural units,
    `parameter_labels` order; recruitment without its fixed end knots)."""
    free = _check_free(free)
    parts = []
    for name in free:
        x = jnp.reshape(_LEAF[name](params), (-1,))
        parts.append(x[1:-1] if name == "recruitment" else x)
    return jnp.concatenate(parts)


def _with_vector(params: MuscleParams, free: tuple[str, ...], theta: jax.Array) -> MuscleParams:
    i = 0
    for name in free:
        old = _LEAF[name](params)
        n = old.size - 2 if name == "recruitment" else old.size
        seg = theta[i : i + n]
        i += n
        if name == "recruitment":
            seg = jnp.concatenate([old[:1], seg, old[-1:]])
        elif old.ndim == 0:
            seg = seg[0]
        params = eqx.tree_at(_LEAF[name], params, seg)
    return params


def parameter_scales(guess: MuscleParams, free: Sequence[str]) -> np.ndarray:
    """The criterion's unit per parameter (natural units, `parameter_labels`
    order): the guess's magnitude (at least 1e-3 s/deg for h2 and 0.01 N*m for
    M_p0), ``max(f_angle)`` for the f_angle knots, 1 for recruitment u."""
    free = _check_free(free)
    out = []
    for name in free:
        x = np.atleast_1d(np.asarray(_LEAF[name](guess), float))
        if name == "f_angle":
            out += [float(np.max(x))] * x.size
        elif name == "recruitment":
            out += [1.0] * (x.size - 2)
        else:
            out.append(max(abs(float(x[0])), _SCALE_FLOOR.get(name, 0.0)))
    return np.asarray(out)


@eqx.filter_jit
def _information(params, data, free, sigma_M_Nm):
    theta = parameter_vector(params, free)

    def r_of(th):
        return residuals(_with_vector(params, free, th), data)

    J = jax.jacfwd(r_of)(theta)  # (B, N, p), N*m per natural unit (torque scale 1)
    return jnp.einsum("bnp,bnq->bpq", J, J) / sigma_M_Nm**2


def trial_information(
    guess: MuscleParams, trials: Sequence[Trial], free: Sequence[str] = DESIGN_NAMES, sigma_M_Nm: float = 0.0025
) -> np.ndarray:
    """The predicted Fisher information of each trial, ``J_b^T J_b / sigma_M^2``.

    **Arguments:**
    - `guess`: the parameters at which J is taken (a dynamic velocity factor).
    - `trials`: the trials (their angles and stimulation; torques unused).
    - `free`: names from `DESIGN_NAMES`.
    - `sigma_M_Nm`: the torque noise sd (N*m).

    **Returns:** shape `(B, p, p)`, in natural units (`parameter_labels` order).
    All trials are packed into one batch (`identify.fit.pack_experiment`), so
    this is one jitted Jacobian, not a loop over trials.
    """
    free = _check_free(free)
    if not isinstance(guess.f_velocity, Dynamic):
        raise ValueError(f"the design needs a dynamic velocity factor, not {type(guess.f_velocity).__name__}")
    if not sigma_M_Nm > 0:
        raise ValueError(f"sigma_M_Nm must be > 0, got {sigma_M_Nm}")
    data = pack_experiment(Experiment(float(guess.T_sp_s), tuple(trials)))
    data = eqx.tree_at(lambda d: d.torque_scale_Nm, data, jnp.asarray(1.0))
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if eqx.is_array(x) else x, guess)
    return np.asarray(_information(params, data, free, jnp.asarray(float(sigma_M_Nm))))


def _scaled(info: jax.Array, scales: jax.Array) -> jax.Array:
    """Information in relative units (`scales` per parameter), with a tiny ridge."""
    s = info * scales[..., :, None] * scales[..., None, :]
    p = s.shape[-1]
    return s + _RIDGE * jnp.broadcast_to(jnp.eye(p, dtype=s.dtype), s.shape)


def log_variance_ratios(info: jax.Array, scales: jax.Array) -> jax.Array:
    """``log diag(I^-1)`` in relative units: with `scales` `(G, p)` a reference
    protocol's standard errors, the log of each parameter's predicted variance
    over the reference's, per guess. `info` `(G, p, p)` natural units;
    returns `(G, p)`."""
    s = _scaled(info, scales)
    L = jnp.linalg.cholesky(s)
    eye = jnp.broadcast_to(jnp.eye(s.shape[-1], dtype=s.dtype), s.shape)
    Linv = jax.scipy.linalg.solve_triangular(L, eye, lower=True)
    # diag(s^-1)_i = sum_k (L^-1)_{ki}^2
    return jnp.log(jnp.sum(Linv**2, axis=-2))


def criterion(info: jax.Array, scales: jax.Array, kind: str = "D", sharpness: float | jax.Array = 100.0) -> jax.Array:
    """The criterion to maximise of information matrices `info` `(G, p, p)`
    (one per guess) with `scales` `(G, p)`, relative units:

    - ``"D"``: the mean over guesses of ``log det``;
    - ``"A"``: the mean over guesses of ``-trace(inverse)``;
    - ``"R"`` (minimax ratio): ``-smax(l)`` with ``l = log_variance_ratios``
      over every guess and parameter and ``smax(l) = logsumexp(b*l)/b`` the
      smooth maximum of sharpness ``b`` (`sharpness`; it exceeds the hard
      maximum by at most ``log(G*p)/b``). With `scales` the reference
      protocol's standard errors, ``exp(max l)`` is the largest ratio of a
      predicted variance to the reference's, over the parameters and the
      guesses (the worst guess of a family counts, not the average).
    """
    if kind == "R":
        lr = log_variance_ratios(info, scales)
        return -jax.nn.logsumexp(sharpness * lr) / sharpness
    s = _scaled(info, scales)
    L = jnp.linalg.cholesky(s)
    if kind == "D":
        return jnp.mean(2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1))
    if kind == "A":
        p = s.shape[-1]
        eye = jnp.broadcast_to(jnp.eye(p, dtype=s.dtype), s.shape)
        Linv = jax.scipy.linalg.solve_triangular(L, eye, lower=True)
        return -jnp.mean(jnp.sum(Linv**2, axis=(-2, -1)))
    raise ValueError(f"criterion must be D, A or R, got {kind!r}")


def _design_info(w, infos):
    # infos: (G, C, p, p); w: (C,) repetitions
    return jnp.einsum("c,gcpq->gpq", w, infos)


def sharpness_schedule(steps: int, start: float = 2.0, end: float = 100.0) -> np.ndarray:
    """The annealed sharpness of criterion R per relaxation step: geometric from
    `start` (a soft average of the log ratios: every parameter pulls) to `end`
    (close to the hard maximum), `(steps,)`."""
    return np.geomspace(start, end, max(int(steps), 1))


@eqx.filter_jit
def _relaxed(z0, infos, scales, n_samples, budget, betas, lr, kind):
    opt = optax.adam(lr)

    def weights(z):
        return budget * jax.nn.softmax(z) / n_samples

    def objective(z, beta):
        return -criterion(_design_info(weights(z), infos), scales, kind, beta)

    def body(carry, beta):
        z, state = carry
        f, g = jax.value_and_grad(objective)(z, beta)
        upd, state = opt.update(g, state, z)
        return (optax.apply_updates(z, upd), state), -f

    (z, _), history = jax.lax.scan(body, (z0, opt.init(z0)), betas)
    return weights(z), history


def relaxed_design(
    infos: np.ndarray,
    scales: np.ndarray,
    n_samples: np.ndarray,
    budget_samples: float,
    *,
    kind: str = "D",
    start: np.ndarray | None = None,
    steps: int = 1500,
    lr: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Maximise the criterion over continuous repetitions ``w_c >= 0`` with
    ``sum_c w_c*n_c = budget_samples``.

    **Arguments:** `infos` `(G, C, p, p)` (one information per guess and
    candidate), `scales` `(G, p)`, `n_samples` `(C,)`; `start` the budget
    shares to start from `(C,)` (default equal shares); `steps` Adam steps
    of rate `lr` on the logits of the shares. For ``kind="R"`` the smooth
    maximum's sharpness is annealed over the steps (`sharpness_schedule`).

    **Returns:** ``(w, history)``: the repetitions `(C,)` and the criterion
    after each step `(steps,)` (history[0] is one step from the start; for
    R each at its step's sharpness).
    """
    n_samples = np.asarray(n_samples, float)
    C = n_samples.size
    share = np.full(C, 1.0 / C) if start is None else np.asarray(start, float)
    z0 = jnp.log(jnp.maximum(jnp.asarray(share / share.sum()), 1e-12))
    betas = jnp.asarray(sharpness_schedule(steps))
    w, hist = _relaxed(
        z0, jnp.asarray(infos), jnp.asarray(scales), jnp.asarray(n_samples), jnp.asarray(float(budget_samples)),
        betas, jnp.asarray(float(lr)), kind,
    )  # fmt: skip
    return np.asarray(w), np.asarray(hist)


@eqx.filter_jit
def _criterion_of_reps(reps, infos, scales, kind):
    return criterion(_design_info(reps, infos), scales, kind)


@eqx.filter_jit
def _gains(reps, infos, scales, kind, sign=1.0):
    # the criterion with one trial more (sign 1) or fewer (sign -1) of each candidate
    eye = sign * jnp.eye(reps.shape[0], dtype=reps.dtype)
    return jax.vmap(lambda e: criterion(_design_info(reps + e, infos), scales, kind))(eye)


@eqx.filter_jit
def _exchange_values(reps, removals, infos, scales, kind):
    """The criterion after one trial of candidate ``removals[k]`` is exchanged
    for one of candidate c, `(K, C)`: one row per removal (`lax.map`, so
    memory stays one row of information matrices), each a vmap over additions."""
    base = _design_info(reps, infos)  # (G, p, p)

    def row(r):
        less = base - infos[:, r]
        return jax.vmap(lambda c: criterion(less + infos[:, c], scales, kind))(jnp.arange(reps.shape[0]))

    return jax.lax.map(row, removals)


def round_design(
    w: np.ndarray,
    infos: np.ndarray,
    scales: np.ndarray,
    n_samples: np.ndarray,
    budget_samples: int,
    *,
    kind: str = "D",
    required: np.ndarray | None = None,
    min_required: int = 0,
    max_exchanges: int = 200,
    cover: tuple[np.ndarray, float, float, float] | None = None,
) -> np.ndarray:
    """Whole repetitions from relaxed ones, within the budget.

    Floors of `w` first; then, while samples remain, the candidate with the
    largest criterion gain per sample that still fits is added. If
    `min_required` > 0, candidates marked in `required` `(C,)` are added
    first (best gain per sample) until that many are in the design.

    With `cover` ``(pulse_width_us (C,), lo, hi, max_gap_us)``, trials are
    then added (best gain per sample) until the pulse widths of the chosen
    candidates with a finite one (the submaximal trains), with `lo` and `hi`,
    leave no gap wider than `max_gap_us` that a candidate could fill (if
    the budget is spent, the trial whose loss costs the criterion least
    makes room); an exchange never opens one.

    Then exchanges (`max_exchanges` at most): while removing one trial and
    adding another (within the budget, keeping `min_required`) improves the
    criterion, the best such pair is made, and freed samples are filled
    greedily again. Why: flooring loses every candidate the relaxation gave
    less than one repetition, and for criterion R a greedy fill that only
    adds cannot take back a trial that no longer helps the worst parameter.

    **Returns:** integer repetitions `(C,)` with ``sum(reps*n_samples) <= budget_samples``.
    """
    n = np.asarray(n_samples, int)
    reps = np.floor(np.asarray(w) + 1e-9).astype(int)
    infos_j, scales_j = jnp.asarray(infos), jnp.asarray(scales)
    req = np.zeros(n.size, bool) if required is None else np.asarray(required, bool)
    while int(np.sum(reps * n)) > budget_samples:  # floats' rounding can exceed by a sample
        reps[int(np.argmax(np.where(reps > 0, n, -1)))] -= 1

    def add_best(allowed):
        left = budget_samples - int(np.sum(reps * n))
        ok = allowed & (n <= left)
        if not ok.any():
            return False
        base = float(_criterion_of_reps(jnp.asarray(reps, float), infos_j, scales_j, kind))
        g = (np.asarray(_gains(jnp.asarray(reps, float), infos_j, scales_j, kind)) - base) / n
        reps[int(np.argmax(np.where(ok, g, -np.inf)))] += 1
        return True

    if required is not None and min_required > 0:
        req = np.asarray(required, bool)
        while int(np.sum(reps[req])) < min_required and add_best(req):
            pass
    if cover is not None:
        pw_c, lo, hi, gap = np.asarray(cover[0], float), float(cover[1]), float(cover[2]), float(cover[3])
        for _ in range(10 * n.size):
            gaps = _open_gaps(pw_c, reps > 0, lo, hi, gap)
            if not gaps:
                break
            g = gaps[0]
            if not add_best((pw_c > g[0]) & (pw_c < g[1])):
                # no room: give up the trial whose loss costs the criterion least (not a covering one)
                drop = np.asarray(_gains(jnp.asarray(reps, float), infos_j, scales_j, kind, -1.0))
                can = (reps > 0) & ~np.isfinite(pw_c) & ~(req & (int(np.sum(reps[req])) <= min_required))
                if not can.any():
                    break
                reps[int(np.argmax(np.where(can, drop, -np.inf)))] -= 1
    everything = np.ones(n.size, bool)
    while add_best(everything):
        pass
    for _ in range(int(max_exchanges)):
        base = float(_criterion_of_reps(jnp.asarray(reps, float), infos_j, scales_j, kind))
        used = np.flatnonzero(reps > 0)
        # rows only for the candidates in the design, padded to a multiple of 16 (few compilations)
        removals = np.resize(used, -(-used.size // 16) * 16)
        rows = np.asarray(_exchange_values(jnp.asarray(reps, float), jnp.asarray(removals), infos_j, scales_j, kind))
        vals = np.full((n.size, n.size), -np.inf)
        vals[removals] = rows
        left = budget_samples - int(np.sum(reps * n))
        ok = (reps[:, None] > 0) & (n[None, :] - n[:, None] <= left) & ~np.eye(n.size, dtype=bool)
        if min_required > 0 and int(np.sum(reps[req])) <= min_required:
            ok &= ~req[:, None] | req[None, :]  # a required trial goes only for another
        if cover is not None:
            # a removal may not open a gap: only the last trial of a covering candidate matters
            for r in np.flatnonzero((reps == 1) & np.isfinite(pw_c)):
                before = set(_open_gaps(pw_c, reps > 0, lo, hi, gap))
                less = (reps > 0) & (np.arange(n.size) != r)
                if set(_open_gaps(pw_c, less, lo, hi, gap)) <= before:
                    continue
                for c in np.flatnonzero(ok[r]):
                    swapped = less.copy()
                    swapped[c] = True
                    ok[r, c] = set(_open_gaps(pw_c, swapped, lo, hi, gap)) <= before
        vals = np.where(ok & np.isfinite(vals), vals, -np.inf)
        r, c = np.unravel_index(int(np.argmax(vals)), vals.shape)
        if not vals[r, c] > base + 1e-9 * max(1.0, abs(base)):
            break
        reps[r] -= 1
        reps[c] += 1
        while add_best(everything):
            pass
    return reps


def _open_gaps(pw: np.ndarray, used: np.ndarray, lo: float, hi: float, gap: float) -> list[tuple[float, float]]:
    """The intervals wider than `gap` between consecutive pulse widths (us) of
    the used candidates with a finite one (`lo` and `hi` included) that some
    candidate could fill, the widest first."""
    x = np.unique(np.concatenate([[lo, hi], pw[used & np.isfinite(pw)]]))
    out = [(float(a), float(b)) for a, b in zip(x[:-1], x[1:], strict=True) if b - a > gap and np.any((pw > a) & (pw < b))]
    return sorted(out, key=lambda ab: ab[0] - ab[1])


def predicted_standard_errors(info: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """Standard errors (natural units) from an information matrix `(p, p)` (or
    a stack `(G, p, p)`): ``sqrt(diag(I^-1))``, computed on the unit-diagonal
    scaling; NaN for a parameter with a share above 1e-6 in a direction of
    (relative) eigenvalue below `rcond`, which the information does not fix."""
    info = np.asarray(info, float)
    d = np.sqrt(np.abs(np.diagonal(info, axis1=-2, axis2=-1)))
    has = d > 0
    d = np.where(has, d, 1.0)
    s = info / (d[..., :, None] * d[..., None, :])
    w, V = np.linalg.eigh(s)
    keep = w > rcond * np.maximum(np.max(w, axis=-1, keepdims=True), 1e-300)
    inv_w = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    var = np.einsum("...ik,...k,...ik->...i", V, inv_w, V) / d**2
    null_share = np.einsum("...ik,...k->...i", V**2, (~keep).astype(float))
    ok = has & (null_share < 1e-6) & (var > 0)
    return np.where(ok, np.sqrt(np.where(ok, var, 1.0)), np.nan)


# --------------------------------------------------------------------------- the design


@dataclasses.dataclass(frozen=True)
class DesignResult:
    """The outcome of [`design_protocol`][].

    **Fields:**
    - `specs`, `repetitions`: the chosen trials and how often each is run.
    - `n_samples`: the samples of the design (<= the budget); `budget_samples`.
    - `labels`: the designed-for parameters (`parameter_labels`).
    - `criterion`, `kind`: the criterion's value (relaxed start, relaxed end,
      rounded design, Methods B at the same budget; for R also
      ``max_se_ratio``, the hard maximum of `se_ratio`) and ``"D"``, ``"A"``
      or ``"R"``.
    - `predicted_se`: per label, the design's predicted standard error
      (natural units; root mean square over the guesses).
    - `methods_b_se`, `methods_b_se_at_budget`, `methods_b_n_samples`: the
      same for Methods B ([`protocols.identification_experiment`][] of each
      guess) at its own length, and scaled to the design's budget
      (``* sqrt(n_B/budget)``: the same trials run proportionally shorter).
    - `se_ratio`: per label, the largest over the guesses of the design's
      predicted standard error over Methods B's at its full length (the
      square root of what criterion R bounds; NaN where either is
      unidentified).
    - `sigma_M_Nm`: the torque noise sd used per guess; `history`: the relaxed
      criterion per step.
    - `refinement`: the growth of the library by shaped sequences
      ([`design_sequences.grow_library`][diffmuscle.design_sequences.grow_library]'s
      report: ``rounds``, ``added``, ``gain_ratio``, ``converged``), and
      ``relaxed_library`` / ``relaxed``, the relaxed criterion before and
      after it; for R also ``relaxed_max_se_ratio`` (the relaxed design's
      worst predicted SE ratio to Methods B) and
      ``budget_for_ratio_1_samples`` (the budget at which the relaxed
      design reaches ratio 1: the information scales with the budget).
      Empty without refinement rounds.
    """

    specs: tuple[TrialSpec, ...]
    repetitions: tuple[int, ...]
    n_samples: int
    budget_samples: int
    labels: tuple[str, ...]
    kind: str
    criterion: dict
    predicted_se: dict
    methods_b_se: dict
    methods_b_se_at_budget: dict
    methods_b_n_samples: int
    se_ratio: dict
    sigma_M_Nm: tuple[float, ...]
    history: np.ndarray
    refinement: dict = dataclasses.field(default_factory=dict)

    @property
    def unidentified(self) -> tuple[str, ...]:
        """The labels whose predicted standard error is not finite: the design
        (within the rig's limits) carries no information on them."""
        return tuple(k for k in self.labels if not math.isfinite(self.predicted_se[k]))

    def to_dict(self) -> dict:
        """JSON-ready summary (the `design.json` of the command); a standard
        error that is not finite is null."""

        def clean(d: dict) -> dict:
            return {k: (v if math.isfinite(v) else None) for k, v in d.items()}

        return {
            "criterion_kind": self.kind,
            "budget_samples": self.budget_samples,
            "n_samples": self.n_samples,
            "n_trials": int(sum(self.repetitions)),
            "criterion": self.criterion,
            "trials": [dict(s.to_dict(), repetitions=int(r)) for s, r in zip(self.specs, self.repetitions, strict=True)],
            "predicted_standard_errors": clean(self.predicted_se),
            "unidentified": list(self.unidentified),
            "methods_b": {
                "n_samples": self.methods_b_n_samples,
                "predicted_standard_errors": clean(self.methods_b_se),
                "predicted_standard_errors_at_budget": clean(self.methods_b_se_at_budget),
            },
            "se_ratio_to_methods_b": clean(self.se_ratio),
            "sigma_M_Nm": list(self.sigma_M_Nm),
            "refinement": clean(self.refinement),
            "not_designed_for": ["thr_deg_per_s"],
        }


def _rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=0))


def design_protocol(
    guesses: Sequence[MuscleParams],
    budget_samples: int,
    *,
    kind: str = "D",
    free: Sequence[str] = DESIGN_NAMES,
    limits: RigLimits | None = None,
    reference: MuscleParams | None = None,
    noise_torque_frac: float = 0.01,
    min_load_trials: int = 2,
    max_pulse_width_gap_us: float | None = None,
    units: str | None = None,
    steps: int = 1500,
    refine_rounds: int = 3,
    progress: Callable[[str], None] | None = None,
) -> DesignResult:
    """Choose a protocol within `limits` and `budget_samples` that maximises the
    criterion (module docstring), averaged over `guesses`.

    **Arguments:**
    - `guesses`: one parameter guess, or several (draws of
      [`truths.truth_family`][diffmuscle.truths.truth_family]: a Bayesian
      design); dynamic velocity factors with the same knot counts.
    - `budget_samples`: the most samples the protocol may take.
    - `kind`: ``"D"``, ``"A"`` or ``"R"`` (minimax ratio: the largest ratio
      of a predicted variance to Methods B's at its full length, over the
      chosen parameters and the guesses, `criterion`); `free`: names from
      `DESIGN_NAMES`.
    - `limits`: the rig ([`RigLimits`][], default its defaults).
    - `reference`: sets the loads' phi_nom (default the first guess).
    - `noise_torque_frac`: torque noise sd as a fraction of each guess's
      ``max(f_angle)`` (the `protocols` convention).
    - `min_load_trials`: load trials the rounded design keeps at least (thr).
    - `max_pulse_width_gap_us`: the widest gap the rounded design may leave
      between the pulse widths of its submaximal trains (isometric and
      loaded), the range's ends included; default 30 us with several
      guesses, none with one. Why: the recruitment knots move with the
      muscle, and a knot with no train inside its support is unidentified.
      The truth family's knots are at least 16.7 us apart, so every knot's
      support is at least 33 us wide, and with gaps of 30 us every member
      (drawn or not) has a train strictly inside each support: a family
      design is not singular on a member it was not designed for.
    - `units`: the criterion's parameter units: ``"guess"``
      (`parameter_scales`; the default for D and A) or ``"methods_b"`` (each
      parameter in units of Methods B's predicted standard error for that
      guess, so that A is the sum of the squared ratios of the design's
      standard errors to Methods B's; D does not depend on units; R is
      defined in these units only, and they are its default).
    - `steps`: Adam steps of the relaxation.
    - `refine_rounds`: rounds of library growth by shaped imposed sequences
      ([`design_sequences.grow_library`][diffmuscle.design_sequences.grow_library]:
      the candidates with the largest gain per sample at the relaxed optimum,
      their angle and pulse width at every sample shaped by gradient within
      the rig's limits, added while they beat the design); 0 keeps the grid.

    **Returns:** a [`DesignResult`][].

    ```python
    result = design_protocol([shipped_params()], 1200)
    result.predicted_se["a"], result.methods_b_se_at_budget["a"]
    ```
    """
    say = progress or (lambda msg: None)
    if not guesses:
        raise ValueError("design_protocol needs at least one guess")
    if not noise_torque_frac > 0:
        raise ValueError(f"noise_torque_frac must be > 0, got {noise_torque_frac}")
    free = _check_free(free)
    if kind not in ("D", "A", "R"):
        raise ValueError(f"criterion must be D, A or R, got {kind!r}")
    units = units or ("methods_b" if kind == "R" else "guess")
    if units not in ("guess", "methods_b"):
        raise ValueError(f"units must be guess or methods_b, got {units!r}")
    if kind == "R" and units != "methods_b":
        raise ValueError("criterion R compares with Methods B: its units are methods_b")
    limits = limits or RigLimits()
    reference = reference or guesses[0]
    specs = candidate_specs(limits, reference)
    say(f"{len(specs)} candidate trials on the rig's grid, {len(guesses)} guess(es)")

    infos, scales, sig, keep = [], [], [], np.ones(len(specs), bool)
    mb_infos, n_b = [], None
    lo, hi = limits.load_angle_deg
    trials_per_guess = []
    for g in guesses:
        # setup, once per guess: each candidate is one jitted simulation (the protocols' own)
        trials = []
        for i, s in enumerate(specs):
            try:
                with warnings.catch_warnings():
                    # the plant's warning for h2 < 0: the angle range below decides whether the load ran away
                    warnings.simplefilter("ignore", StabilityWarning)
                    t = spec_trial(s, g)
            except ValueError:  # the continuous plant diverged
                keep[i] = False
                t = None
            if t is not None and t.protocol == "load":
                ang = t.angle_deg
                if not (np.all(np.isfinite(ang)) and ang.min() >= lo and ang.max() <= hi):
                    keep[i] = False
            trials.append(t)
        trials_per_guess.append(trials)
    if not keep.any():
        raise ValueError("no candidate trial stays within the rig's limits")
    specs = [s for s, k in zip(specs, keep, strict=True) if k]
    n_samples = None
    for g, trials in zip(guesses, trials_per_guess, strict=True):
        trials = [t for t, k in zip(trials, keep, strict=True) if k]
        sigma = noise_torque_frac * protocols.max_isometric_torque_Nm(g)
        infos.append(trial_information(g, trials, free, sigma))
        sig.append(sigma)
        n_samples = np.array([t.n_samples for t in trials])
        mb = protocols.identification_experiment(g)
        mb_infos.append(trial_information(g, mb.trials, free, sigma).sum(axis=0))
        n_b = sum(t.n_samples for t in mb.trials)
        if units == "guess":
            scales.append(parameter_scales(g, free))
        else:
            se_b = predicted_standard_errors(mb_infos[-1])
            if not np.all(np.isfinite(se_b)):
                raise ValueError("Methods B does not identify every chosen parameter of a guess: use units='guess'")
            scales.append(se_b)
    say("information of every candidate computed")
    infos, scales, mb_infos = np.stack(infos), np.stack(scales), np.stack(mb_infos)
    if budget_samples < int(n_samples.min()):
        raise ValueError(f"budget of {budget_samples} samples is below the shortest candidate trial ({int(n_samples.min())})")

    w, hist = relaxed_design(infos, scales, n_samples, budget_samples, kind=kind, steps=steps)
    say(f"relaxed criterion {hist[0]:.4g} -> {hist[-1]:.4g} ({kind})")
    refinement: dict = {}
    if refine_rounds > 0:
        from . import design_sequences

        relaxed_library = float(_criterion_of_reps(jnp.asarray(w), infos, scales, kind))
        seed_trials = [t for t, k in zip(trials_per_guess[0], keep, strict=True) if k]
        specs, infos, n_samples, w, refinement = design_sequences.grow_library(
            guesses, specs, seed_trials, infos, n_samples, w, scales, sig, limits, float(budget_samples), free=free,
            kind=kind, rounds=refine_rounds, steps=steps, progress=say,
        )  # fmt: skip
        refinement["relaxed_library"] = relaxed_library
        refinement["relaxed"] = float(_criterion_of_reps(jnp.asarray(w), infos, scales, kind))
        if kind == "R":
            lr = np.asarray(log_variance_ratios(_design_info(jnp.asarray(w), jnp.asarray(infos)), jnp.asarray(scales)))
            refinement["relaxed_max_se_ratio"] = float(np.exp(0.5 * np.max(lr)))
            refinement["budget_for_ratio_1_samples"] = float(budget_samples * np.exp(np.max(lr)))
        say(
            f"library grown by {refinement['added']} shaped sequence(s) in {refinement['rounds']} round(s): relaxed "
            f"criterion {relaxed_library:.4g} -> {refinement['relaxed']:.4g}"
        )
    is_load = np.array([s.kind == "loaded_burst" for s in specs])
    gap = (30.0 if len(guesses) > 1 else math.inf) if max_pulse_width_gap_us is None else float(max_pulse_width_gap_us)
    cover = None
    if math.isfinite(gap):
        pw_top = float(limits.pulse_width_us[1])
        # a shaped sequence has no single pulse width: it does not count as covering a gap
        pw = np.array(
            [np.nan if s.kind == "imposed_sequence" else float(s.settings.get("pulse_width_us", np.nan)) for s in specs]
        )
        is_sub = np.array([s.kind in ("isometric_train", "loaded_burst") for s in specs]) & (pw < pw_top)
        cover = (np.where(is_sub, pw, np.nan), float(limits.pulse_width_us[0]), pw_top, gap)
    reps = round_design(
        w, infos, scales, n_samples, int(budget_samples), kind=kind, required=is_load, min_required=min_load_trials,
        cover=cover,
    )  # fmt: skip
    used = reps > 0
    info_design = np.einsum("c,gcpq->gpq", reps.astype(float), infos)
    labels = parameter_labels(guesses[0], free)
    se_each, se_b_each = predicted_standard_errors(info_design), predicted_standard_errors(mb_infos)
    se, se_b = _rms(se_each), _rms(se_b_each)
    worst_ratio = np.max(se_each / se_b_each, axis=0)  # NaN where either is unidentified
    ratio = math.sqrt(n_b / budget_samples)
    crit = {
        "relaxed_start": float(_criterion_of_reps(jnp.asarray(budget_samples / n_samples.size / n_samples), infos, scales, kind)),
        "relaxed": float(hist[-1]),
        "rounded": float(_criterion_of_reps(jnp.asarray(reps, float), infos, scales, kind)),
        "methods_b_at_budget": float(criterion(jnp.asarray(mb_infos * budget_samples / n_b), jnp.asarray(scales), kind)),
    }
    if kind == "R":
        crit["max_se_ratio"] = float(np.nanmax(worst_ratio)) if np.all(np.isfinite(worst_ratio)) else math.inf
    say(f"rounded: {int(reps.sum())} trials, {int(np.sum(reps * n_samples))} samples, criterion {crit['rounded']:.4g}")
    return DesignResult(
        specs=tuple(s for s, u in zip(specs, used, strict=True) if u),
        repetitions=tuple(int(r) for r in reps[used]),
        n_samples=int(np.sum(reps * n_samples)),
        budget_samples=int(budget_samples),
        labels=tuple(labels),
        kind=kind,
        criterion=crit,
        predicted_se=dict(zip(labels, map(float, se), strict=True)),
        methods_b_se=dict(zip(labels, map(float, se_b), strict=True)),
        methods_b_se_at_budget=dict(zip(labels, map(float, se_b * ratio), strict=True)),
        methods_b_n_samples=int(n_b),
        se_ratio=dict(zip(labels, map(float, worst_ratio), strict=True)),
        sigma_M_Nm=tuple(float(s) for s in sig),
        history=hist,
        refinement=refinement,
    )


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x))


_LOAD_KEYS = ("C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg")


def specs_from_dict(summary: dict, source: str = "design.json", truth: MuscleParams | None = None) -> list[tuple[TrialSpec, int]]:
    """The ``(spec, repetitions)`` pairs of a design summary (`DesignResult.to_dict`,
    the command's design.json), checked: known kinds, the protocol
    function's own setting names (its required ones present) with finite
    numbers, loads as an experiment.json's reader checks them
    (`io.validate_load`: C at least 1e-3 deg/(N*m), zeta and f_n in (0, 1e3]),
    whole repetitions >= 0, distinct names.

    With `truth` (the parameter set it will be simulated from), every trial
    is also built as its protocol builds it, without simulating it
    ([`protocols.protocol_inputs`][diffmuscle.protocols.protocol_inputs]):
    durations >= 0 s, 3 to `io.MAX_TRIAL_SAMPLES` samples at the truth's
    T_sp, pulse widths and imposed angles within what an experiment file
    may hold. So a design that passes is one synth can write and read back.

    **Raises:** `ValueError` naming `source`, the trial and the field.
    """
    import inspect

    from .io import _Where, validate_load

    trials = summary.get("trials") if isinstance(summary, dict) else None
    if not isinstance(trials, list) or not trials:
        raise ValueError(f"{source}: trials: expected a non-empty list of designed trials")
    out, names = [], set()
    for i, t in enumerate(trials):
        where = f"{source}: trials[{i}]"
        if not isinstance(t, dict) or not {"kind", "name", "settings", "repetitions"} <= set(t):
            raise ValueError(f"{where}: expected an object with kind, name, settings and repetitions")
        kind, name, settings, reps = t["kind"], t["name"], t["settings"], t["repetitions"]
        if kind not in _KINDS:
            raise ValueError(f"{where}.kind: must be one of {', '.join(_KINDS)}, got {str(kind)[:40]!r}")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,100}", name) or name in names:
            raise ValueError(f"{where}.name: must be a distinct plain name (letters, digits, _ . -), got {str(name)[:40]!r}")
        names.add(name)
        where = f"{source}: trials[{i}] ({name})"
        if not (isinstance(reps, int) and not isinstance(reps, bool) and 0 <= reps <= 1000):
            raise ValueError(f"{where}.repetitions: must be a whole number from 0 to 1000, got {str(reps)[:40]!r}")
        parameters = inspect.signature(getattr(protocols, kind)).parameters
        allowed = set(parameters) - {"truth", "name", "n_sub", "torque_source"}
        if not isinstance(settings, dict) or not set(settings) <= allowed:
            extra = sorted(set(settings) - allowed) if isinstance(settings, dict) else ["(not an object)"]
            raise ValueError(f"{where}.settings: unknown setting(s) {extra} for {kind}; allowed: {sorted(allowed)}")
        if kind == "imposed_sequence":
            _check_sequence(settings, where)
        else:
            missing = sorted(k for k in allowed if parameters[k].default is inspect.Parameter.empty and k not in settings)
            if missing:
                raise ValueError(f"{where}.settings: missing setting(s) {missing} for {kind}")
            for key, value in settings.items():
                if key == "load_spec":
                    if not (isinstance(value, dict) and set(value) == set(_LOAD_KEYS)):
                        raise ValueError(f"{where}.settings.load_spec: expected an object of {', '.join(_LOAD_KEYS)}")
                    # the experiment reader's own check of the load this trial will be written with
                    validate_load(value, _Where(source), f"trials[{i}] ({name}).settings.load_spec")
                elif not _finite(value):
                    raise ValueError(f"{where}.settings.{key}: must be a finite number, got {str(value)[:40]!r}")
        if truth is not None:
            try:
                protocols.protocol_inputs(kind, truth, name, settings)
            except protocols.SettingError as e:
                raise ValueError(f"{where}.settings.{e.setting}: {e.reason}") from None
        out.append((TrialSpec(kind, name, dict(settings)), reps))
    return out


_MAX_SEQUENCE = 100_000


def _check_sequence(settings: dict, where: str) -> None:
    """An imposed sequence's settings: angle_deg and pulse_width_us, lists of
    one length (`MIN_SAMPLES`, 3, to 100,000) of finite numbers that an
    experiment file may hold (`io.first_outside`: angles within +-1e4 deg,
    pulse widths in [0, 1e5] us)."""
    from .io import first_outside, outside_text

    if set(settings) != {"angle_deg", "pulse_width_us"}:
        raise ValueError(f"{where}.settings: an imposed_sequence needs exactly angle_deg and pulse_width_us lists")
    n = None
    for key in ("angle_deg", "pulse_width_us"):
        x = settings[key]
        if not isinstance(x, list) or not MIN_SAMPLES <= len(x) <= _MAX_SEQUENCE:
            raise ValueError(f"{where}.settings.{key}: expected a list of {MIN_SAMPLES} to {_MAX_SEQUENCE} numbers")
        bad = next((i for i, v in enumerate(x) if not _finite(v)), None)
        if bad is not None:
            raise ValueError(f"{where}.settings.{key}[{bad}]: must be a finite number, got {str(x[bad])[:40]!r}")
        r = first_outside(key, x)
        if r is not None:
            raise ValueError(f"{where}.settings.{key}[{r}]: {float(x[r]):g} is {outside_text(key)}")
        if n is not None and len(x) != n:
            raise ValueError(f"{where}.settings: angle_deg and pulse_width_us differ in length ({n} and {len(x)})")
        n = len(x)


def design_experiment(
    result: DesignResult | dict,
    truth: MuscleParams,
    *,
    noise_angle_deg: float = 0.0,
    noise_torque_frac: float = 0.0,
    seed: int = 0,
) -> Experiment:
    """The designed protocol simulated from `truth`, every repetition a trial
    of its own (``NAME``, ``NAME_r2``, ...), with the noise of
    [`protocols.add_noise`][] (sd `noise_angle_deg` on load-trial angles,
    ``noise_torque_frac*max(f_angle)`` on torques, from
    ``numpy.random.default_rng(seed)``).

    `result` may be a `DesignResult` or its `to_dict()` (a design.json,
    checked by `specs_from_dict`). A setting the protocol refuses (a ramp
    without velocity, a diverging load) raises `ValueError`.
    """
    if isinstance(result, DesignResult):
        pairs = list(zip(result.specs, result.repetitions, strict=True))
    else:
        pairs = specs_from_dict(result, truth=truth)
    trials = []
    for spec, reps in pairs:
        for r in range(reps):
            trials.append(spec_trial(spec, truth, name=spec.name if r == 0 else f"{spec.name}_r{r + 1}"))
    if noise_angle_deg > 0 or noise_torque_frac > 0:
        rng = np.random.default_rng(seed)
        sd = noise_torque_frac * protocols.max_isometric_torque_Nm(truth)
        trials = [protocols.add_noise(t, rng, noise_angle_deg, sd) for t in trials]
    return Experiment(float(truth.T_sp_s), tuple(trials))
