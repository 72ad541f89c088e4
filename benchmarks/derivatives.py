"""Do the derivatives converge to the model's as the grid refines? (issue 16)

For each observable y(p) and parameter p, the AD derivative of the projection scheme (jax.grad
on a fixed-grid plan, in float64) is compared with a smooth reference over a window of p: the
derivative of a least-squares polynomial fitted to the values y(p) at the same points. The
error is reported relative to the mean |reference| over the window (rms and max), at nz = 50 to
400 (and 800 for d t_stop/d nu and the momentum b at 0.3 s), with the order fitted to the rms
errors against nz. The value's own wiggle (its largest
distance from the fitted polynomial, in cells or in steps) is reported too.

    python benchmarks/derivatives.py          # writes docs/derivatives.md and docs/derivatives.json

Scenes: the paper's default (22 deg, delta = 26 deg, h = 0.02 m, b0 = 0.005 m, linear profile)
with nu = 5e-5 m^2/s, and the mu(I) rheology with mu2 = tan 28 deg.
"""

from __future__ import annotations

import json
import math
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxflow as jf
from jaxflow.convergence import fitted_order
from jaxflow.observables import WindowedInterface, lowest_interface

jax.config.update("jax_enable_x64", True)  # this script differentiates in float64

ROOT = pathlib.Path(__file__).resolve().parent.parent
SIZES = (50, 100, 200, 400)
FINE = 800  # the finest grid, for the rows whose errors the issue bounds
FINE_ROWS = ("t_stop wrt nu", "b(0.3 s), momentum, +-1.5-cell window, wrt nu",
             "b(0.3 s), momentum, widths chosen by the model (1.5 cells of travel), wrt nu")
POINTS = 61
H = 0.02
SPEED = 0.0098  # m/s: db/dt of the default scene at 0.3 s (nz = 50..400 records), for the windows
# the plain b (sample_b, the records) reconstructed from U, as when this report was made; the
# default b of the momentum balance, pointwise, is in benchmarks/smoothed_derivatives.py
RECONSTRUCTION = {"interface": "continuous"}


def window_error(f, p0, half, degree):
    """(rms, max, wiggle) of the AD derivative of f over [p0 - half, p0 + half]."""
    ps = p0 + np.linspace(-half, half, POINTS)
    v, g = map(np.asarray, jax.jit(jax.vmap(jax.value_and_grad(f)))(jnp.asarray(ps)))
    x = (ps - p0) / half
    c = np.polyfit(x, v, degree)
    ref = np.polyval(np.polyder(c), x) / half
    err = (g - ref) / np.mean(np.abs(ref))
    return float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err))), float(
        np.max(np.abs(v - np.polyval(c, x))))


def constant(nu=5e-5, delta_deg=26.0):
    return jf.Scene.from_degrees(22.0, delta_deg, rheology=jf.ConstantViscosity(nu))


def cases(nodes=False):
    """(name, unit of the wiggle, builder(nz) -> (f, p0, half, degree, scale of the wiggle))."""
    def t_stop_nu(nz):
        plan = jf.plan(constant(5.5e-5), nz=nz, t_end=1.0)
        f = lambda nu: jf.simulate(constant(nu), plan=plan).t_stop  # noqa: E731
        return f, 5e-5, 0.05 * 5e-5, 4, plan.dt

    def t_stop_delta(nz):
        plan = jf.plan(constant(), nz=nz, t_end=1.2)
        f = lambda d: jf.simulate(constant().replace(delta=d), plan=plan).t_stop  # noqa: E731
        return f, math.radians(26.0), math.radians(0.1), 4, plan.dt

    def b_at(nz):  # b(0.3 s) over +-1.5 cells of its travel
        plan = jf.plan(constant(6e-5), nz=nz, t_end=0.5, samples=(0.3,), **RECONSTRUCTION)
        f = lambda nu: jf.simulate(constant(nu), plan=plan).sample_b[0]  # noqa: E731
        slope = abs(float(jax.grad(f)(5e-5)))
        return f, 5e-5, 1.5 * (H / nz) / slope, 3, H / nz

    def b_windowed(cells, method, points=None, model=False):  # averaged over a window of travel
        def build(nz):  # model: each half-width chosen by the run's own b (a campaign's default)
            obs = (WindowedInterface((0.3,), "bw", half_width=0.15, travel=cells * (H / nz))
                   if model else
                   WindowedInterface((0.3,), "bw", half_width=cells * (H / nz) / SPEED,
                                     points=points, method=method))
            plan = jf.plan(constant(6e-5), nz=nz, t_end=0.5, samples=(0.3,), observe=(obs,))
            f = lambda nu: jf.simulate(constant(nu), plan=plan).observed["bw"][0]  # noqa: E731
            slope = abs(float(jax.grad(f)(5e-5)))
            return f, 5e-5, 1.5 * (H / nz) / slope, 3, H / nz
        return build

    def misfit(window):  # chi-square of b at 12 times against data made at nu = 4e-5
        times = tuple(np.linspace(0.05, 0.6, 12).tolist())

        def build(nz):
            if window == "model":  # a campaign's default: 1.5 cells of travel, bias <= 0.1 sigma
                obs = (WindowedInterface(times, "bw", half_width=0.15, travel=1.5 * (H / nz),
                                         bias=1e-5),)
            else:
                obs = () if not window else (WindowedInterface(
                    times, "bw", half_width=3 * (H / nz) / SPEED, method=window),)
            plan = jf.plan(constant(5.5e-5), nz=nz, t_end=0.7, samples=times, observe=obs,
                           **RECONSTRUCTION)
            data = np.asarray(jf.simulate(constant(4e-5), nz=400, t_end=0.7,
                                          samples=times, **RECONSTRUCTION).sample_b)

            def f(nu):
                sol = jf.simulate(constant(nu), plan=plan)
                b = sol.observed["bw"] if window else sol.sample_b
                return jnp.sum(((b - data) / 1e-4) ** 2)
            return f, 5e-5, 0.05 * 5e-5, 4, 1.0
        return build

    def lowest(field, reconstructed=False):  # the Solution's (momentum), or of the records
        def build(nz):
            plan = jf.plan(constant(5.5e-5), nz=nz, t_end=1.0, **RECONSTRUCTION)

            def f(nu):
                sol = jf.simulate(constant(nu), plan=plan)
                if reconstructed:
                    return lowest_interface(sol.t, sol.b)[field == "b_min"]
                return getattr(sol, field)
            return f, 5e-5, 0.05 * 5e-5, 4, (H / nz if field == "b_min" else plan.dt)
        return build

    def mu_i_t_stop(nz):
        def scene(mu2_deg):
            return jf.Scene.from_degrees(22.0, rheology=jf.MuI(mu2=jnp.tan(jnp.radians(mu2_deg))))
        plan = jf.plan(scene(28.5), nz=nz, t_end=1.5)  # the largest viscosity of the window
        f = lambda m: jf.simulate(scene(m), plan=plan).t_stop  # noqa: E731
        return f, 28.0, 0.25, 4, plan.dt

    if nodes:  # nodes per window of the profile's mean: (label, build) of the comparison (the
        # momentum mean sums over every step of the projection scheme, it takes no nodes)
        return [(f"profile, +-3 cells, {points} nodes", b_windowed(3.0, "profile", points))
                for points in (25, 49, 97)]
    return [("t_stop wrt nu", "steps", t_stop_nu), ("t_stop wrt delta", "steps", t_stop_delta),
            ("b(0.3 s) wrt nu", "cells", b_at),
            ("b(0.3 s), +-3-cell window of the profile's b, wrt nu", "cells",
             b_windowed(3.0, "profile")),
            ("b(0.3 s), momentum, +-1.5-cell window, wrt nu", "cells",
             b_windowed(1.5, "momentum")),
            ("b(0.3 s), momentum, +-3-cell window, wrt nu", "cells", b_windowed(3.0, "momentum")),
            ("b(0.3 s), momentum, widths chosen by the model (1.5 cells of travel), wrt nu",
             "cells", b_windowed(1.5, "momentum", model=True)),
            ("misfit of b at 12 times wrt nu", "chi2", misfit(None)),
            ("the same, b of the profile, +-3-cell windows", "chi2", misfit("profile")),
            ("the same, momentum, +-3-cell windows", "chi2", misfit("momentum")),
            ("the same, momentum, widths chosen by the model", "chi2", misfit("model")),
            ("t_c wrt nu", "steps", lowest("t_c")),
            ("b_min wrt nu", "cells", lowest("b_min")),
            ("t_c of the reconstructed b, wrt nu", "steps", lowest("t_c", True)),
            ("b_min of the reconstructed b, wrt nu", "cells", lowest("b_min", True)),
            ("t_stop wrt mu2_deg (mu(I))", "steps", mu_i_t_stop)]


def near_stop(sizes=SIZES, reference_nz=1600, cells=1.5):
    """Largest distance [cells] of b from an nz = 1600 reference at 39 times in the last 2% of
    the default run (22 deg, nu = 5e-5): b of the plan's reconstruction (sample_b) and b of the
    momentum balance over +-``cells`` cells of travel. The reference is the momentum b of the
    nz = 1600 run; the windows' widths come from its speed (the derivative of its sample_b on
    400 times in the last 5%)."""
    scene = constant(5e-5)
    t_stop = float(jf.simulate(scene, nz=reference_nz, t_end=1.0).t_stop)
    times = np.linspace(0.98, 0.999, 39) * t_stop
    dense = np.linspace(0.95, 1.0, 400) * t_stop
    b_dense = jf.simulate(scene, nz=reference_nz, t_end=1.0, samples=tuple(dense),
                          **RECONSTRUCTION).sample_b
    speed = np.abs(np.interp(times, dense, np.gradient(np.asarray(b_dense), dense)))

    def both(nz):
        obs = WindowedInterface(tuple(times), "bw", half_width=tuple(cells * (H / nz) / speed))
        sol = jf.simulate(scene, plan=jf.plan(scene, nz=nz, t_end=1.0, samples=tuple(times),
                                              observe=(obs,), **RECONSTRUCTION))
        return np.asarray(sol.sample_b), np.asarray(sol.observed["bw"])

    _, reference = both(reference_nz)
    rows = []
    for nz in sizes:
        plain, momentum = both(nz)
        rows.append(dict(nz=nz, reconstruction=float(np.max(np.abs(plain - reference))) * nz / H,
                         momentum=float(np.max(np.abs(momentum - reference))) * nz / H))
        print(f"last 2%: nz={nz:4d} reconstruction {rows[-1]['reconstruction']:.3f} cells, "
              f"momentum {rows[-1]['momentum']:.3f} cells", file=sys.stderr, flush=True)
    for key in ("reconstruction", "momentum"):
        order = fitted_order(np.asarray(sizes, float), np.asarray([r[key] for r in rows]))
        for r in rows:
            r[key + "_order"] = order
    return dict(t_stop=t_stop, reference_nz=reference_nz, cells=cells, rows=rows)


def node_counts(sizes=(100, 200)):
    """rms error of d b(0.3 s)/d nu against the nodes per window of the profile's mean
    (WindowedInterface.points)."""
    rows = []
    for label, build in cases(nodes=True):
        for nz in sizes:
            f, p0, half, degree, _ = build(nz)
            rms, worst, _ = window_error(f, p0, half, degree)
            rows.append(dict(window=label, nz=nz, rms=rms, max=worst))
            print(f"nodes: {label} nz={nz} rms {rms:.3%}", file=sys.stderr, flush=True)
    return rows


def main():
    started = time.time()
    stop = near_stop()
    counts = node_counts()
    rows = []
    for name, unit, build in cases():
        errors = []
        sizes = SIZES + ((FINE,) if name in FINE_ROWS else ())
        for nz in sizes:
            t0 = time.time()
            f, p0, half, degree, scale = build(nz)
            rms, worst, wiggle = window_error(f, p0, half, degree)
            errors.append(rms)
            rows.append(dict(quantity=name, nz=nz, rms=rms, max=worst, wiggle=wiggle / scale,
                             wiggle_unit=unit, seconds=time.time() - t0))
            print(f"{name:28s} nz={nz:4d} rms {rms:8.3%} max {worst:8.3%} wiggle "
                  f"{wiggle / scale:.4f} {unit}  ({time.time() - t0:.0f} s)", file=sys.stderr,
                  flush=True)
        order = fitted_order(np.asarray(sizes, float), np.asarray(errors))
        for row in rows[-len(sizes):]:
            row["order"] = order
    meta = dict(command="python benchmarks/derivatives.py", jax=jax.__version__,
                machine=platform.processor() or platform.machine(),
                wall_time_s=time.time() - started, points=POINTS, sizes=SIZES)
    (ROOT / "docs" / "derivatives.json").write_text(json.dumps(dict(meta=meta, rows=rows,
                                                                    near_stop=stop,
                                                                    node_counts=counts),
                                                               indent=1) + "\n")
    lines = ["# Derivatives against the grid: do they converge?", "",
             f"Generated by `{meta['command']}` ({meta['wall_time_s']:.0f} s, JAX {jax.__version__}"
             f"); the method is in the script's docstring. Error: AD derivative against the "
             f"derivative of a least-squares polynomial over a window of {POINTS} points, "
             "relative to the mean |reference|. Wiggle: the value's largest distance from that "
             "polynomial.", "",
             "| quantity | nz | rms error | max error | value wiggle | fitted order (rms) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['quantity']} | {r['nz']} | {r['rms']:.3%} | {r['max']:.3%} | "
                     f"{r['wiggle']:.4f} {r['wiggle_unit']} | {r['order']:.2f} |")
    lines += ["", "Windows of the parameter: nu +-5% (t_stop, t_c, b_min, misfits), +-1.5 cells "
              "of interface travel (b at 0.3 s), delta +-0.1 deg, mu2 +-0.25 deg. Time windows of "
              "b (observables.WindowedInterface): a Hann weight over +-1.5 or +-3 "
              "cells of interface travel (half-width N dZ / 0.0098 m/s), of the reconstructed b "
              "at 97 nodes a window (method 'profile') or of b from the momentum balance "
              "dM/dt = -S (h - b) over every step (method 'momentum'); 'widths chosen by the "
              "model': each half-width from the run's own momentum b (WindowedInterface with "
              "travel = 1.5 dZ, a campaign's default; widest 0.15 s; for the misfit with "
              "bias = 1e-5 m, a tenth of sigma). The misfit: b at 12 "
              "times in [0.05, 0.6] s against b of an "
              "nz = 400 run at nu = 4e-5, sigma = 1e-4 m. t_c and b_min: the Solution's, from "
              "the momentum interface of every step (observables.lowest_of_balance), and, for "
              "comparison, observables.lowest_interface of the same runs' reconstructed b (every "
              f"step recorded). nz = {FINE}: the rows the issue bounds only.", "",
              "## The interface near the stop", "",
              f"Largest distance of b from the nz = {stop['reference_nz']} reference over 39 "
              f"times in [0.98, 0.999] t_stop (t_stop = {stop['t_stop']:.6f} s, 22 deg, "
              f"nu = 5e-5), in cells of each grid; momentum b over +-{stop['cells']} cells of "
              "travel (see `near_stop` in the script).", "",
              "| nz | reconstruction (sample_b) | momentum balance |", "| --- | --- | --- |"]
    for r in stop["rows"]:
        lines.append(f"| {r['nz']} | {r['reconstruction']:.3f} | {r['momentum']:.3f} |")
    first = stop["rows"][0]
    lines += ["", f"Fitted orders (cells against nz): reconstruction "
              f"{first['reconstruction_order']:.2f}, momentum {first['momentum_order']:.2f}.", ""]
    lines += ["## Nodes per window", "",
              "rms error of d b(0.3 s)/d nu (as in the table above) against the nodes a window "
              "of the reconstructed b takes (WindowedInterface.points; see `node_counts` in the "
              "script); the momentum mean sums over every step and takes none.", "",
              "| window | nz | rms error | max error |", "| --- | --- | --- | --- |"]
    for r in counts:
        lines.append(f"| {r['window']} | {r['nz']} | {r['rms']:.3%} | {r['max']:.3%} |")
    lines.append("")
    (ROOT / "docs" / "derivatives.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
