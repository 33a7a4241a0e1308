"""The compensator (9)-(13): exact inversion of the discrete model, an
independent loop implementation, refusals, warnings and saturation counts."""

import jax.numpy as jnp
import numpy as np
import pytest
from control_ref import compensator_u
from helpers import make_params

from diffmuscle import DiscretePlant, FAngle, SecondOrderLoad, discretise, simulate_load
from diffmuscle.control import ReferenceRangeWarning, build_controller, closed_loop, compensate, paper_reference
from diffmuscle.io import InputError
from diffmuscle.simulate import discrete_loop_gain

# a stiff, well-damped load on which the explicit discrete model is stable
LOAD = SecondOrderLoad.from_natural(200.0, 2.0, 1.0, 95.0)


def smooth_reference(rest, N=100):
    """Up 8 deg (raised cosine over 4 s), hold, half back: stays above rest, so
    the muscle never has to push (u stays in [0, 1])."""
    t = np.arange(N) * 0.1
    up = 4.0 * (1 - np.cos(np.pi * np.clip((t - 1) / 4, 0, 1)))
    down = 2.0 * (1 - np.cos(np.pi * np.clip((t - 6) / 3, 0, 1)))
    return jnp.asarray(rest + up - down)


@pytest.fixture(scope="module", params=["two_line", "dynamic"])
def setup(request):
    p = make_params(request.param)
    dl = discretise(LOAD, p.T_sp_s)
    rest = float(dl.rest_angle_deg(p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm))
    return p, dl, rest


@pytest.mark.parametrize("preview", [2, 0])
def test_exact_inversion_of_the_discrete_model(setup, preview):
    p, dl, rest = setup
    r = smooth_reference(rest)
    out = compensate(p, LOAD, r, preview)
    assert bool(out.ok)
    assert int(out.n_saturated_low) == 0 and int(out.n_saturated_high) == 0
    assert float(jnp.min(out.u_raw)) > -1e-12 and float(jnp.max(out.u)) < 1.0
    trial = closed_loop(build_controller("compensator", p, LOAD, r, preview=preview), p, LOAD, r, plant=DiscretePlant())
    target = r if preview == 2 else jnp.concatenate([r[:1], r[:1], r[:-2]])
    rms = float(jnp.sqrt(jnp.mean((target - trial.angle_deg) ** 2)))
    assert rms < 1e-9
    # the same plant run open-loop by the core simulator, and its stability
    sim = simulate_load(p, dl, trial.u_plant)
    np.testing.assert_allclose(sim.angle_deg, trial.angle_deg, atol=1e-12)
    assert float(discrete_loop_gain(p, dl, sim)) < 1.0


def test_against_a_plain_loop_with_saturation(setup):
    p, dl, rest = setup
    load = SecondOrderLoad.from_natural(100.0, 1.0, 2.0, 95.0)
    dl = discretise(load, p.T_sp_s)
    r = paper_reference(float(dl.rest_angle_deg(p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm)))
    for preview in (2, 0):
        out = compensate(p, load, r, preview)
        expect = compensator_u(p, float(dl.l1), float(dl.l2), float(dl.l3), 95.0, np.asarray(r), preview)
        np.testing.assert_allclose(out.u_raw, expect, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out.u, np.clip(expect, 0, 1), atol=1e-12)
        assert int(out.n_saturated_low) == int(np.sum(expect < -1e-9))
        assert int(out.n_saturated_high) == int(np.sum(expect > 1 + 1e-9))
        assert int(out.n_saturated_high) > 0  # this load needs more than full activation
        np.testing.assert_allclose(
            out.pulse_width_us, np.interp(np.clip(expect, 0, 1), p.recruitment.u, p.recruitment.pulse_width_us), atol=1e-9
        )


def test_refuses_non_positive_gain():
    p = make_params("two_line")
    p = type(p)(p.T_sp_s, p.a, p.recruitment, FAngle([80.0, 90.0, 130.0], [0.0, 0.0, 0.2]), p.f_velocity, p.passive)
    r = jnp.full(20, 85.0).at[10:].set(100.0)
    with pytest.raises(InputError, match="f_angle\\*fv"):
        compensate(p, LOAD, r, 0)
    out = compensate(p, LOAD, r, 0, check=False)
    assert not bool(out.ok)


def test_bad_input():
    p = make_params("dynamic")
    r = jnp.full(20, 100.0)
    with pytest.raises(InputError, match="zeta"):
        compensate(p, SecondOrderLoad.from_natural(200.0, 0.0, 1.0, 95.0), r)
    with pytest.raises(InputError, match="C_deg_per_Nm"):
        compensate(p, SecondOrderLoad.from_natural(-200.0, 1.0, 1.0, 95.0), r)
    with pytest.raises(InputError, match="at least 3 samples"):
        compensate(p, LOAD, r[:2])
    with pytest.raises(InputError, match="preview"):
        compensate(p, LOAD, r, 1)
    with pytest.warns(ReferenceRangeWarning, match="outside f_angle"):
        compensate(p, LOAD, jnp.full(20, 70.0))
