"""Strict numerics for every test: float64, and rank promotion raises (as in diffrax's tests).

The suite's time goes mostly into XLA compilation, and many tests compile the same programs (a
campaign's misfit, the figures' runs, the notebooks' and command-line subprocesses), so compiled
programs are kept in JAX's persistent compilation cache inside pytest's own cache folder
(``.pytest_cache``): identical programs compile once per checkout, whichever process asks.
"""

import os

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_configure(config):
    cache = str(config.cache.mkdir("jax-compilation-cache"))
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache  # for the subprocesses too
    jax.config.update("jax_compilation_cache_dir", cache)


@pytest.fixture
def record_property(record_property):
    """The built-in fixture, with NumPy and JAX values turned into plain Python ones first: the
    parallel runner (pytest-xdist) sends recorded properties between processes and serialises
    only built-in types."""
    def record(name, value):
        record_property(name, np.asarray(value).tolist())
    return record
