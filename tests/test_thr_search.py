"""The least-squares search of thr over the gaps between recorded velocities
(`identify.threshold`): its candidates, the clusters of velocities equal up
to rounding, and the one velocity conversion it shares with the model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle.bench.calibration import recovery
from diffmuscle.identify import fit as F
from diffmuscle.identify import threshold as TH
from diffmuscle.model import velocity_deg_per_s
from diffmuscle.protocols import identification_experiment
from diffmuscle.simulate import simulate_imposed
from diffmuscle.truths import truth_family

ULP = np.spacing(3.0)
# a stretch sliding at 3 deg/s (quotients a few ulp either side), moving samples, a ramp cluster at 6
VELOCITIES = np.array(
    [0.0, 0.0, 1.0, 2.0, 3.0 - 2 * ULP, 3.0 - ULP, 3.0, 3.0, 3.0 + ULP, 3.0 + 3 * ULP, 4.5, 6.0, 6.0 + 8 * np.spacing(6.0)]
)


def test_clusters_group_values_equal_up_to_rounding():
    got = TH._clusters(VELOCITIES)
    assert [list(c) for c in got] == [
        [1.0],
        [2.0],
        [3.0 - 2 * ULP, 3.0 - ULP, 3.0, 3.0 + ULP, 3.0 + 3 * ULP],
        [4.5],
        [6.0, 6.0 + 8 * np.spacing(6.0)],
    ]


def test_candidates_are_the_gaps_between_clusters_and_a_split_of_each_cluster():
    cand = TH._thr_candidates(VELOCITIES)
    assert np.all(np.diff(cand) > 0)
    macro = [0.5, 1.5, 2.5, 0.5 * (3.0 + 3 * ULP + 4.5), 0.5 * (4.5 + 6.0), 6.0 + 1.0]
    for c in macro:
        assert np.any(np.abs(cand - c) < 1e-12), c
    # inside the sliding cluster: at most three of its inner gaps (a quarter, half, three quarters), the middle one
    sliding = TH._clusters(VELOCITIES)[2]
    inner = TH._midpoints(sliding[:-1], sliding[1:])
    got = cand[(cand > sliding[0]) & (cand < sliding[-1])]
    assert set(got) <= set(inner) and 1 <= got.size <= 3
    assert inner[2] in got
    # each candidate stands for one gap: no two in the same gap
    gaps = [F.velocity_gap(VELOCITIES, float(c)) for c in cand]
    assert len(set(gaps)) == len(gaps)


@pytest.mark.parametrize("thr", [2.5, 3.0, 0.5 * (3.0 + 3 * ULP + 4.5)])
def test_micro_candidates_are_every_gap_of_the_cluster_at_thr(thr):
    micro = TH._micro_candidates(VELOCITIES, thr)
    sliding = TH._clusters(VELOCITIES)[2]
    np.testing.assert_array_equal(micro, TH._midpoints(sliding[:-1], sliding[1:]))
    # each inside its own gap, adjacent floats included (a midpoint there rounds to an end)
    assert all(
        F.velocity_gap(VELOCITIES, float(m)) == (lo, hi) for m, lo, hi in zip(micro, sliding[:-1], sliding[1:], strict=True)
    )
    # far from any multi-valued cluster: nothing to refine
    assert TH._micro_candidates(VELOCITIES, 1.5).size == 0


def test_thr_gap_widens_across_a_cluster_of_imposed_velocities_alone():
    """thr inside the ramp's cluster at 6 deg/s (no load trial's velocity in
    it): the interval runs from the velocity below the cluster to the one
    above. Inside the sliding cluster at 3 (load trials' velocities) and in
    an ordinary gap it is the gap itself."""
    sliding = TH._clusters(VELOCITIES)[2]
    ramp = TH._clusters(VELOCITIES)[4]
    free = np.concatenate([[1.0, 4.5], sliding])  # the load trials' velocities
    inside_ramp = float(TH._midpoints(ramp[:-1], ramp[1:])[0])
    assert F.velocity_gap(VELOCITIES, inside_ramp) == (ramp[0], ramp[1])  # 8 ulp wide
    assert TH.thr_gap(VELOCITIES, free, inside_ramp) == (4.5, None)  # nothing above the ramp
    assert TH.thr_gap(VELOCITIES, np.concatenate([free, ramp]), inside_ramp) == (ramp[0], ramp[1])
    inside_sliding = float(TH._midpoints(sliding[1:2], sliding[2:3])[0])
    assert TH.thr_gap(VELOCITIES, free, inside_sliding) == F.velocity_gap(VELOCITIES, inside_sliding) == (sliding[1], sliding[2])
    assert TH.thr_gap(VELOCITIES, free, 5.0) == F.velocity_gap(VELOCITIES, 5.0) == (4.5, 6.0)


def test_recorded_velocities_are_the_models_to_the_last_bit():
    # the old conversion (a division by T_sp) disagreed with the model's step (a product with 1/T_sp)
    # in one sample of this experiment, enough to put a sliding sample on the other side of thr
    truth = truth_family(3, 1)[0]
    exp = identification_experiment(truth)
    data = F.pack_experiment(exp)
    out = jax.vmap(lambda a: simulate_imposed(truth, a, jnp.zeros_like(a)))(data.angle_deg)
    np.testing.assert_array_equal(F.trial_velocities(data, exp.T_sp_s), np.asarray(out.velocity_deg_per_s)[:, :])
    angle = np.asarray(data.angle_deg)
    old = np.diff(angle, axis=1) / exp.T_sp_s
    assert np.any(old != velocity_deg_per_s(angle[:, 1:], angle[:, :-1], exp.T_sp_s))


def test_noise_free_fit_finds_thr_among_a_sliding_stretchs_rounded_quotients():
    # family truth 1 of seed 1: 7.79 deg/s, its true gap 5.7e-13 deg/s wide among the quotients of samples
    # sliding at thr; rounded to 12 decimals those merged, and the search landed in a neighbouring gap with tau
    # 0.5 % off (loss 2.3e-6 against the truth's 0)
    truth = truth_family(30, 1)[1]
    table = recovery([truth], fit_fn=lambda e: F.fit(e, velocity="dynamic", quiet=True))
    rec = table.records[0]
    assert rec.thr_in_true_gap and rec.recovered, table.format()
    assert rec.worst_relative_error < 1e-8, table.format()


def test_an_unstimulated_trials_velocities_bound_no_gap():
    """A trial without stimulation (the passive sinusoid) has no activation
    whatever the parameters, so its velocities are left out of the gaps thr
    is searched and bounded in; the stimulated trials' are all kept."""
    truth = truth_family(3, 1)[0]
    exp = identification_experiment(truth)
    data = F.pack_experiment(exp)
    stimulated = np.any(np.asarray(data.stim) != 0, axis=1)
    assert 0 < stimulated.sum() < stimulated.size  # the sinusoid is not stimulated
    all_v = F.trial_velocities(data, exp.T_sp_s)
    mask = np.asarray(data.mask) > 0
    np.testing.assert_array_equal(F.recorded_velocities(data, exp.T_sp_s), all_v[mask & stimulated[:, None]])


@pytest.mark.filterwarnings("ignore::diffmuscle.errors.StabilityWarning")  # h2 < 0: its load trials warn
def test_noise_free_thr_interval_is_not_a_gap_between_passive_velocities():
    """Family truth 2 of `truth_family(5, 42)`, noise-free: the fit had put
    thr in a 1.4e-13 deg/s gap between two velocities of the passive
    sinusoid (where activation is 0, so thr changes nothing there) and
    reported that gap as its interval, excluding the truth 0.09 deg/s away
    (loss 8e-23 at both; an audit, 2026-12-24). Bounded by stimulated
    samples only, the interval is the whole gap of equal loss, and holds it."""
    truth = truth_family(5, 42)[2]
    result = F.fit(identification_experiment(truth), quiet=True)
    lo, hi = result.thr_interval_deg_per_s
    thr = float(truth.f_velocity.thr_deg_per_s)
    assert lo <= thr < hi and hi - lo > 0.1, (lo, hi, thr)
