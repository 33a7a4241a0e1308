"""Identification of partial experiments (Methods B with protocols left
out) on family truths: where the classical start's defaults misspecified
the curves, and where thr's noise-free interval missed the truth (audits,
2026-12-25). Each test fails on the code before its fix."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import one_protocol, synthetic_experiment

from diffmuscle.identify import fit as F
from diffmuscle.truths import truth_family


def test_load_trials_alone_fit_near_the_truth():
    """Load trials alone, noise-free, on three family truths (h2 of both
    signs). Without isometric trains the classical start's recruitment was
    one straight line between the lowest and highest recorded pulse widths,
    u = 0 at the lowest, so no fit could shape it or recruit anything at the
    lowest train: the fit ended at losses 7e-3 to 2e-2 with tau at 64.6 and
    18.4 s and thr at 112 and 95 deg/s on two of them (truths 1 and 5; truth
    values 0.94 s / 11.5 deg/s and 0.84 s / 5.5 deg/s). With a knot at
    every recorded level and u = 0 below the lowest, measured 2026-12-25
    on the 12 truths of `truth_family(6, 11)` and `truth_family(6, 23)`:
    tau within 13 %, h1 within 0.05; thr stays poorly determined by load
    trials alone (up to 12 deg/s off, on a truth with h2 near 0)."""
    fam = truth_family(6, 11)
    exps = [one_protocol(fam[i], "load") for i in (1, 4, 5)]
    for i, r in zip((1, 4, 5), F.fit_many(exps, velocity="dynamic", quiet=True), strict=True):
        truth, got = fam[i].f_velocity, r.params.f_velocity
        assert abs(float(got.thr_deg_per_s) - float(truth.thr_deg_per_s)) < 15.0, i
        assert abs(float(got.tau_s) / float(truth.tau_s) - 1.0) < 0.3, i
        assert abs(float(got.h1) - float(truth.h1)) < 0.08, i
        lacks = [w for w in r.warnings if w.startswith("the experiment lacks")]
        assert len(lacks) == 1, r.warnings
        rc = r.params.recruitment.pulse_width_us
        assert np.asarray(rc).size > 2  # a knot at every recorded level


def test_imposed_trials_alone_give_thr_an_interval_that_holds_it():
    """Imposed trials alone, noise-free (an audit, 2026-12-25): on four of six
    truths with thr 6.7-11.5 deg/s the fit put thr inside the cluster of the
    12 deg/s ramp's velocities (equal up to rounding) and reported that
    micro-gap, 1.4e-13 deg/s wide, as its interval, which missed the truth:
    the misspecified model (its start's knots are defaults) fitted a few of
    the ramp's samples by their last bit. Such an interval now spans the
    cluster and the gaps on both sides: 6 to 20 deg/s here."""
    fam = truth_family(6, 11)
    picks = (1, 2, 3, 4)
    exps = [one_protocol(fam[i], "imposed") for i in picks]
    for i, r in zip(picks, F.fit_many(exps, velocity="dynamic", quiet=True), strict=True):
        lo, hi = r.thr_interval_deg_per_s
        truth = float(fam[i].f_velocity.thr_deg_per_s)
        assert hi - lo > 1.0 and lo <= truth < hi, (i, lo, hi, truth)


def test_a_truth_at_exactly_a_ramp_velocity_is_fitted_exactly():
    """thr at exactly 12 deg/s, the velocity of a ramp (an audit's corner,
    2026-12-24): noise-free, the split inside the ramp's cluster that the
    data's rounding made is found (loss 3e-23), and thr's interval, widened
    across the cluster, holds 12."""
    import equinox as eqx

    from diffmuscle.truths import sample_truth

    truth = eqx.tree_at(lambda p: p.f_velocity.thr_deg_per_s, sample_truth(303), 12.0)  # h2 = -1.4e-5 s/deg
    r = F.fit(synthetic_experiment(truth), velocity="dynamic", quiet=True)
    lo, hi = r.thr_interval_deg_per_s
    assert r.loss < 1e-20 and lo <= 12.0 < hi and hi - lo > 0.1, (r.loss, lo, hi)


@pytest.mark.slow
@pytest.mark.parametrize("family_seed", [11, 23])
def test_an_experiment_without_isometric_trains_keeps_its_error_bars(family_seed):
    """Methods B without its isometric trains (27 of 34 trials), angle sd
    0.02 deg, six family truths. The classical start's recruitment was then
    one straight line with u = 0 at the lowest recorded pulse width, which
    no fit could bend: 53 % of a, tau, h1, h2 and thr lay within 2 standard
    errors of the truth (measured 2026-12-25; 43 % on `truth_family(6,
    23)`). With a knot at every recorded level and u = 0 below the lowest:
    97 % and 93 %, as for the complete experiment with the same seeds.

    Slow (some 40 s a family, most of it compiling the noisy fit for this
    experiment's shape); the default run keeps the start's own checks
    (`test_load_trials_alone_fit_near_the_truth` and
    `test_classical.py`'s recruitment without trains), which fail on the
    old start too."""
    import dataclasses

    fam = truth_family(6, family_seed)
    exps = []
    for i, t in enumerate(fam):
        # a seed per truth: one seed for all gives every truth the same noise, and a shared bias
        ex = synthetic_experiment(t, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=5 + i)
        exps.append(dataclasses.replace(ex, trials=tuple(tr for tr in ex.trials if not tr.name.startswith("iso_train"))))
    z = []
    for t, r in zip(fam, F.fit_many(exps, velocity="dynamic", quiet=True), strict=True):
        assert any(w.startswith("the experiment lacks the classical procedure's isometric trains") for w in r.warnings)
        for k in ("a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s"):
            got, true = (float(getattr(p, k) if k == "a" else getattr(p.f_velocity, k)) for p in (r.params, t))
            z.append((got - true) / r.standard_errors[k])
    z = np.asarray(z).reshape(len(fam), 5)
    assert np.mean(np.abs(z) < 2.0) >= 0.85, np.round(z, 1)
    assert np.all(np.abs(z.mean(axis=0)) < 1.5), np.round(z.mean(axis=0), 2)
