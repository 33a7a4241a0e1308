"""`identify.sliding`: the samples a fitted muscle slides in at v = thr,
against the recorded velocities of the same experiment synthesised by the
protocols (an independent path: `protocols.identification_experiment`
simulates its load trials on their own continuous plants), and the warning's
threshold on both sides of it."""

from __future__ import annotations

import warnings

import equinox as eqx
import numpy as np
import pytest

from diffmuscle.identify.data import pack_experiment, trial_velocities
from diffmuscle.identify.sliding import SLIDING_WARN_FRACTION, predicted_sliding, sliding_warning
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
