"""What is measured on a discrete velocity profile: interface position, stop, lowest interface.

The grid is cell-centred: Z_j = (j - 1/2) dZ, j = 1..nz, nz dZ = h (section 4.2). All functions are
written with ``jax.numpy``, work on one profile (vmap them for many) and are differentiable almost
everywhere; where a formula has a removable singularity a double ``where`` keeps the derivative
finite.
"""

from __future__ import annotations

import jax.numpy as jnp


def cell_centres(h, nz, dtype=None):
    """Z_j = (j - 1/2) h / nz [m], j = 1..nz."""
    return (jnp.arange(nz, dtype=dtype) + 0.5) * (h / nz)


def _safe_sqrt(x):
    positive = x > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def interface_first_moving_cell(U, h):
    """b = (min{j : U_j > 0} - 1) dZ, eq. (31); h when the whole layer is at rest [m].

    Piecewise constant in the parameters, so its derivative is zero: prefer eq. (32).
    """
    nz = U.shape[-1]
    moving = U > 0.0
    j = jnp.argmax(moving)  # first moving cell, 0-based
    return jnp.where(jnp.any(moving), j * (h / nz), h)


def interface_position(U, h, C0):
    """b = max(Z_k - sqrt(2 U_k / C0), 0), k = min{j : U_j >= C0 dZ^2 / 2}, eq. (32) [m].

    U: velocities at the cell centres [m/s]; h: layer thickness [m]; C0: curvature of U at the
    interface [1/(m s)], S/nu for a constant viscosity (eq. 7).
    Near the free surface, when no cell reaches the threshold, the last cell is used (this keeps
    b continuous there); once every cell is at rest, b = h.
    """
    nz = U.shape[-1]
    dz = h / nz
    above = U >= 0.5 * C0 * dz**2
    k = jnp.where(jnp.any(above), jnp.argmax(above), nz - 1)
    Zk = (k + 0.5) * dz
    b = jnp.maximum(Zk - _safe_sqrt(2.0 * U[k] / C0), 0.0)
    return jnp.where(jnp.any(U > 0.0), b, h)


def locate_crossing(t0, dt, m0, m1):
    """Time in [t0, t0 + dt] where a quantity going linearly from m0 > 0 to m1 <= 0 vanishes."""
    denom = m0 - m1
    safe = jnp.where(denom > 0.0, denom, 1.0)
    return t0 + dt * jnp.where(denom > 0.0, m0 / safe, 0.0)


def lowest_interface(t, b):
    """(t_c, b_min): time and depth of the lowest recorded interface (Figure 9) [s, m].

    The minimum of the samples is refined by the vertex of the parabola through it and its two
    neighbours (uniform spacing), which is exact for a locally quadratic b(t).
    """
    i = jnp.argmin(b)
    n = b.shape[0]
    inner = (i > 0) & (i < n - 1)
    im, ip = jnp.clip(i - 1, 0, n - 1), jnp.clip(i + 1, 0, n - 1)
    bm, b0, bp = b[im], b[i], b[ip]
    curv = bm - 2.0 * b0 + bp
    ok = inner & (curv > 0.0)
    safe = jnp.where(ok, curv, 1.0)
    shift = jnp.where(ok, 0.5 * (bm - bp) / safe, 0.0)  # in units of the sample spacing, |.| <= 1/2
    spacing = t[ip] - t[i]
    t_c = t[i] + shift * spacing
    b_min = b0 - jnp.where(ok, 0.125 * (bm - bp) ** 2 / safe, 0.0)
    return t_c, b_min
