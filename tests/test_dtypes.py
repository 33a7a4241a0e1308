"""`diffmuscle._dtypes`: `as_array` is `jnp.asarray` (dtype, weak type,
shape and values) and compiles nothing for host values; `strong` drops
weak types and keeps values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import monitoring

from diffmuscle._dtypes import as_array, strong

_VALUES = [
    0.5, -3, True, 1 + 2j, np.complex64(1j), np.float64(0.25), np.float32(1.5), np.int32(7), np.bool_(False),
    np.arange(3.0), np.arange(4, dtype=np.int16), np.zeros((2, 3), np.float32), np.array(2.0),
    [1.0, 2.0], (1, 2, 3), jnp.ones(2), jnp.asarray(0.5),
]  # fmt: skip


@pytest.mark.parametrize("dtype", [None, jnp.float64, jnp.float32, jnp.int32])
@pytest.mark.parametrize("x", _VALUES, ids=lambda x: f"{type(x).__name__}")
def test_as_array_is_jnp_asarray(x, dtype):
    try:
        a = jnp.asarray(x, dtype)
    except Exception as error:  # noqa: BLE001 - a cast jnp refuses (complex to real) is refused alike
        with pytest.raises(type(error)):
            as_array(x, dtype)
        return
    b = as_array(x, dtype)
    assert (b.dtype, b.weak_type, b.shape) == (a.dtype, a.weak_type, a.shape)
    np.testing.assert_array_equal(np.asarray(b), np.asarray(a))


def test_as_array_of_host_values_compiles_nothing():
    """Shapes no other test stages. On jax 0.10, `jnp.asarray` of the last
    one compiles jax's ``stage``: what `as_array` avoids."""
    compiled = []

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(duration)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        for shape in [(17, 3), (23,), (3, 1, 7)]:
            jax.block_until_ready(as_array(np.full(shape, 0.5)))
            jax.block_until_ready(as_array(np.full(shape, 2), jnp.float64))
            jax.block_until_ready(as_array(np.full(shape, True)))
        jax.block_until_ready(as_array(0.125))
        assert compiled == []
        jnp.asarray(np.full((19, 2, 3), 0.5)).block_until_ready()
        if jax.__version_info__[:2] == (0, 10):  # the release this was measured on
            assert len(compiled) == 1
    finally:
        monitoring.unregister_event_duration_listener(listen)


def test_strong_drops_weak_types_and_keeps_values():
    tree = {"a": jnp.asarray(0.5), "b": (jnp.asarray(3), np.float32(2.0)), "c": "label"}
    out = strong(tree)
    assert not out["a"].weak_type and out["a"].dtype == jnp.asarray(0.5).dtype and float(out["a"]) == 0.5
    assert not out["b"][0].weak_type and int(out["b"][0]) == 3
    assert out["c"] == "label"


def test_take_rows_is_numpy_indexing_of_every_leaf():
    from diffmuscle._dtypes import take_rows

    rng = np.random.default_rng(0)
    tree = {"a": jnp.asarray(rng.normal(size=(5, 3))), "b": (jnp.arange(5), jnp.asarray(rng.normal(size=(5, 2, 2)))), "c": None}
    index = np.array([4, 0, 0, 2])
    out = take_rows(tree, index)
    assert out["c"] is None
    for got, leaf in zip(jax.tree.leaves(out), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(leaf)[index])
        assert got.dtype == leaf.dtype
