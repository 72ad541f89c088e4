"""Figures: b(t) and U(Z) snapshots of one solution."""

from __future__ import annotations

import math

import numpy as np


def plot_solution(solution, path, title=None):
    """Write a PNG with b(t) (left) and the U(Z) snapshots (right, Z upward as in Figures 6, 11)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_b, ax_u) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    t, b = np.asarray(solution.t), np.asarray(solution.b)
    ax_b.plot(t, b, color="C0", label=f"b(t), {solution.scheme}")
    t_stop = float(solution.t_stop)
    if math.isfinite(t_stop):
        ax_b.axvline(t_stop, color="0.5", ls="--", lw=1, label=f"t_stop = {t_stop:.3g} s")
    ax_b.plot([float(solution.t_c)], [float(solution.b_min)], "v", color="C3",
              label=f"b_min = {float(solution.b_min):.3g} m at t_c = {float(solution.t_c):.3g} s")
    ax_b.set_xlabel("t [s]")
    ax_b.set_ylabel("interface position b [m]")
    ax_b.legend(fontsize=8, loc="lower right")
    Z = np.asarray(solution.Z)
    for ts, u in zip(np.asarray(solution.snapshot_times), np.asarray(solution.U), strict=True):
        ax_u.plot(u, Z, label=f"t = {ts:.3g} s")
    ax_u.set_xlabel("U [m/s]")
    ax_u.set_ylabel("Z [m]")
    ax_u.set_ylim(0, float(Z[-1] + 0.5 * (Z[1] - Z[0])))
    if len(solution.snapshot_times):
        ax_u.legend(fontsize=8)
    else:
        ax_u.text(0.5, 0.5, "no U(Z) profiles requested", ha="center", transform=ax_u.transAxes)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
