"""What is measured on a discrete velocity profile: interface position, stop, lowest interface.

The grid is cell-centred: Z_j = (j - 1/2) dZ, j = 1..nz, nz dZ = h (section 4.2). All functions are
written with ``jax.numpy``, work on one profile (vmap them for many) and are differentiable almost
everywhere; where a formula has a removable singularity a double ``where`` keeps the derivative
finite.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow._numerics import safe_sqrt


def cell_centres(h, nz, dtype=None):
    """Z_j = (j - 1/2) h / nz [m], j = 1..nz."""
    return (jnp.arange(nz, dtype=dtype) + 0.5) * (h / nz)


def interface_first_moving_cell(U, h):
    """b = (min{j : U_j > 0} - 1) dZ, eq. (31); h when the whole layer is at rest [m].

    Piecewise constant in the parameters, so its derivative is zero: prefer eq. (32).
    """
    nz = U.shape[-1]
    moving = U > 0.0
    j = jnp.argmax(moving)  # first moving cell, 0-based
    return jnp.where(jnp.any(moving), j * (h / nz), h)


def interface_position_eq32(U, h, C0):
    """b = max(Z_k - sqrt(2 U_k / C0), 0), k = min{j : U_j >= C0 dZ^2 / 2}, eq. (32) [m].

    U: velocities at the cell centres [m/s]; h: layer thickness [m]; C0: curvature of U at the
    interface [1/(m s)], S/nu for a constant viscosity (eq. 7). When no cell reaches the threshold
    the last cell is used; once every cell is at rest, b = h.

    b jumps where k changes unless U is exactly parabolic near the interface, so derivatives of
    time-integrated quantities built on it miss the jumps: use :func:`interface_position`.
    """
    nz = U.shape[-1]
    dz = h / nz
    above = U >= 0.5 * C0 * dz**2
    k = jnp.where(jnp.any(above), jnp.argmax(above), nz - 1)
    Zk = (k + 0.5) * dz
    b = jnp.maximum(Zk - safe_sqrt(2.0 * U[k] / C0), 0.0)
    return jnp.where(jnp.any(U > 0.0), b, h)


def _ramp(r):
    """C^1 step from 0 at r <= 1 to 1 at r >= 2 (smoothstep), r = sqrt(U / threshold) >= 0."""
    s = jnp.clip(r - 1.0, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def resolved_curvature(C0, shear, dz):
    """C0 of eq. (32), capped at 2 shear / dZ where the parabola is thinner than half a cell.

    The parabolic zone above the interface is about nu alpha / S thick (alpha the shear above it,
    section 4.3). When it is under half a cell the profile is linear at the cell scale, and the
    threshold C0 dZ^2 / 2 = S dZ^2 / (2 nu) exceeds the velocity of cells that already move
    (eq. (32) is then off by centimetres for nu = 1e-8 at nz = 200). With the cap, the threshold is
    the velocity one cell above the interface at shear ``shear`` [1/s], and b stays within about a
    cell; whenever the zone is resolved, C0 < 2 shear / dZ and nothing changes.
    """
    return jnp.minimum(C0, 2.0 * shear / dz)


def interface_position(U, h, C0):
    """Eq. (32) with its index selection smoothed, so that b is continuous in U [m].

    Eq. (32) takes the estimate b_j = Z_j - sqrt(2 U_j / C0) of the first cell whose velocity
    reaches C0 dZ^2 / 2, i.e. whose distance to the interface on the parabola U = (C0/2)(Z - b)^2
    (eq. 7) is at least dZ. Here the hard "first cell" becomes the weights w_j = psi_j - psi_{j-1}
    of a C^1 ramp psi_j = psi(U_j / (C0 dZ^2 / 2)) rising from 0 to 1 as that distance goes from dZ
    to 2 dZ:

        b = sum_j w_j b_j + (1 - psi_nz) h,   clipped to [0, h].

    For a parabola all b_j are equal and b is exact; a cell contributes only once its velocity is
    above the threshold, so sqrt never sees small U and the derivatives stay bounded; the last term
    takes b continuously to h as the top cell comes to rest. With psi a unit step at the threshold
    this is eq. (32) itself. Unlike eq. (32), which jumps where k changes, it gives derivatives of
    time-integrated misfits that agree with finite differences.

    """
    return interface_positions(U[None], h, C0)[0]


def interface_positions(U, h, C0):
    """:func:`interface_position` of every row of U, shape (K, nz) [m]; C0 a scalar or (K,).

    The resting floor: U >= 0 increases with Z, so the interface lies above the cells at rest.
    Counting a cell as at rest with weight 1 - s(U_j / threshold), s a C^1 smoothstep from 0 to 1
    and threshold = C0 dZ^2 / 2, gives a count n that varies continuously as cells start moving;
    b is kept above (n - 3/2) dZ. On the parabola of eq. (7) the cells below the threshold are
    those within one cell of the interface, so the floor stays a cell or more below b and does
    not act. It acts where the parabola has not formed (early in a run, or as theta -> delta where
    it is wider than the layer), and there it stops b from dropping towards the bed.

    Both row sums (the weighted estimates and the resting count) are taken by one matrix product
    with a vector of ones: on the CPU, XLA runs that far faster than a row reduction of a fused
    elementwise expression, and this reconstruction is the costliest part of a block of steps.
    """
    nz = U.shape[-1]
    dz = h / nz
    x = U / (0.5 * jnp.reshape(C0, (-1, 1)) * dz**2)  # U / threshold; one C0, or one per row
    r = safe_sqrt(x)  # the distance sqrt(2 U / C0) to the interface on the parabola, in cells
    Z = (jnp.arange(nz, dtype=U.dtype) + 0.5) * dz
    psi = _ramp(r)
    w = jnp.diff(psi, prepend=0.0, axis=-1)
    b_j = Z[None, :] - dz * r
    x = jnp.clip(x, 0.0, 1.0)
    terms = jnp.stack([w * b_j, 1.0 - x * x * (3.0 - 2.0 * x)], axis=-1)
    sums = jnp.einsum("kjm,j->km", terms, jnp.ones(nz, U.dtype))
    b = sums[:, 0] + (1.0 - psi[:, -1]) * h
    floor = (sums[:, 1] - 1.5) * dz
    return jnp.clip(jnp.maximum(b, floor), 0.0, h)


INTERFACES = {
    "continuous": interface_position,
    "eq32": interface_position_eq32,
    "eq31": lambda U, h, C0: interface_first_moving_cell(U, h),
}
#: The same reconstructions applied to every row of a (K, nz) block of profiles, C0 of shape (K,).
BATCHED_INTERFACES = {
    "continuous": interface_positions,
    "eq32": jax.vmap(interface_position_eq32, (0, None, 0)),
    "eq31": jax.vmap(INTERFACES["eq31"], (0, None, 0)),
}


def locate_crossing(t0, dt, m0, m1):
    """Time in [t0, t0 + dt] where a quantity going linearly from m0 > 0 to m1 <= 0 vanishes."""
    denom = m0 - m1
    safe = jnp.where(denom > 0.0, denom, 1.0)
    return t0 + dt * jnp.where(denom > 0.0, m0 / safe, 0.0)


def dense_crossing(t0, dt, m, valid=True, iterations=4):
    """Time near [t0, t0 + dt] where a quantity that was positive at t0 - 2 dt, t0 - dt, t0 and
    is not at t0 + dt vanishes: m = (m_{-2}, m_{-1}, m_0 > 0, m_1 <= 0).

    The stop of the projection scheme: m is max U (the top cell) of the three last moving
    profiles and of the step's profile before the projection. That last value follows another
    law than the others: in the step that stops the layer, the cell below the top is static and
    its projection takes no part in the top cell's diffusion, so the drop from m_0 to m_1 is not
    the continuation of the earlier ones (it is 10-15% smaller at 22 deg, nu = 5e-5, nz = 100).
    Interpolating to it (:func:`locate_crossing`) gives a stop whose derivative with respect to
    the parameters is off by several percent whenever the stop falls early in its step. Here the
    root is that of the quadratic through the three moving samples, extrapolated forward (a grid
    artefact left out, and the estimate continuous as the stop moves from one step to the next:
    at the switch both stencils predict the same vanishing sample, to O(dt^3) of the third
    derivative). It is found by Newton's method from the linear estimate and differentiated
    implicitly (one last Newton step with the samples' derivatives). Where ``valid`` is False
    (fewer than three moving samples) or the quadratic has no falling root in [0, 2], the linear
    estimate between m_0 and m_1 is used.
    """
    m = jnp.asarray(m)
    q = m.shape[0] - 1  # moving samples, at s = 1 - q, ..., 0
    nodes = [float(j) for j in range(1 - q, 1)]

    def p(s, m):  # the polynomial through the moving samples (Lagrange form)
        total = 0.0
        for j, sj in enumerate(nodes):
            weight = 1.0
            for sk in nodes:
                if sk != sj:
                    weight = weight * (s - sk) / (sj - sk)
            total = total + m[j] * weight
        return total

    slope = jax.grad(p)
    denom = m[-2] - m[-1]
    safe = jnp.where(denom > 0.0, denom, 1.0)
    linear = jnp.where(denom > 0.0, m[-2] / safe, 0.0)
    frozen = jax.lax.stop_gradient(m)
    s = jax.lax.stop_gradient(linear)
    for _ in range(iterations):
        d = slope(s, frozen)
        s = jnp.clip(s - p(s, frozen) / jnp.where(d < 0.0, d, -1.0), 0.0, 2.0)
    d = slope(s, frozen)
    tolerance = 64.0 * jnp.finfo(m.dtype).eps * jnp.max(jnp.abs(frozen))  # Newton converged
    ok = valid & (d < 0.0) & (jnp.abs(p(s, frozen)) <= tolerance)
    quadratic = s - p(s, m) / jnp.where(ok, d, -1.0)
    return t0 + dt * jnp.where(ok, quadratic, linear)


def smooth_crossing(t0, dt, m, span, fallback, valid=True, iterations=4):
    """The stop near [t0, t0 + dt] from a kernel-weighted fit of max U over ``span`` steps [s].

    m = (m_{1-q}, ..., m_0 > 0, m_1 <= 0): max U of the q last moving profiles, at s = 1 - q, ...,
    0 steps after t0, and of the stop's step before the projection (not used: see
    :func:`dense_crossing`); q >= span + 3. The stop is t0 + r dt, r the root of the weighted
    least-squares quadratic in x = (s - r)/span through the moving samples, with weights
    (4 x (1 + x))^2 on -1 < x < 0 and 0 elsewhere (zero with its slope at both ends). The weights
    move with the root: a sample enters and leaves the fit with zero weight and zero slope, so
    the estimate has no jump as the stop passes from one step to the next.
    :func:`dense_crossing`'s four-sample stencil jumps there, by about -4e-4 of a step at
    22 deg, nu = 5e-5, at every nz, and those jumps add up to an error of d t_stop/d nu that
    stops falling with the grid (docs/accuracy.md).

    ``fallback``: an estimate of the stop [s] (:func:`dense_crossing`'s), returned where ``valid``
    is False (fewer than q moving samples) or where the iteration does not settle on a falling
    root in [-2, 2] steps. From it, the chord method on c_0(r) (c the fit's coefficients, by
    Cramer's rule on the normal equations; the slope at the start, which includes the weights'
    motion, kept) finds the root, samples and iterates held constant; one Newton step on the
    samples themselves gives its derivative by the implicit function theorem.
    """
    m = jnp.asarray(m)
    q = m.shape[0] - 1
    nodes = jnp.arange(1 - q, 1, dtype=m.dtype)
    moving = m[:-1]

    def value(r, samples):  # c0, the weighted fit's value at s = r
        x = (nodes - r) / span
        w = jnp.where((x > -1.0) & (x < 0.0), (4.0 * x * (1.0 + x)) ** 2, 0.0)
        x2 = x * x
        terms = jnp.stack([w, w * x, w * x2, w * x2 * x, w * x2 * x2, w * samples,
                           w * x * samples, w * x2 * samples])
        # one product with a vector of ones: on the CPU, far faster than eight reductions
        s0, s1, s2, s3, s4, y0, y1, y2 = terms @ jnp.ones(q, m.dtype)
        # r in [-2, 2] keeps span - 1 >= 7 samples inside the weight: never singular
        det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
        c0 = y0 * (s2 * s4 - s3 * s3) - s1 * (y1 * s4 - s3 * y2) + s2 * (y1 * s3 - s2 * y2)
        return c0 / det

    frozen = jax.lax.stop_gradient(moving)
    r = jax.lax.stop_gradient(jnp.clip((fallback - t0) / dt, -2.0, 2.0))
    # the chord method on c0(r): the slope at the start (it includes the weights' motion) kept
    slope = jax.grad(value)(r, frozen)
    chord = jnp.where(slope < 0.0, slope, -1.0)
    for _ in range(iterations):
        r = jnp.clip(r - value(r, frozen) / chord, -2.0, 2.0)
    r = jax.lax.stop_gradient(r)
    slope = jax.grad(value)(r, frozen)
    settled = jnp.sqrt(jnp.finfo(m.dtype).eps) * jnp.max(jnp.abs(frozen))  # far above round-off
    ok = valid & (slope < 0.0) & (jnp.abs(value(r, frozen)) <= settled)
    root = r - value(r, moving) / jnp.where(ok, slope, -1.0)
    return jnp.where(ok, t0 + dt * root, fallback)


def lowest_interface(t, b):
    """(t_c, b_min): time and depth of the lowest recorded interface (Figure 9) [s, m].

    The lowest sample is refined by the vertex of the parabola through it and its two neighbours
    (any spacing), which is exact for a locally quadratic b(t). When the interface reaches the
    bed (b_min = 0, where b is clipped) it stays there for an interval; t_c is then the middle of
    the first such interval, whose ends are located continuously, by extrapolating the two
    samples before it (and after it) linearly to b = 0. At the slope or viscosity where b_min
    first reaches the bed the interval is a single point, at the vertex: t_c moves on
    continuously instead of jumping to the first sample on the bed.
    """
    i = jnp.argmin(b)
    n = b.shape[0]
    im, ip = jnp.clip(i - 1, 0, n - 1), jnp.clip(i + 1, 0, n - 1)
    t0, t1, t2 = t[im], t[i], t[ip]
    b0_, b1, b2 = b[im], b[i], b[ip]
    h01, h12, h02 = t1 - t0, t2 - t1, t2 - t0
    ok = (i > 0) & (i < n - 1) & (h01 > 0.0) & (h12 > 0.0) & (b1 > 0.0)
    s01 = (b1 - b0_) / jnp.where(ok, h01, 1.0)
    s12 = (b2 - b1) / jnp.where(ok, h12, 1.0)
    a = (s12 - s01) / jnp.where(ok, h02, 1.0)  # second divided difference: b ~ ... + a (t - t1)^2
    ok = ok & (a > 0.0)
    slope = s01 + a * h01  # derivative of the parabola at t1
    safe = jnp.where(ok, a, 1.0)
    shift = jnp.where(ok, jnp.clip(-slope / (2.0 * safe), -h01, h12), 0.0)
    t_c = t1 + shift
    b_min = b1 + jnp.where(ok, slope * shift + a * shift**2, 0.0)
    on_bed = b1 <= 0.0
    return jnp.where(on_bed, _bed_contact_middle(t, b), t_c), jnp.maximum(b_min, 0.0)


def _quadratic_fit(r, samples, span):
    """(c0, c1, c2): the least-squares quadratic c0 + c1 x + c2 x^2 in x = (s - r) / span through
    ``samples`` at s = 0, 1, ..., with weights (1 - x^2)^2 on |x| < 1 (zero with their slope at
    both ends)."""
    x = (jnp.arange(samples.shape[0], dtype=samples.dtype) - r) / span
    x2 = x * x
    return _weighted_quadratic(x, jnp.where(x2 < 1.0, (1.0 - x2) ** 2, 0.0), samples)


def _weighted_quadratic(x, w, y):
    """(c0, c1, c2): the least-squares quadratic c0 + c1 x + c2 x^2 through y at x with weights
    w, along the last axis, by Cramer's rule on the normal equations."""
    x2 = x * x
    terms = jnp.stack([w, w * x, w * x2, w * x2 * x, w * x2 * x2, w * y, w * x * y, w * x2 * y],
                      axis=-2)
    # one product with a vector of ones: on the CPU, far faster than eight reductions
    sums = terms @ jnp.ones(y.shape[-1], y.dtype)
    s0, s1, s2, s3, s4, y0, y1, y2 = (sums[..., i] for i in range(8))
    det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
    c0 = y0 * (s2 * s4 - s3 * s3) - s1 * (y1 * s4 - s3 * y2) + s2 * (y1 * s3 - s2 * y2)
    c1 = s0 * (y1 * s4 - s3 * y2) - y0 * (s1 * s4 - s3 * s2) + s2 * (s1 * y2 - y1 * s2)
    c2 = s0 * (s2 * y2 - y1 * s3) - s1 * (s1 * y2 - y1 * s2) + y0 * (s1 * s3 - s2 * s2)
    return c0 / det, c1 / det, c2 / det


def lowest_of_balance(b, dt, span, fallback, iterations=4):
    """(t_c, b_min) [s, m] from the momentum interface of every step, located continuously.

    ``b``: b_k = h + (M^{k+1} - M^k) / (S(t^k) dt) of steps k = 0, 1, ... (time (k + 1/2) dt),
    M = int U dZ: the interface of the momentum balance dM/dt = -S (h - b) (eq. 3 integrated over
    the depth, a source constant in depth), which the projection scheme keeps exactly: the
    projection gives back, cell by cell, the momentum the source takes from the cells at rest.
    On the bed it goes on below 0 (b_k = -nu dU/dZ(0) / S: the bed's friction beyond the weight
    of the layer), so it stays smooth where the interface reaches the bed. It is far smoother in
    time than the interface reconstructed from U, but not free of the grid: it steps by about
    0.01 cell each time the interface crosses a cell face. Where the interface turns (the lowest
    interface) it stays near one face for a long time, so no estimate local in time averages
    that out: the derivative of b_min is 2.5-8 times closer to the model's than with the
    reconstructed b, but does not converge with the grid either, and t_c, at the vertex of a
    curve that moves by a thousandth of a cell over ten steps, is no better
    (``docs/derivatives.md``). Nor does a wide window cure it: a weighted cubic fit over the
    time the interface takes to rise 1.5 cells from its lowest point (its width and vertex
    solved together, then differentiated implicitly) cut the rms error of d t_c/d nu at
    nz = 200 and 400 from 73 and 43% to 31 and 26%, and of d b_min/d nu from 3.1 and 1.6% to
    2.2 and 1.1%, and converged no better. The samples themselves carry the defect: at nz = 100
    b_min passes the face at 3.0 mm between nu = 5.06e-5 and 5.067e-5 m^2/s, and there the
    derivative of every such estimate jumps (by a factor 2 for the cubic fit) — the cells the
    lowest interface stops in change, and with them the discrete trajectory after it. An
    estimate in the parameters does converge: :func:`jaxflow.smoothing.smoothed`
    (``docs/smoothed_derivatives.md``).

    t_c is the vertex of the weighted quadratic fit (:func:`_quadratic_fit`) over +-``span``
    steps around it, found by the chord method from the lowest sample and differentiated
    implicitly (one last Newton step on the samples), and b_min = max(fit value there, 0). A fit
    over many steps has the derivative of sums of M at smooth weights; a single b_k has the jumpy
    derivative of the cells the projection stops in its step. On the bed (fit value < 0), t_c is
    the middle of the time on the bed, its ends the roots of the same fits around them (b_k
    crossing 0), where the fit's half-width below 0 exceeds ``span`` steps, the vertex where it
    is below span / 2, and a smooth blend of the two between: t_c moves on continuously where
    b_min first reaches the bed, and then is the middle of the contact as in
    :func:`lowest_interface`. ``fallback`` (:func:`lowest_interface` of the reconstructed b) is
    returned where the window does not fit in the run (the lowest interface within span + 3 steps
    of its start or end) or the iteration does not settle; a function returning it is called only
    then.
    """
    n = b.shape[0]
    half = span + 3
    q = 2 * half + 1
    dtype = b.dtype
    frozen_b = jax.lax.stop_gradient(b)
    i = jnp.argmin(frozen_b)
    fits = (i >= half) & (i + half <= n - 1)
    start = jnp.clip(i - half, 0, max(n - q, 0))
    window = jax.lax.dynamic_slice(b, (start,), (min(q, n),))
    frozen = jax.lax.stop_gradient(window)

    def value(r, samples):
        return _quadratic_fit(r, samples, span)[0]

    def slope(r, samples):
        return _quadratic_fit(r, samples, span)[1]

    r = (i - start).astype(dtype)
    chord = jax.grad(slope)(r, frozen)
    chord = jnp.where(chord > 0.0, chord, 1.0)
    for _ in range(iterations):
        r = jnp.clip(r - slope(r, frozen) / chord, half - 2.0, half + 2.0)
    r = jax.lax.stop_gradient(r)
    curvature = jax.grad(slope)(r, frozen)
    ok = fits & (curvature > 0.0) & (jnp.abs(slope(r, frozen)) <= 1e-6 * curvature)
    r = r - slope(r, window) / jnp.where(ok, curvature, 1.0)  # the implicit function theorem
    c0, _, c2 = _quadratic_fit(r, window, span)
    t_vertex = (start + r + 0.5) * dt
    # the time on the bed around the vertex, its ends fitted in the same way
    idx = jnp.arange(n)
    before = jnp.max(jnp.where((idx < i) & (frozen_b >= 0.0), idx, -1))  # last sample off it
    after = jnp.min(jnp.where((idx > i) & (frozen_b >= 0.0), idx, n))  # first one off it again

    def crossing(j):
        """Where the fit vanishes near samples j, j + 1 (b_j >= 0 > b_{j+1} or the reverse), in
        steps from t = dt / 2; between the samples linearly where the window does not fit."""
        j = jnp.clip(j, 0, n - 2)
        drop = frozen_b[j] - frozen_b[j + 1]
        linear = j + frozen_b[j] / jnp.where(drop != 0.0, drop, 1.0)
        at = jnp.clip(j - half, 0, max(n - q, 0))
        near = jax.lax.dynamic_slice(b, (at,), (min(q, n),))
        still = jax.lax.stop_gradient(near)
        r = linear - at
        chord = jax.grad(value)(r, still)
        chord = jnp.where(chord != 0.0, chord, 1.0)
        for _ in range(iterations):
            r = jnp.clip(r - value(r, still) / chord, half - 2.0, half + 2.0)
        r = jax.lax.stop_gradient(r)
        rate = jax.grad(value)(r, still)
        good = ((j >= half) & (j + 1 + half <= n - 1) & (rate != 0.0)
                & (jnp.abs(value(r, still)) <= 1e-6 * jnp.abs(rate)))
        r = r - value(r, near) / jnp.where(good, rate, 1.0)
        return jnp.where(good, at + r, linear)

    def middle(_):
        enter = jnp.where(before >= 0, crossing(before), -0.5)  # on the bed from t = 0
        leave = jnp.where(after < n, crossing(after - 1), n - 0.5)
        return (0.5 * (enter + leave) + 0.5) * dt
    # its fits only where the fit reaches below 0 (a select under vmap, a branch otherwise)
    t_middle = jax.lax.cond(jax.lax.stop_gradient(c0) < 0.0, middle, lambda _: t_vertex, None)
    # the fit's half-width below 0, in steps (safe_sqrt: finite derivatives off the bed)
    width = span * safe_sqrt(jnp.maximum(-c0, 0.0) / jnp.where(c2 > 0.0, c2, 1.0))
    x = jnp.clip(2.0 * width / span - 1.0, 0.0, 1.0)
    blend = x * x * (3.0 - 2.0 * x)
    t_c = (1.0 - blend) * t_vertex + blend * jnp.where(blend > 0.0, t_middle, t_vertex)
    found = (t_c, jnp.maximum(c0, 0.0))
    if not callable(fallback):
        return tuple(jnp.where(ok, a, f) for a, f in zip(found, fallback, strict=True))
    # the fallback computed only where it is taken (a select under vmap, a branch otherwise)
    return jax.lax.cond(ok, lambda: found, lambda: tuple(
        jnp.asarray(v, dtype) for v in fallback()))


def _bed_contact_middle(t, b):
    """The middle of the first interval where b = 0, its ends extrapolated from the samples."""
    n = b.shape[0]
    index = jnp.arange(n)
    first = jnp.argmax(b <= 0.0)  # first sample on the bed
    leaving = (index > first) & (b > 0.0)
    back = jnp.where(jnp.any(leaving), jnp.argmax(leaving), n)  # first sample off it again

    def crossing(j, k, lo, hi):
        """Where the line through samples j, k reaches b = 0, within [t[lo], t[hi]]."""
        j, k = jnp.clip(j, 0, n - 1), jnp.clip(k, 0, n - 1)
        db = b[k] - b[j]
        ok = (db != 0.0) & (t[k] != t[j])
        root = t[j] - b[j] * (t[k] - t[j]) / jnp.where(ok, db, 1.0)
        lo_t, hi_t = t[jnp.clip(lo, 0, n - 1)], t[jnp.clip(hi, 0, n - 1)]
        return jnp.where(ok, jnp.clip(root, lo_t, hi_t), hi_t)

    start = jnp.where(first >= 2, crossing(first - 2, first - 1, first - 1, first), t[first])
    end = jnp.where(back + 1 < n, crossing(back + 1, back, back - 1, back), t[n - 1])
    return 0.5 * (start + end)


def threshold_height(U, h, u_threshold):
    """Lowest height [m] where U(Z) reaches ``u_threshold`` [m/s] (linear between cell centres).

    The experiments defined the interface this way, with a 1 cm/s threshold (section 3.3).
    U is taken as 0 at the bed and constant above the last centre (dU/dZ = 0 at Z = h); if the
    threshold is never reached, h. Continuous in U for a profile increasing in Z.
    """
    nz = U.shape[-1]
    dz = h / nz
    Zn = jnp.concatenate([jnp.zeros(1, U.dtype), (jnp.arange(nz, dtype=U.dtype) + 0.5) * dz,
                          jnp.full(1, h, U.dtype)])
    Un = jnp.concatenate([jnp.zeros(1, U.dtype), U, U[-1:]])
    above = Un >= u_threshold
    k = jnp.clip(jnp.argmax(above), 1, nz + 1)
    lo, hi = Un[k - 1], Un[k]
    step = hi - lo
    frac = jnp.clip((u_threshold - lo) / jnp.where(step > 0.0, step, 1.0), 0.0, 1.0)
    z = Zn[k - 1] + frac * (Zn[k] - Zn[k - 1])
    return jnp.where(jnp.any(above), z, h)


# --- What the projection driver observes at given times ----------------------------------------


class Block(NamedTuple):
    """What a block of steps shows an observation: profiles U [m/s] of shape (n, nz) (after the
    projection), the C0 of eq. (32) of each row [1/(m s)], shape (n,), and b [m] of each row when
    the driver has it already (else None: reconstruct it with ``locate(U, C0)``)."""

    U: object
    C0: object
    b: object
    locate: object


@dataclasses.dataclass(frozen=True)
class AtTimes:
    """A quantity wanted at given times [s], the driver's observation contract.

    The driver finds, at run time, the two steps around each time, hands the observation their
    profiles as a :class:`Block` (``of_block``), keeps what it returns, and interpolates it
    linearly in time between the two steps. Where C0 of eq. (32) depends on the interface (mu(I),
    side walls) it hands instead the profile interpolated linearly to the time, with C0 at that
    profile's own interface: b interpolated between steps would give a misfit on an adaptive time
    grid a kink each time an observation time passes a step (``docs/mui_adaptive.md``); within the
    first step it still interpolates between the initial state and step 1. At t = 0 it hands the
    initial state (b = b0 exact).
    Where a run skips its blocks after the stop it hands a layer at rest (U = 0, b = h). The
    result, shape (len(times), ...), fills the ``Solution`` field ``field``, or
    ``Solution.observed[field]`` for a field the Solution does not have. Adding an observable is
    a subclass with ``of_block`` (pure ``jax.numpy``, row by row), passed in
    ``jaxflow.plan(..., observe=(MyObservable(times, "name"),))``.
    """

    times: tuple
    field: str
    #: True for an observation a scheme with time steps forms from M after every step
    #: (:meth:`WindowedInterface.of_steps`) rather than at :meth:`nodes`
    stepwise = False

    def of_block(self, block: Block):
        raise NotImplementedError

    def reach(self):
        """The latest time [s] the run must reach for this observation."""
        return float(max(self.times, default=0.0))

    def nodes(self):
        """The times [s] the driver evaluates ``of_block`` at (the observation's own times)."""
        return self.times

    def combine(self, values, scene=None):
        """The result from the values at :meth:`nodes` (as they are); ``scene`` is the scene
        simulated (traced: its parameters may be differentiated)."""
        return values


class Profiles(AtTimes):
    """U(Z) at the times (``Solution.U``)."""

    def of_block(self, block):
        return block.U


class Interface(AtTimes):
    """b at the times, reconstructed by the plan's interface rule (``snapshot_b``,
    ``sample_b``)."""

    def of_block(self, block):
        return block.b if block.b is not None else block.locate(block.U, block.C0)


HANN_VARIANCE = 1.0 / 3.0 - 2.0 / math.pi**2  # of WindowedInterface's weight cos^2(pi x / 2)
#: WindowedInterface(travel > 0): iterations of the half-widths from the model's b; each fits b'
#: and b'' over a window (the first: half_width) ...
MODEL_WIDTH_ITERATIONS = 2
#: ... over FIT_SPAN times the width the last one chose: a fit over the width itself made the
#: widths, and with them the misfit, rough at relative parameter steps below 1e-3 (the Taylor
#: remainder of tests/test_calibration.py fell with order 1.4 instead of 2 at nz = 20)
FIT_SPAN = 4.0
#: ... every step of a widest window up to about this many steps (WindowedInterface.stride);
MODEL_POINTS = 512
#: ... beyond, M interpolated between steps at this many nodes that move with each window, for
#: the fits and the mean (on a fixed grid of strides of steps the d b(0.3 s)/d nu error stopped
#: falling at nz = 400: 0.048% against 0.012%, and rose to 0.079% at 800). 193 nodes: the
#: midpoint weights' variance, their spread within an interval included, exceeds HANN_VARIANCE
#: by 7e-5 relative (97: 2.8e-4)
MODEL_NODES = 193
#: WindowedInterface's nodes per window, by method (measured: docs/derivatives.md)
WINDOW_POINTS = {"momentum": 25, "profile": 97}


@dataclasses.dataclass(frozen=True)
class WindowedInterface(Interface):
    """b averaged over a time window around each time, with a Hann (cos^2) weight [m].

    The reconstructed b(t) of the projection scheme wiggles by a few hundredths of a cell each
    time the interface crosses a cell, and the derivative of b at a fixed time with respect to the
    parameters carries that wiggle at full size, whatever the grid (``docs/derivatives.md``). A
    window spanning a few cells of interface travel averages the wiggle out; its cost is the bias
    of any smoothing, about 0.13 ``half_width``^2 b''(t) (the Hann weight's variance), which a
    window of a few cells makes smaller than a cell where b(t) is smooth.

    ``method``: what is averaged.

    * ``"momentum"`` (default): b from the momentum balance. Eq. (3) integrated over (b, h), with
      U = dU/dZ = 0 at the interface and dU/dZ = 0 at the surface, gives dM/dt = -S(t) (h - b)
      for M = int_b^h U dZ and a source constant in depth; the projection scheme keeps this
      balance exactly (the projection restores, cell by cell, the momentum the source removes
      from the cells at rest). The weighted mean of b is then sum_k c_k [h + (M_{k+1} - M_k) /
      (S(t_{k+1/2}) (t_{k+1} - t_k))], c_k the Hann weight at the midpoints: it needs only the
      profile sums, it is as exact as M (an integral, far smoother in the parameters than any
      pointwise reconstruction), and it stays within a fraction of a cell up to the stop
      (``docs/derivatives.md``). The projection scheme sums over every step in the window
      (:meth:`of_steps`, from M after each step, one number per step that the driver keeps
      anyway), so it takes no nodes; each time gathers the steps of its widest window, or,
      with ``travel`` > 0 and a widest window of many steps, M at MODEL_NODES nodes that move
      with it (the Jacobian of the twin campaign: 1.6 times that of b at the data times with
      widths as given, ``docs/window_cost.md``); the exact scheme sums
      over :meth:`nodes`. Sources varying in
      depth (side walls) are refused; with a source varying in time, S must keep away from 0
      within each window.
    * ``"profile"``: the mean of the plan's reconstruction of b from U at the nodes (any source).

    ``travel`` [m] (>= 0, momentum only) > 0 lets the model choose each half-width from its own
    b(t) (:meth:`_model_widths`): ``travel`` of interface travel each side where b moves,
    narrowed where b turns so that the smoothing bias stays below ``bias`` [m] (one, or one per
    time; default inf), within ``half_width``, which is then the widest a window may be
    (scheme 'projection' only: the exact scheme's b has no wiggle to average and is refused a
    width it cannot choose). Widths from the model need no estimate of the interface's speed
    and follow it as the parameters move, smoothly: d b(0.3 s)/d nu at 1.5 cells (22 deg,
    nu = 5e-5) is 0.30, 0.10, 0.030, 0.012, 0.0037% from the smooth reference at nz = 50, 100,
    200, 400, 800 (0.23, 0.091, 0.029, 0.012, 0.004% with the width fixed at the measured
    speed; ``benchmarks/derivatives.py``, ``tests/test_derivatives.py``).

    ``half_width`` [s] (> 0; one for all times or one per time), ``points``: nodes per window
    (odd, >= 5; default :data:`WINDOW_POINTS` of the method; the projection scheme's momentum
    mean ignores them). The reconstructed b wiggles at each cell the interface crosses, and its
    mean needs the nodes to resolve that: 1.0% error on d b(0.3 s)/d nu with 25 nodes, 0.31%
    with 49, 0.09% with 97 at nz = 200 (``docs/derivatives.md``). The window is shortened to fit
    in t >= 0 (at t = 0 it is b0, exact); a plan runs on to the end of the last window
    (:meth:`reach`). ``benchmarks/derivatives.py`` uses 1.5 and 3 cells of travel; a
    campaign's ``interface_window = N`` uses ``travel`` = N cells with ``bias`` a tenth of each
    point's sigma.
    """

    half_width: float | tuple = 0.0
    points: int | None = None
    method: str = "momentum"
    travel: float = 0.0
    bias: float | tuple = math.inf

    def _offsets(self):
        x = np.linspace(-1.0, 1.0, self.points)
        w = np.cos(0.5 * np.pi * x) ** 2
        t = np.asarray(self.times, float)
        half = np.minimum(np.asarray(self.half_width, float), t)
        return t[:, None] + half[:, None] * x[None], w / w.sum()

    def __post_init__(self):
        if self.method not in WINDOW_POINTS:
            raise ValueError(f"WindowedInterface: method = {self.method!r}; valid: 'momentum' "
                             "or 'profile'")
        if self.points is None:
            object.__setattr__(self, "points", WINDOW_POINTS[self.method])
        widths = np.atleast_1d(np.asarray(self.half_width, dtype=object))
        for w in widths:
            if not (isinstance(w, (int, float)) and 0.0 < w < np.inf):
                raise ValueError(f"WindowedInterface: half_width = {w!r} s; valid range "
                                 "0 < half_width < inf")
        if widths.size not in (1, len(self.times)):
            raise ValueError(f"WindowedInterface: {widths.size} half-widths for "
                             f"{len(self.times)} times; give one, or one per time")
        if not (isinstance(self.points, int) and self.points >= 5 and self.points % 2 == 1):
            raise ValueError(f"WindowedInterface: points = {self.points!r}; valid: an odd "
                             "integer >= 5")
        if not (isinstance(self.travel, (int, float)) and 0.0 <= self.travel < np.inf):
            raise ValueError(f"WindowedInterface: travel = {self.travel!r} m; valid range "
                             "0 <= travel < inf (0: the half-widths as given)")
        if self.travel > 0.0 and self.method != "momentum":
            raise ValueError("WindowedInterface: travel > 0 (half-widths from the model's own "
                             f"interface) needs method = 'momentum', not {self.method!r}")
        biases = np.atleast_1d(np.asarray(self.bias, dtype=object))
        for v in biases:
            if not (isinstance(v, (int, float)) and v > 0.0):
                raise ValueError(f"WindowedInterface: bias = {v!r} m; valid range 0 < bias <= inf")
        if biases.size not in (1, len(self.times)):
            raise ValueError(f"WindowedInterface: {biases.size} biases for {len(self.times)} "
                             "times; give one, or one per time")

    @property
    def stepwise(self):
        """True when a scheme with time steps forms the mean from M of every step
        (:meth:`of_steps`) rather than at :meth:`nodes`: the momentum mean."""
        return self.method == "momentum"

    def reach(self):
        """The latest time [s] a window needs: the run must reach it (a window cut by the end
        of the run would take M as constant past it, b = h there)."""
        t = np.asarray(self.times, float)
        return float(np.max(t + np.minimum(np.asarray(self.half_width, float), t), initial=0.0))

    def of_steps(self, M, dt, dt_min, scene):
        """The momentum mean from M = int_b^h U dZ [m^2/s] after every step, M[k] at t = k dt
        (k = 0 the initial state): sum_k c_k [h + (M_{k+1} - M_k) / (S(t_{k+1/2}) dt)], c_k the
        Hann weight at the step midpoints t_{k+1/2} normalised over the window, a Riemann sum of
        the weight (smooth, vanishing at the window's ends with its slope) over every step in it.
        dt [s] may be traced (an adaptive plan: the weights follow the steps, continuously);
        dt_min [s], a number, bounds it from below and fixes the steps gathered per window.
        With ``travel`` > 0 and a widest window of more than about MODEL_POINTS steps
        (:meth:`stride` > 1), the fits that choose the widths and the mean take b between
        MODEL_NODES nodes that move with each window instead (:func:`_node_intervals`): each
        time gathers about 3 x 2 x MODEL_NODES numbers however wide its widest window."""
        t = np.asarray(self.times, float)
        half = np.minimum(np.asarray(self.half_width, float) * np.ones_like(t), t)
        dtype = M.dtype
        n = M.shape[0] - 1  # steps recorded
        G = int(min(n, math.ceil(2.0 * float(half.max(initial=0.0)) / dt_min) + 2))
        width = jnp.asarray(np.where(half > 0, half, 1.0), dtype)
        if self.stride(G) > 1:  # nodes that move with each window, not every step of it
            times = jnp.asarray(t, dtype)
            width = self._model_widths(
                width, lambda span: _node_intervals(M, dt, times, span, scene), dt)
            _, c, b_j = _node_intervals(M, dt, times, width, scene)
        else:  # every step of the widest window
            k = jnp.clip(jnp.floor(jnp.asarray(t - half, dtype) / dt), 0, n - G).astype(
                jnp.int32)[:, None] + jnp.arange(G, dtype=jnp.int32)[None]  # (times, G)
            mid = (k.astype(dtype) + 0.5) * dt
            offset = mid - jnp.asarray(t, dtype)[:, None]
            b_k = from_balance(scene, M[k + 1] - M[k], scene.source_at(mid, 0.0), dt)
            # a window that holds no midpoint (narrower than a step): b of the two steps around
            # t, interpolated linearly
            tent = jnp.maximum(1.0 - jnp.abs(offset) / dt, 0.0)

            def weights(width):
                x = offset / width[:, None]
                c = jnp.where(jnp.abs(x) < 1.0, jnp.cos(0.5 * jnp.pi * x) ** 2, 0.0)
                return x, jnp.where(jnp.any(c > 0.0, axis=1, keepdims=True), c, tent)

            if self.travel > 0.0:
                width = self._model_widths(width, lambda span: (*weights(span), b_k), dt)
            c, b_j = weights(width)[1], b_k
        b = jnp.sum(c * b_j, axis=1) / jnp.sum(c, axis=1)
        return jnp.where(jnp.asarray(half > 0.0), b, scene.b0)

    def stride(self, steps):
        """Above 1 where :meth:`of_steps` takes M at nodes instead of every step of a window
        that may span ``steps`` steps: 1 with the half-widths as given; with ``travel`` > 0,
        steps // MODEL_POINTS (at least 1): the widest window a width may take is far wider
        than the width the model chooses where b moves, and every step of it cost the twin's
        Jacobian 18.5 times that of b at the data times (``docs/window_cost.md``)."""
        return max(1, steps // MODEL_POINTS) if self.travel > 0.0 else 1

    def _model_widths(self, widest, sample, step):
        """Half-widths [s] from the model's own interface (``travel`` > 0): the w that gives
        1/w^2 = (b'/travel)^2 + HANN_VARIANCE |b''| / (2 bias) + 1/w_max^2, w_max =
        ``half_width``, with b' and b'' of the weighted least-squares quadratic through the b_k
        over a window (first w_max, then FIT_SPAN w of the last iterate, within w_max;
        MODEL_WIDTH_ITERATIONS in all). The first term makes the window ``travel`` each side
        where b moves, the second keeps its smoothing bias, HANN_VARIANCE w^2 b''/2, below
        ``bias`` where b turns; as a sum of squares, smooth in b' and b'' (|b''| as
        sqrt(b''^2 + e^2), e a thousandth of the curvature whose cap is w_max), it makes the
        widths, and the means, differentiable functions of the parameters: the widths follow
        the run, not the data. Each width is then sqrt(w^2 + (3 step)^2), ``step`` [s] the
        spacing of the b_k, so that a window spans at least six of them, with w_max^2 -
        (3 step)^2 in place of w_max^2 above so that it stays within ``half_width``.
        ``sample(span)``: (x, c, b) of the fit over t +- span, b at x half-spans, weights c."""
        dtype = widest.dtype
        inverse_bias = 1.0 / (np.asarray(self.bias, float) * np.ones(len(self.times)))
        cap = 0.5 * HANN_VARIANCE * jnp.asarray(inverse_bias, dtype)  # [1/(m s^2)]
        least = (3.0 * step) ** 2
        floor = 1.0 / jnp.maximum(widest**2 - least, 0.01 * widest**2)
        e = 1e-3 * floor / jnp.where(cap > 0.0, cap, 1.0)  # a curvature [m/s^2] of no effect
        span = widest  # of the fit
        for _ in range(MODEL_WIDTH_ITERATIONS):
            x, c, b_k = sample(span)
            # a window of fewer than three b (a time within the first steps) fits no quadratic:
            # there the width is the widest one (both terms 0), and the fit is made with weights
            # 1 only to keep its derivative finite
            ok = jnp.sum(c > 0.0, axis=1) >= 3
            _, c1, c2 = _weighted_quadratic(x, jnp.where(ok[:, None], c, 1.0), b_k)
            speed = jnp.where(ok, c1, 0.0) / span
            curvature = 2.0 * jnp.where(ok, c2, 0.0) / span**2
            inverse = ((speed / self.travel) ** 2 + cap * jnp.sqrt(curvature**2 + e**2) + floor)
            width = jnp.sqrt(1.0 / inverse + least)
            span = 1.0 / jnp.sqrt(1.0 / (FIT_SPAN * width) ** 2 + 1.0 / widest**2)
        return width

    def of_block(self, block):
        if self.method == "profile":
            return super().of_block(block)
        return jnp.mean(block.U, axis=-1)  # M / h (a layer at rest: 0)

    def nodes(self):
        return tuple(self._offsets()[0].ravel().tolist())

    def combine(self, values, scene=None):
        if self.method == "profile":
            weights = self._offsets()[1]
            return values.reshape(len(self.times), self.points) @ weights.astype(values.dtype)
        if scene is None or scene.source.depth_dependent:
            raise ValueError("WindowedInterface: method = 'momentum' needs a source constant in "
                             "depth (the balance dM/dt = -S (h - b)); use method = 'profile'")
        if self.travel > 0.0:
            raise ValueError(f"WindowedInterface: travel = {self.travel!r} m needs the steps of "
                             "scheme 'projection'; valid here: travel = 0 (the half-widths "
                             "as given)")
        nodes, _ = self._offsets()
        span = np.diff(nodes, axis=1)  # (times, points - 1), 0 where the window is empty (t = 0)
        mid = 0.5 * (nodes[:, 1:] + nodes[:, :-1])
        x = np.linspace(-1.0, 1.0, self.points)
        c = np.cos(0.25 * np.pi * (x[1:] + x[:-1])) ** 2  # the Hann weight at the midpoints
        c = c / c.sum()
        dtype = values.dtype
        M = scene.h * values.reshape(nodes.shape)
        S = scene.source_at(jnp.asarray(mid, dtype), 0.0)
        empty = span <= 0.0
        step = jnp.asarray(np.where(empty, 1.0, span), dtype)
        b = from_balance(scene, M[:, 1:] - M[:, :-1], S, step) @ jnp.asarray(c, dtype)
        return jnp.where(jnp.asarray(empty[:, 0]), scene.b0, b)


def _node_intervals(M, dt, t, width, scene):
    """(x, c, b) over t +- width [s] on MODEL_NODES nodes spread evenly over each window, which
    move with its width, continuously: b of the balance over each interval between nodes, M
    linear between steps (b constant within a step, as the steps give it; M[k] at k dt),
    exactly; x its midpoint in half-widths, c the Hann weight there."""
    n = M.shape[0] - 1
    dtype = M.dtype
    x = jnp.linspace(-1.0, 1.0, MODEL_NODES, dtype=dtype)
    nodes = jnp.clip(t[:, None] + width[:, None] * x[None], 0.0, n * dt)
    at = nodes / dt
    k = jnp.clip(jnp.floor(jax.lax.stop_gradient(at)), 0, n - 1).astype(jnp.int32)
    M_at = M[k] + (at - k.astype(dtype)) * (M[k + 1] - M[k])
    span = jnp.diff(nodes, axis=1)
    mid = 0.5 * (nodes[:, 1:] + nodes[:, :-1])
    b = from_balance(scene, jnp.diff(M_at, axis=1), scene.source_at(mid, 0.0),
                     jnp.where(span > 0.0, span, 1.0))
    x_mid = jnp.broadcast_to(0.5 * (x[1:] + x[:-1]), b.shape)
    return x_mid, jnp.cos(0.5 * jnp.pi * x_mid) ** 2, b


def from_balance(scene, dM, S, span):
    """b [m] over a span [s] from the momentum balance dM/dt = -S (h - b): h + dM / (S span),
    clipped to [0, h]; h where S = 0."""
    ok = S != 0.0
    b = scene.h + dM / (jnp.where(ok, S, 1.0) * span)
    return jnp.clip(jnp.where(ok, b, scene.h), 0.0, scene.h)


def requests(plan):
    """What a plan asks the driver to observe: profiles and b at the snapshot times, b at the
    sample times, then the plan's own ``observe``."""
    return (Profiles(tuple(plan.snapshot_times), "U"),
            Interface(tuple(plan.snapshot_times), "snapshot_b"),
            Interface(tuple(plan.sample_times), "sample_b"), *plan.observe)
