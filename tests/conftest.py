"""Strict numerics for every test: float64, and rank promotion raises (as in diffrax's tests).

The tests keep no compiled programs between processes: JAX's persistent compilation cache is
off, for the test processes and for the command lines and notebooks they start
(``JAXFLOW_CACHE_DIR=off``). Writing to that cache (``executable.serialize()`` inside
``compilation_cache.put_executable_and_time``) aborted a pytest-xdist worker now and then with
jaxlib 0.10 on this CPU, and once the test run again on a fresh worker read a program from that
cache which returned wrong numbers: ``constant_source_solution`` of test_exact_sources gave b(t)
rising at a fifth of the true rate, at every one of its 1000 times, in a run where the same test
had passed on every other occasion. Sharing the cache saved 7% of the time of
test_cli.py + test_exact_sources.py (118 s against 127 s on two workers), not worth a wrong answer.

jaxlib 0.10 also crashes here without any cache: in the first CI-style run with the cache off,
two workers died inside XLA's compilation (``backend_compile_and_load``; a segmentation fault
compiling moving_interface.solve, an abort in test_projection's solve_jvp test). A test whose
worker crashes is therefore still run once more, on a fresh worker, and reported as "rerun"
(:func:`pytest_handlecrashitem`, the hook pytest-xdist provides for this); a second crash of the
same test fails it. Only crashes are retried: a failed assertion never is.
"""

import os

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_configure(config):
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    os.environ["JAXFLOW_CACHE_DIR"] = "off"  # the command lines the tests start
    jax.config.update("jax_compilation_cache_dir", None)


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
