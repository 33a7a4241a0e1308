"""PID (14), (15): zeros against numpy roots, the control law against a plain
loop, the paper's K-tuning rule, and the combined controller's law."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from control_ref import feedback_u
from helpers import make_params
from hypothesis import given, settings
from hypothesis import strategies as st

from diffmuscle import DiscreteLoad, DiscretePlant, SecondOrderLoad, StabilityWarning, discretise, simulate_load
from diffmuscle.control import (
    PID,
    Combined,
    PIDGains,
    build_controller,
    closed_loop,
    compensate,
    paper_reference,
    pid_zeros,
    step_reference,
    tune,
)

LOAD = SecondOrderLoad.from_natural(200.0, 2.0, 1.0, 95.0)


@pytest.fixture(scope="module")
def model():
    return make_params("dynamic")


def test_zeros_are_the_two_slowest_poles(model):
    for C, zeta, f_n in [(200.0, 2.0, 1.0), (100.0, 1.0, 4.0), (400.0, 2.0, 3.0)]:
        load = SecondOrderLoad.from_natural(C, zeta, f_n, 95.0)
        dl = discretise(load, 0.1)
        poles = list(np.roots([1.0, -float(dl.l1), -float(dl.l2)]).real) + [float(model.a)] * 2
        expect = sorted(poles, key=abs, reverse=True)[:2]
        z1, z2 = pid_zeros(model, load)
        np.testing.assert_allclose([float(z1), float(z2)], expect, rtol=1e-6, atol=1e-9)
    # a fast load: both zeros at the activation pole
    z1, z2 = pid_zeros(model, DiscreteLoad(0.01, -0.001, 5.0, 90.0))
    assert float(z1) == float(z2) == pytest.approx(float(model.a))


@pytest.mark.parametrize("kind", ["pid", "combined"])
def test_feedback_law_against_plain_loop(model, kind):
    dl = discretise(LOAD, model.T_sp_s)
    rest = float(dl.rest_angle_deg(model.passive.M_p0_Nm, model.passive.C_p_deg_per_Nm))
    r = paper_reference(rest, N=80)
    K, (z1, z2) = 0.05, pid_zeros(model, LOAD)
    noise = 0.3 * np.sin(np.arange(80) * 1.7)
    if kind == "pid":
        ctrl = PID(PIDGains(K, z1, z2), model.recruitment)
        c, r_e = None, np.asarray(r)
    else:
        c = np.asarray(compensate(model, LOAD, r, 0).u_raw)
        ctrl = Combined(c, PIDGains(K, z1, z2), model.recruitment)
        r_e = np.concatenate([np.asarray(r[:1]), np.asarray(r[:1]), np.asarray(r[:-2])])
    tr = closed_loop(ctrl, model, LOAD, r, plant=DiscretePlant(), noise_deg=jnp.asarray(noise))
    u = feedback_u(K, float(z1), float(z2), r_e, np.asarray(tr.angle_deg) + noise, c)
    np.testing.assert_allclose(tr.u, u, atol=1e-12)
    # the plant side is the core simulator driven by u_plant (the explicit
    # model may chatter on this reference; the identity holds regardless)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StabilityWarning)
        sim = simulate_load(model, dl, tr.u_plant)
    np.testing.assert_allclose(sim.angle_deg, tr.angle_deg, atol=1e-10)


def test_an_unbracketed_target_is_warned_of_by_its_cause(model):
    """Each way the K grid can miss the target gets its own sentence, with
    the overshoot the returned K gives (measured by `tune` itself)."""
    from diffmuscle.control.tuning import TuningWarning

    cases = [
        # the smallest K already overshoots past the target
        (dict(overshoot=0.20, K_min=20.0, K_max=100.0), "already at the smallest K, 20"),
        # no K reaches the target angle at all: the step's peak stays short of it
        (dict(overshoot=0.20, K_min=1e-6, K_max=1e-5), "never reaches its target for any K up to 1e-05"),
        # overshoot, but never as much as asked
        (dict(overshoot=50.0, K_min=1e-4, K_max=1e-1), "below the target 50, for every K up to 0.1"),
    ]
    for kw, needle in cases:
        with pytest.warns(TuningWarning, match=needle) as record:
            res = tune(model, LOAD, **kw)
        assert not bool(res.reached) and len(record) == 1
        os = float(res.overshoot)
        if "never reaches" in needle:
            assert os < 0 and f"stays {-os:.0%} of the step short" in str(record[0].message)
        elif "below" in needle:
            assert 0 <= os < 50.0 and float(res.K) == pytest.approx(0.1)


def test_tuned_K_gives_the_overshoot(model):
    for target in (0.20, 0.10):
        res = tune(model, LOAD, target)
        assert bool(res.reached)
        # independent check: run the step test and measure the overshoot here
        dl = discretise(LOAD, model.T_sp_s)
        rest = float(dl.rest_angle_deg(model.passive.M_p0_Nm, model.passive.C_p_deg_per_Nm))
        ctrl = PID(PIDGains(res.K, *pid_zeros(model, LOAD)), model.recruitment)
        tr = closed_loop(ctrl, model, LOAD, step_reference(rest), plant=DiscretePlant())
        os = (np.max(np.asarray(tr.angle_deg)[10:]) - (rest + 5.0)) / 5.0
        assert os == pytest.approx(target, abs=1e-3)
        assert 0.15 <= os <= 0.25 if target == 0.20 else os < 0.15
    ctrl = build_controller("pid", model, LOAD, step_reference(rest))
    assert float(ctrl.gains.K) == pytest.approx(float(tune(model, LOAD, 0.20).K), rel=1e-12)


# Synthetic overshoot curves (fraction of the step) against log K: the tuning's search itself.
_SMOOTH = lambda logK: jnp.exp(logK) / 10.0  # noqa: E731  (0.2 at K = 2)
_JUMP_NAN = lambda logK: jnp.where(jnp.exp(logK) < 0.5, 0.1, jnp.nan)  # noqa: E731  (runs away above K = 0.5)
_JUMP_BIG = lambda logK: jnp.where(jnp.exp(logK) < 0.5, 0.1, 3.0)  # noqa: E731  (300 % above K = 0.5)


@pytest.mark.parametrize(
    ("curve", "K_want", "os_want", "reached"),
    [(_SMOOTH, 2.0, 0.2, True), (_JUMP_NAN, 0.5, 0.1, False), (_JUMP_BIG, 0.5, 0.1, False)],
)
def test_the_search_stops_below_a_jump_of_the_overshoot(curve, K_want, os_want, reached):
    # a bisection that returned its upper end gave K = 0.5*(1 + 5e-10), a runaway (NaN) or a 300 % overshoot
    from diffmuscle.control.tuning import JUMP_TOL, _crossing

    logK, os, ok = jax.jit(lambda t: _crossing(curve, jnp.log(1e-4), jnp.log(1e2), t, 25, 30))(0.2)
    K = float(jnp.exp(logK))
    assert K == pytest.approx(K_want, rel=1e-6)
    assert float(os) == pytest.approx(os_want, abs=1e-6) and bool(ok) is reached
    assert not reached or abs(float(curve(logK)) - 0.2) <= JUMP_TOL
    if not reached:
        assert K < K_want and np.isfinite(float(curve(logK)))  # below the jump, where the curve is finite


def test_a_jump_is_warned_with_both_sides():
    from diffmuscle.control.tuning import _unbracketed

    msg = _unbracketed(0.1, 0.2, 1e-4, 1e2, 0.5, jump=(0.1, float("nan")))
    assert "jumps across the target 0.2 at K = 0.5, from 0.1 to a runaway" in msg and "(overshoot 0.1)" in msg
    assert "from 0.1 to 3, so no K gives it" in _unbracketed(0.1, 0.2, 1e-4, 1e2, 0.5, jump=(0.1, 3.0))


def test_a_real_jump_of_the_overshoot_is_tuned_to_its_nearer_side():
    # one of 151 jumps among 1920 tunings of truth_family(10, 1-3) on the 32 paper loads: the step
    # test's overshoot jumps from 0.199 to 0.275 at K = 1.233, and the bisection returned the upper side
    import warnings as w

    from diffmuscle.control.tuning import step_overshoot
    from diffmuscle.truths import truth_family

    truth, load = truth_family(10, 1)[5], SecondOrderLoad.from_natural(100.0, 2.0, 1.0, 85.0)
    with w.catch_warnings():
        w.simplefilter("error")  # within JUMP_TOL of the target: nothing to warn of
        res = tune(truth, load, 0.20)
    K = float(res.K)
    dl = discretise(load, truth.T_sp_s)
    above = float(step_overshoot(truth, dl, K * (1 + 1e-6)))
    assert above > 0.25  # the jump is there, just past K
    assert 0.19 < float(res.overshoot) < 0.20 and bool(res.reached)
    assert float(res.overshoot) == pytest.approx(float(step_overshoot(truth, dl, K)), abs=1e-12)


@jax.jit
def _search(curve_params, target):
    """`_crossing` on a family of overshoot curves whose constants are
    arguments, so that one compiled search serves every example."""
    from diffmuscle.control.tuning import _crossing

    kind, K_jump, below, above, gain, power = curve_params

    def os_at(logK):
        K = jnp.exp(logK)
        smooth = gain * K**power  # rises through the target where (target/gain)^(1/power) lies in range
        step = jnp.where(K < K_jump, below, above)  # a jump at K_jump from below the target to above (or NaN)
        return jnp.where(kind == 0, smooth, step)

    return _crossing(os_at, jnp.log(1e-4), jnp.log(1e2), target, 25, 30)


@settings(max_examples=60, deadline=None)
@given(
    K_jump=st.floats(2e-4, 50.0),
    below=st.floats(-0.5, 0.19),
    above=st.one_of(st.just(float("nan")), st.floats(0.2001, 1e3)),
)
def test_a_jump_anywhere_in_the_range_gives_the_side_nearer_the_target(K_jump, below, above):
    logK, os, reached = _search(jnp.array([1.0, K_jump, below, above, 1.0, 1.0]), 0.2)
    K = float(jnp.exp(logK))
    runaway = not abs(above) * 5.0 <= 360.0
    if runaway or 0.2 - below < above - 0.2:  # the lower side: just below the jump
        assert K_jump * (1 - 1e-6) <= K < K_jump and float(os) == below
        assert bool(reached) is (0.2 - below <= 0.05)
    else:  # the upper side, just above it (as before the fix)
        assert K_jump <= K <= K_jump * (1 + 1e-6) and float(os) == above
        assert bool(reached) is (above - 0.2 <= 0.05)


@settings(max_examples=40, deadline=None)
@given(K_jump=st.floats(2e-4, 50.0), below=st.floats(0.15, 0.1999), above=st.floats(0.2001, 0.25))
def test_a_small_jump_gives_the_nearer_side_reached(K_jump, below, above):
    # a jump within JUMP_TOL on both sides (147 of 151 jumps seen on random truths): the nearer side, reached
    logK, os, reached = _search(jnp.array([1.0, K_jump, below, above, 1.0, 1.0]), 0.2)
    assert float(os) == (below if 0.2 - below < above - 0.2 else above) and bool(reached)


@settings(max_examples=40, deadline=None)
@given(K_cross=st.floats(2e-4, 50.0), power=st.floats(0.3, 3.0))
def test_a_smooth_crossing_anywhere_in_the_range_is_found(K_cross, power):
    gain = 0.2 / K_cross**power  # gain*K^power = 0.2 at K_cross
    logK, os, reached = _search(jnp.array([0.0, 1.0, 0.0, 0.0, gain, power]), 0.2)
    assert float(jnp.exp(logK)) == pytest.approx(K_cross, rel=1e-6)
    assert float(os) == pytest.approx(0.2, abs=1e-6) and bool(reached)
