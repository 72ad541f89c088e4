"""Derivatives of the model at a scale above the grid's: a least-squares slope over a window.

Some outputs of the projection scheme are smooth functions of the parameters only at a scale
coarser than the grid. The lowest interface (t_c, b_min) is the clearest case: where the interface
turns it stays near one cell face for a long time, the cells the scheme stops in change as the
parameters move, and the exact derivative of the discrete map (what ``jax.grad`` gives) is off the
model's by 40-100% for t_c at nz = 100-400, with no sign of converging (``docs/derivatives.md``).
No estimate local in time cures it (:func:`jaxflow.observables.lowest_of_balance`); one in the
parameters does: :func:`smoothed` keeps the values of a function and replaces its derivative by
the slope of the least-squares line through its values over a window of each parameter. The
wiggle of the value (a fraction of a percent of t_c) then enters the derivative divided by the
window, and it shrinks as the grid refines; the window's own bias is about (w^2 / 10) f''' / f'
relative for a half-width w (equally spaced points; w^2 / 6 for the two ends alone).

The cost is ``points`` runs per parameter, vmapped, for a derivative (forward or reverse mode,
every parameter at once: the Jacobian does not depend on the direction asked for); the value
alone costs one run. ``docs/smoothed_derivatives.md`` measures the error against the grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

#: relative half-width of the window by default: 5% of each parameter
HALF_WIDTH = 0.05
#: values along each parameter's window by default
POINTS = 17


def smoothed(f, half_width=HALF_WIDTH, points=POINTS):
    """``f`` with its values kept and its derivative the least-squares slope over a window.

    f: a function of one argument p (an array or a pytree of float arrays: the parameters), to
    arrays or a pytree of float arrays, traceable and vmappable (e.g. an output of
    ``jaxflow.simulate`` on a fixed plan). half_width: the window's half-width along each
    parameter, a float (relative: that fraction of |p_i|, which must then be nonzero) or a pytree
    like p of positive absolute half-widths (the parameters' units: an angle in radians wants
    one, 5% of 26 deg being 1.3 deg); points: values per window, equally spaced over
    [p_i - w_i, p_i + w_i] (>= 3).

    Returns g with g(p) = f(p) and d g / d p_i = sum_k s_k f(p + s_k w_i e_i) / (w_i sum s_k^2),
    s_k equally spaced over [-1, 1] (the slope of the least-squares line through the window's
    values), which forward and reverse mode both use (``jax.jvp``, ``jax.jacfwd``,
    ``jax.grad``); a second derivative is that of this slope. The plan of a run inside f must
    hold every point of the window (a fixed plan made at the largest viscosity of it).
    """
    points = int(points)
    if points < 3:
        raise ValueError(f"points = {points} is too few for a slope; valid range points >= 3")
    relative = isinstance(half_width, (int, float))
    if relative and not 0.0 < half_width < 1.0:
        raise ValueError(f"half_width = {half_width!r} (relative) is out of range; valid range "
                         "0 < half_width < 1, or absolute half-widths as a pytree like p")
    if not relative:
        for w in jax.tree_util.tree_leaves(half_width):
            w = np.asarray(w, float)
            if not (np.all(w > 0.0) and np.all(np.isfinite(w))):
                raise ValueError(f"half_width = {w.tolist()} is out of range; valid range: "
                                 "positive and finite half-widths in the parameters' units")
    # offsets in [-1, 1], exactly antisymmetric: s_k = (k - c) / c, c = (points - 1) / 2
    centre = (points - 1) / 2
    offsets = (np.arange(points) - centre) / centre

    @jax.custom_jvp
    def g(p):
        return f(p)

    @g.defjvp
    def g_jvp(primals, tangents):
        (p,), (v,) = primals, tangents
        x, unravel = ravel_pytree(p)
        if relative:
            w = half_width * jnp.abs(x)
        else:
            w, _ = ravel_pytree(jax.tree_util.tree_map(
                lambda a, b: jnp.broadcast_to(jnp.asarray(b, x.dtype), jnp.shape(a)), p,
                half_width))
        w = jax.lax.stop_gradient(w)
        x0 = jax.lax.stop_gradient(x)
        n = x.shape[0]
        s = offsets.astype(x.dtype)
        # every parameter's window: (n, points, n) points of the parameters
        X = x0[None, None, :] + (s[None, :, None] * w[:, None, None]) * jnp.eye(n, dtype=x.dtype)[
            :, None, :]

        def flat(xx):
            return ravel_pytree(f(unravel(xx)))[0]
        Y = jax.vmap(flat)(X.reshape(n * points, n)).reshape(n, points, -1)
        # the slope from the pairs (s, -s): exactly 0 where f does not change along the window
        half = points // 2
        rise = Y[:, points - half:] - Y[:, :half][:, ::-1]
        J = jnp.einsum("k,ikm->im", s[points - half:], rise) / (jnp.sum(s * s) * w[:, None])
        y = f(p)
        _, unravel_out = ravel_pytree(y)
        dv, _ = ravel_pytree(v)
        return y, unravel_out(dv.astype(J.dtype) @ J)

    return g
