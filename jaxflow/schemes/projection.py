"""The projection scheme of section 4.2: a diffusion step, then the projection on U >= 0.

On the cell-centred grid Z_j = (j - 1/2) dZ (j = 1..nz), with the ghost values U_0 = -U_1 (no slip
at the bed) and U_{nz+1} = U_nz (free surface, the top flux vanishes), a step is one of

* explicit (eq. 29, in the conservative form of eq. 43 so that every rheology supplies only its
  face flux Phi_{j+1/2}): U^{n+1/2}_j = U^n_j - dt S + dt (Phi_{j+1/2} - Phi_{j-1/2}) / dZ,
  U^{n+1} = max(U^{n+1/2}, 0), under the CFL condition (30);
* implicit (constant viscosity; the backward-Euler option mentioned in section 4.2): U^{n+1} is
  the exact solution of the discrete obstacle problem U >= 0, M U - f >= 0, U . (M U - f) = 0 with
  M = I - dt nu D2 (D2 the three-point Laplacian with the ghosts above) and f = U^n - dt S. M is a
  tridiagonal M-matrix, so the solution is unique and obeys the maximum principle for every dt;
  because U^n increases with Z its contact set {U = 0} is a bottom interval, for which the
  Brennan-Schwartz elimination (eliminate from the free surface down, then substitute upwards from
  the bed with the projection at every cell) is exact. Both sweeps are first-order recurrences,
  run as ``lax.associative_scan``: ``tests/test_implicit.py`` checks the complementarity conditions
  and a brute-force obstacle solver.

Both are written as a map U^n -> V^n with U^{n+1} = max(V^n, 0): V is U^{n+1/2} for the explicit
step and, for the implicit one, U^{n+1} where it is positive and min(f, 0) elsewhere, so that in
both cases max_j V^n <= 0 exactly when the layer is at rest after the step. The stop is the first
step with max U^n > 0 >= max V^n, located inside the step by linear interpolation (t_stop = 0
when no cell centre lies in the initial flowing layer, which is then thinner than half a cell).

The interface is reconstructed from U on the parabola of eq. (32), C0 = S/nu (continuous form by
default, :func:`jaxflow.observables.interface_position`, with C0 capped where the parabola is
thinner than half a cell, :func:`jaxflow.observables.resolved_curvature`). For a depth-dependent
C0 (mu(I)), C0 is taken at the interface depth recorded at the end of the previous block of steps.

The driver: the steps are grouped in blocks of ``plan.block`` steps, a ``lax.scan`` over blocks of
a ``lax.scan`` over steps. A block runs the bare step and keeps its K pre-projection profiles; the
observables (maxima for the stop, b at every record, U(Z) at the snapshot times) are then computed
for the whole block at once, which costs far less than per step. Once the layer has stopped, the
remaining blocks are skipped by a ``lax.cond``: U = 0 then stays 0 (S > 0) and b = h, so the
skipped outputs are exactly those a computed block would give. Each block is a ``jax.checkpoint``,
so reverse mode stores one profile per block rather than one per step and recomputes a block's
steps on the way back. Accuracy: first order in dt, second order in dZ for smooth solutions; the
fitted orders are in the tests and ``docs/validation.md``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.observables import (
    BATCHED_INTERFACES,
    cell_centres,
    locate_crossing,
    lowest_interface,
    resolved_curvature,
)
from jaxflow.solution import Solution


def snapshot_slots(plan):
    """Static bookkeeping for U(Z) at plan.snapshot_times.

    Returns (slot_of_step, (rows_lo, rows_hi), weights, n_rows, final_row): step n writes U^n
    into row slot_of_step[n] of a buffer (the last row is a scratch row); profile k is
    (1 - w_k) row[lo_k] + w_k row[hi_k]. U^N (the final state) goes into row ``final_row`` (or -1).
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


def explicit_step(nz, dt):
    """(prepare, step): U^n -> U^{n+1/2} of eq. (29)/(43), for any rheology.

    prepare(scene) gives the quantities a step needs besides U (dZ, and the depth h - Z of the
    faces); step(U, scene, aux) is one step.
    """
    def prepare(scene):
        dz = scene.h / nz
        return dz, scene.h - jnp.arange(nz + 1, dtype=dz.dtype) * dz

    def step(U, scene, aux):
        dz, depth = aux
        ghost = jnp.concatenate([-U[:1], U, U[-1:]])
        phi = scene.rheology.flux(jnp.diff(ghost) / dz, depth, scene)
        return U + dt * (jnp.diff(phi) / dz - scene.source_term)
    return prepare, step


def _linear_recurrence(a, c, reverse):
    """x_j = a_j x_{j-1} + c_j (x_{-1} = 0), or from the other end when ``reverse``."""
    def compose(first, second):
        a1, c1 = first
        a2, c2 = second
        return a2 * a1, a2 * c1 + c2
    return jax.lax.associative_scan(compose, (a, c), reverse=reverse)[1]


def _projected_recurrence(a, c):
    """x_j = max(a_j x_{j-1} + c_j, 0) with a_j >= 0 and a_0 = 0.

    Maps x -> max(m, a x + c) with a >= 0 are closed under composition, so the recurrence is an
    associative scan of (a, c, m) triples.
    """
    def compose(first, second):
        a1, c1, m1 = first
        a2, c2, m2 = second
        return a2 * a1, a2 * c1 + c2, jnp.maximum(m2, a2 * m1 + c2)
    _, C, M = jax.lax.associative_scan(compose, (a, c, jnp.zeros_like(c)))
    return jnp.maximum(C, M)


def implicit_pivots(r, nz, dtype):
    """Pivots d_j and multipliers alpha_j = r / d_j of the elimination from the free surface.

    M = I - r D2 with the ghosts of the module doc: row nz is (1 + r) U_nz - r U_{nz-1}, rows
    2..nz-1 are -r U_{j-1} + (1 + 2 r) U_j - r U_{j+1}, row 1 is (1 + 3 r) U_1 - r U_2. Eliminating
    U_{j+1} = alpha_{j+1} U_j + beta_{j+1} from the top gives d_j = diag_j - r alpha_{j+1}.
    alpha_1 is set to 0 (the bed row has no lower neighbour).
    """
    diag = jnp.full(nz, 1.0 + 2.0 * r, dtype).at[0].add(r).at[-1].add(-r)

    def down(alpha_above, dj):
        d = dj - r * alpha_above
        return r / d, d
    _, d = jax.lax.scan(down, jnp.zeros((), dtype), diag, reverse=True)
    alpha = (r / d).at[0].set(0.0)
    return d, alpha


def implicit_step(nz, dt):
    """(prepare, step) for the backward-Euler obstacle step of the module doc (constant nu)."""
    def prepare(scene):
        r = scene.rheology.nu * dt / (scene.h / nz) ** 2
        return (r, *implicit_pivots(r, nz, r.dtype))

    def step(U, scene, aux):
        r, d, alpha = aux
        f = U - dt * scene.source_term
        beta = _linear_recurrence(r / d, f / d, reverse=True)  # beta_j = (f_j + r beta_{j+1}) / d_j
        U_next = _projected_recurrence(alpha, beta)  # U_j = max(alpha_j U_{j-1} + beta_j, 0)
        return jnp.where(U_next > 0.0, U_next, jnp.minimum(f, 0.0))
    return prepare, step


@functools.partial(jax.jit, static_argnames="plan")
def solve(scene, plan):
    """Run the projection scheme for ``plan.n_steps`` steps of ``plan.dt``; see the module doc."""
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    nz, dt, every, K = plan.nz, plan.dt, plan.record_every, plan.block
    h = scene.h
    dz = h / nz
    Z = cell_centres(h, nz, dtype)
    S = scene.source_term
    shear0 = scene.profile.interface_shear(scene.b0, h)
    rheology = scene.rheology
    interface = BATCHED_INTERFACES[plan.interface]
    prepare, step = (implicit_step if plan.stepping == "implicit" else explicit_step)(nz, dt)
    aux = prepare(scene)

    def body(U, _):
        V = step(U, scene, aux)
        return jnp.maximum(V, 0.0), V

    def locate_interfaces(U, C0):
        """b of each row of U; b = 0 when S <= 0 (no static layer, eq. 11)."""
        flowing = S > 0.0
        return jnp.where(flowing, interface(U, h, jnp.where(flowing, C0, 1.0)), 0.0)

    slot_of_step, (rows_lo, rows_hi), w, n_rows, final_row = snapshot_slots(plan)
    n_blocks = plan.n_steps // K
    step_in_block = jnp.arange(K, dtype=dtype)

    @jax.checkpoint
    def run_block(carry, slots):
        U, m0, t_stop, b_prev, buf, i = carry
        U_end, V = jax.lax.scan(body, U, None, length=K)
        m1 = jnp.max(V, axis=1)
        m_before = jnp.concatenate([m0[None], jnp.maximum(m1[:-1], 0.0)])
        stops = (m_before > 0.0) & (m1 <= 0.0)
        k = jnp.argmax(stops)
        crossing = locate_crossing((i * K + step_in_block[k]) * dt, dt, m_before[k], m1[k])
        t_stop = jnp.where(jnp.isinf(t_stop) & jnp.any(stops), crossing, t_stop)

        def write(buf):  # U^n for the steps n of the block that a snapshot needs
            return buf.at[slots].set(jnp.concatenate([U[None], jnp.maximum(V[:-1], 0.0)]))
        buf = jax.lax.cond(jnp.any(slots < n_rows - 1), write, lambda buf: buf, buf)
        C0 = resolved_curvature(rheology.interface_curvature(scene, jnp.maximum(h - b_prev, dz)),
                                shear0, dz)
        b = locate_interfaces(jnp.maximum(V[every - 1::every], 0.0), C0)
        return (U_end, jnp.maximum(m1[-1], 0.0), t_stop, b[-1], buf, i + 1), b

    def skip_block(carry, slots):
        U, m0, t_stop, b_prev, buf, i = carry
        return (U, m0, t_stop, b_prev, buf, i + 1), jnp.full(K // every, h, dtype)

    def block(carry, slots):
        if not plan.stop_early:
            return run_block(carry, slots)
        return jax.lax.cond(jnp.isfinite(carry[2]), skip_block, run_block, carry, slots)

    U0 = scene.initial_velocity(Z)
    # A flowing layer thinner than half a cell leaves every sampled U^0 at 0: at rest from t = 0.
    at_rest = (jnp.max(U0) <= 0.0) & (S > 0.0)
    carry = (U0, jnp.max(U0), jnp.where(at_rest, 0.0, jnp.inf).astype(dtype), scene.b0,
             jnp.zeros((n_rows, nz), dtype), jnp.zeros((), dtype))
    xs = jnp.asarray(slot_of_step.reshape(n_blocks, K))
    (U_end, _, t_stop, _, buf, _), b = jax.lax.scan(block, carry, xs)
    if final_row >= 0:
        buf = buf.at[final_row].set(U_end)

    t = jnp.arange(plan.n_records + 1, dtype=dtype) * (dt * every)
    b = jnp.concatenate([scene.b0[None], b.reshape(-1)])  # the initial interface is given exactly
    t_c, b_min = lowest_interface(t, b)
    wk = jnp.asarray(w, dtype)[:, None]
    profiles = (1.0 - wk) * buf[rows_lo] + wk * buf[rows_hi]
    return Solution(
        t=t, b=b, t_stop=t_stop, t_c=t_c, b_min=b_min, Z=Z,
        snapshot_times=jnp.asarray(plan.snapshot_times, dtype), U=profiles,
        courant=2.0 * rheology.viscosity_bound(scene) * dt / dz**2, plan=plan,
    )
