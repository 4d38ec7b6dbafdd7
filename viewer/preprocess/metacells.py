"""Metacells: indexed mesh -> ``.ugc`` by external sorts (paper, "Out-of-core ZSweep").

Vertices are partitioned into about ``v / M`` metacells of at most ``M``
vertices: sort by x and cut into ``S = ceil(cbrt(v / M))`` slabs of equal
count, sort each slab by y and cut it into ``S`` parts, sort each part by z and
cut it into ``S`` metacells. Every vertex is *owned* by exactly one metacell.
A metacell stores its owned vertices, every cell incident to one of them,
and the other vertices those cells use, so it renders on its own.

Everything goes through :func:`~viewer.preprocess.extsort.external_sort` or a
stable distribution into temporary files:

1. three sorts (x; slab, y; part, z) give each vertex its metacell, its *owner*;
   the owners in vertex order are kept in memory where they fit a sort's share
   of the budget (4 bytes a vertex: Blunt Fin x64's 2 M vertices), else a dense
   distribution (every vertex id once: no comparison sort) writes them in vertex
   order to a temporary *owner file*;
2. every cell gets its corners' owners: straight from the owner array as the
   cells are read; else from pages of the owner file, a few held, the least
   recently used replaced (cells numbered with locality, as grids split into
   tetrahedra and their subdivisions are, read each page about once: Blunt Fin
   x512's 16 M owners through 64 pages of 64 KB); where a chunk of cells needs
   more pages than that, the rest of the corners are sorted by vertex, scanned
   in step with the owner file and put back in cell order (as in normalization);
3. each cell is emitted once per distinct owner of its corners (its 4 vertex
   ids, keyed ``(metacell, cell, slot)``), together with one record per owned
   vertex, and everything is put in that key order (the stream is in cell
   order already, so a stable distribution into one temporary file per range
   of metacells does it, :func:`_by_metacell`); each metacell's records are then
   contiguous and give its vertices (increasing id), local cells and owned mask,
   kept in a temporary *topology file*;
4. the metacells' vertices (their *slots*, in file order) are sorted by vertex,
   scanned in step with the mesh's vertices for their coordinates and scalar,
   and sorted back by slot; each metacell is then encoded with its values.

Only vertex ids travel through the big passes (16-byte records, not 36 with the
coordinates and scalar of every corner); the coordinates go through step 4's
sorts, one record per stored vertex (Blunt Fin x64: 3.0 M, against 58 M
corner records).

The default ``M`` is 4096 vertices: on tetrahedra split from hex grids (about
5 cells a vertex) a metacell is then roughly 0.5 MB, small enough to cull
finely, big enough that one ``pread`` amortizes its seek.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from viewer.errors import UgviewError
from viewer.io.atomic import open_exclusive, write_array
from viewer.io.ugc import Metacell, UgcWriter, cell_dtype
from viewer.model.mesh import TetMesh
from viewer.preprocess.extsort import (
    KeyFunc,
    _take,
    announce,
    background,
    external_sort,
    pack_key,
    private_folder,
    sortable_f32,
    stable_argsort,
    work_folder,
)
from viewer.preprocess.extsort import source_name as _name
from viewer.preprocess.normalize import corners_by_vertex
from viewer.preprocess.source import MeshSource, SortedGather, open_source
from viewer.progress import maybe_bar

Fetch = Callable[[int, int], tuple[np.ndarray, ...]]
DEFAULT_VERTICES_PER_METACELL = 4096
HOLD_OWNERS = True  # False: the owner file whatever the size (profiling and the tests' other paths)
PAGE_OWNERS = True  # False: where owners are not held, the corner sort for every cell (no paged lookup)
VREC = np.dtype([("vertex", "<i8"), ("xyzs", "<f4", (4,)), ("group", "<u4")])
VOWN = np.dtype([("vertex", "<i8"), ("owner", "<u4")])
CREC = np.dtype([("position", "<u8"), ("owner", "<u4")])
SLOT = np.dtype([("vertex", "<i8"), ("slot", "<u8")])
XYZS = np.dtype([("slot", "<u8"), ("xyzs", "<f4", (4,))])
VALUE = np.dtype([("slot", "<u8"), ("value", "<f4")])


class _Plan:
    """Budget split and temporary folder shared by the passes."""

    def __init__(self, memory: int, tmpdir: Path, progress: bool) -> None:
        # two sorts are alive at once (a merge peaks near 1.5x its share) and, pipelined, each stage
        # holds up to three of its chunks (being made, queued, being used): a quarter of the budget a sort
        self.sort_mem = max(1 << 16, memory // 4)
        self.chunk = max(1024, memory // 64 // 32)
        self.window = max(1024, memory // 20 // 20)
        self.owner_bytes = self.sort_mem if HOLD_OWNERS else 0  # every vertex's owner in memory up to this
        # else the owner file's pages for the paged lookup: a sixteenth of the budget, in 32 or more
        # slots of at most 16 Ki vertices (64M: 64 slots of 64 KB)
        pages = max(1 << 14, memory // 16)
        self.page_bits = min(14, max(8, (pages // 4 // 32).bit_length() - 1))
        self.page_slots = max(4, pages // (4 << self.page_bits))
        self.tmpdir, self.progress = tmpdir, progress

    def sort(self, chunks: Iterator[np.ndarray], key: KeyFunc | None, desc: str) -> Iterator[np.ndarray]:
        return external_sort(chunks, key, self.sort_mem, self.tmpdir,
                             progress=f"metacells: {desc}" if self.progress and desc else None,
                             out_records=self.chunk * 2)


def _counted(chunks: Iterator[np.ndarray], desc: str, total: int, plan: _Plan) -> Iterator[np.ndarray]:
    """``chunks`` with a progress bar over their records: a sort's first pass (its runs) shows too."""
    with maybe_bar(f"metacells: {desc}" if plan.progress else None, total, unit="rec") as pb:
        for c in chunks:
            pb.update(len(c))
            yield c


# ---------------------------------------------------------------- 1. vertex partition
def _vertex_records(src: MeshSource, chunk: int) -> Iterator[np.ndarray]:
    for start in range(0, src.n_points, chunk):
        points, scalar = src.read_vertices(start, start + chunk)
        rec = np.zeros(len(points), VREC)
        rec["vertex"] = np.arange(start, start + len(points))
        rec["xyzs"][:, :3], rec["xyzs"][:, 3] = points, scalar
        yield rec


def _cut(start: np.ndarray, size: np.ndarray, rank: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
    """Piece of ``rank`` when the range ``[start, start+size)`` is cut into ``s`` equal-count pieces.

    Returns (piece, piece start, piece size); ranks are absolute positions in the sorted stream.
    """
    q = rank - start
    piece = q * s // np.maximum(size, 1)
    lo = start + (piece * size + s - 1) // s
    hi = start + ((piece + 1) * size + s - 1) // s
    return piece, lo, hi - lo


def _assign(sorted_chunks: Iterator[np.ndarray], n: int, s: int, level: int) -> Iterator[np.ndarray]:
    """Give each record (in sorted order) its group at ``level`` (1: slab, 2: slab*S+part, 3: metacell)."""
    pos = 0
    for chunk in sorted_chunks:
        rank = np.arange(pos, pos + len(chunk), dtype=np.int64)
        pos += len(chunk)
        start, size = np.zeros_like(rank), np.full_like(rank, n)
        group = np.zeros_like(rank)
        for _ in range(level):
            piece, start, size = _cut(start, size, rank, s)
            group = group * s + piece
        out = chunk.copy()
        out["group"] = group
        yield out


def _partition(src: MeshSource, plan: _Plan, m: int, ofile: Path) -> tuple[int, np.ndarray | None]:
    """Each vertex's metacell: S (pieces per axis) and the owners in vertex order, in memory where
    they fit ``plan.owner_bytes`` (else None, and they are written to ``ofile``, uint32: every vertex
    id once, so a dense distribution puts them in vertex order, no comparison sort)."""
    n = src.n_points
    s = max(1, math.ceil((n / m) ** (1 / 3) - 1e-9))
    by_x = plan.sort(_counted(_vertex_records(src, plan.chunk), "read vertices", n, plan), lambda r: sortable_f32(r["xyzs"][:, 0]), "sort by x")
    by_y = plan.sort(background(_assign(by_x, n, s, 1)), lambda r: pack_key(r["group"], sortable_f32(r["xyzs"][:, 1])),
                     "sort by y")
    by_z = plan.sort(background(_assign(by_y, n, s, 2)), lambda r: pack_key(r["group"], sortable_f32(r["xyzs"][:, 2])),
                     "sort by z")
    placed = background(_assign(by_z, n, s, 3))
    if 4 * n <= plan.owner_bytes:
        owner = np.empty(n, np.uint32)
        for chunk in placed:  # every vertex once: put in its place, no sort
            owner[chunk["vertex"]] = chunk["group"]
        return s, owner

    def slim() -> Iterator[np.ndarray]:
        for chunk in placed:
            rec = np.empty(len(chunk), VOWN)
            rec["vertex"], rec["owner"] = chunk["vertex"], chunk["group"]
            yield rec

    with open_exclusive(ofile) as f:
        for chunk in _distributed(slim(), lambda r: r["vertex"], n, plan, "vertex order", dense=True):
            write_array(f, chunk["owner"], plan.tmpdir, temporary=True)
    return s, None


class _Owners:
    """Every vertex's owner: the array in memory (``held``, None once released) or the owner file."""

    def __init__(self, held: np.ndarray | None, ofile: Path, n: int) -> None:
        self.held, self.n = held, n
        self.in_memory = held is not None
        self._f = None if self.in_memory else open(ofile, "rb")

    def fetch(self, start: int, stop: int) -> tuple[np.ndarray, ...]:
        """``(owners,)`` of vertices ``[start, stop)``."""
        stop = min(stop, self.n)
        if self._f is None:
            assert self.held is not None, "owners read after their release"
            return (self.held[start:stop],)
        self._f.seek(start * 4)
        return (np.fromfile(self._f, np.uint32, count=max(0, stop - start)),)

    def release(self) -> None:
        """The owners are used no more: the array freed (its share of the budget for the later passes)."""
        self.held = None

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


# ---------------------------------------------------------------- 2. cells with their corners' owners
def _cells_direct(src: MeshSource, owners: _Owners, chunk: int) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(first cell, (k, 4) vertex ids, (k, 4) owners)`` in cell order, the owners held whole."""
    for start, cells in src.iter_cells(chunk):
        assert owners.held is not None
        yield start, cells, np.take(owners.held, cells)


class _OwnerPages:
    """The owners of a chunk's corners from the owner file, ``slots`` pages of ``1 << bits`` vertices
    held, the least recently used replaced: cells of meshes that are numbered with some locality
    (grids split into tetrahedra, and their subdivisions: a few bands of vertex ids a chunk) read
    each page about once. :meth:`lookup` gives up (None) where a chunk needs more pages than the
    slots or the pages read pass ``REREADS`` times the file (the rest then takes the corner sort)."""

    REREADS = 4

    def __init__(self, fetch: Fetch, n: int, bits: int, slots: int) -> None:
        self.fetch, self.n, self.bits, self.slots = fetch, n, bits, slots
        self.n_pages = max(1, -(-n // (1 << bits)))
        self.base = np.full(self.n_pages, -1, np.int64)  # a held page's first row in ``data``, else -1
        self.page_in = np.full(slots, -1, np.int64)
        self.used = np.zeros(slots, np.int64)  # the lookup that last used the slot
        self.data = np.zeros(slots << bits, np.uint32)
        self.loads = self.calls = 0

    def lookup(self, cells: np.ndarray) -> np.ndarray | None:
        """The owners of ``cells`` (same shape), or None."""
        self.calls += 1
        page = cells >> self.bits
        need = np.flatnonzero(np.bincount(page.reshape(-1), minlength=self.n_pages))
        if len(need) > self.slots:
            return None
        missing = need[self.base[need] < 0]
        if len(missing):
            if self.loads + len(missing) > self.REREADS * self.n_pages + self.slots:
                return None
            busy = np.zeros(self.slots, bool)
            busy[self.base[need[self.base[need] >= 0]] >> self.bits] = True
            free = np.flatnonzero(~busy)
            for slot, p in zip(free[np.argsort(self.used[free], kind="stable")][:len(missing)].tolist(),
                               missing.tolist(), strict=True):
                old = int(self.page_in[slot])
                if old >= 0:
                    self.base[old] = -1
                lo = p << self.bits
                (got,) = self.fetch(lo, lo + (1 << self.bits))
                self.data[slot << self.bits:(slot << self.bits) + len(got)] = got
                self.page_in[slot], self.base[p] = p, slot << self.bits
            self.loads += len(missing)
        self.used[self.base[need] >> self.bits] = self.calls
        at = np.take(self.base, page)
        at += cells & ((1 << self.bits) - 1)
        return np.take(self.data, at)


def _cells_paged(src: MeshSource, plan: _Plan, fetch: Fetch) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """As :func:`_cells_direct`, the owners looked up in pages of the owner file (:class:`_OwnerPages`);
    from the first chunk it gives up on, the rest of the cells by :func:`_cells_sorted`."""
    pages = _OwnerPages(fetch, src.n_points, plan.page_bits, plan.page_slots)
    for start, cells in src.iter_cells(plan.chunk * 2):
        owner = pages.lookup(cells)
        if owner is None:
            break
        yield start, cells, owner
    else:
        return
    del pages  # (its slots freed for the sorts)
    yield from _cells_sorted(src, plan, fetch, start)


class _CellTail(MeshSource):
    """The cells of ``src`` from ``first`` on, numbered from 0 (the vertices unchanged)."""

    def __init__(self, src: MeshSource, first: int) -> None:
        self.src, self.first = src, first
        self.n_points, self.n_cells, self.path = src.n_points, src.n_cells - first, src.path
        self.scalar_name, self.content_hash = src.scalar_name, src.content_hash

    def iter_cells(self, chunk_cells: int, first: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        for start, cells in self.src.iter_cells(chunk_cells, self.first + first):
            yield start - self.first, cells


def _corner_owners(corners: Iterator[tuple[np.ndarray, np.ndarray]], gather: SortedGather) -> Iterator[np.ndarray]:
    for vertex, position in corners:
        rec = np.empty(len(vertex), CREC)
        rec["position"], rec["owner"] = position, gather(vertex)[0]
        yield rec


def _cells_sorted(whole: MeshSource, plan: _Plan, fetch: Fetch, first: int = 0
                  ) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """As :func:`_cells_direct` from cell ``first`` on, the owners read from the owner file in step
    with the vertex-sorted corners and put back in cell order (by distribution), the cells read
    again beside them."""
    src = _CellTail(whole, first) if first else whole
    t = src.n_cells
    gather = SortedGather(fetch, src.n_points, plan.window)
    # the merge and the gather on a worker thread, the distribution on this one: two cores
    corners = corners_by_vertex(src, plan.chunk, plan.sort_mem, plan.tmpdir, "metacells: sort corners by vertex"
                                if plan.progress else None, plan.chunk * 2,
                                lambda it: _counted(it, "read cells", 4 * t, plan))
    placed = _cell_order(background(_corner_owners(corners, gather)), 4 * t, plan)
    owners = _Rows((c["owner"] for c in placed), np.empty(0, np.uint32))
    for start, cells in src.iter_cells(plan.chunk * 2):
        yield first + start, cells, owners.take(cells.size).reshape(-1, 4)
    owners.close()


# ---------------------------------------------------------------- 3. each metacell's cells and owned vertices
class _Buckets:
    """Records appended to one temporary file per bucket, buffered (``buffer`` bytes pending a file)."""

    def __init__(self, folder: Path, tag: str, files: int, buffer: int, plan: _Plan) -> None:
        self.paths = [folder / f"{tag}{b:04d}" for b in range(files)]
        self.outs = [open_exclusive(p) for p in self.paths]
        self.counts = [0] * files
        self.pending: list[list[np.ndarray]] = [[] for _ in range(files)]
        self.held = [0] * files
        self.buffer, self.plan = buffer, plan
        self.dtype: np.dtype | None = None

    def add(self, rec: np.ndarray, bucket: np.ndarray) -> None:
        """``rec[i]`` to bucket ``bucket[i]``, each bucket's records in their order here (stable)."""
        if not len(rec):
            return
        self.dtype = rec.dtype
        order = stable_argsort(bucket)
        rec = _take(rec, order)
        edges = np.searchsorted(bucket[order], np.arange(len(self.paths) + 1, dtype=bucket.dtype))
        for b in np.flatnonzero(np.diff(edges)).tolist():
            part = rec[edges[b]:edges[b + 1]].copy()  # a view would hold the whole chunk
            self.pending[b].append(part)
            self.held[b] += part.nbytes
            self.counts[b] += len(part)
            if self.held[b] >= self.buffer:
                self._flush(b)

    def _flush(self, b: int) -> None:
        if self.pending[b]:
            write_array(self.outs[b], np.concatenate(self.pending[b]), self.plan.tmpdir, temporary=True)
            self.pending[b], self.held[b] = [], 0

    def close(self) -> None:
        try:
            for b in range(len(self.paths)):
                self._flush(b)
        finally:
            for f in self.outs:
                f.close()

    MASKED = 16  # up to this many metacells in a file: each one's records picked out by a mask

    def sorted_chunks(self, b: int, dtype: np.dtype, per: int) -> Iterator[np.ndarray]:
        """Bucket ``b``'s records stably by ``mc`` (in memory where it fits 1.25 sort shares, else an
        external sort); the file is removed when read.

        In memory, one metacell's records at a time: a file of one metacell is in order already
        (a stable distribution), a file of a few gives each one's by a mask (the file, a mask and
        that metacell held: not a sorted copy of the file and its index; Blunt Fin x512's 8
        metacells a file, 4 MB), a file of more its pieces of the stable order."""
        n, path, plan = self.counts[b], self.paths[b], self.plan
        try:
            if not n:
                return
            if n * dtype.itemsize <= plan.sort_mem * 5 // 8:
                rec = np.fromfile(path, dtype, count=n)
                if per == 1:
                    yield rec
                    return
                mc = rec["mc"]
                counts = np.bincount(mc, minlength=per)
                present = np.flatnonzero(counts).tolist()
                if len(present) <= self.MASKED:
                    for k in present:
                        yield rec[mc == k]
                    return
                order = np.argsort(mc, kind="stable")
                ends = np.cumsum(counts).tolist()
                for k in present:
                    yield _take(rec, order[ends[k] - int(counts[k]):ends[k]])
            else:
                yield from external_sort(_file_chunks(path, dtype, n, plan.chunk * 4), lambda r: r["mc"],
                                         plan.sort_mem, plan.tmpdir, out_records=plan.chunk * 4)
        finally:
            path.unlink()


def _first_owners(owner: np.ndarray) -> np.ndarray:
    """(k, 4) bool: corner j's owner is none of corners 0..j-1's (each cell once per distinct owner)."""
    o0, o1, o2, o3 = owner[:, 0], owner[:, 1], owner[:, 2], owner[:, 3]
    first = np.empty(owner.shape, bool)
    first[:, 0] = True
    first[:, 1] = o1 != o0
    first[:, 2] = (o2 != o0) & (o2 != o1)
    first[:, 3] = (o3 != o0) & (o3 != o1) & (o3 != o2)
    return first


def _by_metacell(cells: Iterator[tuple[int, np.ndarray, np.ndarray]], owners: _Owners, n: int, t: int,
                 n_metacells: int, plan: _Plan, most_files: int = 512) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Each non-empty metacell in order: its cells ``(nc, 4)`` (vertex ids, in cell order) and its
    owned vertices (increasing), as a sort of ``(metacell, cell)`` would give them.

    A cell goes to every distinct owner of its corners. The cells arrive in cell order, so a
    stable distribution by metacell is that sort: one row a cell and metacell (its metacell within
    its file, 2 bytes, and its 4 vertex ids: 18 bytes where ids fit 32 bits) appended to one
    temporary file per range of metacells, the owned vertices likewise, then each file read back
    and ordered by metacell (stably: in memory, or by an external sort if it is bigger than a
    sort's share); the counts per metacell cut them. Blunt Fin x64: 14.6 M rows, 262 MB written
    and read once (the former 36-byte record per corner: 2.2 GB).
    """
    files = max(1, min(n_metacells, most_files))
    per = -(-n_metacells // files)  # metacells a file
    vdt = np.dtype("<u4") if n <= 1 << 32 else np.dtype("<i8")
    mdt = np.dtype("<u2") if per <= 1 << 16 else np.dtype("<u4")
    cell_rec = np.dtype([("mc", mdt), ("v", vdt, (4,))])
    own_rec = np.dtype([("mc", mdt), ("v", vdt)])
    n_cells = np.zeros(n_metacells, np.int64)
    n_owned = np.zeros(n_metacells, np.int64)
    buffer = max(1 << 15, plan.sort_mem // 2 // (2 * files))  # (two files a bucket)
    with private_folder(plan.tmpdir, "mcb") as tmp:
        cell_files = _Buckets(tmp, "cells", files, buffer, plan)
        own_files = _Buckets(tmp, "owned", files, buffer, plan)
        try:
            with maybe_bar("metacells: cells by metacell" if plan.progress else None, t, unit="cell") as pb:
                for _, vertex, owner in cells:
                    ci, cj = np.nonzero(_first_owners(owner))
                    mc = owner[ci, cj]
                    n_cells += np.bincount(mc, minlength=n_metacells)
                    rec = np.empty(len(ci), cell_rec)
                    rec["mc"] = mc % per
                    rec["v"] = np.take(vertex, ci, axis=0)
                    cell_files.add(rec, mc // per)
                    pb.update(len(owner))
                for start in range(0, n, plan.chunk * 4):
                    (mc,) = owners.fetch(start, start + plan.chunk * 4)
                    n_owned += np.bincount(mc, minlength=n_metacells)
                    rec = np.empty(len(mc), own_rec)
                    rec["mc"], rec["v"] = mc % per, np.arange(start, start + len(mc))
                    own_files.add(rec, mc // per)
        finally:
            cell_files.close()
            own_files.close()
        owners.release()
        empty_cells, empty_owned = np.empty(0, cell_rec), np.empty(0, own_rec)
        with maybe_bar("metacells: each metacell's vertices" if plan.progress else None,
                       int(np.count_nonzero(n_owned | n_cells)), unit="metacell") as pb:
            for b in range(files):
                cell_rows = _Rows(cell_files.sorted_chunks(b, cell_rec, per), empty_cells)
                own_rows = _Rows(own_files.sorted_chunks(b, own_rec, per), empty_owned)
                for k in range(b * per, min(n_metacells, (b + 1) * per)):
                    if n_owned[k] or n_cells[k]:
                        yield cell_rows.take(int(n_cells[k]))["v"], own_rows.take(int(n_owned[k]))["v"]
                        pb.update(1)
                for rows in (cell_rows, own_rows):
                    rows.close()


def _sort_rows(cells: np.ndarray) -> np.ndarray:
    """Each row of (m, 4) ascending (a 5-comparator network, column by column)."""
    k = [cells[:, c].copy() for c in range(4)]
    for a, b in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        lo, hi = np.minimum(k[a], k[b]), np.maximum(k[a], k[b])
        k[a], k[b] = lo, hi
    return np.stack(k, axis=1)


def _topology(corners: np.ndarray, owned: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One metacell's vertices (increasing global id), local cells (rows increasing, compact
    indices) and owned mask, from its cells' vertex ids ``(nc, 4)`` and its owned vertex ids."""
    corners = corners.reshape(-1)
    # one sort of every owned and corner vertex id gives the vertices in increasing global id and
    # each corner's local index (a run of equal ids is one vertex): no search per corner
    n_own = len(owned)
    allv = np.concatenate([owned, corners])
    order = stable_argsort(allv)
    sv = allv[order]
    new = np.empty(len(sv), bool)
    new[:1] = True
    np.not_equal(sv[1:], sv[:-1], out=new[1:])
    rank = np.cumsum(new) - 1
    local_all = np.empty(len(sv), np.int64)
    local_all[order] = rank
    ids = sv[new]
    mine = np.zeros(len(ids), bool)
    mine[local_all[:n_own]] = True
    local = local_all[n_own:].astype(cell_dtype(len(ids)))
    return ids.astype(np.int64), _sort_rows(local.reshape(-1, 4)), mine


def _cell_order(records: Iterator[np.ndarray], n_corners: int, plan: _Plan) -> Iterator[np.ndarray]:
    """Corner records in position (cell, slot) order: positions are every number below
    ``n_corners`` once, so a distribution by position range and each file's records put in their
    places (no comparison sort) is that sort, in one write and one read of the records (the merge
    sort it replaces took two passes over Blunt Fin x64's 1.7 GB of them)."""
    yield from _distributed(records, lambda r: r["position"], n_corners, plan, "cell order", dense=True)


def _distributed(records: Iterator[np.ndarray], key: KeyFunc, n_keys: int, plan: _Plan, desc: str,
                 dense: bool, most_files: int = 256) -> Iterator[np.ndarray]:
    """The records ordered by ``key`` (in ``[0, n_keys)``), stably, through one temporary file per
    range of keys (buffered, half a sort's share for all the buffers), each read back and ordered
    in memory (``dense``: every key once, so each record goes to its place; else a stable sort),
    or by an external sort where a file is bigger than that."""
    files = max(1, min(n_keys, most_files))
    per = -(-n_keys // files)  # keys a file
    buffer = max(1 << 15, plan.sort_mem // 2 // files)  # bytes pending a file before it is written
    dtype: np.dtype | None = None
    with private_folder(plan.tmpdir, "mcb") as tmp:
        paths = [Path(tmp) / f"bucket{b:04d}" for b in range(files)]
        outs = [open_exclusive(p) for p in paths]
        counts = [0] * files
        try:
            pending: list[list[np.ndarray]] = [[] for _ in range(files)]
            held = [0] * files
            for chunk in records:
                if not len(chunk):
                    continue
                dtype = chunk.dtype
                bucket = np.asarray(key(chunk)).astype(np.uint64) // np.uint64(per)
                order = stable_argsort(bucket)
                chunk = _take(chunk, order)
                edges = np.searchsorted(bucket[order], np.arange(files + 1, dtype=np.uint64))
                for b in np.flatnonzero(np.diff(edges)).tolist():
                    part = chunk[edges[b]:edges[b + 1]].copy()  # a view would hold the whole chunk
                    pending[b].append(part)
                    held[b] += part.nbytes
                    counts[b] += len(part)
                    if held[b] >= buffer:
                        write_array(outs[b], np.concatenate(pending[b]), plan.tmpdir, temporary=True)
                        pending[b], held[b] = [], 0
            for b in range(files):
                if pending[b]:
                    write_array(outs[b], np.concatenate(pending[b]), plan.tmpdir, temporary=True)
                    pending[b] = []
        finally:
            for f in outs:
                f.close()
        if dtype is None:
            return
        with maybe_bar(f"metacells: {desc}" if plan.progress else None, sum(counts), unit="rec") as pb:
            for b, path in enumerate(paths):
                if counts[b] * dtype.itemsize <= plan.sort_mem * 5 // 8:  # with its ordered copy: 1.25 shares
                    rec = np.fromfile(path, dtype, count=counts[b])
                    k = np.asarray(key(rec)).astype(np.int64)
                    if dense and len(rec):  # keys b*per .. b*per + count - 1, each once
                        if int(k.min()) != b * per or int(k.max()) != b * per + len(rec) - 1:
                            raise AssertionError("distribution lost records")
                        out = np.empty_like(rec)
                        out[k - b * per] = rec
                        rec = out
                    elif len(rec) and per > 1:  # (one key a file is in order already: a stable distribution)
                        rec = _take(rec, stable_argsort(k))  # the unsorted one freed
                    del k
                    if len(rec):
                        yield rec
                    del rec
                else:
                    yield from external_sort(_file_chunks(path, dtype, counts[b], plan.chunk * 4), key,
                                             plan.sort_mem, plan.tmpdir, out_records=plan.chunk * 4)
                path.unlink()
                pb.update(counts[b])


def _file_chunks(path: Path, dtype: np.dtype, n: int, chunk: int) -> Iterator[np.ndarray]:
    with open(path, "rb") as f:
        for start in range(0, n, chunk):
            yield np.fromfile(f, dtype, count=min(chunk, n - start))


# ---------------------------------------------------------------- 4. the stored vertices' values
def _slots(groups: Iterator[tuple[np.ndarray, np.ndarray]], topo: Path, shapes: list[tuple[int, int]],
           plan: _Plan) -> Iterator[np.ndarray]:
    """Each metacell's topology into ``topo`` (ids, cells, owned; its ``(nv, nc)`` appended to
    ``shapes``), yielding its ``(vertex, slot)`` records: slots are the stored vertices in file order."""
    first = 0
    with open_exclusive(topo) as f:
        for corners, owned_ids in groups:
            ids, cells, owned = _topology(corners, owned_ids)
            for part in (ids, cells, owned.view(np.uint8)):
                write_array(f, part, plan.tmpdir, temporary=True)
            shapes.append((len(ids), len(cells)))
            slot = np.empty(len(ids), SLOT)
            slot["vertex"], slot["slot"] = ids, np.arange(first, first + len(ids), dtype=np.uint64)
            first += len(ids)
            yield slot


def _by_slot(by_vertex: Iterator[np.ndarray], gather: SortedGather, plan: _Plan, record: np.dtype,
             keep: Path | None) -> Iterator[np.ndarray]:
    """The gathered values of vertex-sorted slots, sorted back into slot order; ``keep``: the
    vertex-sorted slots written there too (for the other fields and steps)."""
    def values() -> Iterator[np.ndarray]:
        f = open_exclusive(keep) if keep is not None else None
        try:
            for chunk in by_vertex:
                if f is not None:
                    write_array(f, chunk, plan.tmpdir, temporary=True)
                got = gather(chunk["vertex"])
                rec = np.empty(len(chunk), record)
                rec["slot"] = chunk["slot"]
                if record == XYZS:
                    rec["xyzs"][:, :3], rec["xyzs"][:, 3] = got
                else:
                    rec["value"] = got[0]
                yield rec
        finally:
            if f is not None:
                f.close()

    return plan.sort(background(values()), lambda r: r["slot"], "")


class _Rows:
    """Consecutive rows of a stream of arrays, ``take(k)`` at a time (``empty``: what ``take(0)`` gives)."""

    def __init__(self, chunks: Iterator[np.ndarray], empty: np.ndarray | None = None) -> None:
        self.chunks = chunks
        self.head: np.ndarray | None = None
        self.at = 0
        self.empty = empty

    def prime(self) -> None:
        """Fetch the first chunk (every pass before it runs now); nothing if there is none."""
        if self.head is None:
            self.head = next(self.chunks, None)

    def take(self, k: int) -> np.ndarray:
        parts: list[np.ndarray] = []
        while k:
            if self.head is None or self.at == len(self.head):  # (a missing row: StopIteration)
                self.head, self.at = next(self.chunks), 0
            head = self.head
            got = min(k, len(head) - self.at)
            parts.append(head[self.at:self.at + got])
            self.at += got
            k -= got
        if not parts:
            assert self.empty is not None
            return self.empty
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def close(self) -> None:
        """The rest of the stream must be empty (a lost record is an internal error); closed."""
        rest = (0 if self.head is None else len(self.head) - self.at) + sum(len(c) for c in self.chunks)
        close = getattr(self.chunks, "close", None)
        if close is not None:
            close()
        if rest:
            raise AssertionError(f"{rest} records left over")


def _topologies(topo: Path, shapes: list[tuple[int, int]]) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The metacells' ``(ids, cells, owned)`` back from the topology file, in order."""
    if not shapes:
        return
    with open(topo, "rb") as f:
        for nv, nc in shapes:
            yield (np.fromfile(f, np.int64, nv), np.fromfile(f, cell_dtype(nv), 4 * nc).reshape(nc, 4),
                   np.fromfile(f, np.uint8, nv).view(np.bool_))


class _Selected(MeshSource):
    """A source whose scalar (and first stored field) is ``field`` at ``step`` of another."""

    def __init__(self, src: MeshSource, field: str, step: int) -> None:
        self.src, self.field, self.step = src, field, step
        self.n_points, self.n_cells, self.path = src.n_points, src.n_cells, src.path
        self.scalar_name, self.content_hash = field, src.content_hash

    def iter_cells(self, chunk_cells: int, first: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        return self.src.iter_cells(chunk_cells, first)

    def read_vertices(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        points, _ = self.src.read_vertices(start, stop)
        return points, self.src.read_field(self.field, self.step, start, stop)

    def read_field(self, name: str, step: int, start: int, stop: int) -> np.ndarray:
        return self.src.read_field(name, step, start, stop)


def build_metacells(mesh: str | Path | TetMesh, out_path: str | Path,
                    vertices_per_metacell: int | None = None, memory: int = 64 << 20,
                    tmpdir: str | Path | None = None, progress: bool = True, field: str | None = None,
                    step: int | None = None) -> int:
    """Write the metacell file of a mesh in about ``memory`` bytes; return the number of metacells.

    Every field of every step is stored (the geometry once, see :mod:`viewer.io.ugc`);
    ``field`` and/or ``step`` store only that field and/or that step.

    Examples
    --------
    >>> import tempfile, os
    >>> from viewer.preprocess.generate import holed_mesh
    >>> from viewer.io.ugc import MetacellFile
    >>> p = os.path.join(tempfile.mkdtemp(), "h.ugc")
    >>> build_metacells(holed_mesh(), p, vertices_per_metacell=20, progress=False)
    8
    >>> int(MetacellFile(p).index["n_owned"].sum()) == holed_mesh().n_points
    True
    """
    out_path = Path(out_path)
    m = int(vertices_per_metacell or DEFAULT_VERTICES_PER_METACELL)
    if m < 1:
        raise ValueError("vertices_per_metacell must be positive")
    folder = work_folder(out_path, tmpdir)
    plan = _Plan(memory, folder, progress)
    with open_source(mesh) as whole, private_folder(folder, "mc") as tmp:
        names = [field] if field is not None else list(whole.field_names)
        steps = [int(step)] if step is not None else list(range(max(1, len(whole.times))))
        for name in names:
            if name not in whole.field_names:
                raise UgviewError(f"{_name(mesh)}: no field {name!r}; it has {', '.join(whole.field_names)}")
        if not all(0 <= s < max(1, len(whole.times)) for s in steps):
            raise UgviewError(f"{_name(mesh)}: no step {step}")
        times = [whole.times[s] for s in steps] if whole.times and step is None else []
        src = whole if (names[0], steps[0]) == (whole.scalar_name, 0) else _Selected(whole, names[0], steps[0])
        if progress:
            announce(f"building the metacells of {_name(mesh)} ({src.n_cells:,} cells) in {out_path}")
        ofile = Path(tmp) / "owners"
        s, owner = _partition(src, plan, m, ofile)
        owners = _Owners(owner, ofile, src.n_points)
        del owner  # (held by ``owners`` alone, which releases it after the distribution)
        try:
            return _write(src, plan, owners, out_path, m, s, Path(tmp), (names, steps, times))
        finally:
            owners.close()


def _write(src: MeshSource, plan: _Plan, owners: _Owners, out_path: Path, m: int, s: int, tmp: Path,
           stored: tuple[list[str], list[int], list[float]]) -> int:
    """Passes 2 to 4 and the values: ``stored`` names the fields, the source's steps and their times."""
    t = src.n_cells
    cells = _cells_direct(src, owners, plan.chunk * 2) if owners.in_memory else \
        _cells_paged(src, plan, owners.fetch) if PAGE_OWNERS else _cells_sorted(src, plan, owners.fetch)
    # each stage's producer on a worker thread, its consumer on the next: two cores
    groups = background(_by_metacell(background(cells), owners, src.n_points, t, s ** 3, plan))
    names, steps, times = stored
    arrays = [(k, j) for j in range(len(steps)) for k in range(len(names)) if (k, j) != (0, 0)]
    topo, shapes = tmp / "topology", list[tuple[int, int]]()
    by_vertex = plan.sort(_slots(groups, topo, shapes, plan), lambda r: r["vertex"], "stored vertices by id")
    kept = tmp / "slots-by-vertex" if arrays else None
    gather = SortedGather(src.read_vertices, src.n_points, plan.window)
    xyzs = _Rows(c["xyzs"] for c in _by_slot(by_vertex, gather, plan, XYZS, kept))
    meta = {"n_vertices": src.n_points, "n_cells": t, "scalar_name": names[0], "fields": names,
            "times": times, "vertices_per_metacell": m, "slabs": s, "source_content_hash": src.content_hash}
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    count = 0
    from viewer.preprocess.resample import Resampler, preview_max_dim, source_bounds

    box = source_bounds(src, plan.chunk)   # the window's GPU preview, resampled from the metacells
    preview = Resampler(box, preview_max_dim(t, box, 4 * plan.sort_mem))  # (the budget)
    xyzs.prime()  # every pass before the metacells runs here, each with its bars
    pending: collections.deque[Future] = collections.deque()
    with UgcWriter(out_path, meta) as w, ThreadPoolExecutor(1, thread_name_prefix="ugview-preview") as resampling:
        with maybe_bar("metacells: write" if plan.progress else None, len(shapes), unit="metacell") as pb:
            for ids, cellrows, owned in _topologies(topo, shapes):
                x = xyzs.take(len(ids))
                mc = Metacell(ids, np.ascontiguousarray(x[:, :3]), np.ascontiguousarray(x[:, 3]), cellrows, owned)
                blo, bhi = w.add(mc)
                lo, hi = np.minimum(lo, blo), np.maximum(hi, bhi)
                # each cell once: in the metacell owning its first (smallest id) vertex; on a
                # worker thread (one, so in order), at most two metacells behind
                while len(pending) >= 2:
                    pending.popleft().result()
                pending.append(resampling.submit(preview.add, mc.points, mc.scalar,
                                                 mc.cells[mc.owned[mc.cells[:, 0]]]))
                count += 1
                pb.update(1)
        for job in pending:
            job.result()
        if arrays:
            assert kept is not None
            _values(src, plan, w, [(k, j, names[k], steps[j]) for k, j in arrays], kept)
        empty = count == 0
        w.update_meta(bounds=[0.0] * 6 if empty else [float(v) for k in range(3) for v in (lo[k], hi[k])],
                      scalar_range=[0.0, 0.0] if empty else w.scalar_range)
        if not empty:
            w.add_preview(preview.result())
    return count


def _values(src: MeshSource, plan: _Plan, w: UgcWriter, arrays: list[tuple[int, int, str, int]],
            by_vertex: Path) -> None:
    """Every other field and step's values in slot order, one array at a time: per field and step a
    synchronous scan of its values along the vertex-sorted slots and a sort back by slot."""
    n = w.n_slots
    with maybe_bar("metacells: fields and steps" if plan.progress else None, len(arrays), unit="array") as pb:
        for k, j, name, step in arrays:  # stored as field k at step j: the source's ``name`` at ``step``
            def fetch(a: int, b: int, name: str = name, step: int = step) -> tuple[np.ndarray, ...]:
                return (src.read_field(name, step, a, min(b, src.n_points)),)

            gather = SortedGather(fetch, src.n_points, plan.window)
            sorted_slots = _file_chunks(by_vertex, SLOT, n, plan.chunk * 4)
            w.add_values(k, j, (c["value"] for c in _by_slot(sorted_slots, gather, plan, VALUE, None)))
            pb.update(1)


__all__ = ["build_metacells", "DEFAULT_VERTICES_PER_METACELL"]
