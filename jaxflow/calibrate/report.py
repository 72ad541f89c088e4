"""Plots of a fitted campaign: model against data, one row per slope."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np


def read_record(path, campaign, option="--plot-only"):
    """The fit record at ``path`` (as :func:`~jaxflow.calibrate.fit.calibrate` writes it), checked
    to hold finite parameters and misfit for ``campaign``'s free parameters; a one-line
    ValueError naming the file otherwise."""
    shown = str(path) if str(path).isprintable() else repr(str(path))
    try:
        record = json.loads(pathlib.Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{option}: {shown}: no record; run the fit first") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        reason = getattr(err, "strerror", None) or " ".join(str(err).split())[:80]
        raise ValueError(f"{option}: {shown}: not a fit record ({reason})") from None

    def numbers(table):
        return (isinstance(table, dict) and list(table) == list(campaign.names)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                        and math.isfinite(v) for v in table.values()))

    initial = record.get("initial") if isinstance(record, dict) else None
    misfit = record.get("misfit") if isinstance(record, dict) else None
    if not (numbers(record.get("parameters") if isinstance(record, dict) else None)
            and isinstance(initial, dict) and numbers(initial.get("parameters"))
            and isinstance(misfit, (int, float)) and math.isfinite(misfit)):
        raise ValueError(f"{option}: {shown}: not a fit record of this campaign (finite "
                         f"parameters {', '.join(campaign.names)}, initial values and misfit "
                         "expected)")
    return record


def with_error(value, error):
    """"value ± error", the value to the digit of the error's second significant one (26.5002 ±
    0.0040, 3.038e-05 ± 2.0e-07); the value alone (4 digits) when there is no finite error."""
    if error is None or not (math.isfinite(error) and error > 0 and math.isfinite(value)):
        return f"{value:.4g}"
    k_error = math.floor(math.log10(error))
    k_value = math.floor(math.log10(abs(value))) if value != 0 else k_error
    if -3 <= k_value < 4:
        digits = max(0, 1 - k_error)
        return f"{value:.{digits}f} ± {error:.{digits}f}"
    return f"{value:.{max(0, k_value - k_error + 1)}e} ± {error:.1e}"


AFTER_STOP = 0.1  # the time axis ends this fraction after the last stop or observation shown


def _time_axis(ax, sols, group):
    """End the b(t) axis a little after the latest of the models' stops, the observation times
    and the observed stops (with their sigma); at the runs' end when a model does not stop."""
    stops = [float(sol.t_stop) for sol in sols]
    if not all(math.isfinite(t) for t in stops):
        return
    shown = [*stops, *(float(np.max(o.t)) for o in group["interface"]),
             *(o.value + o.sigma for o in group["stops"])]
    ax.set_xlim(0.0, (1.0 + AFTER_STOP) * max(shown))


def plot_fit(misfit, record, path):
    """b(t) and U(Z): data with one-sigma bars, the fitted model and the initial guess."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = misfit.names
    fitted = [record["parameters"][n] for n in names]
    start = [record["initial"]["parameters"][n] for n in names]
    slopes = misfit.campaign.dataset.slopes
    profiles = any(g["velocity"] for g in misfit.groups)  # else no U(Z) column at all
    fig, axes = plt.subplots(len(slopes), 1 + profiles, figsize=(10 if profiles else 7,
                                                                  3.2 * len(slopes)),
                             squeeze=False, constrained_layout=True)
    label = "synthetic data" if misfit.campaign.dataset.synthetic else "data"
    for row, g in zip(axes, misfit.groups, strict=True):
        theta = g["theta"]
        times = tuple(sorted({o.time for o in g["velocity"]}))
        sols = [misfit.simulate(theta, v, snapshots=times or None) for v in (fitted, start)]
        ax_b, ax_u = row[0], (row[1] if profiles else None)
        for sol, style, what in ((sols[0], "-", "fitted"), (sols[1], ":", "initial")):
            ax_b.plot(sol.t, sol.b, style, color="C0" if what == "fitted" else "0.5",
                      label=f"model, {what}")
        for o in g["interface"]:
            ax_b.errorbar(o.t, o.b, yerr=o.sigma, fmt="o", ms=3, color="k", label=label)
        for o in g["stops"]:
            ax_b.errorbar([o.value], [float(sols[0].Z[-1])], xerr=o.sigma, fmt="*", ms=10,
                          color="C3", label=f"{label}: t_stop")
        ax_b.set(xlabel="t [s]", ylabel="b [m]", title=f"θ = {theta:g}°")
        _time_axis(ax_b, sols, g)
        ax_b.legend(fontsize=7, loc="best")
        if g["velocity"]:
            for k, o in enumerate(g["velocity"]):
                i = times.index(o.time)
                ax_u.errorbar(o.U, o.Z, xerr=o.sigma, fmt="o", ms=3, color=f"C{k + 1}",
                              label=f"{label}, t = {o.time:g} s")
                ax_u.plot(np.asarray(sols[0].U[i]), sols[0].Z, "-", color=f"C{k + 1}")
            ax_u.set(xlabel="U [m/s]", ylabel="Z [m]", title=f"θ = {theta:g}°: U(Z), model —")
            ax_u.legend(fontsize=7, loc="best")
        elif ax_u is not None:  # a slope without profiles among slopes with some: say so
            ax_u.axis("off")
            ax_u.text(0.5, 0.5, f"θ = {theta:g}°: no U(Z) data at this slope", ha="center",
                      va="center", transform=ax_u.transAxes, color="0.4")
    errors = record.get("uncertainty") or {}
    shown = ", ".join(f"{n} = {with_error(v, errors.get(n))}"
                      for n, v in zip(names, fitted, strict=True))
    fig.suptitle(f"{misfit.campaign.dataset.name}: {shown}; misfit {record['misfit']:.4g}",
                 fontsize=10)
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
