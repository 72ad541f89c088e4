"""Strict numerics for every test: float64, and rank promotion raises (as in diffrax's tests).

The suite's time goes mostly into XLA compilation, and many tests compile the same programs (a
campaign's misfit, the figures' runs, the notebooks' and command-line subprocesses), so compiled
programs are kept in JAX's persistent compilation cache inside pytest's own cache folder
(``.pytest_cache``): identical programs compile once per checkout, whichever process asks.

Writing to that cache (``compilation_cache.put_executable_and_time``, in
``executable.serialize()``) has aborted a pytest-xdist worker now and then with jaxlib 0.10 on
this CPU (twice in CI and once in a local run, each time in another test, each of which passes
on its own). A test whose worker crashes is therefore run once more, on a fresh worker, and
reported as "rerun" (:func:`pytest_handlecrashitem`, the hook pytest-xdist provides for this); a
second crash of the same test fails it. Only crashes are retried: a failed assertion never is.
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


CRASHED = set()  # tests whose worker crashed once (in the controlling process)


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    """A test whose pytest-xdist worker crashed is run again once (see the module doc)."""
    if crashitem in CRASHED:
        return
    CRASHED.add(crashitem)
    sched.mark_test_pending(crashitem)
    report.outcome = "rerun"


def pytest_report_teststatus(report):
    if report.outcome == "rerun":
        return "rerun", "R", ("RERUN", {"yellow": True})
    return None


@pytest.fixture
def record_property(record_property):
    """The built-in fixture, with NumPy and JAX values turned into plain Python ones first: the
    parallel runner (pytest-xdist) sends recorded properties between processes and serialises
    only built-in types."""
    def record(name, value):
        record_property(name, np.asarray(value).tolist())
    return record
