"""Derivatives with respect to the friction angle delta, and mu(I)'s: do they converge? (issue 16)

``benchmarks/derivatives.py`` covers nu (and t_stop wrt delta, mu(I) t_stop wrt mu2); this script
covers the rest the issue names, on fixed-grid plans at nz = 50 .. 400 in float64:

* constant viscosity (22 deg, nu = 5e-5 m^2/s, delta = 26 deg, h = 0.02 m, b0 = 0.005 m, linear
  profile), with respect to delta: t_stop; t_c and b_min (the Solution's, from the momentum
  balance of every step); b(0.3 s) pointwise (the default momentum b); b(0.3 s) over a window
  whose widths the model chooses (1.5 cells of travel, a campaign's default); and the misfit of
  b at 12 times in [0.05, 0.6] s against b of an nz = 400 run at nu = 4e-5 m^2/s (sigma =
  1e-4 m, the same model windows with bias 1e-5 m);
* mu(I) (mu2 = tan 28 deg, delta = 26 deg, 22 deg), with respect to delta: t_stop and the model-
  windowed b(0.3 s); with respect to mu2: the model-windowed b(0.3 s).

Each derivative, by ``jax.jacfwd`` (the discrete map's) and by :func:`jaxflow.smoothing.smoothed`
(the least-squares slope over +-HALF of the parameter, 17 values), is compared at EVAL points over
+-0.8 HALF with two references: the grid's own smooth trend (the derivative of a least-squares
quartic through the values at 61 points over +-HALF on the same grid, as in
``benchmarks/derivatives.py``) and the model's (the same trend at nz = REFERENCE_NZ). Errors are
relative to the mean |reference| (rms and max over the EVAL points); orders are fitted to the rms
errors against nz. HALF: 0.1 deg of delta, 0.25 deg of mu2 (the windows of derivatives.py);
0.25 deg of delta for t_c, b_min and the pointwise b (LOWEST_HALF_DEG).

    python benchmarks/delta_derivatives.py   # writes docs/delta_derivatives.{md,json}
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
from jaxflow.observables import WindowedInterface
from jaxflow.smoothing import smoothed

jax.config.update("jax_enable_x64", True)  # this script differentiates in float64

ROOT = pathlib.Path(__file__).resolve().parent.parent
SIZES = (50, 100, 200, 400)
REFERENCE_NZ = 800
H, SIGMA = 0.02, 1e-4
POINTS = 61  # values of the trend
EVAL = np.linspace(-0.8, 0.8, 9)  # where the derivatives are compared, in half-windows
SMOOTH_POINTS = 17
MISFIT_TIMES = tuple(np.linspace(0.05, 0.6, 12).tolist())
#: t_c, b_min and the pointwise b wiggle at each cell the interface crosses: their window of
#: delta is wider (about 5% of S = g cos(theta) (tan(delta) - tan(theta)) at 22 deg, as nu +-5% in
#: benchmarks/smoothed_derivatives.py)
LOWEST_HALF_DEG = 0.25


def constant_scene(delta, nu=5e-5):
    return jf.Scene(theta=math.radians(22.0), delta=delta, rheology=jf.ConstantViscosity(nu))


def mu_i_scene(delta, mu2_deg=28.0):
    return jf.Scene(theta=math.radians(22.0), delta=delta,
                    rheology=jf.MuI(mu2=jnp.tan(jnp.radians(mu2_deg))))


def windows(nz):
    """b(0.3 s), and b at the misfit's times, over windows the model chooses (1.5 cells)."""
    travel = 1.5 * H / nz
    return (WindowedInterface((0.3,), "bw", half_width=0.15, travel=travel),
            WindowedInterface(MISFIT_TIMES, "mw", half_width=0.15, travel=travel, bias=0.1 * SIGMA))


def cases():
    """name -> (quantities, units, p0, half, build(nz) -> (f(p) -> values, plan))."""
    d0 = math.radians(26.0)
    data = np.asarray(jf.simulate(constant_scene(d0, 4e-5), nz=400, t_end=0.7,
                                  samples=MISFIT_TIMES).sample_b)

    def constant_delta(lowest):
        def build(nz):
            plan = jf.plan(constant_scene(d0, 5e-5), nz=nz, t_end=0.4 if lowest else 1.2,
                           samples=(0.3,),
                           observe=() if lowest else windows(nz))

            def f(delta):
                sol = jf.simulate(constant_scene(delta), plan=plan)
                if lowest:
                    return jnp.stack([sol.t_c, sol.b_min, sol.sample_b[0]])
                misfit = jnp.sum(((sol.observed["mw"] - data) / SIGMA) ** 2)
                return jnp.stack([sol.t_stop, sol.observed["bw"][0], misfit])
            return f, plan
        return build

    def mu_i_plan(nz, scenes):  # the plan of the most viscous scene of the window
        bounds = [float(s.rheology.viscosity_bound(s)) for s in scenes]
        return jf.plan(scenes[int(np.argmax(bounds))], nz=nz, t_end=1.5, observe=windows(nz)[:1])

    def mu_i_delta(nz):
        half = math.radians(0.2)
        plan = mu_i_plan(nz, [mu_i_scene(d0 + s * half) for s in (-1, 1)])

        def f(delta):
            sol = jf.simulate(mu_i_scene(delta), plan=plan)
            return jnp.stack([sol.t_stop, sol.observed["bw"][0]])
        return f, plan

    def mu_i_mu2(nz):
        plan = mu_i_plan(nz, [mu_i_scene(d0, 28.0 + s * 0.5) for s in (-1, 1)])

        def f(mu2_deg):
            return jf.simulate(mu_i_scene(d0, mu2_deg), plan=plan).observed["bw"][:1]
        return f, plan

    return {
        "constant nu, wrt delta": (
            ("t_stop", "b(0.3 s), model windows", "misfit, model windows"),
            ("steps", "cells", "chi2"), d0, math.radians(0.1), constant_delta(False)),
        "constant nu, wrt delta (lowest interface, pointwise b)": (
            ("t_c", "b_min", "b(0.3 s) pointwise"), ("steps", "cells", "cells"), d0,
            math.radians(LOWEST_HALF_DEG), constant_delta(True)),
        "mu(I), wrt delta": (("t_stop", "b(0.3 s), model windows"), ("steps", "cells"), d0,
                             math.radians(0.1), mu_i_delta),
        "mu(I), wrt mu2_deg": (("b(0.3 s), model windows",), ("cells",), 28.0, 0.25, mu_i_mu2),
    }


def trend(f, p0, half):
    """Values at POINTS over p0 +-half; the derivative of their quartic at EVAL; the wiggle."""
    x = np.linspace(-1.0, 1.0, POINTS)
    v = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(p0 + half * x)))
    slopes, wiggle = [], []
    for q in range(v.shape[1]):
        c = np.polyfit(x, v[:, q], 4)
        slopes.append(np.polyval(np.polyder(c), EVAL) / half)
        wiggle.append(np.max(np.abs(v[:, q] - np.polyval(c, x))))
    return np.stack(slopes, axis=1), np.asarray(wiggle)


def derivatives(f, p0, half):
    """(AD, smoothed) derivatives at EVAL, each of shape (EVAL, quantities)."""
    ps = jnp.asarray(p0 + half * EVAL)
    ad = jax.jit(jax.vmap(jax.jacfwd(f)))(ps)
    g = smoothed(f, jnp.asarray(half), SMOOTH_POINTS)  # an absolute half-width
    return np.asarray(ad), np.asarray(jax.jit(jax.vmap(jax.jacfwd(g)))(ps))


def errors(d, ref):
    e = (d - ref) / np.mean(np.abs(ref), axis=0)
    return np.sqrt(np.mean(e**2, axis=0)), np.max(np.abs(e), axis=0)


def study(name, quantities, units, p0, half, build):
    runs = {}
    for nz in (*SIZES, REFERENCE_NZ):
        t0 = time.time()
        f, plan = build(nz)
        ref, wiggle = trend(f, p0, half)
        ad, sm = derivatives(f, p0, half) if nz != REFERENCE_NZ else (None, None)
        scale = np.array([{"steps": plan.dt, "cells": H / nz, "chi2": 1.0}[u] for u in units])
        runs[nz] = dict(ref=ref, wiggle=wiggle / scale, ad=ad, sm=sm)
        print(f"{name}: nz = {nz}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    rows = []
    for q, quantity in enumerate(quantities):
        for method in ("AD", "smoothed"):
            for against in ("own grid's trend", f"nz = {REFERENCE_NZ} trend"):
                group = []
                for nz in SIZES:
                    r = runs[nz]
                    ref = r["ref"] if against.startswith("own") else runs[REFERENCE_NZ]["ref"]
                    rms, worst = errors(r["ad" if method == "AD" else "sm"][:, q:q + 1],
                                        ref[:, q:q + 1])
                    group.append(dict(case=name, quantity=quantity, method=method,
                                      reference=against, nz=nz, rms=float(rms[0]),
                                      max=float(worst[0]), wiggle=float(r["wiggle"][q]),
                                      wiggle_unit=units[q]))
                order = fitted_order(np.asarray(SIZES, float),
                                     np.asarray([g["rms"] for g in group]))
                for g in group:
                    g["order"] = float(order)
                rows += group
                print(f"{name}, {quantity}, {method} vs {against}: "
                      + ", ".join(f"{g['rms']:.3%}" for g in group) + f" (order {order:.2f})",
                      file=sys.stderr, flush=True)
    return rows


def main():
    started = time.time()
    rows = []
    for name, (quantities, units, p0, half, build) in cases().items():
        rows += study(name, quantities, units, p0, half, build)
    meta = dict(command="python benchmarks/delta_derivatives.py", jax=jax.__version__,
                machine=platform.processor() or platform.machine(),
                wall_time_s=time.time() - started, sizes=SIZES, reference_nz=REFERENCE_NZ,
                points=POINTS, smooth_points=SMOOTH_POINTS)
    out = ROOT / "docs" / "delta_derivatives"
    out.with_suffix(".json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    lines = ["# Derivatives with respect to delta, and mu(I)'s: do they converge?", "",
             f"Generated by `{meta['command']}` ({meta['wall_time_s']:.0f} s, JAX "
             f"{jax.__version__}); the method is in the script's docstring. rms and max errors "
             f"at {EVAL.size} points over +-0.8 of the parameter's window (delta +-0.1 deg; "
             f"+-{LOWEST_HALF_DEG} deg for t_c, b_min and the pointwise b; mu2 +-0.25 deg), "
             "relative to the mean |reference|, at nz = "
             + " / ".join(str(n) for n in SIZES) + "; the wiggle is the value's largest "
             "distance from its quartic at nz = 200.", "",
             "| case | quantity | derivative | reference | rms error, nz = "
             + " / ".join(str(n) for n in SIZES) + " | max error | order | wiggle (nz = 200) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    groups = {}
    for r in rows:
        groups.setdefault((r["case"], r["quantity"], r["method"], r["reference"]), []).append(r)
    for (case, quantity, method, against), g in groups.items():
        at200 = next(r for r in g if r["nz"] == 200)
        lines.append(f"| {case} | {quantity} | {method} | {against} | "
                     + " / ".join(f"{r['rms']:.3%}" for r in g) + " | "
                     + " / ".join(f"{r['max']:.2%}" for r in g)
                     + f" | {g[0]['order']:.2f} | {at200['wiggle']:.4f} {at200['wiggle_unit']} |")
    lines += ["", "AD: `jax.jacfwd` of the discrete map. smoothed: `jaxflow.smoothing.smoothed` "
              f"over the same window, {SMOOTH_POINTS} values. Model windows: "
              "`WindowedInterface(travel = 1.5 dZ, half_width = 0.15 s)`, a campaign's default "
              "(the misfit's with bias = 1e-5 m, a tenth of sigma).", ""]
    out.with_suffix(".md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
