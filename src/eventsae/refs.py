"""References to objects that are imported on first use: a registry row names a function by ``"module:name"`` when
importing it at once would be slow or would make the importing module depend on the one it names."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Sequence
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


class LiveNames(Sequence[str]):
    """A tuple of names read from a registry each time it is used (``names()``), so that a row registered after
    import is seen by every module that imported the view."""

    def __init__(self, names: Callable[[], tuple[str, ...]]):
        self._names = names

    def __getitem__(self, i):  # pyright: ignore[reportIncompatibleMethodOverride]
        return self._names()[i]

    def __len__(self) -> int:
        return len(self._names())

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __contains__(self, name: object) -> bool:
        return name in self._names()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and tuple(self) == tuple(other)

    def __hash__(self) -> int:
        return hash(self._names())

    def __repr__(self) -> str:
        return repr(self._names())


__all__ = ["Ref", "resolve_ref", "LiveNames"]
