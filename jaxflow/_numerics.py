"""Small numerical helpers with derivatives that stay finite where the formula has a removable
singularity (the double-``where`` pattern)."""

from __future__ import annotations

import jax.numpy as jnp


def safe_sqrt(x):
    """sqrt with a finite (zero) derivative at 0."""
    positive = x > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_divide(a, b):
    """a / b where b != 0, else 0, with finite derivatives everywhere."""
    ok = b != 0.0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)
