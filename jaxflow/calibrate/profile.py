"""Profile likelihoods: the misfit minimised over the other free parameters along a grid of one.

For each free parameter: N values spanning what it can take in the box (evenly in its fitted
variable: log-spaced for nu), the best fit's own value added; at each value, L-BFGS over the other
parameters in their fitted variables, with the fit's steps, tolerance and restart rule
(:func:`~jaxflow.calibrate.fit.descend`), warm-started from the neighbouring grid point, walking
out from the best fit to each bound. The profile at a value is the lowest misfit visited there, an
upper bound of the true minimum that is reached when the minimisation converges.

Intervals: delta chi2 = chi2(value) - chi2_min, chi2_min the lowest misfit of the fit and of every
profile. An end of the 68% (95%) interval is where delta chi2 first reaches 1 (3.84, the chi2
quantiles of one degree of freedom) going out from the profile's minimum, between the two grid
points around it, where sqrt(delta chi2) is interpolated linearly in the fitted variable (exact for
a quadratic profile); ``None`` when it is not reached before the bound: the data do not bound the
parameter on that side within its bounds. For a linear model with Gaussian errors these are the
Gauss-Newton intervals; the profile needs neither.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxflow._numerics import x64
from jaxflow._progress import Progress
from jaxflow._provenance import provenance
from jaxflow._pytree import along
from jaxflow.calibrate.campaign import UNITS
from jaxflow.calibrate.fit import (
    BOUND_FRACTION,
    X_LIMIT,
    best_visited,
    calibrate,
    descend,
    lbfgs_step,
)
from jaxflow.calibrate.fit import _init as fresh_state
from jaxflow.calibrate.fit import _not_finite as not_finite

LEVELS = {"ci68": 1.0, "ci95": 3.841458820694124}  # delta chi2 of 68.27% and 95% (1 dof)
# a profile lower than the fit by more than this (in chi2) says the fit stopped short of the
# minimum: a hundredth of the 68% level, far above the misfit's round-off
BELOW_FIT = 0.01
MAX_POINTS = 1000


def pinned_objective(misfit, k):
    """(objective(y, v), physical(y, v)): the misfit with parameter k held at v [its unit], y the
    fitted variables of the others; the gradient in forward mode, as the fit's
    (:meth:`~jaxflow.calibrate.model.Misfit.objective`)."""
    def physical(y, v):
        x = jnp.concatenate([y[:k], jnp.zeros(1, y.dtype), y[k:]])  # x[k] is ignored
        return misfit.to_physical(x, pinned=(k, v))

    def value(y, v):
        r = misfit.residuals_physical(physical(y, v))
        return jnp.sum(r * r)

    def value_and_gradient(y, v):
        values, directions = along(lambda y: physical(y, v), (y,),
                                   (jnp.eye(y.shape[0], dtype=y.dtype),))
        r, dr = misfit.linearised(values, directions)
        return jnp.sum(r * r), 2.0 * dr @ r

    @jax.custom_vjp
    def objective(y, v):
        return value(y, v)

    def forward(y, v):
        f, g = value_and_gradient(y, v)
        return f, (g, v)

    def backward(saved, cotangent):
        g, v = saved
        return cotangent * g, jnp.zeros_like(v)

    objective.defvjp(forward, backward)
    return objective, physical


def grid(misfit, k, points, best):
    """(values, index of ``best``): ``points`` values over parameter k's span, evenly in its
    fitted variable, with its ends exactly on the span's, and the best fit's value added."""
    low, high = misfit.span(k)
    if misfit.log[k]:
        values = np.exp(np.linspace(math.log(low), math.log(high), points))
    else:
        values = np.linspace(low, high, points)
    values[0], values[-1] = low, high
    values = np.unique(np.append(values, best))
    return values, int(np.searchsorted(values, best))


def interval(values, delta, level, log_scale):
    """[low, high] where ``delta`` (delta chi2 on the sorted ``values``) first reaches ``level``
    on each side of its minimum; an end not reached is None. Between the two grid points around
    the crossing, sqrt(delta chi2) is interpolated linearly in the fitted variable: exact for a
    quadratic profile (|p - p*| / sigma), where interpolating delta chi2 itself would put the end
    at sigma^2 / spacing, far inside when the grid is coarser than sigma."""
    t = np.log(values) if log_scale else np.asarray(values, float)
    root = np.sqrt(np.maximum(np.asarray(delta, float), 0.0))
    i0 = int(np.argmin(delta))
    ends = []
    for side in (range(i0 - 1, -1, -1), range(i0 + 1, len(values))):
        end = None
        for i in side:
            if delta[i] >= level:
                j = i + 1 if i < i0 else i - 1  # the grid point before it, below the level
                f = ((math.sqrt(level) - root[j]) / (root[i] - root[j])
                     if root[i] > root[j] else 1.0)
                s = t[j] + min(max(f, 0.0), 1.0) * (t[i] - t[j])
                end = float(math.exp(s) if log_scale else s)
                break
        ends.append(end)
    return ends


@x64
def profile(campaign, points=21, *, log=None, progress=None):
    """Fit ``campaign`` (with its starts), then profile each free parameter on ``points`` values;
    returns the JSON-ready record (calibration/README.md). log: the summary and warnings;
    progress: a line per grid point (both None: quiet)."""
    log = log or (lambda msg: None)
    fit_steps = (None if progress is None else
                 Progress(campaign.steps * campaign.starts, "step", bound=True, warmup=True))
    progress = progress or (lambda msg: None)
    if not 3 <= points <= MAX_POINTS:
        raise ValueError(f"--points = {points} must be an integer in [3, {MAX_POINTS}]")
    if campaign.steps < 1 and len(campaign.free) > 1:
        raise ValueError(f"{campaign.path}: a profile minimises over the other parameters: "
                         "[optimizer] steps must be at least 1")
    start = time.perf_counter()
    fit = calibrate(campaign, log=progress, progress=fit_steps)
    from jaxflow.calibrate.model import Misfit

    misfit = Misfit(campaign)
    names = misfit.names
    best = np.array([fit["parameters"][n] for n in names])
    with np.errstate(divide="ignore"):
        x_best = np.clip(np.asarray(misfit.to_unconstrained(best)), -X_LIMIT, X_LIMIT)
    grids = [grid(misfit, k, points, best[k]) for k in range(len(names))]
    total, done = sum(len(g[0]) for g in grids), 0
    timing = Progress(total, "point")
    opt = optax.lbfgs()
    linearised = jax.jit(misfit.jacobian_physical)
    value_only = jax.jit(misfit.value_physical)
    profiles, paths, warnings = {}, {}, []
    for k, name in enumerate(names):
        values, i0 = grids[k]
        objective, physical_of = pinned_objective(misfit, k)
        step = lbfgs_step(opt, objective)
        chi2 = np.full(len(values), np.nan)
        at = np.zeros((len(values), len(names)))
        converged = np.zeros(len(values), bool)
        on_bound = np.zeros(len(values), bool)
        steps = np.zeros(len(values), int)
        for order in (range(i0, len(values)), range(i0 - 1, -1, -1)):
            y = jnp.asarray(np.delete(x_best, k))
            for i in order:
                v = jnp.asarray(values[i])
                if len(names) == 1:
                    p = np.array([values[i]])
                    chi2[i], converged[i] = float(value_only(jnp.asarray(p))), True
                    if not math.isfinite(chi2[i]):
                        raise not_finite(misfit, f"the profile of {name}", p)
                else:
                    y, chi2[i], p, converged[i], on_bound[i], steps[i] = _minimise_at(
                        misfit, linearised, step, physical_of, opt, y, v, campaign, name)
                at[i] = p
                done += 1
                progress(f"jaxflow profile: grid point {done}/{total}: {name} = {values[i]:.6g}"
                         f", chi2 {chi2[i]:.6g}; {timing.tick(done)}")
        profiles[name] = {"values": values.tolist(), "chi2": chi2.tolist()}
        paths[name] = {"others": {n: at[:, j].tolist() for j, n in enumerate(names) if j != k},
                       "converged": converged.tolist(), "others_on_a_bound": on_bound.tolist(),
                       "steps": steps.tolist()}
        unsettled = int((~converged & ~on_bound).sum())
        if unsettled:
            warnings.append(f"{unsettled} of the {len(values)} grid points of {name} did not "
                            f"converge in {campaign.steps} steps: their chi2 is an upper bound")
    chi2_min = min([fit["misfit"], *(min(p["chi2"]) for p in profiles.values())])
    if chi2_min < fit["misfit"] - BELOW_FIT:
        warnings.append(f"the profiles reach chi2 = {chi2_min:.6g}, below the fit's "
                        f"{fit['misfit']:.6g}: the fit stopped short of the minimum (more steps "
                        "or starts)")
    for k, name in enumerate(names):
        delta = np.asarray(profiles[name]["chi2"]) - chi2_min
        for key, level in LEVELS.items():
            profiles[name][key] = interval(profiles[name]["values"], delta, level,
                                           bool(misfit.log[k]))
        for side, end in (("below", 0), ("above", 1)):
            if profiles[name]["ci68"][end] is None:
                warnings.append(f"the data do not bound {name} {side} within its bounds")
            elif profiles[name]["ci95"][end] is None:
                warnings.append(f"the data do not bound {name} {side} within its bounds at 95% "
                                f"(delta chi2 < {LEVELS['ci95']:.3g} there)")
    for line in fit["warnings"]:
        log(f"jaxflow profile: the fit: {line}")
    for line in warnings:
        log(f"jaxflow profile: {line}")
    return {
        "campaign": str(campaign.path), "dataset": campaign.dataset.name,
        "synthetic_data": campaign.dataset.synthetic, "rheology": campaign.rheology,
        "scheme": campaign.scheme, "nz": campaign.nz, "units": {n: UNITS[n] for n in names},
        "points": points, "levels": LEVELS,
        "best": {"parameters": fit["parameters"], "misfit": fit["misfit"]},
        "fit": {key: fit[key] for key in ("parameters", "misfit", "uncertainty", "correlation",
                                          "converged", "reduced_chi2", "starts", "warnings")},
        "chi2_min": chi2_min, "profiles": profiles, "paths": paths, "warnings": warnings,
        "profile_definition": "chi2 minimised over the other free parameters at each value; "
                              "ci68/ci95 where chi2 - chi2_min first reaches 1 / 3.84 on each "
                              "side (null: not within the bounds)",
        "wall_time_s": time.perf_counter() - start, "fit_wall_time_s": fit["wall_time_s"],
        "provenance": provenance([campaign.path, *getattr(campaign.dataset, "files", ())]),
    }


def _minimise_at(misfit, linearised, step, physical_of, opt, y, v, campaign, name):
    """(y, chi2, parameters, converged, on a bound, steps) of L-BFGS over the others with one
    held at v. A parameter that ends on a bound creeps towards it (the sigmoid flattens) without
    meeting the tolerance, while its misfit no longer changes by more than round-off."""
    def physical(y):
        return np.asarray(physical_of(y, v))

    def fail(k, y_before, p, value, gnorm):
        at = physical(y_before) if not np.isfinite(p).all() else p
        r_at, J_at = ((np.asarray(a) for a in linearised(jnp.asarray(at)))
                      if np.isfinite(at).all() else (None, None))
        raise not_finite(misfit, f"the profile of {name} at {float(v):.6g}, step {k + 1}", at,
                          r_at, J_at)

    history = []
    y, _, converged = descend(
        lambda y, state: step(y, state, v), physical, y, fresh_state(opt, y),
        lambda y: fresh_state(opt, y),
        names=misfit.names, steps=campaign.steps, tolerance=campaign.tolerance, history=history,
        previous=math.inf, log=lambda msg: None, prefix="jaxflow profile", fail=fail,
        fitted=[n for n in misfit.names if n != name])
    lowest, _ = best_visited(history)
    p = np.array([lowest["parameters"][n] for n in misfit.names])
    s = np.asarray(jax.nn.sigmoid(y))
    on_bound = bool(np.any((s < BOUND_FRACTION) | (s > 1.0 - BOUND_FRACTION)))
    return y, lowest["misfit"], p, converged, on_bound, len(history)


def _between(values, delta, log_scale, n=16):
    """The curve between the grid points that the intervals assume (:func:`interval`): sqrt of
    delta chi2 linear in the fitted variable."""
    t = np.log(values) if log_scale else np.asarray(values, float)
    root = np.sqrt(np.maximum(delta, 0.0))
    f = np.linspace(0.0, 1.0, n)[:, None]
    ts = (t[:-1] + f * np.diff(t)).T.ravel()
    curve = ((root[:-1] + f * np.diff(root)) ** 2).T.ravel()
    return (np.exp(ts) if log_scale else ts), curve


def plot_profiles(record, path):
    """One panel per parameter: delta chi2 against its value, the 68% and 95% levels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(record["profiles"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False,
                             constrained_layout=True)
    for ax, name in zip(axes[0], names, strict=True):
        prof = record["profiles"][name]
        delta = np.asarray(prof["chi2"]) - record["chi2_min"]
        log_scale = record["units"][name] == "m^2/s"
        ax.plot(*_between(prof["values"], delta, log_scale), "-", color="C0", lw=1)
        ax.plot(prof["values"], delta, "o", ms=3, color="C0")
        for (key, level), style in zip(LEVELS.items(), ("--", ":"), strict=True):
            ax.axhline(level, ls=style, color="0.4", lw=1,
                       label=f"Δχ² = {level:.3g} ({key[2:]}%)")
        ax.axvline(record["best"]["parameters"][name], color="C3", lw=1, label="best fit")
        for key, level in LEVELS.items():  # the interpolated ends
            ends = [e for e in prof[key] if e is not None]
            ax.plot(ends, [level] * len(ends), "|", ms=12, mew=2, color="k")
        if log_scale:
            ax.set_xscale("log")
        low, high = prof["ci95"]
        if low is not None and high is not None:  # a narrow interval: show it, not the box
            t = np.log if log_scale else np.asarray
            width = float(t(high) - t(low))
            span = float(t(prof["values"][-1]) - t(prof["values"][0]))
            if width < 0.2 * span:
                left, right = float(t(low)) - width, float(t(high)) + width
                ax.set_xlim(*((math.exp(left), math.exp(right)) if log_scale
                              else (left, right)))
        ax.set_ylim(-0.3, max(5.0, min(float(np.nanmax(delta)) * 1.05, 12.0)))
        low, high = prof["ci68"]
        shown = f"[{'open' if low is None else f'{low:.6g}'}, " \
                f"{'open' if high is None else f'{high:.6g}'}]"
        ax.set(xlabel=f"{name} [{record['units'][name]}]", ylabel="Δχ² (others minimised)",
               title=f"{name}: 68% {shown}")
        ax.legend(fontsize=7)
    fig.suptitle(f"{record['dataset']}: profile likelihoods, χ²_min {record['chi2_min']:.4g}",
                 fontsize=10)
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
