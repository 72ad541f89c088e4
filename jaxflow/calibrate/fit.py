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

Uncertainty: Gauss-Newton. With J the Jacobian of the weighted residuals with respect to the
parameters in physical units (forward mode, one column per parameter), the covariance is
(J^T J)^{-1}, exact for a linear model and Gaussian errors whose sigmas are right; the reduced
chi-square is reported next to it. A singular J^T J means a combination of parameters the data do
not constrain: the record says so and gives the null direction.
"""

from __future__ import annotations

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
from jaxflow.calibrate.campaign import UNITS
from jaxflow.calibrate.model import Misfit

GRADIENT_TOLERANCE = 1e-10
BOUND_FRACTION = 1e-6  # a parameter within this fraction of its range from a bound is on it


def write_json(path, record):
    def dump(tmp):
        with open(tmp, "w") as f:
            json.dump(record, f, indent=1)
    atomic_write(path, dump)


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


def calibrate(campaign, *, json_path=None, resume=False, log=None, checkpoint_every=1,
              economical=True):
    """Fit ``campaign``; returns the JSON-ready record (and writes it to ``json_path``).

    economical: simulate each slope only as far as its data need (see
    :class:`~jaxflow.calibrate.model.Misfit`); False only to measure what that saves.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    start = time.perf_counter()
    misfit = Misfit(campaign, economical=economical)
    names = misfit.names
    p0 = misfit.initial()
    x0 = misfit.to_unconstrained(p0)

    opt = optax.lbfgs()
    # residuals and their Jacobian (one compiled program for every slope): the initial gradient,
    # the final misfit and the uncertainty
    linearised = jax.jit(misfit.jacobian_physical)

    @jax.jit
    def step(x, state):
        value, grad = optax.value_and_grad_from_state(misfit.objective)(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad,
                                    value_fn=misfit.objective)
        # the line search has already evaluated the misfit at the new point: reuse it
        value = optax.tree_utils.tree_get(state, "value")
        return optax.apply_updates(x, updates), state, value, grad

    log(f"jaxflow calibrate: {campaign.path}: {len(campaign.dataset.slopes)} slopes, "
        f"{campaign.dataset.n_observations} observations, free {', '.join(names)}; compiling ...")
    r0, J0 = (np.asarray(a) for a in linearised(jnp.asarray(p0)))
    f0, g0 = r0 @ r0, 2.0 * J0.T @ r0  # the misfit and its gradient in physical units
    initial = {"parameters": dict(zip(names, p0.tolist(), strict=True)), "misfit": float(f0),
               "gradient": dict(zip(names, g0.tolist(), strict=True))}
    log(f"jaxflow calibrate: initial misfit {float(f0):.6g} (after "
        f"{time.perf_counter() - start:.1f} s)")

    checkpoint = pathlib.Path(str(json_path) + ".checkpoint.npz") if json_path else None
    x, state, done, history = x0, opt.init(x0), 0, []
    if resume:
        if checkpoint is None or not checkpoint.exists():
            raise ValueError(f"--resume: no checkpoint {str(checkpoint)!r} to resume from")
        x, state, done, history = _load_checkpoint(checkpoint, state, names)
        log(f"jaxflow calibrate: resumed at step {done}, misfit {history[-1]['misfit']:.6g}")

    converged = False
    previous = history[-1]["misfit"] if history else float(f0)
    for k in range(done, campaign.steps):
        x, state, value, grad = step(x, state)
        value = float(value)
        p = np.asarray(misfit.to_physical(x))
        gnorm = float(jnp.linalg.norm(grad))
        history.append({"step": k + 1, "misfit": value,
                        "parameters": dict(zip(names, p.tolist(), strict=True))})
        shown = ", ".join(f"{n} = {v:.6g}" for n, v in zip(names, p, strict=True))
        log(f"step {k + 1:4d}/{campaign.steps}  misfit {value:.6g}  {shown}  |grad| {gnorm:.2e}")
        if checkpoint and (k + 1) % checkpoint_every == 0:
            _save_checkpoint(checkpoint, x, state, k + 1, history)
        change = abs(previous - value) / max(abs(previous), 1e-300)
        if (change < campaign.tolerance and k > 0) or gnorm < GRADIENT_TOLERANCE:
            # A parameter pinned on a bound has a vanishing gradient in x (the sigmoid is flat
            # there), where L-BFGS stalls even when the optimum is inside: check it once more
            # from the middle of that parameter's range.
            s = np.asarray(jax.nn.sigmoid(x))
            pinned = (s < BOUND_FRACTION) | (s > 1.0 - BOUND_FRACTION)
            if pinned.any() and not any("restart" in h for h in history):
                moved = [n for n, on in zip(names, pinned, strict=True) if on]
                history[-1]["restart"] = moved
                log(f"jaxflow calibrate: {', '.join(moved)} on a bound; restarting L-BFGS from "
                    "the middle of its range")
                x = jnp.where(jnp.asarray(pinned), 0.0, x)
                state, previous = opt.init(x), math.inf
                continue
            converged = True
            break
        previous = value

    p = np.asarray(misfit.to_physical(x)) if history else p0
    r, J = (np.asarray(a) for a in linearised(jnp.asarray(p)))
    final = float(r @ r)
    se, corr, null = uncertainty(J)
    n_obs = int(J.shape[0])
    dof = max(n_obs - len(names), 1)
    record = {
        "campaign": str(campaign.path), "dataset": campaign.dataset.name,
        "synthetic_data": campaign.dataset.synthetic, "rheology": campaign.rheology,
        "scheme": campaign.scheme, "nz": campaign.nz,
        "parameters": dict(zip(names, p.tolist(), strict=True)),
        "units": {n: UNITS[n] for n in names},
        "initial": initial, "misfit": final, "steps": len(history), "converged": converged,
        "uncertainty": (dict(zip(names, se.tolist(), strict=True)) if se is not None
                        else {n: None for n in names}),
        "correlation": corr.tolist() if corr is not None else None,
        "unconstrained_direction": null,
        "n_observations": n_obs, "reduced_chi2": final / dof,
        "history": history, "wall_time_s": time.perf_counter() - start,
        "misfit_definition": "sum over observations of ((model - data) / sigma)^2",
        "optimizer": "optax.lbfgs (zoom line search), bounds by sigmoid (log-sigmoid for nu)",
    }
    if json_path:
        write_json(json_path, record)
        if checkpoint and checkpoint.exists():
            checkpoint.unlink()
    return record


def _save_checkpoint(path, x, state, step, history):
    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"leaf{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)}

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, x=np.asarray(x), step=step, history=json.dumps(history), **arrays)
    atomic_write(path, write)


def _load_checkpoint(path, template, names):
    with np.load(path) as data:
        leaves, treedef = jax.tree_util.tree_flatten(template)
        stored = [data[f"leaf{i}"] for i in range(len(leaves))]
        state = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(s, dtype=leaf.dtype) for s, leaf in zip(stored, leaves,
                                                                           strict=True)])
        history = json.loads(str(data["history"]))
        if history and list(history[-1]["parameters"]) != list(names):
            raise ValueError(f"--resume: {path} belongs to a campaign with parameters "
                             f"{list(history[-1]['parameters'])}, not {list(names)}")
        return jnp.asarray(data["x"]), state, int(data["step"]), history
