"""Can a mu(I) campaign take the time step of the parameters it evaluates (an adaptive plan)?

    python benchmarks/mui_adaptive.py          # writes docs/mui_adaptive.md and .json

The misfit of the mu(I) test campaign of tests/test_calibration.py (the synthetic mu(I) twin data,
nz = 20, delta and mu2 free), on the fixed grid planned at the box corner (``Misfit(...,
adaptive=False)``) and on an adaptive plan (what every campaign uses), at the test's start p0:

1. the gradient against central differences (relative step 1e-8, as in the test) and the Taylor
   remainder |f(p0 + h v) - f(p0) - h g.v| over the test's h = 1e-2 ... 1e-4 and below, with the
   order fitted as the test does (it asks for 2 within 0.25);
2. the misfit along p0 + s v, 200 points for s in [-1e-3, 1e-3]: its second differences (a smooth
   misfit has them all alike; a kink shows as one large one), and what is left after a quartic fit,
   split by residual (slope, kind) to say which observations make it;
3. b at every step of the 24 deg slope around the first block edge (step 128 = 2 blocks of 64):
   the rise per step, which jumped at the edge while C0 of eq. (32) was taken at the interface of
   the previous block (each observation's C0 is now at its own interface).

No timing: the numbers are properties of the discrete misfit, identical on every machine up to
round-off. Run time about 5 minutes (compilation of the forward-mode misfit, twice).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import platform
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.calibrate import load_campaign
from jaxflow.calibrate.model import Misfit
from jaxflow.simulate import simulate

jax.config.update("jax_enable_x64", True)  # the misfits are jitted and differentiated here

ROOT = pathlib.Path(__file__).resolve().parents[1]
CAMPAIGN = f"""[campaign]
dataset = "{ROOT / 'data' / 'synthetic' / 'mu_i'}"
rheology = "mu-i"
nz = 20
[parameters]
mu2_deg = {{ initial = 28.5, bounds = [28.1, 31.0] }}
delta_deg = {{ initial = 26.5, bounds = [25.5, 28.0] }}
[optimizer]
steps = 4
"""
HS = [1e-2, 3e-3, 1e-3, 3e-4, 1e-4]  # the test's steps (relative)
SMALL_HS = [3e-5, 1e-5, 3e-6, 1e-6]
SCAN = np.linspace(-1e-3, 1e-3, 200)
DIRECTION = (1.0, -0.7)  # v = p0 * DIRECTION, as in the test


def labels(m):
    out = []
    for g in m.groups:
        theta = f"{g['theta']:g}"
        out += [("b", theta, float(t)) for o in g["interface"] for t in o.t]
        out += [("U", theta, o.time) for o in g["velocity"] for _ in o.Z]
        out += [("t_stop", theta, None) for _ in g["stops"]]
    return out


def order(hs, rem):
    return float(np.polyfit(np.log(hs), np.log(rem), 1)[0])


def measure(campaign, adaptive):
    t0 = time.perf_counter()
    m = Misfit(campaign, adaptive=adaptive)
    p0 = jnp.asarray(m.initial())
    v = p0 * jnp.asarray(DIRECTION)
    f = jax.jit(m.value_physical)
    R = jax.jit(m.residuals_physical)
    r, J = (np.asarray(a) for a in m.jacobian_physical(p0))
    g = 2.0 * J.T @ r
    f0 = float(f(p0))
    grad = []
    for i, name in enumerate(m.names):
        e = 1e-8 * abs(float(p0[i]))
        fd = (float(f(p0.at[i].add(e))) - float(f(p0.at[i].add(-e)))) / (2 * e)
        grad.append({"parameter": name, "ad": float(g[i]), "fd": fd,
                     "relative_difference": abs(float(g[i]) - fd) / abs(fd)})
    gv = float(g @ v)
    rem = {h: float(f(p0 + h * v)) - f0 - h * gv for h in HS + SMALL_HS}
    rows = np.array([np.asarray(R(p0 + s * v)) for s in SCAN])
    values = (rows**2).sum(axis=1)
    d2 = np.abs(np.diff(values, 2))
    x = SCAN / SCAN.max()
    V = np.vander(x, 5)
    left = values - V @ np.linalg.lstsq(V, values, rcond=None)[0]
    wig = rows - V @ np.linalg.lstsq(V, rows, rcond=None)[0]
    share = np.abs(2.0 * rows[len(SCAN) // 2] * wig).max(axis=0)  # what each residual adds to f
    kinds = {}
    for (kind, theta, t), c in zip(labels(m), share, strict=True):
        k = kinds.setdefault(f"{kind} {theta} deg", {"n": 0, "sum": 0.0, "worst": 0.0, "at": None})
        k["n"] += 1
        k["sum"] += float(c)
        if c > k["worst"]:
            k["worst"], k["at"] = float(c), t
    return {
        "adaptive": m.adaptive, "names": list(m.names), "p0": np.asarray(p0).tolist(),
        "planned_steps": [g["plan"].n_steps for g in m.groups],
        "dt_s": {f"{g['theta']:g}": float(simulate(m.scene(g["theta"], p0), plan=g["plan"]).dt)
                 for g in m.groups},
        "misfit": f0, "gradient": grad,
        "taylor_remainder": {f"{h:g}": v for h, v in rem.items()},
        "taylor_order": order(HS, [abs(rem[h]) for h in HS]),
        "scan": {"second_difference_median": float(np.median(d2)),
                 "second_difference_max": float(d2.max()),
                 "kinks": int(np.sum(d2 > 10.0 * np.median(d2))),
                 "left_after_quartic_max": float(np.abs(left).max()),
                 "by_observation": kinds},
        "block_edge": block_edge(m, p0),
        "wall_time_s": time.perf_counter() - t0}


def block_edge(m, p0):
    """b at the steps 120..136 of the 24 deg slope and the rise per step: the edge is step 128."""
    g = m.groups[-1]
    scene = m.scene(g["theta"], p0)
    dt = float(simulate(scene, plan=g["plan"]).dt)
    K = g["plan"].block
    steps = np.arange(2 * K - 8, 2 * K + 9)
    plan = dataclasses.replace(g["plan"], sample_times=tuple(float(n * dt) for n in steps))
    b = np.asarray(simulate(scene, plan=plan).sample_b)
    rise = np.diff(b)
    edge = int(np.where(steps[1:] == 2 * K + 1)[0][0])  # the rise into the first step of block 2
    others = np.delete(rise, edge)
    return {"theta_deg": g["theta"], "block": K, "steps": steps.tolist(), "b_m": b.tolist(),
            "rise_at_edge_m": float(rise[edge]),
            "median_rise_elsewhere_m": float(np.median(others))}


def main():
    log = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "c.toml"
        path.write_text(CAMPAIGN)
        campaign = load_campaign(path)
        record = {"machine": {"platform": platform.platform(), "jax": jax.__version__}}
        for key, adaptive in (("fixed", False), ("adaptive", True)):
            log(f"mui_adaptive: {key} ...")
            record[key] = measure(campaign, adaptive)
    record["wall_time_s"] = time.perf_counter() - start
    docs = ROOT / "docs"
    (docs / "mui_adaptive.json").write_text(json.dumps(record, indent=1))
    (docs / "mui_adaptive.md").write_text(report(record))
    log("mui_adaptive: wrote docs/mui_adaptive.md and docs/mui_adaptive.json")


def report(r):
    f, a = r["fixed"], r["adaptive"]
    lines = [
        "# An adaptive time grid for mu(I) campaigns: measured",
        "",
        "Generated by `python benchmarks/mui_adaptive.py` (raw numbers: `mui_adaptive.json`; "
        f"{r['wall_time_s']:.0f} s on {r['machine']['platform']}, JAX {r['machine']['jax']}). "
        "The misfit of the mu(I) test campaign of `tests/test_calibration.py` (synthetic mu(I) "
        f"twin data, nz = 20, free {', '.join(f['names'])} from p0 = "
        f"{', '.join(f'{x:g}' for x in f['p0'])}), direction v = p0 * {DIRECTION}.",
        "",
        "| | fixed grid (box corner) | adaptive |",
        "| --- | --- | --- |",
        f"| dt per slope [s] | {', '.join(f'{k}: {v:.4g}' for k, v in f['dt_s'].items())} | "
        f"{', '.join(f'{k}: {v:.4g}' for k, v in a['dt_s'].items())} |",
        f"| misfit at p0 | {f['misfit']:.2f} | {a['misfit']:.2f} |",
    ]
    for gf, ga in zip(f["gradient"], a["gradient"], strict=True):
        lines.append(f"| gradient {gf['parameter']}: AD vs central difference (rel.) | "
                     f"{gf['relative_difference']:.1e} | {ga['relative_difference']:.1e} |")
    for h in f["taylor_remainder"]:
        lines.append(f"| Taylor remainder, h = {h} | {f['taylor_remainder'][h]:.4g} | "
                     f"{a['taylor_remainder'][h]:.4g} |")
    lines += [
        f"| fitted order over h = 1e-2 ... 1e-4 (the test wants 2 +- 0.25) | "
        f"{f['taylor_order']:.2f} | {a['taylor_order']:.2f} |",
        f"| scan, 200 points: median / largest second difference | "
        f"{f['scan']['second_difference_median']:.3g} / {f['scan']['second_difference_max']:.3g} | "
        f"{a['scan']['second_difference_median']:.3g} / {a['scan']['second_difference_max']:.3g} |",
        f"| scan: second differences > 10 x median (kinks) | {f['scan']['kinks']} | "
        f"{a['scan']['kinks']} |",
        f"| scan: largest departure from a quartic | {f['scan']['left_after_quartic_max']:.3g} | "
        f"{a['scan']['left_after_quartic_max']:.3g} |",
        "",
        "Departure from a quartic along the scan, by observation (sum over the observations of "
        "max |2 r w|, r the residual, w its departure; in misfit units):",
        "",
        "| observations | n | fixed: sum (worst, at t [s]) | adaptive: sum (worst, at t [s]) |",
        "| --- | --- | --- | --- |",
    ]
    for k, vf in f["scan"]["by_observation"].items():
        va = a["scan"]["by_observation"][k]
        at = lambda x: "" if x["at"] is None else f", {x['at']:g}"  # noqa: E731
        lines.append(f"| {k} | {vf['n']} | {vf['sum']:.3g} ({vf['worst']:.2g}{at(vf)}) | "
                     f"{va['sum']:.3g} ({va['worst']:.2g}{at(va)}) |")
    for key, x in (("fixed", f), ("adaptive", a)):
        e = x["block_edge"]
        lines += ["", f"b per step at {e['theta_deg']:g} deg around the block edge (step "
                  f"{2 * e['block']}), {key}: rise into the first step of the next block "
                  f"{1e6 * e['rise_at_edge_m']:.1f} um, median rise per step elsewhere "
                  f"{1e6 * e['median_rise_elsewhere_m']:.1f} um."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
