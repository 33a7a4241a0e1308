"""`identify.sliding`: the samples a fitted muscle slides in at v = thr,
against the recorded velocities of the same experiment synthesised by the
protocols (an independent path: `protocols.identification_experiment`
simulates its load trials on their own continuous plants), and the warning's
threshold on both sides of it."""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import numpy as np
import pytest

from diffmuscle.identify.data import pack_experiment, trial_velocities
from diffmuscle.identify.sliding import SLIDING_WARN_FRACTION, predicted_sliding, sliding_warning
from diffmuscle.load import NaturalLoad
from diffmuscle.protocols import identification_experiment
from diffmuscle.truths import sample_truth


def _truth(thr: float | None = None):
    t = sample_truth(303)  # thr 4.86 deg/s: 3 of 875 load samples slide
    return t if thr is None else eqx.tree_at(lambda p: p.f_velocity.thr_deg_per_s, t, np.float64(thr))


def _recorded_sliding(truth, exp) -> tuple[int, int]:
    data = pack_experiment(exp)
    v = trial_velocities(data, exp.T_sp_s)
    load = np.array([t.protocol == "load" for t in exp.trials])
    valid = (np.asarray(data.mask) > 0) & load[:, None]
    on = np.abs(v[:, 1:] - float(truth.f_velocity.thr_deg_per_s)) <= 1e-9 * max(1.0, float(truth.f_velocity.thr_deg_per_s))
    return int(np.count_nonzero(on & valid[:, 1:])), int(valid.sum())


@pytest.mark.parametrize("thr, warns", [(None, False), (2.3, True)])
def test_predicted_sliding_counts_the_recorded_pile_at_thr(thr, warns):
    truth = _truth(thr)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # h2 < 0: the synthesis warns of negative damping
        exp = identification_experiment(truth)
    sliding, samples = predicted_sliding(truth, exp)
    assert (sliding, samples) == _recorded_sliding(truth, exp)
    assert (sliding >= SLIDING_WARN_FRACTION * samples) == warns
    said = sliding_warning(truth, exp)
    assert (said is not None) == warns
    if warns:
        assert f"slides at v = thr in {sliding} of the load trials' {samples} samples" in said


def _scaled(truth, exp, s: float, scale_loads: bool):
    """`truth` with every torque scaled by `s` (f_angle, M_p0, and C_p / s),
    and `exp` with its loads' compliance C / s (the same zeta and f_n) where
    `scale_loads`, so the motion is the same; else the loads as they are."""
    muscle = eqx.tree_at(
        lambda p: (p.f_angle.torque_Nm, p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm),
        truth,
        (truth.f_angle.torque_Nm * s, truth.passive.M_p0_Nm * s, truth.passive.C_p_deg_per_Nm / s),
    )
    if not scale_loads:
        return muscle, exp
    trials = []
    for t in exp.trials:
        if t.protocol == "load":
            ld = t.load
            t = dataclasses.replace(
                t,
                load=NaturalLoad(ld.C_deg_per_Nm / s, ld.zeta, ld.f_n_hz, ld.phi_nom_deg, ld.transform),
                torque_Nm=t.torque_Nm * s,
            )
        trials.append(t)
    return muscle, dataclasses.replace(exp, trials=tuple(trials))


def test_predicted_sliding_is_scale_free_in_torque():
    """The same motion with every torque 1e4 (and 1e-4) times larger slides
    in the same samples: the test at thr is relative, no torque enters."""
    truth = _truth(2.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exp = identification_experiment(truth)
    sliding, samples = predicted_sliding(truth, exp)
    assert sliding >= SLIDING_WARN_FRACTION * samples
    said = sliding_warning(truth, exp)
    for s in (1e4, 1e-4):
        muscle, scaled = _scaled(truth, exp, s, scale_loads=True)
        assert predicted_sliding(muscle, scaled) == (sliding, samples)
        assert sliding_warning(muscle, scaled) == said


def test_sliding_warning_of_a_motion_the_recording_does_not_show():
    """A muscle 1e4 times stronger on the same loads (torques recorded in
    other units) is driven far from the recorded angles and slides at thr:
    the warning says the count is not of the recording, not that thr's
    interval is too narrow (it said 'slides at v = thr in 470 of 875
    samples' of such a fit)."""
    truth = _truth()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exp = identification_experiment(truth)
    assert sliding_warning(truth, exp) is None
    muscle, _ = _scaled(truth, exp, 1e4, scale_loads=False)
    sliding, samples = predicted_sliding(muscle, exp)
    assert sliding >= SLIDING_WARN_FRACTION * samples
    said = sliding_warning(muscle, exp)
    assert said is not None and "does not follow the recorded angles" in said
    assert "thr's interval and error bars can be too narrow" not in said
