"""Synthetic experiments with a known truth: the paper's identification
protocol (Methods B) as plain functions, each returning one
[`Trial`][diffmuscle.experiment.Trial] simulated from a parameter set.

Every trial has NumPy arrays sampled at ``t_s = k*T_sp`` and its stimulation
as pulse widths (0 us = no stimulation, below any threshold). Protocols:

- [`isometric_train`][]: constant pulse width at a fixed angle (recruitment curve).
- [`passive_sinusoid`][]: imposed 0.5 Hz sinusoid over 30 deg, no stimulation (passive torque).
- [`isometric_burst`][]: maximal stimulation at a fixed angle (f_angle, eq. 16).
- [`isokinetic_ramp`][]: 2 s isometric maximal stimulation, then a constant
  velocity ramp and an isometric hold, still maximally stimulated (f_velocity, tau).
- [`loaded_burst`][]: maximal burst against a load (f_velocity and a, eq. 18).
- [`loaded_train`][]: constant submaximal train against a load (f_angle, eq. 17).
- [`imposed_sequence`][]: any imposed angle and pulse-width sequence (a
  designed trial, `design_sequences`).

[`identification_experiment`][] assembles the full set with optional noise.

**Load trials and teacher forcing.** The recorded angle of a load trial comes
from the physical plant (`ContinuousPlant(n_sub)`); the recorded torque is,
by default (``torque_source="model"``), the model's torque computed from that
recorded angle exactly as in the imposed protocol (`simulate_imposed`). The
identification uses teacher forcing (docs/model.md, "Two plants, and
why"), so with this choice the teacher-forced model class contains the
truth and a noise-free fit can recover it exactly. ``torque_source="plant"``
records the continuous plant's own torque instead (its velocity factor sees
the last substep's velocity, not the difference quotient (4)): a structural
error between data and model, for robustness studies. The trial's `plant` is
recorded as ``{"kind": "continuous", "n_sub": n_sub}``.

**Noise** (see [`add_noise`][]): Gaussian, sd `noise_angle_deg` on the
recorded angles of load trials only (imposed and isometric angles are set by
a motor and recorded exactly: a choice, since the paper does not say), and sd
``noise_torque_frac * max(f_angle)`` (the maximal isometric active torque) on
every torque sample. The torque noise is added to the torque of the true
angle: the sensors measure independently.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import jax
import numpy as np

from ._dtypes import as_array
from .experiment import Experiment, Trial, load_from_spec
from .params import MuscleParams
from .plant import ContinuousPlant
from .simulate import simulate_imposed, simulate_load

__all__ = [
    "PAPER_LOADS",
    "isometric_train",
    "passive_sinusoid",
    "isometric_burst",
    "isokinetic_ramp",
    "loaded_burst",
    "loaded_train",
    "imposed_sequence",
    "add_noise",
    "max_isometric_torque_Nm",
    "identification_experiment",
]

TorqueSource = Literal["model", "plant"]

# Table I-A of the paper: C 100-400 deg/(N*m), zeta 1 or 2, f_n 1-4 Hz.
# phi_nom_deg = 85*(1 + C/C_p) - C*M_p0 with cat_soleus_default's passive
# (M_p0 0.034 N*m, C_p 2000 deg/(N*m)): the rest angle is 85 deg, just above
# f_angle's first knot (80 deg), so a maximal contraction sweeps the knots.
# The first load is the one the loaded trains use by default (a medium
# compliance, so 5 recruitment levels spread their steady angles over the knots).
PAPER_LOADS: list[dict] = [
    {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 86.7},
    {"C_deg_per_Nm": 100.0, "zeta": 1.0, "f_n_hz": 1.0, "phi_nom_deg": 85.85},
    {"C_deg_per_Nm": 100.0, "zeta": 2.0, "f_n_hz": 4.0, "phi_nom_deg": 85.85},
    {"C_deg_per_Nm": 200.0, "zeta": 2.0, "f_n_hz": 1.0, "phi_nom_deg": 86.7},
    {"C_deg_per_Nm": 300.0, "zeta": 1.0, "f_n_hz": 3.0, "phi_nom_deg": 87.55},
    {"C_deg_per_Nm": 400.0, "zeta": 1.0, "f_n_hz": 4.0, "phi_nom_deg": 88.4},
    {"C_deg_per_Nm": 400.0, "zeta": 2.0, "f_n_hz": 2.0, "phi_nom_deg": 88.4},
]

# Shortening (> 0) and lengthening (< 0) ramp velocities, deg/s: two below a
# threshold near 8 deg/s, several above, two lengthening.
DEFAULT_RAMP_VELOCITIES = (-40.0, -10.0, 3.0, 6.0, 12.0, 20.0, 40.0, 80.0)
DEFAULT_U_LEVELS = (0.15, 0.3, 0.5, 0.7, 0.85)

# Inputs are padded to a multiple of this many samples before simulating so
# that trials of slightly different lengths share one compiled scan (the
# simulation is causal, so the padding never changes the kept samples).
_BUCKET = 64


# --------------------------------------------------------------------------- helpers


def _n(seconds: float, T_sp: float) -> int:
    return int(round(seconds / T_sp))


def _T(truth: MuscleParams) -> float:
    return float(truth.T_sp_s)


def _threshold_us(truth: MuscleParams) -> float:
    return float(np.asarray(truth.recruitment.pulse_width_us)[0])  # read on the host: no indexing program


def _saturation_us(truth: MuscleParams) -> float:
    return float(np.asarray(truth.recruitment.pulse_width_us)[-1])


def _padded(x: np.ndarray, fill: float) -> np.ndarray:
    n = x.shape[0]
    m = _BUCKET * math.ceil(n / _BUCKET)
    return np.concatenate([x, np.full(m - n, fill)])


# The truth's recruitment curve at host pulse widths, and its inverse, each one compiled program:
# evaluated eagerly, its hinges compiled some fifteen small ones (one per operation and shape).
@jax.jit
def _recruitment_u(recruitment, pulse_width_us):
    return recruitment(pulse_width_us)


@jax.jit
def _recruitment_pw(recruitment, u):
    return recruitment.inverse(u)


def _imposed_torque(truth: MuscleParams, angle_deg: np.ndarray, pulse_width_us: np.ndarray) -> np.ndarray:
    """Torque (N*m) of the imposed protocol for given angles and pulse widths."""
    n = angle_deg.shape[0]
    ang = _padded(angle_deg, angle_deg[-1])
    u = _recruitment_u(truth.recruitment, as_array(_padded(pulse_width_us, 0.0)))
    out = simulate_imposed(truth, as_array(ang), u)
    return np.asarray(out.torque_Nm, dtype=float)[:n]


def _trial(name: str, protocol: str, T_sp: float, angle, torque, pw, load=None, plant=None) -> Trial:
    n = angle.shape[0]
    return Trial(
        name=name,
        protocol=protocol,
        file=f"{name}.csv",
        t_s=np.arange(n) * T_sp,
        angle_deg=np.asarray(angle, dtype=float),
        torque_Nm=np.asarray(torque, dtype=float),
        pulse_width_us=np.asarray(pw, dtype=float),
        load=load,
        plant=plant,
    )


def _stimulus(T_sp: float, pulse_width_us: float, rest_before_s: float, on_s: float, rest_after_s: float) -> np.ndarray:
    n0, n1, n2 = _n(rest_before_s, T_sp), _n(on_s, T_sp), _n(rest_after_s, T_sp)
    if n1 < 1:
        raise ValueError(f"stimulation of {on_s} s is shorter than one stimulus period ({T_sp} s)")
    return np.concatenate([np.zeros(n0), np.full(n1, float(pulse_width_us)), np.zeros(n2)])


def _fmt_num(x: float) -> str:
    return f"{abs(x):g}".replace(".", "p")


# --------------------------------------------------------------------------- protocols


def isometric_train(
    truth: MuscleParams,
    pulse_width_us: float,
    angle_deg: float = 90.0,
    *,
    rest_before_s: float = 1.0,
    duration_s: float = 5.0,
    rest_after_s: float = 1.0,
    name: str | None = None,
) -> Trial:
    """A constant stimulation train at a fixed angle (Methods B step 1).

    **Arguments:**
    - `truth`: the parameter set that produces the data.
    - `pulse_width_us`: the train's pulse width (us).
    - `angle_deg`: the fixed joint angle (deg).
    - `rest_before_s`, `duration_s`, `rest_after_s`: rest, stimulation and rest (s).

    **Returns:** an isometric [`Trial`][] of ``N = round((rest_before_s +
    duration_s + rest_after_s)/T_sp)`` samples (70 by default at T_sp = 0.1 s).

    ```python
    trial = isometric_train(shipped_params(), 125.0)
    trial.torque_Nm[55]   # u(125 us)*f_angle(90) + M_p0 - 90/C_p
    ```
    """
    T = _T(truth)
    pw = _stimulus(T, pulse_width_us, rest_before_s, duration_s, rest_after_s)
    angle = np.full(pw.shape, float(angle_deg))
    name = name or f"iso_train_{int(round(pulse_width_us)):03d}us"
    return _trial(name, "isometric", T, angle, _imposed_torque(truth, angle, pw), pw)


def passive_sinusoid(
    truth: MuscleParams,
    *,
    center_deg: float | None = None,
    amplitude_deg: float = 15.0,
    frequency_hz: float = 0.5,
    duration_s: float = 10.0,
    name: str = "passive_sine",
) -> Trial:
    """An imposed sinusoid without stimulation (Methods B step 3: passive torque).

    ``angle_k = center + amplitude*sin(2*pi*f*t_k)``: by default 0.5 Hz over
    30 deg (amplitude 15 deg) for 5 periods (10 s), centred on the middle of the
    truth's f_angle knots (105 deg for cat_soleus_default).

    **Returns:** an imposed [`Trial`][]; its torque is exactly
    ``M_p0 - angle/C_p`` (no activation).
    """
    T = _T(truth)
    if center_deg is None:
        knots = np.asarray(truth.f_angle.angle_deg)
        center_deg = 0.5 * float(knots[0] + knots[-1])
    n = _n(duration_s, T)
    t = np.arange(n) * T
    angle = center_deg + amplitude_deg * np.sin(2.0 * np.pi * frequency_hz * t)
    pw = np.zeros(n)
    return _trial(name, "imposed", T, angle, _imposed_torque(truth, angle, pw), pw)


def isometric_burst(
    truth: MuscleParams,
    angle_deg: float,
    *,
    pulse_width_us: float | None = None,
    rest_before_s: float = 1.0,
    duration_s: float = 5.0,
    rest_after_s: float = 1.0,
    name: str | None = None,
) -> Trial:
    """A maximal isometric burst at `angle_deg` (Methods B step 4, eq. 16).

    `pulse_width_us` defaults to the truth's saturation (last recruitment
    knot), so u = 1. The steady torque minus the rest torque is f_angle(angle).
    """
    pw_max = _saturation_us(truth) if pulse_width_us is None else float(pulse_width_us)
    name = name or f"iso_burst_{_fmt_num(angle_deg)}deg"
    return isometric_train(
        truth, pw_max, angle_deg, rest_before_s=rest_before_s, duration_s=duration_s, rest_after_s=rest_after_s, name=name
    )


def isokinetic_ramp(
    truth: MuscleParams,
    velocity_deg_per_s: float,
    *,
    low_angle_deg: float = 90.0,
    excursion_deg: float = 30.0,
    max_ramp_s: float = 3.0,
    rest_s: float = 0.5,
    isometric_s: float = 2.0,
    hold_s: float = 2.0,
    pulse_width_us: float | None = None,
    name: str | None = None,
) -> Trial:
    """An imposed isokinetic ramp during maximal stimulation (Methods B steps 5-8).

    Rest `rest_s`; maximal stimulation starts and the angle is held for
    `isometric_s` (2 s: the activation reaches its steady state); the angle
    then moves at `velocity_deg_per_s` for ``n_r = round(excursion/(|v|*T_sp))``
    samples (at most `max_ramp_s`), then is held for `hold_s` with the
    stimulation still on (the slow rise of torque gives tau), then rest
    `rest_s`. Shortening ramps (v > 0) run up from `low_angle_deg`,
    lengthening ramps (v < 0) run down to it, so both cover the same angles.

    **Returns:** an imposed [`Trial`][]; the ramp samples have velocity (4)
    exactly `velocity_deg_per_s`.
    """
    if velocity_deg_per_s == 0:
        raise ValueError("an isokinetic ramp needs a nonzero velocity")
    T = _T(truth)
    v = float(velocity_deg_per_s)
    n_r = max(1, min(int(round(excursion_deg / (abs(v) * T))), _n(max_ramp_s, T)))
    n_rest, n_iso, n_hold = _n(rest_s, T), _n(isometric_s, T), _n(hold_s, T)
    start = low_angle_deg if v > 0 else low_angle_deg + n_r * abs(v) * T
    ramp = start + v * T * np.arange(1, n_r + 1)
    angle = np.concatenate([np.full(n_rest + n_iso, start), ramp, np.full(n_hold + n_rest, ramp[-1])])
    pw_max = _saturation_us(truth) if pulse_width_us is None else float(pulse_width_us)
    pw = np.concatenate([np.zeros(n_rest), np.full(n_iso + n_r + n_hold, pw_max), np.zeros(n_rest)])
    name = name or f"ramp_{'short' if v > 0 else 'length'}_{_fmt_num(v)}dps"
    return _trial(name, "imposed", T, angle, _imposed_torque(truth, angle, pw), pw)


def _loaded(truth, load_spec, pw, n_sub, torque_source, name) -> Trial:
    T = _T(truth)
    n = pw.shape[0]
    load = load_from_spec(load_spec)
    plant = ContinuousPlant(int(n_sub))
    u = _recruitment_u(truth.recruitment, as_array(_padded(pw, 0.0)))
    out = simulate_load(truth, load, u, plant)
    angle = np.asarray(out.angle_deg, dtype=float)[:n]
    if not np.all(np.isfinite(angle)):
        raise ValueError(f"trial {name!r}: the continuous plant diverged (non-finite angle)")
    if torque_source == "model":
        torque = _imposed_torque(truth, angle, pw)
    elif torque_source == "plant":
        torque = np.asarray(out.torque_Nm, dtype=float)[:n]
    else:
        raise ValueError(f"torque_source must be 'model' or 'plant', got {torque_source!r}")
    return _trial(name, "load", T, angle, torque, pw, load=load, plant=plant)


def _load_name(load_spec: dict) -> str:
    if "zeta" in load_spec:
        return f"C{_fmt_num(load_spec['C_deg_per_Nm'])}_z{_fmt_num(load_spec['zeta'])}_f{_fmt_num(load_spec['f_n_hz'])}"
    return f"C{_fmt_num(load_spec['C_deg_per_Nm'])}"


def loaded_burst(
    truth: MuscleParams,
    load_spec: dict,
    *,
    pulse_width_us: float | None = None,
    rest_before_s: float = 1.0,
    duration_s: float = 5.0,
    rest_after_s: float = 1.5,
    n_sub: int = 10,
    torque_source: TorqueSource = "model",
    name: str | None = None,
) -> Trial:
    """A maximal burst against a load (Methods B steps 5-7, eq. 18).

    **Arguments:**
    - `load_spec`: an experiment.json load object with (C, zeta, f_n, phi_nom)
      or (I, B, C, phi_nom) (the continuous plant needs one of these).
    - `n_sub`: continuous-plant substeps per stimulus period.
    - `torque_source`: ``"model"`` (teacher-forced model torque from the
      recorded angle, the default) or ``"plant"`` (see the module docstring).

    **Returns:** a load [`Trial`][] with ``plant = {"kind": "continuous", "n_sub": n_sub}``.
    """
    T = _T(truth)
    pw_max = _saturation_us(truth) if pulse_width_us is None else float(pulse_width_us)
    pw = _stimulus(T, pw_max, rest_before_s, duration_s, rest_after_s)
    return _loaded(truth, load_spec, pw, n_sub, torque_source, name or f"load_burst_{_load_name(load_spec)}")


def loaded_train(
    truth: MuscleParams,
    load_spec: dict,
    u_level: float,
    *,
    rest_before_s: float = 1.0,
    duration_s: float = 5.0,
    rest_after_s: float = 1.0,
    n_sub: int = 10,
    torque_source: TorqueSource = "model",
    name: str | None = None,
) -> Trial:
    """A constant submaximal train against a load (Methods B step 4, eq. 17).

    The pulse width is ``truth.recruitment.inverse(u_level)``, so the truth's
    recruitment is `u_level` during the train. Other arguments as
    [`loaded_burst`][].
    """
    if not 0.0 < u_level <= 1.0:
        raise ValueError(f"u_level must lie in (0, 1], got {u_level}")
    T = _T(truth)
    pw_level = float(_recruitment_pw(truth.recruitment, as_array(u_level)))
    pw = _stimulus(T, pw_level, rest_before_s, duration_s, rest_after_s)
    name = name or f"load_train_u{int(round(100 * u_level)):03d}_{_load_name(load_spec)}"
    return _loaded(truth, load_spec, pw, n_sub, torque_source, name)


def imposed_sequence(
    truth: MuscleParams,
    angle_deg: Sequence[float],
    pulse_width_us: Sequence[float],
    *,
    name: str = "sequence",
) -> Trial:
    """An imposed trial with a given angle and pulse-width sequence, one value
    per sample (deg, us; 0 us = no stimulation): what a motor and a
    stimulator can play, such as a trial shaped by
    [`design_sequences.refine_sequences`][diffmuscle.design_sequences.refine_sequences].

    **Returns:** an imposed [`Trial`][] of ``len(angle_deg)`` samples, its
    torque the model's (`simulate_imposed`) from rest.

    **Raises:** `ValueError` for sequences of different lengths, shorter than
    3 samples, not finite, or with negative pulse widths.
    """
    angle = np.asarray(angle_deg, dtype=float)
    pw = np.asarray(pulse_width_us, dtype=float)
    if angle.ndim != 1 or pw.shape != angle.shape or angle.size < 3:
        raise ValueError(
            f"trial {name!r}: angle_deg and pulse_width_us must be 1-d sequences of one length >= 3, "
            f"got shapes {angle.shape} and {pw.shape}"
        )
    if not (np.all(np.isfinite(angle)) and np.all(np.isfinite(pw))):
        raise ValueError(f"trial {name!r}: angle_deg and pulse_width_us must be finite")
    if np.any(pw < 0):
        raise ValueError(f"trial {name!r}: pulse widths must be >= 0 us")
    T = _T(truth)
    return _trial(name, "imposed", T, angle, _imposed_torque(truth, angle, pw), pw)


# --------------------------------------------------------------------------- noise and the full set


def max_isometric_torque_Nm(truth: MuscleParams) -> float:
    """The maximal isometric active torque ``max(f_angle)`` (N*m): the scale of the torque noise."""
    return float(np.max(np.asarray(truth.f_angle.torque_Nm)))


def add_noise(trial: Trial, rng: np.random.Generator, angle_sd_deg: float, torque_sd_Nm: float) -> Trial:
    """Gaussian measurement noise: sd `angle_sd_deg` on the angles of a load
    trial (imposed angles stay exact), sd `torque_sd_Nm` on every torque.

    Draws, in this order, the angle noise (load trials, if its sd > 0) and the
    torque noise (if its sd > 0) from `rng`, so a seed fixes the whole set.
    """
    angle, torque = trial.angle_deg, trial.torque_Nm
    if trial.protocol == "load" and angle_sd_deg > 0:
        angle = angle + rng.normal(0.0, angle_sd_deg, angle.shape)
    if torque_sd_Nm > 0:
        torque = torque + rng.normal(0.0, torque_sd_Nm, torque.shape)
    return trial.replace(angle_deg=angle, torque_Nm=torque)


def identification_experiment(
    truth: MuscleParams,
    *,
    noise_angle_deg: float = 0.0,
    noise_torque_frac: float = 0.0,
    seed: int = 0,
    loads: Sequence[dict] = PAPER_LOADS,
    n_sub: int = 10,
    torque_source: TorqueSource = "model",
    train_pulse_widths_us: Sequence[float] | None = None,
    burst_angles_deg: Sequence[float] | None = None,
    ramp_velocities_deg_per_s: Sequence[float] = DEFAULT_RAMP_VELOCITIES,
    u_levels: Sequence[float] = DEFAULT_U_LEVELS,
    train_load: dict | None = None,
    progress: Callable[[str], None] | None = None,
) -> Experiment:
    """The full Methods B identification set, simulated from `truth`.

    Trials, in order:
    1. isometric trains at 7 pulse widths from threshold to saturation
       (`train_pulse_widths_us`, default ``linspace`` over the truth's first
       and last recruitment knots) at 90 deg;
    2. the passive sinusoid (0.5 Hz over 30 deg);
    3. maximal isometric bursts at 6 angles over 50 deg (`burst_angles_deg`,
       default from the truth's first f_angle knot in steps of 10 deg);
    4. isokinetic ramps at `ramp_velocities_deg_per_s`, shortening and lengthening;
    5. maximal loaded bursts, one per load of `loads` (default [`PAPER_LOADS`][]);
    6. loaded trains at the recruitment levels `u_levels` (5 by default)
       against `train_load` (default ``loads[0]``).

    About 2,400 samples in all with the defaults (34 trials). Load trials run on
    `ContinuousPlant(n_sub)`; see the module docstring for `torque_source`
    and the noise model (`noise_angle_deg` in deg, `noise_torque_frac` times
    [`max_isometric_torque_Nm`][], drawn from ``numpy.random.default_rng(seed)``).
    Noise-free when both are 0.

    **Returns:** an [`Experiment`][] with ``T_sp_s = truth.T_sp_s``.

    ```python
    exp = identification_experiment(shipped_params("cat_soleus_default"), noise_angle_deg=0.02, noise_torque_frac=0.01)
    ```
    """
    if noise_angle_deg < 0 or noise_torque_frac < 0:
        raise ValueError(f"noise levels must be >= 0, got angle {noise_angle_deg} deg, torque fraction {noise_torque_frac}")
    if not loads:
        raise ValueError("identification_experiment needs at least one load")
    say = progress or (lambda msg: None)
    if train_pulse_widths_us is None:
        train_pulse_widths_us = np.linspace(_threshold_us(truth), _saturation_us(truth), 7)
    if burst_angles_deg is None:
        burst_angles_deg = float(np.asarray(truth.f_angle.angle_deg)[0]) + 10.0 * np.arange(6)
    train_load = loads[0] if train_load is None else train_load

    trials: list[Trial] = []
    say(f"isometric trains ({len(train_pulse_widths_us)})")
    trials += [isometric_train(truth, float(pw)) for pw in train_pulse_widths_us]
    say("passive sinusoid")
    trials.append(passive_sinusoid(truth))
    say(f"isometric bursts ({len(burst_angles_deg)})")
    trials += [isometric_burst(truth, float(ang)) for ang in burst_angles_deg]
    say(f"isokinetic ramps ({len(ramp_velocities_deg_per_s)})")
    trials += [isokinetic_ramp(truth, float(v)) for v in ramp_velocities_deg_per_s]
    say(f"loaded bursts ({len(loads)}, continuous plant, n_sub={n_sub})")
    trials += [loaded_burst(truth, spec, n_sub=n_sub, torque_source=torque_source) for spec in loads]
    say(f"loaded trains ({len(u_levels)})")
    trials += [loaded_train(truth, train_load, float(u), n_sub=n_sub, torque_source=torque_source) for u in u_levels]

    names = [t.name for t in trials]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"duplicate trial names {dup}: give distinct loads, angles, velocities and levels")

    if noise_angle_deg > 0 or noise_torque_frac > 0:
        rng = np.random.default_rng(seed)
        torque_sd = noise_torque_frac * max_isometric_torque_Nm(truth)
        trials = [add_noise(t, rng, noise_angle_deg, torque_sd) for t in trials]
    return Experiment(_T(truth), tuple(trials))
