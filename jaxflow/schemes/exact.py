"""The exact inviscid solution (eqs. 15-17, and (A1)-(A5) of :mod:`jaxflow.analytic` for a source
that varies in time or depth) sampled on a plan's record times and grid."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxflow import analytic
from jaxflow.observables import cell_centres, lowest_interface
from jaxflow.solution import Solution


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
    ts = jnp.asarray(plan.snapshot_times, dtype=dtype)
    horizon = max(plan.t_end, plan.n_records * plan.dt * plan.record_every)
    t_stop = analytic.stopping_time(scene, horizon=horizon)
    t_stop = jnp.where(t_stop <= plan.t_end, t_stop, jnp.inf)
    b = analytic.interface(scene, t)
    t_c, b_min = lowest_interface(t, b)  # b_min = 0 where a phase of S < 0 erodes the whole bed
    samples = {}
    if getattr(plan, "sample_times", ()):
        sample_times = jnp.asarray(plan.sample_times, dtype=dtype)
        samples = dict(sample_times=sample_times, sample_b=analytic.interface(scene, sample_times))
    return Solution(
        t=t,
        b=b,
        t_stop=t_stop,
        t_c=t_c,
        b_min=b_min,
        Z=Z,
        snapshot_times=ts,
        U=analytic.velocity(scene, ts[:, None], Z[None, :]),
        snapshot_b=analytic.interface(scene, ts),
        courant=jnp.zeros((), dtype),
        plan=plan,
        **samples,
    )
