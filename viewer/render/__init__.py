"""Renderers: the OpenCL runtime, MIR, ZSweep, out-of-core ZSweep and the image sinks.

Every renderer produces premultiplied RGBA float32 over transparent black and
delivers it tile by tile into a sink (:mod:`viewer.render.image`).
"""

from __future__ import annotations

from threading import Event


class Cancelled(Exception):
    """A render was stopped because its ``cancel`` event was set (checked between tiles/batches)."""


def check_cancel(cancel: Event | None) -> None:
    """Raise :class:`Cancelled` if the ``cancel`` event is set (every renderer's one check)."""
    if cancel is not None and cancel.is_set():
        raise Cancelled()


__all__ = ["Cancelled", "check_cancel"]
