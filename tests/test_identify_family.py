"""Identification on a family of muscles, not on one (issue 11).

The default run fits a few family truths chosen at the awkward corners (h2
of both signs and 0, thr just above a ramp velocity, thr low) and checks
(1) noise-free recovery: every parameter within 1 %, h2 within 1e-5 s/deg,
thr in its true gap; (2) calibration at angle sd 0.02 deg: the truth within
2 standard errors for at least 85 % of the scalar estimates and thr's
interval holding the truth in at least 5 of 6 fits, no scalar with a mean z
beyond +-1. The estimator before the errors-in-variables likelihood put 60 %
of tau's estimates and 20 % of thr's intervals there on this family; the
interval along the quadratic model's ridge, before the exact profile, held
the truth of thr 6.3 (a maximum pressed against the 6 deg/s ramp) in about
half of the fits.
The `slow` tests run the issue's full sweeps (`pytest -m slow`).
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import one_protocol, synthetic_experiment

from diffmuscle.bench.calibration import calibration, recovery
from diffmuscle.identify import eiv, objective
from diffmuscle.identify import fit as F
from diffmuscle.protocols import identification_experiment
from diffmuscle.truths import truth_family

SCALARS = ("a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm")


def _fit(experiment):
    return F.fit(experiment, velocity="dynamic", quiet=True)


def _check_calibration(table, min_coverage, max_abs_mean_z, min_interval, per_scalar=False, all_se=True):
    """The scalars' pooled coverage of 2 SE (or, `per_scalar`, every
    scalar's own, as issue 11's goal states it), their mean z and thr's
    interval coverage."""
    summary = table.summary()
    z = np.concatenate([table.z[table.parameter == name] for name in SCALARS])
    z = z[np.isfinite(z)]
    coverage = float(np.mean(np.abs(z) <= 2.0))
    means = {name: summary[name]["mean_z"] for name in SCALARS}
    thr_hits = table.in_interval[table.parameter == "thr_deg_per_s"]
    if all_se:
        assert z.size == len(SCALARS) * len(thr_hits), "every scalar needs a standard error"
    assert coverage >= min_coverage, (coverage, means)
    if per_scalar:
        covs = {name: summary[name]["coverage_2se"] for name in SCALARS}
        assert all(c >= min_coverage for c in covs.values()), covs
    assert all(abs(m) <= max_abs_mean_z for m in means.values()), means
    assert np.mean(thr_hits) >= min_interval, thr_hits


def test_noise_free_family_corners_are_recovered():
    corners = truth_family(5, 0, corners=True)
    truths = [corners[0], corners[2], corners[3]]  # h2 -0.001; h2 +0.003; thr 6.0005 just above the 6 deg/s ramp
    table = recovery(truths, fit_fn=_fit)
    assert table.share_recovered == 1.0, table.format()


def test_error_bars_calibrated_on_family_truths_at_002_deg():
    family = truth_family(5, 0)
    truths = [family[1], family[4]]  # thr 4.3 deg/s (low), and thr 6.3 deg/s with h2 +0.0023 s/deg
    # one by one: the programs of a single fit, which the module's other fits share (the
    # batched path, fit_many, is `test_fit_many_is_the_fits_one_by_one`'s)
    table = calibration(truths, range(3), noise_angle_deg=0.02, noise_torque_frac=0.01, fit_fn=_fit)
    _check_calibration(table, min_coverage=0.85, max_abs_mean_z=1.0, min_interval=5 / 6)


def test_thr_interval_holds_a_truth_whose_sliding_samples_lie_below_thr():
    """`truth_family(6, 11)[5]` (thr 5.51 deg/s, h2 < 0, just below the 6
    deg/s ramp) slides at thr in 25 of its load trials' samples, and the
    synthetic torque puts all 25 on the lower branch (the quotients' rounding),
    so the atom at thr wants q near 0. The prior on logit q (sd 2) then cost
    over a nat at the truth, and thr's 95 % interval held the truth in 1 of
    these 4 fits (the maximum on the 6 deg/s wall, the interval [5.6, 6) and
    narrower; measured 2026-12-25); with sd 10, 4 of 4. Fitted one by one: a
    single fit's programs, which the module's other fits share."""
    truth = truth_family(6, 11)[5]
    thr = float(truth.f_velocity.thr_deg_per_s)
    held = []
    for s in range(4):
        r = _fit(synthetic_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=100 * s + 5))
        lo, hi = r.thr_interval_deg_per_s
        held.append((round(lo, 3), round(hi, 3)) if not lo <= thr <= hi else True)
        assert r.converged
    assert all(h is True for h in held), (thr, held)


@pytest.fixture(scope="module")
def noisy_fit():
    """One noisy experiment of a family truth (h2 > 0) and its fit alone,
    shared by the no-retrace test (its first fit) and the batch test."""
    truth = truth_family(5, 0)[3]
    experiment = identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=11)
    return truth, experiment, _fit(experiment)


def test_second_noisy_fit_of_same_shaped_data_compiles_nothing(monkeypatch, noisy_fit):
    truth, _, _ = noisy_fit  # its fit compiled every program a fit of this shape needs
    traced = []
    teacher, likelihood = objective.teacher_torque, eiv.branch_log_contributions
    # a Python call of either happens only while JAX traces: a compiled program runs neither
    monkeypatch.setattr(objective, "teacher_torque", lambda *a, **k: traced.append("teacher") or teacher(*a, **k))
    monkeypatch.setattr(eiv, "branch_log_contributions", lambda *a, **k: traced.append("likelihood") or likelihood(*a, **k))
    res = _fit(identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=12))
    assert traced == []
    assert res.converged and "thr_deg_per_s" in res.standard_errors


@pytest.mark.slow
@pytest.mark.parametrize("noise_angle_deg,min_coverage", [(0.02, 0.90), (0.1, 0.85)])
def test_calibration_sweep(noise_angle_deg, min_coverage):
    # issue 11's goal: every scalar's mean z within +-0.5 and its own coverage of 2 SE at least 90 % (85 % at 0.1
    # deg); maxima on an imposed trial's wall give thr alone a standard error, so not every fit has all seven
    table = calibration(truth_family(5, 0), range(20), noise_angle_deg=noise_angle_deg, noise_torque_frac=0.01)
    _check_calibration(table, min_coverage=min_coverage, max_abs_mean_z=0.5, min_interval=0.9, per_scalar=True, all_se=False)


@pytest.mark.slow
def test_noise_free_recovery_sweep():
    table = recovery(truth_family(30, 1), fit_fn=_fit)
    assert table.share_recovered == 1.0, table.format()


def test_data_without_a_positive_velocity_warn_that_thr_is_not_identified():
    truth = truth_family(5, 0)[3]  # h2 > 0: no negative-damping warning while synthesising
    exp = identification_experiment(truth, noise_torque_frac=0.01, seed=1)
    iso = type(exp)(exp.T_sp_s, tuple(t for t in exp.trials if t.protocol == "isometric")[:3])
    res = F.fit(iso, truth, velocity="dynamic", free={"a", "thr_deg_per_s"}, quiet=True)
    assert any("do not identify thr" in w for w in res.warnings), res.warnings
    assert res.thr_interval_deg_per_s[1] is None


def _shortened(experiment, n_drop):
    """The experiment with its last trial `n_drop` samples shorter (another padded length)."""
    import dataclasses

    t = experiment.trials[-1]
    cut = {
        k: (None if getattr(t, k) is None else getattr(t, k)[:-n_drop])
        for k in ("t_s", "angle_deg", "torque_Nm", "pulse_width_us", "u")
    }
    return dataclasses.replace(experiment, trials=[*experiment.trials[:-1], dataclasses.replace(t, **cut)])


def test_fit_many_is_the_fits_one_by_one(noisy_fit):
    """One batch of two experiments of one layout (one noisy, so the
    errors-in-variables stage runs on a subset, and one noise-free with a
    shorter trial, so the batch is padded) gives each experiment the fit it
    gets alone."""
    truth, noisy, noisy_alone = noisy_fit
    exps = [noisy, _shortened(identification_experiment(truth), 7)]
    together = F.fit_many(exps, quiet=True)
    for many, one in zip(together, [noisy_alone, _fit(exps[1])], strict=True):
        # the messages agree but for the last digits of a gradient norm at rounding level
        assert many.converged == one.converged and many.message.split(",")[0] == one.message.split(",")[0]
        for a, b in zip(jax_leaves(many.params), jax_leaves(one.params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-12)
        assert many.standard_errors.keys() == one.standard_errors.keys()
        for k in ("a", "h1", "tau_s", "thr_deg_per_s"):
            if one.standard_errors.get(k) is not None:
                # the noise-free fit's error bars are rounding (~1e-14): compared to an absolute 1e-12
                np.testing.assert_allclose(many.standard_errors[k], one.standard_errors[k], rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(many.thr_interval_deg_per_s, one.thr_interval_deg_per_s, rtol=1e-6)
    assert "thr_deg_per_s" in together[0].standard_errors and "thr_deg_per_s" not in together[1].standard_errors


def jax_leaves(params):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(params)]


def test_a_runaway_likelihood_search_falls_back_to_least_squares(monkeypatch):
    """An errors-in-variables search that ends at a non-finite point (a
    parameter, the likelihood, its exact Hessian or the loss) gives that
    experiment its least-squares estimate back, not converged, with a
    warning; the others keep theirs and their priors' rows."""
    import math
    import types

    import jax.numpy as jnp

    def estimate(xf, nll, thr, hessian=np.eye(3)):
        return F._Estimate(
            x=np.array([0.1, 0.2]),
            thr=thr,
            iterations=5,
            converged=True,
            gnorm=1e-9,
            f_ls=1.0,
            eiv=True,
            xf=xf,
            nll=nll,
            params=thr,
            gradient=np.zeros(3),
            hessian=hessian,
        )

    finite, nan = np.array([0.1, 0.2, 7.0]), np.array([np.nan, 0.2, 92.0])
    est = [estimate(finite, -10.0, 7.0), estimate(nan, -12.0, 92.0), estimate(finite, np.inf, 7.5)]
    est.append(estimate(finite, -9.0, 60.0))
    # a finite maximum whose exact Hessian is not (the search ran away on load trials alone)
    est.append(estimate(finite, -11.0, 80.0, hessian=np.full((3, 3), np.nan)))
    least_squares = {e: estimate(None, math.nan, 6.0 + e) for e in range(5)}
    for e in least_squares:
        least_squares[e].eiv = True
    # the loss at the fourth maximum is not finite
    monkeypatch.setattr(F, "loss_exact", lambda params, data: math.inf if params == 60.0 else 1.0)
    batch = types.SimpleNamespace(datas=[None] * 5)
    prior = {"w": jnp.arange(5.0)[:, None] * jnp.ones((5, 3))}
    warnings_out = [[] for _ in range(5)]
    sel, kept_prior, _ = F._keep_finite_maxima(batch, est, [0, 1, 2, 3, 4], prior, least_squares, warnings_out)
    assert sel == [0]
    np.testing.assert_array_equal(kept_prior["w"], np.zeros((1, 3)))
    assert est[0].xf is finite and est[0].converged and warnings_out[0] == []
    for e in (1, 2, 3, 4):
        assert est[e].thr == 6.0 + e and not est[e].eiv and not est[e].converged
        assert "maximum was not found" in est[e].message and "least-squares estimate" in F._message(est[e])
        assert len(warnings_out[e]) == 1 and "ran away" in warnings_out[e][0]


@pytest.mark.slow
def test_load_trials_only_with_angle_noise_never_crash():
    # an experiment of Methods B's load trials alone, where the likelihood's search ran away (seed 1) and the
    # fit raised: every fit returns finite parameters, the runaway one not converged with its warning
    import dataclasses

    truth = truth_family(5, 0)[0]  # h2 < 0: the synthesis warns of negative damping
    for seed in (1, 2):
        ex = synthetic_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=seed)
        ex = dataclasses.replace(ex, trials=tuple(t for t in ex.trials if t.protocol == "load"))
        res = _fit(ex)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax_leaves(res.params))
        if not res.converged:
            assert any("maximum was not found" in w for w in res.warnings), res.warnings


def test_a_classical_start_outside_the_fits_domain_is_moved_inside():
    """Imposed trials alone: the classical regression gives this truth h1 =
    1.054, which the fit's logit coordinate made NaN (the fit then raised
    "diverged" before it began). The start's h1 is moved inside (0, 1), and
    the fit says so; a start the fit cannot move is refused, naming its field."""
    import dataclasses
    import math

    import equinox as eqx
    import jax

    from diffmuscle.identify.parameterisation import to_raw
    from diffmuscle.io import InputError

    ex = one_protocol(truth_family(5, 3)[2], "imposed")
    _, _, _, init, notes = F._prepare(ex, None, "dynamic", None, "teacher", False)
    lacks, moved = notes
    # imposed trials alone: the start says what it lacks (a local minimum is likely), then what it moved
    assert lacks.startswith("the experiment lacks the classical procedure's isometric trains, isometric bursts, ")
    assert "local minimum" in lacks and "error bars too narrow" in lacks and "--init" in lacks
    assert moved == "the classical start's h1 = 1.05403 lies outside (0, 1); the fit starts from h1 = 0.999"
    assert math.isclose(float(init.f_velocity.h1), 0.999, rel_tol=0, abs_tol=1e-15)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(to_raw(init)))
    # a start inside the domain comes back unchanged, with no note
    _, _, _, again, none = F._prepare(ex, init, "dynamic", None, "teacher", False)
    assert none == [] and float(again.f_velocity.h1) == float(init.f_velocity.h1)
    # the fit's result carries the note first
    note = dataclasses.replace(F.fit(ex, init, velocity="dynamic", free=["a"], quiet=True), warnings=())
    assert F._with_notes(note, notes).warnings == tuple(notes)
    bad = eqx.tree_at(lambda q: q.f_velocity.tau_s, init, -1.0)
    with pytest.raises(InputError, match=r"the start lies outside the fit's domain .*f_velocity\.tau_s = -1\.0"):
        F._prepare(ex, bad, "dynamic", None, "teacher", False)


def test_output_error_on_load_trials_alone_packs_an_empty_teacher_block():
    """Output error with load trials only keeps one code path through a
    teacher block whose mask is all zero; the mask was the function meant
    to zero it (`eqx.tree_at`'s `replace` for `replace_fn`), and the fit
    raised a TypeError in its first step."""
    ex = one_protocol(truth_family(2, 21)[0], "load", 0.05)
    data, load_data, _, _, _ = F._prepare(ex, None, "dynamic", None, "output_error", False)
    mask = np.asarray(data.mask)
    assert mask.dtype == np.float64 and mask.size > 0 and not mask.any()
    assert load_data is not None and np.asarray(load_data.mask).any()


@pytest.mark.slow
def test_one_protocol_alone_never_crashes():
    """Methods B's imposed trials alone and its load trials alone, noise-free
    and at 0.05 deg, on 5 family truths, and output error on the load
    trials: every fit returns finite parameters (the classical start's h1
    of 1.054 on imposed trials, and output error on load trials, raised
    before)."""
    import jax

    truths = truth_family(5, 3)
    cases = [(p, n, "teacher") for p in ("imposed", "load") for n in (0.0, 0.05)] + [("load", 0.05, "output_error")]
    for protocol, noise, method in cases:
        exps = [one_protocol(t, protocol, noise) for t in truths]
        for r in F.fit_many(exps, velocity="dynamic", method=method, quiet=True):
            assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(r.params)), (protocol, noise, method)


@pytest.mark.parametrize("kind", ["dynamic", "two_line"])
def test_feasible_start_moves_only_what_lies_outside(kind):
    import equinox as eqx
    from helpers import make_params

    from diffmuscle.identify.parameterisation import feasible_start

    p = make_params(kind)
    same, notes = feasible_start(p)
    assert notes == [] and float(same.a) == float(p.a) and float(same.f_velocity.h1) == float(p.f_velocity.h1)
    out = eqx.tree_at(lambda q: (q.a, q.f_velocity.h1), p, (1.0, -0.2))
    moved, notes = feasible_start(out, "my start")
    assert (float(moved.a), float(moved.f_velocity.h1)) == (0.999, 0.001)
    assert notes == [
        "my start's a = 1 lies outside (0, 1); the fit starts from a = 0.999",
        "my start's h1 = -0.2 lies outside (0, 1); the fit starts from h1 = 0.001",
    ]
    # the rest of the parameter set is untouched
    assert float(moved.passive.C_p_deg_per_Nm) == float(p.passive.C_p_deg_per_Nm)


def test_the_eiv_stage_is_compiled_ahead_as_it_is_called(monkeypatch, noisy_fit):
    """The errors-in-variables programs asked ahead (beside the thr search)
    are the ones the fit then calls: the same signature, so the call waits
    for the background compilation instead of compiling again."""
    from diffmuscle import _exported

    truth, _, _ = noisy_fit  # this shape's programs compiled: the fit below runs warm
    asked, called = [], []
    call = _exported._Program.__call__

    def calling(self, *args):
        called.append((self.__name__, self._ahead_key(args)))
        return call(self, *args)

    monkeypatch.setattr(_exported._Program, "ahead", lambda self, *args: asked.append((self.__name__, self._ahead_key(args))))
    monkeypatch.setattr(_exported._Program, "__call__", calling)
    res = _fit(identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=13))
    assert res.converged
    assert {name for name, _ in asked} == {"_newton_path_jit", "eiv_gradient_hessian", "_eiv_nll_along"}
    assert set(asked) <= set(called), [name for name, key in asked if (name, key) not in called]
