"""The exact solution of the inviscid model (nu = 0) for any source S(t, Z) (sections 3 and 5).

Per depth. With nu = 0, eqs. (12)-(13), the static extension U = 0 on [0, b] and condition (6)
leave each height Z on its own: dU/dt = -S while it moves, and at rest it stays at rest while
S >= 0 and moves off at once where S < 0 (full erosion, section 5). This is the Skorokhod problem
for U >= 0 driven by U^0(Z) - A(t, Z). With

    A(t, Z) = int_0^t S(s, Z) ds,    M(t, Z) = max(0, max_{s <= t} A(s, Z))             (A1)

its solution is U = U^0 - A + L with L = max(0, M - U^0), the least nondecreasing push that keeps
U >= 0 (it grows only while U = 0), i.e.

    U(t, Z) = max(U^0(Z), M(t, Z)) - A(t, Z).                                           (A2)

Interface, S independent of Z (eqs. 14, 49). A height is at rest when U = 0: when A(t) = M(t) (A
at its running maximum) and U^0(Z) <= A(t). So, with (U^0)^{-1} the closed forms of section 3.2
((U^0)^{-1}(0) = b0),

    b(t) = (U^0)^{-1}(A(t)) if A(t) = M(t) < U^0(h);  h if A(t) = M(t) >= U^0(h);
    b(t) = 0 if A(t) < M(t).                                                            (A3)

While A is below its running maximum the whole layer flows (b = 0), the eroded part
[0, (U^0)^{-1}(M)] as a plug at M - A, which refreezes at once when A comes back to M: b jumps
from 0 to (U^0)^{-1}(M), then rises again (redeposition).

Final rest. U increases with Z, so the layer is at rest when U(t, h) = 0. With
tau = sup{t : S(t, h) < 0} (0 if there is none) A(., h) is nondecreasing after tau, and

    t_stop = min{t >= tau : A(t, h) >= max(M(tau, h), U^0(h))},                         (A4)

+inf when that is beyond the horizon searched or S < 0 again later (``future_minimum``).

Reductions. S constant > 0: A = S t = M, (A2) is eq. (15), (A3) eq. (16), tau = 0 and (A4) is
eq. (17). S constant < 0: M = 0 > A for t > 0, so b = 0 and U = U^0 - S t. S = 0: b = b0.

Running maximum, exactly. Over [0, t] the maximum of A is at 0, at t or at a root of S. Between
the source's knots S(., Z) is affine, or has a monotone rate (``Source.time_shape``, at most one
curved term), so splitting each interval at the root of dS/dt gives pieces on which S(., Z) is
monotone, holding one root at most, found by bisection to the float spacing (:func:`pieces`). The
derivative of M is dA/dp at the argmax, where dA/dt = S = 0 (envelope theorem): candidate times
are not differentiated. t_stop comes from a bisection and one Newton step on A(t, h) = level,
whose derivative is the implicit one, dt_stop/dp = -(dA/dp - dlevel/dp)/S(t_stop, h).

Depth-dependent S = S_t(t) + sigma(Z), sigma nonincreasing (side walls; terms varying in both t
and Z are refused). Then U^0 - A and M - A increase with Z, and the static set is
[0, min(z1, z2)]:

    z1 = sup{Z : U^0(Z) <= A(t, Z)}         (the deposition front: U^0(z1) = A(t, z1))
    z2 = sup{Z : A(t, Z) = M(t, Z)} = sup{Z : sigma(Z) >= C(t)},
    C(t) = sup_{0 <= s < t} (A_t(s) - A_t(t)) / (t - s)                                 (A5)

(the erosion front: A(t) >= A(s) for all s <= t). The chord slope in C is stationary where
N(s) = S_t(s) (t - s) + A_t(s) - A_t(t) = 0, and dN/ds = (t - s) dS_t/ds, so each monotone piece
of S_t holds one such s at most, where the chord slope equals -S_t(s); C is the largest of these,
-A_t(t)/t (s = 0) and -S_t(t) (s -> t). z1 and z2 are bisections in Z with implicit derivatives.

All functions take a :class:`~jaxflow.scene.Scene` (the rheology is ignored: nu = 0) and are
differentiable with respect to its leaves, the source's included. Units: t [s], Z [m], U, A, M
[m/s], S [m/s^2], b [m].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxflow._numerics import x64

#: Bisection halvings: 2^-64 of the widest bracket (the default horizon, 100 s) is 5e-18 s, and of
#: h (0.02 m) 1e-21 m, below the float64 spacing of the roots sought (they then stall harmlessly
#: on adjacent floats).
BISECTION_STEPS = 64
#: Default end [s] of the time window searched for the final rest (``timegrid.MAX_TIME``).
HORIZON = 100.0
#: Ulps of A within which A is taken at its running maximum (:func:`at_maximum`). A bed velocity
#: M - A below it (1e-15 m/s for A ~ 1 m/s) lasts ~1e-8 s after a maximum of A.
ROUND_OFF = 8


def check_source(scene):
    """Raise ValueError unless the exact solution covers the scene's source (module doc)."""
    source = scene.source
    if source.time_shape not in ("affine", "monotone_rate"):
        raise ValueError(
            "scheme 'analytic' needs a source whose extrema in time it can locate exactly (at "
            f"most one curved term such as 'front'); got terms {[m.name for m in source.terms()]};"
            " use the projection scheme (nu > 0)")
    if any(m.time_dependent and m.depth_dependent for m in source.terms()):
        raise ValueError("scheme 'analytic' supports sources whose depth-dependent terms do not "
                         "depend on time; use the projection scheme (nu > 0)")


@x64
def velocity(scene, t, Z):
    """U(t, Z) [m/s] of eq. (A2) (eq. (15) for a constant S); broadcasts t against Z."""
    check_source(scene)
    t, Z = _same_rank(_float(t), _float(Z))
    A = scene.source.integral(scene, t, Z)
    return jnp.maximum(scene.initial_velocity(Z), running_maximum(scene, t, Z)) - A


@x64
def interface(scene, t):
    """b(t) [m]: eq. (A3) (eq. (16) for a constant S > 0), or min(z1, z2) of eq. (A5).

    With S < 0 no static layer can exist (eq. 11): b = 0 while A is below its running maximum.
    With S = 0 nothing changes: b = b0.
    """
    check_source(scene)
    t = _float(t)
    if scene.source.depth_dependent:
        return _interface_depth_dependent(scene, t)
    Z = jnp.zeros((1,) * t.ndim, t.dtype)  # any height: S does not depend on it
    A = scene.source.integral(scene, t, Z)
    top = scene.surface_velocity
    b = scene.profile.inverse(jnp.clip(A, 0.0, top), scene.b0, scene.h)
    b = jnp.where(A >= top, scene.h, b)
    return jnp.where(at_maximum(A, running_maximum(scene, t, Z)), b, 0.0)


def at_maximum(A, M):
    """A = M up to ``ROUND_OFF`` ulps: A(t) and A at a root of S come from different operations,
    and their round-off must not read as erosion (it would, wherever A is flat at its maximum)."""
    return A >= M - ROUND_OFF * jnp.finfo(jnp.result_type(A)).eps * (jnp.abs(A) + jnp.abs(M))


@x64
def stopping_time(scene, horizon=HORIZON):
    """t_stop [s]: eq. (17) for a constant S (+inf when S <= 0), eq. (A4) otherwise.

    horizon: end [s] of the window searched for the final rest (+inf when it is later), used for
    sources that are not constant.
    """
    if scene.constant_source:
        S = scene.source_term
        safe = jnp.where(S > 0.0, S, 1.0)
        return jnp.where(S > 0.0, scene.surface_velocity / safe, jnp.inf)
    check_source(scene)
    return _final_rest(scene, horizon)


@x64
def running_maximum(scene, t, Z, horizon=None):
    """M(t, Z) = max(0, max_{s <= t} A(s, Z)) [m/s], eq. (A1); t and Z of the same rank.

    horizon: a time [s] >= every t (default max t); the roots of S are sought up to it.
    """
    t, Z = _float(t), _float(Z)
    M = jnp.maximum(scene.source.integral(scene, t, Z), 0.0)
    if not scene.source.time_dependent:
        return M  # A linear in t at each height: its maximum is at 0 or t
    if not scene.source.depth_dependent:
        Z = jnp.zeros((1,) * Z.ndim, t.dtype)  # one set of roots serves every height
    frozen = jax.lax.stop_gradient(scene)
    if horizon is None:
        horizon = jnp.max(jax.lax.stop_gradient(t))
    roots = _source_roots(frozen, pieces(frozen, horizon), jax.lax.stop_gradient(Z))
    A_roots = scene.source.integral(scene, roots, Z[None])  # envelope: roots not differentiated
    earlier = jnp.where(roots < t[None], A_roots, -jnp.inf)  # t itself is in M already
    return jnp.maximum(M, jnp.max(earlier, axis=0))


def pieces(scene, horizon):
    """Edges 0 = e_0 <= ... <= e_P = horizon [s] of intervals on which S(., Z) is monotone.

    The source's knots, and between two knots the root of dS/dt when one term is curved
    (``time_shape = "monotone_rate"``): the affine terms add their chord slope to its rate.
    Not differentiated (pass a stop-gradient scene).
    """
    source = scene.source
    H = jnp.asarray(horizon)
    knots = jnp.clip(source.knots(scene).astype(H.dtype), 0.0, H)
    edges = jnp.sort(jnp.concatenate([jnp.zeros(1, H.dtype), knots, H[None]]))
    if source.time_shape == "affine":
        return edges
    lo, hi = edges[:-1], edges[1:]
    width = jnp.where(hi > lo, hi - lo, 1.0)
    affine = [m for m in source.terms() if m.time_shape == "affine"]
    curved = [m for m in source.terms() if m.time_shape != "affine"]
    slope = sum(((m.value(scene, hi, scene.h) - m.value(scene, lo, scene.h)) / width
                 for m in affine), jnp.zeros_like(lo))

    def rate(t):
        return slope + sum(jax.jvp(lambda s, m=m: m.value(scene, s, scene.h), (t,),
                                   (jnp.ones_like(t),))[1] for m in curved)

    turn = _boundary(lambda t: rate(t) > 0.0, lo, hi)
    return jnp.sort(jnp.concatenate([edges, turn]))


def _final_rest(scene, horizon):
    """Eq. (A4) at the free surface, with the implicit derivative (module doc)."""
    frozen = jax.lax.stop_gradient(scene)
    source, h = frozen.source, frozen.h
    H = jnp.asarray(horizon, jnp.asarray(h).dtype)
    edges = pieces(frozen, H)
    lo, hi = edges[:-1], edges[1:]

    def S(t):
        return source.value(frozen, t, h)

    def A(t):
        return source.integral(frozen, t, h)

    upcrossing = _boundary(lambda t: S(t) >= 0.0, lo, hi)
    last_negative = jnp.where(S(hi) < 0.0, hi, jnp.where(S(lo) < 0.0, upcrossing, 0.0))
    tau = jnp.max(last_negative)
    level = jnp.maximum(running_maximum(scene, tau, scene.h, horizon=H), scene.surface_velocity)
    fixed_level = jax.lax.stop_gradient(level)
    t0 = jnp.where(A(tau) >= fixed_level, tau, _boundary(lambda t: A(t) >= fixed_level, tau, H))
    rested = (A(H) >= fixed_level) & (source.future_minimum(frozen, H) >= 0.0)
    rate = S(t0)
    t_stop = t0 - (scene.source.integral(scene, t0, scene.h) - level) / jnp.where(
        rate > 0.0, rate, 1.0)
    return jnp.where(rested, t_stop, jnp.inf)


def _interface_depth_dependent(scene, t):
    """b = min(z1, z2) of eq. (A5); b0 at t = 0."""
    frozen = jax.lax.stop_gradient(scene)
    positive = t > 0.0
    t = jnp.where(positive, t, 1.0)  # keeps the t = 0 branch (and its derivative) finite
    b = jnp.minimum(_deposition_front(scene, frozen, t), _erosion_front(scene, frozen, t))
    return jnp.where(positive, b, scene.b0)


def _deposition_front(scene, frozen, t):
    """z1: U^0(z1) = A(t, z1) (0 if A(t, 0) < 0, h if U^0(h) <= A(t, h))."""
    def gap(s, Z):
        return s.initial_velocity(Z) - s.source.integral(s, t, Z)

    zero, top = jnp.zeros_like(t), jnp.full_like(t, frozen.h)
    Z = _boundary(lambda Z: gap(frozen, Z) > 0.0, zero, top)
    Z = _implicit(Z, gap(scene, Z), lambda Z: gap(frozen, Z))
    return jnp.where(gap(frozen, zero) > 0.0, 0.0,
                     jnp.where(gap(frozen, top) <= 0.0, scene.h, Z))


def _erosion_front(scene, frozen, t):
    """z2: sigma(z2) = C(t) (h if C <= sigma(h), 0 if C > sigma(0))."""
    def sigma(s, Z):
        return sum((m.value(s, 0.0, Z) for m in s.source.terms() if m.depth_dependent),
                   jnp.zeros_like(Z))

    C = _chord_supremum(scene, frozen, t)
    fixed_C = jax.lax.stop_gradient(C)
    zero, top = jnp.zeros_like(t), jnp.full_like(t, frozen.h)
    Z = _boundary(lambda Z: sigma(frozen, Z) >= fixed_C, zero, top)
    Z = _implicit(Z, sigma(scene, Z) - C, lambda Z: sigma(frozen, Z) - fixed_C)
    return jnp.where(C <= sigma(frozen, top), scene.h, jnp.where(C > sigma(frozen, zero), 0.0, Z))


def _chord_supremum(scene, frozen, t):
    """C(t) of eq. (A5), for t > 0."""
    def S_t(s, x):
        return sum((m.value(s, x, s.h) for m in s.source.terms() if not m.depth_dependent),
                   jnp.zeros_like(x))

    def A_t(s, x):
        return sum((m.integral(s, x, s.h) for m in s.source.terms() if not m.depth_dependent),
                   jnp.zeros_like(x))

    fixed_t = jax.lax.stop_gradient(t)[None]  # s is not differentiated (envelope)
    edges = pieces(frozen, jnp.max(fixed_t)).reshape((-1,) + (1,) * t.ndim)
    lo, hi = jnp.minimum(edges[:-1], fixed_t), jnp.minimum(edges[1:], fixed_t)
    A_end = A_t(frozen, t)[None]

    def N(s):
        return S_t(frozen, s) * (t[None] - s) + A_t(frozen, s) - A_end

    N_lo, N_hi = N(lo), N(hi)
    valid = ((N_lo > 0.0) & (N_hi < 0.0)) | ((N_lo < 0.0) & (N_hi > 0.0))
    s = _boundary(lambda s: N(s) > 0.0, lo, hi)
    gap = t[None] - s
    chord = (A_t(scene, s) - A_t(scene, t)[None]) / jnp.where(gap > 0.0, gap, 1.0)
    # value -S_t(s) (free of the cancellation in the chord), derivative of the chord (envelope)
    stationary = jax.lax.stop_gradient(-S_t(frozen, s)) + chord - jax.lax.stop_gradient(chord)
    inner = jnp.max(jnp.where(valid, stationary, -jnp.inf), axis=0)
    return jnp.maximum(jnp.maximum(-S_t(scene, t), -A_t(scene, t) / t), inner)


def _implicit(Z, F, residual):
    """Z, a root of ``residual`` (not differentiated), carrying dZ/dp = -(dF/dp)/(dF/dZ) by the
    implicit function theorem: F is the residual at Z as a function of the parameters."""
    slope = jax.jvp(residual, (Z,), (jnp.ones_like(Z),))[1]
    slope = jax.lax.stop_gradient(slope)
    return Z - (F - jax.lax.stop_gradient(F)) / jnp.where(slope != 0.0, slope, 1.0)


def _source_roots(frozen, edges, Z):
    """Per piece and height, shape (P,) + Z.shape: the root of S(., Z) in the piece, or a point
    of it when S keeps its sign there (a harmless candidate for the maximum of A)."""
    shape = (edges.shape[0] - 1,) + Z.shape
    lo = jnp.broadcast_to(edges[:-1].reshape((-1,) + (1,) * Z.ndim), shape)
    hi = jnp.broadcast_to(edges[1:].reshape((-1,) + (1,) * Z.ndim), shape)
    return _boundary(lambda t: frozen.source.value(frozen, t, Z[None]) > 0.0, lo, hi)


def _boundary(predicate, lo, hi):
    """Elementwise on [lo, hi]: the first point where ``predicate`` differs from its value at lo,
    to the float spacing (hi if it never does). The predicate must change once at most."""
    lo, hi = jnp.broadcast_arrays(lo, hi)
    first = predicate(lo)

    def halve(_, bracket):
        a, b = bracket
        m = 0.5 * (a + b)
        same = predicate(m) == first
        return jnp.where(same, m, a), jnp.where(same, b, m)

    return jax.lax.fori_loop(0, BISECTION_STEPS, halve, (lo, hi))[1]


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def _same_rank(t, Z):
    rank = max(t.ndim, Z.ndim)
    return (t.reshape((1,) * (rank - t.ndim) + t.shape),
            Z.reshape((1,) * (rank - Z.ndim) + Z.shape))
