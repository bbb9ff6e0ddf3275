"""References to objects that are imported on first use: a registry row names a function by ``"module:name"`` when
importing it at once would be slow or would make the importing module depend on the one it names."""

from __future__ import annotations

import importlib
from typing import Any

Ref = Any
"""A callable (or other object), or ``"package.module:name"`` naming one."""


def resolve_ref(ref: Ref) -> Any:
    """The object a :data:`Ref` names: ``"pkg.mod:name"`` is imported now, anything else is itself."""
    if isinstance(ref, str):
        module, sep, attr = ref.partition(":")
        if not sep or not module or not attr:
            raise ValueError(f"{ref!r} is not a reference of the form 'package.module:name'")
        return getattr(importlib.import_module(module), attr)
    return ref


__all__ = ["Ref", "resolve_ref"]
