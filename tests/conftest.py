"""Test configuration: float64 everywhere and rank promotion as an error, so a
shape mistake fails loudly instead of broadcasting."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import matplotlib  # noqa: E402

matplotlib.use("Agg")


import pytest  # noqa: E402
from helpers import make_params  # noqa: E402

from diffmuscle.protocols import identification_experiment  # noqa: E402


@pytest.fixture(scope="module")
def truth():
    """The dynamic test parameter set (a module may override it)."""
    return make_params("dynamic")


@pytest.fixture(scope="module")
def exp(truth):
    """The paper's identification experiment synthesised from `truth`, noise-free."""
    return identification_experiment(truth)
