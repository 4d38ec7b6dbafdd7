"""Comparable, freezable model values (napari's evented models, without the events).

:class:`~viewer.model.camera.Camera` and
:class:`~viewer.model.transfer.TransferFunction` are ordinary mutable
dataclasses for scripts and renderers (``cam.azimuth(30)`` turns ``cam``);
:meth:`Value.frozen` gives an immutable snapshot of one: its list fields become
tuples, assignment raises :class:`FrozenError`, it hashes, and it compares by
value with any camera (or transfer function) of the same content, frozen or
not, in a few microseconds, with no JSON. The window's state holds only frozen
values, so a change is an ``!=`` and nothing can alter the state behind the
scheduler's back.

Examples
--------
>>> from viewer.model.camera import Camera
>>> a = Camera().frozen()
>>> a == Camera(), a.is_frozen
(True, True)
>>> b = a.replace(view_angle=40.0)
>>> b == a, b.is_frozen, b.view_angle
(False, True, 40.0)
>>> a.azimuth(10)
Traceback (most recent call last):
...
viewer.model.values.FrozenError: Camera is frozen: use replace(), or copy() and change the copy
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

V = TypeVar("V", bound="Value")


class FrozenError(AttributeError):
    """An assignment to a frozen model value."""


def _deep_tuple(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_deep_tuple(x) for x in v)
    return v


class Value:
    """Mixin for a dataclass declared with ``eq=False``: value equality, ``frozen()``, ``replace()``."""

    def _key(self) -> tuple:
        k = self.__dict__.get("_key_cache")   # a frozen value's, made once (the window compares
        if k is not None:                     # views every frame: a colour map's 256 points each time)
            return k
        k = tuple(_deep_tuple(getattr(self, f.name)) for f in dataclasses.fields(self))  # type: ignore[arg-type]
        if self.is_frozen:
            object.__setattr__(self, "_key_cache", k)
        return k

    def __eq__(self, other: object) -> bool:
        if other is self:
            return True
        if type(other) is not type(self):
            return NotImplemented
        return self._key() == other._key()

    def __ne__(self, other: object) -> bool:
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    def __hash__(self) -> int:
        if not self.is_frozen:
            raise TypeError(f"unhashable: a mutable {type(self).__name__} (use .frozen())")
        h = self.__dict__.get("_hash")
        if h is None:
            h = hash(self._key())
            object.__setattr__(self, "_hash", h)
        return h

    def __setattr__(self, name: str, value: Any) -> None:
        if self.__dict__.get("_frozen"):
            raise FrozenError(f"{type(self).__name__} is frozen: use replace(), or copy() and change the copy")
        object.__setattr__(self, name, value)

    @property
    def is_frozen(self) -> bool:
        return bool(self.__dict__.get("_frozen"))

    def frozen(self: V) -> V:
        """An immutable snapshot (``self`` when already frozen)."""
        if self.is_frozen:
            return self
        snap = self.copy()  # type: ignore[attr-defined]
        for f in dataclasses.fields(snap):
            object.__setattr__(snap, f.name, _deep_tuple(getattr(snap, f.name)))
        object.__setattr__(snap, "_frozen", True)
        return snap

    def replace(self: V, **changes: Any) -> V:
        """A new value with ``changes`` (validated by the constructor); frozen when ``self`` is."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        kw.update(changes)
        kw = {k: (list(map(_deep_list, v)) if isinstance(v, tuple) else v) for k, v in kw.items()}
        new = type(self)(**kw)
        return new.frozen() if self.is_frozen else new


def _deep_list(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_deep_list(x) for x in v]
    return v
