"""Gauss-Newton covariance: closed forms, the angle-noise sandwich against a
dense computation, correlation warnings, identifiability, the noise estimate,
and the fit's Jacobians against finite differences."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from diffmuscle.identify import fit as F
from diffmuscle.identify import parameterisation as P
from diffmuscle.identify import uncertainty as U
from tests.helpers import make_params


def test_linear_regression_closed_form():
    rng = np.random.default_rng(0)
    n, p = 200, 3
    X = rng.standard_normal((n, p))
    y = X @ np.array([1.0, -2.0, 0.5]) + 0.1 * rng.standard_normal(n)
    beta = np.linalg.lstsq(X, y, rcond=None)[0]
    r = X @ beta - y
    cov = U.gauss_newton_covariance(X[None], r[None], ["b0", "b1", "b2"], n_valid=n)
    s2 = r @ r / (n - p)
    np.testing.assert_allclose(cov.cov, s2 * np.linalg.inv(X.T @ X), rtol=1e-10)
    assert cov.identifiable.all()


def test_transpose_bidiagonal_against_dense():
    rng = np.random.default_rng(1)
    B, N = 3, 7
    d0, d1 = rng.standard_normal((B, N)), rng.standard_normal((B, N))
    y = rng.standard_normal((B, N, 2))
    for b in range(B):
        G = np.diag(d0[b]) + np.diag(d1[b, 1:], -1)
        np.testing.assert_allclose(U.transpose_bidiagonal(d0, d1, y)[b], G.T @ y[b], rtol=1e-12)


def test_angle_noise_sandwich_against_dense():
    rng = np.random.default_rng(2)
    B, N, p = 2, 30, 3
    J = rng.standard_normal((B, N, p))
    r = 0.05 * rng.standard_normal((B, N))
    d0, d1 = rng.standard_normal((B, N)), rng.standard_normal((B, N))
    sig = np.array([0.02, 0.05])
    cov = U.gauss_newton_covariance(J, r, list("abc"), n_valid=B * N, d0=d0, d1=d1, sigma_angle_deg=sig)
    G = np.zeros((B * N, B * N))
    for b in range(B):
        G[b * N : (b + 1) * N, b * N : (b + 1) * N] = sig[b] * (np.diag(d0[b]) + np.diag(d1[b, 1:], -1))
    Jf = J.reshape(-1, p)
    s2_m = max(r.ravel() @ r.ravel() / (B * N - p) - np.trace(G @ G.T) / (B * N), 0.0)
    Sigma = s2_m * np.eye(B * N) + G @ G.T
    Hi = np.linalg.inv(Jf.T @ Jf)
    np.testing.assert_allclose(cov.cov, Hi @ Jf.T @ Sigma @ Jf @ Hi, rtol=1e-9)
    np.testing.assert_allclose(cov.sigma_torque2, s2_m, rtol=1e-12)


def test_correlation_warning_and_unidentifiable():
    rng = np.random.default_rng(3)
    x = rng.standard_normal(100)
    J = np.stack([x, x + 1e-4 * rng.standard_normal(100), np.zeros(100), rng.standard_normal(100)], axis=1)
    r = 0.01 * rng.standard_normal(100)
    cov = U.gauss_newton_covariance(J[None], r[None], ["p", "q", "dead", "s"], n_valid=100)
    assert list(cov.identifiable) == [True, True, False, True]
    assert np.isnan(cov.cov[2]).all()
    corr = U.correlation(cov.cov)
    warns = U.correlation_warnings(corr, ["p", "q", "dead", "s"])
    assert len(warns) == 1 and "p and q" in warns[0]


def test_angle_noise_estimate():
    rng = np.random.default_rng(4)
    B, N, sd = 6, 400, 0.02
    clean = np.repeat(np.concatenate([np.full(N // 2, 85.0), np.full(N // 2, 95.0)])[None], B, axis=0)
    est = U.estimate_angle_noise_deg(clean + sd * rng.standard_normal((B, N)), np.ones((B, N)))
    assert abs(est - sd) < 0.1 * sd
    assert U.estimate_angle_noise_deg(clean, np.ones((B, N))) == 0.0


def test_an_angle_noise_too_short_to_estimate_says_so():
    # 11 samples give 9 second differences, one fewer than the estimate needs; 12 give 10
    rng = np.random.default_rng(5)
    angle = 90.0 + 0.05 * rng.standard_normal((1, 12))
    short = U.estimate_angle_noise(angle[:, :11], np.ones((1, 11)))
    assert short.sd_deg == 0.0 and "could not be estimated (9 usable second differences" in short.warning
    enough = U.estimate_angle_noise(angle, np.ones((1, 12)))
    assert enough.sd_deg > 0.0 and enough.warning is None


def test_a_given_angle_noise_the_angles_contradict_is_warned():
    est = U.AngleNoise(4.708, "resting baselines")
    told = U.checked_given_noise(0.05, "given", est)
    assert told.sd_deg == 0.05 and told.source == "given"
    assert "noisier than the angle noise given (0.05 deg)" in told.warning and "4.708 deg (resting baselines)" in told.warning
    assert (
        "angle_noise_deg (0 deg)" in U.checked_given_noise(0.0, "experiment", U.AngleNoise(0.0575, "resting baselines")).warning
    )
    # at the factor, below it, a told noise above the estimate (a quantised encoder's baselines
    # read 0), noise-free angles, and an estimate that is itself doubtful: no warning
    factor = U.GIVEN_NOISE_FACTOR
    assert U.checked_given_noise(0.1, "given", U.AngleNoise(factor * 0.1, "second differences")).warning is None
    assert U.checked_given_noise(0.1, "given", U.AngleNoise(factor * 0.1 * 1.01, "second differences")).warning is not None
    assert U.checked_given_noise(0.1, "given", U.AngleNoise(0.0, "resting baselines")).warning is None
    assert U.checked_given_noise(0.0, "given", U.AngleNoise(0.0, "resting baselines")).warning is None
    doubtful = U.AngleNoise(0.0, "second differences", "could not be estimated")
    assert U.checked_given_noise(0.0, "given", doubtful).warning is None


def _burst_trials(rng, B, N, k0, sd):
    """B trials resting at a trial's own angle (with a slow drift) until
    sample `k0`, then moving far more than the noise; their stimulus."""
    t = np.arange(N, dtype=float)
    rest = rng.uniform(80.0, 100.0, (B, 1)) + 1e-3 * rng.standard_normal((B, 1)) * t
    move = np.where(t >= k0, 5.0 * np.sin(0.7 * (t - k0)) * np.exp(-(t - k0) / 30.0) + 0.3 * (t - k0), 0.0)
    stim = np.where(t >= k0, 150.0, 0.0) * np.ones((B, 1))
    return rest + move + sd * rng.standard_normal((B, N)), stim


def test_angle_noise_from_the_baselines_is_unbiased():
    # the pooled variance about a line per baseline is unbiased for sigma^2 whatever the motion after it
    rng = np.random.default_rng(7)
    sd, B, N, k0 = 0.02, 12, 70, 10
    var = []
    for _ in range(300):
        angle, stim = _burst_trials(rng, B, N, k0, sd)
        var.append(U.estimate_angle_noise_deg(angle, np.ones((B, N)), stim) ** 2)
    # 300 draws of a chi^2 with 12 x 8 = 96 dof: the mean within 3 of its sds (sd/mean = sqrt(2/96/300))
    assert abs(np.mean(var) / sd**2 - 1.0) < 3 * math.sqrt(2 / 96 / 300)
    # the second differences see the motion: biased up on the same trials
    angle, stim = _burst_trials(rng, B, N, k0, sd)
    assert U.estimate_angle_noise_deg(angle, np.ones((B, N))) > 1.3 * sd


def test_angle_noise_baselines_closed_form_and_fallbacks():
    rng = np.random.default_rng(8)
    B, N, k0 = 4, 30, 8
    angle, stim = _burst_trials(rng, B, N, k0, 0.05)
    mask = np.ones((B, N))
    # closed form: the residual sum of squares of a line through each baseline, over sum(n - 2)
    ss = 0.0
    for a in angle:
        t = np.arange(k0, dtype=float)
        coef = np.polyfit(t, a[:k0], 1)
        ss += np.sum((a[:k0] - np.polyval(coef, t)) ** 2)
    expected = math.sqrt(ss / (B * (k0 - 2)))
    assert abs(U.estimate_angle_noise_deg(angle, mask, stim) - expected) < 1e-12 * expected
    # a line added to every baseline changes nothing
    drift = 0.01 * np.arange(N)[None] * rng.standard_normal((B, 1)) + 3.0
    assert abs(U.estimate_angle_noise_deg(angle + drift, mask, stim) - expected) < 1e-9 * expected
    # padding (mask 0) and NaN angles are left out of a baseline, not counted as samples
    masked, m2 = angle.copy(), mask.copy()
    m2[0, :3] = 0.0
    masked[1, 2] = np.nan
    got = U.estimate_angle_noise_deg(masked, m2, stim)
    assert np.isfinite(got) and abs(got - expected) < 0.3 * expected
    # stimulated from the first sample: no baseline, the second differences' estimate
    stim0 = np.full((B, N), 150.0)
    assert U.estimate_angle_noise_deg(angle, mask, stim0) == U.estimate_angle_noise_deg(angle, mask)
    # too few baseline samples (4 trials x (3 - 2) dof < 20): the same fallback
    stim3 = np.where(np.arange(N) >= 3, 150.0, 0.0) * np.ones((B, 1))
    assert U.estimate_angle_noise_deg(angle, mask, stim3) == U.estimate_angle_noise_deg(angle, mask)
    # noise-free baselines at rest (any angle, any motion after them) give exactly 0, not rounding
    rest = np.repeat(np.where(np.arange(N) < k0, 87.123456789, 87.1 + 0.37 * np.arange(N)), B).reshape(N, B).T
    assert U.estimate_angle_noise(rest, mask, stim) == (0.0, "resting baselines", None)
    # a trial never stimulated is no baseline (a passive swing would read as noise)
    swing = np.concatenate([angle, 10.0 * np.sin(0.3 * np.arange(N))[None]])
    stim_swing = np.concatenate([stim, np.zeros((1, N))])
    assert abs(U.estimate_angle_noise_deg(swing, np.ones((B + 1, N)), stim_swing) - expected) < 1e-12 * expected


def test_angle_noise_on_family_experiments():
    # Methods B's load trials of random muscles: the baselines hold the truth, the second differences overestimate it
    import warnings

    import jax

    from diffmuscle.identify.data import pack_experiment
    from diffmuscle.protocols import identification_experiment
    from diffmuscle.truths import truth_family

    jax.config.update("jax_enable_x64", True)
    base, quart = [], []
    for i, truth in enumerate(truth_family(3, seed=21)):
        for seed, sd in ((3 * i, 0.02), (3 * i + 1, 0.05), (3 * i + 2, 0.1)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ex = identification_experiment(truth, noise_angle_deg=sd, noise_torque_frac=0.01, seed=seed)
            d = pack_experiment(ex)
            load = np.array([t.protocol == "load" for t in ex.trials])
            angle, mask, stim = (np.asarray(x)[load] for x in (d.angle_deg, d.mask, d.stim))
            base.append(U.estimate_angle_noise_deg(angle, mask, stim) / sd)
            quart.append(U.estimate_angle_noise_deg(angle, mask) / sd)
    base, quart = np.array(base), np.array(quart)
    # 12 baselines of 10 samples: 108 dof, sd of the ratio about 0.07
    assert np.all(np.abs(base - 1.0) < 0.25), base
    assert abs(base.mean() - 1.0) < 3 * 0.07 / math.sqrt(base.size), base.mean()
    assert quart.mean() > 1.1, quart.mean()


def test_fit_jacobians_against_finite_differences():
    params = P.as_float64(make_params("dynamic"))
    rng = np.random.default_rng(5)
    N = 40
    t = np.arange(N) * 0.1
    angle = np.stack([90 + 10 * np.sin(2 * np.pi * 0.5 * t), 100 + 3 * t]) + 0.01 * rng.standard_normal((2, N))
    pw = np.stack([np.full(N, 150.0), np.where(t > 0.5, 200.0, 0.0)])
    torque = np.zeros((2, N))
    data = F.FitData(
        jnp.asarray(angle), jnp.asarray(torque), jnp.asarray(pw), jnp.asarray([True, True]), jnp.ones((2, N)), jnp.asarray(0.3)
    )
    free = {"a", "h1", "C_p_deg_per_Nm", "f_angle", "recruitment"}
    layout = P.natural_layout(params, free)
    theta = P.natural_vector(params, layout)
    r, J, d0, d1 = (np.asarray(x) for x in F._jacobians(params, data, None, theta, tuple(layout)))
    residuals = eqx.filter_jit(F.residuals)  # one compilation for all the differences
    th = np.asarray(theta)
    for i in range(th.size):
        h = 1e-6 * max(abs(th[i]), 1e-2)
        tp, tm = th.copy(), th.copy()
        tp[i] += h
        tm[i] -= h
        rp = np.asarray(residuals(P.set_natural(params, layout, jnp.asarray(tp)), data))
        rm = np.asarray(residuals(P.set_natural(params, layout, jnp.asarray(tm)), data))
        np.testing.assert_allclose(J[..., i], (rp - rm) / (2 * h), rtol=1e-5, atol=1e-8)
    # dr/dphi: the two diagonals, by perturbing one angle sample at a time
    for b, k in [(0, 5), (1, 20), (0, 39)]:
        h = 1e-6
        ap, am = angle.copy(), angle.copy()
        ap[b, k] += h
        am[b, k] -= h
        rp = np.asarray(residuals(params, eqx.tree_at(lambda d: d.angle_deg, data, jnp.asarray(ap))))
        rm = np.asarray(residuals(params, eqx.tree_at(lambda d: d.angle_deg, data, jnp.asarray(am))))
        col = (rp - rm) / (2 * h)
        np.testing.assert_allclose(col[b, k], d0[b, k], rtol=1e-5, atol=1e-9)
        if k + 1 < N:
            np.testing.assert_allclose(col[b, k + 1], d1[b, k + 1], rtol=1e-5, atol=1e-9)
        other = np.delete(col[b], [k, k + 1] if k + 1 < N else [k])
        assert np.all(np.abs(other) < 1e-9)
