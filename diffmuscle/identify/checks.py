"""Checks of a fit's start against the experiment, run before any fitting.

The gradient fit keeps the start's recruitment pulse-width knots fixed and
fits u at them (`identify.fit`): a recorded pulse width above the last knot
gets u = 1 and one below the first knot u = 0, whatever the fit does. A
start whose knots do not span the recorded pulse widths can therefore not
fit those samples, and the fit still reports ``converged`` (with the knots
halved: converged at 200x the optimal loss, tau 6.15 s against 1.09 s).
"""

from __future__ import annotations

import numpy as np

from ..experiment import Experiment
from ..params import Recruitment
from .uncertainty import baseline_sd

__all__ = [
    "recorded_pulse_width_range",
    "recruitment_knots_problem",
    "shared_pulse_width_problem",
    "duplicated_trials_problem",
    "FAR_BEYOND_SPAN",
]

# A recorded width within this of a knot counts as on it (CSV rounding).
_TOL_US = 1e-6
# "Far outside": the recorded widths reach beyond an end knot by more than
# this fraction of the knots' span (last - first). Halved knots (25 .. 100 us
# for recordings at 50 .. 200 us) reach 1.33 spans beyond; a start from an
# earlier fit, whose knots end at the widest sub-threshold train and the
# narrowest saturated one, reaches a train spacing or two (0.15 .. 0.3).
FAR_BEYOND_SPAN = 0.5


def recorded_pulse_width_range(experiment: Experiment) -> tuple[float, float, np.ndarray] | None:
    """``(lowest, highest, widths)``: the range (us) of the experiment's
    stimulating pulse widths (> 0; 0 is no stimulus, NaN a missing sample)
    and all of them, shape `(n,)`; None if no trial records any (every trial
    gives `u`, or stimulates with 0 only)."""
    parts = []
    for t in experiment.trials:
        if t.pulse_width_us is None:
            continue
        pw = np.asarray(t.pulse_width_us, dtype=float)
        parts.append(pw[np.isfinite(pw) & (pw > 0)])
    widths = np.concatenate(parts) if parts else np.zeros(0)
    if widths.size == 0:
        return None
    return float(widths.min()), float(widths.max()), widths


def recruitment_knots_problem(recruitment: Recruitment, experiment: Experiment) -> tuple[str, str] | None:
    """Whether a start's recruitment knots span the recorded pulse widths.

    **Returns:** None if the knots span the experiment's stimulating pulse
    widths (the first knot, the threshold, at or below the lowest; the last,
    saturation, at or above the highest; within 1e-6 us), else
    ``(severity, sentence)``: severity ``"far"`` where no recorded width lies
    within the knots or the recorded widths reach beyond an end knot by more
    than `FAR_BEYOND_SPAN` of the knots' span, ``"outside"`` otherwise (a few
    sub-threshold or saturated trains beyond the knots are common). The
    sentence names both ranges and the fix; the caller decides what each
    severity means (`diffmuscle fit --init` refuses ``"far"`` where the
    recruitment is free, and warns otherwise).
    """
    rng = recorded_pulse_width_range(experiment)
    if rng is None:
        return None  # no pulse widths recorded: the curve is never used
    lo, hi, widths = rng
    knots = np.asarray(recruitment.pulse_width_us, dtype=float)
    first, last = float(knots[0]), float(knots[-1])
    above = widths > last + _TOL_US
    below = widths < first - _TOL_US
    if not (above.any() or below.any()):
        return None
    span = last - first
    reach = max(hi - last, first - lo) / span
    far = bool(np.all(above | below)) or reach > FAR_BEYOND_SPAN
    sides = []
    if above.any():
        sides.append(f"{int(above.sum())} get u = 1 (above the last knot, saturation)")
    if below.any():
        sides.append(f"{int(below.sum())} get u = 0 (below the first knot, threshold)")
    how = (
        f"far outside (beyond an end knot by {reach:.2g} of the knots' span)"
        if far
        else f"outside (beyond an end knot by {reach:.2g} of the knots' span)"
    )
    sentence = (
        f"recruitment.pulse_width_us knots span {first:g} .. {last:g} us but the experiment stimulates at "
        f"{lo:g} .. {hi:g} us, {how}: of {widths.size} stimulated samples {' and '.join(sides)} whatever the fit does, "
        "since it keeps the knots' pulse widths and fits u at them. Place the knots to span the recorded widths, or "
        "fit without --init (the classical start places them from the recorded trains)"
    )
    return ("far" if far else "outside"), sentence


def shared_pulse_width_problem(experiment: Experiment) -> str | None:
    """A sentence where every stimulating pulse width of the experiment is
    the same one (within 1e-6 us), else None.

    The isometric trials and the load trials are then there, but at one
    width: the isometric trains of step 1 need several, and every load trial
    is at the maximal width (a loaded burst, no loaded train), so the
    recruitment curve is not identified. Said so rather than "the experiment
    lacks isometric trains, loaded trains", which reads as if those trials
    were absent (the audit's pw_equal, pw_below_thr, pw_saturated)."""
    rng = recorded_pulse_width_range(experiment)
    if rng is None or rng[1] - rng[0] > _TOL_US:
        return None
    return (
        f"every stimulated trial shares one pulse width ({rng[0]:g} us), so the recruitment curve is not identified: "
        "the isometric trials cannot form trains at several widths (step 1) and every load trial is at the maximal "
        "width (no loaded trains, eq. 17); the curve is a stated straight line. Record isometric trains at several "
        "pulse widths to identify it"
    )


def duplicated_trials_problem(experiment: Experiment) -> str | None:
    """A sentence naming the trials that hold exactly the samples of an
    earlier trial (the same angles, torques and stimulation, missing samples
    in the same places), else None.

    The fit takes every trial as an independent recording, so a copy counts
    its samples twice and narrows every error bar by up to sqrt(2) with no
    new information (an audit's trial copied under two new names was
    accepted without a word, 2026-12-25). Real repetitions differ in their
    noise; only a copy is identical. Noise-free data (the torques' resting
    baselines exactly constant, `uncertainty.baseline_sd`) are not checked:
    there two trials can coincide (the first samples of an isometric burst
    and train at one angle), and error bars of noise-free data say nothing."""

    def stim(t):
        return t.pulse_width_us if t.u is None else t.u

    trials = experiment.trials
    if len(trials) < 2:
        return None
    n = max(t.angle_deg.shape[0] for t in trials)
    torque, stims, mask = np.zeros((len(trials), n)), np.zeros((len(trials), n)), np.zeros((len(trials), n))
    for b, t in enumerate(trials):
        k = t.angle_deg.shape[0]
        torque[b, :k], stims[b, :k], mask[b, :k] = t.torque_Nm, stim(t), 1.0
    sd = baseline_sd(torque, mask, stims)
    if sd is None or sd == 0.0:
        return None

    copies = []
    for j, t in enumerate(experiment.trials):
        for first in experiment.trials[:j]:
            if (
                t.angle_deg.shape == first.angle_deg.shape
                and (t.u is None) == (first.u is None)
                and all(
                    np.array_equal(np.asarray(x, float), np.asarray(y, float), equal_nan=True)
                    for x, y in ((t.angle_deg, first.angle_deg), (t.torque_Nm, first.torque_Nm), (stim(t), stim(first)))
                )
            ):
                copies.append(f"{t.name!r} of {first.name!r}")
                break
    if not copies:
        return None
    return (
        f"{len(copies)} trial(s) are exact copies of an earlier one ({', '.join(copies[:5])}"
        f"{', ...' if len(copies) > 5 else ''}): the fit counts their samples twice, so its error bars are too narrow; "
        "leave the copies out (repetitions of a protocol differ in their noise)"
    )
