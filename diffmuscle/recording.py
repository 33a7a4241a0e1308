"""Raw rig recordings, sampled at the stimulus period into experiment trials.

A rig records angle and torque at its own rate (1-10 kHz is common) and the
stimulator logs when each pulse was delivered and how wide it was. The model
(docs/model.md) lives on the stimulus period: sample k is taken at pulse k's time,
and its angle and torque are the values *at* that time (the response at
sample k depends on pulses 0 .. k-1 only; pulse k first acts on sample k+1).
This module turns one raw trial into such a trial ([`import_trial`][]) and
checks what goes wrong on a rig. It is plain NumPy on arrays; reading the
files is `diffmuscle.io.read_recording`, writing the result
`diffmuscle.io.write_experiment`.

**The raw layout** (a folder; `diffmuscle import RAW --out DIR`):

- ``recording.json``: ``{"T_sp_s": 0.1, "trials": [{"name", "protocol",
  "file", "pulses"?, "load"?, "plant"?, "t0_s"?}]}``; ``name``,
  ``protocol``, ``load`` and ``plant`` as in an experiment.json.
- one CSV per trial (``file``), header ``time_s, angle_deg, torque_Nm`` and
  optionally ``pulse_width_us``: one row per sample of the rig, times
  increasing at a uniform rate. A ``pulse_width_us`` column is non-zero at
  the row where a pulse is delivered (that row's ``time_s`` is the pulse
  time) and 0 elsewhere.
- or, instead of the column, a pulse-event file (``pulses``), header
  ``time_s, pulse_width_us``, one row per pulse, times increasing (rows of
  width 0 are ticks without a pulse and are skipped).

Rows are counted from 1 after the header (row r is line r + 1 of the file);
every refusal (`InputError`) and warning (`RecordingWarning`) names the
file, the row and its time.

**The stimulus grid.** Sample k of the trial is pulse k's logged time. Where
consecutive pulses lie m > 1 periods apart, the m - 1 samples between them
are spaced evenly and have pulse width 0 (1 or 2 such samples,
`MAX_MISSING_PULSES`, are a *missing pulse* warning; longer pauses are the
protocol's rests). Before the first pulse the grid goes back by whole
periods to the trial's ``t0_s`` if given, else as far as the recording
allows; after the last pulse it goes on to the recording's end. A trial
without any pulse needs ``t0_s`` (a passive trial; its grid is ``t0_s +
k*T_sp``). The imported rows are at ``t_s = k*T_sp`` (the experiment
format); the times actually sampled are the grid's.

**Sampling: a local polynomial fit.** At each grid time the angle and the
torque are estimated by a least-squares quadratic in time over the raw
samples within +-`half_window_s` of it (default ``T_sp/10``: 21 samples at
1 kHz and T_sp 0.1 s, 201 at 10 kHz), evaluated at the grid time. This is a
zero-phase FIR low-pass (a Savitzky-Golay filter evaluated only where it is
needed), so it is also the anti-aliasing filter before the decimation to
1/T_sp: its -3 dB frequency is reported (51 Hz for the default window at
1 kHz). A quadratic in a symmetric window has no bias from a jump of the
acceleration at the pulse time (the even part of a one-sided t^2 is fitted
exactly, the odd part does not move the value at the centre); its bias from
curvature of higher order is ``-(3/35)*w^4*phi''''/24`` (under 3e-4 deg for
a 20 deg, 4 Hz motion at w = 10 ms). With white sensor noise of sd sigma the
estimate's sd is ``sigma*sqrt(g)``, where ``g = (X^T X)^-1[0, 0]`` of the
window's design (about 2.25/n for n samples): the noise of the angle, and so
of the velocity (4), shrinks by about the square root of the number of
samples. A rate too low for a window of `MIN_FIT_SAMPLES` samples is
interpolated linearly between the samples either side (no filter).

**Noise.** The fit's residuals estimate the raw noise of each sensor (the
pooled residual variance over all windows of a trial); times ``sqrt(g)``
that is the noise of the imported samples. The load trials' pooled value is
recorded as the experiment's ``angle_noise_deg``, which `diffmuscle fit`
uses for its error bars (as ``--angle-noise-deg`` would).

**Checks.** Refused (`InputError`): a NaN or infinite value; a time that
does not increase; a gap in the time column (a step over `GAP_FACTOR` times
the median step); a pulse period (median of the pulse intervals under 1.5
T_sp) that differs from T_sp by more than the tolerance; a pulse whose
interval from the previous one is off a whole number of periods by more than
the tolerance (a jittered pulse; default tolerance ``T_sp/50``); a trial
with no pulse and no ``t0_s``; a first or last pulse outside the recording
or too close to its ends for a window; a trial of more than
`diffmuscle.io.MAX_TRIAL_SAMPLES` samples (before its grid is built); a flat run of at least `SATURATION_RUN`
samples at a column's maximum or minimum (a saturated sensor) that a sample
uses. Warned (`RecordingWarning`): a missing pulse; a saturated run that no
sample uses; a trial (not imposed) without stimulation.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import numpy as np

from .errors import InputError
from .experiment import Experiment, Trial
from .io import MAX_TRIAL_SAMPLES
from .load import AnyLoad
from .plant import AbstractPlant

__all__ = [
    "RawTrial",
    "SamplingReport",
    "RecordingWarning",
    "local_polynomial",
    "filter_cutoff_hz",
    "pulse_grid",
    "import_trial",
    "import_recording",
    "GAP_FACTOR",
    "SATURATION_RUN",
    "MIN_FIT_SAMPLES",
    "MAX_MISSING_PULSES",
]

GAP_FACTOR = 1.5  # a time step over this many times the median step is a gap
SATURATION_RUN = 5  # this many equal samples at a column's extreme: a saturated sensor
MIN_FIT_SAMPLES = 5  # fewer samples in a window: linear interpolation instead of the fit
MAX_MISSING_PULSES = 2  # up to this many absent pulses between two is "missing"; more is a rest
DEGREE = 2  # the local polynomial's degree
WINDOW_FRACTION = 0.1  # default half-window, in stimulus periods
TOLERANCE_FRACTION = 0.02  # default pulse-time tolerance, in stimulus periods
_TRAIN = 1.5  # pulse intervals under this many periods are trains (the period check)


class RecordingWarning(UserWarning):
    """Something on the rig looks wrong but the trial can still be imported."""


@dataclasses.dataclass(frozen=True)
class RawTrial:
    """One trial as the rig recorded it.

    **Fields:**
    - `name`, `protocol`, `load`, `plant`: as in [`Trial`][] (the load and
      plant as the core's objects, or None).
    - `file`: the raw CSV (as messages name it); `pulse_file`: where the
      pulses come from (the same CSV, or the pulse-event file).
    - `time_s`, `angle_deg`, `torque_Nm`: the rig's samples, shape `(M,)`.
    - `pulse_time_s`, `pulse_width_us`: the delivered pulses, shape `(P,)`
      (P may be 0); `pulse_row`: their rows in `pulse_file` (1-based, ints).
    - `t0_s`: the time of sample 0, or None (see the module docstring).
    """

    name: str
    protocol: str
    file: str
    time_s: np.ndarray
    angle_deg: np.ndarray
    torque_Nm: np.ndarray
    pulse_time_s: np.ndarray
    pulse_width_us: np.ndarray
    pulse_row: np.ndarray
    pulse_file: str
    load: AnyLoad | None = None
    plant: AbstractPlant | None = None
    t0_s: float | None = None

    def replace(self, **changes) -> RawTrial:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class SamplingReport:
    """How one trial was sampled.

    **Fields:** `name`; `n_samples` (N); `rate_hz` (the rig's); `method`
    (``"fit"`` or ``"interpolate"``); `half_window_s`; `samples_per_window`
    (median); `cutoff_hz` (the fit's -3 dB frequency; None when
    interpolating); `angle_noise_raw_deg`, `torque_noise_raw_Nm` (the rig's
    noise, sd, from the residuals); `angle_noise_deg`, `torque_noise_Nm` (the
    imported samples' noise, sd); the noises are None when interpolating;
    `max_jitter_s` (largest pulse offset from a whole number of periods);
    `sample_time_s` (the grid, shape `(N,)`); `warnings`.
    """

    name: str
    n_samples: int
    rate_hz: float
    method: str
    half_window_s: float
    samples_per_window: int
    cutoff_hz: float | None
    angle_noise_raw_deg: float | None
    torque_noise_raw_Nm: float | None
    angle_noise_deg: float | None
    torque_noise_Nm: float | None
    max_jitter_s: float
    sample_time_s: np.ndarray
    warnings: tuple[str, ...]


def _t(x: float) -> str:
    return f"t = {x:.6g} s"


# --------------------------------------------------------------------------- the local fit


def local_polynomial(time_s: np.ndarray, values: np.ndarray, at_s: np.ndarray, half_window_s: float, degree: int = DEGREE):
    """Least-squares polynomials in time over the samples within
    +-`half_window_s` of each time in `at_s`, evaluated there.

    **Arguments:** `time_s` increasing, shape `(M,)`; `values` shape `(C, M)`
    (C signals on the same clock); `at_s` shape `(N,)`, each with at least
    ``degree + 1`` samples in its window.

    **Returns:** ``(value, rss, dof, g)``: the estimates `(C, N)`, the
    residual sums of squares `(C, N)`, the residual degrees of freedom `(N,)`
    and the variance factor `(N,)` (white noise of sd sigma gives the
    estimate an sd of ``sigma*sqrt(g)``).
    """
    time_s, values, at_s = np.asarray(time_s, float), np.asarray(values, float), np.asarray(at_s, float)
    lo = np.searchsorted(time_s, at_s - half_window_s, "left")
    hi = np.searchsorted(time_s, at_s + half_window_s, "right")
    width = int(np.max(hi - lo))
    idx = lo[:, None] + np.arange(width)
    valid = (idx < hi[:, None]).astype(float)
    idx = np.minimum(idx, time_s.shape[0] - 1)
    x = (time_s[idx] - at_s[:, None]) / half_window_s  # scaled: a well-conditioned design
    X = x[..., None] ** np.arange(degree + 1)  # (N, L, D)
    XtX = np.einsum("nl,nld,nle->nde", valid, X, X)
    inv = np.linalg.inv(XtX)
    y = values[:, idx]  # (C, N, L)
    coef = np.einsum("nde,nl,nle,cnl->cnd", inv, valid, X, y)
    resid = (y - np.einsum("nld,cnd->cnl", X, coef)) * valid
    dof = valid.sum(axis=1) - (degree + 1)
    return coef[..., 0], np.sum(resid**2, axis=-1), dof, inv[:, 0, 0]


def filter_cutoff_hz(rate_hz: float, half_window_s: float, degree: int = DEGREE) -> float:
    """The -3 dB frequency (Hz) of the local fit's value at the window's
    centre, seen as a FIR filter on samples at `rate_hz` (uniform, centred)."""
    n = int(math.floor(half_window_s * rate_hz + 1e-9))
    x = np.arange(-n, n + 1) / (half_window_s * rate_hz)
    X = x[:, None] ** np.arange(degree + 1)
    weights = np.linalg.solve(X.T @ X, X.T)[0]  # (2n+1,)
    f = np.linspace(0.0, rate_hz / 2, 4097)
    gain = np.abs(np.exp(-2j * np.pi * f[:, None] * np.arange(-n, n + 1) / rate_hz) @ weights)
    below = np.flatnonzero(gain < 1 / math.sqrt(2))
    return float(f[below[0]]) if below.size else float(rate_hz / 2)


# --------------------------------------------------------------------------- checks


def _check_clock(raw: RawTrial) -> float:
    """NaN, order and gaps of the samples; **returns** the median step (s)."""
    for column in ("time_s", "angle_deg", "torque_Nm"):
        bad = np.flatnonzero(~np.isfinite(getattr(raw, column)))
        if bad.size:
            r = int(bad[0])
            when = f" ({_t(raw.time_s[r])})" if column != "time_s" and np.isfinite(raw.time_s[r]) else ""
            raise InputError(f"{raw.file}: row {r + 1}{when}: column {column} is NaN or infinite")
    if raw.time_s.shape[0] < 2:
        raise InputError(f"{raw.file}: {raw.time_s.shape[0]} row(s); a recording needs at least 2")
    dt = np.diff(raw.time_s)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        r = int(back[0]) + 1
        raise InputError(
            f"{raw.file}: row {r + 1} ({_t(raw.time_s[r])}): time does not increase "
            f"(row {r} has {_t(raw.time_s[r - 1])}); the time column must increase"
        )
    step = float(np.median(dt))
    gap = np.flatnonzero(dt > GAP_FACTOR * step)
    if gap.size:
        r = int(gap[0]) + 1
        raise InputError(
            f"{raw.file}: row {r + 1} ({_t(raw.time_s[r])}): a gap of {dt[r - 1]:.6g} s after row {r} "
            f"({_t(raw.time_s[r - 1])}), {dt[r - 1] / step:.3g} times the sample interval {step:.6g} s"
        )
    return step


def _flat_runs(x: np.ndarray) -> list[tuple[int, int, str]]:
    """Runs ``(first, stop, 'maximum'|'minimum')`` of at least `SATURATION_RUN`
    equal samples at the column's extreme, not starting at row 0 (a flat
    start is the rest before stimulation) and not in a constant column (a
    held angle)."""
    runs = []
    if np.ptp(x) == 0:
        return runs
    for what, extreme in (("maximum", np.max(x)), ("minimum", np.min(x))):
        edges = np.diff(np.concatenate([[0], (x == extreme).astype(np.int8), [0]]))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        keep = (stops - starts >= SATURATION_RUN) & (starts > 0)
        runs += [(int(a), int(b), what) for a, b in zip(starts[keep], stops[keep], strict=True)]
    return runs


def _check_saturation(raw: RawTrial, grid_s: np.ndarray, reach_s: float, said: list[str]) -> None:
    """Refuse a saturated run that a sample's window uses; warn about others."""
    for column in ("angle_deg", "torque_Nm"):
        x = getattr(raw, column)
        for a, b, what in _flat_runs(x):
            t0, t1 = raw.time_s[a], raw.time_s[b - 1]
            used = np.flatnonzero((grid_s + reach_s >= t0) & (grid_s - reach_s <= t1))
            head = (
                f"{raw.file}: rows {a + 1}-{b} ({_t(t0)} to {t1:.6g} s): column {column} is flat at its {what} "
                f"{x[a]:.6g} for {b - a} samples (a saturated sensor?)"
            )
            if used.size:
                k = int(used[0])
                raise InputError(f"{head}; sample {k} ({_t(grid_s[k])}) of trial {raw.name!r} would use it")
            said.append(f"{head}; no sample uses these rows")


# --------------------------------------------------------------------------- the stimulus grid


def pulse_grid(raw: RawTrial, T_sp_s: float, tolerance_s: float, margin_s: float):
    """The stimulus grid of a raw trial (module docstring, "The stimulus grid").

    `margin_s`: how far every grid time must lie inside the recording (the
    sampling window's reach).

    **Returns:** ``(grid_s, pulse_width_us, max_jitter_s, warnings)``: the
    sample times `(N,)`, the pulse width of each sample `(N,)` (0 where no
    pulse), the largest offset of a pulse interval from a whole number of
    periods (s) and the warning lines. **Raises:** `InputError`.
    """
    T, said = float(T_sp_s), []
    first, last = raw.time_s[0] + margin_s, raw.time_s[-1] - margin_s
    P, rows, where = raw.pulse_time_s, raw.pulse_row, raw.pulse_file
    if P.size == 0:
        if raw.t0_s is None:
            raise InputError(
                f"{raw.file}: trial {raw.name!r} has no stimulation (no pulse in {where}); a passive trial needs "
                f"t0_s in recording.json (the time of its sample 0)"
            )
        if raw.protocol != "imposed":
            said.append(f"{raw.file}: trial {raw.name!r} ({raw.protocol}) has no stimulation (no pulse in {where})")
        start = _checked_t0(raw, first)
        n = int(math.floor((last - start) / T + 1e-9)) + 1
        if n < 1:
            raise InputError(
                f"{raw.file}: trial {raw.name!r}: the recording ({raw.time_s[0]:g} .. {raw.time_s[-1]:g} s) holds no sample "
                f"from t0_s {start:g} s with a window of +-{margin_s:g} s inside it; it is too short"
            )
        if n > MAX_TRIAL_SAMPLES:  # before the grid is built: 1e9 s at 0.1 s would be 80 GB
            raise InputError(
                f"{raw.file}: row {raw.time_s.shape[0]} ({_t(raw.time_s[-1])}): from t0_s = {start:g} s to the recording's end, "
                f"trial {raw.name!r} has {n} samples of T_sp = {T:g} s, more than the {MAX_TRIAL_SAMPLES} a trial may have"
            )
        return start + T * np.arange(n), np.zeros(n), 0.0, said
    d = np.diff(P)
    back = np.flatnonzero(d <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise InputError(f"{where}: row {rows[i]} ({_t(P[i])}): pulse time does not increase after row {rows[i - 1]}")
    m = np.rint(d / T).astype(np.int64)
    train = d[d < _TRAIN * T]
    if train.size:
        period = float(np.median(train))
        if abs(period - T) > tolerance_s:
            raise InputError(
                f"{where}: trial {raw.name!r}: the pulse period is {period:.6g} s (median of {train.size} intervals "
                f"from row {rows[0]}, {_t(P[0])}), not T_sp_s = {T:g} s"
            )
    off = np.abs(d - m * T)
    jittered = np.flatnonzero((off > tolerance_s) | (m == 0))
    if jittered.size:
        i = int(jittered[0]) + 1
        raise InputError(
            f"{where}: row {rows[i]} ({_t(P[i])}): a pulse {d[i - 1]:.6g} s after the one at row {rows[i - 1]}, "
            f"{off[i - 1] * 1e3:.3g} ms off a whole number of stimulus periods (tolerance {tolerance_s * 1e3:.3g} ms): "
            "a jittered pulse"
        )
    if raw.t0_s is not None:
        start = _checked_t0(raw, first)
        before = int(np.rint((P[0] - start) / T))
        if before < 0 or abs(P[0] - start - before * T) > tolerance_s:
            raise InputError(
                f"{raw.file}: trial {raw.name!r}: t0_s = {raw.t0_s:g} s is not a whole number of stimulus periods "
                f"before the first pulse (row {rows[0]} of {where}, {_t(P[0])})"
            )
    else:
        before = int(math.floor((P[0] - first) / T + 1e-9))
    after = int(math.floor((last - P[-1]) / T + 1e-9))
    for k, count, side, which in ((0, before, "start", "first"), (-1, after, "end", "last")):
        if count >= 0:
            continue
        end = f"the recording's {side} ({raw.file}, {_t(raw.time_s[k])})"
        outside = raw.time_s[0] - P[0] if k == 0 else P[-1] - raw.time_s[-1]
        if outside > 0:
            raise InputError(
                f"{where}: row {rows[k]} ({_t(P[k])}): the {which} pulse lies {outside:.6g} s "
                f"{'before' if k == 0 else 'beyond'} {end}"
            )
        raise InputError(
            f"{where}: row {rows[k]} ({_t(P[k])}): the {which} pulse is within {margin_s:.3g} s of {end}: too close for "
            "the sampling window"
        )
    # the sample count, before the grid is built: a pulse 5e8 s after the others would be 40 GB
    at_pulse = np.concatenate([[0], np.cumsum(m)])
    far = np.flatnonzero(before + at_pulse >= MAX_TRIAL_SAMPLES)
    too_many = f"more than the {MAX_TRIAL_SAMPLES} samples a trial may have"
    if far.size:
        i = int(far[0])
        raise InputError(
            f"{where}: row {rows[i]} ({_t(P[i])}): this pulse is sample {before + at_pulse[i]} of trial {raw.name!r}, {too_many}"
        )
    if before + at_pulse[-1] + after >= MAX_TRIAL_SAMPLES:
        raise InputError(
            f"{raw.file}: row {raw.time_s.shape[0]} ({_t(raw.time_s[-1])}): the recording's end is sample "
            f"{before + at_pulse[-1] + after} of trial {raw.name!r}, {too_many}"
        )
    # the grid between pulses: m periods evenly spaced from each pulse to the next
    within = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
    lattice = np.concatenate([np.repeat(P[:-1], m) + within * np.repeat(d / m, m), P[-1:]])
    grid = np.concatenate([P[0] - T * np.arange(before, 0, -1), lattice, P[-1] + T * np.arange(1, after + 1)])
    pw = np.zeros(grid.shape[0])
    pw[before + at_pulse] = raw.pulse_width_us
    for i in np.flatnonzero((m >= 2) & (m <= MAX_MISSING_PULSES + 1)):
        ks = before + at_pulse[i] + np.arange(1, m[i])
        said.append(
            f"{where}: {m[i] - 1} pulse(s) missing between row {rows[i]} ({_t(P[i])}) and row {rows[i + 1]} "
            f"({_t(P[i + 1])}); sample(s) {', '.join(str(int(k)) for k in ks)} of trial {raw.name!r} get pulse width 0"
        )
    return grid, pw, float(np.max(off, initial=0.0)), said


def _checked_t0(raw: RawTrial, first: float) -> float:
    if raw.t0_s < first:
        raise InputError(
            f"{raw.file}: trial {raw.name!r}: t0_s = {raw.t0_s:g} s is before the recording's start plus the sampling "
            f"window ({first:.6g} s)"
        )
    return float(raw.t0_s)


# --------------------------------------------------------------------------- one trial, an experiment


def import_trial(
    raw: RawTrial, T_sp_s: float, *, half_window_s: float | None = None, tolerance_s: float | None = None
) -> tuple[Trial, SamplingReport]:
    """Sample one raw trial at its pulses (module docstring).

    **Arguments:**
    - `raw`: a [`RawTrial`][].
    - `T_sp_s`: the stimulus period (s).
    - `half_window_s`: the local fit's half-window (s), default ``T_sp/10``.
    - `tolerance_s`: how far a pulse interval may be off a whole number of
      periods, and the pulse period off T_sp (s); default ``T_sp/50``.

    **Returns:** ``(trial, report)``: the [`Trial`][] (rows at
    ``t_s = k*T_sp``, its ``file`` the raw CSV's file name) and a
    [`SamplingReport`][]. Warnings are issued (`RecordingWarning`) and kept
    in the report. **Raises:** `InputError` naming the file, row and time.

    ```python
    trial, report = import_trial(raw, 0.1)
    report.angle_noise_deg  # sd of the imported angles, deg
    ```
    """
    T = float(T_sp_s)
    w = WINDOW_FRACTION * T if half_window_s is None else float(half_window_s)
    tol = TOLERANCE_FRACTION * T if tolerance_s is None else float(tolerance_s)
    if not (math.isfinite(w) and 0 < w < T / 2):
        raise InputError(f"half window must lie in (0, T_sp/2) = (0, {T / 2:g}) s, got {w}")
    if not (math.isfinite(tol) and 0 < tol < T / 2):
        raise InputError(f"tolerance must lie in (0, T_sp/2) = (0, {T / 2:g}) s, got {tol}")
    step = _check_clock(raw)
    n_window = int(math.floor(2 * w / step + 1e-9)) + 1
    fit = n_window >= MIN_FIT_SAMPLES
    reach = w if fit else step
    grid, pw, jitter, said = pulse_grid(raw, T, tol, reach)
    _check_saturation(raw, grid, reach, said)
    signals = np.stack([raw.angle_deg, raw.torque_Nm])
    noise = [None, None, None, None]
    if fit:
        value, rss, dof, g = local_polynomial(raw.time_s, signals, grid, w)
        raw_var = rss.sum(axis=1) / dof.sum()
        noise = [math.sqrt(v) for v in raw_var] + [math.sqrt(v * float(np.mean(g))) for v in raw_var]
        cutoff = filter_cutoff_hz(1.0 / step, w)
    else:
        value = np.stack([np.interp(grid, raw.time_s, x) for x in signals])
        cutoff = None
    for line in said:
        warnings.warn(line, RecordingWarning, stacklevel=2)
    n = grid.shape[0]
    trial = Trial(
        name=raw.name,
        protocol=raw.protocol,
        file=os.path.basename(raw.file),
        t_s=np.arange(n) * T,
        angle_deg=value[0],
        torque_Nm=value[1],
        pulse_width_us=pw,
        load=raw.load,
        plant=raw.plant,
    )
    report = SamplingReport(
        name=raw.name,
        n_samples=n,
        rate_hz=1.0 / step,
        method="fit" if fit else "interpolate",
        half_window_s=w,
        samples_per_window=n_window if fit else 2,
        cutoff_hz=cutoff,
        angle_noise_raw_deg=noise[0],
        torque_noise_raw_Nm=noise[1],
        angle_noise_deg=noise[2],
        torque_noise_Nm=noise[3],
        max_jitter_s=jitter,
        sample_time_s=grid,
        warnings=tuple(said),
    )
    return trial, report


def import_recording(
    raws: list[RawTrial], T_sp_s: float, *, half_window_s: float | None = None, tolerance_s: float | None = None
) -> tuple[Experiment, tuple[SamplingReport, ...]]:
    """Sample every raw trial ([`import_trial`][]) into an [`Experiment`][].

    The experiment's ``angle_noise_deg`` is the load trials' imported angle
    noise, pooled over their samples (``sqrt(sum n_i s_i^2 / sum n_i)``),
    None without load trials or when interpolating.

    **Returns:** ``(experiment, reports)``.
    """
    pairs = [import_trial(r, T_sp_s, half_window_s=half_window_s, tolerance_s=tolerance_s) for r in raws]
    trials = tuple(t for t, _ in pairs)
    reports = tuple(r for _, r in pairs)
    measured = [r for t, r in pairs if t.protocol == "load"]
    noise = None
    if measured and all(r.angle_noise_deg is not None for r in measured):
        n = np.array([r.n_samples for r in measured], float)
        s = np.array([r.angle_noise_deg for r in measured])
        noise = float(np.sqrt(np.sum(n * s**2) / np.sum(n)))
    return Experiment(float(T_sp_s), trials, angle_noise_deg=noise), reports
