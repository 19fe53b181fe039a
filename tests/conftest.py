"""Strict test configuration: float64 on, silent rank promotion is an error."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import mrel_jax  # noqa: E402,F401
