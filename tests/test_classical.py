"""The classical procedure (Methods B, steps 1-8) on synthetic recordings:
exact recovery from noise-free data, its building blocks against
independent computations, accuracy with noise, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import FA_ANG, FA_TQ, RC_PW, RC_U, make_params

from diffmuscle import Dynamic
from diffmuscle.experiment import Experiment
from diffmuscle.identify.classical import (
    activation,
    classical_fit,
    dynamic_factor,
    passive_from_sinusoid,
    recruitment_from_trains,
    two_line_regression,
)
from diffmuscle.io import InputError
from diffmuscle.protocols import identification_experiment, isometric_train, passive_sinusoid
from diffmuscle.simulate import simulate_activation, simulate_velocity_factor

T = 0.1


@pytest.fixture(scope="module")
def result(exp):
    return classical_fit(exp)


@pytest.fixture(scope="module")
def noisy_result(truth):
    return classical_fit(identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=0))


def without(exp, prefix):
    return Experiment(exp.T_sp_s, tuple(t for t in exp.trials if not t.name.startswith(prefix)))


def test_activation_matches_recursion():
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1, 700)  # > 512: the FFT path
    for a in (0.1, 0.2357, 0.6):
        A = np.zeros(u.size)
        A1 = A2 = u1 = 0.0
        for k in range(u.size):
            A[k] = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * u1
            A1, A2, u1 = A[k], A1, u[k]
        np.testing.assert_allclose(activation(u, a), A, atol=1e-12)
        np.testing.assert_allclose(activation(u[:100], a), A[:100], atol=1e-14)


def test_core_scans_run_each_trial_of_a_batch():
    # simulate_activation / simulate_velocity_factor over a (trials, N) array:
    # every row is recursion (2) and eq. (19) stepped sample by sample.
    rng = np.random.default_rng(2)
    u = rng.uniform(0, 1, (3, 40))
    v = rng.choice([-5.0, 0.0, 7.9, 8.1, 20.0], (3, 40))
    A, fvs = np.asarray(simulate_activation(0.3, u)), np.asarray(simulate_velocity_factor(Dynamic(0.7, 0.002, 1.0, 8.0), v, T))
    for i in range(3):
        A1 = A2 = u1 = 0.0
        s = np.inf
        for k in range(40):
            ref = 2 * 0.3 * A1 - 0.09 * A2 + 0.49 * u1
            A1, A2, u1 = ref, A1, u[i, k]
            assert A[i, k] == pytest.approx(ref, abs=1e-14)
            s = 0.0 if v[i, k] > 8.0 else s + T
            fv = max(0.7 - 0.002 * v[i, k], 0.0) if v[i, k] > 8.0 else 1 - 0.3 * np.exp(-s / 1.0)
            assert fvs[i, k] == pytest.approx(fv, abs=1e-14)


def test_dynamic_factor_matches_module():
    rng = np.random.default_rng(1)
    v = rng.choice([-5.0, 0.0, 3.0, 7.9, 8.1, 20.0], 200)
    fvel = Dynamic(0.7, 0.002, 1.0, 8.0)
    s, ref = fvel.rest_state, []  # the module's state E = exp(-s/tau), 0 at rest (s = inf)
    for vk in v:
        fv, s = fvel(vk, s, T)
        ref.append(float(fv))
    np.testing.assert_allclose(dynamic_factor(v, 0.7, 0.002, 1.0, 8.0, T), ref, atol=1e-14)


def test_two_line_regression_exact():
    v = np.linspace(0.5, 60, 120)
    D = np.linspace(0.1, 0.25, 120)
    fv = np.maximum(1 - 0.03 * v, 0.7 - 0.002 * v)  # lines meet at 0.3/0.028 = 10.7 deg/s
    h1, h2, h3, brk = two_line_regression(v, D * fv, D)
    assert (h1, h2, h3) == pytest.approx((0.7, 0.002, 0.03), abs=1e-12)
    assert 10.0 < brk < 11.5


def test_recruitment_at_knots(result, truth):
    np.testing.assert_allclose(result.params.recruitment.pulse_width_us, RC_PW, atol=1e-12)
    np.testing.assert_allclose(result.params.recruitment.u, RC_U, atol=1e-12)


def test_recruitment_extrapolated_threshold_and_given_knots(truth):
    # No train at threshold: the threshold is extrapolated linearly from the two
    # narrowest trains (75 and 100 us: u 0.06 and 0.2, slope 0.14/25 per us).
    trains = [isometric_train(truth, pw) for pw in (75.0, 100.0, 150.0, 200.0)]
    rec, notes = recruitment_from_trains(trains, T)
    assert float(rec.pulse_width_us[0]) == pytest.approx(75.0 - 0.06 * 25.0 / 0.14, abs=1e-9)
    np.testing.assert_allclose(rec.u[1:], [0.06, 0.2, 0.72, 1.0], atol=1e-12)
    assert any("extrapolation" in n for n in notes)
    trains = [isometric_train(truth, pw) for pw in RC_PW]
    rec, _ = recruitment_from_trains(trains, T, knots_us=[50.0, 110.0, 200.0])
    np.testing.assert_allclose(rec.u, [0.0, np.interp(110.0, RC_PW, RC_U), 1.0], atol=1e-12)


def test_passive_exact_regression(result, truth):
    assert float(result.params.passive.C_p_deg_per_Nm) == pytest.approx(1000.0, rel=1e-10)
    assert float(result.params.passive.M_p0_Nm) == pytest.approx(0.05, rel=1e-10)
    # With torque noise: the closed-form least-squares line of torque on angle.
    t = passive_sinusoid(truth)
    t = t.replace(torque_Nm=t.torque_Nm + np.random.default_rng(2).normal(0, 1e-3, t.n_samples))
    x, y = t.angle_deg, t.torque_Nm
    slope = np.sum((x - x.mean()) * (y - y.mean())) / np.sum((x - x.mean()) ** 2)
    passive, _ = passive_from_sinusoid([t], [])
    assert float(passive.C_p_deg_per_Nm) == pytest.approx(-1.0 / slope, rel=1e-12)
    assert float(passive.M_p0_Nm) == pytest.approx(np.mean(y - x * slope), rel=1e-12)


def test_f_angle_at_burst_angles(result):
    np.testing.assert_allclose(result.params.f_angle.angle_deg, FA_ANG, atol=1e-12)
    np.testing.assert_allclose(result.params.f_angle.torque_Nm, FA_TQ, atol=1e-10)


def test_velocity_and_activation_noise_free(result, truth):
    p = result.params
    assert isinstance(p.f_velocity, Dynamic)
    assert float(p.a) == pytest.approx(0.22, rel=1e-6)
    assert result.a_isometric == pytest.approx(0.22, rel=1e-6)
    assert float(p.f_velocity.h1) == pytest.approx(0.7, rel=1e-8)
    assert float(p.f_velocity.h2_s_per_deg) == pytest.approx(0.002, rel=1e-6)
    assert float(p.f_velocity.tau_s) == pytest.approx(1.0, rel=1e-6)
    lo, hi = result.thr_interval_deg_per_s
    assert lo <= 8.0 <= hi and hi - lo < 0.5  # between the recorded velocities on either side of 8
    assert float(p.f_velocity.thr_deg_per_s) == pytest.approx(0.5 * (lo + hi))
    # The points of (18): ramps above thr sit on h1 - h2*v, slow ramps at 1.
    pts = result.points
    ramp = pts.source == "ramp"
    fast = ramp & (pts.velocity_deg_per_s > 8.0)
    np.testing.assert_allclose(pts.fv[fast], 0.7 - 0.002 * pts.velocity_deg_per_s[fast], atol=1e-10)
    slow = ramp & (np.abs(pts.velocity_deg_per_s) > 0) & (pts.velocity_deg_per_s < 8.0)
    assert slow.sum() > 0
    np.testing.assert_allclose(pts.fv[slow], 1.0, atol=1e-10)
    assert set(pts.source) == {"ramp", "load"} and pts.trial.shape == pts.fv.shape


def test_two_line_kind_on_two_line_truth():
    res = classical_fit(identification_experiment(make_params("two_line")), velocity="two_line")
    fv = res.params.f_velocity
    assert type(fv).__name__ == "TwoLine" and res.thr_interval_deg_per_s is None
    assert (float(fv.h1), float(fv.h2_s_per_deg), float(fv.h3_s_per_deg)) == pytest.approx((0.7, 0.002, 0.03), rel=1e-6)
    assert float(res.params.a) == pytest.approx(0.22, rel=1e-6)


def test_noisy_within_tolerance(noisy_result):
    # angle sd 0.02 deg, torque sd 1 % of max f_angle, seed 0.
    p = noisy_result.params
    rel = {
        "a": float(p.a) / 0.22 - 1,
        "h1": float(p.f_velocity.h1) / 0.7 - 1,
        "tau": float(p.f_velocity.tau_s) / 1.0 - 1,
        "thr": float(p.f_velocity.thr_deg_per_s) / 8.0 - 1,
        "C_p": float(p.passive.C_p_deg_per_Nm) / 1000.0 - 1,
        "M_p0": float(p.passive.M_p0_Nm) / 0.05 - 1,
    }
    for name, e in rel.items():
        assert abs(e) < 0.2, (name, e)
    np.testing.assert_allclose(p.f_angle.torque_Nm, FA_TQ, rtol=0.05)
    np.testing.assert_allclose(p.recruitment.u[2:], RC_U[2:], rtol=0.1)
    assert abs(float(p.f_velocity.h2_s_per_deg) - 0.002) < 0.001


def test_given_f_angle_knots(exp):
    res = classical_fit(exp, f_angle_knots_deg=[80.0, 100.0, 130.0])
    np.testing.assert_array_equal(res.params.f_angle.angle_deg, [80.0, 100.0, 130.0])
    np.testing.assert_allclose(res.params.f_angle.torque_Nm, np.interp([80.0, 100.0, 130.0], FA_ANG, FA_TQ), atol=0.02)


def test_without_bursts_f_angle_gets_knots_at_the_ends_of_the_angular_range(exp):
    """Without isometric bursts the knots are the loaded trains' equilibria,
    which the load trials pass: knots are added at the ends of the angular
    range that lie beyond them (by more than half their median spacing),
    valued so that the curve is the one the procedure estimated (constant
    beyond its knots), which the gradient fit can then shape. With the
    bursts (the complete experiment) the knots stay the bursts' angles."""
    res = classical_fit(without(exp, "iso_burst"), allow_missing=True)
    ang = np.asarray(res.params.f_angle.angle_deg)
    lo, hi = res.angular_range_deg
    inner = ang[1:-1] if ang[0] == lo else ang[:-1]
    assert ang[-1] == hi and hi > inner[-1] + 0.5 * np.median(np.diff(inner))
    assert any("knots added at" in n for n in res.notes)
    # the same function as the curve on the old knots, constant beyond them
    old = ang[(ang >= inner[0]) & (ang <= inner[-1])]
    old_val = np.asarray(res.params.f_angle.torque_Nm)[(ang >= inner[0]) & (ang <= inner[-1])]
    grid = np.linspace(lo - 5.0, hi + 5.0, 401)
    np.testing.assert_allclose(np.asarray(res.params.f_angle(grid)), np.interp(grid, old, old_val), rtol=0, atol=1e-15)
    full = classical_fit(exp)
    np.testing.assert_array_equal(
        np.asarray(full.params.f_angle.angle_deg),
        sorted({float(np.median(t.angle_deg)) for t in exp.trials if t.name.startswith("iso_burst")}),
    )


def test_missing_protocol_named(exp):
    with pytest.raises(InputError, match="isokinetic ramps"):
        classical_fit(without(exp, "ramp_"))
    with pytest.raises(InputError, match="passive sinusoid"):
        classical_fit(without(exp, "passive_"))
    res = classical_fit(without(without(exp, "ramp_"), "passive_"), allow_missing=True)
    assert any(n.startswith("missing: isokinetic ramps") for n in res.notes)
    assert any(n.startswith("missing: passive sinusoid") for n in res.notes)
    assert any("tau = 1 s assumed" in n for n in res.notes)
    # Without the sinusoid the rest torque of the bursts (6 angles over 50 deg) still gives C_p.
    assert float(res.params.passive.C_p_deg_per_Nm) == pytest.approx(1000.0, rel=1e-9)
    assert float(res.params.f_velocity.tau_s) == 1.0


def test_one_train_below_the_recruitment_threshold_gives_the_default_f_angle(exp):
    """Three trials (one isometric train, the passive sinusoid, one load
    burst), with recruitment knots that put u = 0 at the train's pulse
    width: its torque says nothing of f_angle; the default is used and
    noted (the procedure divided by zero: a command-line audit, 2026-12-24,
    when the default recruitment put u = 0 at the lowest recorded level).
    The default now puts u = 0 at half the lowest level, so the train's
    torque gives f_angle: its steady torque above rest over its u."""
    keep = [t for t in exp.trials if t.name in ("iso_train_100us", "passive_sine", "load_burst_C200_z1_f2")]
    assert len(keep) == 3
    ex = Experiment(exp.T_sp_s, tuple(keep))
    res = classical_fit(ex, allow_missing=True, recruitment_knots_us=[100.0, 200.0])
    assert any("recruits nothing by the recruitment curve" in n and "iso_train_100us" in n for n in res.notes)
    np.testing.assert_array_equal(np.asarray(res.params.f_angle.torque_Nm), [0.2, 0.2])
    res = classical_fit(ex, allow_missing=True)
    rc = res.params.recruitment
    levels = sorted({100.0, float(np.max(ex.trials[2].pulse_width_us))})
    np.testing.assert_allclose(np.asarray(rc.pulse_width_us), [50.0, *levels])
    np.testing.assert_allclose(np.asarray(rc.u), (np.asarray(rc.pulse_width_us) - 50.0) / (levels[-1] - 50.0))
    assert not any("recruits nothing" in n for n in res.notes)
    (val,) = set(np.asarray(res.params.f_angle.torque_Nm).tolist())
    assert val > 0.0


def test_nan_sample_named(exp):
    t = exp.trials[3]
    bad = t.torque_Nm.copy()
    bad[5] = np.nan
    broken = Experiment(exp.T_sp_s, (t.replace(torque_Nm=bad),) + exp.trials[4:])
    with pytest.raises(InputError, match=rf"trial '{t.name}'.*sample 5 \(CSV row 7\), column torque_Nm"):
        classical_fit(broken, allow_missing=True)
    # drop_nan: the sample is filled by linear interpolation, and said so.
    res = classical_fit(broken, allow_missing=True, drop_nan=True)
    assert any(t.name in n and "1 NaN" in n for n in res.notes)


def test_short_train_rejected(exp, truth):
    short = isometric_train(truth, 120.0, rest_before_s=0.5, duration_s=1.0, rest_after_s=0.5, name="short_train")
    with pytest.raises(InputError, match="short_train.*at least 2 s"):
        classical_fit(Experiment(exp.T_sp_s, exp.trials + (short,)))
