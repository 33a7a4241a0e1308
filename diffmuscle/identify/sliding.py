"""How much of an experiment's load trials a fitted muscle slides at thr.

On the physical plant the dynamic velocity factor jumps at ``v = thr``
(docs/model.md, "Stability, and the physical plant"): a loaded muscle
whose torque cannot settle on either side of the jump slides at exactly
``v = thr`` for a while, and its recorded velocities pile up there. With
angle noise the errors-in-variables likelihood does not model such a pile
well: measured 2026-12-24 on 35 truths (family draws and corners) x 1-8
noise seeds at 0.02 and 0.1 deg, thr's 95 % interval missed the truth in
16 of 55 fits of truths whose noise-free load trials slide in 2 % or more
of their samples, against 3 of 58 below 2 % (README, "Identification").
Since logit q's prior was widened (2026-12-25, `eiv._LOGIT_Q_PRIOR_SD`),
on two other families at 0.02 deg: 2 of 28 fits of such truths, 0 of 20
below 2 %.
`predicted_sliding` counts the samples the fitted muscle slides in, so a
fit can say when its thr interval is not to be trusted.

The count is scale-free: a sample is at thr when its velocity is within a
relative tolerance of thr, and no torque enters the test, so a muscle whose
torques are all scaled by s (f_angle, M_p0, C_p / s) on loads scaled to
match (C / s) slides in the same samples. It is a count of the *simulated*
motion on the trials' declared loads, though: where that motion does not
follow the recorded angles at all (a torque column in other units than the
loads' C, e.g. 1e4 times the torque on the same load drives it 200 deg
further, against its stop, where it slides at thr in half the samples), the
count says nothing of the recording, and `sliding_warning` says that
instead of a warning on thr's interval.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ..experiment import Experiment, simulate_trial
from ..load import AbstractSecondOrderLoad
from ..model import velocity_deg_per_s
from ..params import MuscleParams
from ..plant import ContinuousPlant

__all__ = ["SLIDING_WARN_FRACTION", "SimulatedLoadTrials", "predicted_sliding", "simulate_load_trials", "sliding_warning"]

SLIDING_WARN_FRACTION = 0.02  # of the load trials' samples (module docstring)
_ON_THR_REL = 1e-9  # a velocity within this (relative, at least 1 deg/s) of thr is at thr: the plant's clamp, rounded


@dataclasses.dataclass(frozen=True)
class SimulatedLoadTrials:
    """The experiment's load trials simulated noise-free with a muscle
    (`simulate_load_trials`): `sliding` samples at ``v = thr`` of `samples`;
    `rms_deg`, the root mean square of simulated minus recorded angles over
    the recorded (finite) samples; `spread_deg`, the recorded angles' own
    root mean square about each trial's mean (what a constant per trial
    would leave). NaN where no sample was recorded."""

    sliding: int
    samples: int
    rms_deg: float
    spread_deg: float

    @property
    def follows_recording(self) -> bool:
        """Whether the simulation follows the recorded angles better than a
        constant per trial would: where it does not (or no angle is
        recorded), the slide count is not of the recorded motion."""
        return bool(self.rms_deg < self.spread_deg)


def simulate_load_trials(params: MuscleParams, experiment: Experiment) -> SimulatedLoadTrials:
    """The experiment's load trials simulated noise-free with `params` (a
    dynamic velocity factor) on each trial's continuous plant (the default
    one, 10 substeps, where the trial names none or the discrete model): the
    samples it slides in at ``v = thr`` and how far it is from the recorded
    angles (`SimulatedLoadTrials`). Trials whose load cannot drive the
    continuous plant (direct ``l1..l3``) are left out."""
    thr = float(params.f_velocity.thr_deg_per_s)
    tol = _ON_THR_REL * max(1.0, abs(thr))
    sliding = samples = 0
    err2 = dev2 = 0.0
    recorded = 0
    for trial in experiment.trials:
        if trial.protocol != "load" or not isinstance(trial.load, AbstractSecondOrderLoad):
            continue
        plant = trial.plant if isinstance(trial.plant, ContinuousPlant) else ContinuousPlant()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the fit has said what there is to say of the parameters
            angle = np.asarray(simulate_trial(params, trial, plant).angle_deg, dtype=float)
        v = np.asarray(velocity_deg_per_s(angle[1:], angle[:-1], experiment.T_sp_s))
        sliding += int(np.count_nonzero(np.abs(v - thr) <= tol))
        samples += angle.size
        rec = np.asarray(trial.angle_deg, dtype=float)
        ok = np.isfinite(rec)
        if ok.any():
            err2 += float(np.sum((angle[ok] - rec[ok]) ** 2))
            dev2 += float(np.sum((rec[ok] - rec[ok].mean()) ** 2))
            recorded += int(ok.sum())
    nan = float("nan")
    rms, spread = (np.sqrt(err2 / recorded), np.sqrt(dev2 / recorded)) if recorded else (nan, nan)
    return SimulatedLoadTrials(sliding, samples, float(rms), float(spread))


def predicted_sliding(params: MuscleParams, experiment: Experiment) -> tuple[int, int]:
    """``(sliding, samples)``: how many samples of the experiment's load
    trials `params` (a dynamic velocity factor) slides in at ``v = thr``,
    simulated noise-free as `simulate_load_trials` does, and how many
    samples those trials hold."""
    sim = simulate_load_trials(params, experiment)
    return sim.sliding, sim.samples


def sliding_warning(params: MuscleParams, experiment: Experiment) -> str | None:
    """A warning for a fit with angle noise whose muscle slides at thr in
    at least `SLIDING_WARN_FRACTION` of the load trials' samples, else None.
    Where the simulation on the declared loads does not follow the recorded
    angles (`SimulatedLoadTrials.follows_recording`), the count is of a
    motion the recording does not show, and the warning says so instead."""
    sim = simulate_load_trials(params, experiment)
    sliding, samples = sim.sliding, sim.samples
    if samples == 0 or sliding < SLIDING_WARN_FRACTION * samples:
        return None
    if not sim.follows_recording:
        return (
            f"the fitted muscle, simulated on the load trials' declared loads, slides at v = thr in {sliding} of their "
            f"{samples} samples ({100.0 * sliding / samples:.0f} %), but that simulation does not follow the recorded "
            f"angles (rms {sim.rms_deg:.3g} deg from them, more than their own spread, {sim.spread_deg:.3g} deg): the "
            "count is of a motion the recording does not show, and says nothing of thr's interval; the loads' C, zeta "
            "and f_n may not be those the trials were recorded on, or the torques may be in other units than the "
            "loads' C (deg/(N*m))"
        )
    return (
        f"the fitted muscle slides at v = thr in {sliding} of the load trials' {samples} samples "
        f"({100.0 * sliding / samples:.0f} %): with angle noise thr's interval and error bars can be too narrow on "
        "such muscles (its 95 % interval missed the truth in 16 of 55 fits of muscles sliding in 2 % or more before "
        "the atom's prior was widened on 2026-12-25, in 2 of 28 of other such muscles since; README "
        "'Identification'); trials whose load does not stall the muscle at thr (a stiffer load, wider pulses) would "
        "identify it better"
    )
