"""``jaxflow bench``: the cost of a forward run and of a gradient, measured on this machine.

Every figure is a median over interleaved repetitions (A B C A B C ...), so that ratios compare
runs made side by side under the same load. The reference is a plain C loop of the same scheme
(``projection.c``: the same arithmetic, step for step, checked to give the same b(t)), compiled
here with ``cc -O3 -march=native``; a NumPy loop is timed too, as what a user would write first.
"""

from __future__ import annotations

import ctypes
import math
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow import timegrid
from jaxflow._numerics import x64
from jaxflow._pytree import along
from jaxflow.calibrate.model import Misfit
from jaxflow.observables import resolved_curvature
from jaxflow.rheology import ConstantViscosity
from jaxflow.scene import Scene
from jaxflow.schemes import projection
from jaxflow.simulate import simulate, simulate_batch

C_SOURCE = pathlib.Path(__file__).with_name("projection.c")
C_FLAGS = ("-O3", "-march=native", "-shared", "-fPIC")
SLOPES = (19.0, 22.0, 24.0)  # deg: the three slopes of the gradient benchmark (as in Table 1)
BATCH = 64


def default_scene(theta_deg=22.0, nu=5e-5, delta_deg=26.0):
    return Scene.from_degrees(theta_deg, delta_deg, rheology=ConstantViscosity(nu))


def interleaved(candidates, repeats):
    """{name: median seconds} of calls made in the order A B C A B C ... ``repeats`` times."""
    times = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, call in candidates.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in times.items()}


def timed_first_call(call):
    """Seconds of the first call (tracing + compilation + one run) and its result."""
    start = time.perf_counter()
    out = jax.block_until_ready(call())
    return time.perf_counter() - start, out


# -- the C and NumPy references ------------------------------------------------------------------
def compile_c(workdir):
    """ctypes handle of projection.c built with C_FLAGS, or (None, reason)."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None, "no C compiler found (set CC or install gcc/clang): C figures are null"
    lib = pathlib.Path(workdir) / "libprojection.so"
    try:
        subprocess.run([cc, *C_FLAGS, "-o", str(lib), str(C_SOURCE), "-lm"], check=True,
                       capture_output=True, text=True)
    except subprocess.CalledProcessError as err:
        return None, f"{cc} failed: {err.stderr.strip().splitlines()[-1] if err.stderr else err}"
    handle = ctypes.CDLL(str(lib))
    D = ctypes.POINTER(ctypes.c_double)
    handle.projection_run.restype = ctypes.c_int
    handle.projection_run.argtypes = [D, D, ctypes.c_int, ctypes.c_int, *[ctypes.c_double] * 5,
                                      D, ctypes.c_double, D, ctypes.c_int, D, D]
    return handle, f"{cc} {' '.join(C_FLAGS)}"


def reference_inputs(scene, plan):
    nz = plan.nz
    dz = float(scene.h) / nz
    Z = (np.arange(nz) + 0.5) * dz
    U0 = np.asarray(scene.initial_velocity(jnp.asarray(Z)))
    nu = float(scene.rheology.nu)
    S = float(scene.source_term)
    C0 = float(resolved_curvature(S / nu, scene.profile.interface_shear(scene.b0, scene.h), dz))
    return U0, nu, S, C0


def run_c(handle, scene, plan):
    """(b(t) up to the stop, t_stop) from the C loop."""
    U0, nu, S, C0 = reference_inputs(scene, plan)
    U, work = U0.copy(), np.empty(plan.nz)
    b = np.empty(plan.n_steps + 1)
    t_stop = ctypes.c_double()
    D = ctypes.POINTER(ctypes.c_double)
    span = projection.stop_span(plan)
    ring, window = np.zeros(span + 4), np.zeros(span + 4)
    n = handle.projection_run(U.ctypes.data_as(D), work.ctypes.data_as(D), plan.nz, plan.n_steps,
                              plan.dt, float(scene.h), nu, S, C0, b.ctypes.data_as(D),
                              float(scene.b0), ctypes.byref(t_stop), span,
                              ring.ctypes.data_as(D), window.ctypes.data_as(D))
    return b[:n + 1], t_stop.value


def run_numpy(scene, plan):
    """The same loop in NumPy, vectorised over the cells, one Python iteration per step."""
    U, nu, S, C0 = reference_inputs(scene, plan)
    nz, dt, h = plan.nz, plan.dt, float(scene.h)
    dz = h / nz
    r, thr = nu * dt / dz**2, 0.5 * C0 * dz**2
    Z = (np.arange(nz) + 0.5) * dz
    b = [float(scene.b0)]
    maxima = []
    for n in range(plan.n_steps):
        m0 = U.max()
        maxima.append(m0)
        ghost = np.concatenate([-U[:1], U, U[-1:]])
        V = U + r * (ghost[2:] - 2.0 * U + ghost[:-2]) - S * dt
        U = np.maximum(V, 0.0)
        x = U / thr
        s = np.clip(np.sqrt(np.maximum(x, 1.0)) - 1.0, 0.0, 1.0)
        psi = np.where(x > 1.0, s * s * (3.0 - 2.0 * s), 0.0)
        bj = Z - np.sqrt(2.0 * U / C0)
        bb = np.sum(np.diff(psi, prepend=0.0) * bj) + (1.0 - psi[-1]) * h
        xc = np.clip(x, 0.0, 1.0)
        floor = (np.sum(1.0 - xc * xc * (3.0 - 2.0 * xc)) - 1.5) * dz
        b.append(min(max(bb, floor, 0.0), h))
        m1 = V.max()
        if m0 > 0.0 and m1 <= 0.0:
            return np.array(b), extrapolated_stop(n, dt, maxima, m1, projection.stop_span(plan))
    return np.array(b), math.inf


def extrapolated_stop(n, dt, maxima, last, span):
    """The stop as the projection scheme places it: the root of the cubic through max U of steps
    n-3..n (at s = -3..0) by Newton's method from the linear estimate between max U^n and
    ``last``, the step's pre-projection maximum (:func:`jaxflow.observables.dense_crossing`),
    refined, once span + 4 moving samples exist, by the root of the kernel-weighted quadratic
    through them (:func:`jaxflow.observables.smooth_crossing`)."""
    linear = maxima[-1] / (maxima[-1] - last)
    if n < 3:
        return (n + linear) * dt
    m = maxima[-4:]

    def p(s):
        nodes = (-3.0, -2.0, -1.0, 0.0)
        return sum(m[j] * math.prod((s - nodes[k]) / (nodes[j] - nodes[k])
                                    for k in range(4) if k != j) for j in range(4))
    s, eps = linear, 1e-7
    for _ in range(8):
        slope = (p(s + eps) - p(s - eps)) / (2.0 * eps)
        if not slope < 0.0:
            s = linear
            break
        s = min(max(s - p(s) / slope, 0.0), 2.0)
    q = span + 4
    if n < q - 1:
        return (n + s) * dt
    samples = np.asarray(maxima[-q:])
    nodes = np.arange(1 - q, 1, dtype=float)

    def fit(r):  # c0, the weighted fit's value at s = r
        x = (nodes - r) / span
        w = np.where((x > -1.0) & (x < 0.0), (4.0 * x * (1.0 + x)) ** 2, 0.0)
        A = np.stack([np.ones_like(x), x, x * x], axis=1)
        return np.linalg.solve(A.T @ (A * w[:, None]), (A * w[:, None]).T @ samples)[0]

    def slope(r, eps=1e-5):
        return (fit(r + eps) - fit(r - eps)) / (2.0 * eps)
    r = min(max(s, -2.0), 2.0)  # the chord method from the cubic's root
    d = slope(r)
    chord = d if d < 0.0 else -1.0
    for _ in range(4):
        r = min(max(r - fit(r) / chord, -2.0), 2.0)
    d = slope(r)
    if not (d < 0.0 and abs(fit(r)) <= math.sqrt(np.finfo(float).eps) * np.max(np.abs(samples))):
        return (n + s) * dt
    return (n + r - fit(r) / d) * dt  # the last Newton step, as there


# -- the benchmarks -------------------------------------------------------------------------------
def forward(repeats, workdir):
    """JAX against C and NumPy: constant nu, nz = 200, theta = 22 deg, b every step, to t_stop."""
    scene = default_scene()
    # b reconstructed from U (eq. 32) as the C and NumPy loops do, to compare them; b of the
    # momentum balance (interface "auto") reuses, after the run, the sums of U of every step
    plan = timegrid.plan(scene, nz=200, interface="continuous")
    run = jax.jit(lambda s: simulate(s, plan=plan))
    compile_s, sol = timed_first_call(lambda: run(scene))
    t_stop = float(sol.t_stop)
    steps_to_stop = int(math.ceil(t_stop / plan.dt))
    handle, c_note = compile_c(workdir)
    candidates = {"jax": lambda: jax.block_until_ready(run(scene))}
    record = {"nz": plan.nz, "theta_deg": 22.0, "nu": 5e-5, "dt": plan.dt, "t_stop": t_stop,
              "steps_to_stop": steps_to_stop, "steps_computed": plan.block * math.ceil(
                  steps_to_stop / plan.block), "c_compiler": c_note}
    if handle is not None:
        b_c, t_c = run_c(handle, scene, plan)
        n = min(len(b_c), len(sol.b))
        record["c_max_b_difference_m"] = float(np.max(np.abs(b_c[:n] - np.asarray(sol.b)[:n])))
        record["c_t_stop_difference_s"] = abs(t_c - t_stop)
        candidates["c"] = lambda: run_c(handle, scene, plan)
    times = interleaved(candidates, repeats)
    np_start = time.perf_counter()
    b_np, t_np = run_numpy(scene, plan)
    numpy_s = time.perf_counter() - np_start  # one run: it takes seconds
    record["numpy_t_stop_difference_s"] = abs(t_np - t_stop)
    record.update({
        "jax_ms": 1e3 * times["jax"], "c_ms": 1e3 * times["c"] if "c" in times else None,
        "numpy_ms": 1e3 * numpy_s, "compile_s": compile_s - times["jax"],
        "ratio_vs_c": times["jax"] / times["c"] if "c" in times else None,
        "ratio_numpy_vs_jax": numpy_s / times["jax"],
    })
    return record


def three_slope_misfit(nz):
    """A Misfit over SLOPES on data generated here (synthetic: nu = 5e-5, delta = 26 deg)."""
    from jaxflow.calibrate.campaign import Campaign, FreeParameter
    from jaxflow.calibrate.data import Dataset, InterfaceObservation, StoppingTimeObservation

    interface, stops = [], []
    for theta in SLOPES:
        sol = simulate(default_scene(theta), nz=nz)
        t = np.linspace(0.02, 0.9 * float(sol.t_stop), 12)
        b = np.interp(t, np.asarray(sol.t), np.asarray(sol.b))
        interface.append(InterfaceObservation(theta, t, b, 1e-4, None, "<bench>"))
        stops.append(StoppingTimeObservation(theta, float(sol.t_stop), 0.01))
    dataset = Dataset(name="bench (synthetic, generated in memory)", source="jaxflow bench",
                      synthetic=True, scene={}, interface=tuple(interface), velocity=(),
                      stopping_time=tuple(stops), facts=(), path="<bench>")
    campaign = Campaign(path="<bench>", dataset=dataset, rheology="constant", scheme="projection",
                        nz=nz, courant=0.9, free=(FreeParameter("nu", 4e-5, 1e-5, 1e-4),
                                                  FreeParameter("delta_deg", 26.5, 25.5, 28.0)),
                        fixed={}, steps=0, tolerance=1e-9)
    return Misfit(campaign)


def gradient(repeats, nz):
    """value_and_grad of a three-slope misfit (the one the fit uses) against the misfit alone."""
    misfit = three_slope_misfit(nz)
    x = misfit.to_unconstrained(np.array([4.5e-5, 26.3]))
    value = jax.jit(misfit.value)
    value_and_grad = jax.jit(jax.value_and_grad(misfit.objective))
    # plain reverse mode, for comparison (through the scan driver, which reverse mode needs)
    reverse = jax.jit(jax.value_and_grad(Misfit(misfit.campaign, adjoint="reverse").value))
    compile_value, v = timed_first_call(lambda: value(x))
    compile_vg, (v2, g) = timed_first_call(lambda: value_and_grad(x))
    compile_rev, (_, g_rev) = timed_first_call(lambda: reverse(x))
    times = interleaved({"value": lambda: jax.block_until_ready(value(x)),
                         "value_and_grad": lambda: jax.block_until_ready(value_and_grad(x)),
                         "reverse": lambda: jax.block_until_ready(reverse(x))}, repeats)
    return {
        "slopes_deg": list(SLOPES), "nz": nz, "free": list(misfit.names),
        "steps_per_slope": [g_["plan"].n_steps for g_ in misfit.groups],
        "value_ms": 1e3 * times["value"], "value_and_grad_ms": 1e3 * times["value_and_grad"],
        "ratio_value_and_grad_vs_value": times["value_and_grad"] / times["value"],
        "mode": ("forward: the derivative rows ride through the steps with U "
                 "(projection.solve_jvp), behind a custom VJP (Misfit.objective)"),
        "reverse_value_and_grad_ms": 1e3 * times["reverse"],
        "ratio_reverse_vs_value": times["reverse"] / times["value"],
        "forward_vs_reverse_gradient_max_rel_difference": float(
            np.max(np.abs(np.asarray(g) - np.asarray(g_rev)) / np.abs(np.asarray(g_rev)))),
        "compile_value_s": compile_value - times["value"],
        "compile_value_and_grad_s": compile_vg - times["value_and_grad"],
        "compile_reverse_s": compile_rev - times["reverse"],
        "value_equal": bool(float(v) == float(v2)),
    }


def memory(n_steps=100_000, nz=200):
    """Peak temporary memory (XLA's compiled memory analysis) of a run of n_steps steps of nz cells:
    forward, gradient in forward mode, gradient in reverse mode (checkpointed blocks)."""
    scene = default_scene(theta_deg=26.0 - 1e-3)  # slow: it is still moving after n_steps steps
    dz = float(scene.h) / nz
    dt = 0.9 * dz**2 / (2.0 * 5e-5)
    plan = timegrid.plan(scene, nz=nz, t_end=n_steps * dt, snapshots=(0.0,))

    def mean_b(nu):
        return jnp.mean(simulate(scene.replace(rheology=ConstantViscosity(nu)),
                                    plan=plan).b)

    def mean_b_derivative(nu):  # the calibration's forward mode (Misfit.value_and_gradient)
        s, ds = along(lambda nu: scene.replace(rheology=ConstantViscosity(nu)), (nu,),
                      (jnp.ones(1),))
        return jnp.mean(projection.solve_jvp(s, ds, plan)[1].b)

    nu = jnp.asarray(5e-5)
    out = {"n_steps": plan.n_steps, "nz": nz,
           "trajectory_mib": plan.n_steps * nz * 8 / 2**20}
    for name, f in (("forward", mean_b), ("gradient_forward_mode", mean_b_derivative),
                    ("gradient_reverse_mode", jax.grad(mean_b))):
        analysis = jax.jit(f).lower(nu).compile().memory_analysis()
        out[f"{name}_temp_mib"] = (analysis.temp_size_in_bytes / 2**20
                                   if analysis is not None else None)
    return out


def batch(repeats, size=BATCH):
    """Per-simulation cost of a vmapped batch of ``size`` viscosities against one run."""
    nus = np.geomspace(2e-5, 5e-5, size)
    scenes = [default_scene(nu=float(nu)) for nu in nus]
    plan = timegrid.plan(scenes[-1], nz=200)
    single = jax.jit(lambda s: simulate(s, plan=plan))
    compile_single, _ = timed_first_call(lambda: single(scenes[0]))
    compile_batch, _ = timed_first_call(lambda: simulate_batch(scenes, plan))
    times = interleaved({"single": lambda: jax.block_until_ready(single(scenes[-1])),
                         "batch": lambda: jax.block_until_ready(simulate_batch(scenes, plan))},
                        max(1, repeats // 2))
    return {"size": size, "devices": len(jax.devices()), "single_ms": 1e3 * times["single"],
            "batch_ms": 1e3 * times["batch"], "per_simulation_ms": 1e3 * times["batch"] / size,
            "ratio_per_simulation_vs_single": times["batch"] / size / times["single"],
            "note": "under vmap every scene runs the whole plan (no skip after its stop)"}


def cpu_model():
    """The CPU's model name where the system says it (Linux), else the machine type."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@x64
def run(quick=False, log=print):
    """All benchmarks; quick: fewer repetitions and a coarser gradient grid (under a minute)."""
    repeats = 5 if quick else 15
    record = {"machine": {"platform": platform.platform(), "processor": cpu_model(),
                          "cpus": os.cpu_count(),
                          "jax": jax.__version__, "device": str(jax.devices()[0])},
              "quick": quick, "repeats": repeats, "statistic": "median of interleaved repeats"}
    with tempfile.TemporaryDirectory(prefix="jaxflow-bench-") as workdir:
        log("jaxflow bench: forward run against C and NumPy ...")
        record["forward"] = forward(repeats, workdir)
    log("jaxflow bench: gradient of a three-slope misfit ...")
    record["gradient"] = gradient(repeats, nz=50 if quick else 100)
    log("jaxflow bench: memory of a run of 1e5 steps ...")
    record["memory"] = memory()
    log(f"jaxflow bench: batch of {BATCH} ...")
    record["batch"] = batch(repeats)
    return record
