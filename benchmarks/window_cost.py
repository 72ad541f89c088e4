"""What windows of b cost a calibration: the twin's Jacobian with and without them.

The campaign `calibration/twin_constant.toml` (198 observations, 3 slopes, nz = 100) is compared
with b at the data times (`interface_window = 0`), with b of the momentum balance averaged over
+-1.5 cells of interface travel (its own setting: the projection scheme forms the mean from M = int
U dZ after every step, `observables.WindowedInterface.of_steps`, each width chosen by the model's b
as it runs, the steps taken in strides of about 1/512 of the widest window; and, to measure what
that choice costs, every step with the widths of the data's speed and curvature), and with the mean
of the reconstructed b over the same windows (`method = "profile"`, at 25 and 97 nodes per window,
`WindowedInterface.points`). For each, one forward-mode Jacobian of the residuals (what
Gauss-Newton, `grid_check` and `design` use, and what the sampler's gradient costs about) and one
evaluation of the residuals, at the truth (5e-5 m^2/s, 26 deg), each the median of REPEATS runs
interleaved across the variants after compilation, and chi^2 at the truth.

    python benchmarks/window_cost.py      # writes docs/window_cost.md and docs/window_cost.json
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.calibrate import Misfit, load_campaign
from jaxflow.observables import WindowedInterface

jax.config.update("jax_enable_x64", True)

ROOT = pathlib.Path(__file__).resolve().parent.parent
CAMPAIGN = "calibration/twin_constant.toml"
REPEATS = 7
NODES = (25, 97)  # of the profile's mean
TRUTH = (5e-5, 26.0)


def variants():
    """(label, window cells, method or None, nodes or None) of each variant; method "data":
    the momentum mean with the widths of the data's speed and curvature (the campaign's rule
    for the profile's mean), the others as the campaign sets them (momentum: the widths chosen
    by the model's own b as it runs)."""
    return [("b at the data times", 0.0, None, None),
            ("+-1.5 cells, momentum, strides of steps, widths from the model", 1.5, "momentum",
             None),
            ("+-1.5 cells, momentum, every step, widths from the data", 1.5, "data", None)] + [
        (f"+-1.5 cells, profile, {n} nodes", 1.5, "profile", n) for n in NODES]


def misfit_of(campaign, cells, method, nodes):
    """The campaign's Misfit with ``interface_window = cells``, its windows of ``method`` (and
    ``nodes`` nodes; "profile" and "data" with the widths of the data's speed and curvature)."""
    misfit = Misfit(dataclasses.replace(campaign, interface_window=cells))
    if method in (None, "momentum"):
        return misfit
    for g in misfit.groups:
        plan = g["plan"]
        observe = tuple(dataclasses.replace(
            o, method="momentum" if method == "data" else method,
            points=nodes if method == "profile" else o.points, travel=0.0, bias=float("inf"),
            half_width=misfit._window_widths(g["interface"], o.times))
            if isinstance(o, WindowedInterface) else o for o in plan.observe)
        g["plan"] = dataclasses.replace(plan, observe=observe)
    return misfit


def main():
    started = time.time()
    campaign = load_campaign(ROOT / CAMPAIGN)
    p = jnp.asarray(TRUTH)
    runs = []
    for label, cells, method, nodes in variants():
        m = misfit_of(campaign, cells, method, nodes)
        jac, res = jax.jit(m.jacobian_physical), jax.jit(m.residuals_physical)
        jax.block_until_ready((jac(p), res(p)))  # compiled
        runs.append(dict(label=label, cells=cells, method=method, nodes=nodes, jac=jac, res=res,
                         chi2=float(jnp.sum(res(p) ** 2)), t_jac=[], t_res=[]))
    for _ in range(REPEATS):  # interleaved: every variant sees the same machine
        for r in runs:
            t0 = time.perf_counter()
            jax.block_until_ready(r["jac"](p))
            r["t_jac"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            jax.block_until_ready(r["res"](p))
            r["t_res"].append(time.perf_counter() - t0)
    base = float(np.median(runs[0]["t_jac"]))
    rows = [dict(variant=r["label"], interface_window=r["cells"], method=r["method"],
                 nodes=r["nodes"],
                 jacobian_s=float(np.median(r["t_jac"])),
                 residuals_s=float(np.median(r["t_res"])),
                 jacobian_vs_plain=float(np.median(r["t_jac"])) / base, chi2_truth=r["chi2"])
            for r in runs]
    reference = rows[1]["chi2_truth"]  # the momentum mean
    meta = dict(command="python benchmarks/window_cost.py", jax=jax.__version__,
                machine=platform.processor() or platform.machine(), cores=os.cpu_count(),
                load_at_end=os.getloadavg()[0], repeats=REPEATS,
                wall_time_s=time.time() - started)
    (ROOT / "docs" / "window_cost.json").write_text(
        json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    lines = ["# What windows of b cost a calibration", "",
             f"Generated by `{meta['command']}` ({meta['wall_time_s']:.0f} s, JAX {meta['jax']}, "
             f"{meta['machine']}, {meta['cores']} cores, load {meta['load_at_end']:.1f} at the "
             "end); the method is in the script's docstring. Campaign "
             f"`{CAMPAIGN}` at the truth; medians of {REPEATS} interleaved runs.", "",
             "| b compared | Jacobian [s] | × plain | residuals [s] | χ² at the truth | "
             "χ² − χ² (momentum) |", "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        change = "" if r["method"] is None else f"{r['chi2_truth'] - reference:+.4f}"
        lines.append(f"| {r['variant']} | {r['jacobian_s']:.4f} | {r['jacobian_vs_plain']:.1f} "
                     f"| {r['residuals_s']:.4f} | {r['chi2_truth']:.4f} | {change} |")
    lines += ["", "The derivatives each gives (d b(0.3 s)/d nu against a smooth reference) are "
              "in `docs/derivatives.md`; the profile's nodes in its section \"Nodes per "
              "window\".", ""]
    (ROOT / "docs" / "window_cost.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
