"""Renderers: the OpenCL runtime, MIR, ZSweep, out-of-core ZSweep and the image sinks.

Every renderer produces premultiplied RGBA float32 over transparent black and
delivers it tile by tile into a sink (:mod:`viewer.render.image`).
"""

from __future__ import annotations


class Cancelled(Exception):
    """A render was stopped because its ``cancel`` event was set (checked between tiles/batches)."""


__all__ = ["Cancelled"]
