"""The exact inviscid solution (eqs. 15-17, and (A1)-(A5) of :mod:`jaxflow.analytic` for a source
that varies in time or depth) sampled on a plan's record times and grid."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from jaxflow import analytic, validation
from jaxflow.observables import Block, cell_centres, requests
from jaxflow.solution import Solution
from jaxflow.timegrid import Plan

STEPPINGS = ("explicit",)  # none: no time steps; the common setting is accepted and ignored
RECORDS = 1000  # samples of the exact b(t)


def refusal(scene):
    """Why the exact solution does not apply to ``scene`` (None if it does)."""
    if not scene.rheology.inviscid:
        return (f"scheme = 'analytic' needs an inviscid scene (nu = 0); got rheology "
                f"'{scene.rheology.name}'")
    return None


def check_plan(scene, plan):
    """Refuse a viscous scene on an analytic plan; a traced nu (an inviscid plan
    differentiated with respect to nu) is let through."""
    r = scene.rheology
    nu = getattr(r, "nu", None)
    if r.inviscid or (nu is not None and not validation.is_concrete(nu)):
        return
    shown = f"nu = {float(nu):g} m^2/s" if nu is not None else f"rheology '{r.name}'"
    raise ValueError(f"plan.scheme = 'analytic' was made for an inviscid scene; this one has "
                     f"{shown} (plan again with jaxflow.plan)")


def make_plan(scene, s):
    """RECORDS samples of b(t) on [0, t_end] (a multiple of record_every)."""
    n_steps = s.record_every * math.ceil(RECORDS / s.record_every)
    return Plan(scheme=s.scheme, reason=s.reason, nz=s.nz, n_steps=n_steps, dt=s.t_end / n_steps,
                record_every=s.record_every, snapshot_times=s.snapshot_times, dtype=s.dtype,
                courant=0.0, interface="exact", t_end=s.t_end, stepping=s.stepping,
                block=s.record_every, sample_times=s.sample_times, observe=s.observe)


@functools.partial(jax.jit, static_argnames="plan")
def solve(scene, plan):
    """Exact solution; differentiable with respect to every scene leaf, the source's included.

    Cost O(R + K nz) for a constant source; a source that varies in time adds bisections over the
    P pieces on which S is monotone (O(P (R + K nz)) per halving). Raises ValueError for a source
    the exact solution does not cover (:func:`jaxflow.analytic.check_source`).
    """
    analytic.check_source(scene)
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    t = jnp.arange(plan.n_records + 1, dtype=dtype) * (plan.dt * plan.record_every)
    Z = cell_centres(scene.h, plan.nz, dtype)
    horizon = max(plan.t_end, plan.n_records * plan.dt * plan.record_every)
    t_stop = analytic.stopping_time(scene, horizon=horizon)
    t_stop = jnp.where(t_stop <= plan.t_end, t_stop, jnp.inf)
    b = analytic.interface(scene, t)

    def exact_block(times):  # the exact state at the times, for the plan's observations
        times = jnp.asarray(times, dtype=dtype)
        if times.size == 0:
            return Block(U=jnp.zeros((0, plan.nz), dtype), C0=times, b=times, locate=None)
        U = analytic.velocity(scene, times[:, None], Z[None, :])
        return Block(U=U, C0=jnp.ones_like(times), b=analytic.interface(scene, times),
                     locate=None)

    observed = {r.field: r.combine(r.of_block(exact_block(r.nodes())), scene)
                for r in requests(plan)}
    # b_min = 0 where a phase of S < 0 erodes the whole bed
    return Solution.build(plan, t=t, b=b, t_stop=t_stop, Z=Z, U=None,
                          courant=jnp.zeros((), dtype), observed=observed)
