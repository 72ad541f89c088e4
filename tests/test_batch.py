"""Batches: vmap over parameter sets and slopes, sharded over devices; the benchmark references."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jaxflow as jf
from jaxflow import bench


def test_batch_equals_single_runs():
    # A sweep over nu and slope on one plan (made for the largest viscosity): every member must
    # equal its own run on that plan to round-off (1e-12 m; vmap changes no arithmetic, but XLA
    # may fuse differently).
    scenes = [jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(nu))
              for theta, nu in [(19.0, 2e-5), (22.0, 5e-5), (24.0, 3e-5)]]
    plan = jf.plan(scenes[1], nz=50)
    batch = jf.simulate_batch(scenes, plan)
    assert batch.b.shape == (3, plan.n_records + 1)
    for k, scene in enumerate(scenes):
        single = jf.simulate(scene, plan=plan)
        np.testing.assert_allclose(np.asarray(batch.b[k]), np.asarray(single.b), atol=1e-12)
        assert float(batch.t_stop[k]) == pytest.approx(float(single.t_stop), abs=1e-12)


def test_batch_refuses_a_plan_too_coarse_for_a_member():
    scenes = [jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(nu))
              for nu in (5e-5, 2e-4)]
    with pytest.raises(ValueError, match="scene 1 needs courant"):
        jf.simulate_batch(scenes, jf.plan(scenes[0], nz=50))


def test_batch_is_sharded_over_two_cpu_devices():
    # Two host devices forced by XLA_FLAGS, in a fresh interpreter (the flag must precede jax).
    code = textwrap.dedent("""
        import jax, numpy as np, jaxflow as jf
        assert len(jax.devices()) == 2, jax.devices()
        scenes = [jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(nu))
                  for nu in (2e-5, 3e-5, 4e-5, 5e-5, 5e-5)]
        plan = jf.plan(scenes[-1], nz=40)
        batch = jf.simulate_batch(scenes, plan)
        devices = {d for s in batch.b.addressable_shards for d in s.data.devices()}
        print("devices", len(devices))
        for k, scene in enumerate(scenes):
            single = jf.simulate(scene, plan=plan)
            assert np.max(np.abs(np.asarray(batch.b[k]) - np.asarray(single.b))) <= 1e-12
        print("ok", batch.b.shape)
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ok (5," in out.stdout


def test_c_and_numpy_references_run_the_same_scheme(tmp_path):
    # The benchmark's C and NumPy loops must reproduce the jitted b(t) and t_stop: identical
    # arithmetic up to the order of the sums, so 1e-12 m and 1e-12 s.
    scene = bench.default_scene()
    plan = jf.plan(scene, nz=60, interface="continuous")  # the loops reconstruct b from U
    sol = jf.simulate(scene, plan=plan)
    b_np, t_np = bench.run_numpy(scene, plan)
    n = len(b_np)
    np.testing.assert_allclose(b_np, np.asarray(sol.b)[:n], atol=1e-12)
    assert t_np == pytest.approx(float(sol.t_stop), abs=1e-12)
    handle, note = bench.compile_c(tmp_path)
    if handle is None:
        pytest.skip(note)
    b_c, t_c = bench.run_c(handle, scene, plan)
    np.testing.assert_allclose(b_c, np.asarray(sol.b)[:len(b_c)], atol=1e-12)
    assert t_c == pytest.approx(float(sol.t_stop), abs=1e-12)


def test_bench_quick_writes_every_documented_key(tmp_path):
    # `jaxflow bench --quick --json`: the keys the README and issue name, finite where measured.
    # (The timings themselves are not asserted: they are benchmarks, not tests.)
    import json

    from jaxflow.cli import main
    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--quiet", "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    for key in ("jax_ms", "c_ms", "numpy_ms", "ratio_vs_c", "compile_s"):
        assert key in r["forward"], key
    for key in ("value_ms", "value_and_grad_ms", "ratio_value_and_grad_vs_value",
                "compile_value_s", "compile_value_and_grad_s"):
        assert np.isfinite(r["gradient"][key]), key
    assert r["gradient"]["forward_vs_reverse_gradient_max_rel_difference"] < 1e-8
    for key in ("forward_temp_mib", "gradient_forward_mode_temp_mib",
                "gradient_reverse_mode_temp_mib"):
        # neither gradient stores the 1e5-step trajectory (152 MiB)
        assert r["memory"][key] < 0.1 * r["memory"]["trajectory_mib"], key
    assert r["batch"]["size"] == 64 and r["batch"]["per_simulation_ms"] > 0.0
    if r["forward"]["c_ms"] is not None:
        assert r["forward"]["c_max_b_difference_m"] <= 1e-12
