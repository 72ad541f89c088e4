"""The exact inviscid solution (eqs. 15-17) sampled on a plan's record times and grid."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxflow import analytic
from jaxflow.observables import cell_centres, lowest_interface
from jaxflow.solution import Solution


@functools.partial(jax.jit, static_argnames="plan")
def solve(scene, plan):
    """Exact solution; differentiable with respect to every scene leaf. Cost O(R + K nz)."""
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    t = jnp.arange(plan.n_records + 1, dtype=dtype) * (plan.dt * plan.record_every)
    Z = cell_centres(scene.h, plan.nz, dtype)
    ts = jnp.asarray(plan.snapshot_times, dtype=dtype)
    t_stop = analytic.stopping_time(scene)
    t_stop = jnp.where(t_stop <= plan.t_end, t_stop, jnp.inf)
    b = analytic.interface(scene, t)
    t_c, b_min = lowest_interface(t, b)  # b0 at t = 0 when S >= 0 (eq. 9: b never drops)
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
    )
