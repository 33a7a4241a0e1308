"""Test configuration: float64 everywhere and rank promotion as an error, so a
shape mistake fails loudly instead of broadcasting."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
