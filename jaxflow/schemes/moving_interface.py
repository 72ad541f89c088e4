"""The moving-interface scheme of section 4.1: the layer (b, h) mapped onto Y in (0, 1).

With Z = b + (h - b) Y (eq. 19), eq. (3) becomes eq. (20): an advection term -b' (1 - Y)/(h - b)
dU/dY appears, the diffusion is scaled by 1/(h - b)^2, and the interface conditions (4a), (4b) sit
at Y = 0. On the cell-centred grid Y_j = (j - 1/2) dY, j = 1..nY, one step is eq. (22): implicit
diffusion, explicit advection upwinded by the sign of b'^{n+1/2} (eq. 23), ghost values
U_0 = -U_1 (eq. 24a) and U_{nY+1} = U_nY (eq. 24c). The remaining condition (24b), which with
(24a) reads U_1^{n+1} = 0, fixes b^{n+1}.

Since U^{n+1} depends linearly on b'^{n+1/2} on each side of b'^{n+1/2} = 0 (the construction of
Figure 8), b^{n+1} follows from solves at b^{n+1} = b^n and at one end of [0, h]: at h when
U_1(b^n) < 0, at 0 otherwise; b^{n+1} is the root of the linear interpolant and U^{n+1} the same
interpolation of the two solutions. jaxflow does the three candidate solves as one tridiagonal
solve with three right-hand sides, then picks the branch: the same arithmetic, batched.

Time step: dt^n = min(dt_max, cfl dY (h - b^n) / |b'^{n-1/2}|) (eq. 25 with the previous interface
speed; dt^0 = dt_max, 1e-4 s by default as in the paper).

Ends, documented behaviour:

* the stop: as b -> h the CFL step (25) shrinks with the remaining thickness h - b, so b would
  approach h geometrically, in ever smaller steps. Once h - b is below one cell of the full layer,
  h / nY, the run is finished at the current interface speed: t_stop = t^n + min((h - b^n)/b'^n,
  dt^n), an error of the order of one cell, like the scheme itself (a layer that starts thinner
  than a cell, with no interface speed yet, takes the maximum-principle time max U / S). It also
  ends when even b^{n+1} = h leaves U_1 < 0 (the rest of the layer comes to rest within the step):
  t_stop is then t^n plus the time for the largest velocity to reach 0 at the rate S (the
  maximum-principle bound of :mod:`jaxflow.timegrid`), at most one step.
* the bed: if the root falls below 0 the interface is set on the bed, b = 0 (Figure 10c). There
  only the no-slip condition (24a) is kept, and (24b) is dropped, until a solve with b fixed at 0
  gives U_1 < 0 again, when the interface lifts off.

The loop is a jitted ``lax.while_loop``: fast, but not differentiable (use the projection scheme for
gradients). Outputs are numpy arrays, one sample of b per time step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.lax.linalg import tridiagonal_solve

from jaxflow.observables import cell_centres, lowest_interface
from jaxflow.solution import Solution


def _profile_on_z(U, b, h, z):
    """U on the fixed cell centres z of [0, h], from the mapped cells (0 below b, 0 at Y = 0)."""
    nY = U.shape[0]
    Yn = (jnp.arange(nY, dtype=U.dtype) + 0.5) / nY
    Y_nodes = jnp.concatenate([jnp.zeros(1, U.dtype), Yn, jnp.ones(1, U.dtype)])
    U_nodes = jnp.concatenate([jnp.zeros(1, U.dtype), U, U[-1:]])
    thick = h - b
    Y = (z - b) / jnp.where(thick > 0.0, thick, 1.0)
    return jnp.where((Y > 0.0) & (thick > 0.0), jnp.interp(Y, Y_nodes, U_nodes), 0.0)


@functools.partial(jax.jit, static_argnames=("plan",))
def _run(scene, plan):
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    nY, dt_max, cfl, max_steps = plan.nz, plan.dt, plan.courant, plan.n_steps
    t_end = plan.t_end
    h, b0, S, nu = scene.h, scene.b0, scene.source_term, scene.rheology.nu
    dY = 1.0 / nY
    Y = (jnp.arange(nY, dtype=dtype) + 0.5) * dY
    z = cell_centres(h, plan.nz, dtype)
    snaps_t = jnp.asarray(plan.snapshot_times, dtype)
    K = snaps_t.shape[0]

    def step(state):
        n, t, b, U, bdot_prev, t_stop, snaps, done_snap, ts, bs, cfl_max = state
        L = h - b
        speed = jnp.abs(bdot_prev)
        dt_cfl = cfl * dY * L / jnp.where(speed > 0.0, speed, 1.0)
        dt = jnp.minimum(jnp.where(speed > 0.0, jnp.minimum(dt_max, dt_cfl), dt_max), t_end - t)
        k = nu * dt / (L * dY) ** 2
        d = (1.0 + 2.0 * k) * jnp.ones(nY, dtype)
        d = d.at[0].add(k).at[-1].add(-k)  # ghosts (24a) U_0 = -U_1 and (24c) U_{nY+1} = U_nY
        off = -k * jnp.ones(nY, dtype)
        dl, du = off.at[0].set(0.0), off.at[-1].set(0.0)
        ghost = jnp.concatenate([-U[:1], U, U[-1:]])
        D_minus = (ghost[1:-1] - ghost[:-2]) / dY  # eq. (23), b' <= 0
        D_plus = (ghost[2:] - ghost[1:-1]) / dY  # eq. (23), b' >= 0
        adv = dt * (1.0 - Y) / L
        r0 = U - dt * S
        bdot_up, bdot_down = (h - b) / dt, (0.0 - b) / dt
        rhs = jnp.stack([r0, r0 + adv * bdot_up * D_plus, r0 + adv * bdot_down * D_minus], axis=1)
        sol = tridiagonal_solve(dl, d, du, rhs)
        U_here, U_top, U_bed = sol[:, 0], sol[:, 1], sol[:, 2]
        p = U_here[0]
        up = p < 0.0
        # Root of U_1(b^{n+1}) = 0 on the chosen branch (Figure 8), as a fraction of the way.
        q_end = jnp.where(up, U_top[0], U_bed[0])
        reaches = jnp.where(up, q_end > 0.0, q_end < 0.0)
        denom = p - q_end
        frac = jnp.where(reaches, p / jnp.where(denom != 0.0, denom, 1.0), 1.0)
        U_end = jnp.where(up, U_top, U_bed)
        U_new = U_here + frac * (U_end - U_here)
        b_end = jnp.where(up, h, 0.0)
        b_new = b + frac * (b_end - b)
        thin = L <= h * dY  # finish at the current interface speed (see the module docstring)
        at_rest = up & ~reaches
        stopping = thin | at_rest
        t_rest = t + jnp.minimum(dt, jnp.max(U) / S)
        rising = bdot_prev > 0.0
        t_thin = jnp.where(rising, t + jnp.minimum(L / jnp.where(rising, bdot_prev, 1.0), dt),
                           t + jnp.max(U) / S)  # no interface speed yet: the top decelerates at S
        t_rest = jnp.where(thin, t_thin, t_rest)
        t_new = t + dt
        b_new = jnp.where(stopping, h, b_new)
        U_new = jnp.where(stopping, 0.0, U_new)
        t_stop = jnp.where(stopping, t_rest, t_stop)
        bdot = (b_new - b) / dt
        cfl_max = jnp.maximum(cfl_max, jnp.where(stopping, 0.0, dt * jnp.abs(bdot) / (L * dY)))

        # U(Z) at snapshot times inside [t, t_new): linear in time between the two profiles.
        inside = (snaps_t >= t) & (snaps_t < t_new) & ~done_snap
        def record(snaps):
            prof0 = _profile_on_z(U, b, h, z)
            prof1 = _profile_on_z(U_new, b_new, h, z)
            w = ((snaps_t - t) / dt)[:, None]
            return jnp.where(inside[:, None], prof0[None, :] + w * (prof1 - prof0)[None, :], snaps)
        snaps = jax.lax.cond(jnp.any(inside), record, lambda s: s, snaps)
        done_snap = done_snap | inside
        ts = ts.at[n + 1].set(jnp.where(stopping, t_stop, t_new))
        bs = bs.at[n + 1].set(b_new)
        return (n + 1, t_new, b_new, U_new, bdot, t_stop, snaps, done_snap, ts, bs, cfl_max)

    def going(state):
        n, t, _, _, _, t_stop, *_ = state
        return (n < max_steps) & (t < t_end) & jnp.isinf(t_stop)

    U0 = scene.initial_velocity(b0 + (h - b0) * Y)
    ts = jnp.full(max_steps + 1, jnp.nan, dtype).at[0].set(0.0)
    bs = jnp.full(max_steps + 1, jnp.nan, dtype).at[0].set(b0)
    snaps = jnp.zeros((K, plan.nz), dtype)
    state = (jnp.zeros((), jnp.int32), jnp.zeros((), dtype), b0, U0, jnp.zeros((), dtype),
             jnp.full((), jnp.inf, dtype), snaps, jnp.zeros(K, bool), ts, bs,
             jnp.zeros((), dtype))
    state = jax.lax.while_loop(going, step, state)
    n, t, b, U, _, t_stop, snaps, done_snap, ts, bs, cfl_max = state
    # snapshots never reached inside a step: at rest after the stop, the last state otherwise
    last = _profile_on_z(U, b, h, z)
    snaps = jnp.where(done_snap[:, None], snaps, jnp.where(jnp.isinf(t_stop), last, 0.0))
    first = snaps_t == 0.0
    snaps = jnp.where(first[:, None], scene.initial_velocity(z)[None, :], snaps)
    return n, t, t_stop, snaps, ts, bs, cfl_max, z


def solve(scene, plan):
    """Run the moving-interface scheme; returns a :class:`~jaxflow.solution.Solution` of numpy
    arrays (``t`` non-uniform, one entry per step). Not differentiable."""
    n, t, t_stop, snaps, ts, bs, cfl_max, z = jax.device_get(_run(scene, plan))
    n = int(n)
    if not np.isfinite(t_stop) and t < plan.t_end:
        raise ValueError(
            f"moving-interface scheme: the step budget ({plan.n_steps} steps) ran out at "
            f"t = {float(t):.4g} s before t_end = {plan.t_end:.4g} s; use fewer cells (nz) or a "
            "shorter t_end")
    t_rec, b_rec = ts[: n + 1], bs[: n + 1]
    t_c, b_min = lowest_interface(jnp.asarray(t_rec), jnp.asarray(b_rec))
    return Solution(
        t=t_rec, b=b_rec, t_stop=np.asarray(t_stop), t_c=np.asarray(t_c),
        b_min=np.asarray(b_min), Z=z, snapshot_times=np.asarray(plan.snapshot_times),
        U=snaps, snapshot_b=np.interp(plan.snapshot_times, t_rec, b_rec),
        courant=np.asarray(cfl_max), plan=plan,
    )
