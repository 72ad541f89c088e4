"""The moving-interface scheme of section 4.1: the layer (b, h) mapped onto Y in (0, 1).

With Z = b + (h - b) Y (eq. 19), eq. (3) becomes eq. (20): an advection term -b' (1 - Y)/(h - b)
dU/dY appears, the diffusion is scaled by 1/(h - b)^2, and the interface conditions (4a), (4b) sit
at Y = 0. On the cell-centred grid Y_j = (j - 1/2) dY, j = 1..nY, one step is eq. (22): implicit
diffusion, explicit advection upwinded by the sign of b'^{n+1/2} (eq. 23), the source S(t^n, Z_j)
explicit at the mapped heights Z_j = b^n + (h - b^n) Y_j, ghost values U_0 = -U_1 (eq. 24a) and
U_{nY+1} = U_nY (eq. 24c). The remaining condition (24b), which with (24a) reads U_1^{n+1} = 0,
fixes b^{n+1}.

Since U^{n+1} depends linearly on b'^{n+1/2} on each side of b'^{n+1/2} = 0 (the construction of
Figure 8), b^{n+1} follows from solves at b^{n+1} = b^n and at one end of [0, h]: at h when
U_1(b^n) < 0, at 0 otherwise; b^{n+1} is the root of the linear interpolant and U^{n+1} the same
interpolation of the two solutions. jaxflow does the three candidate solves as one tridiagonal
solve with three right-hand sides, then picks the branch: the same arithmetic, batched.

The source: any S(t, Z) > 0 of :mod:`jaxflow.sources` (time- and depth-dependent; Figure 8's
monotonicity needs dS/dZ <= 0, which every member satisfies). The scheme tracks a static layer,
which needs S > 0 at the interface (condition 6), and the interface may reach any height of
[0, h]: :func:`solve` refuses, before running, a source with S <= 0 anywhere in [0, h] at any time
of the run. S is sampled on 2049 times of [0, t_end] plus every knot of a tabulated term, times 65
heights of [0, h] (each member is monotone in t between its knots and in Z, so its extremes are on
that grid; a sum of a front and a tabulated ramp may dip between two samples by at most
(t_end/2048)^2 max|S''|/8), and after t_end the source's ``future_minimum`` must be > 0 too. Full
erosion to the bed with S < 0 is the projection scheme's.

Time step (issue 15, defect 5: with the step of eq. (25) alone, dt_max = 10 s ran the whole layer
to rest in one step): the smallest of

* dt_max, and the remaining time t_end - t^n;
* eq. (25) with the previous interface speed: cfl dY (h - b^n) / |b'^{n-1/2}|;
* accuracy limits from the scheme's own scales, so that no step can carry b across much more
  than a cell, however large dt_max is:
  - the time for the interface to cross cfl cells at the speed scale S/alpha of eq. (9) (the
    speed b'_inf = 0.95 S/alpha1 of eq. (36) is of that order): cfl dY (h - b^n) alpha /
    S_max(t^n), with alpha = U^0(h)/(h - b^0) the mean initial shear and S_max the largest S
    over the layer at t^n;
  - on the first step, which has no interface speed for (25) (the paper only asks for "small
    enough"), the time for the diffusion length sqrt(nu dt) to reach cfl cells,
    (cfl dY (h - b^0))^2 / nu: the initial profile breaks (4b), so the interface first descends
    like sqrt(nu t) (by 1.1 sqrt(nu t) over a first step of 1e-4 s at 22 deg, nu = 5e-5);
  - on the bed (b = 0, no interface speed either), where no-slip makes the whole layer's velocity
    decay by diffusion over h^2 / nu, the fraction cfl dY of that time: cfl dY h^2 / nu;
  - for a time-dependent S, dY tau_S, with tau_S = min S / |dS/dt| over the run (secants of the
    refusal's grid): S changes by at most the fraction dY of itself within a step;
* and, after the step, a check of (25) with the step's own speed b'^{n+1/2}: a step whose b^{n+1}
  moves more than one mapped cell (h - b^n) dY is redone with dt scaled by cfl / (its Courant
  number).

So every step taken obeys (25), and ``Solution.courant``, the largest dt |b'^{n+1/2}| / ((h - b^n)
dY) over the steps taken (the first included), is at most 1. All these scales are invariant under
the similarity (U, S) -> c (U, S) of section 4.3, so b is too. With the paper's dt_max = 1e-4 s
only the first steps and a few retries differ from eq. (25) alone: t_stop moves by 5e-6 s at
22 deg (nu = 5e-5, nY = 200), 4e-5 s at 24 deg (nu = 1e-4, nY = 100), not at all at 19 deg.

Ends, documented behaviour:

* the stop: as b -> h the CFL step (25) shrinks with the remaining thickness h - b, so b would
  approach h geometrically, in ever smaller steps. Once h - b is below one cell of the full layer,
  h / nY, the run is finished at the current interface speed: t_stop = t^n + min((h - b^n)/b'^n,
  dt^n), an error of the order of one cell, like the scheme itself (a layer that starts thinner
  than a cell, with no interface speed yet, takes the maximum-principle time max U / S_min, S_min
  the smallest S over the layer at t^n). It also ends when even b^{n+1} = h leaves U_1 < 0 (the
  rest of the layer comes to rest within the step): t_stop is then t^n plus the time for the
  largest velocity to reach 0 at the rate S_min (the maximum-principle bound of
  :mod:`jaxflow.timegrid`), at most one step. This last, ending step jumps b to h by
  construction and is not counted in ``Solution.courant``.
* the bed: if the root falls below 0 the interface is set on the bed, b = 0 (Figure 10c). There
  only the no-slip condition (24a) is kept, and (24b) is dropped, until a solve with b fixed at 0
  gives U_1 < 0 again, when the interface lifts off.

The loop is a jitted ``lax.while_loop``: fast, but not differentiable (use the projection scheme for
gradients). Outputs are numpy arrays, one sample of b per time step.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.lax.linalg import tridiagonal_solve

from jaxflow import validation
from jaxflow.grid import Grid
from jaxflow.solution import Solution
from jaxflow.timegrid import MAX_STEPS, Plan

STEPPINGS = ("explicit",)

#: Samples of [0, t_end] and of [0, h] on which the source is checked before a run (plus every
#: breakpoint of a tabulated term): 2048 intervals put the sampled minimum of a smooth S within
#: (t_end / 2048)^2 max|S''| / 8 of the true one.
CHECK_TIMES = 2049
CHECK_HEIGHTS = 65


def refusal(scene):
    """Why the scheme cannot run ``scene`` (None if it can), before planning: it needs a
    constant viscosity nu > 0 and, for simple shear, a static layer (theta < delta)."""
    if scene.rheology.inviscid:
        return ("scheme = 'moving-interface' needs nu > 0; valid range nu in (0, inf) m^2/s "
                "(use scheme 'analytic' for an inviscid scene)")
    if not scene.rheology.uniform:
        return (f"scheme = 'moving-interface' supports rheology 'constant' only; got "
                f"'{scene.rheology.name}'")
    if scene.constant_source and float(scene.source_term) <= 0.0:
        return ("scheme = 'moving-interface' tracks a static layer, which needs theta < delta "
                "(eq. 11); use scheme 'projection'")
    return None


def check_plan(scene, plan):
    """Refuse a scene of the wrong kind for a moving-interface plan."""
    if scene.rheology.inviscid:
        raise ValueError("plan.scheme = 'moving-interface' cannot run an inviscid scene")
    if not scene.rheology.uniform:
        raise ValueError(f"plan.scheme = 'moving-interface' supports rheology 'constant' only; "
                         f"got '{scene.rheology.name}'")


def make_plan(scene, s):
    """The scheme's :class:`~jaxflow.timegrid.Plan` from the common settings ``s``: steps of at
    most dt_max (its first step, section 4.1), within a budget of steps.

    The CFL-limited end of the run moves b by at most a fraction dY of h - b per step (eq. 25):
    about nY ln(nY) / courant steps; twice that, plus the steps of dt_max, is the budget.
    courant defaults to 0.9 whatever the preset (its presets are the projection scheme's).
    """
    if s.observe:
        raise ValueError("observe: the moving-interface scheme records profiles at the snapshot "
                         "times only; use scheme 'projection' or 'analytic'")
    courant = s.courant if s.courant_given else 0.9
    dt_max = validation.check_range("dt_max", s.dt_max, 0.0, low_open=True, unit="s")
    spare = math.ceil(2.0 * s.nz * math.log(s.nz) / courant) + 10_000
    if spare >= MAX_STEPS:
        raise ValueError(f"nz = {s.nz} needs a moving-interface step budget above {MAX_STEPS}; "
                         "use fewer cells")
    if s.t_end / dt_max + spare > MAX_STEPS:
        raise ValueError(
            f"dt_max = {dt_max:g} s with t_end = {s.t_end:g} s needs more than {MAX_STEPS} "
            f"moving-interface steps; valid range dt_max >= "
            f"{s.t_end / (MAX_STEPS - spare):.3g} s")
    return Plan(
        scheme=s.scheme, reason=s.reason, nz=s.nz, n_steps=math.ceil(s.t_end / dt_max) + spare,
        dt=dt_max, record_every=1, snapshot_times=s.snapshot_times, dtype=s.dtype,
        courant=courant, interface="tracked", t_end=s.t_end, sample_times=s.sample_times,
    )


def _profile_on_z(U, b, h, z):
    """U on the fixed cell centres z of [0, h], from the mapped cells (0 below b, 0 at Y = 0)."""
    nY = U.shape[0]
    Yn = (jnp.arange(nY, dtype=U.dtype) + 0.5) / nY
    Y_nodes = jnp.concatenate([jnp.zeros(1, U.dtype), Yn, jnp.ones(1, U.dtype)])
    U_nodes = jnp.concatenate([jnp.zeros(1, U.dtype), U, U[-1:]])
    thick = h - b
    Y = (z - b) / jnp.where(thick > 0.0, thick, 1.0)
    return jnp.where((Y > 0.0) & (thick > 0.0), jnp.interp(Y, Y_nodes, U_nodes), 0.0)


def _source_on_layer(scene, t, b, depth):
    """(S, S_min, S_max) at time t [s] on the layer above b [m]: S(t^n, Z_j) at the mapped cell
    centres Z_j = b + depth_j of eq. (22) [m/s^2] (a scalar when S is uniform in Z), and its
    smallest and largest values over [b, h] (cell centres and both ends)."""
    if not scene.source.depth_dependent:
        S = scene.source_at(t, b)
        return S, S, S
    S = scene.source_at(t, b + depth)
    ends = jnp.stack([scene.source_at(t, b), scene.source_at(t, scene.h)])
    return S, jnp.minimum(jnp.min(S), jnp.min(ends)), jnp.maximum(jnp.max(S), jnp.max(ends))


def _step(state, consts):
    """One attempt at a step of eqs. (22)-(25); returns the new state (unchanged but for the
    attempt count and the retry cap when the attempt breaks (25))."""
    (n, k_try, t, b, U, bdot_prev, dt_retry, t_stop, snaps, done_snap, ts, bs, cfl_max,
     rejected) = state
    c = consts
    h, nY, dY, Y, cfl, nu = c["h"], c["nY"], c["dY"], c["Y"], c["cfl"], c["nu"]
    dtype = U.dtype
    L = h - b
    S, S_low, S_high = _source_on_layer(c["scene"], t, b, L * Y)
    speed = jnp.abs(bdot_prev)
    moving = speed > 0.0
    cell = cfl * dY * L  # cfl mapped cells [m]
    dt_cfl = jnp.where(moving, cell / jnp.where(moving, speed, 1.0), jnp.inf)  # eq. (25)
    dt_diffusion = jnp.minimum(jnp.where(n == 0, cell**2 / nu, jnp.inf),  # first: no b' yet
                               jnp.where(b == 0.0, cell * L / nu, jnp.inf))  # bed: no-slip decay
    dt_cross = cell * c["alpha"] / S_high  # speed scale S / alpha, eq. (9)
    dt = jnp.minimum(jnp.minimum(jnp.minimum(c["dt_max"], dt_cfl), dt_diffusion),
                     jnp.minimum(jnp.minimum(dt_cross, c["dt_source"]), dt_retry))
    dt = jnp.minimum(dt, c["t_end"] - t)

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
    t_rest = t + jnp.minimum(dt, jnp.max(U) / S_low)
    rising = bdot_prev > 0.0
    t_thin = jnp.where(rising, t + jnp.minimum(L / jnp.where(rising, bdot_prev, 1.0), dt),
                       t + jnp.max(U) / S_low)  # no interface speed yet: the top decelerates
    t_rest = jnp.where(thin, t_thin, t_rest)
    courant = jnp.abs(b_new - b) / (L * dY)  # dt |b'^{n+1/2}| / ((h - b^n) dY), eq. (25)
    accept = stopping | (courant <= 1.0)
    t_new = t + dt
    b_new = jnp.where(stopping, h, b_new)
    U_new = jnp.where(stopping, 0.0, U_new)

    # U(Z) at snapshot times inside [t, t_new): linear in time between the two profiles.
    snaps_t, z = c["snaps_t"], c["z"]
    inside = (snaps_t >= t) & (snaps_t < t_new) & ~done_snap & accept

    def record(snaps):
        prof0 = _profile_on_z(U, b, h, z)
        prof1 = _profile_on_z(U_new, b_new, h, z)
        w = ((snaps_t - t) / dt)[:, None]
        return jnp.where(inside[:, None], prof0[None, :] + w * (prof1 - prof0)[None, :], snaps)

    snaps = jax.lax.cond(jnp.any(inside), record, lambda s: s, snaps)

    def keep(new, old):  # a rejected attempt leaves the state as it was
        return jnp.where(accept, new, old)

    t_stop = jnp.where(stopping, t_rest, t_stop)
    ts = ts.at[n + 1].set(keep(jnp.where(stopping, t_stop, t_new), ts[n + 1]))
    bs = bs.at[n + 1].set(keep(b_new, bs[n + 1]))
    cfl_max = jnp.where(accept & ~stopping, jnp.maximum(cfl_max, courant), cfl_max)
    dt_retry = jnp.where(accept, jnp.inf, dt * cfl / jnp.where(accept, 1.0, courant))
    return (n + accept.astype(n.dtype), k_try + 1, keep(t_new, t), keep(b_new, b),
            keep(U_new, U), keep((b_new - b) / dt, bdot_prev), dt_retry, t_stop, snaps,
            done_snap | inside, ts, bs, cfl_max, rejected + (~accept).astype(rejected.dtype))


@functools.partial(jax.jit, static_argnames=("plan",))
def _run(scene, plan, dt_source):
    """The loop of steps; dt_source: the source time-scale bound [s] (:func:`check_scene`).
    Returns (steps, t, t_stop, snapshots, t and b per step, courant, Z, attempts redone)."""
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    nY, max_steps = plan.nz, plan.n_steps
    h, b0 = scene.h, scene.b0
    dY = 1.0 / nY
    z = Grid(h, plan.nz).centres(dtype)
    snaps_t = jnp.asarray(plan.snapshot_times, dtype)
    K = snaps_t.shape[0]
    consts = dict(
        scene=scene, h=h, nY=nY, dY=dY, Y=(jnp.arange(nY, dtype=dtype) + 0.5) * dY,
        cfl=jnp.asarray(plan.courant, dtype), nu=scene.rheology.nu,
        alpha=scene.surface_velocity / (h - b0), dt_max=jnp.asarray(plan.dt, dtype),
        dt_source=jnp.asarray(dt_source, dtype), t_end=jnp.asarray(plan.t_end, dtype),
        snaps_t=snaps_t, z=z)

    def going(state):
        n, k_try, t, *_, t_stop = state[:8]
        return (n < max_steps) & (k_try < 2 * max_steps) & (t < plan.t_end) & jnp.isinf(t_stop)

    U0 = scene.initial_velocity(b0 + (h - b0) * consts["Y"])
    ts = jnp.full(max_steps + 1, jnp.nan, dtype).at[0].set(0.0)
    bs = jnp.full(max_steps + 1, jnp.nan, dtype).at[0].set(b0)
    zero_int = jnp.zeros((), jnp.int32)
    state = (zero_int, zero_int, jnp.zeros((), dtype), b0, U0, jnp.zeros((), dtype),
             jnp.full((), jnp.inf, dtype), jnp.full((), jnp.inf, dtype),
             jnp.zeros((K, plan.nz), dtype), jnp.zeros(K, bool), ts, bs, jnp.zeros((), dtype),
             zero_int)
    state = jax.lax.while_loop(going, lambda s: _step(s, consts), state)
    n, _, t, b, U, _, _, t_stop, snaps, done_snap, ts, bs, cfl_max, rejected = state
    # snapshots never reached inside a step: at rest after the stop, the last state otherwise
    last = _profile_on_z(U, b, h, z)
    snaps = jnp.where(done_snap[:, None], snaps, jnp.where(jnp.isinf(t_stop), last, 0.0))
    first = snaps_t == 0.0
    snaps = jnp.where(first[:, None], scene.initial_velocity(z)[None, :], snaps)
    return n, t, t_stop, snaps, ts, bs, cfl_max, z, rejected


def _source_samples(scene, t_end):
    """(t, Z, S): the source on the check grid of the run (module doc) [s, m, m/s^2]."""
    t = np.linspace(0.0, t_end, CHECK_TIMES)
    for m in scene.source.terms():  # every time where dS/dt may jump (a tabulated series')
        tk = m.knots(scene) if hasattr(m, "knots") else getattr(m, "times", ())
        tk = np.atleast_1d(np.asarray(tk, dtype=float))
        t = np.concatenate([t, tk[(tk >= 0.0) & (tk <= t_end)]])
    t = np.unique(t)
    Z = np.linspace(0.0, float(scene.h), CHECK_HEIGHTS)
    S = np.asarray(scene.source_at(jnp.asarray(t)[:, None], jnp.asarray(Z)[None, :]), float)
    return t, Z, np.broadcast_to(S, (t.size, Z.size))


def check_scene(scene, plan):
    """Refuse, with one line naming the quantity, its value and where, a scene that the scheme
    cannot represent: a rheology other than constant viscosity, nu <= 0, traced inputs, or a
    source S <= 0 anywhere in [0, h] at any time of the run (module doc). Returns the source
    time-scale step bound dY tau_S [s] (inf for a source constant in time)."""
    leaves = jax.tree_util.tree_leaves(scene)
    if not all(validation.is_concrete(x) for x in leaves):
        raise ValueError("moving-interface scheme: the scene holds traced values (jit/grad/vmap); "
                         "the scheme is not differentiable: use scheme 'projection'")
    if not scene.rheology.uniform:
        raise ValueError(f"moving-interface scheme: rheology '{scene.rheology.name}' is not "
                         "supported; it supports rheology 'constant' only")
    nu = float(scene.rheology.nu)
    if not nu > 0.0:
        raise ValueError(f"moving-interface scheme: nu = {nu:g} m^2/s is out of range; valid "
                         "range nu in (0, inf) m^2/s (use scheme 'analytic' for nu = 0)")
    t, Z, S = _source_samples(scene, plan.t_end)
    i, j = np.unravel_index(np.argmin(S), S.shape)
    if not S[i, j] > 0.0:
        raise ValueError(
            f"moving-interface scheme: S = {S[i, j]:.4g} m/s^2 at t = {t[i]:.4g} s, Z = "
            f"{Z[j]:.4g} m; the scheme tracks a static layer, which needs S > 0 in the whole "
            f"layer throughout the run (condition 6): use scheme 'projection'")
    later = float(scene.source.future_minimum(scene, plan.t_end))
    if not later > 0.0:
        raise ValueError(
            f"moving-interface scheme: S may fall to {later:.4g} m/s^2 after t_end = "
            f"{plan.t_end:.4g} s (the source's future_minimum); the scheme's stop needs S > 0 "
            "from then on (condition 6): use scheme 'projection'")
    if not scene.source.time_dependent or t.size < 2:
        return math.inf
    rate = np.max(np.abs(np.diff(S, axis=0)), axis=1) / np.diff(t)
    level = np.minimum(S[:-1], S[1:]).min(axis=1)
    with np.errstate(divide="ignore"):
        tau = np.where(rate > 0.0, level / rate, np.inf).min()
    return float(tau) / plan.nz


def solve(scene, plan):
    """Run the moving-interface scheme; returns a :class:`~jaxflow.solution.Solution` of numpy
    arrays (``t`` non-uniform, one entry per step). Not differentiable. Raises ValueError for a
    scene it cannot represent (:func:`check_scene`) and when the step budget runs out."""
    dt_source = check_scene(scene, plan)
    n, t, t_stop, snaps, ts, bs, cfl_max, z, _ = jax.device_get(_run(scene, plan, dt_source))
    n = int(n)
    if not np.isfinite(t_stop) and t < plan.t_end:
        raise ValueError(
            f"moving-interface scheme: the step budget ({plan.n_steps} steps) ran out at "
            f"t = {float(t):.4g} s before t_end = {plan.t_end:.4g} s; use fewer cells (nz) or a "
            "shorter t_end")
    return Solution.build(plan, t=ts[: n + 1], b=bs[: n + 1], t_stop=np.asarray(t_stop), Z=z,
                          U=snaps, courant=np.asarray(cfl_max))
