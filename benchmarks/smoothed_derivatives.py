"""The lowest interface's derivatives smoothed over the parameter (issue 16): do they converge?

t_c and b_min (the Solution's, from the momentum balance of every step) and b at 0.3 s (the
pointwise sample of the momentum b, interface "auto") of the paper's default scene (22 deg,
delta = 26 deg, h = 0.02 m, b0 = 0.005 m, linear profile) with nu = 5e-5 m^2/s, on fixed-grid
plans at nz = 50 .. 800, float64.
Their derivatives with respect to nu, by ``jax.grad`` (the discrete map's) and by
:func:`jaxflow.smoothing.smoothed` (the least-squares slope over +-WIDTH of nu, POINTS values),
are compared at EVAL points spread over nu +-4% with two references:

* the grid's own smooth trend: the derivative of a least-squares quartic through the values at
  61 points over nu +-5% on the same grid (as in ``benchmarks/derivatives.py``);
* the model's: the same trend on the finest grid (nz = REFERENCE_NZ), which also carries the
  grid's error in the derivative itself.

Errors are relative to the mean |reference| (rms and max over the EVAL points), with orders fitted
to the rms errors against nz.

    python benchmarks/smoothed_derivatives.py   # writes docs/smoothed_derivatives.{md,json}
"""

from __future__ import annotations

import json
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxflow as jf
from jaxflow.convergence import fitted_order
from jaxflow.smoothing import smoothed

jax.config.update("jax_enable_x64", True)  # this script differentiates in float64

ROOT = pathlib.Path(__file__).resolve().parent.parent
SIZES = (50, 100, 200, 400)
REFERENCE_NZ = 800
NU = 5e-5
HALF = 0.05  # the reference trend's window, relative
POINTS = 61  # values of the reference trend
EVAL = np.linspace(-0.04, 0.04, 9)  # where the derivatives are compared, relative offsets of nu
WIDTH, SMOOTH_POINTS = 0.05, 17  # the smoothed derivative's window (jaxflow.smoothing defaults)
QUANTITIES = ("t_c", "b_min", "b(0.3 s)")
UNITS = {"t_c": "steps", "b_min": "cells", "b(0.3 s)": "cells"}


def outputs(nz):
    """f(nu) -> (t_c, b_min, b(0.3 s)) on one plan valid over the whole window, and the plan."""
    plan = jf.plan(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(
        NU * (1 + HALF + WIDTH))), nz=nz, t_end=0.4, samples=(0.3,), interface="auto")

    def f(nu):
        sol = jf.simulate(jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(nu)),
                          plan=plan)
        return jnp.stack([sol.t_c, sol.b_min, sol.sample_b[0]])
    return f, plan


def trend(f):
    """Values at POINTS over nu +-HALF, and the derivative of their quartic at EVAL."""
    x = np.linspace(-1.0, 1.0, POINTS)
    v = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(NU * (1 + HALF * x))))
    slopes, wiggle = [], []
    for q in range(v.shape[1]):
        c = np.polyfit(x, v[:, q], 4)
        slopes.append(np.polyval(np.polyder(c), EVAL / HALF) / (HALF * NU))
        wiggle.append(np.max(np.abs(v[:, q] - np.polyval(c, x))))
    return np.stack(slopes, axis=1), np.asarray(wiggle)  # (EVAL, quantities)


def derivatives(f):
    """(AD, smoothed) derivatives d/d nu at EVAL, shape (EVAL, quantities) each."""
    nus = jnp.asarray(NU * (1 + EVAL))
    ad = jax.jit(jax.vmap(jax.jacfwd(f)))(nus)
    g = smoothed(f, WIDTH, SMOOTH_POINTS)
    sm = jax.jit(jax.vmap(jax.jacfwd(g)))(nus)
    return np.asarray(ad), np.asarray(sm)


def errors(d, ref):
    e = (d - ref) / np.mean(np.abs(ref), axis=0)
    return np.sqrt(np.mean(e**2, axis=0)), np.max(np.abs(e), axis=0)


def bed_onset(nz=200, lo=5.8e-5, hi=7.0e-5, n=25):
    """At 24 deg, where b_min reaches the bed: t_c, b_min and d t_c / d nu (jax.grad and smoothed)
    at n viscosities over [lo, hi] m^2/s on one plan."""
    def scene(nu):
        return jf.Scene.from_degrees(24.0, 26.0, rheology=jf.ConstantViscosity(nu))
    plan = jf.plan(scene(hi * (1 + WIDTH)), nz=nz, t_end=0.8)

    def f(nu):
        sol = jf.simulate(scene(nu), plan=plan)
        return jnp.stack([sol.t_c, sol.b_min])
    nus = jnp.linspace(lo, hi, n)
    values = np.asarray(jax.jit(jax.vmap(f))(nus))
    ad = np.asarray(jax.jit(jax.vmap(jax.jacfwd(f)))(nus))
    sm = np.asarray(jax.jit(jax.vmap(jax.jacfwd(smoothed(f, WIDTH, SMOOTH_POINTS))))(nus))
    return dict(nz=nz, nu=np.asarray(nus).tolist(), t_c=values[:, 0].tolist(),
                b_min=values[:, 1].tolist(), ad_t_c=ad[:, 0].tolist(),
                smoothed_t_c=sm[:, 0].tolist(),
                ad_b_min=ad[:, 1].tolist(), smoothed_b_min=sm[:, 1].tolist())


def main():
    started = time.time()
    onset = bed_onset()
    runs = {}
    for nz in (*SIZES, REFERENCE_NZ):
        t0 = time.time()
        f, plan = outputs(nz)
        ref, wiggle = trend(f)
        ad, sm = derivatives(f) if nz != REFERENCE_NZ else (None, None)
        scale = np.array([plan.dt, 0.02 / nz, 0.02 / nz])
        runs[nz] = dict(ref=ref, wiggle=wiggle / scale, ad=ad, sm=sm)
        print(f"nz = {nz}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    fine = runs[REFERENCE_NZ]["ref"]
    rows = []
    for q, name in enumerate(QUANTITIES):
        for method in ("AD (jax.grad)", f"smoothed, +-{WIDTH:.0%} of nu, {SMOOTH_POINTS} values"):
            for against in ("own grid's trend", f"nz = {REFERENCE_NZ} trend"):
                group = []
                for nz in SIZES:
                    r = runs[nz]
                    d = r["ad"] if method.startswith("AD") else r["sm"]
                    ref = r["ref"] if against.startswith("own") else fine
                    rms, worst = errors(d[:, q:q + 1], ref[:, q:q + 1])
                    group.append(dict(quantity=name, method=method, reference=against, nz=nz,
                                      rms=float(rms[0]), max=float(worst[0]),
                                      wiggle=float(r["wiggle"][q]), wiggle_unit=UNITS[name]))
                order = fitted_order(np.asarray(SIZES, float),
                                     np.asarray([g["rms"] for g in group]))
                for g in group:
                    g["order"] = float(order)
                rows += group
    meta = dict(command="python benchmarks/smoothed_derivatives.py", jax=jax.__version__,
                machine=platform.processor() or platform.machine(),
                wall_time_s=time.time() - started, sizes=SIZES, reference_nz=REFERENCE_NZ,
                width=WIDTH, smooth_points=SMOOTH_POINTS, eval=EVAL.tolist())
    docs = ROOT / "docs"
    (docs / "smoothed_derivatives.json").write_text(
        json.dumps(dict(meta=meta, rows=rows, bed_onset=onset), indent=1) + "\n")
    lines = ["# The lowest interface's derivatives, smoothed over the parameter", "",
             f"Generated by `{meta['command']}` ({meta['wall_time_s']:.0f} s, JAX "
             f"{jax.__version__}); the method is in the script's docstring. 22 deg, nu = 5e-5 "
             "m^2/s; derivatives with respect to nu at 9 points over nu +-4%, against the "
             f"derivative of a quartic through 61 values over nu +-5% (on the same grid, or on "
             f"nz = {REFERENCE_NZ}), relative to the mean |reference|. Smoothed: "
             f"`jaxflow.smoothing.smoothed(f, {WIDTH}, {SMOOTH_POINTS})`, the least-squares "
             f"slope over nu +-{WIDTH:.0%} ({SMOOTH_POINTS} runs per derivative). Wiggle: the "
             "values' largest distance from the quartic, on each grid.", "",
             "| quantity | derivative | against | nz | rms error | max error | value wiggle | "
             "fitted order (rms) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['quantity']} | {r['method']} | {r['reference']} | {r['nz']} | "
                     f"{r['rms']:.2%} | {r['max']:.2%} | {r['wiggle']:.4f} {r['wiggle_unit']} | "
                     f"{r['order']:.2f} |")
    lines += ["", "## Where b_min reaches the bed", "",
              f"24 deg, nz = {onset['nz']}, one plan; d/d nu by jax.grad and smoothed as above. "
              "b_min = 0 on the bed (the obstacle b >= 0: its derivative there is 0 by the model); "
              "t_c moves from the vertex of the momentum interface to the middle of the time on "
              "the bed (`observables.lowest_of_balance`).", "",
              "| nu [m^2/s] | t_c [s] | b_min [m] | d t_c/d nu, jax.grad | d t_c/d nu, smoothed | "
              "d b_min/d nu, jax.grad | d b_min/d nu, smoothed |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for k, nu in enumerate(onset["nu"]):
        lines.append(f"| {nu:.4e} | {onset['t_c'][k]:.5f} | {onset['b_min'][k]:.3e} | "
                     f"{onset['ad_t_c'][k]:.4g} | {onset['smoothed_t_c'][k]:.4g} | "
                     f"{onset['ad_b_min'][k]:.4g} | {onset['smoothed_b_min'][k]:.4g} |")
    steps = {k: np.abs(np.diff(onset[k])) for k in ("ad_t_c", "smoothed_t_c")}
    scale = np.mean(np.abs(onset["smoothed_t_c"]))
    lines += ["", f"Largest change of d t_c/d nu between neighbouring viscosities, relative to "
              f"the mean smoothed value: jax.grad {steps['ad_t_c'].max() / scale:.0%}, smoothed "
              f"{steps['smoothed_t_c'].max() / scale:.0%}."]
    (docs / "smoothed_derivatives.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
