"""The one pytree mechanism of the package: frozen dataclasses whose static fields are declared
once, in the field itself.

``@pytree_dataclass`` makes a frozen dataclass a pytree. Every field is a leaf (traced under
jit, batched by vmap, differentiated by grad) unless declared with

  * ``static_field()``: part of the tree's structure (hashed into jit's cache key, so a change
    recompiles). Only what changes shapes or code: a convention, a mode, a cycle count.
  * ``label_field()``: carried along but *not* part of the structure: two trees that differ
    only in a label have equal tree definitions, so they stack into one batch and share one
    compiled program (a robot's ``name``). A rebuilt tree takes the label of the first one.

JAX rebuilds pytrees from placeholders (tracers, ``object()`` sentinels), so unflattening
bypasses ``__init__`` and ``__post_init__``: validation runs only when a user builds the object.
"""

from __future__ import annotations

import dataclasses

import jax

_KIND = "mrel_jax.pytree"


def static_field(**kwargs):
    """A dataclass field that is static (part of the tree structure)."""
    return dataclasses.field(metadata={**kwargs.pop("metadata", {}), _KIND: "static"}, **kwargs)


def label_field(**kwargs):
    """A dataclass field carried as metadata that never distinguishes two trees."""
    return dataclasses.field(metadata={**kwargs.pop("metadata", {}), _KIND: "label"}, **kwargs)


class _Labels(tuple):
    """Label values in the aux data: equal to any other labels tuple, so they never split a
    treedef (nor a jit cache entry)."""

    def __eq__(self, other):
        return isinstance(other, _Labels)

    def __ne__(self, other):
        return not self.__eq__(other)

    def __hash__(self):
        return hash(_Labels)


def field_kinds(cls) -> dict:
    """``{field name: "leaf" | "static" | "label"}`` of a `pytree_dataclass`."""
    return {f.name: f.metadata.get(_KIND, "leaf") for f in dataclasses.fields(cls)}


def pytree_dataclass(cls=None, **dataclass_kwargs):
    """Decorator: a frozen dataclass registered as a pytree (see the module docstring)."""

    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True, eq=False, **dataclass_kwargs)(cls)
        kinds = field_kinds(cls)
        leaves = tuple(n for n, k in kinds.items() if k == "leaf")
        static = tuple(n for n, k in kinds.items() if k == "static")
        labels = tuple(n for n, k in kinds.items() if k == "label")

        def flatten_with_keys(obj):
            children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaves]
            return children, (tuple(getattr(obj, n) for n in static),
                              _Labels(getattr(obj, n) for n in labels))

        def flatten(obj):
            return ([getattr(obj, n) for n in leaves],
                    (tuple(getattr(obj, n) for n in static),
                     _Labels(getattr(obj, n) for n in labels)))

        def unflatten(aux, children):
            obj = object.__new__(cls)
            for n, c in zip(leaves, children):
                object.__setattr__(obj, n, c)
            for names, values in zip((static, labels), aux):
                for n, v in zip(names, values):
                    object.__setattr__(obj, n, v)
            return obj

        jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
        return cls

    return wrap if cls is None else wrap(cls)


def is_traced(*values) -> bool:
    """Whether any leaf of ``values`` is a tracer (the object is being built inside jit/grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(values))
