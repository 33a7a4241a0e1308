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

**Settings are checked before anything is computed** (`SettingError`,
naming the trial and the setting): durations >= 0 s; a trial of
`MIN_SAMPLES` to `diffmuscle.io.MAX_TRIAL_SAMPLES` samples (a stimulation
of at least one sample); pulse widths and imposed angles within the limits
an experiment file may hold (`diffmuscle.io.first_outside`, the reader's
own check), so that no protocol builds a trial its experiment's reader
would refuse; a sinusoid's frequency from 0 to the Nyquist frequency
``1/(2*T_sp)``. [`protocol_inputs`][] runs these checks, and builds a
trial's inputs, without simulating it (synth's check of a design.json).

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

import inspect
import math
from collections.abc import Callable, Sequence
from typing import Literal

import jax
import numpy as np

from ._dtypes import as_array
from .experiment import Experiment, Trial, load_from_spec
from .identify.data import MIN_SAMPLES
from .io import MAX_TRIAL_SAMPLES, first_outside, outside_text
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
    "SettingError",
    "protocol_inputs",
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


class SettingError(ValueError):
    """A protocol setting no trial can be built from: `trial` and `setting`
    (the argument's name) say where, `reason` why."""

    def __init__(self, trial: str, setting: str, reason: str):
        super().__init__(f"trial {trial!r}: {setting}: {reason}")
        self.trial, self.setting, self.reason = trial, setting, reason


def _n(seconds: float, T_sp: float, setting: str, trial: str) -> int:
    """The samples of `seconds` at `T_sp` (rounded); refused when negative
    or more than a trial may have (before anything that size is built)."""
    if not seconds >= 0:  # NaN too
        raise SettingError(trial, setting, f"must be a duration >= 0 s, got {seconds}")
    samples = seconds / T_sp  # a float: 1e300 s must not overflow int()
    if samples > MAX_TRIAL_SAMPLES:
        raise SettingError(
            trial,
            setting,
            f"{seconds:g} s is {samples:.3g} samples at T_sp = {T_sp:g} s, more than the {MAX_TRIAL_SAMPLES} a trial may have",
        )
    return int(round(samples))


def _check_length(n: int, T_sp: float, settings: str, trial: str) -> None:
    """A whole trial of `n` samples: at least `MIN_SAMPLES` (what the fit
    needs), at most `MAX_TRIAL_SAMPLES`; `settings` names what sets `n`."""
    if n < MIN_SAMPLES:
        raise SettingError(
            trial, settings, f"{n} sample(s) at T_sp = {T_sp:g} s; a trial needs at least {MIN_SAMPLES} (the fit's minimum)"
        )
    if n > MAX_TRIAL_SAMPLES:
        raise SettingError(trial, settings, f"{n} samples in all, more than the {MAX_TRIAL_SAMPLES} a trial may have")


def _check_values(column: str, values, setting: str, trial: str, what: str = "") -> None:
    """Refuse values an experiment file may not hold in `column` (the
    reader's check); `what` starts the message (``"an angle of "``)."""
    r = first_outside(column, values)
    if r is not None:
        raise SettingError(trial, setting, f"{what}{float(np.asarray(values, float)[r]):g} is {outside_text(column)}")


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


def _stimulus(
    T_sp: float, pulse_width_us: float, rest_before_s: float, on_s: float, rest_after_s: float, trial: str
) -> np.ndarray:
    """Pulse widths (us) of a rest, a constant train of `on_s` (the setting
    ``duration_s``) and a rest (s); every setting checked first."""
    _check_values("pulse_width_us", [pulse_width_us], "pulse_width_us", trial)
    n0, n2 = _n(rest_before_s, T_sp, "rest_before_s", trial), _n(rest_after_s, T_sp, "rest_after_s", trial)
    n1 = _n(on_s, T_sp, "duration_s", trial)
    if n1 < 1:
        raise SettingError(trial, "duration_s", f"a stimulation of {on_s:g} s is shorter than one stimulus period ({T_sp:g} s)")
    _check_length(n0 + n1 + n2, T_sp, "rest_before_s + duration_s + rest_after_s", trial)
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
    name, angle, pw = _isometric_inputs(truth, pulse_width_us, angle_deg, rest_before_s, duration_s, rest_after_s, name)
    return _trial(name, "isometric", _T(truth), angle, _imposed_torque(truth, angle, pw), pw)


def _isometric_inputs(truth, pulse_width_us, angle_deg, rest_before_s, duration_s, rest_after_s, name):
    """``(name, angle_deg, pulse_width_us)`` of `isometric_train`, checked."""
    name = name or f"iso_train_{int(round(pulse_width_us)) if math.isfinite(pulse_width_us) else 0:03d}us"
    _check_values("angle_deg", [angle_deg], "angle_deg", name)
    pw = _stimulus(_T(truth), pulse_width_us, rest_before_s, duration_s, rest_after_s, name)
    return name, np.full(pw.shape, float(angle_deg)), pw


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
    name, angle, pw = _sinusoid_inputs(truth, center_deg, amplitude_deg, frequency_hz, duration_s, name)
    return _trial(name, "imposed", _T(truth), angle, _imposed_torque(truth, angle, pw), pw)


def _sinusoid_inputs(truth, center_deg, amplitude_deg, frequency_hz, duration_s, name):
    """``(name, angle_deg, pulse_width_us)`` of `passive_sinusoid`, checked before
    anything is computed (a frequency of 1e308 Hz would overflow into NaN)."""
    T = _T(truth)
    if center_deg is None:
        knots = np.asarray(truth.f_angle.angle_deg)
        center_deg = 0.5 * float(knots[0] + knots[-1])
    # the angle's extremes, in Python floats: 1e308 + 1e308 is inf, without a warning
    _check_values(
        "angle_deg",
        [center_deg - abs(amplitude_deg), center_deg + abs(amplitude_deg)],
        "center_deg, amplitude_deg",
        name,
        "an angle of ",
    )
    if not 0 <= frequency_hz <= 0.5 / T:  # above Nyquist the samples alias to a slower sinusoid
        raise SettingError(name, "frequency_hz", f"must lie in [0, {0.5 / T:g}] Hz (up to 1/(2*T_sp)), got {frequency_hz:g}")
    n = _n(duration_s, T, "duration_s", name)
    _check_length(n, T, "duration_s", name)
    t = np.arange(n) * T
    angle = center_deg + amplitude_deg * np.sin(2.0 * np.pi * frequency_hz * t)
    return name, angle, np.zeros(n)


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
    name, angle, pw = _ramp_inputs(
        truth, velocity_deg_per_s, low_angle_deg, excursion_deg, max_ramp_s, rest_s, isometric_s, hold_s, pulse_width_us, name
    )
    return _trial(name, "imposed", _T(truth), angle, _imposed_torque(truth, angle, pw), pw)


def _ramp_inputs(
    truth, velocity_deg_per_s, low_angle_deg, excursion_deg, max_ramp_s, rest_s, isometric_s, hold_s, pulse_width_us, name
):
    """``(name, angle_deg, pulse_width_us)`` of `isokinetic_ramp`, checked
    before anything is built (a ramp at 1e-9 deg/s would take 3e11 samples)."""
    T = _T(truth)
    v = float(velocity_deg_per_s)
    name = name or f"ramp_{'short' if v > 0 else 'length'}_{_fmt_num(v)}dps"
    if v == 0:
        raise SettingError(name, "velocity_deg_per_s", "an isokinetic ramp needs a nonzero velocity")
    if not excursion_deg >= 0:
        raise SettingError(name, "excursion_deg", f"must be >= 0 deg, got {excursion_deg}")
    if not max_ramp_s >= 0:
        raise SettingError(name, "max_ramp_s", f"must be a duration >= 0 s, got {max_ramp_s}")
    # in floats until bounded: max_ramp_s is a cap, however large, and 1e300 samples overflow int()
    step_deg = abs(v) * T
    n_r = min(excursion_deg / step_deg if step_deg > 0 else math.inf, max_ramp_s / T)
    if n_r > MAX_TRIAL_SAMPLES:
        raise SettingError(
            name, "velocity_deg_per_s, excursion_deg, max_ramp_s",
            f"a ramp of {n_r:.3g} samples, more than the {MAX_TRIAL_SAMPLES} a trial may have",
        )  # fmt: skip
    n_r = max(1, int(round(n_r)))
    # the ramp runs between low and high, upwards (v > 0) or downwards
    high = low_angle_deg + n_r * abs(v) * T
    _check_values("angle_deg", [low_angle_deg], "low_angle_deg", name)
    _check_values("angle_deg", [high], "low_angle_deg, excursion_deg, velocity_deg_per_s", name, "the ramp's far end at ")
    pw_max = _saturation_us(truth) if pulse_width_us is None else float(pulse_width_us)
    _check_values("pulse_width_us", [pw_max], "pulse_width_us", name)
    n_rest, n_iso, n_hold = (
        _n(x, T, key, name) for x, key in ((rest_s, "rest_s"), (isometric_s, "isometric_s"), (hold_s, "hold_s"))
    )
    _check_length(2 * n_rest + n_iso + n_r + n_hold, T, "2*rest_s + isometric_s + the ramp + hold_s", name)
    start = low_angle_deg if v > 0 else high
    ramp = start + v * T * np.arange(1, n_r + 1)
    angle = np.concatenate([np.full(n_rest + n_iso, start), ramp, np.full(n_hold + n_rest, ramp[-1])])
    pw = np.concatenate([np.zeros(n_rest), np.full(n_iso + n_r + n_hold, pw_max), np.zeros(n_rest)])
    return name, angle, pw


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
    name, _, pw = _burst_inputs(truth, load_spec, pulse_width_us, rest_before_s, duration_s, rest_after_s, name)
    return _loaded(truth, load_spec, pw, n_sub, torque_source, name)


def _burst_inputs(truth, load_spec, pulse_width_us, rest_before_s, duration_s, rest_after_s, name):
    """``(name, None, pulse_width_us)`` of `loaded_burst`, checked (its angles are the plant's)."""
    name = name or f"load_burst_{_load_name(load_spec)}"
    pw_max = _saturation_us(truth) if pulse_width_us is None else float(pulse_width_us)
    return name, None, _stimulus(_T(truth), pw_max, rest_before_s, duration_s, rest_after_s, name)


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
    name = name or f"load_train_u{int(round(100 * u_level)):03d}_{_load_name(load_spec)}"
    pw = _stimulus(T, pw_level, rest_before_s, duration_s, rest_after_s, name)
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
    3 samples, not finite; `SettingError` for one longer than a trial may
    have, or with values an experiment file may not hold (angles beyond
    +-1e4 deg, pulse widths outside [0, 1e5] us).
    """
    name, angle, pw = _sequence_inputs(truth, angle_deg, pulse_width_us, name)
    return _trial(name, "imposed", _T(truth), angle, _imposed_torque(truth, angle, pw), pw)


def _sequence_inputs(truth, angle_deg, pulse_width_us, name):
    """``(name, angle_deg, pulse_width_us)`` of `imposed_sequence`, checked."""
    angle = np.asarray(angle_deg, dtype=float)
    pw = np.asarray(pulse_width_us, dtype=float)
    if angle.ndim != 1 or pw.shape != angle.shape or angle.size < MIN_SAMPLES:
        raise ValueError(
            f"trial {name!r}: angle_deg and pulse_width_us must be 1-d sequences of one length >= {MIN_SAMPLES}, "
            f"got shapes {angle.shape} and {pw.shape}"
        )
    if not (np.all(np.isfinite(angle)) and np.all(np.isfinite(pw))):
        raise ValueError(f"trial {name!r}: angle_deg and pulse_width_us must be finite")
    _check_length(angle.size, _T(truth), "angle_deg, pulse_width_us", name)
    for column, values in (("angle_deg", angle), ("pulse_width_us", pw)):
        r = first_outside(column, values)
        if r is not None:
            raise SettingError(name, f"{column}[{r}]", f"{values[r]:g} is {outside_text(column)}")
    return name, angle, pw


# What each kind a design names builds, without simulating it (`protocol_inputs`).
_INPUTS = {
    "isometric_train": _isometric_inputs,
    "passive_sinusoid": _sinusoid_inputs,
    "isokinetic_ramp": _ramp_inputs,
    "loaded_burst": _burst_inputs,
    "imposed_sequence": _sequence_inputs,
}


def protocol_inputs(kind: str, truth: MuscleParams, name: str, settings: dict) -> tuple[np.ndarray | None, np.ndarray]:
    """The inputs of trial `name` of protocol `kind` (``isometric_train``,
    ``passive_sinusoid``, ``isokinetic_ramp``, ``loaded_burst`` or
    ``imposed_sequence``) with keyword `settings`, checked as the protocol
    checks them, without simulating it: what synth checks a design.json by.

    **Returns:** ``(angle_deg, pulse_width_us)``, each `(N,)` (deg, us); the
    angle is None for a load trial (the plant's). **Raises:**
    `SettingError` (or the protocol's own `ValueError`); `TypeError` for a
    setting the protocol does not take or a missing one.
    """
    bound = inspect.signature(globals()[kind]).bind(truth, name=name, **settings)
    bound.apply_defaults()  # the defaults stay the protocol function's own
    build = _INPUTS[kind]
    _, angle, pw = build(**{k: bound.arguments[k] for k in inspect.signature(build).parameters})
    return angle, pw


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
