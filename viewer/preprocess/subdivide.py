"""1:8 subdivision of a tetrahedral mesh, streamed in bounded memory.

Every cell is split at its edge midpoints into its 4 corner tetrahedra and
the inner octahedron, cut into 4 along the diagonal m02-m13. The scalar at a
midpoint is the mean of the edge's ends (linear interpolation). Midpoints are
shared: an *edge table* built by external sort gives every distinct edge one
new vertex, so all cells around an edge use the same midpoint and the result
conforms. Passes (all through :func:`~viewer.preprocess.extsort.external_sort`):

1. edges ``(a*n + b, 6*cell + e)`` sorted by edge; a scan numbers the distinct
   edges (new vertex ``n + rank``), fetches the values of ``a`` in step with the
   vertex file, and writes ``(6*cell + e, vertex)`` and ``(b, rank)`` aside;
2. ``(b, rank)`` sorted by ``b`` fetches the values of ``b``; sorted back by rank
   and added to those of ``a``, they give the midpoints in vertex order;
3. ``(6*cell + e, vertex)`` sorted by cell gives each cell its 6 midpoints,
   and the 8 children are written in cell order.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from viewer.errors import DiskFullError
from viewer.io.atomic import TMP_TAG, disk_error, open_exclusive, write_array
from viewer.model.mesh import TetMesh
from viewer.preprocess.extsort import (
    KeyFunc,
    display_folder,
    external_sort,
    private_folder,
    work_folder,
)
from viewer.preprocess.source import MeshSource, SortedGather, UgmStreamWriter, open_source
from viewer.progress import maybe_bar

EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
# nodes 0-3: corners; 4-9: midpoints of EDGES in order (m01, m02, m03, m12, m13, m23)
_CHILDREN = np.array([[0, 4, 5, 6], [4, 1, 7, 8], [5, 7, 2, 9], [6, 8, 9, 3],
                      [5, 8, 4, 7], [5, 8, 7, 9], [5, 8, 9, 6], [5, 8, 6, 4]])
EREC = np.dtype([("key", "<u8"), ("ref", "<u8")])
BREC = np.dtype([("b", "<i8"), ("rank", "<i8")])
VALREC = np.dtype([("rank", "<i8"), ("xyzs", "<f4", (4,))])


def _oriented_children() -> np.ndarray:
    """Children with positive orientation (checked once on the reference tetrahedron; affine maps keep it)."""
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    nodes = np.vstack([corners, corners[EDGES].mean(axis=1)])
    kids = _CHILDREN.copy()
    a, b, c, d = (nodes[kids[:, k]] for k in range(4))
    neg = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    kids[neg, 2], kids[neg, 3] = kids[neg, 3], kids[neg, 2].copy()
    return kids


CHILDREN = _oriented_children()


class _Budget:
    def __init__(self, memory: int, tmp: Path, progress: bool) -> None:
        self.sort_mem = max(1 << 16, memory // 3)  # two sorts alive at once
        self.chunk = max(1024, memory // 64 // 48)
        self.window = max(1024, memory // 20 // 16)
        self.tmp, self.progress = tmp, progress
        self.folder = display_folder(tmp)  # named in errors: the user's folder, not our private one

    def sort(self, chunks: Iterator[np.ndarray], key: KeyFunc, desc: str) -> Iterator[np.ndarray]:
        return external_sort(chunks, key, self.sort_mem, self.tmp,
                             progress=f"subdivide: {desc}" if self.progress else None, out_records=self.chunk * 6)


def _file_chunks(path: Path, dtype: np.dtype, count: int) -> Iterator[np.ndarray]:
    with open(path, "rb") as f:
        while True:
            rec = np.fromfile(f, dtype, count=count)
            if not len(rec):
                return
            yield rec


def _edge_records(src: MeshSource, chunk: int) -> Iterator[np.ndarray]:
    n = np.uint64(src.n_points)
    for start, cells in src.iter_cells(chunk):
        ends = cells[:, EDGES]  # (k, 6, 2)
        a, b = ends.min(axis=2).astype(np.uint64), ends.max(axis=2).astype(np.uint64)
        rec = np.empty(a.size, EREC)
        rec["key"] = (a * n + b).reshape(-1)
        rec["ref"] = np.arange(6 * start, 6 * start + a.size, dtype=np.uint64)
        yield rec


def _number_edges(edges: Iterator[np.ndarray], src: MeshSource, bud: _Budget, files: dict[str, Path]) -> int:
    """Pass 1's scan: number distinct edges; write refs, (b, rank) and the values of a. Returns the count."""
    n = np.uint64(src.n_points)
    gather = SortedGather(src.read_vertices, src.n_points, bud.window)
    last, count = None, 0
    with open_exclusive(files["refs"]) as refs, open_exclusive(files["b"]) as fb, open_exclusive(files["a"]) as fa:
        for chunk in edges:
            key = chunk["key"]
            new = np.empty(len(key), bool)
            new[0] = last is None or key[0] != last
            new[1:] = key[1:] != key[:-1]
            rank = count + np.cumsum(new) - 1
            out = np.empty(len(key), BREC)  # (ref, new vertex id) reuses the two-int64 layout
            out["b"], out["rank"] = chunk["ref"].astype(np.int64), rank + int(n)
            write_array(refs, out, bud.folder, temporary=True)
            ukey = key[new]
            a, b = (ukey // n).astype(np.int64), (ukey % n).astype(np.int64)
            points, scalar = gather(a)
            write_array(fa, np.concatenate([points, scalar[:, None]], axis=1).astype(np.float32), bud.folder,
                        temporary=True)
            brec = np.empty(len(ukey), BREC)
            brec["b"], brec["rank"] = b, rank[new]
            write_array(fb, brec, bud.folder, temporary=True)
            count += int(new.sum())
            last = key[-1]
    return count


def _midpoints(src: MeshSource, bud: _Budget, files: dict[str, Path], n_edges: int) -> None:
    """Pass 2: values of b in rank order, added to those of a: the midpoints, to ``files['mid']``."""
    gather = SortedGather(src.read_vertices, src.n_points, bud.window)

    def values() -> Iterator[np.ndarray]:
        for chunk in bud.sort(_file_chunks(files["b"], BREC, bud.chunk * 6), lambda r: r["b"], "edge ends"):
            points, scalar = gather(chunk["b"])
            rec = np.empty(len(chunk), VALREC)
            rec["rank"], rec["xyzs"][:, :3], rec["xyzs"][:, 3] = chunk["rank"], points, scalar
            yield rec

    done = 0
    with open(files["a"], "rb") as fa, open_exclusive(files["mid"]) as fm:
        for chunk in bud.sort(values(), lambda r: r["rank"], "midpoints"):
            va = np.fromfile(fa, np.float32, count=4 * len(chunk)).reshape(-1, 4)
            assert chunk["rank"][0] == done and len(va) == len(chunk)
            write_array(fm, ((va.astype(np.float64) + chunk["xyzs"]) / 2).astype(np.float32), bud.folder,
                        temporary=True)
            done += len(chunk)
    assert done == n_edges


class _CellCursor:
    """Hands out the source's cells in order, any number at a time."""

    def __init__(self, src: MeshSource, chunk: int) -> None:
        self._it = src.iter_cells(chunk)
        self._buf = np.empty((0, 4), np.int64)

    def take(self, k: int) -> np.ndarray:
        parts, have = [self._buf], len(self._buf)
        while have < k:
            _, cells = next(self._it)
            parts.append(cells)
            have += len(cells)
        buf = np.concatenate(parts)
        self._buf = buf[k:]
        return buf[:k]


def _children(src: MeshSource, bud: _Budget, files: dict[str, Path]) -> Iterator[np.ndarray]:
    """Pass 3: the 8 children of every cell, in cell order."""
    cursor = _CellCursor(src, bud.chunk)
    carry = np.empty(0, BREC)
    for chunk in bud.sort(_file_chunks(files["refs"], BREC, bud.chunk * 6), lambda r: r["b"], "cells"):
        rec = np.concatenate([carry, chunk]) if len(carry) else chunk
        whole = len(rec) // 6 * 6
        carry = rec[whole:].copy()
        if not whole:
            continue
        mids = rec["rank"][:whole].reshape(-1, 6)
        nodes = np.concatenate([cursor.take(len(mids)), mids], axis=1)
        yield nodes[:, CHILDREN].reshape(-1, 4)
    assert not len(carry)


def subdivide_once(mesh: str | Path | TetMesh, out_path: str | Path, memory: int, tmp: Path,
                   progress: bool = True) -> tuple[int, int]:
    """One 1:8 level into a ``.ugm``; returns (vertices, cells) written."""
    with open_source(mesh) as src, private_folder(tmp, "work") as work:
        bud = _Budget(memory, work, progress)
        files = {k: Path(work) / k for k in ("refs", "b", "a", "mid")}
        edges = bud.sort(_edge_records(src, bud.chunk), lambda r: r["key"], "edges")
        n_edges = _number_edges(edges, src, bud, files)
        _midpoints(src, bud, files, n_edges)
        with UgmStreamWriter(out_path, src.scalar_name, f"subdivided {src.path or 'mesh'}") as w:
            _write_vertices(w, src, files["mid"], bud.chunk * 16)
            w.begin("cells")
            with maybe_bar("subdivide: write" if progress else None, 8 * src.n_cells, unit="cell") as pb:
                for kids in _children(src, bud, files):
                    w.append(kids)
                    pb.update(len(kids))
            return w.counts["points"], w.counts["cells"]


def _write_vertices(w: UgmStreamWriter, src: MeshSource, mid: Path | None, chunk: int) -> None:
    """The source's vertices, then the midpoints (if any), as the points and scalar arrays."""
    for field in ("points", "scalar"):
        w.begin(field)
        for start in range(0, src.n_points, chunk):
            points, scalar = src.read_vertices(start, start + chunk)
            w.append(points if field == "points" else scalar)
        for rec in _file_chunks(mid, np.dtype(("<f4", (4,))), chunk) if mid else ():
            w.append(rec[:, :3] if field == "points" else rec[:, 3])


def subdivide(mesh: str | Path | TetMesh, levels: int, out_path: str | Path, memory: int = 64 << 20,
              tmpdir: str | Path | None = None, progress: bool = True) -> tuple[int, int]:
    """Subdivide ``levels`` times 1:8 into ``out_path`` (``.ugm``, or ``.ugn`` normalized at the end).

    Returns
    -------
    (vertices, cells) of the result (vertices of the indexed mesh also for ``.ugn``).

    Examples
    --------
    >>> import tempfile, os
    >>> from viewer.preprocess.generate import cube_5tets
    >>> subdivide(cube_5tets(), 2, os.path.join(tempfile.mkdtemp(), "c.ugm"), progress=False)
    (115, 320)
    """
    out_path = Path(out_path)
    if levels < 0:
        raise ValueError("levels must be >= 0")
    folder = work_folder(out_path, tmpdir)
    try:
        work = Path(tempfile.mkdtemp(prefix=f".ugsub{TMP_TAG}{os.getpid()}.", dir=folder))
    except OSError as e:
        raise disk_error(folder, e, temporary=True) from None
    try:
        current: str | Path | TetMesh = mesh
        result = (0, 0)
        to_ugn = out_path.suffix.lower() == ".ugn"
        for level in range(levels):
            last = level == levels - 1 and not to_ugn
            target = out_path if last else work / f"level{level + 1}.ugm"
            try:
                result = subdivide_once(current, target, memory, work, progress)
            except DiskFullError as e:
                if e.path != target or last:
                    raise
                raise disk_error(folder, OSError(errno.ENOSPC, "full"), temporary=True) from None
            current = target
        if levels == 0 or to_ugn:
            result = _finish_unsubdivided(current, out_path, memory, work, progress, to_ugn, result)
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _finish_unsubdivided(current: str | Path | TetMesh, out_path: Path, memory: int, work: Path,
                         progress: bool, to_ugn: bool, result: tuple[int, int]) -> tuple[int, int]:
    if to_ugn:
        from viewer.preprocess.normalize import normalize

        with open_source(current) as src:
            nv = src.n_points
        return nv, normalize(current, out_path, memory, work, progress)
    # zero levels into .ugm: a streamed copy
    with open_source(current) as src, UgmStreamWriter(out_path, src.scalar_name, str(src.path)) as w:
        _write_vertices(w, src, None, 1 << 16)
        w.begin("cells")
        for _, cells in src.iter_cells(1 << 16):
            w.append(cells)
        return w.counts["points"], w.counts["cells"]
