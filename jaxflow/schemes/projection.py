"""The projection scheme of section 4.2: a diffusion step, then the projection on U >= 0.

On the cell-centred grid Z_j = (j - 1/2) dZ (j = 1..nz), with the ghost values U_0 = -U_1 (no slip
at the bed) and U_{nz+1} = U_nz (free surface, the top flux vanishes), a step is one of

* explicit (eq. 29, in the conservative form of eq. 43 so that every rheology supplies only its
  face flux Phi_{j+1/2}): U^{n+1/2}_j = U^n_j - dt S(t^n, Z_j) + dt (Phi_{j+1/2} - Phi_{j-1/2})
  / dZ,
  U^{n+1} = max(U^{n+1/2}, 0), under the CFL condition (30);
* implicit (constant viscosity; the backward-Euler option mentioned in section 4.2): U^{n+1} is
  the exact solution of the discrete obstacle problem U >= 0, M U - f >= 0, U . (M U - f) = 0 with
  M = I - dt nu D2 (D2 the three-point Laplacian with the ghosts above) and f = U^n - dt S(t^n).
  M is a tridiagonal M-matrix, so the solution is unique and obeys the maximum principle for
  every dt; because U^n increases with Z its contact set {U = 0} is a bottom interval, for which the
  Brennan-Schwartz elimination (eliminate from the free surface down, then substitute upwards from
  the bed with the projection at every cell) is exact. Both sweeps are first-order recurrences,
  run as ``lax.associative_scan``: ``tests/test_implicit.py`` checks the complementarity conditions
  and a brute-force obstacle solver.

Both are written as a map U^n -> V^n with U^{n+1} = max(V^n, 0): V is U^{n+1/2} for the explicit
step and, for the implicit one, U^{n+1} where it is positive and min(f, 0) elsewhere, so that in
both cases max_j V^n <= 0 exactly when the layer is at rest after the step. The stop is the last
step with max U^n > 0 >= max V^n after which the layer stays at rest, located near the step as
the root of a quadratic fitted to max U of the moving profiles over the last :func:`stop_span`
steps with weights that move with the root (:func:`jaxflow.observables.smooth_crossing`: no jump
as the stop passes from one step to the next, so that d t_stop/d nu converges with the grid, with
a fitted order of about 1.4); the profiles' maxima ride along in the carry and the fit runs once,
after the scan. Before that many moving profiles exist, the root of the cubic through the last
four (:func:`jaxflow.observables.dense_crossing`). t_stop = 0 when no cell centre lies in the
initial flowing layer, which is then thinner than half a cell; a layer that starts again (S
turning negative) resets it.

Sources: S(t, Z) comes from the scene (:mod:`jaxflow.sources`): a constant is prepared once, a
depth profile once per run, a time-dependent source is evaluated at every step. Where S < 0 the
projection leaves every cell moving: the whole layer flows, down to the bed (the ghost U_0 = -U_1
is the no-slip condition there), and a static layer forms again from the bed when S turns
positive (section 5). No scheme change is needed for that: the formulation (26) holds for any
sign of S (it assumes dS/dZ <= 0).

Time step: dt is computed at run time from the parameters being evaluated, 2 nu_max dt / dZ^2 =
``plan.courant`` (eq. 30), at most t_end / MIN_STEPS; the plan fixes only the largest number of
blocks (its n_steps, from the scene it was made for), and the blocks past t_end at this dt are
skipped. A calibration's every evaluation therefore costs what its own viscosity needs, and its
derivatives include the step's own dependence on nu (the discrete solution is a smooth function
of the parameters through dt). A plan too short for a larger viscosity is stretched to reach
t_end at a larger courant number, reported in ``Solution.courant`` (``simulate`` refuses it).

The interface is reconstructed from U on the parabola of eq. (32), C0 = S/nu with S at the
interface (continuous form by default, :func:`jaxflow.observables.interface_position`, with C0
capped where the parabola is thinner than half a cell,
:func:`jaxflow.observables.resolved_curvature`); b = 0 where S <= 0 at the bed. For a
depth-dependent C0 (mu(I), side walls), each observed profile's C0 is taken at its own interface,
the fixed point of C0 -> C0(b(C0)) by OWN_INTERFACE_ITERATIONS substitutions from the interface at
the end of the previous block of steps, and an observation at a time between two steps is that of
the profile interpolated to it (:class:`jaxflow.observables.AtTimes`), formed in the block that
holds the second step or, stored, at the end. The lowest interface (t_c, b_min) comes from the
momentum balance of every step instead, where the source is constant in depth: b_k = h + (M^{k+1}
- M^k) / (S dt), M the sum of U dZ, exact for this scheme and smooth through the bed contact
(:func:`jaxflow.observables.lowest_of_balance`, fitted over :func:`stop_span` steps once after
the scan). With ``plan.interface = "momentum"`` (what "auto", the default, resolves to where the
source is one number, in float64) the recorded and sampled b are those of the balance too: b at a
step's end the mean of the two steps around it, linear between step ends, h from the stop on;
M of every step is handed out of the blocks whether or not b of every step is (track_lowest).

The driver: the steps are grouped in blocks of ``plan.block`` steps, a ``lax.scan`` over blocks of
a ``lax.scan`` over steps. A block where an observable is needed within it (b recorded inside the
block, an observation time) keeps its K pre-projection profiles and computes the observables for
the whole block at once, which costs far less than per step; any other block keeps only its last
profile, records b there, and is run again in full only if the layer stopped inside it, to locate
the stop. Which block holds an observation time is decided at run time (dt is traced); the
profiles (``plan.snapshot_times``) and interface samples (``plan.sample_times``, b alone) are
written into their buffers outside the conditionals, so that they are updated in place. Once the
layer has stopped and the source says S >= 0 from then on (``future_minimum``), the remaining
blocks are skipped by a ``lax.cond``: U = 0 then stays 0 and b = h, so the skipped outputs are
exactly those a computed block would give.
Each block is a ``jax.checkpoint``, so reverse mode stores one profile per block rather than one
per step and recomputes a block's steps on the way back.

Derivatives: ``jax.grad``/``jax.jvp`` work through :func:`solve` as through any JAX code; the
driver is written for values only. :func:`solve_jvp` is ``jax.jvp`` along P directions in
parameter space; on a ``plan.adjoint = "forward"`` plan (the calibration's) a block's steps carry
the P derivative profiles as rows 1..P of the same array as U (one fused stencil for all rows,
where JAX's own linearisation runs them as separate, slower kernels:
:func:`~jaxflow._pytree.derivative_rows`, whose rule is the steps' ``tangents`` form) and the
blocks run in a while loop that ends at the stop, which reverse mode cannot transpose.
Accuracy: first order in dt, second order in dZ for smooth solutions; the fitted orders are in the
tests and ``docs/validation.md``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxflow._pytree import along, derivative_rows
from jaxflow.grid import Grid
from jaxflow.observables import (
    BATCHED_INTERFACES,
    Block,
    dense_crossing,
    lowest_interface,
    lowest_of_balance,
    requests,
    resolved_curvature,
    smooth_crossing,
)
from jaxflow.solution import Solution
from jaxflow.timegrid import (
    BLOCK_CELLS,
    BLOCK_STEPS,
    MAX_STEPS,
    MIN_STEPS,
    Plan,
    blocks_needed,
    time_step,
)

STEPPINGS = ("explicit", "implicit")
# The stop is placed by a fit of max U over the last stop_span(plan) steps (smooth_crossing):
# STOP_SPAN nz / courant steps, 0.16 nz at courant 0.9 (a time 0.072 h^2 / (nu_max nz) that shrinks
# with the cell), at least MIN_STOP_SPAN. Measured at 22 deg, nu = 5e-5, nz = 50-400
# (docs/accuracy.md): d t_stop/d nu falls with order 1.4 from 0.09% rms; four times that span
# gives a fourth of the error (order 1.3) but moves t_stop by 2.8e-4 s on the "fast" preset (the
# fit's bias; at this span 6e-5 s, a fifth of that preset's own error of 2.8e-4 s)
STOP_SPAN = 0.144
MIN_STOP_SPAN = 8
# substitutions C0 <- curvature(b(C0)) of a depth-dependent C0 (mu(I), side walls); each shrinks
# C0's error by about (Z - b) / (4 (h - b)), the interface's distance to its cell over four layer
# depths (mu(I): C0 ~ 1/sqrt(h - b), b = Z - sqrt(2 U / C0)), so three leave round-off where the
# layer is more than a few cells thick
OWN_INTERFACE_ITERATIONS = 3


def stop_span(plan):
    """Steps of max U that the stop's fit spans (:func:`jaxflow.observables.smooth_crossing`)."""
    return max(MIN_STOP_SPAN, round(STOP_SPAN * plan.nz / plan.courant))


def refusal(scene):
    """Why the scheme cannot run ``scene`` (None if it can): it needs a viscosity."""
    if scene.rheology.inviscid:
        return ("scheme = 'projection' needs nu > 0; valid range nu in (0, inf) m^2/s (use "
                "scheme 'analytic' for an inviscid scene)")
    return None


def check_plan(scene, plan):
    """Refuse to run an inviscid scene on a projection plan."""
    if scene.rheology.inviscid:
        raise ValueError("plan.scheme = 'projection' cannot run an inviscid scene")


def block_size(nz, record_every):
    """Steps per block: about BLOCK_STEPS, a multiple of record_every, K nz <= BLOCK_CELLS."""
    steps = max(1, min(BLOCK_STEPS, BLOCK_CELLS // nz))
    return record_every * max(1, steps // record_every)


def make_plan(scene, s):
    """The projection scheme's :class:`~jaxflow.timegrid.Plan` from the common settings ``s``
    (:class:`~jaxflow.timegrid.Settings`): whole blocks of steps reaching t_end, the CFL step of
    eq. (30) fixed (or, adaptive, computed at run time; the plan then fixes the most blocks)."""
    interface = s.interface
    if interface == "auto":  # the momentum balance where S is one number, in float64
        source = scene.source
        balance = not (source.depth_dependent or source.time_dependent)
        interface = "momentum" if balance and s.dtype == "float64" else "continuous"
    _check_momentum_interface(interface, scene)
    if s.stepping == "implicit" and not scene.rheology.uniform:
        raise ValueError(f"stepping = 'implicit' supports rheology 'constant' only; got "
                         f"'{scene.rheology.name}' (use stepping = 'explicit')")
    nz, t_end, record_every = s.nz, s.t_end, s.record_every
    # b at every step (track_lowest): the records are a thinning of it, any block size will do
    block = block_size(nz, 1 if s.track_lowest else record_every)
    nu_max = float(scene.rheology.viscosity_bound(scene))
    dz = float(scene.h) / nz
    if s.adaptive:
        dt = float(time_step(scene, s.courant, t_end, nz))
        steps = t_end / dt
    else:
        dt_cfl = s.courant * dz**2 / (2.0 * nu_max) if nu_max > 0 else math.inf
        steps = max(t_end / dt_cfl, MIN_STEPS)
    if steps / block + 1 > MAX_STEPS // block:
        if block > MAX_STEPS // 2:
            raise ValueError(f"record_every = {record_every} is larger than the run allows; valid "
                             f"range 1 <= record_every <= {MAX_STEPS // 2}")
        raise ValueError(
            f"nu_max = {nu_max:g} m^2/s with nz = {nz} needs {steps:.3g} time steps (CFL "
            f"condition, eq. 30) to reach t_end = {t_end:g} s; at most {MAX_STEPS} are allowed: "
            "use fewer cells or a shorter run")
    if s.adaptive:  # whole blocks past t_end at the planned step; each run takes its own
        n_steps = block * int(blocks_needed(t_end, block, dt))
    else:  # a fixed grid of whole blocks with dt <= the CFL step, ending at or after t_end
        n_steps = block * math.ceil(math.ceil(steps) / block)
        dt = t_end / n_steps
        if s.default_end:  # the stopping bound falls inside the run, not on its last step
            n_steps += block
    return Plan(
        scheme=s.scheme, reason=s.reason, nz=nz, n_steps=n_steps, dt=dt,
        record_every=record_every, snapshot_times=s.snapshot_times, dtype=s.dtype,
        courant=s.courant, interface=interface, t_end=t_end, stepping=s.stepping, block=block,
        sample_times=s.sample_times, adaptive=s.adaptive, track_lowest=s.track_lowest,
        observe=s.observe,
    )


class Aux(NamedTuple):
    """What a step needs besides U, prepared once per run from the scene (and differentiated
    along with it): dt [s], dZ [m], the face depths h - Z_{j+1/2} [m], the cell centres [m], the
    source when it does not change in time (scalar or per cell, else None), and the implicit
    step's factorisation (r, pivots, multipliers) or None."""

    dt: object
    dz: object
    depth: object
    Z: object
    S: object
    implicit: object


def _source_now(scene, aux, t):
    """S at time t on the cells: the prepared value, or the source evaluated at t."""
    if aux.S is not None:
        return aux.S
    Z = aux.Z if scene.source.depth_dependent else 0.0
    return scene.source_at(t, Z)


def prepare(scene, plan, dtype):
    """:class:`Aux` of a run (see there)."""
    grid = Grid(scene.h, plan.nz)
    if plan.adaptive:
        # a plan too short for these parameters is stretched to reach t_end, at a larger courant
        # number (reported in the solution; simulate() refuses it)
        dt = jnp.maximum(time_step(scene, plan.courant, plan.t_end, plan.nz),
                         plan.t_end * (1.0 + 1e-9) / plan.n_steps)
    else:
        dt = jnp.asarray(plan.dt, dtype)
    Z = grid.centres(dtype)
    if scene.constant_source:
        S = scene.source_term
    elif not scene.source.time_dependent:
        S = scene.source_at(0.0, Z if scene.source.depth_dependent else 0.0)
    else:
        S = None
    implicit = None
    if plan.stepping == "implicit":
        r = scene.rheology.nu * dt / grid.dz**2
        implicit = (r, *implicit_pivots(r, plan.nz, r.dtype))
    return Aux(dt, grid.dz, grid.face_depths(dtype), Z, S, implicit)


def explicit_step(X, n, scene, aux, tangents=None):
    """U^n -> U^{n+1/2} of eq. (29)/(43) for any rheology, on the rows of X (1 + P, nz).

    Row 0 is U^n; when ``tangents`` = (scene derivatives, aux derivatives) along P directions is
    given, rows 1..P are the derivatives of U^n, advanced by the same stencil in one fused
    expression with the flux linearised about row 0 (and, on an adaptive plan, the derivative of
    dt itself). Row 0 alone runs as a one-dimensional array, which
    XLA compiles to a faster loop than a (1, nz) one. n: the step number (U^n is at t = n dt).
    """
    dz, depth, dt = aux.dz, aux.depth, aux.dt
    if tangents is None:
        U = X[0]
        ghost = jnp.concatenate([-U[:1], U, U[-1:]])
        phi = scene.rheology.flux(jnp.diff(ghost) / dz, depth, scene)
        return (U + dt * (jnp.diff(phi) / dz - _source_now(scene, aux, n * dt)))[None]
    ghost = jnp.concatenate([-X[:, :1], X, X[:, -1:]], axis=1)
    G = jnp.diff(ghost, axis=1) / dz

    def rate(G0, scene, aux):  # dU/dt of the step, for row 0
        phi = scene.rheology.flux(G0, depth, scene)
        return jnp.diff(phi) / dz - _source_now(scene, aux, n * aux.dt)
    r, dr = along(rate, (G[0], scene, aux), (G[1:], *tangents))
    ddt = tangents[1].dt  # zero on a fixed grid; the step's derivative on an adaptive one
    return jnp.concatenate([(X[0] + dt * r)[None], X[1:] + dt * dr + ddt[:, None] * r[None]])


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


def implicit_step(X, n, scene, aux, tangents=None):
    """The backward-Euler obstacle step of the module doc (constant nu), on the rows of X as for
    :func:`explicit_step`; the derivative rows are those of ``jax.jvp`` of the step of row 0."""
    def one(U, scene, aux):
        r, d, alpha = aux.implicit
        f = U - aux.dt * _source_now(scene, aux, n * aux.dt)
        beta = _linear_recurrence(r / d, f / d, reverse=True)  # beta_j = (f_j + r beta_{j+1}) / d_j
        U_next = _projected_recurrence(alpha, beta)  # U_j = max(alpha_j U_{j-1} + beta_j, 0)
        return jnp.where(U_next > 0.0, U_next, jnp.minimum(f, 0.0))

    V, dots = along(one, (X[0], scene, aux), None if tangents is None else (X[1:], *tangents))
    return V[None] if dots is None else jnp.concatenate([V[None], dots])


@functools.partial(jax.jit, static_argnames="plan")
def solve(scene, plan):
    """Run the projection scheme to ``plan.t_end``; see the module doc."""
    return _run(scene, plan)


@functools.partial(jax.jit, static_argnames="plan")
def solve_jvp(scene, tangents, plan):
    """:func:`solve` and its derivatives along P directions in parameter space, in forward mode.

    tangents: a Scene whose leaves carry a leading axis P, the derivatives of the scene's leaves
    along each direction. Returns (Solution, a Solution of derivatives with a leading axis P):
    ``jax.jvp`` of :func:`solve` along each direction (:func:`~jaxflow._pytree.along`). On a
    ``plan.adjoint = "forward"`` plan the steps carry the P derivative profiles as rows of the
    same array as U (:func:`~jaxflow._pytree.derivative_rows`).
    """
    return along(lambda scene: _run(scene, plan), (scene,), (tangents,))


def _block_steps(step, K, forward, means=False):
    """The K steps of a block, (U -> (U after the block, the K profiles before the projection))
    and (U, max U of the last n_tops profiles -> the same after the block, and with ``means``
    the mean of U after each step, M / h), as functions of rows
    (:func:`~jaxflow._pytree.derivative_rows`) on a forward plan; a reverse plan keeps the plain
    functions, which reverse mode can transpose."""
    def advance(X, n, scene, aux, tangents):
        V = step(X, n, scene, aux, tangents)
        return jnp.where(V[:1] > 0.0, V, 0.0), V

    def full(values, i, scene, aux, tangents):
        X_end, V = jax.lax.scan(lambda X, k: advance(X, i * K + k, scene, aux, tangents),
                                values[0], jnp.arange(K, dtype=values[0].dtype))
        return X_end, jnp.moveaxis(V, 1, 0)

    def quiet(values, i, scene, aux, tangents):
        def one(X, k):
            X = advance(X, i * K + k, scene, aux, tangents)[0]
            return X, (X[:, -1], jnp.mean(X, axis=1) if means else None)
        X, tops = values[:2]
        X, (last, mean) = jax.lax.scan(one, X, jnp.arange(K, dtype=X.dtype))
        tops = jnp.concatenate([tops, last.T], axis=1)[:, -tops.shape[1]:]
        return (X, tops, mean.T) if means else (X, tops)

    if forward:
        return derivative_rows(full), derivative_rows(quiet)

    def plain(f):
        return lambda values, i, scene, aux: tuple(
            o[0] for o in f(tuple(v[None] for v in values), i, scene, aux, None))
    return plain(full), plain(quiet)


def _while_blocks(block, done, held, carry, n_blocks, shapes, dtype):
    """The blocks in a ``lax.while_loop`` that ends at the stop or the end (``plan.adjoint =
    "forward"``): no iteration at all past them, where the scan of the default driver still
    visits every planned block to skip it. Forward mode differentiates through it; reverse mode
    cannot. The b records of the blocks not run hold the last one, as the skip does."""
    def body(c):
        carry, rec = c
        i = carry[0][2].astype(jnp.int32)
        carry, b = block(carry, None, skipping=False)
        return carry, tuple(r.at[i].set(v) for r, v in zip(rec, b, strict=True))

    carry, rec = jax.lax.while_loop(lambda c: ~done(c[0][0]), body, (carry, tuple(
        jnp.zeros((n_blocks, *shape), dtype) for shape in shapes)))
    (U, state, i), bufs = carry
    ran = jnp.arange(n_blocks) < i
    return (state, bufs), tuple(jnp.where(ran.reshape((-1,) + (1,) * (r.ndim - 1)), r, h)
                                for r, h in zip(rec, held(U, state), strict=True))


def _needed_steps(times, dt, n_last):
    """Step numbers (lo, lo + 1) around each time: U at t is interpolated between them."""
    lo = jnp.clip(jnp.floor(times / dt), 0, n_last - 1).astype(jnp.int32)
    return jnp.concatenate([lo, lo + 1]), lo


def _check_momentum_interface(interface, scene):
    """interface = 'momentum' needs the balance dM/dt = -S (h - b) of every step."""
    if interface == "momentum" and scene.source.depth_dependent:
        raise ValueError("interface = 'momentum' needs a source constant in depth (the balance "
                         f"dM/dt = -S (h - b) of every step); got source {scene.source!r:.80}; "
                         "valid here: interface = 'continuous', 'eq32' or 'eq31'")


def _run(scene, plan):
    dtype = jnp.dtype(plan.dtype)
    scene = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), scene)
    nz, every, K = plan.nz, plan.record_every, plan.block
    span = stop_span(plan)
    n_tops = span + 4  # the moving samples of max U the stop's fit needs (r in [-2, 2] steps)
    n_blocks = plan.n_steps // K
    per_block = K if plan.track_lowest else K // every  # b values a block hands out
    # M / h after every step, handed out next to b (formed after the scan: a few operations per
    # block cost more than their arithmetic), where the momentum balance needs it (a source
    # constant in depth): the lowest interface (track_lowest; from b of every step otherwise)
    # and the windows of the momentum mean (observables.WindowedInterface.of_steps)
    everything = requests(plan)
    windows = tuple(r for r in everything if r.stepwise)
    if windows and scene.source.depth_dependent:
        raise ValueError("WindowedInterface: method = 'momentum' needs a source constant in "
                         "depth (the balance dM/dt = -S (h - b)); use method = 'profile'")
    balance = plan.track_lowest and not scene.source.depth_dependent
    _check_momentum_interface(plan.interface, scene)  # a plan made elsewhere
    momentum = plan.interface == "momentum"
    stepwise = balance or momentum or bool(windows)
    # interface "momentum": the records are b of the balance; U is reconstructed as "continuous"
    interface = BATCHED_INTERFACES.get(plan.interface, BATCHED_INTERFACES["continuous"])
    steps, quiet_steps = _block_steps(
        implicit_step if plan.stepping == "implicit" else explicit_step, K,
        plan.adjoint == "forward", means=stepwise)

    aux = prepare(scene, plan, dtype)
    dt0 = jax.lax.stop_gradient(aux.dt)
    # blocks this evaluation needs (<= n_blocks)
    n_run = blocks_needed(plan.t_end, K, dt0) if plan.adaptive else float(n_blocks)

    # the observations (jaxflow.observables.AtTimes): the two steps around each of their times
    obs = tuple(r for r in everything if r not in windows)
    obs_times = [jnp.asarray(r.nodes(), dtype) for r in obs]
    needs = [_needed_steps(times, dt0, n_run * K) for times in obs_times]
    # an observation whose rows take no more memory than a block's profiles stores them (and
    # their C0) and is formed once at the end; any other is formed in the blocks that hold its
    # times (memory O(times), not O(times x nz)), from the block's b when it has one already
    stored = [not plan.track_lowest and need.shape[0] * nz <= BLOCK_CELLS for need, _ in needs]

    def resting(b, m):
        """A Block of m rows of a layer at rest with interface b (after the stop, b = h)."""
        return Block(U=jnp.zeros((m, nz), dtype), C0=jnp.ones(m, dtype),
                     b=jnp.full(m, b, dtype), locate=None)

    def fills(b):
        """What a block without observations hands out for each (b = h after the stop)."""
        return tuple((jnp.zeros((need.shape[0], nz), dtype), jnp.ones(need.shape[0], dtype))
                     if keep else r.of_block(resting(b, need.shape[0]))
                     for r, (need, _), keep in zip(obs, needs, stored, strict=True))

    def masked(mask, new, old):
        """new where mask (along the leading axes of new), else old, leaf by leaf."""
        return jax.tree_util.tree_map(lambda n, o: jnp.where(
            jnp.reshape(mask, mask.shape + (1,) * (n.ndim - mask.ndim)), n, o), new, old)

    def curvature(b_prev, times):
        """C0 of eq. (32) of each row, from S at the interface recorded at the end of the
        previous block (or at the bed, if S there is larger and positive); 0 where S <= 0 at the
        bed: no static layer there (eq. 11)."""
        h = scene.h
        S_b = scene.source_at(times, b_prev)
        S_i = jnp.where(S_b > 0.0, S_b, scene.source_at(times, 0.0))
        flowing = S_i > 0.0
        shear0 = scene.profile.interface_shear(scene.b0, h)
        C0 = scene.rheology.interface_curvature(scene, jnp.maximum(h - b_prev, aux.dz),
                                                jnp.where(flowing, S_i, 1.0))
        return jnp.where(flowing, resolved_curvature(C0, shear0, aux.dz), 0.0)

    def locate(U, C0):
        """b of each row of U with its C0; b = 0 where C0 = 0 (no static layer)."""
        flowing = C0 > 0.0
        return jnp.where(flowing, interface(U, scene.h, jnp.where(flowing, C0, 1.0)), 0.0)

    # C0 depends on the interface itself where S or the viscosity at the interface does (mu(I),
    # side walls): an observation's C0 is then the fixed point C0 = curvature(locate(U, C0)),
    # reached from the previous block's interface by OWN_INTERFACE_ITERATIONS substitutions;
    # without them a row's C0 would be that of the previous block's end, and b would jump at every
    # block edge (docs/mui_adaptive.md). So are the b records within a block; a record once per
    # block (record_every = block, the calibration's) only seeds the next block's first guess and
    # keeps the previous record's C0 (off by about a tenth of its travel over a block, as before):
    # settling it in every block tripled the forward-mode Jacobian of a mu(I) campaign
    settles = not (scene.rheology.uniform and not scene.source.depth_dependent)

    def settle(U, C0, times):
        """C0 of each row of U (at ``times``) at its own interface, from the first guess C0 (a
        loop, not unrolled: the program stays about the size it has without it)."""
        if not settles:
            return C0
        return jax.lax.fori_loop(0, OWN_INTERFACE_ITERATIONS,
                                 lambda _, C0: curvature(locate(U, C0), times), C0)

    def observe(state, V, i, positions, holds, U_start):
        """The block's stop, b records and observations, from its K profiles V before the
        projection (the profile after step k is max(V[k], 0)) and the profile it started from."""
        m_last, t_stop, b_prev, fit_window, n_stop = state
        dt = aux.dt
        m1 = jnp.max(jax.lax.stop_gradient(V), axis=1)  # to find the stop
        m_before = jnp.concatenate([m_last[-1:], jnp.maximum(m1[:-1], 0.0)])
        stops = (m_before > 0.0) & (m1 <= 0.0)
        k = K - 1 - jnp.argmax(stops[::-1])  # the last one: the layer may start again (S < 0)
        # max U (the top cell: U increases with Z) of the n_tops profiles up to the stop's step
        # and of that step's profile before the projection: the stop's dense output, first from
        # the last four (observables.dense_crossing), refined at the end of the run from all
        # (observables.smooth_crossing)
        tops = jnp.concatenate([m_last, V[:, -1]])
        n = i * K + k  # the step from the last moving profile U^n
        window = jax.lax.dynamic_slice(tops, (k,), (n_tops + 1,))
        crossing = dense_crossing(n * dt, dt, window[-5:], valid=n >= 3)
        at_rest = m1[-1] <= 0.0
        stopped = at_rest & jnp.any(stops)
        t_stop = jnp.where(stopped, crossing, jnp.where(at_rest, t_stop, jnp.inf))
        fit_window = jnp.where(stopped, window, fit_window)
        n_stop = jnp.where(stopped, n, n_stop)
        U = jnp.maximum(V, 0.0)
        times = (i * K + jnp.arange(1, K + 1, dtype=dtype)) * dt
        guess = curvature(b_prev, times)  # C0 at the previous block's interface (settle refines)
        b_all = own = None
        if plan.track_lowest:  # b at every step: the lowest interface whatever the cadence
            own = settle(U, guess, times)
            b_out = b_all = locate(U, own)
        else:
            rec = slice(every - 1, None, every)
            C0 = guess[rec] if every == K else settle(U[rec], guess[rec], times[rec])
            b_out = locate(U[rec], C0)
        rows = (b_out, jnp.mean(U, axis=1)) if stepwise else (b_out,)  # M / h after each step

        def formed(U):  # the observations formed in the block, at their positions in it
            out = []
            UU = jnp.concatenate([U_start[None], U]) if settles else None  # steps iK .. iK + K
            for r, pos, keep, times_r, (_, lo) in zip(obs, positions, stored, obs_times, needs,
                                                      strict=True):
                if keep:
                    continue
                if not settles:  # the observation of each step, interpolated at the end
                    block = Block(U=U, C0=guess if own is None else own, b=b_all, locate=locate)
                    out.append(r.of_block(block)[pos])
                    continue
                # that of the profile interpolated to each time (the block holds step lo + 1; in
                # the first step, the observation of step 1: the end blends it with the initial
                # state's)
                n = lo.shape[0]
                hi = pos[n:]
                w = jnp.where(lo == 0, 1.0, jnp.clip(times_r / dt - lo, 0.0, 1.0))[:, None]
                Ut = (1.0 - w) * UU[hi] + w * UU[hi + 1]
                v = r.of_block(Block(U=Ut, C0=settle(Ut, curvature(b_prev, times_r), times_r),
                                     b=None, locate=locate))
                out.append(jnp.concatenate([v, v]))  # the first half is not kept
            return tuple(out)
        inside = formed(U) if b_all is not None else jax.lax.cond(
            holds, formed, lambda U: tuple(f for f, keep in zip(fills(b_out[-1]), stored,
                                                                 strict=True) if not keep), U)
        inside = iter(inside)
        # a stored observation keeps its rows and their first-guess C0, settled at the end
        values = tuple((U[pos], guess[pos]) if keep else next(inside)
                       for pos, keep in zip(positions, stored, strict=True))
        return ((jnp.maximum(tops[-n_tops:], 0.0), t_stop, b_out[-1], fit_window, n_stop),
                (rows, values))

    def observe_end(state, ends, i):
        """:func:`observe` for a block without a stop or an observation inside it: b at its end
        (``ends``: the last profile, max U of the last n_tops profiles, M / h of each step)."""
        _, t_stop, b_prev, fit_window, n_stop = state
        U_end, tops = ends[:2]
        b = locate(U_end[None], curvature(b_prev, (((i + 1) * K) * aux.dt)[None]))
        moving = jnp.max(U_end) > 0.0
        return ((tops, jnp.where(moving, jnp.inf, t_stop), b[-1], fit_window, n_stop),
                ((b, *ends[2:]), fills(b[-1])))

    def full_block(core, positions, holds):
        U, state, i = core
        U_end, V = steps((U,), i, scene, aux)
        state, out = observe(state, V, i, positions, holds, U)
        return (U_end, state, i + 1), out

    def quiet_block(core, ends):
        """A block without an observation or the stop inside it: its last profile alone (and the
        top cells of its last n_tops)."""
        _, state, i = core
        state, out = observe_end(state, ends, i)
        return (ends[0], state, i + 1), out

    @jax.checkpoint
    def run_block(core, positions, holds):
        """One block of K steps: the observables of every step are formed only where needed (b
        recorded within the block, an observation time, the stop). Otherwise the steps keep only
        the last profile; a block where the layer turns out to have stopped is run again in full."""
        if every < K or plan.track_lowest:
            return full_block(core, positions, holds)
        U, state, i = core
        # the top cells of the last n_tops profiles ride along, for the stop's dense output
        # should the layer stop early in the next block
        ends = jax.lax.cond(holds, lambda U, tops: (U, tops) + stepwise * (jnp.zeros(K, dtype),),
                            lambda U, tops: quiet_steps((U, tops), i, scene, aux), U, state[0])
        stopped = (state[0][-1] > 0.0) & (jnp.max(ends[0]) <= 0.0)
        return jax.lax.cond(holds | stopped,
                            lambda core, ends: full_block(core, positions, holds),
                            quiet_block, core, ends)

    def held(U, state):
        """The rows where no block runs (U the last profile): b = h after the stop, else the
        last b; M / h of U (second row): unchanged, so that the momentum interface is h there."""
        b = jnp.where(jnp.isfinite(state[1]), scene.h, state[2])
        return (jnp.full(per_block, b, dtype),) + stepwise * (jnp.full(K, jnp.mean(U), dtype),)

    def skip_block(core, positions, holds):
        """A block after the stop (S >= 0 from now on, so U = 0 stays 0 and b = h) or past the
        end this evaluation needs: nothing computed, b held."""
        U, state, i = core
        rows = held(U, state)
        return (U, state, i + 1), (rows, fills(rows[0][0]))

    def done(core):
        """Past the end this evaluation needs, or stopped with S >= 0 from now on."""
        i, t_stop = core[2], core[1][1]
        stopped = jnp.isfinite(t_stop) & (scene.source.future_minimum(scene, i * K * dt0) >= 0.0)
        return (i >= n_run) | (stopped if plan.stop_early else False)

    def block(carry, _, skipping=True):
        core, bufs = carry
        i = core[2]
        positions, inside = [], []
        for (need, lo), keep in zip(needs, stored, strict=True):
            pos = need - 1 - (i * K).astype(jnp.int32)
            here = (need >= 1) & (pos >= 0) & (pos < K)
            if settles and not keep:  # formed from both steps, in the block holding the second
                here = here & (jnp.arange(need.shape[0]) >= lo.shape[0])
            inside.append(here)
            positions.append(jnp.clip(pos, 0, K - 1))
        holds = jnp.any(jnp.concatenate([jnp.zeros(1, bool), *inside]))
        if skipping:
            core, (b, values) = jax.lax.cond(done(core), skip_block, run_block, core, positions,
                                             holds)
        else:
            core, (b, values) = run_block(core, positions, holds)

        def write(bufs):  # outside the conditionals, so that buffers update in place
            return tuple(masked(m, v, buf) for m, v, buf in zip(inside, values, bufs, strict=True))
        return (core, jax.lax.cond(holds, write, lambda b: b, bufs)), pack(b)

    # b and M / h of every step (the lowest interface) travel as one array (2, K) per block:
    # two outputs per block cost the forward run 8% more (bench, nz = 200)
    packed = stepwise and per_block == K

    def pack(rows):
        return (jnp.stack(rows),) if packed else rows

    U0 = scene.initial_velocity(aux.Z)
    # A flowing layer thinner than half a cell leaves every sampled U^0 at 0: at rest from t = 0
    # (until S turns negative, if it does).
    at_rest = (jnp.max(U0) <= 0.0) & (scene.source_at(0.0, scene.h) > 0.0)
    # entries never written are after the stop: U = 0, b = h; those at t = 0 are set at the end,
    # from the initial state (b0 exact)
    state = (jnp.full(n_tops, U0[-1]), jnp.where(at_rest, 0.0, jnp.inf).astype(dtype),
             scene.b0, jnp.zeros(n_tops + 1, dtype), jnp.full((), -1.0, dtype))
    carry = ((U0, state, jnp.zeros((), dtype)), fills(scene.h))
    if plan.adjoint == "reverse":
        ((_, state, _), bufs), b = jax.lax.scan(block, carry, None, length=n_blocks)
    else:
        (state, bufs), b = _while_blocks(
            block, done, lambda U, state: pack(held(U, state)), carry, n_blocks,
            ((2, K),) if packed else ((per_block,), (K,))[:1 + stepwise], dtype)
    if packed:
        b = (b[0][:, 0], b[0][:, 1])

    def stop(state, dt):
        """The stop refined by the fit over the window kept at the stop's step (once per run)."""
        _, t_stop, _, window, n = state
        return smooth_crossing(n * dt, dt, window, span, fallback=t_stop,
                               valid=jnp.isfinite(t_stop) & (n >= n_tops - 1))

    dt = aux.dt
    t_stop = stop(state, dt)
    # M = int U dZ after each step (M[0]: the initial state)
    M = scene.h * jnp.concatenate([jnp.mean(U0)[None], b[1].reshape(-1)]) if stepwise else None
    b = jnp.concatenate([scene.b0[None], b[0].reshape(-1)])  # the initial interface is exact
    t = jnp.arange(plan.n_records + 1, dtype=dtype) * (dt * every)
    steps_t = jnp.arange(plan.n_steps + 1, dtype=dtype) * dt
    if balance or momentum:  # b_k = h + (M^{k+1} - M^k) / (S(t^k) dt); b of the step where S <= 0
        h = scene.h
        # b of each step where the balance is empty: that of the step (every step recorded), or
        # the records interpolated to it
        b_steps = b[1:] if plan.track_lowest else jnp.interp(steps_t[1:], t, b)
        S = jnp.broadcast_to(_source_now(scene, aux, jnp.arange(M.shape[0] - 1) * dt),
                             b_steps.shape)
        moved = jnp.clip(h + jnp.diff(M) / (jnp.where(S > 0.0, S, 1.0) * dt), -h, h)
        lows = jnp.where(S > 0.0, moved, b_steps)
    every_b = b
    if momentum:  # at the steps' ends: the mean of the two around, and h from the stop on (the
        # mean of the step that holds the stop is below h)
        every_b = jnp.clip(jnp.concatenate([scene.b0[None], 0.5 * (lows[:-1] + lows[1:]),
                                            b[-1:]]), 0.0, scene.h)
        every_b = jnp.where(steps_t >= t_stop, scene.h, every_b)
    if plan.track_lowest:  # b of every step: the lowest of them, then the records
        if balance:
            t_c, b_min = lowest_of_balance(
                lows, dt, span, fallback=lambda: lowest_interface(steps_t, b))
        else:
            t_c, b_min = lowest_interface(steps_t, b)
        b = every_b[::every]
    else:
        b = every_b[::every] if momentum else b
        t_c, b_min = lowest_interface(t, b)
    initial = Block(U=U0[None], C0=jnp.ones(1, dtype), b=scene.b0[None],
                    locate=None)  # the initial interface is exact
    observed = {}
    for r, times, (need, lo), keep, buf in zip(obs, obs_times, needs, stored, bufs, strict=True):
        n = lo.shape[0]
        w = jnp.clip(times / dt - lo, 0.0, 1.0)
        if settles:  # the observation of the profile interpolated to its time
            if keep:
                U, C0 = buf
                w_in = jnp.where(lo == 0, 1.0, w)[:, None]  # as in the blocks
                U = (1.0 - w_in) * U[:n] + w_in * U[n:]
                C0 = C0[n:]  # the first guess of the block that holds the step after
                v = r.of_block(Block(U=U, C0=settle(U, C0, times), b=None, locate=locate))
            else:
                v = buf[n:]
            # in the first step, towards the initial state (b0 exact)
            w = w.reshape((-1,) + (1,) * (v.ndim - 1))
            first = jnp.reshape(lo == 0, w.shape)
            v0 = jnp.broadcast_to(r.of_block(initial), v.shape)
            observed[r.field] = r.combine(jnp.where(first, (1.0 - w) * v0 + w * v, v), scene)
            continue
        if keep:
            U, C0 = buf
            buf = r.of_block(Block(U=U, C0=C0, b=None, locate=locate))
        v = masked(need == 0, jnp.broadcast_to(r.of_block(initial), buf.shape), buf)
        w = w.reshape((-1,) + (1,) * (v.ndim - 1))
        observed[r.field] = r.combine((1.0 - w) * v[:n] + w * v[n:], scene)
    if momentum:  # b at given times as the records: linear between steps
        for field, times in (("snapshot_b", plan.snapshot_times),
                             ("sample_b", plan.sample_times)):
            if field in observed:
                observed[field] = jnp.interp(jnp.asarray(times, dtype), steps_t, every_b)
    for r in windows:  # the momentum means, from M of every step
        observed[r.field] = r.of_steps(M, dt, plan.t_end / plan.n_steps, scene)
    return Solution.build(
        plan, t=t, b=b, t_stop=t_stop, Z=aux.Z, U=None, lowest=(t_c, b_min),
        courant=2.0 * scene.rheology.viscosity_bound(scene) * dt / aux.dz**2, dt=dt,
        observed=observed)
