"""The projection scheme of section 4.2: explicit diffusion, then projection on U >= 0.

On the cell-centred grid Z_j = (j - 1/2) dZ (j = 1..nz) one step is eq. (29), written in the
conservative form of eq. (43) so that every rheology supplies only its face flux Phi_{j+1/2}:

    U^{n+1/2}_j = U^n_j - dt S + dt (Phi_{j+1/2} - Phi_{j-1/2}) / dZ,
    U^{n+1}_j = max(U^{n+1/2}_j, 0),

with the ghost values U_0 = -U_1 (no slip at the bed) and U_{nz+1} = U_nz (free surface, so the top
flux vanishes). For a constant viscosity Phi_{j+1/2} = nu (U_{j+1} - U_j)/dZ and this is exactly
eq. (29); the time step obeys the CFL condition (30), see :mod:`jaxflow.timegrid`. The interface is
reconstructed on the parabola of eq. (32) with C0 = S/nu (continuous form by default, see
:func:`jaxflow.observables.interface_position`; C0 is capped where the parabola is thinner than half
a cell, :func:`jaxflow.observables.resolved_curvature`, with the initial shear at the interface);
the stop is the first step whose
pre-projection maximum is <= 0, located inside the step by linear interpolation of max_j U.

Accuracy: first order in dt and second order in dZ for smooth solutions; with dt ~ dZ^2 the fitted
order in dZ is reported by the tests. The loop is a nested ``lax.scan`` (records of
``record_every`` steps), jitted with the plan static; it is differentiable in forward and reverse
mode with respect to every scene leaf (reverse mode stores the velocity at every step).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.observables import (
    INTERFACES,
    cell_centres,
    locate_crossing,
    lowest_interface,
    resolved_curvature,
)
from jaxflow.solution import Solution


def snapshot_slots(plan):
    """Static bookkeeping for U(Z) at plan.snapshot_times.

    Returns (slot_of_step, rows, weights): step n writes U^n into row slot_of_step[n] of a buffer
    (the last row is a scratch row); profile k is (1 - w_k) row[lo_k] + w_k row[hi_k].
    Step index N (the final state) is written after the loop into row ``final_row`` (or -1).
    """
    N, dt = plan.n_steps, plan.dt
    ts = np.asarray(plan.snapshot_times, dtype=float)
    lo = np.minimum(np.floor(ts / dt).astype(int), N - 1)
    w = np.clip(ts / dt - lo, 0.0, 1.0)
    needed = sorted(set(lo.tolist()) | set((lo + 1).tolist()))
    row = {n: r for r, n in enumerate(needed)}
    scratch = len(needed)
    slot_of_step = np.full(N, scratch, dtype=np.int32)
    for n in needed:
        if n < N:
            slot_of_step[n] = row[n]
    final_row = row.get(N, -1)
    rows_lo = np.array([row[n] for n in lo], dtype=np.int32)
    rows_hi = np.array([row[n + 1] for n in lo], dtype=np.int32)
    return slot_of_step, (rows_lo, rows_hi), w, scratch + 1, final_row


@functools.partial(jax.jit, static_argnames="plan")
def solve(scene, plan):
    """Run the projection scheme for ``plan.n_steps`` steps of ``plan.dt``; see the module doc."""
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    nz, dt, every = plan.nz, plan.dt, plan.record_every
    h = scene.h
    dz = h / nz
    Z = cell_centres(h, nz, dtype)
    depth = h - jnp.arange(nz + 1, dtype=dtype) * dz  # h - Z_{j+1/2}, faces j = 0..nz
    S = scene.source_term
    shear0 = scene.profile.interface_shear(scene.b0, h)

    def locate_interface(U, b_prev):
        """b from U with C0 at the previous interface's depth; b = 0 when S <= 0 (eq. 11)."""
        C0 = resolved_curvature(rheology.interface_curvature(scene, jnp.maximum(h - b_prev, dz)),
                                shear0, dz)
        flowing = S > 0.0
        b = interface(U, h, jnp.where(flowing, C0, 1.0))
        return jnp.where(flowing, b, 0.0)
    rheology = scene.rheology
    interface = INTERFACES[plan.interface]

    slot_of_step, (rows_lo, rows_hi), w, n_rows, final_row = snapshot_slots(plan)

    def step(carry, slot):
        U, n, t_stop, buf = carry
        ghost = jnp.concatenate([-U[:1], U, U[-1:]])
        phi = rheology.flux(jnp.diff(ghost) / dz, depth, scene)
        U_half = U + dt * (jnp.diff(phi) / dz - S)
        m0, m1 = jnp.max(U), jnp.max(U_half)
        stops = (m0 > 0.0) & (m1 <= 0.0) & jnp.isinf(t_stop)
        t_stop = jnp.where(stops, locate_crossing(n * dt, dt, m0, m1), t_stop)
        buf = buf.at[slot].set(U)
        return (jnp.maximum(U_half, 0.0), n + 1, t_stop, buf), None

    def record(carry, slots):
        state, b_prev = carry
        state, _ = jax.lax.scan(step, state, slots)
        b = locate_interface(state[0], b_prev)
        return (state, b), b

    U0 = scene.initial_velocity(Z)
    state = (U0, jnp.zeros((), dtype), jnp.full((), jnp.inf, dtype), jnp.zeros((n_rows, nz), dtype))
    xs = jnp.asarray(slot_of_step.reshape(plan.n_records, every))
    ((U_end, _, t_stop, buf), _), b = jax.lax.scan(record, (state, scene.b0), xs)
    if final_row >= 0:
        buf = buf.at[final_row].set(U_end)

    t = jnp.arange(plan.n_records + 1, dtype=dtype) * (dt * every)
    b = jnp.concatenate([scene.b0[None], b])  # the initial interface is given exactly
    t_c, b_min = lowest_interface(t, b)
    wk = jnp.asarray(w, dtype)[:, None]
    profiles = (1.0 - wk) * buf[rows_lo] + wk * buf[rows_hi]
    return Solution(
        t=t, b=b, t_stop=t_stop, t_c=t_c, b_min=b_min, Z=Z,
        snapshot_times=jnp.asarray(plan.snapshot_times, dtype), U=profiles,
        courant=2.0 * rheology.viscosity_bound(scene) * dt / dz**2, plan=plan,
    )
