"""Fitting a campaign with Optax, its uncertainty, and checkpoints that survive a kill.

Optimiser: L-BFGS with a zoom line search (``optax.lbfgs``). The misfit is a deterministic, smooth
(piecewise) function of two or three parameters: a quasi-Newton method with a line search converges
in tens of iterations without a learning rate to tune, where first-order methods such as Adam need
hundreds of steps and a tuned step size. Gradients come from forward mode
(:meth:`~jaxflow.calibrate.model.Misfit.objective`).

Convergence: the relative decrease of the misfit over a step falls below ``tolerance``, or the
gradient in the unconstrained variables falls below 1e-10 in norm. A point that converges with a
parameter on a bound is restarted once from the middle of that parameter's range (the transform is
flat at the bounds, so L-BFGS can stall there with the optimum inside); the history marks it.

The result is the best point visited: the optimiser's last point unless a point visited before
it (the initial one, or one before a restart off a bound) is lower by more than WORSE; the record
keeps both (``best``, ``final``) and warns when they differ. ``[optimizer] starts = N`` fits from
N points, the campaign's initial one and N - 1 of a seeded Latin hypercube
(:mod:`~jaxflow.calibrate.starts`), one after the other, and reports the lowest; ``starts`` lists
the distinct points they reached. The warnings (:mod:`~jaxflow.calibrate.diagnose`) say when the
error bars below should not be read as they stand.

Failures are loud: a misfit, gradient or parameter that is not finite (a sigma that overflows the
weights, a profile that underflows) stops the fit with one line naming the residuals that caused
it, and no record is written.

Checkpoints (``<json>.checkpoint.npz``, one per step) hold the optimiser state, the history, the
wall time spent so far and the sha256 of the campaign file, of each data set file and of the
numerical settings (the planned time grid of every slope): ``resume`` refuses a checkpoint whose
digests differ, naming what changed, and any file that is not such a checkpoint.

Uncertainty: Gauss-Newton. With J the Jacobian of the weighted residuals with respect to the
parameters in physical units (forward mode, one column per parameter), the covariance is
(J^T J)^{-1}, exact for a linear model and Gaussian errors whose sigmas are right; the reduced
chi-square is reported next to it. A singular J^T J means a combination of parameters the data do
not constrain: the record says so and gives the null direction.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxflow._files import atomic_write
from jaxflow._numerics import x64
from jaxflow._provenance import provenance
from jaxflow.calibrate.campaign import UNITS
from jaxflow.calibrate.diagnose import diagnose
from jaxflow.calibrate.model import Misfit
from jaxflow.calibrate.starts import distinct_minima, latin_hypercube

GRADIENT_TOLERANCE = 1e-10
BOUND_FRACTION = 1e-6  # a parameter within this fraction of its range from a bound is on it
# |x| at most this: an initial value next to a bound (x = -inf in the sigmoid of float64 for
# nu = 1.0000000000000002e-05 in [1e-5, 1e-4]) starts sigmoid(-10) = 4.5e-5 of its range inside
# instead, where the transform is not yet so flat that L-BFGS cannot leave it
X_LIMIT = 10.0
# the optimiser's last point is replaced by the best point visited only when that is lower by more
# than this, relative: within it, two misfits differ by the optimiser's own stopping noise (the
# default tolerance is 1e-9 relative change per step), and the last point is kept, bit for bit
WORSE = 1e-9


def write_json(path, record):
    def dump(tmp):
        with open(tmp, "w") as f:
            json.dump(record, f, indent=1, allow_nan=False)
    atomic_write(path, dump)


def checkpoint_path(json_path):
    return pathlib.Path(str(json_path) + ".checkpoint.npz")


def _init(opt, x):
    """opt.init(x) with strongly typed leaves: the state the step returns is strongly typed, and
    a weak-typed initial state (the line search's info) would make the jitted step compile twice."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=a.dtype), opt.init(x))


def _sha256(path):
    try:
        return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def fingerprint(campaign, misfit):
    """What a checkpoint belongs to: sha256 of the campaign file, of each data set file, and of
    the numerical settings (economical runs, x64, every slope's planned time grid)."""
    settings = {"nz": campaign.nz, "courant": campaign.courant, "stepping": campaign.stepping,
                "economical": misfit.economical, "x64": bool(jax.config.jax_enable_x64),
                "time grids": [repr(g["plan"]) for g in misfit.groups]}
    return {"campaign file": _sha256(campaign.path),
            **{f"data set file {pathlib.Path(f).name}": _sha256(f)
               for f in getattr(campaign.dataset, "files", ())},
            **{f"setting {k}": hashlib.sha256(json.dumps(v).encode()).hexdigest()
               for k, v in settings.items()}}


def _labels(misfit):
    """A name for each residual, in the order of Misfit.residuals_physical."""
    out = []
    for g in misfit.groups:
        theta = g["theta"]
        for o in g["interface"]:
            out += [f"b(t) of {o.file} (theta {theta:g} deg, sigma {o.sigma:g} m)"] * len(o.t)
        for o in g["velocity"]:
            out += [f"U(Z) of {o.file} (theta {theta:g} deg, sigma {o.sigma:g} m/s)"] * len(o.Z)
        for o in g["stops"]:
            out.append(f"the stopping time at theta {theta:g} deg (sigma {o.sigma:g} s)")
    return out


def _not_finite(misfit, where, values, residuals=None, jacobian=None, what="the misfit"):
    """The one-line ValueError for a non-finite misfit, gradient or parameter, naming the
    observation whose residual (or its derivative) is the cause."""
    shown = ", ".join(f"{n} = {v:.6g}" for n, v in zip(misfit.names, values, strict=True))
    cause = ""
    labels = _labels(misfit)
    if residuals is not None and len(labels) == np.size(residuals):
        r = np.asarray(residuals, dtype=float)
        rows = (np.isfinite(np.asarray(jacobian)).all(axis=1) if jacobian is not None
                else np.ones(r.size, bool))
        if not np.isfinite(r).all():
            k = int(np.argmin(np.isfinite(r)))
            cause = f": the residual of {labels[k]} is {r[k]:.3g}"
        elif not np.isfinite(r @ r):  # every residual finite, the sum of their squares not
            k = int(np.argmax(np.abs(r)))
            cause = f": the squares of the residuals overflow ({labels[k]}: {r[k]:.3g})"
        elif not rows.all():
            k = int(np.argmin(rows))
            cause = f": the derivative of the residual of {labels[k]} is not finite"
    return ValueError(f"{misfit.campaign.path}: {where}: {what} is not finite at {shown}"
                      f"{cause}; check the sigmas and the [scene]/[fixed] inputs (no record "
                      "written)")


def uncertainty(J):
    """(standard errors, correlation, null direction or None) from the Jacobian J of the weighted
    residuals with respect to the physical parameters (Gauss-Newton: covariance (J^T J)^-1)."""
    JTJ = J.T @ J
    w, V = np.linalg.eigh(JTJ)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):
        return None, None, V[:, 0].tolist()
    cov = np.linalg.inv(JTJ)
    se = np.sqrt(np.diag(cov))
    return se, cov / np.outer(se, se), None


def lbfgs_step(opt, objective):
    """The jitted L-BFGS step x, state, *args -> x, state, misfit at the new x, gradient at x, of
    ``objective(x, *args)`` (args traced: a profile's pinned value compiles once)."""
    @jax.jit
    def step(x, state, *args):
        def f(z):
            return objective(z, *args)
        value, grad = optax.value_and_grad_from_state(f)(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=f)
        # the line search has already evaluated the misfit at the new point: reuse it
        value = optax.tree_utils.tree_get(state, "value")
        return optax.apply_updates(x, updates), state, value, grad
    return step


def descend(step, physical, x, state, reinit, *, names, steps, tolerance, history, previous,
            log, label="", prefix="jaxflow calibrate", save=None, fail=None, fitted=None,
            progress=None):
    """L-BFGS steps from x until convergence (module docstring) or ``steps`` in all; appends
    {step, misfit, parameters} to ``history`` and returns (x, state, converged).

    physical: x -> the values of the parameters ``names`` (numpy); fitted: the names of x's
    entries (default ``names``); reinit: x -> a fresh optimiser state (the restart off a bound);
    save(x, state, step, history) after each step; fail(k, x_before, p, value, gnorm) raises for
    a value, gradient or point that is not finite; progress(line, step): the step's line with
    its timing added (:mod:`jaxflow._progress`)."""
    fitted = names if fitted is None else fitted
    converged = False
    for k in range(len(history), steps):
        x_before = x
        x, state, value, grad = step(x, state)
        value = float(value)
        p = physical(x)
        gnorm = float(jnp.linalg.norm(grad))
        if not (math.isfinite(value) and math.isfinite(gnorm) and np.isfinite(p).all()):
            fail(k, x_before, p, value, gnorm)
        history.append({"step": k + 1, "misfit": value,
                        "parameters": dict(zip(names, p.tolist(), strict=True))})
        shown = ", ".join(f"{n} = {v:.6g}" for n, v in zip(names, p, strict=True))
        line = f"{label}step {k + 1:4d}/{steps}  misfit {value:.6g}  {shown}  |grad| {gnorm:.2e}"
        log(line if progress is None else progress(line, k + 1))
        if save is not None:
            save(x, state, k + 1, history)
        change = abs(previous - value) / max(abs(previous), 1e-300)
        if (change < tolerance and k > 0) or gnorm < GRADIENT_TOLERANCE:
            # A parameter pinned on a bound has a vanishing gradient in x (the sigmoid is flat
            # there), where L-BFGS stalls even when the optimum is inside: check it once more
            # from the middle of that parameter's range.
            s = np.asarray(jax.nn.sigmoid(x))
            pinned = (s < BOUND_FRACTION) | (s > 1.0 - BOUND_FRACTION)
            if pinned.any() and not any("restart" in h for h in history):
                moved = [n for n, on in zip(fitted, pinned, strict=True) if on]
                history[-1]["restart"] = moved
                log(f"{prefix}: {', '.join(moved)} on a bound; restarting L-BFGS from the "
                    "middle of its range")
                x = jnp.where(jnp.asarray(pinned), 0.0, x)
                state, previous = reinit(x), math.inf
                continue
            converged = True
            break
        previous = value
    return x, state, converged


def best_visited(history, start_point=None):
    """(entry, last) of a run's history: the entry of lowest misfit ({step, misfit, parameters};
    ``start_point``, step 0, counts) and the last one. The last is kept unless another is lower
    by more than WORSE relative: a tie within the optimiser's own noise keeps its final point."""
    visited = ([start_point] if start_point is not None else []) + list(history)
    last = visited[-1]
    lowest = min(visited, key=lambda h: h["misfit"])
    if lowest["misfit"] < last["misfit"] - WORSE * abs(last["misfit"]):
        return lowest, last
    return last, last


def _start_point(misfit, log):
    """(p0, x0): the campaign's initial values, moved off a bound that the sigmoid cannot leave."""
    p0 = misfit.initial()
    with np.errstate(divide="ignore"):  # an initial value next to a bound: x = +-inf
        x0 = misfit.to_unconstrained(p0)
    if not bool(jnp.all(jnp.abs(x0) <= X_LIMIT)):
        x0 = jnp.clip(x0, -X_LIMIT, X_LIMIT)
        moved = p0
        p0 = np.asarray(misfit.to_physical(x0))
        log("jaxflow calibrate: " + ", ".join(
            f"initial {n} = {a:.17g} is next to a bound: starting at {b:.6g}"
            for n, a, b in zip(misfit.names, moved, p0, strict=True) if a != b))
    return p0, x0


@x64
def calibrate(campaign, *, json_path=None, resume=False, log=None, checkpoint_every=1,
              economical=True, progress=None):
    """Fit ``campaign``; returns the JSON-ready record (and writes it to ``json_path``).

    progress: a :class:`jaxflow._progress.Progress` of optimiser steps, or None; each step's
    line then ends with the step count over all starts (at most ``steps`` per start), the
    elapsed time and the time left at most.

    economical: simulate each slope only as far as its data need (see
    :class:`~jaxflow.calibrate.model.Misfit`); False only to measure what that saves.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    start = time.perf_counter()
    misfit = Misfit(campaign, economical=economical)
    names = misfit.names
    p0, x0 = _start_point(misfit, log)
    opt = optax.lbfgs()
    # residuals and their Jacobian (one compiled program for every slope): the initial gradient,
    # the final misfit and the uncertainty
    linearised = jax.jit(misfit.jacobian_physical)
    step = lbfgs_step(opt, misfit.objective)
    xs = [x0, *latin_hypercube(misfit, campaign.starts - 1, campaign.seed, X_LIMIT)]

    # the checkpoint is read before anything compiles: a wrong one fails at once
    checkpoint = checkpoint_path(json_path) if json_path else None
    stamp = fingerprint(campaign, misfit)
    x, state, history, spent, runs = x0, _init(opt, x0), [], 0.0, []
    if resume:
        if checkpoint is None or not checkpoint.exists():
            raise ValueError(f"--resume: no checkpoint {str(checkpoint)!r} to resume from")
        x, state, _, history, spent, runs = _load_checkpoint(checkpoint, state, names, stamp,
                                                             campaign.steps, len(xs))

    n_slopes = len(campaign.dataset.slopes)
    log(f"jaxflow calibrate: {campaign.path}: {n_slopes} slope{'s' * (n_slopes != 1)}, "
        f"{campaign.dataset.n_observations} observations, free {', '.join(names)}; compiling ...")
    r0, J0 = (np.asarray(a) for a in linearised(jnp.asarray(p0)))
    f0, g0 = r0 @ r0, 2.0 * J0.T @ r0  # the misfit and its gradient in physical units
    if not (np.isfinite(f0) and np.isfinite(g0).all()):
        raise _not_finite(misfit, "initial parameters", p0, r0, J0,
                          "the misfit" if not np.isfinite(f0) else "its gradient")
    initial = {"parameters": dict(zip(names, p0.tolist(), strict=True)), "misfit": float(f0),
               "gradient": dict(zip(names, g0.tolist(), strict=True))}
    log(f"jaxflow calibrate: initial misfit {float(f0):.6g} (after "
        f"{time.perf_counter() - start:.1f} s)")
    if resume:
        of = f" of start {len(runs) + 1}/{len(xs)}" if len(xs) > 1 else ""
        log(f"jaxflow calibrate: resumed at step {len(history)}{of}, misfit "
            f"{history[-1]['misfit']:.6g}" if history else
            f"jaxflow calibrate: resumed before the first step{of}")

    def physical(x):
        return np.asarray(misfit.to_physical(x))

    def fail(k, x_before, p, value, gnorm):
        at = physical(x_before) if not np.isfinite(p).all() else p
        r_at, J_at = ((np.asarray(a) for a in linearised(jnp.asarray(at)))
                      if np.isfinite(at).all() else (None, None))
        what = ("the misfit" if not math.isfinite(value) else "its gradient"
                if not math.isfinite(gnorm) else "the next L-BFGS point")
        raise _not_finite(misfit, f"step {k + 1}", at, r_at, J_at, what)

    first = len(runs)  # x, state and history above belong to this start
    for i in range(first, len(xs)):
        if i > first:
            x, state, history = xs[i], _init(opt, xs[i]), []
        if i == 0:
            point = {"step": 0, "misfit": float(f0), "parameters": initial["parameters"]}
        else:
            point = _misfit_at(misfit, linearised, physical(xs[i]), i)
        label = f"start {i + 1}/{len(xs)}  " if len(xs) > 1 else ""
        if label:
            log(f"jaxflow calibrate: start {i + 1}/{len(xs)} at " + ", ".join(
                f"{n} = {v:.6g}" for n, v in point["parameters"].items()))

        def save(x, state, done, history):
            if checkpoint and done % checkpoint_every == 0:
                _save_checkpoint(checkpoint, x, state, done, history, stamp,
                                 spent + time.perf_counter() - start, runs)

        timed = None
        if progress is not None:  # steps of the finished starts, then at most steps per start
            before = sum(len(run["history"]) for run in runs)
            at_most = before + campaign.steps * (len(xs) - i)

            def timed(line, k, before=before, at_most=at_most):
                return (f"{line}  [step {before + k} of at most {at_most}; "
                        f"{progress.tick(before + k, at_most)}]")

        x, state, converged = descend(
            step, physical, x, state, lambda x: _init(opt, x), names=names,
            steps=campaign.steps, tolerance=campaign.tolerance, history=history,
            previous=history[-1]["misfit"] if history else point["misfit"], log=log,
            label=label, save=save, fail=fail, progress=timed)
        runs.append({"start": i + 1, "from": point, "history": history,
                     "converged": converged})
        if checkpoint and i + 1 < len(xs):  # a kill from here resumes at the next start
            _save_checkpoint(checkpoint, xs[i + 1], _init(opt, xs[i + 1]), 0, [], stamp,
                             spent + time.perf_counter() - start, runs)

    ends = [{"start": run["start"], "converged": run["converged"],
             **best_visited(run["history"], run["from"])[0]} for run in runs]
    chosen = runs[min(range(len(runs)), key=lambda i: ends[i]["misfit"])]
    best, last = best_visited(chosen["history"], chosen["from"])
    history, converged = chosen["history"], chosen["converged"]
    p = np.array([best["parameters"][n] for n in names])
    r, J = (np.asarray(a) for a in linearised(jnp.asarray(p)))
    final = float(r @ r)
    if not (math.isfinite(final) and np.isfinite(J).all()):
        raise _not_finite(misfit, "the final parameters", p, r, J,
                          "the misfit" if not math.isfinite(final) else "its Jacobian")
    se, corr, null = uncertainty(J)
    n_obs = int(J.shape[0])
    dof = max(n_obs - len(names), 1)
    record = {
        "campaign": str(campaign.path), "dataset": campaign.dataset.name,
        "synthetic_data": campaign.dataset.synthetic, "rheology": campaign.rheology,
        "scheme": campaign.scheme, "nz": campaign.nz, "interface_window": campaign.interface_window,
        "parameters": dict(zip(names, p.tolist(), strict=True)),
        "units": {n: UNITS[n] for n in names},
        "initial": initial, "misfit": final, "steps": len(history), "converged": converged,
        "uncertainty": (dict(zip(names, se.tolist(), strict=True)) if se is not None
                        else {n: None for n in names}),
        "correlation": corr.tolist() if corr is not None else None,
        "unconstrained_direction": null,
        "n_observations": n_obs, "reduced_chi2": final / dof,
        "history": history, "wall_time_s": spent + time.perf_counter() - start,
        "misfit_definition": "sum over observations of ((model - data) / sigma)^2",
        "optimizer": "optax.lbfgs (zoom line search), bounds by sigmoid (log-sigmoid for nu)",
        "best": {"parameters": dict(zip(names, p.tolist(), strict=True)), "misfit": final,
                 "start": chosen["start"], "step": best["step"]},
        "final": {"parameters": last["parameters"], "misfit": last["misfit"],
                  "step": last["step"]},
        "starts": distinct_minima(misfit, ends),
        "seed": campaign.seed,
    }
    if campaign.grid_check:
        record["grid_check"] = grid_check(campaign, p, se, economical)
    record.update(diagnose(misfit, record, se, dof))
    record["provenance"] = provenance([campaign.path, *getattr(campaign.dataset, "files", ())])
    if json_path:
        write_json(json_path, record)
        if checkpoint and checkpoint.exists():
            checkpoint.unlink()
    return record


def grid_check(campaign, p, se, economical=True):
    """How far the best fit ``p`` moves on a grid twice as fine: {nz, shift, shift_in_sd}.

    The error bars of a fit say what the data's noise allows on the fit's own grid; they do not
    include the grid's error. One Gauss-Newton step from ``p`` on the misfit at 2 nz (its
    residuals r and Jacobian J at ``p``: shift = -(J^T J)^-1 J^T r) estimates where the refit
    there would land, for the cost of compiling and evaluating one Jacobian at 2 nz (four times the
    steps on twice the cells). The step stays in the box (:func:`bounded_step`): a parameter it
    would take past a bound is held there and named in ``held_on_bound`` (the coupled lower
    limit of mu2, delta + MU2_GAP_DEG, is not enforced). A shift of more than
    ``GRID_SHIFT_LIMIT`` sd in any parameter is a warning (:mod:`~jaxflow.calibrate.diagnose`):
    the grid, not the data, then limits the estimate. Tested against a refit at 2 nz
    (``tests/test_inference.py``).
    """
    fine = Misfit(dataclasses.replace(campaign, nz=2 * campaign.nz), economical=economical)
    r, J = (np.asarray(a) for a in jax.jit(fine.jacobian_physical)(jnp.asarray(p)))
    names = fine.names
    if not (np.isfinite(r).all() and np.isfinite(J).all()):
        raise _not_finite(fine, f"the grid check at nz = {2 * campaign.nz}", p, r, J,
                          "the misfit" if not np.isfinite(r).all() else "its Jacobian")
    shift, held = bounded_step(J, r, np.asarray(p, float), fine.low, fine.high)
    return {"nz": 2 * campaign.nz, "shift": dict(zip(names, shift.tolist(), strict=True)),
            "shift_in_sd": (dict(zip(names, (shift / np.asarray(se)).tolist(), strict=True))
                            if se is not None else None),
            "held_on_bound": [n for n, k in zip(names, held, strict=True) if k]}


def bounded_step(J, r, p, low, high):
    """(shift, held): the Gauss-Newton step -(J^T J)^-1 J^T r from ``p``, kept in the box [low,
    high]: a parameter the step would take past a bound is held on that bound and the others are
    solved again with it held (one pass per parameter at most), so that a fit on a bound is not
    shifted out of the box it was fitted in."""
    held = np.zeros(p.size, bool)
    shift = np.zeros(p.size)
    for _ in range(p.size):
        free = ~held
        if free.any():
            rest = r + J[:, held] @ shift[held]
            shift[free] = -np.linalg.lstsq(J[:, free], rest, rcond=None)[0]
        target = p + shift
        out = free & ((target < low) | (target > high))
        if not out.any():
            break
        shift[out] = np.clip(target[out], low[out], high[out]) - p[out]
        held |= out
    return shift, held


def _misfit_at(misfit, linearised, p, i):
    """The visited point {step 0, misfit, parameters} where start i begins."""
    r = np.asarray(linearised(jnp.asarray(p))[0])
    value = float(r @ r)
    if not math.isfinite(value):
        raise _not_finite(misfit, f"the point of start {i + 1}", p, r, None)
    return {"step": 0, "misfit": value, "parameters": dict(zip(misfit.names, p.tolist(),
                                                               strict=True))}


def _save_checkpoint(path, x, state, step, history, stamp, elapsed, runs=()):
    """runs: the starts finished before this one (their histories)."""
    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"leaf{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)}

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, x=np.asarray(x), step=step, history=json.dumps(history),
                     fingerprint=json.dumps(stamp), elapsed=float(elapsed),
                     starts=json.dumps(list(runs)), **arrays)
    atomic_write(path, write)


class _Foreign(Exception):
    """A checkpoint file that is not what jaxflow writes."""


def _load_checkpoint(path, template, names, stamp, max_steps, n_starts=1):
    """(x, state, step, history, elapsed [s], the finished starts) from ``path``; a one-line
    ValueError for a file that is not a checkpoint of this campaign (garbage, truncated, foreign,
    a folder, a digest that differs)."""
    shown = str(path) if str(path).isprintable() else repr(str(path))
    if not path.is_file() and path.exists():  # a FIFO would block np.load
        raise ValueError(f"--resume: {shown}: not a jaxflow checkpoint (not a regular file)")
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
            stored = {key: data[key] for key in data.files}
    except Exception as err:  # BadZipFile, IsADirectoryError, a pickle, an .npy, ...
        raise ValueError(f"--resume: {shown}: not a jaxflow checkpoint "
                         f"({type(err).__name__}: {_cut(err)})") from None
    try:
        theirs = json.loads(str(_scalar(stored, "fingerprint")))
        if not isinstance(theirs, dict):
            raise _Foreign("fingerprint is not a table")
    except (_Foreign, ValueError, TypeError) as err:
        raise ValueError(f"--resume: {shown}: not a checkpoint of this jaxflow (no digest of "
                         f"its campaign: {_cut(err)}); start again without --resume") from None
    changed = [k for k in sorted(set(stamp) | set(theirs)) if stamp.get(k) != theirs.get(k)]
    if changed:
        named = ", ".join(changed[:3]) + (", ..." if len(changed) > 3 else "")
        raise ValueError(f"--resume: {shown} belongs to another campaign: {named} changed since "
                         "it was written; start again without --resume (or give another --json)")
    try:
        return _checkpoint_contents(stored, template, names, max_steps, n_starts)
    except (_Foreign, ValueError, TypeError, KeyError, IndexError, AttributeError) as err:
        reason = _cut(err) if isinstance(err, _Foreign) else f"{type(err).__name__}: {_cut(err)}"
        raise ValueError(f"--resume: {shown}: not a valid jaxflow checkpoint ({reason})") from None


def _cut(err, limit=80):
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _scalar(stored, key):
    if key not in stored:
        raise _Foreign(f"no '{key}'")
    value = stored[key]
    if value.shape != ():
        raise _Foreign(f"'{key}' has shape {value.shape}")
    return value[()]


def _checkpoint_contents(stored, template, names, max_steps, n_starts):
    leaves, treedef = jax.tree_util.tree_flatten(template)
    expected = {"x", "step", "history", "fingerprint", "elapsed", "starts",
                *(f"leaf{i}" for i in range(len(leaves)))}
    if set(stored) | {"starts"} != expected:  # a checkpoint of one start may predate "starts"
        raise _Foreign(f"arrays {sorted(set(stored) ^ expected)[:4]} unexpected or missing")
    state_leaves = []
    for i, leaf in enumerate(leaves):
        s = stored[f"leaf{i}"]
        if s.shape != leaf.shape or s.dtype.kind not in "biuf":
            raise _Foreign(f"leaf{i} is {s.dtype}{list(s.shape)}, expected "
                           f"{leaf.dtype}{list(leaf.shape)}")
        state_leaves.append(jnp.asarray(s, dtype=leaf.dtype))
    x = stored["x"]
    if x.shape != (len(names),) or x.dtype.kind != "f" or not np.isfinite(x).all():
        raise _Foreign(f"x is {x.dtype}{list(x.shape)}, expected {len(names)} finite numbers")
    step = _scalar(stored, "step")
    elapsed = float(_scalar(stored, "elapsed"))
    if stored["step"].dtype.kind not in "iu" or not 0 <= int(step) <= max_steps:
        raise _Foreign(f"step = {step} is not an integer in [0, {max_steps}]")
    if not (math.isfinite(elapsed) and elapsed >= 0.0):
        raise _Foreign(f"elapsed = {elapsed}")
    history = json.loads(str(_scalar(stored, "history")))
    if not isinstance(history, list) or len(history) != int(step):
        raise _Foreign(f"a history of {len(history) if isinstance(history, list) else '?'} "
                       f"steps for step {step}")
    runs = json.loads(str(_scalar(stored, "starts"))) if "starts" in stored else []
    if not (isinstance(runs, list) and len(runs) < n_starts and all(
            isinstance(run, dict) and run.get("start") == i and isinstance(run.get("history"), list)
            and isinstance(run.get("from"), dict) and isinstance(run.get("converged"), bool)
            for i, run in enumerate(runs, start=1))):
        raise _Foreign(f"its finished starts are not {n_starts - 1} or fewer runs")
    _check_history(history, names)
    for run in runs:
        _check_history(run["history"], names)
    state = jax.tree_util.tree_unflatten(treedef, state_leaves)
    return jnp.asarray(x), state, int(step), history, elapsed, runs


def _check_history(history, names):
    for k, h in enumerate(history, start=1):
        ok = (isinstance(h, dict) and h.get("step") == k
              and isinstance(h.get("misfit"), float) and math.isfinite(h["misfit"])
              and isinstance(h.get("parameters"), dict))
        if not ok:
            raise _Foreign(f"history entry {k} is malformed")
        if list(h["parameters"]) != list(names):
            raise _Foreign(f"its parameters {list(h['parameters'])} are not {list(names)}")
