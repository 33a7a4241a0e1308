"""Load discretisation against a closed form derived with complex poles."""

import cmath

import jax
import numpy as np
import pytest

from diffmuscle import DiscreteLoad, SecondOrderLoad, discretise, impulse_invariant

T = 0.1


def closed_form(I, B, C):
    """l1, l2, l3 from the poles p1, p2 of I*s^2 + B*s + 1/C (complex algebra;
    the double-pole formula where they coincide)."""
    disc = complex(B * B - 4 * I / C)
    p1 = (-B + cmath.sqrt(disc)) / (2 * I)
    p2 = (-B - cmath.sqrt(disc)) / (2 * I)
    e1, e2 = cmath.exp(p1 * T), cmath.exp(p2 * T)
    l1 = (e1 + e2).real
    l2 = (-cmath.exp((p1 + p2) * T)).real
    if abs(p1 - p2) < 1e-6 * abs(p1):  # rounding makes a double pole look split
        g = T * cmath.exp(-B / (2 * I) * T) / I  # double pole at -B/(2I)
    else:
        g = (e1 - e2) / (I * (p1 - p2))
    return l1, l2, (T * g).real


@pytest.mark.parametrize("zeta", [0.3, 0.7, 0.999, 1.0, 1.001, 1.5, 2.0])
@pytest.mark.parametrize("f_n", [1.0, 3.0])
@pytest.mark.parametrize("C", [100.0, 400.0])
def test_impulse_invariant_against_closed_form(zeta, f_n, C):
    load = SecondOrderLoad.from_natural(C, zeta, f_n, 85.0)
    got = [float(x) for x in impulse_invariant(load, T)]
    want = closed_form(float(load.I_Nm_s2_per_deg), float(load.B_Nm_s_per_deg), C)
    np.testing.assert_allclose(got, want, rtol=1e-11)


def test_critically_damped_limit_is_smooth():
    """Through zeta = 1 the coefficients are continuous and differentiable:
    the values at 1 -+ 1e-7 bracket those at 1 (the series branch) and match
    the double-pole closed form, and d l3 / d zeta is finite."""
    at = [float(x) for x in impulse_invariant(SecondOrderLoad.from_natural(200.0, 1.0, 2.0, 85.0), T)]
    load1 = SecondOrderLoad.from_natural(200.0, 1.0, 2.0, 85.0)
    np.testing.assert_allclose(at, closed_form(float(load1.I_Nm_s2_per_deg), float(load1.B_Nm_s_per_deg), 200.0), rtol=1e-12)
    for dz in (-1e-7, 1e-7):
        near = [float(x) for x in impulse_invariant(SecondOrderLoad.from_natural(200.0, 1.0 + dz, 2.0, 85.0), T)]
        np.testing.assert_allclose(near, at, rtol=1e-6)
    dl3 = jax.grad(lambda z: impulse_invariant(SecondOrderLoad.from_natural(200.0, z, 2.0, 85.0), T)[2])(1.0)
    fd = (
        float(impulse_invariant(SecondOrderLoad.from_natural(200.0, 1.0 + 1e-5, 2.0, 85.0), T)[2])
        - float(impulse_invariant(SecondOrderLoad.from_natural(200.0, 1.0 - 1e-5, 2.0, 85.0), T)[2])
    ) / 2e-5
    assert np.isfinite(float(dl3))
    np.testing.assert_allclose(float(dl3), fd, rtol=1e-5)


def test_static_gain_of_the_impulse_transform_is_not_C():
    # MODEL.md: about 0.97*C at 1 Hz and 0.75*C at 3 Hz (zeta = 1, T = 0.1 s)
    g1 = discretise(SecondOrderLoad.from_natural(200.0, 1.0, 1.0, 85.0), T).static_gain_deg_per_Nm / 200.0
    g3 = discretise(SecondOrderLoad.from_natural(200.0, 1.0, 3.0, 85.0), T).static_gain_deg_per_Nm / 200.0
    assert abs(float(g1) - 0.97) < 0.005
    assert abs(float(g3) - 0.75) < 0.005


@pytest.mark.parametrize("f_n", [1.0, 2.0, 4.0])
def test_gain_matched_has_gain_C_and_same_poles(f_n):
    imp = discretise(SecondOrderLoad.from_natural(300.0, 2.0, f_n, 85.0), T)
    gm = discretise(SecondOrderLoad.from_natural(300.0, 2.0, f_n, 85.0, transform="gain_matched"), T)
    np.testing.assert_allclose(float(gm.static_gain_deg_per_Nm), 300.0, rtol=1e-13)
    assert float(gm.l1) == float(imp.l1) and float(gm.l2) == float(imp.l2)


def test_physical_and_natural_forms_agree():
    nat = SecondOrderLoad.from_natural(250.0, 1.5, 2.5, 80.0)
    phys = SecondOrderLoad(nat.I_Nm_s2_per_deg, nat.B_Nm_s_per_deg, 250.0, 80.0)
    np.testing.assert_allclose(float(phys.zeta), 1.5, rtol=1e-14)
    np.testing.assert_allclose(float(phys.f_n_hz), 2.5, rtol=1e-14)
    w = 2 * np.pi * 2.5
    np.testing.assert_allclose(float(nat.I_Nm_s2_per_deg), 1 / (250.0 * w * w), rtol=1e-14)


def test_direct_discrete_load_passes_through_and_rest_angle():
    d = DiscreteLoad(1.1, -0.3, 40.0, 85.0)
    assert discretise(d, T) is d
    G = 40.0 / 0.2
    np.testing.assert_allclose(float(d.rest_angle_deg(0.05, 1000.0)), (85.0 + G * 0.05) / (1 + G / 1000.0), rtol=1e-14)
