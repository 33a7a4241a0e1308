"""The truth family (`diffmuscle.truths`): ranges, determinism, shapes of the
curves, and that every checked truth gives a finite synthetic experiment
that crosses its threshold (about 10 s)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from diffmuscle import StabilityWarning, truths
from diffmuscle.protocols import identification_experiment
from diffmuscle.truths import CORNERS, RANGES, experiment_problems, sample_truth, truth_family, truth_values


def _in(x, name, tol=1e-12):
    lo, hi = RANGES[name]
    return lo - tol <= x <= hi + tol


def _check_ranges(tr):
    v = truth_values(tr)
    for name in ("f_an_hz", "tau_s", "h1", "h2_s_per_deg", "h3_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm"):
        assert _in(v[name], name), (name, v[name])
    assert math.isclose(v["a"], math.exp(-2 * math.pi * v["f_an_hz"] * 0.1), rel_tol=1e-12)
    fa = np.asarray(tr.f_angle.torque_Nm)
    np.testing.assert_array_equal(np.asarray(tr.f_angle.angle_deg), truths.F_ANGLE_KNOTS_DEG)
    assert np.all(fa > 0) and RANGES["f_angle_peak_Nm"][0] * 0.97 <= fa.max() <= RANGES["f_angle_peak_Nm"][1]
    assert fa.min() >= 0.28 * fa.max()
    pw, u = np.asarray(tr.recruitment.pulse_width_us), np.asarray(tr.recruitment.u)
    assert pw.shape == u.shape == (7,)
    assert _in(pw[0], "recruitment_threshold_us") and _in(pw[-1], "recruitment_saturation_us")
    assert np.all(np.diff(pw) > 0) and np.all(np.diff(u) > 0)
    assert u[0] == 0.0 and u[-1] == 1.0


def test_ranges_over_many_unchecked_samples():
    rng = np.random.default_rng(123)
    samples = [sample_truth(rng, check=False) for _ in range(300)]
    for tr in samples:
        _check_ranges(tr)
    h2 = np.array([truth_values(t)["h2_s_per_deg"] for t in samples])
    thr = np.array([truth_values(t)["thr_deg_per_s"] for t in samples])
    assert np.mean(h2 < -1e-4) > 0.1 and np.mean(np.abs(h2) <= 1e-4) > 0.1 and np.mean(h2 > 1e-4) > 0.5
    # thr spread over its range and off any grid (no two alike, none on a 0.01 grid)
    assert thr.min() < 4.5 and thr.max() > 11.5 and np.unique(thr).size == thr.size
    assert np.all(np.abs(thr * 100 - np.round(thr * 100)) > 1e-9)


def test_determinism_by_seed():
    a, b = sample_truth(5, check=False), sample_truth(5, check=False)
    assert truth_values(a) == truth_values(b)
    assert truth_values(sample_truth(6, check=False)) != truth_values(a)
    f1, f2 = truth_family(4, 11, check=False), truth_family(4, 11, check=False)
    for x, y in zip(f1, f2, strict=True):
        assert truth_values(x) == truth_values(y)
        np.testing.assert_array_equal(np.asarray(x.recruitment.u), np.asarray(y.recruitment.u))
        np.testing.assert_array_equal(np.asarray(x.f_angle.torque_Nm), np.asarray(y.f_angle.torque_Nm))
    assert truth_values(truth_family(4, 12, check=False)[0]) != truth_values(f1[0])


@pytest.mark.parametrize("seed", range(6))
def test_small_family_has_both_signs_and_zero_of_h2(seed):
    h2 = np.array([truth_values(t)["h2_s_per_deg"] for t in truth_family(5, seed, check=False)])
    assert np.any(h2 < 0) and np.any(np.abs(h2) <= 1e-4) and np.any(h2 > 1e-4), h2


def test_corners():
    fam = truth_family(len(CORNERS) + 1, 3, corners=True, check=False)
    v = [truth_values(t) for t in fam]
    assert [x["h2_s_per_deg"] for x in v[:3]] == [-0.001, 0.0, 0.003]
    assert v[3]["thr_deg_per_s"] == 6.0005 and v[4]["thr_deg_per_s"] == 11.9995
    u = np.asarray(fam[5].recruitment.u)
    assert np.all(np.diff(u) > 0) and u[-3] > 0.99  # strongly saturating, still strictly increasing
    for tr in fam:
        _check_ranges(tr)


def test_checked_family_gives_finite_experiments_crossing_thr():
    fam = truth_family(len(CORNERS) + 2, 0, corners=True)  # checked
    for i, tr in enumerate(fam):
        _check_ranges(tr)
        thr = truth_values(tr)["thr_deg_per_s"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StabilityWarning)  # h2 < 0
            exp = identification_experiment(tr, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=i)
        assert experiment_problems(tr, exp) == []
        for t in exp.trials:
            assert np.all(np.isfinite(t.angle_deg)) and np.all(np.isfinite(t.torque_Nm))
        v = np.concatenate([np.diff(t.angle_deg) / exp.T_sp_s for t in exp.by_protocol("load")])
        assert np.sum(v > thr) >= 10 and np.sum((v > 0) & (v <= thr)) >= 10


def test_rejected_draws_are_resampled(monkeypatch):
    calls = []

    def flaky(truth, experiment=None):
        calls.append(truth_values(truth))
        return ["bad"] if len(calls) < 3 else []

    monkeypatch.setattr(truths, "experiment_problems", flaky)
    tr = sample_truth(9)
    assert len(calls) == 3 and truth_values(tr) == calls[-1] and calls[0] != calls[-1]
    # overrides survive the redraws
    calls.clear()
    tr = sample_truth(9, overrides={"h2_s_per_deg": 0.0})
    assert truth_values(tr)["h2_s_per_deg"] == 0.0 and len(calls) == 3
    monkeypatch.setattr(truths, "experiment_problems", lambda truth, experiment=None: ["always bad"])
    with pytest.raises(RuntimeError, match="no acceptable truth"):
        sample_truth(9)


def test_problems_are_found():
    tr = sample_truth(2, check=False, overrides={"thr_deg_per_s": 500.0})
    probs = experiment_problems(tr)
    assert any("above thr" in p for p in probs), probs
    with pytest.raises(ValueError, match="unknown override"):
        sample_truth(2, overrides={"thr": 1.0})
