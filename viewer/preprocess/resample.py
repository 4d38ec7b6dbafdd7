"""A regular-grid resampling of the scalar: what the window's GPU preview ray-marches while the camera moves.

The grid spans the mesh's bounding box with at most :data:`PREVIEW_MAX_DIM`
points along its longest axis (spacing equal on all axes, so 128 x 48 x 33 for
Blunt Fin); each grid point gets the scalar of the tetrahedron that contains
it, by barycentric (linear) interpolation, exactly as the renderers
interpolate, and an *inside* flag, 0 for points in no cell, so holes and the
space around a non-convex mesh stay empty in the preview.

Built in bounded memory from a stream of cells (:meth:`Resampler.add` takes
any batch: a metacell, a chunk of a ``.ugm``, a whole in-memory mesh): for
each tetrahedron the grid points inside its bounding box are enumerated in
NumPy batches of at most ``batch_points`` points, their barycentric
coordinates computed from the inverse edge matrix, and the points with all four
coordinates >= -1e-6 written. Memory: the grid (5 bytes a point, 10 MB at
128^3, sized by :func:`preview_max_dim`) plus about 200 bytes a batch point
(32768 points: 6.5 MB).

Examples
--------
>>> from viewer.preprocess.generate import cube_5tets
>>> m = cube_5tets()
>>> g = resample_mesh(m, max_dim=5)
>>> g.values.shape, bool(g.inside.all())
((5, 5, 5), True)
>>> x, y, z = 0.25, 0.5, 0.75          # a grid point: the linear scalar there
>>> abs(float(g.values[3, 2, 1]) - float(interpolate_at(m, (x, y, z)))) < 1e-5
True
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

PREVIEW_MAX_DIM = 128
EPS = 1e-6


@dataclass
class PreviewGrid:
    """The resampled scalar: ``values`` float32 and ``inside`` uint8 (0/1), both (nz, ny, nx), row-major x
    fastest; grid point (i, j, k) lies at ``lo + (i, j, k) * spacing`` (world units)."""

    values: np.ndarray
    inside: np.ndarray
    bounds: tuple[float, ...]   # of the grid's corner points: xmin, xmax, ymin, ymax, zmin, zmax

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        nz, ny, nx = self.values.shape
        return nx, ny, nz

    @property
    def nbytes(self) -> int:
        return int(self.values.nbytes + self.inside.nbytes)

    def scalar_range(self) -> tuple[float, float]:
        v = self.values[self.inside > 0]
        return (float(v.min()), float(v.max())) if v.size else (0.0, 0.0)


def preview_max_dim(n_cells: int, bounds: tuple[float, ...] | list[float], memory: int | None = None,
                    cap: int = PREVIEW_MAX_DIM) -> int:
    """Points on the longest axis: no more grid points than cells (a finer grid shows
    nothing more), at most ``cap``, and the grid within a sixteenth of ``memory`` (5 bytes a point)."""
    limit = max(512, int(n_cells))
    if memory:
        limit = min(limit, max(512, int(memory) // 16 // 5))
    d = cap
    while d > 8 and int(np.prod(grid_shape(bounds, d))) > limit:
        d -= max(1, d // 16)
    return d


def source_bounds(src: object, chunk: int = 1 << 20) -> tuple[float, ...]:
    """Bounding box of a :class:`~viewer.preprocess.source.MeshSource`'s vertices (one streamed pass)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    n = int(src.n_points)  # type: ignore[attr-defined]
    for a in range(0, n, chunk):
        pts, _ = src.read_vertices(a, min(n, a + chunk))  # type: ignore[attr-defined]
        if len(pts):
            lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
    if not np.isfinite(lo).all():
        return (0.0, 1.0, 0.0, 1.0, 0.0, 1.0)
    return tuple(float(v) for k in range(3) for v in (lo[k], hi[k]))


def grid_shape(bounds: tuple[float, ...] | list[float] | np.ndarray, max_dim: int = PREVIEW_MAX_DIM) -> tuple[int, int, int]:
    """(nx, ny, nz): ``max_dim`` points on the longest axis, the same spacing on the others (>= 2 each)."""
    b = np.asarray(bounds, np.float64)
    ext = np.maximum(b[1::2] - b[0::2], 0.0)
    longest = float(ext.max())
    if not longest > 0:
        return (2, 2, 2)
    h = longest / (max_dim - 1)
    n = np.maximum(2, np.ceil(ext / h - 1e-9).astype(int) + 1)
    return int(n[0]), int(n[1]), int(n[2])


class Resampler:
    """Accumulates cells into a :class:`PreviewGrid` (see the module docstring)."""

    def __init__(self, bounds: tuple[float, ...] | list[float], max_dim: int = PREVIEW_MAX_DIM,
                 batch_points: int = 1 << 15) -> None:
        b = np.asarray(bounds, np.float64)
        self.shape = grid_shape(b, max_dim)                 # nx, ny, nz
        n = np.asarray(self.shape, np.float64)
        ext = b[1::2] - b[0::2]
        self.h = float(ext.max() / (max_dim - 1)) if ext.max() > 0 else 1.0
        # centre the grid on the box (its extent is a whole number of spacings, >= the box's)
        self.lo = (b[0::2] + b[1::2]) / 2 - (n - 1) * self.h / 2
        nx, ny, nz = self.shape
        self.values = np.zeros((nz, ny, nx), np.float32)
        self.inside = np.zeros((nz, ny, nx), np.uint8)
        self.batch_points = max(1024, int(batch_points))

    def add(self, points: np.ndarray, scalar: np.ndarray, cells: np.ndarray) -> None:
        """Cells ``(c, 4)`` indexing ``points`` ``(n, 3)`` and ``scalar`` ``(n,)`` (any batch of the mesh)."""
        cells = np.asarray(cells)
        points = np.asarray(points)
        axes = [np.ascontiguousarray(points[:, k]) for k in range(3)]  # (np.take copies a strided array)
        step = max(1, self.batch_points // 4)
        for c0 in range(0, len(cells), step):
            self._add_cells(points, axes, np.asarray(scalar), cells[c0:c0 + step])

    def _add_cells(self, points: np.ndarray, axes: list[np.ndarray], scalar: np.ndarray, cells: np.ndarray) -> None:
        # the grid points in each cell's box, axis by axis: most cells span no grid plane along x,
        # so y and z are computed for the rest only (each axis's bounds are the same float64
        # arithmetic on the same corner values as all three at once; a min or max of float32 values
        # is one of them, so it is taken before the conversion)
        top = np.asarray(self.shape, np.int64) - 1
        keep = np.arange(len(cells))
        bounds: list[tuple[np.ndarray, np.ndarray]] = []
        for ax in range(3):
            c = np.take(axes[ax], cells if ax == 0 else cells[keep])        # (k, 4) of this axis
            lo = np.minimum(np.minimum(c[:, 0], c[:, 1]), np.minimum(c[:, 2], c[:, 3])).astype(np.float64)
            hi = np.maximum(np.maximum(c[:, 0], c[:, 1]), np.maximum(c[:, 2], c[:, 3])).astype(np.float64)
            a = np.maximum(np.ceil((lo - self.lo[ax]) / self.h - 1e-9).astype(np.int64), 0)
            b = np.minimum(np.floor((hi - self.lo[ax]) / self.h + 1e-9).astype(np.int64), top[ax])
            spans = np.nonzero(a <= b)[0]
            keep = keep[spans]
            bounds = [(g0[spans], g1[spans]) for g0, g1 in bounds] + [(a[spans], b[spans])]
            if keep.size == 0:
                return
        g0 = np.stack([g for g, _ in bounds], axis=1)
        dims = np.stack([h - g + 1 for g, h in bounds], axis=1)
        counts = dims.prod(axis=1)
        P = np.take(points, cells[keep], axis=0).astype(np.float64)  # (c, 4, 3)
        S = scalar[cells[keep]].astype(np.float64)           # (c, 4)
        M = np.transpose(P[:, 1:] - P[:, :1], (0, 2, 1))     # columns: the three edges from vertex 0
        det = np.linalg.det(M)
        ok = np.abs(det) > 1e-30
        if not ok.all():
            P, g0, dims, counts, S, M = P[ok], g0[ok], dims[ok], counts[ok], S[ok], M[ok]
        if len(P) == 0:
            return
        Minv = np.linalg.inv(M)
        ends = np.cumsum(counts)
        start = 0
        while start < len(P):                                # batches of <= batch_points grid points
            base = ends[start - 1] if start else 0
            stop = int(np.searchsorted(ends, base + self.batch_points, side="right"))
            stop = max(stop, start + 1)
            self._points(P[start:stop], g0[start:stop], dims[start:stop], counts[start:stop],
                         S[start:stop], Minv[start:stop])
            start = stop

    def _points(self, P: np.ndarray, g0: np.ndarray, dims: np.ndarray, counts: np.ndarray,
                S: np.ndarray, Minv: np.ndarray) -> None:
        ids = np.repeat(np.arange(len(P)), counts)
        first = np.cumsum(counts) - counts
        k = np.arange(ids.size, dtype=np.int64) - first[ids]
        dx, dy = dims[ids, 0], dims[ids, 1]
        g = np.empty((ids.size, 3), np.int64)
        g[:, 0] = g0[ids, 0] + k % dx
        g[:, 1] = g0[ids, 1] + (k // dx) % dy
        g[:, 2] = g0[ids, 2] + k // (dx * dy)
        X = self.lo + g * self.h
        b = np.einsum("nij,nj->ni", Minv[ids], X - P[ids, 0])
        b0 = 1.0 - b.sum(axis=1)
        inside = (b0 >= -EPS) & (b >= -EPS).all(axis=1)
        if not inside.any():
            return
        s = S[ids]
        val = b0 * s[:, 0] + (b * s[:, 1:]).sum(axis=1)
        gi = g[inside]
        self.values[gi[:, 2], gi[:, 1], gi[:, 0]] = val[inside]
        self.inside[gi[:, 2], gi[:, 1], gi[:, 0]] = 1

    def result(self) -> PreviewGrid:
        nx, ny, nz = self.shape
        hi = self.lo + (np.array([nx, ny, nz]) - 1) * self.h
        bounds = tuple(float(v) for k in range(3) for v in (self.lo[k], hi[k]))
        return PreviewGrid(self.values, self.inside, bounds)


def resample_mesh(mesh: object, max_dim: int | None = None) -> PreviewGrid:
    """The preview grid of an in-memory :class:`~viewer.model.mesh.TetMesh`."""
    max_dim = max_dim or preview_max_dim(mesh.n_cells, mesh.bounds)  # type: ignore[attr-defined]
    r = Resampler(mesh.bounds, max_dim)  # type: ignore[attr-defined]
    r.add(mesh.points, mesh.scalar, mesh.cells)  # type: ignore[attr-defined]
    return r.result()


def resample_chunks(bounds: tuple[float, ...], batches: Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]],
                    max_dim: int = PREVIEW_MAX_DIM) -> PreviewGrid:
    """The preview grid from a stream of ``(points, scalar, cells)`` batches (metacells, chunks)."""
    r = Resampler(bounds, max_dim)
    for pts, s, c in batches:
        r.add(pts, s, c)
    return r.result()


def resample_ugm(path: object, max_dim: int | None = None, chunk_cells: int = 1 << 18,
                 window: int = 1 << 20) -> PreviewGrid:
    """The preview grid of a ``.ugm`` too big to load: cells streamed in chunks, their vertices read in
    windows of at most ``window`` consecutive ids (memory: a chunk, a window and the grid)."""
    from viewer.io.ugm import UgmReader

    with UgmReader(path) as r:  # type: ignore[arg-type]
        res = Resampler(r.meta["bounds"], max_dim or preview_max_dim(r.n_cells, r.meta["bounds"]))
        for cells in r.iter_cells(chunk_cells):
            ids, local = np.unique(cells, return_inverse=True)
            pts = np.empty((ids.size, 3), np.float32)
            s = np.empty(ids.size, np.float32)
            i = 0
            while i < ids.size:
                a = int(ids[i])
                j = int(np.searchsorted(ids, a + window))
                b = int(ids[j - 1]) + 1
                pts[i:j] = r.read_points(a, b)[ids[i:j] - a]
                s[i:j] = r.read_scalar(a, b)[ids[i:j] - a]
                i = j
            res.add(pts, s, local.reshape(cells.shape))
    return res.result()


def interpolate_at(mesh: object, xyz: tuple[float, float, float]) -> float:
    """The mesh's linear scalar at one point (NaN outside): a slow reference for the tests."""
    p = np.asarray(xyz, np.float64)
    P = mesh.points[mesh.cells].astype(np.float64)  # type: ignore[attr-defined]
    M = np.transpose(P[:, 1:] - P[:, :1], (0, 2, 1))
    b = np.einsum("nij,nj->ni", np.linalg.inv(M), p - P[:, 0])
    b0 = 1 - b.sum(axis=1)
    inside = np.nonzero((b0 >= -EPS) & (b >= -EPS).all(axis=1))[0]
    if inside.size == 0:
        return float("nan")
    c = inside[0]
    s = mesh.scalar[mesh.cells[c]].astype(np.float64)  # type: ignore[attr-defined]
    return float(b0[c] * s[0] + b[c] @ s[1:])
