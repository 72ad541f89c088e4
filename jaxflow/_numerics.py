"""Small numerical helpers with derivatives that stay finite where the formula has a removable
singularity (the double-``where`` pattern)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def safe_sqrt(x):
    """sqrt with a finite (zero) derivative at 0."""
    positive = x > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_divide(a, b):
    """a / b where b != 0, else 0, with finite derivatives everywhere."""
    ok = b != 0.0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


TRACED_IN_FLOAT32 = (
    "jaxflow computes in float64, which JAX can differentiate or compile only when the caller "
    "has 64-bit types on: wrap the call in `with jax.enable_x64(True):` or set "
    "jax.config.update('jax_enable_x64', True) (or plan with dtype='float32')")


def x64(function):
    """Run ``function`` with JAX's 64-bit types enabled, for its duration only.

    The solvers' default dtype is float64, which JAX creates only under ``jax_enable_x64``.
    Rather than switch the whole process at import, each entry point of the package is wrapped:
    inside, the plan's dtype is honoured and its float64 results stay float64; what the caller
    does with them outside follows the caller's own setting. A caller that already has 64-bit
    types on, or asks for ``dtype="float32"``, runs the function as it is. Traced inputs (the
    caller's ``jit``, ``grad``, ``vmap``) from a caller without 64-bit types are refused with a
    ValueError saying how to turn them on: JAX would transpose a reverse-mode derivative outside
    this function, in 32 bits, and fail on its float64 arrays.
    """
    @functools.wraps(function)
    def wrapped(*args, **kwargs):
        if jax.config.jax_enable_x64 or _float32(kwargs):
            return function(*args, **kwargs)
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(
                (args, kwargs))):
            raise ValueError(TRACED_IN_FLOAT32)
        with jax.enable_x64(True):
            return function(*args, **kwargs)
    return wrapped


def _float32(kwargs):
    """True when the call asks for single precision (``dtype=`` or a ``plan=`` of float32)."""
    plan = kwargs.get("plan")
    return kwargs.get("dtype") == "float32" or getattr(plan, "dtype", None) == "float32"

def x64_methods(cls):
    """:func:`x64` on every public method of a class (and its ``__init__``, ``__call__``)."""
    for name, member in list(vars(cls).items()):
        if callable(member) and (not name.startswith("_") or name in ("__init__", "__call__")):
            setattr(cls, name, x64(member))
    return cls
