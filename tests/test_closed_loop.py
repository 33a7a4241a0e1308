"""The closed loop: vmapped batches equal single trials, no retracing, the
pulse-width convention between model and plant, the score."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import ContinuousPlant, Recruitment, SecondOrderLoad, discretise
from diffmuscle.control import (
    PID,
    Combined,
    PIDGains,
    batch_closed_loop,
    closed_loop,
    closed_loop_score,
    compensate,
    paper_reference,
    pid_zeros,
    rms_deg,
)
from diffmuscle.io import InputError

PLANT = ContinuousPlant(3)  # few substeps: quick to compile, same code path as 10
N = 60


def _stack(*trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


@pytest.fixture(scope="module")
def batch():
    model = make_params("dynamic")
    items = []
    for i, (C, zeta, f_n) in enumerate([(200.0, 2.0, 1.0), (100.0, 1.0, 2.0), (400.0, 2.0, 3.0)]):
        load = SecondOrderLoad.from_natural(C, zeta, f_n, 100.0)
        plant = eqx.tree_at(
            lambda p: (p.a, p.passive.M_p0_Nm), model, (model.a * (1 + 0.1 * i), model.passive.M_p0_Nm * (1 - 0.1 * i))
        )
        rest = load.rest_angle_deg(plant.passive.M_p0_Nm, plant.passive.C_p_deg_per_Nm)
        r = paper_reference(rest, N=N)
        ctrl = Combined(
            compensate(model, load, r, 0).u_raw, PIDGains(0.02 + 0.01 * i, *pid_zeros(model, load)), model.recruitment
        )
        noise = 0.1 * jnp.cos(jnp.arange(N) * (1.0 + i))
        items.append((ctrl, plant, load, r, noise))
    return items


def test_vmap_equals_loop(batch):
    singles = [closed_loop(c, p, ld, r, plant=PLANT, noise_deg=n) for c, p, ld, r, n in batch]
    stacked = [_stack(*x) for x in zip(*batch, strict=True)]
    out = batch_closed_loop(*stacked[:4], plant=PLANT, noise_deg=stacked[4])
    vm = eqx.filter_vmap(lambda c, p, ld, r, n: closed_loop(c, p, ld, r, plant=PLANT, noise_deg=n))(*stacked)
    score = batch_closed_loop(*stacked[:4], plant=PLANT, noise_deg=stacked[4], score_only=True)
    for i, s in enumerate(singles):
        for name in (
            "angle_deg",
            "torque_Nm",
            "u",
            "pulse_width_us",
            "u_plant",
            "rms_deg",
            "n_saturated_low",
            "n_saturated_high",
        ):
            np.testing.assert_allclose(getattr(out, name)[i], getattr(s, name), rtol=0, atol=1e-12, err_msg=name)
            np.testing.assert_allclose(getattr(vm, name)[i], getattr(s, name), rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(score.rms_deg[i], s.rms_deg, rtol=1e-12)
        assert int(score.n_saturated_low[i]) == int(s.n_saturated_low)
        assert int(score.n_saturated_high[i]) == int(s.n_saturated_high)
        r, phi = np.asarray(s.reference_deg), np.asarray(s.angle_deg)
        assert float(s.rms_deg) == pytest.approx(np.sqrt(np.mean((r[:-2] - phi[2:]) ** 2)), rel=1e-12)
    np.testing.assert_allclose(rms_deg(out.reference_deg, out.angle_deg), out.rms_deg, rtol=1e-12)


def test_no_retracing_when_values_change(batch):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(c, p, ld, r, n):
        return closed_loop_score(c, p, ld, r, plant=PLANT, noise_deg=n)

    outs = [run(*item) for item in batch]
    assert len({float(o.rms_deg) for o in outs}) == len(batch)


def test_pulse_width_between_model_and_plant():
    model = make_params("two_line")
    # the plant's muscle recruits differently: its own curve maps the model's pulse widths
    plant = eqx.tree_at(lambda p: p.recruitment, model, Recruitment([60.0, 120.0, 180.0], [0.0, 0.6, 1.0]))
    load = SecondOrderLoad.from_natural(200.0, 2.0, 1.0, 95.0)
    r = paper_reference(load.rest_angle_deg(plant.passive.M_p0_Nm, plant.passive.C_p_deg_per_Nm), N=N)
    ctrl = PID(PIDGains(0.05, *pid_zeros(model, load)), model.recruitment)
    tr = closed_loop(ctrl, plant, load, r, plant=PLANT)
    pw = np.interp(np.asarray(tr.u), model.recruitment.u, model.recruitment.pulse_width_us)
    np.testing.assert_allclose(tr.pulse_width_us, pw, atol=1e-9)
    np.testing.assert_allclose(tr.u_plant, np.interp(pw, [60.0, 120.0, 180.0], [0.0, 0.6, 1.0]), atol=1e-12)
    assert float(jnp.max(jnp.abs(tr.u_plant - tr.u))) > 0.01
    # the plant starts at its own rest and the first sample reports it
    assert float(tr.angle_deg[0]) == pytest.approx(float(r[0]), abs=1e-12)


def test_bad_input(batch):
    c, p, ld, r, n = batch[0]
    with pytest.raises(InputError, match="built for a reference of"):
        closed_loop(c, p, ld, r[:-1], plant=PLANT)
    with pytest.raises(InputError, match="noise_deg"):
        closed_loop(c, p, ld, r, plant=PLANT, noise_deg=n[:-1])
    with pytest.raises(ValueError, match="continuous plant needs"):
        closed_loop(c, p, discretise(ld, 0.1), r, plant=PLANT)


def test_scheduled_gives_each_controllers_own_numbers(batch):
    """A mixed batch of the three kinds as `Scheduled` controllers, in one
    compiled loop, equals each controller's own closed loop (a saturating
    compensator included: its u is clip(c), raw c, whatever the feedback state)."""
    from diffmuscle.control import Compensator, scheduled

    ctrl, plant, load, r, noise = batch[1]
    comp = Compensator(ctrl.u_ff * 3.0, ctrl.model_recruitment)  # saturates high and low
    pid = PID(ctrl.gains, ctrl.model_recruitment)
    kinds = [comp, pid, ctrl]
    own = [closed_loop(c, plant, load, r, plant=PLANT, noise_deg=noise) for c in kinds]
    assert int(own[0].n_saturated_high) > 0
    mixed = _stack(*[scheduled(c, r) for c in kinds])
    out = batch_closed_loop(
        mixed,
        _stack(plant, plant, plant),
        _stack(load, load, load),
        _stack(r, r, r),
        plant=PLANT,
        noise_deg=_stack(noise, noise, noise),
    )
    for i, o in enumerate(own):
        for name in ("angle_deg", "u", "u_plant", "rms_deg", "n_saturated_low", "n_saturated_high"):
            np.testing.assert_allclose(getattr(out, name)[i], getattr(o, name), rtol=1e-13, atol=1e-13, err_msg=f"{i} {name}")
