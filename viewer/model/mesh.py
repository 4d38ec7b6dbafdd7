"""The indexed tetrahedral mesh every layer shares (DESIGN.md section 2)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class TetMesh:
    """Linear tetrahedra with one scalar per vertex.

    Parameters
    ----------
    points : (n, 3) float32
    cells : (t, 4) int64 or int32, indices into ``points``
    scalar : (n,) float32
    scalar_name : name of the scalar field (e.g. ``"density"``)

    Examples
    --------
    >>> import numpy as np
    >>> m = TetMesh(np.eye(4, 3, k=-1, dtype=np.float32), np.array([[0, 1, 2, 3]]),
    ...             np.arange(4, dtype=np.float32))
    >>> m.n_points, m.n_cells
    (4, 1)
    """

    points: np.ndarray
    cells: np.ndarray
    scalar: np.ndarray
    scalar_name: str = "scalar"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32).reshape(-1, 3)
        cells = np.asarray(self.cells)
        if cells.dtype not in (np.int32, np.int64):
            cells = cells.astype(np.int64)
        self.cells = np.ascontiguousarray(cells).reshape(-1, 4)
        self.scalar = np.ascontiguousarray(self.scalar, dtype=np.float32).reshape(-1)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.cells.shape[0])

    @property
    def bounds(self) -> tuple[float, float, float, float, float, float]:
        """``(xmin, xmax, ymin, ymax, zmin, zmax)``, VTK order."""
        if self.n_points == 0:
            return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        lo = self.points.min(axis=0).astype(float)
        hi = self.points.max(axis=0).astype(float)
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])

    @property
    def scalar_range(self) -> tuple[float, float]:
        if self.scalar.size == 0:
            return (0.0, 0.0)
        return (float(self.scalar.min()), float(self.scalar.max()))

    def signed_volumes(self) -> np.ndarray:
        """Six times the signed volume of every cell, float64 (positive = right-handed)."""
        p = self.points.astype(np.float64)
        a, b, c, d = (p[self.cells[:, k]] for k in range(4))
        return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
