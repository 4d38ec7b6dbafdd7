"""Generated meshes: the demo mesh, small oracle meshes for renderer tests, subdivision.

Every mesh here is a validated :class:`~viewer.model.mesh.TetMesh` with
positively oriented cells (``signed_volumes() > 0``), no unused vertices and
a float32 scalar. Hexahedral grids are split into 5 tetrahedra with the split
alternating by the parity of ``i + j + k`` so that shared faces conform (the
same split the PLOT3D importer uses).
"""

from __future__ import annotations

import numpy as np

from viewer.model.mesh import TetMesh
from viewer.preprocess.subdivide import subdivide  # re-exported: "generate subdivide"

__all__ = ["constant_cube", "cube_5tets", "demo_mesh", "holed_mesh", "layers", "single_tet", "slivers",
           "subdivide"]

# Hex corner (dx, dy, dz) -> local number b = dx + 2 dy + 4 dz.
# Even hexes: central tet on the even-bit-sum corners 0, 3, 5, 6; corner tets at 1, 2, 4, 7.
_EVEN = np.array([[0, 3, 5, 6], [1, 0, 3, 5], [2, 0, 3, 6], [4, 0, 5, 6], [7, 3, 5, 6]])
# Odd hexes: central tet on 1, 2, 4, 7; corner tets at 0, 3, 5, 6.
_ODD = np.array([[1, 2, 4, 7], [0, 1, 2, 4], [3, 1, 2, 7], [5, 1, 4, 7], [6, 2, 4, 7]])


def orient_positive(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Swap two vertices of every negatively oriented cell so all signed volumes are > 0."""
    p = points.astype(np.float64)
    a, b, c, d = (p[cells[:, k]] for k in range(4))
    neg = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    cells = cells.copy()
    cells[neg, 1], cells[neg, 2] = cells[neg, 2], cells[neg, 1].copy()
    return cells


def hex_grid_tets(grid: np.ndarray, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Split the hexes of a structured grid into 5 conforming tetrahedra each.

    Parameters
    ----------
    grid : (ni, nj, nk, 3) vertex positions (i fastest is not required; indexing is ``grid[i, j, k]``)
    keep : (ni-1, nj-1, nk-1) bool, hexes to keep (default all)

    Returns
    -------
    points (n, 3) float32 of the used vertices only, cells (t, 4) int64, positively oriented.
    """
    ni, nj, nk, _ = grid.shape
    if keep is None:
        keep = np.ones((ni - 1, nj - 1, nk - 1), bool)
    i, j, k = (a.astype(np.int64) for a in np.nonzero(keep))
    corner = np.stack([((i + dx) * nj + (j + dy)) * nk + (k + dz)
                       for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], axis=1)  # local b = dx+2dy+4dz
    odd = ((i + j + k) & 1).astype(bool)
    cells = np.where(odd[:, None, None], corner[:, _ODD], corner[:, _EVEN]).reshape(-1, 4)
    used, cells = np.unique(cells, return_inverse=True)
    points = grid.reshape(-1, 3)[used].astype(np.float32)
    cells = cells.reshape(-1, 4).astype(np.int64)
    return points, orient_positive(points, cells)


def _grid(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1)


def _centres(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    def mid(a: np.ndarray) -> np.ndarray:
        return (a[1:] + a[:-1]) / 2
    return _grid(mid(x), mid(y), mid(z))


def demo_scalar(p: np.ndarray) -> np.ndarray:
    """A smooth field with structure: three Gaussian blobs and a swirl around the z axis, in about [0, 1]."""
    p = p.astype(np.float64)
    blobs = ((0.55, 0.5, 0.1, 0.9, 0.25), (-0.6, -0.45, -0.2, 0.7, 0.3), (0.5, -0.6, 0.3, 0.5, 0.2))
    s = np.zeros(len(p))
    for cx, cy, cz, amp, width in blobs:
        s += amp * np.exp(-((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 + (p[:, 2] - cz) ** 2) / width ** 2)
    r = np.hypot(p[:, 0], p[:, 1])
    swirl = 0.25 * (1 + np.sin(3 * np.arctan2(p[:, 1], p[:, 0]) + 6 * r + 2 * p[:, 2])) * np.exp(-r)
    return np.clip(s + swirl, 0, None).astype(np.float32)


def _tunnel_keep(x: np.ndarray, nz: int) -> np.ndarray:
    c = (x[1:] + x[:-1]) / 2
    ring = np.hypot(c[:, None], c[None, :]) > 0.4
    return np.repeat(ring[:, :, None], nz, axis=2)


def _demo_resolution(cells: int) -> tuple[int, int]:
    """Grid size (n, n, nz) whose cell count is nearest the request (the tunnel makes it uneven)."""
    n0 = max(3, round((cells / (5 * 0.6 * (1 - np.pi * 0.04))) ** (1 / 3)))
    best = (n0, max(2, round(0.6 * n0)))
    for n in range(max(3, n0 - 2), n0 + 3):
        ring = int(_tunnel_keep(np.linspace(-1, 1, n + 1), 1).sum()) * 5
        for nz in range(max(2, round(0.5 * n)), round(0.7 * n) + 2):
            if abs(ring * nz - cells) < abs(int(_tunnel_keep(np.linspace(-1, 1, best[0] + 1), 1).sum()) * 5
                                            * best[1] - cells):
                best = (n, nz)
    return best


def demo_mesh(cells: int = 200_000) -> TetMesh:
    """The demo mesh: a block [-1,1] x [-1,1] x [-0.6,0.6] with a cylindrical tunnel along z.

    Non-convex with a through hole: rays along z through the tunnel miss the
    mesh, rays across it leave and re-enter. Deterministic; about ``cells``
    cells (within a few per cent).

    Examples
    --------
    >>> m = demo_mesh(5000)
    >>> abs(m.n_cells - 5000) < 500, bool((m.signed_volumes() > 0).all())
    (True, True)
    """
    n, nz = _demo_resolution(cells)
    x, y, z = np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1), np.linspace(-0.6, 0.6, nz + 1)
    points, tets = hex_grid_tets(_grid(x, y, z), _tunnel_keep(x, nz))
    return TetMesh(points, tets, demo_scalar(points), "demo", meta={"source": f"generated demo({cells})"})


def single_tet() -> TetMesh:
    """One right-handed tetrahedron with the scalar 0, 1, 2, 3 at its corners."""
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    return TetMesh(p, np.array([[0, 1, 2, 3]]), np.arange(4, dtype=np.float32), "s")


def cube_5tets() -> TetMesh:
    """The unit cube as 5 tetrahedra; scalar x + y + z."""
    u = np.array([0.0, 1.0])
    points, cells = hex_grid_tets(_grid(u, u, u))
    return TetMesh(points, cells, points.sum(axis=1), "s")


def holed_mesh(n: int = 6) -> TetMesh:
    """A small non-convex mesh: an n x n x 2 hex block with the central column of hexes removed.

    ``holed_mesh(6)`` has 5 * (36 - 4) * 2 = 320 cells; rays along z through the centre miss it.
    """
    x = np.linspace(-1, 1, n + 1)
    z = np.linspace(-0.3, 0.3, 3)
    c = _centres(x, x, z)
    half = 2.0 / n
    keep = ~((np.abs(c[..., 0]) < half) & (np.abs(c[..., 1]) < half))
    points, cells = hex_grid_tets(_grid(x, x, z), keep)
    return TetMesh(points, cells, demo_scalar(points * 0.8), "s")


def slivers() -> TetMesh:
    """Nearly flat and needle-like tetrahedra (valid, positive volume), disjoint, side by side."""
    shapes = [
        [[0, 0, 0], [1, 1, 0], [1, 0, 1e-3], [0, 1, 1e-3]],          # flat sliver: a square, warped
        [[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, 0.5, 2e-3]],       # cap: apex almost in the base
        [[0, 0, 0], [1e-2, 0, 0], [0, 1e-2, 0], [0.3, 0.3, 1.0]],    # needle
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1e-2]],             # wedge-like sliver
    ]
    p = np.concatenate([np.array(s, np.float64) + [1.5 * i, 0, 0] for i, s in enumerate(shapes)])
    cells = np.arange(len(p)).reshape(-1, 4)
    points = p.astype(np.float32)
    return TetMesh(points, orient_positive(points, cells), (p[:, 0] * 0.2 + p[:, 1]).astype(np.float32), "s")


def layers(n_layers: int = 200) -> TetMesh:
    """The unit cube as ``n_layers`` thin stacked slabs of 2 x 2 hexes: very high depth complexity along z."""
    u = np.linspace(0, 1, 3)
    z = np.linspace(0, 1, n_layers + 1)
    points, cells = hex_grid_tets(_grid(u, u, z))
    s = 0.5 + 0.5 * np.sin(6 * np.pi * points[:, 2]) * (0.5 + 0.5 * points[:, 0])
    return TetMesh(points, cells, s.astype(np.float32), "s")


def constant_cube(s: float = 1.0, n: int = 3) -> TetMesh:
    """The convex unit cube (n x n x n hexes, 5 tets each) with the constant scalar ``s``."""
    u = np.linspace(0, 1, n + 1)
    points, cells = hex_grid_tets(_grid(u, u, u))
    return TetMesh(points, cells, np.full(len(points), s, np.float32), "s")
