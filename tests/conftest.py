"""Strict numerics for every test: float64, and rank promotion raises (as in diffrax's tests)."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
