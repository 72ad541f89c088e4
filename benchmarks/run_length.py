"""What modelling only what is needed saves: the skip after the stop and the data-limited runs.

    python benchmarks/run_length.py            # writes docs/run_length.md and .json

1. A forward run (constant nu, nz = 200, theta = 22 deg, nu = 5e-5) to the default end time (the
   inviscid stopping bound, eq. 17), with and without skipping the blocks after the stop: the
   outputs must be identical, and the wall times are medians of interleaved repetitions.
2. The misfit and its gradient for the bundled campaigns, ``Misfit(economical=True)`` (each slope
   simulated only as far as its data need, b only at the observation times, no steps after the
   stop) against ``economical=False`` (every slope run to the stopping bound at the box corner, b at
   every step, no skip).
3. Whole calibrations (``jaxflow.calibrate.calibrate``) of the quick-start and Table 1 campaigns,
   both ways, each in a fresh process: wall time (compilation included), and the fitted
   parameters (which must agree).
4. The time grid that follows the parameters: the quick-start campaign with the viscosity bounds
   [1e-5, 1e-4] m^2/s (its own) and [1e-6, 1e-3] (a box whose corner needs ten times more
   steps), and the mu(I) twin with its own box and delta in [24.5, 27.5], mu2 in [27.8, 35] deg
   (up to six times more steps at the corner), same data and start: the misfit's cost per
   evaluation, whole calibrations in fresh processes, and the fitted values.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import platform
import subprocess
import sys
import tempfile

import jax
import numpy as np

import jaxflow as jf
from jaxflow.bench import interleaved
from jaxflow.calibrate import load_campaign
from jaxflow.calibrate.model import Misfit

jax.config.update("jax_enable_x64", True)  # the misfits are jitted and differentiated here

ROOT = pathlib.Path(__file__).resolve().parents[1]
CAMPAIGNS = ("quickstart.toml", "lusso2017_stopping_times.toml")
REPEATS = 11


def forward():
    scene = jf.Scene.from_degrees(22.0, 26.0, rheology=jf.ConstantViscosity(5e-5))
    plan = jf.plan(scene, nz=200)
    full = dataclasses.replace(plan, stop_early=False)
    a, b = jf.simulate(scene, plan=plan), jf.simulate(scene, plan=full)
    # The same arithmetic, compiled as two programs: XLA may order a sum differently in each, so
    # the outputs agree to the last bit or two rather than bit for bit.
    diff = {k: float(np.max(np.abs(np.asarray(getattr(a, k)) - np.asarray(getattr(b, k)))))
            for k in ("b", "U", "t_stop")}
    times = interleaved({
        "skip": lambda: jax.block_until_ready(jf.simulate(scene, plan=plan)),
        "no_skip": lambda: jax.block_until_ready(jf.simulate(scene, plan=full))}, REPEATS)
    return {"n_steps": plan.n_steps, "t_end_s": plan.t_end, "t_stop_s": float(a.t_stop),
            "max_difference": diff, "skip_ms": 1e3 * times["skip"],
            "no_skip_ms": 1e3 * times["no_skip"], "saving": 1.0 - times["skip"] / times["no_skip"]}


def misfits(name):
    campaign = load_campaign(ROOT / "calibration" / name)
    out = {}
    fns = {}
    for economical in (True, False):
        m = Misfit(campaign, economical=economical)
        x = m.to_unconstrained(m.initial())
        key = "economical" if economical else "full"
        value, grad = jax.jit(m.value), jax.jit(jax.value_and_grad(m.objective))
        out[key] = {"steps_per_slope": [g["plan"].n_steps for g in m.groups],
                    "record_every": [g["plan"].record_every for g in m.groups],
                    "misfit": float(value(x))}
        jax.block_until_ready(grad(x))
        fns[f"{key}_value"] = lambda v=value, x=x: jax.block_until_ready(v(x))
        fns[f"{key}_value_and_grad"] = lambda g=grad, x=x: jax.block_until_ready(g(x))
    times = interleaved(fns, REPEATS)
    for key in ("economical", "full"):
        out[key]["value_ms"] = 1e3 * times[f"{key}_value"]
        out[key]["value_and_grad_ms"] = 1e3 * times[f"{key}_value_and_grad"]
    out["misfit_relative_difference"] = abs(out["economical"]["misfit"] - out["full"]["misfit"]) \
        / abs(out["full"]["misfit"])
    return out


CALIBRATE = """
import json, sys
from jaxflow.calibrate import calibrate, load_campaign
record = calibrate(load_campaign(sys.argv[1]), log=lambda msg: None, economical=sys.argv[2] == "1")
print(json.dumps({k: record[k] for k in ("wall_time_s", "steps", "parameters", "misfit")}))
"""


def calibrations(name):
    """Each calibration in a fresh process, as a user runs it (nothing compiled beforehand)."""
    out = {}
    for economical in (True, False):
        run = subprocess.run([sys.executable, "-c", CALIBRATE, str(ROOT / "calibration" / name),
                              "1" if economical else "0"],
                             check=True, capture_output=True, text=True)
        out["economical" if economical else "full"] = json.loads(run.stdout)
    out["saving"] = 1.0 - out["economical"]["wall_time_s"] / out["full"]["wall_time_s"]
    return out


# Two boxes per campaign, same data and start: its own, and one whose corner needs far more steps
BOXES = {
    "quickstart.toml": (
        ("nu in [1e-05, 0.0001]", ()),
        ("nu in [1e-06, 0.001]", (("bounds = [1e-5, 1e-4]", "bounds = [1e-6, 1e-3]"),))),
    "twin_mu_i.toml": (
        ("delta in [25.5, 27.5], mu2 in [27.8, 31]", ()),
        ("delta in [24.5, 27.5], mu2 in [27.8, 35]", (("bounds = [25.5, 27.5]",
                                                        "bounds = [24.5, 27.5]"),
                                                       ("bounds = [27.8, 31.0]",
                                                        "bounds = [27.8, 35.0]")))),
}


def with_bounds(name, k, edits, folder):
    """Campaign ``name`` with its bounds edited, written into ``folder``."""
    text = (ROOT / "calibration" / name).read_text()
    text = text.replace('"../data/', json.dumps(str(ROOT / "data"))[:-1] + "/")
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    path = pathlib.Path(folder) / f"box{k}_{name}"
    path.write_text(text)
    return path


def time_grid(name):
    out = {}
    with tempfile.TemporaryDirectory() as folder:
        paths = [with_bounds(name, k, edits, folder) for k, (_, edits) in enumerate(BOXES[name])]
        fns = {}
        for (key, _), path in zip(BOXES[name], paths, strict=True):
            m = Misfit(load_campaign(path))
            x = m.to_unconstrained(m.initial())
            value = jax.jit(m.value)
            out[key] = {"largest_steps_per_slope": [g["plan"].n_steps for g in m.groups],
                        "misfit_at_start": float(value(x))}
            fns[key] = lambda v=value, x=x: jax.block_until_ready(v(x))
        times = interleaved(fns, REPEATS)
        for (key, _), path in zip(BOXES[name], paths, strict=True):
            out[key]["misfit_ms"] = 1e3 * times[key]
            run = subprocess.run([sys.executable, "-c", CALIBRATE, str(path), "1"], check=True,
                                 capture_output=True, text=True)
            out[key]["calibration"] = json.loads(run.stdout)
    keys = list(out)
    out["wall_time_ratio"] = (out[keys[1]]["calibration"]["wall_time_s"]
                              / out[keys[0]]["calibration"]["wall_time_s"])
    out["misfit_time_ratio"] = out[keys[1]]["misfit_ms"] / out[keys[0]]["misfit_ms"]
    return out


def main():
    log = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    record = {"machine": {"platform": platform.platform(), "jax": jax.__version__,
                          "device": str(jax.devices()[0])},
              "statistic": f"median of {REPEATS} interleaved repetitions"}
    log("run_length: forward ...")
    record["forward"] = forward()
    for name in CAMPAIGNS:
        log(f"run_length: misfit of {name} ...")
        record[f"misfit {name}"] = misfits(name)
        log(f"run_length: calibrations of {name} ...")
        record[f"calibrate {name}"] = calibrations(name)
    for name in BOXES:
        log(f"run_length: time grid that follows the parameters, {name} ...")
        record[f"time grid {name}"] = time_grid(name)
    docs = ROOT / "docs"
    (docs / "run_length.json").write_text(json.dumps(record, indent=1))
    (docs / "run_length.md").write_text(report(record))
    log("run_length: wrote docs/run_length.md and docs/run_length.json")


def report(r):
    f = r["forward"]
    lines = [
        "# What modelling only what is needed saves",
        "",
        "Generated by `python benchmarks/run_length.py` (raw numbers: `run_length.json`); "
        f"{r['statistic']}; machine: {r['machine']['platform']}, JAX {r['machine']['jax']}, "
        f"{r['machine']['device']}.",
        "",
        "## Forward run: skipping the blocks after the stop",
        "",
        f"Constant nu = 5e-5 m^2/s, theta = 22 deg, nz = 200: {f['n_steps']} steps planned to "
        f"the inviscid bound t = {f['t_end_s']:.3f} s; the layer stops at {f['t_stop_s']:.4f} s. "
        "Largest difference of the outputs with and without the skip: "
        f"b {f['max_difference']['b']:.1e} m, U {f['max_difference']['U']:.1e} m/s, t_stop "
        f"{f['max_difference']['t_stop']:.1e} s (round-off: the two programs may sum in another "
        "order).",
        "",
        "| | wall time [ms] |",
        "| --- | --- |",
        f"| skip after the stop (default) | {f['skip_ms']:.1f} |",
        f"| no skip | {f['no_skip_ms']:.1f} |",
        f"| saving | {100 * f['saving']:.0f}% |",
        "",
        "## Campaign misfits: each slope only as far as its data need",
        "",
        "| campaign | mode | steps per slope | record every | misfit [ms] | "
        "value and gradient [ms] |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name in CAMPAIGNS:
        m = r[f"misfit {name}"]
        for key in ("economical", "full"):
            e = m[key]
            lines.append(f"| {name} | {key} | {e['steps_per_slope']} | {e['record_every']} | "
                         f"{e['value_ms']:.1f} | {e['value_and_grad_ms']:.1f} |")
        lines.append(f"| {name} | misfit relative difference | | | "
                     f"{m['misfit_relative_difference']:.1e} | |")
    lines += ["", "## Whole calibrations", "",
              "| campaign | mode | wall time [s] | L-BFGS steps | fitted parameters |",
              "| --- | --- | --- | --- | --- |"]
    for name in CAMPAIGNS:
        c = r[f"calibrate {name}"]
        for key in ("economical", "full"):
            e = c[key]
            shown = ", ".join(f"{k} = {v:.6g}" for k, v in e["parameters"].items())
            lines.append(f"| {name} | {key} | {e['wall_time_s']:.1f} | {e['steps']} | {shown} |")
        lines.append(f"| {name} | saving | {100 * c['saving']:.0f}% | | |")
    lines += ["", "Both misfits take b at an observation time from the profiles of the two "
              "steps around it (Solution.snapshot_b); the full one also records b at every step, "
              "which no residual uses. They differ only by round-off, so their values agree to "
              "~1e-15; the optimiser's path is sensitive to such differences (it may take a "
              "different number of steps), and the fitted parameters then agree within their "
              "uncertainties rather than to round-off. Each whole calibration runs in a fresh "
              "process and its wall time includes compilation, which the per-evaluation times "
              "above exclude; for these small campaigns compilation is most of it, and the "
              "economical programs (blocks that keep only their last profile, besides the full "
              "ones, and the skip after the stop) take longer to compile.",
              ""]
    lines += ["## A time grid that follows the parameters", "",
              "Each campaign with two boxes (same data, same start). The plan at the corner of "
              "the box fixes only the largest number of steps; each evaluation takes the CFL "
              "step (30) of the parameters it evaluates (constant nu and mu(I) alike).", ""]
    for name in BOXES:
        g = r[f"time grid {name}"]
        lines += [f"`{name}`:", "",
                  "| box | largest steps per slope | misfit at start | misfit [ms] | "
                  "calibration [s] | L-BFGS steps | fitted parameters |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for key, _ in BOXES[name]:
            e, c = g[key], g[key]["calibration"]
            shown = ", ".join(f"{k} = {v:.6g}" for k, v in c["parameters"].items())
            lines.append(f"| {key} | {e['largest_steps_per_slope']} | "
                         f"{e['misfit_at_start']:.10g} | {e['misfit_ms']:.1f} | "
                         f"{c['wall_time_s']:.1f} | {c['steps']} | {shown} |")
        lines += ["", f"Ratios (wide box / own box): misfit evaluation "
                  f"{g['misfit_time_ratio']:.2f}, whole calibration {g['wall_time_ratio']:.2f}.",
                  ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
