"""Checks every importer runs before a mesh goes anywhere (all vectorized).

Errors (the mesh is unusable): NaN or Inf coordinates or scalars, a scalar
whose length differs from the vertex count, cell indices that are negative or
not below the vertex count.

Repairs (each counted in one :class:`~viewer.errors.UgviewWarning`):

- **zero-volume cells are dropped.** A cell is flat when
  ``|6V| <= FLAT_TOLERANCE * |b-a| |c-a| |d-a|``: the ratio is the sine-like
  "solid angle" of the corner at ``a``; it is scale-free (a millimetre mesh and
  a kilometre mesh are judged alike) and counts cells with coincident vertices
  (``0 <= 0``). 1e-9 sits far above the float64 rounding of the determinant
  (about 1e-16) and far below the flattest legitimate cells met in practice
  (Blunt Fin's boundary-layer cells are about 1e-3), so it only catches cells
  that are flat to within rounding. Flat cells contribute nothing to the image
  but break the renderers' per-cell plane equations.
- **inverted cells are re-oriented** (two vertices swapped) so that every
  signed volume is positive, the convention the renderers rely on for
  front/back faces.
- **duplicate cells** (the same four vertices in any order) are dropped,
  keeping the first.

Unused vertices stay: they cost a little space and keep vertex ids stable.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from viewer.errors import UgviewWarning, ValidationError
from viewer.model.mesh import TetMesh

FLAT_TOLERANCE = 1e-9


def _plural(n: int, word: str, many: str | None = None) -> str:
    return f"{n:,} {word if n == 1 else (many or word + 's')}"


def check_finite(mesh: TetMesh, source: str) -> None:
    """Reject NaN or Inf coordinates and scalars, naming how many vertices have them."""
    bad = int(np.count_nonzero(~np.isfinite(mesh.points).all(axis=1)))
    if bad:
        raise ValidationError(f"{source}: {_plural(bad, 'vertex', 'vertices')} with NaN or Inf coordinates")
    if mesh.scalar.shape[0] != mesh.n_points:
        raise ValidationError(f"{source}: {mesh.scalar.shape[0]:,} scalar values for "
                              f"{mesh.n_points:,} vertices")
    bad = int(np.count_nonzero(~np.isfinite(mesh.scalar)))
    if bad:
        raise ValidationError(f"{source}: scalar {mesh.scalar_name!r} is NaN or Inf at "
                              f"{_plural(bad, 'vertex', 'vertices')}")


def check_indices(cells: np.ndarray, n_points: int, source: str) -> None:
    """Reject cell indices that are negative or not below ``n_points``."""
    if cells.size == 0:
        return
    bad = int(np.count_nonzero(((cells < 0) | (cells >= n_points)).any(axis=1)))
    if bad:
        raise ValidationError(f"{source}: {_plural(bad, 'cell')} with vertex indices outside "
                              f"0..{n_points - 1} (indices {int(cells.min())}..{int(cells.max())})")


def six_volumes(points: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Six times the signed volume of each cell and the product of its three edges from vertex 0."""
    p = points.astype(np.float64, copy=False)
    a = p[cells[:, 0]]
    e = [p[cells[:, k]] - a for k in (1, 2, 3)]
    six_v = np.einsum("ij,ij->i", np.cross(e[0], e[1]), e[2])
    scale = np.linalg.norm(e[0], axis=1) * np.linalg.norm(e[1], axis=1) * np.linalg.norm(e[2], axis=1)
    return six_v, scale


def duplicate_mask(cells: np.ndarray) -> np.ndarray:
    """True for every cell whose vertex set already appeared in an earlier cell."""
    if cells.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    key = np.ascontiguousarray(np.sort(cells.astype(np.int64), axis=1))
    order = np.lexsort(key.T[::-1])
    sk = key[order]
    same = np.zeros(len(sk), dtype=bool)
    same[1:] = (sk[1:] == sk[:-1]).all(axis=1)
    # lexsort is stable, so within a run of equal keys the first original cell comes first
    dup = np.zeros(len(key), dtype=bool)
    dup[order[same]] = True
    return dup


def repair_cells(points: np.ndarray, cells: np.ndarray, source: str) -> np.ndarray:
    """Drop flat and duplicate cells, re-orient inverted ones; warn with counts."""
    six_v, scale = six_volumes(points, cells)
    flat = np.abs(six_v) <= FLAT_TOLERANCE * scale
    if flat.any():
        warnings.warn(f"{source}: dropped {_plural(int(flat.sum()), 'zero-volume cell')} "
                      f"(of {cells.shape[0]:,})", UgviewWarning, stacklevel=3)
        cells, six_v = cells[~flat], six_v[~flat]
    inverted = six_v < 0
    if inverted.any():
        cells = cells.copy()
        cells[inverted] = cells[inverted][:, [0, 2, 1, 3]]
        warnings.warn(f"{source}: re-oriented {_plural(int(inverted.sum()), 'inverted cell')} "
                      "(swapped two vertices)", UgviewWarning, stacklevel=3)
    dup = duplicate_mask(cells)
    if dup.any():
        warnings.warn(f"{source}: dropped {_plural(int(dup.sum()), 'duplicate cell')} "
                      "(same four vertices as an earlier cell)", UgviewWarning, stacklevel=3)
        cells = cells[~dup]
    return np.ascontiguousarray(cells)


def validate(mesh: TetMesh, source: str) -> TetMesh:
    """Check and repair ``mesh`` (read from ``source``); returns a mesh safe to render.

    Raises
    ------
    ValidationError
        NaN/Inf coordinates or scalars, wrong scalar length, indices out of range,
        or no cell left after repairs.

    Examples
    --------
    >>> import numpy as np, warnings
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    >>> with warnings.catch_warnings(record=True):
    ...     m = validate(TetMesh(pts, [[0, 2, 1, 3]], np.zeros(4)), "x.vtk")
    >>> m.cells.tolist()
    [[0, 1, 2, 3]]
    """
    check_finite(mesh, source)
    check_indices(mesh.cells, mesh.n_points, source)
    n_raw = mesh.n_cells
    if n_raw == 0:
        dims = mesh.meta.get("dims")
        raise ValidationError(f"{source}: has no cells" + (
            f" (a {'x'.join(map(str, dims))} grid needs at least 2 points along every axis)" if dims else ""))
    cells = repair_cells(mesh.points, mesh.cells, source)
    if cells.shape[0] == 0:
        raise ValidationError(f"{source}: no valid cells (all {n_raw:,} are flat or duplicates)")
    meta = dict(mesh.meta, raw_cells=n_raw)
    return dataclasses.replace(mesh, cells=cells, meta=meta)  # keeps every field and step
