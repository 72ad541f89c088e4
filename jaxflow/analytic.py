"""The exact solution of the inviscid model with a constant source (section 3.1).

U(t, Z) = max(U^0(Z) - S t, 0)                      eq. (15)
b(t) solves U^0(b) = S t, b = h once t >= t_stop     eq. (16), closed forms of section 3.2
t_stop = U^0(h) / S                                  eq. (17)

All functions take a :class:`~jaxflow.scene.Scene` (the rheology is ignored: nu = 0) and are
differentiable with respect to its leaves. Units: t [s], Z [m], U [m/s], b [m].
"""

from __future__ import annotations

import jax.numpy as jnp


def velocity(scene, t, Z):
    """U(t, Z) [m/s] of eq. (15); broadcasts t against Z."""
    return jnp.maximum(scene.initial_velocity(Z) - scene.source_term * t, 0.0)


def stopping_time(scene):
    """t_stop = U^0(h)/S [s], eq. (17); +inf when S <= 0 (the layer never stops)."""
    S = scene.source_term
    safe = jnp.where(S > 0.0, S, 1.0)
    return jnp.where(S > 0.0, scene.surface_velocity / safe, jnp.inf)


def interface(scene, t):
    """b(t) [m]: the root of U^0(b) = S t (eq. 16), equal to h from t_stop on.

    With S < 0 (theta > delta) no static layer can exist (eq. 11): b = 0 for t > 0, the whole
    layer moving as U^0 - S t. With S = 0 nothing changes: b = b0.
    """
    S = scene.source_term
    t = jnp.asarray(t)
    u = jnp.clip(S * t, 0.0, scene.surface_velocity)
    b = scene.profile.inverse(u, scene.b0, scene.h)
    b = jnp.where(S * t >= scene.surface_velocity, scene.h, b)
    return jnp.where((S < 0.0) & (t > 0.0), 0.0, b)
