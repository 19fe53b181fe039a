"""Registering frozen dataclasses as pytrees without re-running their validation.

JAX rebuilds pytrees from placeholders (tracers, ``object()`` sentinels, lowering metadata);
``__init__``/``__post_init__`` validation must run only when a user builds the object, so the
unflattening here bypasses ``__init__``.
"""

from __future__ import annotations

import dataclasses

import jax


def register_frozen(cls, data_fields, meta_fields):
    """Register dataclass ``cls``: ``data_fields`` are leaves, ``meta_fields`` static."""
    data_fields, meta_fields = tuple(data_fields), tuple(meta_fields)
    names = {f.name for f in dataclasses.fields(cls)}
    assert set(data_fields) | set(meta_fields) == names, (cls, names)

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(f), getattr(obj, f)) for f in data_fields]
        return children, tuple(getattr(obj, f) for f in meta_fields)

    def flatten(obj):
        return [getattr(obj, f) for f in data_fields], tuple(getattr(obj, f) for f in meta_fields)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for f, c in zip(data_fields, children):
            object.__setattr__(obj, f, c)
        for f, a in zip(meta_fields, aux):
            object.__setattr__(obj, f, a)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls
