"""Robust tuning: the gradient through the closed loop matches finite
differences, and Adam lowers the training loss. Tiny batch, short trials."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import ContinuousPlant
from diffmuscle.control.robust import GainCorrection, apply_correction, mean_rms, paper_controllers, robust_tune, sample_problems

PLANT = ContinuousPlant(2)


@pytest.fixture(scope="module")
def setup():
    model = make_params("dynamic")
    train = sample_problems(jax.random.key(0), model, 3, N=40)
    return model, train, paper_controllers("pid", model, train.model_loads, train.references_deg)


def test_zero_correction_is_the_paper_rule(setup):
    model, train, ctrls = setup
    same = apply_correction(GainCorrection(), ctrls)
    np.testing.assert_allclose(same.gains.K, ctrls.gains.K, rtol=1e-12)
    np.testing.assert_allclose(same.gains.z1, ctrls.gains.z1, rtol=1e-9)
    np.testing.assert_allclose(same.gains.z2, ctrls.gains.z2, rtol=1e-9)


def test_gradient_matches_finite_differences_and_descends(setup):
    model, train, ctrls = setup
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(lambda c: mean_rms(c, ctrls, train, PLANT)))
    base = dict(log_K_scale=0.1, dz1=-0.1, dz2=0.05)
    loss0, grad = value_and_grad(GainCorrection(**base))
    eps = 1e-6
    for name in base:
        up, _ = value_and_grad(GainCorrection(**{**base, name: base[name] + eps}))
        down, _ = value_and_grad(GainCorrection(**{**base, name: base[name] - eps}))
        fd = (float(up) - float(down)) / (2 * eps)
        assert float(getattr(grad, name)) == pytest.approx(fd, rel=1e-4, abs=1e-8)
    # a small step against the gradient lowers the loss
    step = jax.tree.map(lambda g: -0.02 * g / jnp.sqrt(sum(float(x) ** 2 for x in jax.tree.leaves(grad))), grad)
    moved = GainCorrection(*(base[k] + float(getattr(step, k)) for k in base))
    assert float(value_and_grad(moved)[0]) < float(loss0)


@pytest.mark.slow
def test_adam_lowers_the_loss(setup):
    model, train, _ = setup
    res, ctrls = robust_tune("pid", model, train, plant=PLANT, steps=4, learning_rate=0.05)
    final = float(mean_rms(res.correction, ctrls, train, PLANT))
    assert final < float(res.loss_history[0])
    assert bool(jnp.all(jnp.isfinite(res.loss_history)))


def test_a_second_call_with_new_values_does_not_recompile(setup):
    """One compiled optimiser step for every step of every call: a new
    learning rate, start and training set are values, not a new program."""
    from diffmuscle import DiscretePlant
    from diffmuscle.control import robust

    model, train, _ = setup
    plant = DiscretePlant()
    first, _ = robust_tune("pid", model, train, plant=plant, steps=1, learning_rate=0.05)
    compiled = robust._step._cached._cache_size()
    # Adam's first step moves every leaf by the learning rate (m/sqrt(v) = sign(grad))
    for name in ("log_K_scale", "dz1", "dz2"):
        assert abs(float(getattr(first.correction, name))) == pytest.approx(0.05, rel=1e-5)
    other = sample_problems(jax.random.key(7), model, 3, N=40)
    start = GainCorrection(0.1, 0.0, -0.1)
    second, _ = robust_tune("pid", model, other, plant=plant, steps=2, learning_rate=0.02, init=start)
    assert robust._step._cached._cache_size() == compiled == 1
    for name in ("log_K_scale", "dz1", "dz2"):
        moved = abs(float(getattr(second.correction, name)) - float(getattr(start, name)))
        assert 0.0 < moved <= 2 * 0.02 * (1 + 1e-5)
