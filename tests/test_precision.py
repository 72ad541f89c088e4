"""Importing jaxflow leaves the process's precision alone; the solvers still compute in float64.

These run in a fresh interpreter (the test process has 64-bit types on, see conftest.py) and
compare with the same computation done here: the values must agree to the last bit, since the
same float64 program runs in both.
"""

import json
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxflow as jf
from jaxflow._numerics import TRACED_IN_FLOAT32

ROOT = pathlib.Path(__file__).resolve().parents[1]

FRESH = r"""
import json, sys
import numpy as np
import jax
import jaxflow as jf
from jaxflow.calibrate import Misfit, load_campaign
out = {"x64_after_import": bool(jax.config.jax_enable_x64)}
scene = jf.Scene.from_degrees(22.0)
sol = jf.simulate(scene, nz=50)
out["dtype"] = str(sol.b.dtype)
out["t_stop"] = float(sol.t_stop)
out["b_mean"] = float(np.asarray(sol.b).mean())  # numpy: the caller is in 32 bits
out["exact_t_stop"] = float(jf.simulate(scene.replace(rheology=jf.Inviscid())).t_stop)
plan = jf.plan(scene, nz=50)
try:
    jax.grad(lambda nu: jf.simulate(scene.replace(rheology=jf.ConstantViscosity(nu)),
                                    plan=plan).t_stop)(5e-5)
    out["refused"] = None
except ValueError as err:
    out["refused"] = str(err)
with jax.enable_x64(True):
    out["grad"] = float(jax.grad(lambda nu: jf.simulate(
        scene.replace(rheology=jf.ConstantViscosity(nu)), plan=plan).t_stop)(5e-5))
plan32 = jf.plan(scene, nz=50, dtype="float32")
out["grad32"] = float(jax.grad(lambda nu: jf.simulate(
    scene.replace(rheology=jf.ConstantViscosity(nu)), plan=plan32).t_stop)(5e-5))
misfit = Misfit(load_campaign(sys.argv[1]))
out["misfit"] = float(misfit.value(misfit.initial()))
out["x64_at_end"] = bool(jax.config.jax_enable_x64)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def fresh():
    campaign = ROOT / "calibration" / "quickstart.toml"
    run = subprocess.run([sys.executable, "-c", FRESH, str(campaign)], capture_output=True,
                         text=True, check=True, cwd=ROOT, timeout=600)
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_import_does_not_switch_the_process_to_64_bits(fresh):
    assert fresh["x64_after_import"] is False
    assert fresh["x64_at_end"] is False


def test_solvers_compute_in_float64_without_the_global_switch(fresh):
    scene = jf.Scene.from_degrees(22.0)
    sol = jf.simulate(scene, nz=50)
    assert fresh["dtype"] == "float64"
    # the same float64 program in both processes: identical to the bit
    assert fresh["t_stop"] == float(sol.t_stop)
    assert fresh["b_mean"] == float(np.asarray(sol.b).mean())
    assert fresh["exact_t_stop"] == float(jf.simulate(scene.replace(rheology=jf.Inviscid())).t_stop)


def test_a_float32_caller_is_told_how_to_differentiate(fresh):
    assert fresh["refused"] == TRACED_IN_FLOAT32
    scene = jf.Scene.from_degrees(22.0)
    plan = jf.plan(scene, nz=50)
    grad = jax.grad(lambda nu: jf.simulate(scene.replace(rheology=jf.ConstantViscosity(nu)),
                                           plan=plan).t_stop)(5e-5)
    # inside `with jax.enable_x64(True)` the derivative is the float64 one, but the caller's
    # input 5e-5 is a float32 there: nu differs by its float32 rounding (relative 3e-8), and the
    # derivative by as much times its own relative sensitivity, well under 1e-6
    assert fresh["grad"] == pytest.approx(float(grad), rel=1e-6)
    # a float32 plan runs natively in the float32 process: single-precision accuracy (the
    # derivative of a stop located within its step; 1e-3 is a few thousand float32 epsilons)
    assert fresh["grad32"] == pytest.approx(float(grad), rel=1e-3)


def test_the_calibration_misfit_too(fresh):
    from jaxflow.calibrate import Misfit, load_campaign

    misfit = Misfit(load_campaign(ROOT / "calibration" / "quickstart.toml"))
    assert fresh["misfit"] == float(misfit.value(misfit.initial()))


def test_entry_points_return_float64_inside_a_float32_block():
    with jax.enable_x64(False):
        sol = jf.simulate(jf.Scene.from_degrees(22.0), nz=20)
        assert sol.t.dtype == np.float64 and sol.U.dtype == np.float64
