"""The thr interval from the exact profile likelihood: the interval rule
against closed forms, and the profile's inner maximisation checked by the
exact second-order conditions (the exact Hessian of the same negative
log-likelihood, not the outer-product curvature its Newton steps use)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import synthetic_experiment
from scipy.stats import chi2

from diffmuscle.identify import eiv
from diffmuscle.identify import fit as F
from diffmuscle.protocols import identification_experiment
from diffmuscle.truths import sample_truth, truth_family

_Q = chi2.ppf(0.95, 1)


@pytest.mark.parametrize("s_lo,s_hi", [(0.3, 0.3), (0.2, 0.7)])
def test_interval_of_a_quadratic_profile_is_the_closed_form(s_lo, s_hi):
    t0 = 6.0
    g = np.linspace(t0 - 4.0, t0 + 4.0, 801)
    s = np.where(g < t0, s_lo, s_hi)
    nll = 10.0 + 0.5 * ((g - t0) / s) ** 2
    lo, hi = eiv._profile_interval(g, nll, 10.0, t0, ridge=(t0 - 0.01, t0 + 0.01))
    assert lo == pytest.approx(t0 - math.sqrt(_Q) * s_lo, abs=1e-4)
    assert hi == pytest.approx(t0 + math.sqrt(_Q) * s_hi, abs=1e-4)


def test_interval_stops_at_a_wall_and_is_never_narrower_than_the_ridge():
    g = np.array([5.0, 5.5, 5.99, 6.01, 6.5, 7.0, 7.5])
    nll = np.array([1e4, 1e4, 1e4, 0.0, 0.5, 1.0, 1.5])  # a wall below 6; flat above, still inside at 7.5
    lo, hi = eiv._profile_interval(g, nll, 0.0, 6.01, ridge=(6.0, 6.2))
    assert 5.99 <= lo <= 6.0
    assert hi == 7.5  # the profile stays inside to its last point
    lo2, hi2 = eiv._profile_interval(g, nll + 1e3 * (g > 6.02), 0.0, 6.01, ridge=(5.9, 6.3))
    assert (lo2, hi2) == (5.9, 6.3)  # a profile narrower than the ridge's interval keeps the ridge's


def test_profile_point_is_the_maximum_over_the_other_parameters(monkeypatch):
    truth = truth_family(5, 0)[4]  # thr 6.3 deg/s just above the 6 deg/s ramp, h2 +0.0023 s/deg
    captured = {}
    inner = F.eiv_fit

    def spy(xf0, *args):
        r = inner(xf0, *args)
        captured.update(args=args[:-1], r=r)
        return r

    monkeypatch.setattr(F, "eiv_fit", spy)
    exact = F.eiv_gradient_hessian

    def spy_exact(theta, params, layout, data, prior):
        captured.update(hessian_args=(np.asarray(theta), params, layout))
        return exact(theta, params, layout, data, prior)

    monkeypatch.setattr(F, "eiv_gradient_hessian", spy_exact)
    exp = identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=2)
    res = F.fit(exp, velocity="dynamic", quiet=True)
    template, fixed, data, prior = captured["args"]
    xf_hat = np.asarray(captured["r"].x)
    nll_hat = np.asarray(captured["r"].f)
    thr_hat = float(res.params.f_velocity.thr_deg_per_s)
    thr_true = float(truth.f_velocity.thr_deg_per_s)
    lo, hi = res.thr_interval_deg_per_s
    assert lo <= thr_true < hi

    at = thr_hat + 0.3
    R = len(eiv._PROFILE_FRACTIONS)  # the interval's own shape: one compiled program
    one_point = np.full((1, 2, R), np.nan)
    one_point[0, 1, 0] = at  # a side of one point, started from the maximum: the other side not evaluated
    xf, nll, _ = eiv.eiv_profile_outward(
        jnp.asarray(xf_hat), nll_hat, one_point, template, fixed, data, prior, eiv.SETTLE_ITERS, eiv.DECREMENT_TOL
    )
    assert np.all(np.isinf(np.asarray(nll)[0, 0])) and np.all(np.isinf(np.asarray(nll)[0, 1, 1:]))
    xf, nll = xf[:, 1], nll[:, 1]

    k = xf_hat.shape[1] - eiv.N_NUISANCE - 1  # thr's index in the flat vector

    def without_thr(xf):
        return jnp.concatenate([xf[:k], xf[k + 1 :]])

    @jax.jit
    def nll_of(xr):  # thr held at `at`; the batch of one experiment, as the fit holds it
        xf = jnp.concatenate([xr[:k], jnp.asarray([at], xr.dtype), xr[k:]])
        return jax.vmap(eiv._eiv_nll)(xf[None], template, fixed, data, prior)[0]

    xr = without_thr(xf[0, 0])
    assert float(xf[0, 0, -eiv.N_NUISANCE - 1]) == at  # thr held
    assert float(nll_of(xr)) == pytest.approx(float(nll[0, 0]), rel=1e-12)
    # a maximum over the other parameters by the exact second-order conditions (the exact
    # Hessian, forward over reverse, in natural units: the program the fit's standard errors
    # compiled, not the outer-product curvature the profile's Newton steps use): positive-
    # definite curvature, and a Newton decrement of at most a few thousandths of a nat
    theta_hat, params_hat, layout = captured["hessian_args"]
    p_at = F._params_at(jnp.asarray(xf[0, 0, :k]), *jax.tree.map(lambda z: z[0], (template, fixed)), jnp.asarray(at))
    theta = np.concatenate([np.asarray(F._natural_vector(p_at, list(layout))), np.asarray(xf[0, 0, k:])])
    assert theta.shape == theta_hat.shape[1:]
    g, H = eiv.eiv_gradient_hessian(jnp.asarray(theta[None]), jax.tree.map(lambda z: z[None], p_at), layout, data, prior)
    keep = np.arange(theta.size) != theta.size - eiv.N_NUISANCE - 1  # thr held
    g, H = np.asarray(g)[0, keep], np.asarray(H)[0][np.ix_(keep, keep)]
    d = np.sqrt(np.diag(H))
    w = np.linalg.eigvalsh(H / np.outer(d, d))
    assert np.all(w > 0)
    assert 0.5 * (g / d) @ np.linalg.solve(H / np.outer(d, d), g / d) <= 5e-3
    # and the profile lies below the start it began from: the maximum's other parameters, thr moved
    start = without_thr(jnp.asarray(xf_hat[0]))
    assert float(nll[0, 0]) <= float(nll_of(start)) + 1e-9
    # and the standard error reported for thr is at least the interval's width / 3.92
    assert res.standard_errors["thr_deg_per_s"] >= (hi - lo) / 3.92 - 1e-12

    # the interval's profile, by continuation outward from the maximum (the interval's own
    # tolerance), reaches the same maxima as the point started from the maximum, and stops a
    # side after its first point past the level
    steps = thr_hat + 0.1 * np.arange(1, R + 1)[None, None, :] * np.asarray([-1.0, 1.0])[None, :, None]
    _, out, _ = eiv.eiv_profile_outward(
        jnp.asarray(xf_hat), nll_hat, steps, template, fixed, data, prior, eiv.PROFILE_ITERS, eiv.PROFILE_DECREMENT_TOL
    )
    out = np.asarray(out)[0]
    lr = 2.0 * (out - nll_hat[0])
    for s_lr in lr:
        past = np.flatnonzero(s_lr > eiv._CHI2_95)
        last = past[0] if past.size else s_lr.size - 1
        assert np.all(np.isfinite(s_lr[: last + 1])) and np.all(np.isinf(s_lr[last + 1 :]))
        assert np.all(s_lr[: last + 1] >= -1e-6)  # none above the maximum
    if np.isfinite(out[1, 2]):  # thr_hat + 0.3, the point above: within the looser tolerance of its maximum
        assert out[1, 2] == pytest.approx(float(nll[0, 0]), abs=eiv.PROFILE_DECREMENT_TOL + 2e-3)
    # and the maximum itself took tens of Newton steps at most (the outer product alone crept for hundreds)
    assert int(captured["r"].n_iter[0]) <= 15


def test_exact_decrement_is_the_closed_form_and_refuses_an_indefinite_hessian():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 5)) * np.array([1e3, 1.0, 1e-3, 10.0, 1.0])  # units six orders apart
    H = A @ A.T + np.diag([1e5, 1.0, 1e-7, 1e2, 1.0])
    g = rng.normal(size=5) * np.sqrt(np.diag(H))
    assert eiv.exact_decrement(g, H) == pytest.approx(0.5 * g @ np.linalg.solve(H, g), rel=1e-9)
    keep = [0, 1, 3, 4]  # thr (index 2) held on a wall
    want = 0.5 * g[keep] @ np.linalg.solve(H[np.ix_(keep, keep)], g[keep])
    assert eiv.exact_decrement(g, H, held=(-3,)) == pytest.approx(want, rel=1e-9)
    Hd = np.zeros((6, 6))
    Hd[:5, :5] = H  # a coordinate the likelihood does not depend on is left out
    assert eiv.exact_decrement(np.append(g, 0.0), Hd) == pytest.approx(0.5 * g @ np.linalg.solve(H, g), rel=1e-9)
    H_bad = H.copy()
    H_bad[1, 1] = -H_bad[1, 1]
    assert eiv.exact_decrement(g, H_bad) == math.inf


def test_a_maximum_the_exact_check_rejects_is_polished_by_exact_steps(monkeypatch):
    truth = truth_family(5, 0)[4]
    exp = identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=2)
    calls = []
    real = F.exact_decrement

    def first_rejects(g, H, held=()):
        calls.append(real(g, H, held))
        return math.inf if len(calls) == 1 else calls[-1]

    polished = []
    real_polish = F.eiv_polish

    def spy(theta, *args):
        r = real_polish(theta, *args)
        polished.append(r)
        return r

    monkeypatch.setattr(F, "exact_decrement", first_rejects)
    monkeypatch.setattr(F, "eiv_polish", spy)
    res = F.fit(exp, velocity="dynamic", quiet=True)
    assert len(polished) == 1 and len(calls) == 2  # one fit: rejected once, polished, checked again
    assert res.converged and calls[1] <= eiv.DECREMENT_TOL
    theta, nll, g, H, n_iter, converged = polished[0]
    assert bool(converged[0]) and int(n_iter[0]) <= eiv.EXACT_ITERS
    # the fit's result is the polished point, back from natural units through the raw vector
    assert float(res.params.f_velocity.thr_deg_per_s) == pytest.approx(float(theta[0, -eiv.N_NUISANCE - 1]), abs=1e-12)
    assert float(res.params.f_velocity.h1) == pytest.approx(float(theta[0, res.correlation_labels.index("h1")]), rel=1e-12)


WALL_SEED = 3  # truth 4 at 0.1 deg: its maximum on the 6 deg/s wall


def test_a_maximum_on_a_wall_is_settled_there_with_thr_held(monkeypatch):
    """Truth 4 (thr 6.3 deg/s) at angle sd 0.1 deg, noise seed 3, has its
    maximum on the 6 deg/s ramp's exact velocity, where the likelihood
    jumps: the fit holds thr there and maximises over the rest
    (`settle_on_walls`, one point of the profile's program), and the exact
    check, thr held, accepts that point."""
    truth = truth_family(5, 0)[4]
    exp = identification_experiment(truth, noise_angle_deg=0.1, noise_torque_frac=0.01, seed=WALL_SEED)
    calls = []
    real = F.exact_decrement

    def spy(g, H, held=()):
        calls.append((held, real(g, H, held), real(g, H)))
        return calls[-1][1]

    monkeypatch.setattr(F, "exact_decrement", spy)
    res = F.fit(exp, velocity="dynamic", quiet=True)
    assert "on the wall thr = 6 deg/s" in res.message and res.converged, res.message
    assert float(res.params.f_velocity.thr_deg_per_s) == pytest.approx(6.0, abs=eiv.WALL_TOL)
    assert not any("local one" in w for w in res.warnings), res.warnings  # the profile finds nothing better
    held, dec_held, dec_all = calls[-1]
    assert held == (-eiv.N_NUISANCE - 1,) and dec_held <= eiv.DECREMENT_TOL
    assert dec_all > dec_held  # thr itself is not at a stationary point: the wall stops it
    lo, hi = res.thr_interval_deg_per_s
    assert lo == pytest.approx(6.0, abs=1e-3) and lo <= float(truth.f_velocity.thr_deg_per_s) < hi
    # every parameter keeps an error bar on the wall, thr's the interval's width / 3.92
    flat = [v for val in res.standard_errors.values() for v in (val if isinstance(val, list) else [val])]
    assert all(v is not None and math.isfinite(v) for v in flat), res.standard_errors
    assert res.standard_errors["thr_deg_per_s"] >= (hi - lo) / 3.92 - 1e-12
    assert not any("not identifiable" in w for w in res.warnings), res.warnings


def test_covariance_given_thr_sd_is_the_inverse_hessian_and_the_total_variance():
    rng = np.random.default_rng(3)
    p, t = 6, 4
    A = rng.standard_normal((p, p))
    H = A @ A.T + 0.5 * np.diag(rng.uniform(0.1, 3.0, p)) * np.logspace(-2, 3, p)  # badly scaled, positive definite
    Hinv = np.linalg.inv(H)
    C = eiv.covariance_given_thr_sd(H, t, math.sqrt(Hinv[t, t]))
    np.testing.assert_allclose(C, Hinv, rtol=1e-9, atol=1e-12 * np.abs(Hinv).max())
    # the curvature along thr need not be positive (a wall): thr's variance is the one given, the rest's
    # the law of total variance by hand for a 2 x 2
    H2 = np.array([[4.0, 1.5], [1.5, -2.0]])
    C2 = eiv.covariance_given_thr_sd(H2, 1, 0.3)
    s = -1.5 / 4.0
    np.testing.assert_allclose(C2, [[1 / 4.0 + 0.09 * s**2, 0.09 * s], [0.09 * s, 0.09]], rtol=1e-13)
    # and by sampling: thr ~ N(0, 0.3^2), the rest N(s thr, 1/4) given thr
    thr = 0.3 * rng.standard_normal(400_000)
    x = s * thr + 0.5 * rng.standard_normal(thr.size)
    np.testing.assert_allclose(np.cov(np.stack([x, thr])), C2, atol=3e-3)
    # a direction the rest cannot fix without thr still has no error bar
    H3 = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.isnan(eiv.covariance_given_thr_sd(H3, 2, 0.1)[:2, :2]).all()


def _scalars(res):
    fv = res.params.f_velocity
    return {"tau_s": fv.tau_s, "h1": fv.h1, "h2_s_per_deg": fv.h2_s_per_deg, "thr_deg_per_s": fv.thr_deg_per_s, "a": res.params.a}


def test_outer_product_steps_cut_short_are_finished_by_exact_steps(monkeypatch):
    """Two outer-product steps instead of `_OUTER_ITERS`: the exact steps of
    the polish finish the search at the same maximum (within 0.05 SE,
    the decrement tolerance's reach), converged by the exact check."""
    truth = truth_family(5, 0)[4]
    exp = identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=2)
    full = F.fit(exp, velocity="dynamic", quiet=True)
    active = []
    real_polish = F.eiv_polish

    def spy(*args):
        active.append(np.asarray(args[-1]).copy())
        return real_polish(*args)

    monkeypatch.setattr(F, "_OUTER_ITERS", 2)
    monkeypatch.setattr(F, "eiv_polish", spy)
    short = F.fit(exp, velocity="dynamic", quiet=True)
    assert short.converged and full.converged, (short.message, full.message)
    assert len(active) >= 1 and active[0].tolist() == [True]
    for name, value in _scalars(full).items():
        se = full.standard_errors[name]
        assert abs(float(_scalars(short)[name]) - float(value)) <= 0.05 * se, name


def test_a_wall_maximum_is_still_found_after_a_short_first_round(monkeypatch):
    """Truth 4 at 0.1 deg, noise seed 2 (its maximum on the 6 deg/s wall) with
    two outer-product steps first: the exact steps cannot settle a maximum
    where the likelihood jumps, so the outer-product steps go on and the
    fit ends on the wall as with the full budget. (Seed 3, `WALL_SEED`,
    served until logit q's prior was widened, 2026-12-25: its short first
    round now ends at an interior maximum, thr 6.10, 0.012 nats above the
    wall's, so both budgets are right there.)"""
    truth = truth_family(5, 0)[4]
    exp = identification_experiment(truth, noise_angle_deg=0.1, noise_torque_frac=0.01, seed=2)
    monkeypatch.setattr(F, "_OUTER_ITERS", 2)
    res = F.fit(exp, velocity="dynamic", quiet=True)
    assert "on the wall thr = 6 deg/s" in res.message and res.converged, res.message
    assert float(res.params.f_velocity.thr_deg_per_s) == pytest.approx(6.0, abs=eiv.WALL_TOL)


def test_a_flat_wall_maximum_settles_there():
    """A held-out muscle at 0.1 deg whose maximum lies on the 6 deg/s wall,
    where the likelihood is nearly flat along logit q: with thr held on the
    wall the other parameters' maximum took more than the 60 steps the
    settling had ("not converged"; `sample_truth(101)`, noise seed 1371, on
    the 12 deg/s wall the same), and settles within the search's own budget
    (`eiv.SETTLE_ITERS`), its interval reaching down over the truth (4.86)."""
    exp = synthetic_experiment(sample_truth(303), noise_angle_deg=0.1, noise_torque_frac=0.01, seed=1445)
    res = F.fit(exp, velocity="dynamic", quiet=True)
    assert res.converged and "on the wall thr = 6 deg/s" in res.message, res.message
    assert float(res.params.f_velocity.thr_deg_per_s) == pytest.approx(6.0, abs=eiv.WALL_TOL)
    lo, hi = res.thr_interval_deg_per_s
    assert lo < 4.86 and hi == pytest.approx(6.0, abs=1e-3)


def test_a_local_maximum_on_a_wall_gives_way_to_the_profiles_better_point(monkeypatch):
    """Truth 4 at 0.1 deg, noise seed 10: the search from the least-squares
    estimate runs into the 6 deg/s wall and settles there, but thr's
    profile finds a better point inside. The fit starts again from it,
    says so, and ends at that interior maximum (7.0 deg/s, 1.42 nats
    higher), its interval holding the truth (6.31). (Until logit q's prior
    was widened, 2026-12-25, seed 4 at 0.02 deg did this; its first search
    now ends inside.)"""
    truth = truth_family(5, 0)[4]
    exp = identification_experiment(truth, noise_angle_deg=0.1, noise_torque_frac=0.01, seed=10)
    seen = []
    real = F._eiv_stage

    def spy(*args, **kwargs):
        seen.append(kwargs.get("starts"))
        return real(*args, **kwargs)

    monkeypatch.setattr(F, "_eiv_stage", spy)
    res = F.fit(exp, velocity="dynamic", quiet=True)
    assert len(seen) == 2 and seen[0] is None and list(seen[1]) == [0]
    note = [w for w in res.warnings if "local one" in w]
    assert len(note) == 1 and "thr 6 deg/s" in note[0], res.warnings
    gain = float(note[0].split("ended ")[1].split(" nats")[0])
    assert gain > eiv.BETTER_NATS
    assert res.converged and "wall" not in res.message, res.message
    thr = float(res.params.f_velocity.thr_deg_per_s)
    lo, hi = res.thr_interval_deg_per_s
    assert 6.5 < thr < 7.5 and lo < float(truth.f_velocity.thr_deg_per_s) < hi
    # no warning twice: the error bars of the second pass replace the first's
    assert len(set(res.warnings)) == len(res.warnings), res.warnings


def test_polish_leaves_a_run_away_row_as_it_is():
    """A row whose point, value, gradient or Hessian is not finite (a search
    that ran away, as on load trials alone) takes no exact step and comes
    back unchanged, not converged; eigvalsh raised on its Hessian before.
    No program runs: every row is done before the first evaluation."""
    P = 4
    theta = np.array([[np.nan, 1.0, 2.0, 3.0], [0.5, 7.9e15, 1.0, 0.0]])
    g = np.stack([np.full(P, np.nan), np.ones(P)])
    H = np.stack([np.full((P, P), np.nan), np.full((P, P), np.nan)])
    nll = np.array([np.nan, 3.0])
    out_theta, f, g_out, H_out, n_iter, converged = eiv.eiv_polish(theta, None, None, None, None, nll, g, H)
    np.testing.assert_array_equal(out_theta, theta)
    np.testing.assert_array_equal(f, nll)
    np.testing.assert_array_equal(n_iter, [0, 0])
    assert not converged.any()
    assert np.isnan(H_out).all() and np.isnan(g_out[0]).all()
