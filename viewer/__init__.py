"""ugview: out-of-core direct volume rendering of large unstructured tetrahedral grids.

Import name ``viewer``; distribution ``ugview``. The layers point one way:
``app -> render -> preprocess / io -> model``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__version__ = "0.1.0"

if TYPE_CHECKING:
    from viewer.model import TetMesh


def load(path: str, scalar: str | None = None, q: str | None = None) -> TetMesh:
    """Read any supported mesh file (PLOT3D, meshio formats, ``.ugm``) into a validated :class:`TetMesh`.

    ``q`` names a PLOT3D solution file when it is not found by name beside the grid.
    """
    from viewer.io import load as _load

    return _load(path, scalar=scalar, q=q)
