"""Frozen dataclasses that are JAX pytrees, and derivatives of pytree functions along directions.

Fields marked ``static(...)`` are part of the tree structure (hashed, never traced); every other
field is a leaf, so ``jax.grad`` of a function of the object returns an object of the same type
holding the derivatives.
"""

from __future__ import annotations

import dataclasses

import jax


def static(default=dataclasses.MISSING):
    """A field that is part of the pytree structure rather than a traced leaf."""
    return dataclasses.field(default=default, metadata={"static": True})


def pytree_dataclass(cls):
    """Decorator: a frozen dataclass registered with ``jax.tree_util.register_dataclass``.

    Instances are also built by JAX when it unflattens a tree (with tracers, gradients or
    placeholders as leaves), so the classes must not validate in ``__post_init__``; validation
    lives in :mod:`jaxflow.validation` and runs where the values are concrete.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def along(f, primals, tangents):
    """(f(*primals), the derivatives of f along P directions) in forward mode.

    ``tangents`` is None (no derivatives: the second item is None) or a tuple like ``primals`` whose
    leaves carry a leading axis P; the derivatives come with a leading axis P on every leaf of the
    output, f(*primals) without it (computed once, not once per direction).
    """
    if tangents is None:
        return f(*primals), None
    return jax.vmap(lambda *t: jax.jvp(f, primals, t), out_axes=(None, 0))(*tangents)
