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
"""

from __future__ import annotations

import warnings

import numpy as np

from ..experiment import Experiment, simulate_trial
from ..load import AbstractSecondOrderLoad
from ..model import velocity_deg_per_s
from ..params import MuscleParams
from ..plant import ContinuousPlant

__all__ = ["SLIDING_WARN_FRACTION", "predicted_sliding", "sliding_warning"]

SLIDING_WARN_FRACTION = 0.02  # of the load trials' samples (module docstring)
_ON_THR_REL = 1e-9  # a velocity within this (relative, at least 1 deg/s) of thr is at thr: the plant's clamp, rounded


def predicted_sliding(params: MuscleParams, experiment: Experiment) -> tuple[int, int]:
    """``(sliding, samples)``: how many samples of the experiment's load
    trials `params` (a dynamic velocity factor) slides in at ``v = thr``,
    simulated noise-free on each trial's continuous plant (the default one,
    10 substeps, where the trial names none or the discrete model), and how
    many samples those trials hold. Trials whose load cannot drive the
    continuous plant (direct ``l1..l3``) are left out."""
    thr = float(params.f_velocity.thr_deg_per_s)
    tol = _ON_THR_REL * max(1.0, abs(thr))
    sliding = samples = 0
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
    return sliding, samples


def sliding_warning(params: MuscleParams, experiment: Experiment) -> str | None:
    """A warning for a fit with angle noise whose muscle slides at thr in
    at least `SLIDING_WARN_FRACTION` of the load trials' samples, else None."""
    sliding, samples = predicted_sliding(params, experiment)
    if samples == 0 or sliding < SLIDING_WARN_FRACTION * samples:
        return None
    return (
        f"the fitted muscle slides at v = thr in {sliding} of the load trials' {samples} samples "
        f"({100.0 * sliding / samples:.0f} %): with angle noise thr's interval and error bars can be too narrow on "
        "such muscles (its 95 % interval missed the truth in 16 of 55 fits of muscles sliding in 2 % or more before "
        "the atom's prior was widened on 2026-12-25, in 2 of 28 of other such muscles since; README "
        "'Identification'); trials whose load does not stall the muscle at thr (a stiffer load, wider pulses) would "
        "identify it better"
    )
