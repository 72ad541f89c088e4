"""Frozen dataclasses that are JAX pytrees, and derivatives of pytree functions along directions.

Fields marked ``static(...)`` are part of the tree structure (hashed, never traced); every other
field is a leaf, so ``jax.grad`` of a function of the object returns an object of the same type
holding the derivatives.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap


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


def derivative_rows(f):
    """A function of arrays whose forward-mode derivatives along P directions ride as extra rows.

    ``f(values, i, scene, aux, tangents)`` takes a tuple of arrays with a leading row axis (row 0
    the value, rows 1..P its derivatives along P directions) and returns such a tuple; with
    ``tangents`` None there is one row, otherwise ``tangents`` = (scene, aux) derivatives with a
    leading axis P. The returned ``g(values, i, scene, aux)`` is ``f`` on one row, for arrays
    without the row axis, and differentiates as ``f`` would, with one rule added: under
    ``jax.vmap`` of ``jax.jvp`` (:func:`along`, ``jax.jacfwd``) the P derivatives of ``g`` come
    from a single call of ``f`` on 1 + P rows instead of P batched calls of its linearisation, so
    that a stencil advances the value and its derivatives in one fused array (the projection
    scheme's steps: ``tests/test_projection.py`` checks the rule against plain ``jax.jvp``).
    Forward mode only: reverse mode cannot transpose the rule (use ``f`` itself there).
    """
    def rows(values, tangent_values):
        return tuple(jnp.concatenate([v[None], t]) for v, t in zip(values, tangent_values,
                                                                    strict=True))

    @custom_vmap
    def one(values, i, scene, aux, dvalues, dscene, daux):  # one direction
        out = f(rows(values, tuple(d[None] for d in dvalues)), i, scene, aux,
                jax.tree_util.tree_map(lambda x: x[None], (dscene, daux)))
        return tuple(o[0] for o in out), tuple(o[1] for o in out)

    @one.def_vmap
    def _rule(size, batched, values, i, scene, aux, dvalues, dscene, daux):
        def full(x, b):
            return x if b else jnp.broadcast_to(x, (size, *jnp.shape(x)))
        args = (values, i, scene, aux, dvalues, dscene, daux)
        if any(jax.tree_util.tree_leaves(batched[:4])):  # a batch of values too: one at a time
            out = jax.vmap(one.fun)(*jax.tree_util.tree_map(full, args, tuple(batched)))
            return out, jax.tree_util.tree_map(lambda _: True, out)
        dvalues, dscene, daux = jax.tree_util.tree_map(full, args[4:], tuple(batched[4:]))
        out = f(rows(values, dvalues), i, scene, aux, (dscene, daux))
        primal, tangent = tuple(o[0] for o in out), tuple(o[1:] for o in out)
        return (primal, tangent), (tuple(False for _ in out), tuple(True for _ in out))

    @jax.custom_jvp
    def g(values, i, scene, aux):
        return tuple(o[0] for o in f(tuple(v[None] for v in values), i, scene, aux, None))

    @g.defjvp
    def _jvp(primals, tangents):
        values, i, scene, aux = primals
        dvalues, _, dscene, daux = tangents
        return one(values, i, scene, aux, dvalues, dscene, daux)

    return g
