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
a ``lax.scan`` over steps. A block where an observable is needed within it (b recorded inside the
block, a snapshot) keeps its K pre-projection profiles and computes the observables for the whole
block at once, which costs far less than per step; any other block keeps only its last profile,
records b there, and is run again in full only if the layer stopped inside it, to locate the stop.
Snapshot profiles are written into their buffer outside the conditionals, so that it is updated in
place. Once the layer has stopped, the remaining blocks are skipped by a ``lax.cond``: U = 0 then
stays 0 (S > 0) and b = h, so the skipped outputs are exactly those a computed block would give.
Each block is a ``jax.checkpoint``, so reverse mode stores one profile per block rather than one
per step and recomputes a block's steps on the way back.

Derivatives: ``jax.grad``/``jax.jvp`` work through :func:`solve` as through any JAX code.
:func:`solve_jvp` gives the derivatives along P directions in parameter space in one run, the P
derivative profiles riding as rows 1..P of the same array as U through each step (one fused
stencil for all rows; ``jax.jacfwd`` runs them as separate, slower kernels); the calibration uses
it. Accuracy: first order in dt, second order in dZ for smooth solutions; the fitted orders are in
the tests and ``docs/validation.md``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow._pytree import along
from jaxflow.observables import (
    BATCHED_INTERFACES,
    cell_centres,
    locate_crossing,
    lowest_interface,
    resolved_curvature,
)
from jaxflow.solution import Solution


def snapshot_slots(plan):
    """Static bookkeeping for the profiles U^n at plan.snapshot_times.

    Returns ((positions, targets), (rows_lo, rows_hi), weights, n_rows, initial_row). Block j
    hands on the profiles after its steps positions[j] (in-block indices, shape (n_blocks, S)) to
    the rows targets[j] of a buffer of n_rows rows; the last row is a scratch row taking what no
    snapshot needs. U^0 goes into row ``initial_row`` (or none, -1). The quantity at snapshot k is
    (1 - w_k) row[lo_k] + w_k row[hi_k], linear in time between the two steps around t_k.
    """
    N, dt, K = plan.n_steps, plan.dt, plan.block
    ts = np.asarray(plan.snapshot_times, dtype=float)
    lo = np.minimum(np.floor(ts / dt).astype(int), N - 1)
    w = np.clip(ts / dt - lo, 0.0, 1.0)
    needed = sorted(set(lo.tolist()) | set((lo + 1).tolist()))
    row = {n: r for r, n in enumerate(needed)}
    scratch = len(needed)
    per_block = {}  # U^n is the profile after step n - 1, in block (n - 1) // K
    for n in needed:
        if n >= 1:
            per_block.setdefault((n - 1) // K, []).append(n)
    S = max([1, *(len(v) for v in per_block.values())])
    positions = np.zeros((N // K, S), dtype=np.int32)
    targets = np.full((N // K, S), scratch, dtype=np.int32)
    for j, steps in per_block.items():
        positions[j, :len(steps)] = [(n - 1) % K for n in steps]
        targets[j, :len(steps)] = [row[n] for n in steps]
    rows_lo = np.array([row[n] for n in lo], dtype=np.int32)
    rows_hi = np.array([row[n + 1] for n in lo], dtype=np.int32)
    return (positions, targets), (rows_lo, rows_hi), w, scratch + 1, row.get(0, -1)


def explicit_step(nz, dt):
    """(prepare, step): U^n -> U^{n+1/2} of eq. (29)/(43), for any rheology.

    prepare(scene) gives the quantities a step needs besides U (dZ, and the depth h - Z of the
    faces). step(X, scene, aux, tangents) advances the rows of X (1 + P, nz): U^n in row 0 and, when
    ``tangents`` = (scene derivatives, aux derivatives) along P directions is given, the P
    derivatives of U^n below it. The step is affine in U but for the flux, so every row goes
    through the same stencil, in one fused expression, with the flux linearised about row 0. h is
    held fixed (the derivatives of dZ and of the depth are not used; no campaign frees h). Row 0
    alone runs as a one-dimensional array, which XLA compiles to a faster loop than a (1, nz) one.
    """
    def prepare(scene):
        dz = scene.h / nz
        return dz, scene.h - jnp.arange(nz + 1, dtype=dz.dtype) * dz

    def step(X, scene, aux, tangents=None):
        dz, depth = aux
        if tangents is None:
            U = X[0]
            ghost = jnp.concatenate([-U[:1], U, U[-1:]])
            phi = scene.rheology.flux(jnp.diff(ghost) / dz, depth, scene)
            return (U + dt * (jnp.diff(phi) / dz - scene.source_term))[None]
        ghost = jnp.concatenate([-X[:, :1], X, X[:, -1:]], axis=1)
        G = jnp.diff(ghost, axis=1) / dz

        def flux_and_source(G0, scene):
            return scene.rheology.flux(G0, depth, scene), scene.source_term
        (phi, S), dots = along(flux_and_source, (G[0], scene), (G[1:], tangents[0]))
        phi = jnp.concatenate([phi[None], dots[0]])
        S = jnp.concatenate([S[None], dots[1]])
        return X + dt * (jnp.diff(phi, axis=1) / dz - S[:, None])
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
    """(prepare, step) for the backward-Euler obstacle step of the module doc (constant nu).

    step(X, scene, aux, tangents) as for :func:`explicit_step`; the derivative rows are those of
    ``jax.jvp`` of the step of row 0.
    """
    def prepare(scene):
        r = scene.rheology.nu * dt / (scene.h / nz) ** 2
        return (r, *implicit_pivots(r, nz, r.dtype))

    def one(U, scene, aux):
        r, d, alpha = aux
        f = U - dt * scene.source_term
        beta = _linear_recurrence(r / d, f / d, reverse=True)  # beta_j = (f_j + r beta_{j+1}) / d_j
        U_next = _projected_recurrence(alpha, beta)  # U_j = max(alpha_j U_{j-1} + beta_j, 0)
        return jnp.where(U_next > 0.0, U_next, jnp.minimum(f, 0.0))

    def step(X, scene, aux, tangents=None):
        V, dots = along(one, (X[0], scene, aux), None if tangents is None else (X[1:], *tangents))
        return V[None] if dots is None else jnp.concatenate([V[None], dots])
    return prepare, step


@functools.partial(jax.jit, static_argnames="plan")
def solve(scene, plan):
    """Run the projection scheme for ``plan.n_steps`` steps of ``plan.dt``; see the module doc."""
    return _run(scene, None, plan)[0]


@functools.partial(jax.jit, static_argnames="plan")
def solve_jvp(scene, tangents, plan):
    """:func:`solve` and its derivatives along P directions in parameter space, in forward mode.

    tangents: a Scene whose leaves carry a leading axis P, the derivatives of the scene's leaves
    along each direction (h is held fixed: its derivatives must be zero). Returns (Solution, a
    Solution of derivatives with a leading axis P). Equal to ``jax.jvp`` of :func:`solve` along
    each direction, but the derivatives ride in the same arrays as U through the steps.
    """
    return _run(scene, tangents, plan)


def _run(scene, tangents, plan):
    dtype = jnp.dtype(plan.dtype)
    cast = functools.partial(jax.tree_util.tree_map, lambda x: jnp.asarray(x, dtype))
    scene = cast(scene)
    dscene = None if tangents is None else (cast(tangents),)
    nz, dt, every, K = plan.nz, plan.dt, plan.record_every, plan.block
    interface = BATCHED_INTERFACES[plan.interface]
    prepare, step = (implicit_step if plan.stepping == "implicit" else explicit_step)(nz, dt)
    aux, daux = along(prepare, (scene,), dscene)
    step_tangents = None if tangents is None else (dscene[0], daux)

    def body(X, _):
        V = step(X, scene, aux, step_tangents)
        return jnp.where(V[:1] > 0.0, V, 0.0), V

    def locate_interfaces(U, C0, scene):
        """b of each row of U; b = 0 when S <= 0 (no static layer, eq. 11)."""
        flowing = scene.source_term > 0.0
        return jnp.where(flowing, interface(U, scene.h, jnp.where(flowing, C0, 1.0)), 0.0)

    (positions, targets), (rows_lo, rows_hi), w, n_rows, initial_row = snapshot_slots(plan)
    n_blocks, n_write = positions.shape
    step_in_block = jnp.arange(K, dtype=dtype)

    def curvature(scene, b_prev):
        """C0 of the block, at the interface recorded at the end of the previous block."""
        h = scene.h
        dz = h / nz
        shear0 = scene.profile.interface_shear(scene.b0, h)
        return resolved_curvature(
            scene.rheology.interface_curvature(scene, jnp.maximum(h - b_prev, dz)), shear0, dz)

    def observe(state, V, scene, i, where):
        """The block's stop, b records and the profiles after its steps ``where`` (for the
        snapshots, with the block's C0), from its K profiles V before the projection."""
        m0, t_stop, b_prev = state
        m1 = jnp.max(jax.lax.stop_gradient(V), axis=1)  # to find the stop; its derivative is
        m_before = jnp.concatenate([m0[None], jnp.maximum(m1[:-1], 0.0)])  # that of the maxima
        stops = (m_before > 0.0) & (m1 <= 0.0)  # of the two profiles around it, taken below
        k = jnp.argmax(stops)
        before = jnp.where(k > 0, jnp.maximum(jnp.max(V[jnp.maximum(k - 1, 0)]), 0.0), m0)
        crossing = locate_crossing((i * K + step_in_block[k]) * dt, dt, before, jnp.max(V[k]))
        t_stop = jnp.where(jnp.isinf(t_stop) & jnp.any(stops), crossing, t_stop)
        C0 = curvature(scene, b_prev)
        b = locate_interfaces(jnp.maximum(V[every - 1::every], 0.0), C0, scene)
        return ((jnp.maximum(jnp.max(V[-1]), 0.0), t_stop, b[-1]),
                (b, jnp.maximum(V[where], 0.0), C0))

    def observe_end(state, U_end, scene):
        """:func:`observe` for a block without a stop or a snapshot, recording b at its end only."""
        m0, t_stop, b_prev = state
        C0 = curvature(scene, b_prev)
        b = locate_interfaces(U_end[None], C0, scene)
        return (jnp.max(U_end), t_stop, b[-1]), (b, jnp.zeros((n_write, nz), dtype), C0)

    def full_block(carry, where):
        X, state, dstate, i = carry
        X_end, V = jax.lax.scan(body, X, None, length=K)
        (state, out), dots = along(
            lambda state, V, scene: observe(state, V, scene, i, where), (state, V[:, 0], scene),
            None if tangents is None else (dstate, jnp.moveaxis(V[:, 1:], 1, 0), dscene[0]))
        dstate, dout = (None, None) if dots is None else dots
        return (X_end, state, dstate, i + 1), (out, dout)

    def quiet_block(carry, where, X_end):
        """A block without a snapshot, a record inside it or the stop: its last profile alone."""
        _, state, dstate, i = carry
        (state, out), dots = along(observe_end, (state, X_end[0], scene),
                                   None if tangents is None else (dstate, X_end[1:], dscene[0]))
        dstate, dout = (None, None) if dots is None else dots
        return (X_end, state, dstate, i + 1), (out, dout)

    @jax.checkpoint
    def run_block(carry, where, snapshot):
        """One block of K steps: the observables of every step are formed only where needed (b
        recorded within the block, a snapshot, the stop). Otherwise the steps keep only the last
        profile; a block where the layer turns out to have stopped is run again in full."""
        if every < K:
            return full_block(carry, where)
        X, state = carry[:2]
        X_end = jax.lax.cond(snapshot, lambda X: X, lambda X: jax.lax.scan(
            lambda X, _: (body(X, _)[0], None), X, None, length=K)[0], X)
        stopped = (state[0] > 0.0) & (jnp.max(X_end[0]) <= 0.0)
        return jax.lax.cond(snapshot | stopped, lambda carry, where, _: full_block(carry, where),
                            quiet_block, carry, where, X_end)

    def skip_block(carry, where, snapshot):
        """A block after the stop: U = 0, so b = h and the profiles are 0 (b = h for any C0)."""
        X, state, dstate, i = carry
        out = (jnp.full(K // every, scene.h, dtype), jnp.zeros((n_write, nz), dtype),
               jnp.ones((), dtype))
        dout = None if tangents is None else jax.tree_util.tree_map(
            lambda x: jnp.zeros((X.shape[0] - 1, *x.shape), dtype), out)
        return (X, state, dstate, i + 1), (out, dout)

    def block(carry, xs):
        carry, buf, dbuf = carry
        where, rows, snapshot = xs
        if plan.stop_early:
            carry, (out, dout) = jax.lax.cond(jnp.isfinite(carry[1][1]), skip_block, run_block,
                                              carry, where, snapshot)
        else:
            carry, (out, dout) = run_block(carry, where, snapshot)
        b, profiles, C0 = out

        def write(bufs):  # outside the conditionals above, so that the buffer is updated in place
            (U, curvatures), dbuf = bufs
            if dout is not None:
                dbuf = (dbuf[0].at[:, rows].set(dout[1]), dbuf[1].at[:, rows].set(dout[2][:, None]))
            return (U.at[rows].set(profiles), curvatures.at[rows].set(C0)), dbuf
        buf, dbuf = jax.lax.cond(snapshot, write, lambda bufs: bufs, (buf, dbuf))
        return (carry, buf, dbuf), (b, None if dout is None else dout[0])

    def start(scene):
        U0 = scene.initial_velocity(cell_centres(scene.h, nz, dtype))
        # A flowing layer thinner than half a cell leaves every sampled U^0 at 0: at rest from
        # t = 0. Rows never written are steps skipped after the stop: U = 0 there.
        at_rest = (jnp.max(U0) <= 0.0) & (scene.source_term > 0.0)
        rows = jnp.zeros((n_rows, nz), dtype)
        if initial_row >= 0:
            rows = rows.at[initial_row].set(U0)
        return U0, (jnp.max(U0), jnp.where(at_rest, 0.0, jnp.inf).astype(dtype), scene.b0), (
            rows, jnp.ones(n_rows, dtype))

    (U0, state, buf), dots = along(start, (scene,), dscene)
    X = U0[None] if dots is None else jnp.concatenate([U0[None], dots[0]])
    dstate, dbuf = (None, None) if dots is None else dots[1:]
    carry = ((X, state, dstate, jnp.zeros((), dtype)), buf, dbuf)
    snapshot = np.any(targets < n_rows - 1, axis=1)  # the blocks a snapshot needs
    xs = (jnp.asarray(positions), jnp.asarray(targets), jnp.asarray(snapshot))
    ((_, state, dstate, _), buf, dbuf), (b, db) = jax.lax.scan(block, carry, xs)

    def finish(t_stop, buf, b, scene):
        rows, curvatures = buf
        h = scene.h
        t = jnp.arange(plan.n_records + 1, dtype=dtype) * (dt * every)
        b = jnp.concatenate([scene.b0[None], b.reshape(-1)])  # the initial interface is exact
        t_c, b_min = lowest_interface(t, b)
        b_rows = jax.vmap(lambda U, C0: locate_interfaces(U[None], C0, scene)[0])(rows, curvatures)
        if initial_row >= 0:
            b_rows = b_rows.at[initial_row].set(scene.b0)
        wk = jnp.asarray(w, dtype)
        return Solution(
            t=t, b=b, t_stop=t_stop, t_c=t_c, b_min=b_min, Z=cell_centres(h, nz, dtype),
            snapshot_times=jnp.asarray(plan.snapshot_times, dtype),
            U=(1.0 - wk[:, None]) * rows[rows_lo] + wk[:, None] * rows[rows_hi],
            snapshot_b=(1.0 - wk) * b_rows[rows_lo] + wk * b_rows[rows_hi],
            courant=2.0 * scene.rheology.viscosity_bound(scene) * dt / (h / nz) ** 2, plan=plan)
    return along(finish, (state[1], buf, b, scene), None if tangents is None else (
        dstate[1], dbuf, jnp.moveaxis(db, 1, 0), dscene[0]))
