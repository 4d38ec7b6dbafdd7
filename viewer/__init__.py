"""ugview: out-of-core direct volume rendering of large unstructured tetrahedral grids.

Import name ``viewer``; distribution ``ugview``. The layers point one way:
``app -> render -> preprocess / io -> model``.

The Python API (``docs/api.md``): :func:`viewer.render` (the image ``ugview render``
writes, as a NumPy array), :func:`viewer.load`, :func:`viewer.view` (the window),
:class:`viewer.Camera`, :class:`viewer.TransferFunction`, :class:`viewer.TetMesh`.
They are imported on first use: ``import viewer`` itself loads no NumPy and no GUI module.

``viewer.render`` is also the renderers' package (``viewer.render.zsweep``, ...):
calling it calls :func:`viewer.api.render`.
"""

from __future__ import annotations

import _signal  # the C module: ``signal`` imports enum first, which takes milliseconds
import os
import sys

if os.path.basename((getattr(sys, "argv", None) or [""])[0]).startswith("ugview"):
    # the console script: a Ctrl-C (or SIGTERM) while it starts leaves quietly, before any import
    # (viewer.cli.main takes over once the command runs)
    def _quit(signum: int, frame: object) -> None:
        try:
            os.write(2, b"ugview: interrupted\n")
        finally:
            os._exit(130)

    for _sig in (_signal.SIGINT, _signal.SIGTERM):
        _signal.signal(_sig, _quit)

import importlib  # noqa: E402 - after the handlers above
import types  # noqa: E402
from typing import Any  # noqa: E402

importlib.import_module("viewer.render")

__version__ = "0.1.0"

_LAZY = {"Camera": "viewer.model", "TransferFunction": "viewer.model", "TetMesh": "viewer.model",
         "load": "viewer.api", "view": "viewer.api"}


class _CallableRenderPackage(types.ModuleType):
    """``viewer.render`` stays the package its modules live in, and ``viewer.render(mesh, ...)``
    renders (:func:`viewer.api.render`)."""

    def __call__(self, mesh: Any, **kw: Any) -> Any:
        from viewer.api import render as api_render

        return api_render(mesh, **kw)


sys.modules["viewer.render"].__class__ = _CallableRenderPackage
render = sys.modules["viewer.render"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'viewer' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = ["Camera", "TetMesh", "TransferFunction", "__version__", "load", "render", "view"]
