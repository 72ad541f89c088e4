"""The model curves of the paper's Figures 5, 10-16 and Table 1, recomputed.

Each ``figure_*`` function runs the simulations, draws a PNG into ``out`` and returns the numbers
it plotted (JSON-ready). Experimental points are drawn only where the repository holds real
experimental numbers: the stopping times of Table 1. The measured curves of Figures 2 and 3 are not
available here, and every figure says so.
"""

from __future__ import annotations

import functools
import math
import pathlib
import time

import jax
import numpy as np

from jaxflow import analytic, paper
from jaxflow._progress import Progress
from jaxflow.profiles import BagnoldProfile, ExponentialProfile, LinearProfile
from jaxflow.rheology import ConstantViscosity, Inviscid, MuI
from jaxflow.scene import Scene
from jaxflow.simulate import simulate, simulate_batch
from jaxflow.timegrid import plan

SLOPES = (19.0, 22.0, 24.0)
PROFILES = {"linear": LinearProfile(), "exponential": ExponentialProfile(),
            "bagnold": BagnoldProfile()}
NO_CURVES = "measured b(t), U(Z) of Figs. 2-3 not in this repository"
STARS = "stars: experimental stopping times (Table 1)"
# a time axis ends this fraction after the last stop it shows (model or experiment), so that the
# stop and the flat b after it are both seen: the runs themselves go on to the planned t_end
AFTER_STOP = 0.1


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _scene(theta, profile="linear", nu=None, rheology=None):
    if rheology is None:
        rheology = Inviscid() if nu is None else ConstantViscosity(nu)
    return Scene.from_degrees(theta, 26.0, profile=PROFILES[profile], rheology=rheology)


@functools.lru_cache(maxsize=64)
def _run(theta, profile="linear", nu=None, mu_i=False, nz=200):
    """The run of one scene (nu None: inviscid; mu_i: the mu(I) rheology of section 4.5), kept
    for the figures drawn after it in the same process: Table 1 and Figures 10-12, 14-16 share
    runs, each with the profiles at SNAPSHOTS of its slope, so ``jaxflow figures`` simulates and
    compiles each scene once (21 programs instead of 62)."""
    scene = _scene(theta, profile, nu, MuI() if mu_i else None)
    snapshots = SNAPSHOTS.get(theta)
    return simulate(scene, nz=nz, **({} if snapshots is None else {"snapshots": snapshots}))


def _sweep(scenes, nz):
    """Solutions of scenes of one structure and one planned end (a sweep in nu at one slope),
    compiled once: ``simulate_batch`` on an adaptive plan made for the member needing the
    smallest step, so each member takes the step of its own viscosity
    (:func:`jaxflow.timegrid.time_step`), as an adaptive run of it alone would (a run planned
    alone rounds its step down to whole blocks: t_stop differs by 1.5e-4 relative at nz = 25,
    1.3e-5 at nz = 100); one compilation instead of one per member (9 s against 28 s at nz = 25,
    10 s against 49 s at nz = 100, the ten viscosities of Figure 13 at 22 deg)."""
    plans = [plan(s, nz=nz) for s in scenes]
    if len({p.t_end for p in plans}) > 1 or any(p.scheme != "projection" for p in plans):
        return [simulate(s, nz=nz) for s in scenes]
    finest = max(range(len(scenes)), key=lambda k: plans[k].n_steps)
    batch = simulate_batch(scenes, plan(scenes[finest], nz=nz, adaptive=True))
    return [jax.tree_util.tree_map(lambda x, k=k: x[k], batch) for k in range(len(scenes))]


def _curve(sol, stride=None):
    t, b = np.asarray(sol.t), np.asarray(sol.b)
    stride = stride or max(1, len(t) // 800)
    keep = np.r_[0:len(t):stride, len(t) - 1]
    return {"t": t[keep].tolist(), "b": b[keep].tolist(),
            "t_stop": _finite(sol.t_stop), "t_c": float(sol.t_c), "b_min": float(sol.b_min)}


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _experimental_stops(ax, slopes=SLOPES, h=0.02):
    """Stars at Table 1's measured stopping times, on b = h; returns those times [s]."""
    times = [paper.TABLE1_EXPERIMENT_T_STOP[theta] for theta in slopes]
    for k, t in enumerate(times):
        ax.plot(t, h, "k*", ms=9, label="experiment t_stop (Table 1)" if k == 0 else None)
    return times


def _time_axis(ax, sols, shown=()):
    """End the time axis a little (AFTER_STOP) after the last stop of ``sols`` and of the times
    ``shown`` (experimental stops); at the runs' end if one of them does not stop."""
    stops = [float(sol.t_stop) for sol in sols]
    if all(math.isfinite(t) for t in stops):
        ax.set_xlim(0.0, (1.0 + AFTER_STOP) * max([*stops, *shown]))
    else:
        ax.set_xlim(0.0, max(float(np.asarray(sol.t)[-1]) for sol in sols))


def _note(fig, *lines):
    """What the figure cannot show, above its panels (not in a legend, where it covers curves)."""
    fig.suptitle("; ".join(lines), fontsize=8)


def _save(fig, out, name):
    path = pathlib.Path(out) / f"{name}.png"
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return str(path)


def _b_panels(out, name, panels, nz):
    """One b(t) panel per (title, run_of_theta, key), each with the three slopes."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.8), sharey=True,
                             constrained_layout=True)
    data = {}
    for ax, (title, run_of, key) in zip(axes, panels, strict=True):
        sols = []
        for k, theta in enumerate(SLOPES):
            sol = run_of(theta)
            sols.append(sol)
            data[f"{key}/{theta:g}"] = _curve(sol)
            ax.plot(sol.t, sol.b, color=f"C{k}", label=f"θ = {theta:g}°")
        _time_axis(ax, sols, _experimental_stops(ax))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("t [s]")
    axes[0].set_ylabel("b [m]")
    axes[0].legend(fontsize=8, loc="best")
    _note(fig, NO_CURVES, STARS)
    return {"png": _save(fig, out, name), "curves": data}


def figure_5(out, nz=200):
    """Inviscid b(t) (eq. 16) for the three initial profiles and three slopes."""
    return _b_panels(out, "figure05", [
        (f"Fig. 5: inviscid, {p} profile", lambda theta, p=p: _run(theta, p, nz=nz), p)
        for p in PROFILES], nz)


def figure_10(out, nz=200):
    """b(t) with constant viscosity, linear profile: nu = 1e-5, 5e-5, 1e-4 m^2/s."""
    return _b_panels(out, "figure10", [
        (f"Fig. 10: ν = {nu:g} m²/s", lambda theta, nu=nu: _run(theta, nu=nu, nz=nz),
         f"{nu:g}")
        for nu in (1e-5, 5e-5, 1e-4)], nz)


# times [s] of the U(Z) profiles of every run at each slope (Figures 11, 12, 15; 16 at 0.5 s)
SNAPSHOTS = {19.0: (0.0, 0.1, 0.2, 0.3, 0.4), 22.0: (0.0, 0.25, 0.5, 0.75, 1.0),
             24.0: (0.0, 0.25, 0.5, 0.75, 1.0)}


def _profiles_panel(ax, sol, title):
    Z = np.asarray(sol.Z)
    out = []
    for ts, u in zip(np.asarray(sol.snapshot_times), np.asarray(sol.U), strict=True):
        ax.plot(u, Z, label=f"t = {ts:g} s")
        out.append({"t": float(ts), "U": np.asarray(u).tolist()})
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("U [m/s]")
    return {"Z": Z.tolist(), "profiles": out}


def figure_11(out, nz=200):
    """U(Z) at several times, linear profile: nu = 5e-5 and 1e-4 m^2/s at 19 and 24 deg."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8), sharey=True, constrained_layout=True)
    data = {}
    panels = [(nu, theta) for nu in (5e-5, 1e-4) for theta in (19.0, 24.0)]
    for ax, (nu, theta) in zip(axes, panels, strict=True):
        sol = _run(theta, nu=nu, nz=nz)
        data[f"{nu:g}/{theta:g}"] = _profiles_panel(
            ax, sol, f"Fig. 11: ν = {nu:g} m²/s, θ = {theta:g}°")
    axes[0].set_ylabel("Z [m]")
    for ax in axes:
        ax.legend(fontsize=7, loc="best")
    _note(fig, NO_CURVES)
    return {"png": _save(fig, out, "figure11"), "profiles": data}


def figure_12(out, nz=200):
    """nu = 5e-5: U(Z) at 24 deg and b(t) for exponential and Bagnold initial profiles."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8), constrained_layout=True)
    data = {}
    for i, name in enumerate(("exponential", "bagnold")):
        sol = _run(24.0, name, 5e-5, nz=nz)
        data[f"{name}/profiles"] = _profiles_panel(axes[2 * i], sol,
                                                   f"Fig. 12: {name}, θ = 24°")
        axes[2 * i].set_ylabel("Z [m]")
        axes[2 * i].legend(fontsize=7, loc="best")
        ax = axes[2 * i + 1]
        sols = []
        for k, theta in enumerate(SLOPES):
            s = _run(theta, name, 5e-5, nz=nz)
            sols.append(s)
            data[f"{name}/{theta:g}"] = _curve(s)
            ax.plot(s.t, s.b, color=f"C{k}", label=f"θ = {theta:g}°")
        _time_axis(ax, sols, _experimental_stops(ax))
        ax.set_title(f"Fig. 12: {name}, ν = 5e-5 m²/s", fontsize=10)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("b [m]")
        ax.legend(fontsize=7, loc="best")
    _note(fig, NO_CURVES, STARS)
    return {"png": _save(fig, out, "figure12"), "curves": data}


FIG13_FIT_FROM = 1e-5  # m^2/s: the exponent is fitted over nu >= this (the paper's range)


def power_law_exponent(nu, gap):
    """(p, its standard error) of the least-squares line log gap = p log nu + c. The residuals
    are the curve's departure from a pure power law (the model has no noise): the error says how
    far p moves with the range fitted over, not a statistical uncertainty."""
    x, y = np.log(np.asarray(nu, float)), np.log(np.asarray(gap, float))
    (p, c) = np.polyfit(x, y, 1)
    dof = len(x) - 2
    if dof < 1:
        return float(p), None
    residual = float(np.sum((y - (p * x + c)) ** 2)) / dof
    return float(p), math.sqrt(residual / float(np.sum((x - x.mean()) ** 2)))


def figure_13(out, nz=100, nus=None):
    """t_stop(nu = 0) / t_stop(nu) against nu (log scale), linear profile; fitted exponent of
    t_stop(0) - t_stop(nu) ~ nu^p for each slope (the paper reads p close to 1/4), stated in the
    legend and returned (``exponents``) from the same runs that are drawn."""
    plt = _plt()
    nus = np.geomspace(1e-6, 1e-3, 10) if nus is None else np.asarray(nus)
    fig, ax = plt.subplots(figsize=(5.5, 4), constrained_layout=True)
    data = {"nu": nus.tolist(), "exponent_fitted_over_nu_from": FIG13_FIT_FROM}
    exponents = {}
    for k, theta in enumerate(SLOPES):
        t0 = float(analytic.stopping_time(_scene(theta)))
        stops = np.array([float(sol.t_stop) for sol in
                          _sweep([_scene(theta, nu=float(nu)) for nu in nus], nz)])
        fit = nus >= FIG13_FIT_FROM
        p, se = power_law_exponent(nus[fit], t0 - stops[fit])
        exponents[f"{theta:g}"] = {"p": p, "stderr": se}
        data[f"{theta:g}"] = {"t_stop_inviscid": t0, "t_stop": stops.tolist(),
                              "ratio": (t0 / stops).tolist(), "exponent_1e-5_1e-3": p,
                              "exponent_stderr": se}
        shown = f"{p:.3f}" + ("" if se is None else f" ± {se:.3f}")
        ax.semilogx(nus, t0 / stops, "o-", color=f"C{k}",
                    label=f"θ = {theta:g}°: t0 − t ∝ ν^p, p = {shown}")
    ax.set_xlabel("ν [m²/s]")
    ax.set_ylabel("t_stop(ν=0) / t_stop(ν)")
    ax.set_title(f"Fig. 13: p fitted over ν ≥ {FIG13_FIT_FROM:g} m²/s (± its standard error)",
                 fontsize=9)
    ax.legend(fontsize=8, loc="best")
    return {"png": _save(fig, out, "figure13"), **data, "exponents": exponents}


def table_1(out, nz=200):
    """Table 1: inviscid t_stop (eq. 17) and the experiments, with the viscous model for context."""
    plt = _plt()
    rows = []
    for theta in SLOPES:
        inviscid = float(analytic.stopping_time(_scene(theta)))
        viscous = float(_run(theta, nu=5e-5, nz=nz).t_stop)
        rows.append({"theta_deg": theta, "inviscid_model": inviscid,
                     "inviscid_paper": paper.TABLE1_INVISCID_T_STOP[theta],
                     "experiment": paper.TABLE1_EXPERIMENT_T_STOP[theta],
                     "viscous_nu_5e-5": viscous})
    fig, ax = plt.subplots(figsize=(7.5, 1.8))
    ax.axis("off")
    cells = [[f"{r['theta_deg']:g}°", f"{r['inviscid_model']:.3f}", f"{r['inviscid_paper']:g}",
              f"{r['experiment']:g}", f"{r['viscous_nu_5e-5']:.3f}"] for r in rows]
    ax.table(cellText=cells, loc="center",
             colLabels=["θ", "inviscid (jaxflow)", "inviscid (Table 1)", "experiment (Table 1)",
                        "ν = 5e-5 (jaxflow)"])
    ax.set_title("Table 1: stopping time t_stop [s], linear initial profile", fontsize=10)
    return {"png": _save(fig, out, "table1"), "rows": rows}


def figure_14(out, nz=200):
    """b(t) with the mu(I) rheology (section 4.5, mu2 = tan 28 deg), linear profile."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4), constrained_layout=True)
    data, sols = {}, []
    for k, theta in enumerate(SLOPES):
        sol = _run(theta, mu_i=True, nz=nz)
        sols.append(sol)
        data[f"{theta:g}"] = _curve(sol)
        ax.plot(sol.t, sol.b, color=f"C{k}", label=f"θ = {theta:g}°")
    _time_axis(ax, sols, _experimental_stops(ax))
    ax.set_title("Fig. 14: μ(I), μ2 = tan 28°", fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("b [m]")
    ax.legend(fontsize=8, loc="best")
    _note(fig, NO_CURVES, STARS)
    return {"png": _save(fig, out, "figure14"), "curves": data}


def figure_15(out, nz=200):
    """U(Z) at several times with the mu(I) rheology, linear profile, 19 and 24 deg."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), sharey=True, constrained_layout=True)
    data = {}
    for ax, theta in zip(axes, (19.0, 24.0), strict=True):
        sol = _run(theta, mu_i=True, nz=nz)
        data[f"{theta:g}"] = _profiles_panel(ax, sol, f"Fig. 15: μ(I), θ = {theta:g}°")
        ax.legend(fontsize=7, loc="best")
    axes[0].set_ylabel("Z [m]")
    _note(fig, NO_CURVES)
    return {"png": _save(fig, out, "figure15"), "profiles": data}


def figure_16(out, nz=200):
    """22 deg: inviscid, constant nu = 5e-5 and mu(I): b(t) and U(Z) at t = 0.5 s."""
    plt = _plt()
    fig, (ax_b, ax_u) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    data, sols = {}, []
    cases = (("inviscid", {}), ("constant ν = 5e-5", {"nu": 5e-5}), ("μ(I)", {"mu_i": True}))
    half = SNAPSHOTS[22.0].index(0.5)
    for k, (label, rheology) in enumerate(cases):
        sol = _run(22.0, nz=nz, **rheology)
        sols.append(sol)
        data[label] = {**_curve(sol), "Z": np.asarray(sol.Z).tolist(),
                       "U_0.5": np.asarray(sol.U[half]).tolist()}
        ax_b.plot(sol.t, sol.b, color=f"C{k}", label=label)
        ax_u.plot(sol.U[half], sol.Z, color=f"C{k}", label=label)
    ax_b.plot(paper.TABLE1_EXPERIMENT_T_STOP[22.0], 0.02, "k*", ms=9,
              label="experiment t_stop (Table 1)")
    _time_axis(ax_b, sols, (paper.TABLE1_EXPERIMENT_T_STOP[22.0],))
    ax_b.set(xlabel="t [s]", ylabel="b [m]", title="Fig. 16 (left): θ = 22°")
    ax_u.set(xlabel="U [m/s]", ylabel="Z [m]", title="Fig. 16 (right): t = 0.5 s")
    ax_b.legend(fontsize=8, loc="best")
    ax_u.legend(fontsize=8, loc="best")
    _note(fig, NO_CURVES)
    return {"png": _save(fig, out, "figure16"), "cases": data}


ALL = {"figure05": figure_5, "figure10": figure_10, "figure11": figure_11,
       "figure12": figure_12, "figure13": figure_13, "figure14": figure_14,
       "figure15": figure_15, "figure16": figure_16, "table1": table_1}


def select(only):
    """The names of ALL picked by a list like "5,13,table1" (figure numbers or names)."""
    if only is None:
        return tuple(ALL)
    picked = []
    for item in (x.strip() for x in only.split(",") if x.strip()):
        name = f"figure{int(item):02d}" if item.isdigit() else item
        if name not in ALL:
            raise ValueError(f"--only = {only!r}: {item!r} is not one of: 5, 10, 11, 12, 13, 14, "
                             "15, 16, table1")
        picked.append(name)
    return tuple(dict.fromkeys(picked))


def make_all(out, names=None, progress=None):
    """The figures ``names`` (default: all) into ``out``; returns {name: numbers}. progress: a
    line per figure (its time, the elapsed time, the time left at the mean rate so far)."""
    pathlib.Path(out).mkdir(parents=True, exist_ok=True)
    names = tuple(names or ALL)
    timing = Progress(len(names), "figure")
    results = {}
    for name in names:
        start = time.perf_counter()
        results[name] = ALL[name](out)
        if progress is not None:
            progress(timing.line("jaxflow figures", f"{name} in "
                                 f"{time.perf_counter() - start:.1f} s"))
    return results
