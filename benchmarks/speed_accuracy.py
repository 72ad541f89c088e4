"""The speed/accuracy trade of the jaxflow solvers (issue 6): error against wall time.

    python benchmarks/speed_accuracy.py            (about ten minutes on two cores)
    python benchmarks/speed_accuracy.py --quick    (a tiny subset, under a minute, smoke test)

The full run writes docs/speed_accuracy.md, docs/speed_accuracy/pareto.png and
docs/speed_accuracy/results.json; every number in the report comes from that run. ``--quick``
writes the same three files into a temporary directory (or ``--out DIR``), never into docs/.

What is measured. Scene A is the paper's default (theta = 22 deg, delta = 26 deg, h = 2 cm,
b0 = 5 mm, linear profile, constant nu = 5e-5 m^2/s); scene B is the same at theta = 24 deg.
For every configuration (scheme and stepping, nz, courant, dtype, record_every):

* errors against a converged reference: (a) the rms of b(t) - b_ref(t) over [0, 0.9 t_stop_ref]
  (both interpolated linearly on 4001 points, so a coarse output cadence counts as error), and
  (b) the relative error of t_stop;
* wall time: the median of several calls of ``jaxflow.simulate(scene, plan=plan)`` after the first
  (compiling) call, each ended by ``jax.block_until_ready``; the repetitions of all
  configurations are interleaved (one round over every configuration in a shuffled order, then
  the next round), so that a change of machine load spreads over all of them;
* compile time: the JAX compile events (jaxpr trace, lowering to MLIR, backend compile) recorded
  during the first call, through ``jax.monitoring``.

Configurations that give the same Plan (the implicit step is floored at MIN_STEPS = 400 steps, so
large courant numbers can coincide) are run and listed once.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

import jaxflow as jf
from jaxflow import timegrid
from jaxflow.timegrid import MIN_STEPS

jax.config.update("jax_enable_x64", True)  # this script jits and differentiates in float64

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
NU = 5e-5  # m^2/s
SCENES = {"A": 22.0, "B": 24.0}  # theta [deg]; delta = 26 deg for both
WINDOW = 0.9  # rms of b over [0, WINDOW * t_stop_ref]
N_SAMPLES = 4001
REFERENCE_COURANT = 0.9  # explicit reference runs (the default courant)
REPETITION_S = 0.03  # a timed repetition of a short run is the mean of back-to-back calls
MAX_CALLS = 30
TIE = 1.25  # wall times within this factor are not told apart on a shared machine
PRESET_TARGETS = (("fast", 3e-4), ("default", 1e-5), ("fine", 1e-6))  # rms b error [m]
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
DIRTY = ", with uncommitted changes to jaxflow/ in the working tree"
KIND_LABEL = {"explicit": "projection explicit", "implicit": "projection implicit",
              "moving-interface": "moving interface"}


def scene_of(theta):
    return jf.Scene.from_degrees(theta, 26.0, rheology=jf.ConstantViscosity(NU))


@dataclasses.dataclass(frozen=True)
class Config:
    """One point of the study. kind: "explicit" or "implicit" (projection scheme) or
    "moving-interface"; courant: as passed to jaxflow.plan (eq. 30 for projection, eq. 25 for the
    moving-interface scheme)."""

    kind: str
    nz: int
    courant: float
    dtype: str = "float64"
    record_every: int = 1

    def plan(self, scene):
        if self.kind == "moving-interface":
            return jf.plan(scene, scheme="moving-interface", nz=self.nz, courant=self.courant,
                           dtype=self.dtype)
        return jf.plan(scene, scheme="projection", stepping=self.kind, nz=self.nz,
                       courant=self.courant, dtype=self.dtype, record_every=self.record_every)

    def name(self):
        bits = [KIND_LABEL[self.kind]]
        if self.dtype != "float64":
            bits.append(self.dtype)
        if self.record_every != 1:
            bits.append(f"record_every {self.record_every}")
        return ", ".join(bits)


def grid(scene_key, quick):
    """The configurations of a scene. Why these: the nz x courant grids of both steppings at
    float64 and record_every = 1 map the front; float32 and the output cadence are varied around
    the points that matter (the default courant 0.9 of explicit steps; courant 10 and 100 of
    implicit ones) rather than over the full grid, to keep the run within ten minutes."""
    if quick:
        return ([Config("explicit", n, 0.9) for n in (25, 50)]
                + [Config("implicit", n, 10) for n in (25, 50)]
                + [Config("moving-interface", 25, 0.9), Config("explicit", 50, 0.9, "float32"),
                   Config("explicit", 50, 0.9, record_every=10)])
    nzs = (25, 50, 100, 200, 400, 800)
    if scene_key == "B":  # a check of the front at another slope: fewer points
        return ([Config("explicit", n, 0.9) for n in nzs]
                + [Config("implicit", n, c) for n in nzs for c in (10, 100)]
                + [Config("moving-interface", n, 0.9) for n in (100, 400)])
    return ([Config("explicit", n, c) for n in nzs for c in (0.25, 0.5, 0.9)]
            + [Config("implicit", n, c) for n in nzs for c in (1, 3, 10, 30, 100, 300)]
            + [Config("moving-interface", n, 0.9) for n in nzs]
            + [Config("explicit", n, 0.9, "float32") for n in nzs]
            + [Config("implicit", n, c, "float32") for n in nzs for c in (10, 100)]
            + [Config("moving-interface", n, 0.9, "float32") for n in (50, 200, 800)]
            + [Config("explicit", n, 0.9, record_every=10) for n in nzs]
            + [Config("explicit", n, 0.9, record_every=100) for n in (50, 200, 800)]
            + [Config("implicit", n, 10, record_every=r) for n in (50, 200, 800)
               for r in (10, 100)])


class CompileClock:
    """Sums the durations of JAX's compile events while ``on``."""

    def __init__(self):
        self.on, self.total = False, 0.0
        jax.monitoring.register_event_duration_secs_listener(self._event)

    def _event(self, event, duration, **_):
        if self.on and event in COMPILE_EVENTS:
            self.total += duration

    def first_call(self, scene, plan):
        self.on, self.total = True, 0.0
        t0 = time.perf_counter()
        sol = jax.block_until_ready(jf.simulate(scene, plan=plan))
        wall = time.perf_counter() - t0
        self.on = False
        return sol, wall, self.total


CLOCK = None


@dataclasses.dataclass
class Run:
    """A plan, run once with compilation and then timed."""

    plan: object
    configs: list
    first_s: float = math.nan
    compile_s: float = math.nan
    times: list = dataclasses.field(default_factory=list)
    t: object = None
    b: object = None
    t_stop: float = math.nan
    steps: int = 0
    error: str = ""
    calls: int = 1  # runs per timed repetition
    reps: int = 0

    @property
    def wall_ms(self):
        return 1e3 * float(np.median(self.times)) if self.times else math.nan


def first_run(scene, plan, configs):
    run = Run(plan=plan, configs=list(configs))
    try:
        sol, run.first_s, run.compile_s = CLOCK.first_call(scene, plan)
    except Exception as exc:  # a configuration the solver refuses is reported, not fatal
        run.error = f"{type(exc).__name__}: {exc}".splitlines()[0][:120]
        return run
    run.t, run.b = np.asarray(sol.t, float), np.asarray(sol.b, float)
    run.t_stop = float(sol.t_stop)
    run.steps = len(run.t) - 1 if plan.scheme == "moving-interface" else plan.n_steps
    return run


def timed(scene, plan, calls=1):
    """Wall time of one run [s]: the mean over ``calls`` back-to-back runs."""
    t0 = time.perf_counter()
    for _ in range(calls):
        jax.block_until_ready(jf.simulate(scene, plan=plan))
    return (time.perf_counter() - t0) / calls


def measure(scene, configs, quick, log):
    """First (compiling) call of every distinct plan, then interleaved timed rounds."""
    runs = {}
    for c in configs:
        p = c.plan(scene)
        if p in runs:
            runs[p].configs.append(c)
            continue
        runs[p] = first_run(scene, p, [c])
        r = runs[p]
        log(f"  first call {c.name()}, nz {c.nz}, courant {c.courant}: "
            + (r.error or f"{r.first_s:.2f} s (compile {r.compile_s:.2f} s)"))
    ok = [r for r in runs.values() if not r.error]
    for r in ok:  # size the repetitions; first_s - compile_s over-estimates the run
        est = r.first_s - r.compile_s
        if est < 0.5:
            est = timed(scene, r.plan)
        r.calls = max(1, min(MAX_CALLS, math.ceil(REPETITION_S / max(est, 1e-5))))
        r.reps = 3 if quick or est > 1.0 else 5 if est > 0.1 else 7
    rng = np.random.default_rng(0)
    for k in range(max((r.reps for r in ok), default=0)):
        todo = [r for r in ok if r.reps > k]
        t0 = time.perf_counter()
        for i in rng.permutation(len(todo)):
            todo[i].times.append(timed(scene, todo[i].plan, todo[i].calls))
        log(f"  timing round {k + 1}: {len(todo)} configurations, "
            f"{time.perf_counter() - t0:.1f} s")
    return runs


def richardson_check(B):
    """rms difference of the Richardson extrapolations of b from levels (0, 1) and (1, 2), for
    orders 1 and 2; beside the raw change of the last doubling."""
    out = {"raw_last_change": rms(B[2] - B[1])}
    for p in (1, 2):
        f = 1.0 / (2.0**p - 1.0)
        out[f"order_{p}"] = rms((B[2] + f * (B[2] - B[1])) - (B[1] + f * (B[1] - B[0])))
    return out


def sampled(run, tt):
    return np.interp(tt, run.t, run.b)


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def reference(scene, runs, quick, fine, log):
    """The converged reference of a scene; see the report's section on it.

    t_stop: Richardson extrapolation, order 2, of explicit runs at courant 0.9 and nz = N/2, N
    (dt ~ dZ^2 at fixed courant, so the error is O(dZ^2)); the order is checked on N/4, N/2, N.
    b(t): the finest run. With ``fine``, an implicit run at 2N cells whose step equals that of
    the explicit run at N/2 (b's error is dominated by the grid, the step error is checked
    separately), else the explicit run at N.
    """
    levels = (100, 200, 400) if quick else (400, 800, 1600)

    def get(config):
        p = config.plan(scene)
        if p not in runs:
            runs[p] = first_run(scene, p, [config])
            r = runs[p]
            log(f"  reference run {config.name()}, nz {config.nz}, courant "
                f"{config.courant:.4g}: {r.error or f'{r.first_s:.1f} s'}")
        return runs[p]

    lv = [get(Config("explicit", n, REFERENCE_COURANT)) for n in levels]
    t1, t2, t3 = (r.t_stop for r in lv)
    t_ref = t3 + (t3 - t2) / 3.0
    t_ref_coarser = t2 + (t2 - t1) / 3.0
    tt = np.linspace(0.0, WINDOW * t_ref, N_SAMPLES)
    out = {
        "levels_nz": list(levels), "courant": REFERENCE_COURANT,
        "t_stop_levels": [t1, t2, t3], "t_stop_ref": t_ref,
        "t_stop_richardson_coarser": t_ref_coarser,
        "t_stop_order_ratio": (t2 - t1) / (t3 - t2),
        "t_stop_rel_uncertainty": abs(t_ref - t_ref_coarser) / t_ref,
        "t_stop_rel_change_last_doubling": abs(t3 - t2) / t_ref,
        "b_change": {f"{levels[0]}->{levels[1]}": rms(sampled(lv[1], tt) - sampled(lv[0], tt)),
                     f"{levels[1]}->{levels[2]}": rms(sampled(lv[2], tt) - sampled(lv[1], tt))},
        "window_s": WINDOW * t_ref,
        "b_richardson_check": richardson_check([sampled(r, tt) for r in lv]),
        "wall_s": {f"explicit nz {n}": r.first_s for n, r in zip(levels, lv, strict=True)},
    }
    if fine:
        dz2 = (float(scene.h) / (2 * levels[-1])) ** 2
        courant = 2.0 * NU * lv[1].plan.dt / dz2
        top = get(Config("implicit", 2 * levels[-1], courant))
        out["b_ref_run"] = {"kind": "implicit", "nz": 2 * levels[-1], "courant": courant,
                            "dt": top.plan.dt, "n_steps": top.plan.n_steps}
        out["b_change"][f"{levels[2]}->{2 * levels[2]} (implicit)"] = rms(
            sampled(top, tt) - sampled(lv[2], tt))
        out["wall_s"][f"implicit nz {2 * levels[-1]}"] = top.first_s
        b_ref = sampled(top, tt)
        out["b_uncertainty"] = rms(b_ref - sampled(lv[2], tt))
        # the step error at the reference step: implicit and explicit steps, same dt and grid
        twin = get(Config("implicit", levels[1], REFERENCE_COURANT))
        out["b_time_check"] = {"nz": levels[1], "dt": lv[1].plan.dt,
                               "rms_implicit_minus_explicit": rms(sampled(twin, tt)
                                                                  - sampled(lv[1], tt))}
    else:
        out["b_ref_run"] = {"kind": "explicit", "nz": levels[-1], "courant": REFERENCE_COURANT,
                            "dt": lv[2].plan.dt, "n_steps": lv[2].plan.n_steps}
        b_ref = sampled(lv[2], tt)
        out["b_uncertainty"] = rms(sampled(lv[2], tt) - sampled(lv[1], tt))
    out["b_ref_mean"] = float(np.mean(b_ref))
    return out, tt, b_ref


def rows_of(runs, tt, b_ref, t_ref):
    rows = []
    for r in runs.values():
        c = r.configs[0]
        asked = sorted({cc.courant for cc in r.configs})
        row = {"config": c.name(), "kind": c.kind, "nz": c.nz, "dtype": c.dtype,
               "record_every": c.record_every, "courant_asked": asked,
               "courant": float(r.plan.courant), "n_steps": r.steps, "dt": r.plan.dt,
               "wall_ms": r.wall_ms, "times_s": r.times, "calls_per_repetition": r.calls,
               "compile_s": r.compile_s,
               "first_call_s": r.first_s, "error": r.error}
        if not r.error:
            row["rms_b_error"] = rms(sampled(r, tt) - b_ref)
            row["t_stop"] = r.t_stop if math.isfinite(r.t_stop) else None
            row["t_stop_rel_error"] = ((r.t_stop - t_ref) / t_ref if math.isfinite(r.t_stop)
                                       else None)
        rows.append(row)
    rows.sort(key=lambda w: (list(KIND_LABEL).index(w["kind"]), w["dtype"] != "float64",
                             w["record_every"], w["nz"], w["courant_asked"][0]))
    return rows


def valid(rows, key):
    return [w for w in rows if not w["error"] and w.get(key) is not None
            and math.isfinite(w["wall_ms"])]


def pareto(rows, key):
    """Indices (into rows) of the Pareto front of (wall_ms, |key|): no other point is both
    faster and more accurate."""
    pts = sorted(valid(rows, key), key=lambda w: (w["wall_ms"], abs(w[key])))
    front, best = [], math.inf
    for w in pts:
        if abs(w[key]) < best:
            front.append(w)
            best = abs(w[key])
    return front


def cheapest(rows, key, target, keep=lambda w: True):
    ok = [w for w in valid(rows, key) if abs(w[key]) <= target and keep(w)]
    return min(ok, key=lambda w: w["wall_ms"]) if ok else None


def same_but(rows, w, **changes):
    for v in rows:
        if v["error"]:
            continue
        if all(v[k] == changes.get(k, w[k]) for k in ("kind", "nz", "dtype", "record_every")) \
                and set(v["courant_asked"]) & set(w["courant_asked"]):
            return v
    return None


# ---------------------------------------------------------------- formatting


def fmt_courant(w):
    """The courant asked; "asked -> achieved" where the plan cut it back by more than 10% (the
    MIN_STEPS floor; the rounding of n_steps to whole blocks changes it by less)."""
    asked = w["courant_asked"]
    text = ", ".join(f"{a:g}" for a in asked)
    if len(asked) == 1 and abs(w["courant"] / asked[0] - 1.0) < 0.1:
        return text
    return f"{text} → {w['courant']:.3g}"


def fmt_err(x, floor=None):
    if x is None:
        return "—"
    mark = "†" if floor is not None and abs(x) < 2.0 * floor else ""
    return f"{x:.2e}{mark}"


def preset_courant(w):
    """The courant to ask for: the default 0.9 when it gives this plan, else the first asked."""
    return 0.9 if 0.9 in w["courant_asked"] else w["courant_asked"][0]


def settings_of(w):
    base = (f"stepping=\"{w['kind']}\", nz={w['nz']}, courant={preset_courant(w):g}"
            if w["kind"] != "moving-interface"
            else f"scheme=\"moving-interface\", nz={w['nz']}, courant={preset_courant(w):g}")
    return f"{base}, dtype=\"{w['dtype']}\", record_every={w['record_every']}"


def short(w):
    s = (f"{KIND_LABEL[w['kind']]} nz {w['nz']}, courant {fmt_courant(w)}"
         f"{', float32' if w['dtype'] == 'float32' else ''}"
         f"{', record_every ' + str(w['record_every']) if w['record_every'] != 1 else ''}")
    return s


def table(rows, ref):
    front_b = {id(w) for w in pareto(rows, "rms_b_error")}
    front_t = {id(w) for w in pareto(rows, "t_stop_rel_error")}
    lines = ["| config | nz | courant | dtype | record_every | n_steps | wall ms | compile s | "
             "rms b error [m] | t_stop rel error | front |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for w in rows:
        if w["error"]:
            lines.append(f"| {w['config']} | {w['nz']} | {fmt_courant(w)} | {w['dtype']} | "
                         f"{w['record_every']} | — | — | — | failed: {w['error']} | — | |")
            continue
        front = " ".join(m for m, f in (("b", front_b), ("t", front_t)) if id(w) in f)
        lines.append(
            f"| {w['config']} | {w['nz']} | {fmt_courant(w)} | {w['dtype']} | "
            f"{w['record_every']} | {w['n_steps']} | {w['wall_ms']:.3g} | {w['compile_s']:.2f} | "
            f"{fmt_err(w['rms_b_error'], ref['b_uncertainty'])} | "
            f"{fmt_err(w['t_stop_rel_error'], ref['t_stop_rel_uncertainty'])} | "
            f"{'**' + front + '**' if front else ''} |")
    return lines


def plot(rows, ref, path, title, presets=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    style = {"explicit": ("C0", "o"), "implicit": ("C1", "s"), "moving-interface": ("C2", "^")}
    size = {1: 42, 10: 22, 100: 10}
    fig, axes = plt.subplots(1, 2, figsize=(13, 6), layout="constrained")
    for ax, key, floor, label in (
            (axes[0], "rms_b_error", ref["b_uncertainty"],
             f"rms b error over [0, {WINDOW} t_stop] [m]"),
            (axes[1], "t_stop_rel_error", ref["t_stop_rel_uncertainty"],
             "|t_stop relative error|")):
        pts = valid(rows, key)
        series = {}
        for w in pts:
            for c in w["courant_asked"]:
                series.setdefault((w["kind"], c, w["dtype"], w["record_every"]), []).append(w)
        for (kind, _, dtype, every), ws in series.items():
            ws = sorted(ws, key=lambda w: w["nz"])
            colour, marker = style[kind]
            x = [w["wall_ms"] for w in ws]
            y = [max(abs(w[key]), 1e-12) for w in ws]
            ax.plot(x, y, "-", color=colour, alpha=0.25, lw=0.8)
            ax.scatter(x, y, s=size.get(every, 10), marker=marker, zorder=3,
                       facecolors=colour if dtype == "float64" else "none", edgecolors=colour)
        front = pareto(rows, key)
        ax.step([w["wall_ms"] for w in front], [max(abs(w[key]), 1e-12) for w in front],
                where="post", color="k", lw=1.0, zorder=2)
        ax.scatter([w["wall_ms"] for w in front], [max(abs(w[key]), 1e-12) for w in front],
                   s=110, facecolors="none", edgecolors="k", lw=0.8, zorder=4)
        ax.axhline(floor, color="0.5", ls="--", lw=0.8)
        ax.text(min(w["wall_ms"] for w in pts), floor,
                " reference uncertainty", va="bottom", fontsize=7, color="0.4")
        for name, p in (presets or {}).items():
            w = p["row"]
            if w is not None:
                ax.scatter([w["wall_ms"]], [max(abs(w[key]), 1e-12)], s=160, marker="*",
                           color="C3", zorder=5)
                ax.annotate(name, (w["wall_ms"], max(abs(w[key]), 1e-12)), fontsize=8,
                            color="C3", xytext=(6, 6), textcoords="offset points")
        if key == "rms_b_error":
            for name, target in PRESET_TARGETS:
                ax.axhline(target, color="C3", ls=":", lw=0.8)
                ax.text(max(w["wall_ms"] for w in pts), target, f"{name} target ",
                        ha="right", va="bottom", fontsize=7, color="C3")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per run [ms] (median, after compilation)")
        ax.set_ylabel(label)
        ax.grid(True, which="major", alpha=0.3)
    handles = [Line2D([], [], ls="", marker=style[k][1], color=style[k][0], label=KIND_LABEL[k])
               for k in style]
    handles += [Line2D([], [], ls="", marker="o", mfc="none", mec="0.3", label="float32 (hollow)"),
                Line2D([], [], ls="", marker="o", color="0.3", ms=4,
                       label="smaller: record_every 10, 100"),
                Line2D([], [], color="k", marker="o", mfc="none", label="Pareto front"),
                Line2D([], [], ls="", marker="*", color="C3", ms=10, label="proposed preset")]
    fig.legend(handles=handles, fontsize=8, loc="outside lower center", ncol=7)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------- study


def machine():
    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                                  check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return "unknown"
    import jaxlib
    return {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor() or "unknown", "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jaxlib": jaxlib.__version__, "jax_backend": jax.default_backend(),
            "jax_devices": [str(d) for d in jax.devices()], "jaxflow": jf.__version__,
            "git_head": git("rev-parse", "--short", "HEAD"),
            "git_dirty_solver": git("status", "--porcelain", "jaxflow") != "",
            "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")}


def study_scene(key, configs, quick, fine, log):
    scene = scene_of(SCENES[key])
    log(f"scene {key}: theta = {SCENES[key]:g} deg, {len(configs)} configurations")
    runs = measure(scene, configs, quick, log)
    grid_plans = set(runs)
    ref, tt, b_ref = reference(scene, runs, quick, fine, log)
    runs = {p: r for p, r in runs.items() if p in grid_plans}
    rows = rows_of(runs, tt, b_ref, ref["t_stop_ref"])
    return scene, ref, rows, tt, b_ref


def compare_steppings(rows, key, targets):
    out = []
    for target in targets:
        e = cheapest(rows, key, target, lambda w: w["kind"] == "explicit"
                     and w["dtype"] == "float64")
        i = cheapest(rows, key, target, lambda w: w["kind"] == "implicit"
                     and w["dtype"] == "float64")
        out.append({"target": target, "explicit": e, "implicit": i})
    return out


def preset_candidate(w):
    """Presets are for calibration: the differentiable (projection) scheme, in float64 (see the
    report for why float32 is left out)."""
    return w["kind"] != "moving-interface" and w["dtype"] == "float64"


def presets_from(rows):
    """For each rms b target: among the preset candidates of scene A that meet it, those within
    TIE of the cheapest (inside the timing noise), and of these the one with the smallest
    t_stop error."""
    out = {}
    for name, target in PRESET_TARGETS:
        w = cheapest(rows, "rms_b_error", target, preset_candidate)
        if w is not None:
            ties = [v for v in valid(rows, "rms_b_error") if preset_candidate(v)
                    and v["rms_b_error"] <= target and v["wall_ms"] <= TIE * w["wall_ms"]
                    and v.get("t_stop_rel_error") is not None]
            w = min(ties, key=lambda v: abs(v["t_stop_rel_error"]))
        out[name] = {"target_rms_b": target, "row": w}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny subset, under a minute")
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help="directory for the report (default: docs/, or a temporary directory "
                         "with --quick)")
    args = ap.parse_args(argv)
    if args.out is not None:
        out_md = args.out / "speed_accuracy.md"
        out_dir = args.out / "speed_accuracy"
    elif args.quick:
        base = pathlib.Path(tempfile.mkdtemp(prefix="speed_accuracy_quick_"))
        out_md, out_dir = base / "speed_accuracy.md", base / "speed_accuracy"
    else:
        out_md, out_dir = DOCS / "speed_accuracy.md", DOCS / "speed_accuracy"
    out_dir.mkdir(parents=True, exist_ok=True)

    global CLOCK
    CLOCK = CompileClock()
    start = time.perf_counter()
    load_start = os.getloadavg()

    def log(msg):
        print(f"[{time.perf_counter() - start:6.1f} s] {msg}", flush=True)

    info = machine()
    log(f"{info['platform']}, {info['cpu_count']} CPUs, jax {info['jax']}, load {load_start}")
    quick = args.quick
    _, ref_a, rows_a, _, _ = study_scene("A", grid("A", quick), quick, not quick, log)
    presets = presets_from(rows_a)
    if quick:
        ref_b, rows_b = None, []
    else:
        extra = []
        for p in presets.values():
            w = p["row"]
            if w is not None:
                extra.append(Config(w["kind"], w["nz"], preset_courant(w), w["dtype"],
                                    w["record_every"]))
        configs_b = grid("B", quick)
        configs_b += [c for c in extra if c not in configs_b]
        _, ref_b, rows_b, _, _ = study_scene("B", configs_b, quick, False, log)
    elapsed = time.perf_counter() - start
    load_end = os.getloadavg()
    info.update({"load_average_start": load_start, "load_average_end": load_end,
                 "total_run_s": elapsed, "quick": quick})

    plot(rows_a, ref_a, out_dir / "pareto.png",
         f"θ = {SCENES['A']:g}°, δ = 26°, ν = {NU:g} m²/s, linear profile: error against wall "
         f"time ({info['cpu_count']} CPUs, shared machine)", presets)
    b_targets = (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6)
    t_targets = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)
    results = {
        "machine": info,
        "scenes": {k: {"theta_deg": v, "delta_deg": 26.0, "nu": NU, "profile": "linear",
                       "h": 0.02, "b0": 0.005} for k, v in SCENES.items()},
        "error_definitions": {"rms_b_error": f"rms of b - b_ref over [0, {WINDOW} t_stop_ref], "
                                             f"{N_SAMPLES} points, linear interpolation [m]",
                              "t_stop_rel_error": "(t_stop - t_stop_ref) / t_stop_ref"},
        "reference": {"A": ref_a, "B": ref_b},
        "rows": {"A": rows_a, "B": rows_b},
        "pareto_front": {"A": {k: [short(w) for w in pareto(rows_a, k)]
                               for k in ("rms_b_error", "t_stop_rel_error")}},
        "presets": {k: {"target_rms_b": v["target_rms_b"],
                        "settings": settings_of(v["row"]) if v["row"] else None}
                    for k, v in presets.items()},
    }
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=float))
    out_md.write_text("\n".join(report(info, ref_a, rows_a, ref_b, rows_b, presets,
                                       compare_steppings(rows_a, "rms_b_error", b_targets),
                                       compare_steppings(rows_a, "t_stop_rel_error", t_targets),
                                       quick)) + "\n")
    log(f"wrote {out_md}, {out_dir / 'pareto.png'}, {out_dir / 'results.json'} "
        f"({elapsed:.0f} s)")
    return 0


# ---------------------------------------------------------------- report


def report(info, ref_a, rows_a, ref_b, rows_b, presets, cmp_b, cmp_t, quick):
    L = [
        "# Speed and accuracy: error against wall time",
        "",
        "Generated by `python benchmarks/speed_accuracy.py` "
        f"({'QUICK SUBSET, not the study' if quick else 'full run'}); do not edit by hand. "
        "Every number below comes from that run; the raw numbers, with every repetition's time, "
        "are in `docs/speed_accuracy/results.json`.",
        "",
        "## Machine and run",
        "",
        f"* platform: {info['platform']}, {info['cpu_count']} CPUs, JAX backend "
        f"{info['jax_backend']}",
        f"* Python {info['python']}, jax {info['jax']}, jaxlib {info['jaxlib']}, "
        f"jaxflow {info['jaxflow']} (repository at {info['git_head']}"
        f"{DIRTY if info['git_dirty_solver'] else ''})",
        f"* run {info['date_utc']} UTC, {info['total_run_s']:.0f} s in all",
        f"* **the machine is shared**: load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.1f}' for x in info['load_average_start'])} at the start and "
        f"{', '.join(f'{x:.1f}' for x in info['load_average_end'])} at the end, on "
        f"{info['cpu_count']} CPUs. Absolute times may therefore be inflated and noisy; ratios "
        "between configurations are more trustworthy, because the repetitions are interleaved.",
        "",
        "Regenerate: `python benchmarks/speed_accuracy.py` (this report; five to ten minutes "
        f"depending on the load, {info['total_run_s']:.0f} s this time), "
        "`python benchmarks/speed_accuracy.py --quick` (a smoke test of under a minute, written "
        "to a temporary directory).",
        "",
        "## Method",
        "",
        f"* Scene A: θ = {SCENES['A']:g}°, δ = 26°, h = 2 cm, b0 = 5 mm, linear initial profile, "
        f"constant ν = {NU:g} m²/s (`Scene.from_degrees({SCENES['A']:g}, 26, "
        f"rheology=ConstantViscosity({NU:g}))`). Scene B: the same at θ = {SCENES['B']:g}° "
        "(a steeper slope of the calibration campaigns, with a longer run and an interface that "
        "comes closer to the bed), used to check that the front and the presets carry over.",
        f"* Errors, against the reference below: rms b error = rms of b(t) − b_ref(t) over "
        f"[0, {WINDOW} t_stop_ref], both interpolated linearly on {N_SAMPLES} points (so a coarse "
        "output cadence, record_every > 1, counts as error, as it does for a user who "
        "interpolates b); t_stop rel error = (t_stop − t_stop_ref)/t_stop_ref, signed.",
        "* Wall time: median over repetitions (7 for runs under 0.1 s, 5 under 1 s, else 3) of "
        "`jax.block_until_ready(jaxflow.simulate(scene, plan=plan))` after the first call; a "
        f"repetition of a short run is the mean of back-to-back calls lasting about "
        f"{1e3 * REPETITION_S:.0f} ms in all (at most {MAX_CALLS}), so that timer and "
        "scheduler noise does not dominate sub-millisecond runs. The time includes the "
        "Python-side checks of `simulate` (scene and plan validation), a fixed cost that "
        "matters only for the smallest runs. The repetitions are interleaved: each round runs "
        "every configuration once, in a shuffled order. Compile s: the durations of JAX's "
        "compile events (jaxpr trace, lowering, backend compile) during the first call, from "
        "`jax.monitoring`.",
        f"* n_steps: the planned steps of the projection scheme (the blocks after the stop are "
        f"skipped, so the work is about t_stop/t_end of it); the steps taken by the "
        f"moving-interface scheme. The implicit plan never has fewer than MIN_STEPS = "
        f"{MIN_STEPS} steps, so large courant numbers are cut back (the courant column shows "
        "the achieved value and what was asked); configurations that give the same plan are run "
        "once.",
        "* The moving-interface scheme is not differentiable (a reference, not a calibration "
        "model); it runs with its default first step dt_max = 1e-4 s, and courant is its CFL "
        "number of eq. (25).",
        "",
    ]
    L += preset_section(presets, rows_a, rows_b, ref_b, ref_a)
    L += findings(rows_a, ref_a, cmp_b, cmp_t)
    L += reference_section("A", ref_a)
    L += [
        f"## Results, scene A (θ = {SCENES['A']:g}°)",
        "",
        "Front: **b** marks the Pareto front of (wall ms, rms b error), **t** that of "
        "(wall ms, |t_stop rel error|): no other configuration is both faster and more accurate. "
        "† marks an error below twice the reference's own uncertainty (not resolved).",
        "",
    ]
    L += table(rows_a, ref_a)
    L += ["", "![error against wall time](speed_accuracy/pareto.png)", "",
          "Pareto front of the rms b error, cheapest first:", ""]
    for w in pareto(rows_a, "rms_b_error"):
        L.append(f"* {short(w)}: {w['wall_ms']:.3g} ms, rms b error {w['rms_b_error']:.2e} m, "
                 f"t_stop rel error {fmt_err(w['t_stop_rel_error'])}")
    L += ["", "Pareto front of |t_stop rel error|, cheapest first:", ""]
    for w in pareto(rows_a, "t_stop_rel_error"):
        L.append(f"* {short(w)}: {w['wall_ms']:.3g} ms, t_stop rel error "
                 f"{w['t_stop_rel_error']:+.2e}, rms b error {w['rms_b_error']:.2e} m")
    L += [""]
    L += stepping_section(cmp_b, cmp_t, rows_a)
    L += float32_section(rows_a)
    L += cadence_section(rows_a)
    L += compile_section(rows_a)
    if ref_b is not None:
        L += reference_section("B", ref_b)
        L += [f"## Results, scene B (θ = {SCENES['B']:g}°)", ""]
        L += table(rows_b, ref_b)
        L += [""]
    return L


def reference_section(key, ref):
    lv = ref["levels_nz"]
    L = [f"## Reference, scene {key}", "",
         f"* t_stop_ref = {ref['t_stop_ref']:.9f} s: Richardson extrapolation (order 2) of "
         f"explicit runs at courant {ref['courant']} with nz = {lv[1]} and {lv[2]}; at fixed "
         "courant dt ∝ dZ², so the error is O(dZ²). Check of the order: the change of t_stop "
         f"from nz = {lv[0]} to {lv[1]} is {ref['t_stop_order_ratio']:.2f} times that from "
         f"{lv[1]} to {lv[2]} (4 for order 2). The same extrapolation from nz = {lv[0]}, {lv[1]} "
         f"gives {ref['t_stop_richardson_coarser']:.9f} s: the reference is uncertain by "
         f"about {ref['t_stop_rel_uncertainty']:.1e} relative (the last doubling alone changed "
         f"t_stop by {ref['t_stop_rel_change_last_doubling']:.1e}).",
    ]
    br = ref["b_ref_run"]
    changes = ", ".join(f"{k}: {v:.2e} m" for k, v in ref["b_change"].items())
    steps = list(ref["b_change"].values())
    rc = ref["b_richardson_check"]
    worse = min(rc["order_1"], rc["order_2"]) > rc["raw_last_change"]
    last_order = math.log2(steps[-2] / steps[-1])
    orders = ", ".join(f"{math.log2(a / b):.2f}" for a, b in zip(steps, steps[1:], strict=False))
    L.append(f"* b_ref(t): the {br['kind']} run at nz = {br['nz']}, courant {br['courant']:.4g} "
             f"(dt = {br['dt']:.3g} s, {br['n_steps']} steps). rms change of b on each doubling "
             f"of nz: {changes} (observed order {orders}). b is not extrapolated: "
             f"Richardson extrapolations from nz = {lv[0]}, {lv[1]} and from {lv[1]}, {lv[2]} "
             f"differ by {rc['order_1']:.1e} m (order 1) and {rc['order_2']:.1e} m (order 2), "
             f"{'more than' if worse else 'against'} the {rc['raw_last_change']:.1e} m "
             f"between the explicit runs at {lv[1]} and {lv[2]}"
             + (", so extrapolation does not make b more certain. " if worse else ". ")
             + ("With an order near 1, the error left in the finest run is about its last "
                "change, which is taken as the reference's uncertainty: " if last_order < 1.5
                else "The last change is taken as the reference's uncertainty (an over-estimate "
                "for an order above 1): ")
             + f"{ref['b_uncertainty']:.1e} m.")
    if "b_time_check" in ref:
        c = ref["b_time_check"]
        L.append(f"* The step error of b at the reference step is small: implicit and explicit "
                 f"steps on the same grid (nz = {c['nz']}) with the same dt = {c['dt']:.3g} s "
                 f"differ by {c['rms_implicit_minus_explicit']:.1e} m rms.")
    walls = ", ".join(f"{k}: {v:.1f} s" for k, v in ref["wall_s"].items())
    L += [f"* Reference runs (first call, with compilation): {walls}.", ""]
    return L


def stepping_section(cmp_b, cmp_t, rows):
    L = ["## Implicit against explicit stepping", "",
         "For each accuracy target, the cheapest measured float64 configuration of each "
         "stepping that meets it (any courant, nz and record_every), and the ratio of their "
         "wall times (above 1: implicit is faster).", "",
         "| target | cheapest explicit | ms | cheapest implicit | ms | explicit/implicit |",
         "| --- | --- | --- | --- | --- | --- |"]
    for label, cmp, unit in (("rms b ≤", cmp_b, " m"), ("abs t_stop rel ≤", cmp_t, "")):
        for c in cmp:
            e, i = c["explicit"], c["implicit"]
            ratio = f"{e['wall_ms'] / i['wall_ms']:.2g}" if e and i else "—"
            L.append(f"| {label} {c['target']:.0e}{unit} | {short(e) if e else 'none measured'} | "
                     f"{e['wall_ms']:.3g} | " if e else
                     f"| {label} {c['target']:.0e}{unit} | none measured | — | ")
            L[-1] += (f"{short(i)} | {i['wall_ms']:.3g} | {ratio} |" if i
                      else f"none measured | — | {ratio} |")
    # cost per step, same nz
    L += ["", "Cost per planned step (µs), float64, record_every 1, at courant 0.9 (explicit) "
          "and the smallest courant measured (implicit), by nz:", "",
          "| nz | explicit µs/step | implicit µs/step | implicit/explicit |",
          "| --- | --- | --- | --- |"]
    for nz, pe, pi in step_costs(rows):
        L.append(f"| {nz} | {pe:.3g} | {pi:.3g} | {pi / pe:.2g} |")
    L.append("")
    return L


def float32_section(rows):
    L = ["## float32 against float64", "",
         "Each float32 configuration beside the same one in float64.", "",
         "| configuration | nz | rms b error f32 / f64 [m] | t_stop rel error f32 / f64 | "
         "wall ms f32 / f64 | time ratio f32/f64 |", "| --- | --- | --- | --- | --- | --- |"]
    for w in valid(rows, "rms_b_error"):
        if w["dtype"] != "float32":
            continue
        v = same_but(rows, w, dtype="float64")
        if v is None:
            continue
        L.append(f"| {KIND_LABEL[w['kind']]}, courant {w['courant_asked'][0]:g} | {w['nz']} | "
                 f"{w['rms_b_error']:.2e} / {v['rms_b_error']:.2e} | "
                 f"{fmt_err(w['t_stop_rel_error'])} / {fmt_err(v['t_stop_rel_error'])} | "
                 f"{w['wall_ms']:.3g} / {v['wall_ms']:.3g} | {w['wall_ms'] / v['wall_ms']:.2f} |")
    L.append("")
    return L


def cadence_section(rows):
    L = ["## Output cadence (record_every)", "",
         "| configuration | nz | record_every | rms b error [m] (vs record_every 1) | "
         "wall ms (vs record_every 1) | time ratio |", "| --- | --- | --- | --- | --- | --- |"]
    for w in valid(rows, "rms_b_error"):
        if w["record_every"] == 1:
            continue
        v = same_but(rows, w, record_every=1)
        if v is None:
            continue
        L.append(f"| {KIND_LABEL[w['kind']]}, courant {w['courant_asked'][0]:g} | {w['nz']} | "
                 f"{w['record_every']} | {w['rms_b_error']:.2e} ({v['rms_b_error']:.2e}) | "
                 f"{w['wall_ms']:.3g} ({v['wall_ms']:.3g}) | {w['wall_ms'] / v['wall_ms']:.2f} |")
    L.append("")
    return L


def compile_section(rows):
    L = ["## Compile time", "", "| scheme / stepping | dtype | compile s, median | min | max |",
         "| --- | --- | --- | --- | --- |"]
    for kind in KIND_LABEL:
        for dtype in ("float64", "float32"):
            cs = [w["compile_s"] for w in valid(rows, "rms_b_error")
                  if w["kind"] == kind and w["dtype"] == dtype]
            if cs:
                L.append(f"| {KIND_LABEL[kind]} | {dtype} | {np.median(cs):.2f} | {min(cs):.2f} | "
                         f"{max(cs):.2f} |")
    L += ["", "Every distinct plan is a separate compilation (the plan is a static argument), "
          "so a calibration pays it once per plan and slope; a single forward run at small nz "
          "is dominated by it.", ""]
    return L


def span(values):
    lo, hi = min(values), max(values)
    return f"{lo:.1e}" if math.isclose(lo, hi, rel_tol=0.05) else f"{lo:.1e}–{hi:.1e}"


def step_costs(rows):
    """(nz, explicit us/step, implicit us/step): float64, record_every 1, explicit at its largest
    courant, implicit at its smallest (the most steps, so per-step overheads matter least)."""
    out = []
    ok = [w for w in valid(rows, "rms_b_error") if w["dtype"] == "float64"
          and w["record_every"] == 1]
    for nz in sorted({w["nz"] for w in ok}):
        e = [w for w in ok if w["kind"] == "explicit" and w["nz"] == nz]
        i = [w for w in ok if w["kind"] == "implicit" and w["nz"] == nz]
        if e and i:
            e = max(e, key=lambda w: w["courant"])
            i = min(i, key=lambda w: w["courant"])
            out.append((nz, 1e3 * e["wall_ms"] / e["n_steps"], 1e3 * i["wall_ms"] / i["n_steps"]))
    return out


def ratio_range(pairs):
    """(min, max) of a list of ratios, as text."""
    lo, hi = min(pairs), max(pairs)
    return f"{lo:.3g}" if math.isclose(lo, hi, rel_tol=0.005) else f"{lo:.3g}–{hi:.3g}"


def findings(rows, ref, cmp_b, cmp_t):
    """The measured statements of the summary, each computed from the rows."""
    ok = valid(rows, "rms_b_error")
    f64 = [w for w in ok if w["dtype"] == "float64"]
    L = ["## Findings (scene A, from the tables below)", ""]
    # where the error comes from
    e = [w for w in f64 if w["kind"] == "explicit" and w["record_every"] == 1]
    b_spread, t_spread = [], []
    for nz in sorted({w["nz"] for w in e}):
        lo = [w for w in e if w["nz"] == nz and 0.25 in w["courant_asked"]]
        hi = [w for w in e if w["nz"] == nz and 0.9 in w["courant_asked"]]
        if lo and hi and lo[0] is not hi[0]:
            b_spread.append(hi[0]["rms_b_error"] / lo[0]["rms_b_error"])
            t_spread.append(abs(hi[0]["t_stop_rel_error"] / lo[0]["t_stop_rel_error"]))
    c9 = sorted((w for w in e if 0.9 in w["courant_asked"]), key=lambda w: w["nz"])
    nzs = [w["nz"] for w in c9]
    ratios = [a["rms_b_error"] / b["rms_b_error"]
              for a, b in zip(c9, c9[1:], strict=False) if b["nz"] == 2 * a["nz"]]
    halving = ", ".join(f"{x:.2g}" for x in ratios)
    orders = ", ".join(f"{math.log2(x):.1f}" for x in ratios)
    if b_spread:
        L.append(f"* **b is limited by the grid, t_stop by the step.** For explicit steps, going "
                 f"from courant 0.25 to 0.9 at fixed nz multiplies the rms b error by "
                 f"{ratio_range(b_spread)} but the t_stop error by {ratio_range(t_spread)}; "
                 f"the step error of b at the reference step is "
                 f"{ref.get('b_time_check', {}).get('rms_implicit_minus_explicit', math.nan):.1e}"
                 f" m. Doubling nz divides the rms b error by {halving} (explicit, courant "
                 f"0.9, nz = {', '.join(str(n) for n in nzs[:-1])} → 2nz): observed orders "
                 f"{orders} in dZ, falling as nz grows (the finest pair is measured against a "
                 f"reference uncertain by {ref['b_uncertainty']:.1e} m; t_stop converges at "
                 "order 2 along the same runs, the reference section).")
    # implicit against explicit
    def verdicts(cmp, unit):
        faster, slower, even = [], [], []
        for c in cmp:
            if c["explicit"] and c["implicit"]:
                r = c["explicit"]["wall_ms"] / c["implicit"]["wall_ms"]
                text = f"{c['target']:.0e}{unit} ({r:.2g}×)"
                (faster if r > 1.25 else slower if r < 0.8 else even).append(text)
            elif c["explicit"]:
                slower.append(f"{c['target']:.0e}{unit} (no implicit run measured reaches it)")
            elif c["implicit"]:
                faster.append(f"{c['target']:.0e}{unit} (no explicit run measured reaches it)")
        return faster, slower, even
    fb, sb, eb = verdicts(cmp_b, " m")
    ft, st, et = verdicts(cmp_t, "")
    imp = [w for w in f64 if w["kind"] == "implicit" and w["record_every"] == 1]
    floor = [w for w in imp if w["courant"] < 0.9 * min(w["courant_asked"]) and w["nz"] >= 100]
    per_step = step_costs(rows)
    step_nz = [n for n, _, _ in per_step]
    step_cost = ", ".join(f"{pi / pe:.2g}" for _, pe, pi in per_step)
    L.append("* **Implicit against explicit stepping** (wall time of the cheapest float64 "
             "configuration meeting the target, explicit/implicit; above 1 implicit is "
             "faster). rms b targets: implicit faster at "
             + (", ".join(fb) or "no target") + "; explicit faster at "
             + (", ".join(sb) or "no target") + "; within ±25% (inside this machine's timing "
             "noise) at " + (", ".join(eb) or "no target") + ". t_stop targets: implicit "
             "faster at " + (", ".join(ft) or "no target") + "; explicit faster at "
             + (", ".join(st) or "no target") + "; within ±25% at "
             + (", ".join(et) or "no target") + ".")
    on_front = [w for w in pareto(rows, "rms_b_error") if w["kind"] == "implicit"]
    n_t_front = sum(w["kind"] == "implicit" for w in pareto(rows, "t_stop_rel_error"))
    if on_front:
        L.append("  Implicit runs on the rms b Pareto front (all dtypes): "
                 + "; ".join(f"nz {w['nz']}, courant {fmt_courant(w)}"
                             f"{' float32' if w['dtype'] == 'float32' else ''}: "
                             f"{w['wall_ms']:.3g} ms, {w['rms_b_error']:.2e} m, t_stop "
                             f"{w['t_stop_rel_error']:+.1e}" for w in on_front)
                 + f". On the t_stop front: {n_t_front} implicit run(s).")
    if floor:
        L.append(f"  Why: an implicit step costs {step_cost} times an explicit one at the same nz "
                 f"(nz = {', '.join(str(n) for n in step_nz)}, the per-step table), and its "
                 "time error "
                 f"is first order in dt, which b hardly sees but t_stop does. Large implicit "
                 f"steps also hit the MIN_STEPS = {MIN_STEPS} floor: at nz ≥ 100 such runs give "
                 f"rms b errors of {span([w['rms_b_error'] for w in floor])} m and t_stop "
                 f"errors of {span([abs(w['t_stop_rel_error']) for w in floor])} whatever nz "
                 f"(nz = {', '.join(str(w['nz']) for w in floor)}), a floor set by the step, "
                 "not the grid.")
    # float32
    for kind in ("explicit", "implicit", "moving-interface"):
        pairs = [(w, same_but(rows, w, dtype="float64")) for w in ok
                 if w["dtype"] == "float32" and w["kind"] == kind]
        pairs = [(w, v) for w, v in pairs if v is not None]
        if not pairs:
            continue
        c0 = min(w["courant_asked"][0] for w, _ in pairs)
        pairs = sorted(((w, v) for w, v in pairs if w["courant_asked"][0] == c0),
                       key=lambda p: p[0]["nz"])
        nz = ", ".join(str(w["nz"]) for w, _ in pairs)
        tr = ", ".join(f"{w['wall_ms'] / v['wall_ms']:.2g}" for w, v in pairs)
        br = ", ".join(f"{w['rms_b_error'] / v['rms_b_error']:.2g}" for w, v in pairs)
        dt = [abs(w["t_stop"] - v["t_stop"]) / ref["t_stop_ref"] for w, v in pairs]
        k = int(np.argmax(dt))
        L.append(f"* **float32, {KIND_LABEL[kind]}** (courant {c0:g}, nz = {nz}): wall time "
                 f"×{tr} of float64; rms b error ×{br}. Rounding moves t_stop by up to "
                 f"{dt[k]:.1e} relative (nz = {pairs[k][0]['nz']}, where float64's own error "
                 f"is {abs(pairs[k][1]['t_stop_rel_error']):.1e}).")
    # cadence
    for kind in ("explicit", "implicit"):
        for every in (10, 100):
            pairs = [(w, same_but(rows, w, record_every=1)) for w in f64
                     if w["kind"] == kind and w["record_every"] == every]
            pairs = [(w, v) for w, v in pairs if v is not None]
            if not pairs:
                continue
            tr = [w["wall_ms"] / v["wall_ms"] for w, v in pairs]
            br = [w["rms_b_error"] / v["rms_b_error"] for w, v in pairs]
            L.append(f"* **record_every {every}, {KIND_LABEL[kind]}** "
                     f"(nz {', '.join(str(w['nz']) for w, _ in pairs)}): wall time "
                     f"×{', '.join(f'{x:.2g}' for x in tr)} of record_every 1, rms b error "
                     f"×{', '.join(f'{x:.2g}' for x in br)} (linear interpolation between "
                     "records counts as error)."
                     + (" Where the time falls by a third or more, the work done per record "
                        "(reconstructing b from U) is comparable to the step itself."
                        if kind == "explicit" and every == 10 and min(tr) < 0.67 else ""))
    mi = sorted((w for w in f64 if w["kind"] == "moving-interface"), key=lambda w: w["nz"])
    proj = [w for w in f64 if w["kind"] != "moving-interface"]
    beaten = [w for w in mi if any(v["wall_ms"] < w["wall_ms"]
                                   and v["rms_b_error"] < w["rms_b_error"] for v in proj)]
    if mi:
        signs = [w["nz"] for w, v in zip(mi, mi[1:], strict=False)
                 if np.sign(w["t_stop_rel_error"]) != np.sign(v["t_stop_rel_error"])]
        L.append(f"* **Moving interface**: for rms b, {len(beaten)} of its {len(mi)} float64 "
                 "runs are beaten on both time and error by a projection run (it is first "
                 "order in dY and runs at least t_stop/dt_max steps whatever nz)."
                 + (f" Its t_stop error changes sign after nz = "
                    f"{', '.join(str(n) for n in signs)}, so a small value near there is a "
                    "crossing of zero, not convergence." if signs else ""))
    comp = [w["compile_s"] for w in ok]
    small = [w["wall_ms"] for w in ok if w["nz"] <= 200]
    L.append(f"* **Compilation** costs {min(comp):.1f}–{max(comp):.1f} s per plan (median "
             f"{np.median(comp):.1f} s), against a median run of {np.median(small):.3g} ms at "
             "nz ≤ 200: a single forward run at small nz is all compilation, and a calibration "
             "should keep its plans fixed.")
    L.append("")
    return L


def preset_section(presets, rows_a, rows_b, ref_b, ref_a):
    mean_b = ref_a["b_ref_mean"]
    L = ["## Proposed presets", "",
         "Rule: among the projection scheme's (the differentiable one: the presets are for "
         "calibration) float64 configurations whose rms b error on scene A meets the target, "
         f"take those within {TIE:g}× the wall time of the cheapest (closer timings are not "
         "told apart on this shared machine) and of these the one with the smallest t_stop "
         "error. float32 is left out of the rule, for the reasons "
         "measured in the findings below (its time gain against its t_stop and implicit "
         "errors) and because this study does not check its gradients. Each preset was then run "
         f"on scene B as well. For scale, the mean of b_ref over the window is {mean_b:.2e} m "
         "(scene A).", "",
         "| preset | target rms b [m] | settings | n_steps | wall ms (A) | rms b error (A) [m] | "
         "t_stop rel (A) | wall ms (B) | rms b error (B) [m] | t_stop rel (B) |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, p in presets.items():
        w = p["row"]
        if w is None:
            L.append(f"| {name} | {p['target_rms_b']:.0e} | none measured meets it | | | | | | "
                     "| |")
            continue
        v = same_but(rows_b, w)
        b_part = (f"{v['wall_ms']:.3g} | {fmt_err(v['rms_b_error'], ref_b['b_uncertainty'])} | "
                  f"{fmt_err(v['t_stop_rel_error'], ref_b['t_stop_rel_uncertainty'])}"
                  if v else "— | — | —")
        L.append(f"| {name} | {p['target_rms_b']:.0e} | `{settings_of(w)}` | {w['n_steps']} | "
                 f"{w['wall_ms']:.3g} | {w['rms_b_error']:.2e} "
                 f"({100 * w['rms_b_error'] / mean_b:.2g}% of mean b) | "
                 f"{fmt_err(w['t_stop_rel_error'])} | {b_part} |")
    L.append("")
    for name, p in presets.items():
        w = p["row"]
        if w is None or w["record_every"] == 1:
            continue
        v = same_but(rows_a, w, record_every=1)
        if v is not None:
            L.append(f"* {name} with record_every = 1 instead (same nz, courant, stepping): "
                     f"{v['wall_ms']:.3g} ms, rms b error {v['rms_b_error']:.2e} m, t_stop "
                     f"{v['t_stop_rel_error']:+.2e}.")
    library = getattr(timegrid, "PRESETS", None)
    if library:
        L += ["", "The presets currently in the library (`jaxflow.timegrid.PRESETS`; "
              "record_every 1 where a preset does not set it), as measured here on scene A:",
              ""]
        for name, kw in library.items():
            w = {"kind": kw.get("stepping", "explicit"), "nz": kw.get("nz"),
                 "dtype": kw.get("dtype", "float64"), "record_every": kw.get("record_every", 1),
                 "courant_asked": [kw.get("courant")]}
            v = same_but(rows_a, w)
            L.append(f"* {name} ({', '.join(f'{k}={x}' for k, x in kw.items())}): "
                     + (f"{v['wall_ms']:.3g} ms, rms b error {v['rms_b_error']:.2e} m, t_stop "
                        f"{v['t_stop_rel_error']:+.2e}" if v else "not in the measured grid")
                     + ".")
    L.append("")
    return L


if __name__ == "__main__":
    sys.exit(main())
