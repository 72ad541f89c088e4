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

from jaxflow.cli import CACHE_MAX_BYTES

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_configure(config):
    cache = str(config.cache.mkdir("jax-compilation-cache"))
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache  # for the subprocesses too
    jax.config.update("jax_compilation_cache_dir", cache)
    # the workers and their subprocesses share the cache: with a size limit JAX locks its files
    # (an unlocked read of a program still being written by another process aborted a worker)
    os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(CACHE_MAX_BYTES)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)


@pytest.fixture
def record_property(record_property):
    """The built-in fixture, with NumPy and JAX values turned into plain Python ones first: the
    parallel runner (pytest-xdist) sends recorded properties between processes and serialises
    only built-in types."""
    def record(name, value):
        record_property(name, np.asarray(value).tolist())
    return record
