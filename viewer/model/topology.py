"""Boundary of a tetrahedral mesh: its faces and how many separate surfaces they form (NumPy only).

A mesh with a hole through it, or an internal cavity, has more than one
boundary surface; rays can leave and re-enter such a mesh, which is what the
renderers must get right.
"""

from __future__ import annotations

import numpy as np

# faces of a positively oriented tetrahedron (a, b, c, d), each seen from outside
# (counter-clockwise around its outward normal)
OUTWARD_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def boundary_faces(cells: np.ndarray) -> np.ndarray:
    """Faces used by exactly one cell, as (f, 3) int64, outward oriented for positive cells.

    Examples
    --------
    >>> boundary_faces(np.array([[0, 1, 2, 3]])).shape
    (4, 3)
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 4)
    faces = cells[:, OUTWARD_FACES].reshape(-1, 3)
    if faces.shape[0] == 0:
        return np.empty((0, 3), dtype=np.int64)
    key = np.sort(faces, axis=1)
    order = np.lexsort(key.T[::-1])
    sk = key[order]
    new = np.ones(len(sk), dtype=bool)
    new[1:] = (sk[1:] != sk[:-1]).any(axis=1)
    start = np.flatnonzero(new)
    count = np.diff(np.append(start, len(sk)))
    return faces[order[start[count == 1]]]


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """Label of the connected component of each of ``n`` nodes (min-label hooking + pointer jumping)."""
    parent = np.arange(n, dtype=np.int64)
    u, v = edges[:, 0], edges[:, 1]
    while True:
        pu, pv = parent[u], parent[v]
        differ = pu != pv
        if not differ.any():
            return parent
        lo, hi = np.minimum(pu, pv)[differ], np.maximum(pu, pv)[differ]
        np.minimum.at(parent, hi, lo)  # hook the larger root under the smaller
        while True:  # compress every path to its root
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt


def boundary_surfaces(faces: np.ndarray) -> int:
    """Number of connected boundary surfaces (faces connected through shared vertices).

    Examples
    --------
    >>> boundary_surfaces(np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]]))
    2
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        return 0
    used, local = np.unique(faces, return_inverse=True)
    local = local.reshape(-1, 3)
    edges = np.concatenate([local[:, [0, 1]], local[:, [1, 2]]])
    labels = _components(len(used), edges)
    return int(np.unique(labels).size)
