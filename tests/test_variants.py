"""Model variants: plant perturbations and velocity-factor conversions,
checked against closed forms written out here (the rules the robust tuning,
studies and reproduce used before they shared `diffmuscle.variants`)."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle.errors import InputError
from diffmuscle.variants import (
    convert_velocity,
    lognormal_errors,
    parameter_value,
    perturb_load,
    perturb_plant,
    plant_problems,
)


def test_relative_and_absolute_errors_closed_form():
    m = make_params("dynamic")
    p = perturb_plant(
        m,
        {
            "a": 0.1,
            "tau_s": -0.2,
            "thr_deg_per_s": 2.0,
            "C_p_deg_per_Nm": 300.0,
            "f_angle_scale": -0.25,
            "recruitment_shift_us": 7.0,
        },
        {"thr_deg_per_s": True, "C_p_deg_per_Nm": True, "recruitment_shift_us": False, "f_angle_scale": True},
    )
    assert float(p.a) == pytest.approx(0.22 * 1.1, rel=1e-15)
    assert float(p.f_velocity.tau_s) == pytest.approx(0.8, rel=1e-15)
    assert float(p.f_velocity.thr_deg_per_s) == pytest.approx(10.0, rel=1e-15)
    assert float(p.passive.C_p_deg_per_Nm) == pytest.approx(1300.0, rel=1e-15)
    assert float(p.passive.M_p0_Nm) == 0.05  # untouched
    # f_angle_scale is a scale whatever the flag; the recruitment shift an offset in us
    np.testing.assert_allclose(p.f_angle.torque_Nm, 0.75 * np.asarray(m.f_angle.torque_Nm), rtol=1e-15)
    np.testing.assert_allclose(p.recruitment.pulse_width_us, np.asarray(m.recruitment.pulse_width_us) + 7.0, rtol=1e-15)
    np.testing.assert_array_equal(p.recruitment.u, m.recruitment.u)


def test_activation_bandwidth_moves_the_pole():
    m = make_params("dynamic")
    f_an = -math.log(0.22) / (2 * math.pi * 0.1)
    p = perturb_plant(m, {"f_an_hz": -0.2}, {"f_an_hz": True})
    assert float(p.a) == pytest.approx(math.exp(-2 * math.pi * (f_an - 0.2) * 0.1), rel=1e-13)
    assert float(parameter_value(p, "f_an_hz")) == pytest.approx(f_an - 0.2, rel=1e-13)


def test_passive_pivot_keeps_the_torque_at_the_pivot():
    m = make_params("dynamic")
    p = perturb_plant(
        m, {"M_p0_Nm": 0.01, "C_p_deg_per_Nm": 800.0}, {"M_p0_Nm": True, "C_p_deg_per_Nm": True}, passive_pivot_deg=100.0
    )
    assert float(p.passive.C_p_deg_per_Nm) == pytest.approx(1800.0)
    # M_p0 - 100/C_p changes by M_p0's own error only
    assert float(p.passive(100.0)) == pytest.approx(float(m.passive(100.0)) + 0.01, abs=1e-15)
    assert float(p.passive.M_p0_Nm) == pytest.approx(0.06 + 100.0 * (1 / 1800.0 - 1 / 1000.0), abs=1e-15)
    # the order of the names does not matter
    q = perturb_plant(
        m, {"C_p_deg_per_Nm": 800.0, "M_p0_Nm": 0.01}, {"M_p0_Nm": True, "C_p_deg_per_Nm": True}, passive_pivot_deg=100.0
    )
    assert float(q.passive.M_p0_Nm) == pytest.approx(float(p.passive.M_p0_Nm), abs=1e-16)


def test_bounds_clip_the_perturbed_value():
    m = make_params("dynamic")
    p = perturb_plant(
        m, {"h2_s_per_deg": -0.005, "a": 5.0}, {"h2_s_per_deg": True}, bounds={"h2_s_per_deg": (0.0, math.inf), "a": (0.01, 0.9)}
    )
    assert float(p.f_velocity.h2_s_per_deg) == 0.0  # 0.002 - 0.005 clipped
    assert float(p.a) == 0.9


def test_lognormal_errors_are_the_robust_tunings_old_draws():
    """The robust tuning's plants: x*exp(sigma*z_i) with z_i from the key split
    in five (a, f_angle, h1, M_p0, C_p), a clipped to [0.01, 0.9], h1 to [0.05, 0.95]."""
    from diffmuscle.control.robust import PLANT_BOUNDS, PLANT_ERRORS

    m = make_params("dynamic")
    key = jax.random.key(3)
    p = perturb_plant(m, lognormal_errors(key, 0.3, PLANT_ERRORS), bounds=PLANT_BOUNDS)
    k = jax.random.split(key, 5)
    e = [math.exp(0.3 * float(jax.random.normal(k[i]))) for i in range(5)]
    assert float(p.a) == pytest.approx(min(max(0.22 * e[0], 0.01), 0.9), rel=1e-15)
    np.testing.assert_allclose(p.f_angle.torque_Nm, np.asarray(m.f_angle.torque_Nm) * e[1], rtol=1e-15)
    assert float(p.f_velocity.h1) == pytest.approx(min(max(0.7 * e[2], 0.05), 0.95), rel=1e-15)
    assert float(p.passive.M_p0_Nm) == pytest.approx(0.05 * e[3], rel=1e-15)
    assert float(p.passive.C_p_deg_per_Nm) == pytest.approx(1000.0 * e[4], rel=1e-15)


def test_perturb_plant_vmaps_and_jits_without_retracing():
    m = make_params("dynamic")
    traces = []

    @eqx.filter_jit
    def batch(params, e):
        traces.append(1)
        return jax.vmap(lambda x: perturb_plant(params, {"a": x, "C_p_deg_per_Nm": 2 * x}))(e)

    p = batch(m, jnp.array([0.0, 0.1, -0.1]))
    np.testing.assert_allclose(p.a, 0.22 * np.array([1.0, 1.1, 0.9]), rtol=1e-15)
    np.testing.assert_allclose(p.passive.C_p_deg_per_Nm, 1000.0 * np.array([1.0, 1.2, 0.8]), rtol=1e-15)
    batch(m, jnp.array([0.2, 0.3, 0.4]))
    assert len(traces) == 1


def test_missing_and_unknown_names():
    two = make_params("two_line")
    assert parameter_value(two, "tau_s") is None
    with pytest.raises(ValueError, match="two_line velocity factor has no tau_s"):
        perturb_plant(two, {"tau_s": 0.1})
    with pytest.raises(KeyError, match="unknown plant error"):
        perturb_plant(two, {"load_zeta": 0.1})
    with pytest.raises(KeyError, match="unknown load error"):
        perturb_load(200.0, 1.0, 2.0, 100.0, {"a": 0.1})


def test_perturb_load_closed_form():
    out = perturb_load(
        200.0,
        1.0,
        2.0,
        100.0,
        {"load_C_deg_per_Nm": 0.1, "load_zeta": 1.0, "load_f_n_hz": -0.5, "load_phi_nom_deg": 3.0},
        {"load_phi_nom_deg": True},
    )
    assert out == pytest.approx((220.0, 2.0, 1.0, 103.0), rel=1e-15)


def test_plant_problems():
    assert plant_problems(make_params("dynamic")) == []
    bad = perturb_plant(make_params("dynamic"), {"a": 4.0, "C_p_deg_per_Nm": -2.0, "tau_s": -1.0})
    assert plant_problems(bad) == ["a = 1.1", "C_p = -1000", "tau = 0"]
    crossed = perturb_plant(make_params("two_line"), {"h2_s_per_deg": 0.05}, {"h2_s_per_deg": True})
    assert plant_problems(crossed) == ["h3 = 0.03 <= h2 = 0.052"]


def test_two_line_to_dynamic_meets_where_the_lines_meet():
    two = make_params("two_line")
    dyn = convert_velocity(two, "dynamic")
    fv = dyn.f_velocity
    thr = (1 - 0.7) / (0.03 - 0.002)
    assert float(fv.thr_deg_per_s) == pytest.approx(thr, rel=1e-15)
    assert float(fv.tau_s) == 1.0 and float(fv.h3_s_per_deg) == 0.03
    # above thr the dynamic factor is the two-line factor's second line
    for v in (thr + 1.0, thr + 10.0):
        assert float(fv.above(v)) == pytest.approx(float(two.f_velocity(v, 0.0, 0.1)[0]), rel=1e-14)
    back = convert_velocity(dyn, "two_line")
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.all(x == y)), back, two))
    assert convert_velocity(two, None) is two and convert_velocity(two, "two_line") is two
    assert float(convert_velocity(two, "dynamic", tau_s=0.5).f_velocity.tau_s) == 0.5


def test_dynamic_to_two_line_needs_h3_above_h2():
    from diffmuscle.params import Dynamic, PiecewiseVelocity

    m = make_params("dynamic")
    no_h3 = eqx.tree_at(lambda p: p.f_velocity, m, Dynamic(0.7, 0.002, 1.0, 8.0))
    with pytest.raises(InputError, match="needs h3_s_per_deg"):
        convert_velocity(no_h3, "two_line")
    # a fit's start: a default h3, raised to h2 + gap
    start = convert_velocity(no_h3, "two_line", missing_h3_s_per_deg=0.03, min_line_gap_s_per_deg=1e-3)
    assert float(start.f_velocity.h3_s_per_deg) == 0.03
    steep = eqx.tree_at(lambda p: p.f_velocity, m, Dynamic(0.7, 0.05, 1.0, 8.0, 0.03))
    with pytest.raises(InputError, match="h3_s_per_deg > h2_s_per_deg"):
        convert_velocity(steep, "two_line")
    raised = convert_velocity(steep, "two_line", min_line_gap_s_per_deg=1e-3)
    assert float(raised.f_velocity.h3_s_per_deg) == pytest.approx(0.051, rel=1e-15)
    # under jit the value check is skipped (tracers), the conversion is the same
    jitted = eqx.filter_jit(lambda p: convert_velocity(p, "two_line"))(m)
    assert float(jitted.f_velocity.h3_s_per_deg) == 0.03
    piece = eqx.tree_at(lambda p: p.f_velocity, m, PiecewiseVelocity([1.0, 20.0], [0.9, 0.5]))
    with pytest.raises(InputError, match="cannot convert a piecewise"):
        convert_velocity(piece, "two_line")
