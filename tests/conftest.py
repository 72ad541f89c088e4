"""Strict numerics for every test: float64, and rank promotion raises (as in diffrax's tests)."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def record_property(record_property):
    """The built-in fixture, with NumPy and JAX values turned into plain Python ones first: the
    parallel runner (pytest-xdist) sends recorded properties between processes and serialises
    only built-in types."""
    def record(name, value):
        record_property(name, np.asarray(value).tolist())
    return record
