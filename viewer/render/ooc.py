"""Out-of-core ZSweep over metacells (docs/design.md section 4; Farias & Silva 2001, "Out-of-core ZSweep").

Per view, from the metacell index alone: every metacell's bounding box is
projected (its 8 corners) to a screen rectangle and to the eye depths of its
nearest and farthest corners. Tiles are swept band by band, left to right or,
where a simulation of the reads says it reads fewer metacells, every other band
right to left (:func:`serpentine`: consecutive tiles are neighbours also at the
turn; the finished tiles of a right-to-left band are held until the band is
whole, so the sink still gets row-band order). Per screen tile:

* the metacells whose rectangle meets the tile, ordered by nearest corner;
* the sweep keeps a *pool* of the tile's cells from the metacells loaded so
  far, in order of their front-most vertex; a metacell is loaded (its cells
  meeting the tile merged into the pool) when the sweep reaches its nearest
  corner. From then on only the pool holds its cells, and each leaves the pool
  as the sweep passes it, so everything of the metacell is freed at the latest
  when the sweep passes its farthest corner (the prepared metacell itself
  stays in the cache only while the budget allows). A metacell's cells in a tile
  join the pool as a *run*: their local cells and fronts, and a copy of only the
  eye vertices they use (a quarter of the metacell's, typically);
* cells are handed to the :class:`~viewer.render.sweep.TileSweeper` with the
  sweep depth ``min(next cell front in the pool, nearest corner of the
  metacells not loaded yet)``: no cell still on disk can start before it.

A cell is stored in every metacell owning one of its vertices; it is projected
only by the metacell owning its *front-most vertex* in this view: minimum eye
depth (float32, computed element-wise so every metacell gets the same bits),
ties broken by the smaller global vertex id. So each cell counts once.

Metacells are read by :class:`~viewer.render.prefetch.Prefetcher` threads in
sweep order ahead of need and prepared for the view on those threads (eye
coordinates, the cells this metacell projects, packed and ordered by front
depth, their tile ranges). The whole need sequence (tiles in sweep order, each
tile's metacells by nearest corner) is known from the index before the first
read, so the cache evicts the prepared metacell needed farthest in the future
(Belady), and adjacent tiles do not re-read what they share; a finished read lands in the
cache on its thread and the next starts, so read-ahead goes as deep as the budget allows. A
sweep step takes at most 1/24 of the budget's cells (:data:`STEP_SHARE`): runs join a tile's
pool later, the pool stays small and the cache keeps the room. Memory: the budget covers the
resident metacells, the metacells being prepared, the tile's pool of loaded cells,
one band of finished tiles (a right-to-left band's, held for the sink),
its pending lists (on CPU drivers one pool per strip that follows the mean list
depth, see :func:`viewer.render.sweep.pooled_lists`) and a share for what the C
heap keeps (:data:`HEAP_SLACK`); it does not depend on the image size or on the
mesh size (only on the metacell size and the tile's depth). A prepared metacell lives in
anonymous memory maps of its own (:func:`mapped_copies`), so an evicted one gives its pages
back at once whatever the order of evictions, and the heap's free pages (the swept pools')
are returned every few steps (:func:`trim_heap`): the holes that metacells read again and
again left in the heap grew with the number of metacells read.
"""

from __future__ import annotations

import math
import mmap
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from threading import Event
from typing import TYPE_CHECKING

import numpy as np

from viewer.errors import UgviewError
from viewer.io.ugc import MetacellFile
from viewer.model import Camera, TransferFunction
from viewer.render import check_cancel
from viewer.render.prefetch import Prefetcher
from viewer.render.stats import RenderStats
from viewer.render.zsweep import bin_cells

if TYPE_CHECKING:
    from viewer.render.cl import Runtime
    from viewer.render.image import Sink
from viewer.render.sweep import (
    SEGMENT_BYTES,
    TileSweeper,
    argsort_stable,
    cell_tiles,
    default_tile,
    eye_vertices,
    row_min,
    tile_lists,
    tiles_of,
    vertex_pixels,
)

PREPARED_BYTES_PER_VERTEX = 16          # eye (x, y, z, s)
CAPACITY = 128
TAKE, MIN_TAKE = 1 << 16, 2048  # cells packed and handed to the sweeper per step (bounds the copies)
ALL = 1 << 62  # a take without a batch bound (the cells tied at the bound)
STEP_BYTES_PER_CELL = 400  # packed (64) x 3 copies, work items (~5 x 16), row temporaries (~128)
STEP_SHARE = 24  # a sweep step's cells take at most 1 / STEP_SHARE of the budget: smaller steps let
#                 metacells join a tile's pool later (a smaller pool, more room for the cache), larger ones
#                 launch less often (each launch is a gap in the device's work and a kernel prologue
#                 over every pixel of the strip). Blunt Fin x64 at 1024 x 1024, 64 MB, shared machine
#                 (load 6-13), 2 runs each: 32 -> 930 reads, 3026 launches, 13,925 batches, CPU 20.1-20.6 s
#                 (main thread 5.5 s); 16 -> 953-956, 1620, 11,435, 18.1-18.7 s (main 4.1-4.2 s);
#                 8 -> 1034, 915, 10,262, 19.3 s; 4 -> 1281 reads, 20.8 s. With two launches in flight
#                 (2026-12-24, AMD EPYC, 2 cores, load ~2, the same image): 16 -> 772-777 reads (1.51x, over
#                 issue 12's 1.5x), 10.6-13.5 s; 20 -> 761, 10.8 s; 24 -> 743-750 (1.45x), 12.1-12.3 s;
#                 32 -> 736-741, 12.0 s: 24 keeps the reads under 1.5x, its time within the runs' noise
PREPARE_FACTOR = 6  # raw bytes + id gathers and sorts while a metacell is prepared
TRIM_STEPS = 8  # the heap's free pages go back to the system every this many sweep steps (and per tile)
HEAP_SLACK = 0.2  # of the budget: freed blocks the C heap keeps, the driver's upload buffers (measured
#                  13 MB over the accounted bytes at the peak of Blunt Fin x64, 1024 x 1024, 64 MB)


@dataclass
class Prepared:
    """The cells one metacell projects in this view, ordered by front-most vertex depth (compact)."""

    eye: np.ndarray    # (nv, 4) float32 eye-space vertices and scalar
    cells: np.ndarray  # (m, 4) local vertices in increasing global id (uint16 where they fit, else int32),
    #                    ordered by front (the fronts are not kept: a tile's run takes them from ``eye``)
    rect: tuple[int, int, int, int]  # the tiles its cells meet: tx0, ty0, columns, rows
    by_tile: np.ndarray  # (pairs,) uint16 or int32: per tile of rect (row-major), its cells in sweep order
    offsets: np.ndarray  # (columns * rows + 1,) int64 into by_tile

    @property
    def nbytes(self) -> int:
        return self.eye.nbytes + self.cells.nbytes + self.by_tile.nbytes + self.offsets.nbytes


def index_dtype(n: int) -> np.dtype:
    """The smallest index type for indices below ``n``: a tile's pool of cells and the prepared
    metacells are mostly indices, so uint16 (metacells of up to 65,536 vertices) halves them."""
    return np.dtype(np.uint16) if n <= 1 << 16 else np.dtype(np.int32)


def owned_front_cells(cells: np.ndarray, owned: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells (local ids in increasing global id order, each row increasing) whose front-most
    vertex ``owned`` marks, and their fronts. Front-most: minimum eye depth ``z``, ties broken by
    the smaller id: the row's first column at the minimum (rows are increasing)."""
    zc = np.take(np.ascontiguousarray(z), cells)  # np.take: 2-10x fancy indexing's speed, same values
    flat = np.arange(0, 4 * len(cells), 4) + np.argmin(zc, axis=1)  # the front-most vertex, flat index
    keep = np.nonzero(np.take(owned, np.take(cells.reshape(-1), flat)))[0]
    return np.take(cells, keep, axis=0), np.take(zc.reshape(-1), np.take(flat, keep))


def tile_runs(ranges: tuple[np.ndarray, ...], rect: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per tile of ``rect`` (row-major) the cells (indices, increasing) whose tile ranges meet it,
    concatenated, and the offsets: :func:`viewer.render.sweep.tile_lists` for the few tiles a
    metacell meets, by a mask per tile row and per tile."""
    tx0, tx1, ty0, ty1 = ranges
    x0, y0, w, h = rect
    if w * h > 64:
        return tile_lists((tx0 - x0, tx1 - x0, ty0 - y0, ty1 - y0), np.arange(len(tx0), dtype=np.int32), w, h)
    parts, counts = [], []
    for ty in range(y0, y0 + h):
        row = np.nonzero((ty0 <= ty) & (ty1 >= ty))[0].astype(np.int32)
        a, b = np.take(tx0, row), np.take(tx1, row)
        for tx in range(x0, x0 + w):
            sel = row[(a <= tx) & (b >= tx)]
            parts.append(sel)
            counts.append(len(sel))
    offsets = np.zeros(w * h + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    return (np.concatenate(parts) if parts else np.zeros(0, np.int32)), offsets


def mapped_copies(*arrays: np.ndarray) -> list[np.ndarray]:
    """Copies of ``arrays`` in one anonymous memory map (each 16-byte aligned), unmapped when the
    last of them is freed. A prepared metacell lives in the cache for a while and is evicted in
    no particular order; as heap blocks (50-500 KB, below the mmap threshold) its holes stayed
    resident, as a map its pages go back to the system at once."""
    sizes = [(a.nbytes + 15) & ~15 for a in arrays]
    try:
        raw = np.frombuffer(mmap.mmap(-1, max(1, sum(sizes))), np.uint8)
    except OSError:  # out of maps (vm.max_map_count: two a resident metacell): heap copies, as before
        return [np.array(a, copy=True) for a in arrays]
    out, at = [], 0
    for a, n in zip(arrays, sizes, strict=True):
        view = raw[at:at + a.nbytes].view(a.dtype).reshape(a.shape)
        view[...] = a
        out.append(view)
        at += n
    return out


def prepare(f: MetacellFile, k: int, camera: Camera, tile: int, width: int, height: int) -> Prepared:
    """Read metacell ``k`` and prepare it for this view (runs on a prefetch thread). The file
    stores it ready: local vertices in increasing global id (local order is the global one: the
    canonical vertex order and the front-most tie break), cell rows increasing."""
    mc = f.read(k, reuse=True)  # views of this thread's read buffer: only derived arrays are kept
    ev = eye_vertices(camera, mc.points, mc.scalar)
    cells, front = owned_front_cells(mc.cells, mc.owned, ev[:, 2])
    cells = cells.astype(index_dtype(len(ev)), copy=False)
    del mc
    tiles = bin_cells(camera, ev, cells, tile, width, height)
    visible = np.nonzero(tiles[0] <= tiles[1])[0]
    order = np.take(visible, argsort_stable(np.take(front, visible)))
    tx0, tx1, ty0, ty1 = (np.take(t, order) for t in tiles)
    if len(order):
        x0, y0 = int(tx0.min()), int(ty0.min())
        rect = (x0, y0, int(tx1.max()) - x0 + 1, int(ty1.max()) - y0 + 1)
    else:
        rect = (0, 0, 0, 0)
    # each tile's cells as a slice, so the sweep of a tile only slices (on this prefetch thread
    # instead of the main one)
    by_tile, offsets = tile_runs((tx0, tx1, ty0, ty1), rect)
    # the eye vertices in a map of their own: a tile's run may keep them after the cache evicts the rest
    (eye,) = mapped_copies(ev)
    cells, by_tile, offsets = mapped_copies(np.take(cells, order, axis=0), by_tile.astype(index_dtype(len(order))),
                                            offsets)
    return Prepared(eye, cells, rect, by_tile, offsets)


def metacell_screen(index: np.ndarray, camera: Camera, tile: int, width: int,
                    height: int) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """Per metacell: nearest and farthest corner depths, and the tile ranges of its projected box."""
    lo, hi = index["bbox_min"].astype(np.float64), index["bbox_max"].astype(np.float64)
    corners = np.stack([np.where(np.array(b, bool), hi, lo) for b in np.ndindex(2, 2, 2)], axis=1)
    flat = corners.reshape(-1, 3)
    ev = np.zeros((len(flat), 4), np.float32)
    ev[:, :3] = eye_vertices(camera, flat.astype(np.float32), np.zeros(len(flat), np.float32))[:, :3]
    z = ev[:, 2].astype(np.float64).reshape(-1, 8)
    # a hair wider than the box: activating early or releasing late is always safe
    pad = 1e-5 * (np.abs(z).max() + 1.0)
    near, far = z.min(axis=1) - pad, z.max(axis=1) + pad
    tiles = cell_tiles(vertex_pixels(camera, ev, width, height),
                       np.arange(len(flat)).reshape(-1, 8), tile, width, height)
    return near.astype(np.float32), far.astype(np.float32), tiles


_M_MMAP_THRESHOLD, _M_ARENA_MAX = -3, -8  # glibc malloc.h
MMAP_THRESHOLD = 1 << 20        # out of core, in-core ZSweep, auto: blocks of 1 MiB and more are mmapped
MIR_MMAP_THRESHOLD = 64 << 20   # --method mir: its big temporaries stay in the heap between rounds


def limit_allocator_slack(method: str | None = None) -> bool:
    """Keep freed metacell arrays from lingering in the C heap (glibc only; once per process).

    glibc raises its mmap threshold each time a big block is freed, after which
    big NumPy arrays come from the heap and, freed, stay in the process; every
    thread also gets its own heap. A fixed 1 MiB threshold and two heaps took the
    peak RSS of Blunt Fin x64 at 1024 x 1024 (``--memory 64M``) from 217 to 183
    MB for about 7 % more CPU time (benchmarks/results.md). ``method`` (the command's
    ``--method``): ``'mir'`` gets a 64 MiB threshold instead (:data:`MIR_MMAP_THRESHOLD`): it
    allocates and frees arrays of several MiB per projection round, each a fresh mmap whose pages
    the kernel zeroes at the first touch, 1-2 s of system time per 1024 x 1024 render at 1 MiB
    (benchmarks/allocator.py); its peak grows by what the heap keeps, not by the mesh. Every
    other method (and ``auto``, which may pick out-of-core) keeps 1 MiB, whose bound out of core
    needs. Returns whether it applied.
    """
    global _ALLOCATOR_SET
    if _ALLOCATOR_SET is not None:
        return _ALLOCATOR_SET
    threshold = MIR_MMAP_THRESHOLD if method == "mir" else MMAP_THRESHOLD
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        _ALLOCATOR_SET = bool(libc.mallopt(_M_MMAP_THRESHOLD, threshold)) and bool(libc.mallopt(_M_ARENA_MAX, 2))
    except (OSError, AttributeError):
        _ALLOCATOR_SET = False
    return _ALLOCATOR_SET


_ALLOCATOR_SET: bool | None = None


def _heap_trimmer() -> Callable[[], None]:
    """glibc's ``malloc_trim(0)``: the whole free pages inside the heaps go back to the system
    (``free`` returns only the top of a heap). The renderer's metacells and pools are many
    blocks of 50-500 KB, below the mmap threshold; evicted and swept at random they leave holes
    that stay resident: at the peak of Blunt Fin x512 at 1024 x 1024, ``--memory 256M``, 56 MB of
    free heap (x64: 22 MB). A no-op where the C library has none."""
    try:
        import ctypes

        trim = ctypes.CDLL("libc.so.6").malloc_trim
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError):
        return lambda: None
    return lambda: None if trim(0) else None


trim_heap = _heap_trimmer()


def render_ooc(metacells_path: str | Path, camera: Camera, tf: TransferFunction, width: int, height: int, *,
               tile: int | None = None, memory: int = 64 << 20, prefetch: int = 2, sink: Sink | None = None,
               stats: RenderStats | dict | None = None, cancel: Event | None = None,
               on_progress: Callable[[int, int], None] | None = None,
               runtime: Runtime | None = None, order: str = "serpentine",
               evict: str = "belady", field: str | None = None, step: int | None = None) -> np.ndarray | None:
    """Render a ``.ugc`` metacell file with out-of-core ZSweep (see the module docstring).

    ``field`` and ``step``: which of the file's fields and steps (default: its default field
    at step 0); the geometry is the same for all of them, only the values read differ.

    ``order``: 'serpentine' (every other band right to left, where :func:`simulated_reads`
    says it reads fewer metacells than row order, the band it holds for the sink counted) or
    'rows' (every band left to right); ``evict``: 'belady' or 'lru'. The image is the same with
    all of them, only the metacell reads differ ('rows' and 'lru' are the former choices, kept
    to measure against); ``stats`` gets ``tile_order``.

    Returns the premultiplied RGBA image (height, width, 4) float32 when ``sink``
    is None; otherwise streams tiles into ``sink``, closes it and returns None.

    Examples
    --------
    >>> import os, tempfile
    >>> from viewer.preprocess.generate import holed_mesh
    >>> from viewer.preprocess.metacells import build_metacells
    >>> m = holed_mesh()
    >>> p = os.path.join(tempfile.mkdtemp(), "h.ugc")
    >>> _ = build_metacells(m, p, vertices_per_metacell=30, progress=False)
    >>> img = render_ooc(p, Camera.reset_to(m.bounds), TransferFunction.default(m.scalar_range, m.bounds),
    ...                  24, 24)
    >>> img.shape, bool(img[..., 3].max() > 0.1)
    ((24, 24, 4), True)
    """
    from viewer.render.cl import get_runtime, note_device
    from viewer.render.image import ArraySink

    t_start = time.perf_counter()
    cpu_start = time.process_time()
    rt = runtime or get_runtime()
    snap = rt.counters.snapshot()
    tile = int(tile or default_tile(rt))
    st = RenderStats.of(stats)
    with MetacellFile(metacells_path, field, step) as f:  # (``step`` is reused below for the batch size)
        st.method, st.device, st.cells, st.tile = "ooc", rt.name, int(f.meta.get("n_cells", 0)), tile
        st.width, st.height, st.metacells_total, st.bytes_read = width, height, len(f.index), 0
        budget, step = check_budget(f, memory, tile, prefetch)
        out: Sink = sink if sink is not None else ArraySink(width, height)
        try:
            if order not in ("serpentine", "rows"):
                raise ValueError(f"unknown tile order {order!r}")
            _render(f, camera, tf, width, height, tile, memory, (budget, step), prefetch, out, st, cancel,
                    on_progress, rt, order == "serpentine", evict)
            out.close()
        except BaseException:
            out.abort()
            raise
    st.seconds = time.perf_counter() - t_start
    st.cpu_seconds = time.process_time() - cpu_start  # all threads, the driver's included
    st.us_per_cell = 1e6 * st.seconds / max(1, st.cells)
    note_device(st, rt, snap)
    return out.array if sink is None and isinstance(out, ArraySink) else None


def estimate_bytes(index: np.ndarray, k: int) -> int:
    """Prepared bytes of metacell ``k`` at most (all its cells projected by it): eye vertices, and
    per cell its local ids and about 2 tile-list entries."""
    nv, nc = int(index["n_vertices"][k]), int(index["n_cells"][k])
    per_cell = 4 * index_dtype(nv).itemsize + 2 * index_dtype(nc).itemsize
    return PREPARED_BYTES_PER_VERTEX * nv + per_cell * nc


def check_budget(f: MetacellFile, memory: int, tile: int, prefetch: int) -> tuple[int, int]:
    """Split the budget: ``(bytes for resident metacells, cells packed per sweep step)``.

    The budget covers the tile's pending lists, the working set of a sweep step
    (packed cells, work items and their temporaries, about :data:`STEP_BYTES_PER_CELL`
    a cell), the metacells being prepared on the prefetch threads (raw bytes and
    temporaries, about :data:`PREPARE_FACTOR` times the raw size each) and the
    prepared metacells kept resident, less :data:`HEAP_SLACK` of it held back for
    what the heap and the driver keep beyond the live arrays. A budget that cannot
    hold the largest metacell is a user error.
    """
    lists = tile * tile * CAPACITY * SEGMENT_BYTES
    if len(f.index) == 0:
        return max(int(memory) - lists, 0), MIN_TAKE
    raw = int(f.index["nbytes"].max())
    prepared = max(estimate_bytes(f.index, k) for k in range(len(f.index)))
    preparing = max(1, prefetch) * PREPARE_FACTOR * raw
    step = int(np.clip((int(memory) // STEP_SHARE) // STEP_BYTES_PER_CELL, MIN_TAKE, TAKE))
    slack = int(HEAP_SLACK * int(memory))
    budget = int(memory) - slack - lists - preparing - step * STEP_BYTES_PER_CELL
    if budget < prepared:
        need = int((lists + preparing + MIN_TAKE * STEP_BYTES_PER_CELL + prepared) / (1 - HEAP_SLACK))
        raise UgviewError(f"{f.path}: memory budget {memory / 2**20:.1f} MiB is too small for its largest metacell "
                          f"({raw / 2**20:.1f} MiB on disk; about {need / 2**20:.1f} MiB needed with "
                          f"{prefetch} prefetch threads and --tile {tile}); rebuild the metacells with a smaller "
                          f"--vertices-per-metacell or raise --memory")
    return budget, step


def metacell_tile_lists(near: np.ndarray, tiles: tuple[np.ndarray, ...], tile: int, width: int,
                height: int) -> list[np.ndarray]:
    """For every tile (row-band order) its metacells ordered by nearest corner."""
    tx0, tx1, ty0, ty1 = tiles
    by_near = np.argsort(near, kind="stable")
    out = []
    for x0, y0, _, _ in tiles_of(width, height, tile):
        tx, ty = x0 // tile, y0 // tile
        meets = (tx0[by_near] <= tx) & (tx1[by_near] >= tx) & (ty0[by_near] <= ty) & (ty1[by_near] >= ty)
        out.append(by_near[meets])
    return out


def serpentine(ntx: int, nty: int) -> list[int]:
    """Tile indices (row-band order: ``ty * ntx + tx``) in sweep order: band by band, every other
    band right to left, so consecutive tiles are neighbours (they share most metacells) also
    across the turn from one band to the next.

    >>> serpentine(3, 2)
    [0, 1, 2, 5, 4, 3]
    """
    return [ty * ntx + (tx if ty % 2 == 0 else ntx - 1 - tx) for ty in range(nty) for tx in range(ntx)]


def tile_sequence(lists: list[np.ndarray], order: list[int]) -> list[int]:
    """The need sequence: every tile's metacells (by nearest corner), the tiles in ``order``."""
    return np.concatenate([lists[t] for t in order] + [np.zeros(0, np.int64)]).astype(np.int64).tolist()


def simulated_reads(seq: list[int], size: np.ndarray, budget: int) -> int:
    """Metacell reads of the need sequence ``seq`` with a cache of ``budget`` bytes under Belady's
    rule (``size``: bytes per metacell): what the prefetcher does, read-ahead left out.

    >>> simulated_reads([0, 1, 2, 0, 1, 2], np.ones(3, int), 2)
    4
    """
    n = len(seq)
    nxt = [0] * n
    last: dict[int, int] = {}
    for i in range(n - 1, -1, -1):
        nxt[i] = last.get(seq[i], n + seq[i])  # never again: beyond the end, distinct
        last[seq[i]] = i
    cache: dict[int, int] = {}
    used = reads = 0
    for i, k in enumerate(seq):
        if k not in cache:
            reads += 1
            while cache and used + size[k] > budget:
                j = max(cache, key=cache.__getitem__)
                used -= int(size[j])
                del cache[j]
            used += int(size[k])
        cache[k] = nxt[i]
    return reads


def _render(f: MetacellFile, camera: Camera, tf: TransferFunction, width: int, height: int, tile: int,
            memory: int, plan: tuple[int, int], prefetch: int, out: Sink, st: RenderStats, cancel: Event | None,
            on_progress: Callable[[int, int], None] | None, rt: Runtime, serpentine_order: bool = True,
            evict: str = "belady") -> None:
    near, _, mtiles = metacell_screen(f.index, camera, tile, width, height)
    lists = metacell_tile_lists(near, mtiles, tile, width, height)
    rects = list(tiles_of(width, height, tile))
    ntx = -(-width // tile)
    # serpentine order: the sink takes row-band order (left to right), so a right-to-left band's
    # tiles are held until the band is whole: one band of images, taken from the metacells' share;
    # taken where it reads fewer metacells than row order with the whole share (both simulated)
    order, budget, st["tile_order"] = list(range(len(rects))), plan[0], "rows"
    if serpentine_order:
        size = np.array([estimate_bytes(f.index, k) for k in range(len(f.index))], np.int64)
        snake, less = serpentine(ntx, len(rects) // ntx), plan[0] - tile * width * 16
        if less >= size.max(initial=0) and (simulated_reads(tile_sequence(lists, snake), size, less)
                                            < simulated_reads(tile_sequence(lists, order), size, budget)):
            order, budget, st["tile_order"] = snake, less, "serpentine"

    lock = threading.Lock()

    ratio = [0.0]  # the largest prepared / estimated bytes so far (a view projects only some cells)

    def load(k: int) -> tuple[Prepared, int]:  # on a prefetch thread
        prep = prepare(f, k, camera, tile, width, height)
        with lock:
            st.bytes_read += f.read_bytes(k)
            ratio[0] = max(ratio[0], prep.nbytes / max(1, estimate_bytes(f.index, k)))
        return prep, prep.nbytes

    def estimate(k: int) -> int:  # a read ahead reserves what metacells of this view took, at most
        full = estimate_bytes(f.index, k)
        return int(full * min(1.0, 1.1 * ratio[0])) if ratio[0] else full

    live: dict[int, tuple[int, int]] = {}  # per metacell in the tile's pool: (its cells' bytes, eye bytes)
    grown: list[int] = []  # the sweeper's pending lists: [bytes at the start], once it exists

    def external() -> int:  # held outside the cache: the tile's unswept cells and grown pending lists;
        # a run's eye vertices are the cached metacell's own array while the cache holds it
        held = sum(a if k in pf.cache else a + e for k, (a, e) in tuple(live.items()))  # a snapshot
        return held + (sweeper.lists_bytes - grown[0] if grown else 0)

    st.pool_bytes = 0
    pf = Prefetcher(load, estimate, tile_sequence(lists, order), budget, prefetch, st,
                    external, policy=evict)
    st.projected_cells = 0
    position = {(x0, y0): t for t, (x0, y0, _, _) in enumerate(rects)}
    held: dict[int, np.ndarray] = {}  # finished tiles not yet due in row-band order
    due = 0
    try:
        # the first metacells are read and prepared while the sweeper is set up: its kernel may still
        # be building (``ugview render`` starts the build beside reading its input, and a .ugc's
        # header is quick: Blunt Fin x1 at 512 waited 60-70 ms there, 10-14 % of its render)
        pf.poke()
        sweeper = TileSweeper(rt, camera, tf, width, height, tile, memory, capacity=CAPACITY, stats=st)
        grown.append(sweeper.lists_bytes)
        done = 0
        for n, t in enumerate(order):
            x0, y0, tw, th = rects[t]
            check_cancel(cancel)
            sweeper.begin(x0, y0, tw, th)
            sweep_one_tile(sweeper, pf, lists[t], near, (x0 // tile, y0 // tile), plan[1], st, cancel, live)
            sweeper.finish()  # the next tile's first step is prepared while the device finishes this one
            pf.release_all()
            trim_heap()  # the tile's pool is freed: its holes (and the evicted metacells') go back
            for tx0, ty0, img in sweeper.completed() + (sweeper.flush() if n == len(order) - 1 else []):
                held[position[(tx0, ty0)]] = img
                done += 1
                if on_progress is not None:
                    on_progress(done, len(rects))
            while due in held:
                out.put(rects[due][0], rects[due][1], held.pop(due))
                due += 1
    finally:
        pf.close()
    st.tiles = len(rects)


@dataclass
class Run:
    """One loaded metacell's cells meeting the tile, front-sorted; ``pos`` is the first not yet swept."""

    eye: np.ndarray
    cells: np.ndarray
    front: np.ndarray
    pos: int = 0
    k: int = -1  # the metacell
    shared: bool = False  # ``eye`` is the prepared metacell's own array (else the run's copy)

    @property
    def nbytes(self) -> int:
        """What the run keeps alive: its cells, fronts and eye vertices (a shared eye array is also
        counted by the cache while the metacell stays there: see :attr:`held`)."""
        return self.cells.nbytes + self.front.nbytes + self.eye.nbytes

    @property
    def held(self) -> tuple[int, int]:
        """(bytes of its own, bytes of the eye array it shares with the prepared metacell)."""
        own = self.cells.nbytes + self.front.nbytes
        return (own, self.eye.nbytes) if self.shared else (own + self.eye.nbytes, 0)

    @property
    def next_front(self) -> float:
        return float(self.front[self.pos]) if self.pos < len(self.front) else math.inf


SHARE_EYE = 0.75  # a run using more of its metacell's vertices than this shares the metacell's eye array


def tile_run(prep: Prepared, tx: int, ty: int, k: int = -1) -> Run:
    """The metacell's cells meeting tile (tx, ty), compact: their local cells and fronts, and the
    eye vertices they use (renumbered in the same order, so local order stays the global one);
    where they use most of the metacell's vertices, the metacell's own eye array."""
    x0, y0, w, h = prep.rect
    if not (0 <= tx - x0 < w and 0 <= ty - y0 < h):
        return Run(prep.eye, prep.cells[:0], np.zeros(0, np.float32), k=k)
    t = (ty - y0) * w + (tx - x0)
    sel = prep.by_tile[prep.offsets[t]:prep.offsets[t + 1]]
    cells = np.take(prep.cells, sel, axis=0)
    front = row_min(np.take(prep.eye[:, 2], cells))  # (the same depths whichever eye array the run keeps)
    used = np.zeros(len(prep.eye), bool)
    used[cells.reshape(-1)] = True
    keep = np.flatnonzero(used)
    if len(keep) > SHARE_EYE * len(used):
        return Run(prep.eye, cells, front, k=k, shared=True)
    # the used vertices renumbered in order (a scatter of the new ids, a take of 16-byte rows:
    # 11 % less than a cumulative sum over every vertex and a boolean row selection)
    remap = np.zeros(len(prep.eye), cells.dtype)
    remap[keep] = np.arange(len(keep), dtype=cells.dtype)
    eye = np.take(rows16(prep.eye), keep).view(np.float32).reshape(-1, 4)
    return Run(eye, np.take(remap, cells), front, k=k)


def rows16(eye: np.ndarray) -> np.ndarray:
    """An (n, 4) float32 array (C order) as n 16-byte items (complex128: only moved, never computed)."""
    return np.ascontiguousarray(eye).view(np.complex128).reshape(len(eye))


EYES_PER_CELL = 3  # take: a step's runs merged through their concatenated eyes up to this many vertices a cell


def take(runs: list[Run], limit: float, most: int = TAKE, bound: float | None = None,
         alloc: Callable[[int], tuple[np.ndarray, np.ndarray] | None] | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """Remove from the runs the cells with front < ``limit`` (at most about ``most``), packed, front-sorted.

    ``bound``: the runs' (most + 1)-th smallest front (inf: fewer), where the caller knows it.
    ``alloc(n)``: where the ``n`` packed cells (n, 16) float32 and fronts (n,) go (the sweeper's
    upload arrays, :meth:`~viewer.render.sweep.TileSweeper.staging`), or None for new arrays."""
    # keep the batch bounded: stop at the (most + 1)-th smallest front
    limit = min(limit, kth_front(runs, most + 1, limit) if bound is None else bound)
    spans = []
    for r in runs:
        if not r.front[r.pos] < limit:  # most runs of a deep tile start beyond the step
            continue
        end = r.pos + int(np.searchsorted(r.front[r.pos:r.pos + most], limit, side="left"))
        if end > r.pos:
            spans.append((r, r.pos, end))
            r.pos = end
    runs[:] = [r for r in runs if r.pos < len(r.front)]
    n = sum(end - pos for _, pos, end in spans)
    if n == 0:
        return np.zeros((0, 16), np.float32), np.zeros(0, np.float32)
    dest = alloc(n) if alloc is not None else None
    packed, front = dest if dest is not None else (np.empty((n, 16), np.float32), np.empty(n, np.float32))
    # np.take gathers rows 10x faster than fancy indexing here (same values), and a vertex as one
    # 16-byte item (complex128 view) 1.8x faster than a row of 4 floats
    if len(spans) == 1:  # one run: already in front order
        r, pos, end = spans[0]
        np.take(rows16(r.eye), r.cells[pos:end], out=packed.view(np.complex128))
        front[:] = r.front[pos:end]
        return packed, front
    # several runs: merged by front. Where the runs' eye arrays are small beside the step (at most
    # 3 vertices a cell: the concatenated eyes and the ordered indices, 16 (V + n) bytes, are then no
    # more than the 64 n of cells gathered run by run), the order is taken on the cells' vertex
    # indices into the concatenated eyes, so the 64-byte cells are gathered once, already in order
    # (gathering them run by run and then permuting them moved every cell twice: a fifth of the main
    # thread's CPU on Blunt Fin x64 at 1024). Otherwise (a few cells of many big metacells: the
    # concatenation would be the step's largest temporary, +6 MB at the peak of Blunt Fin x512 at
    # 1024 with --memory 256M) the cells are gathered run by run and permuted.
    if sum(len(r.eye) for r, _, _ in spans) > EYES_PER_CELL * n:
        parts = np.empty((n, 4), np.complex128)
        fronts = np.empty(n, np.float32)
        at = 0
        for r, pos, end in spans:
            np.take(rows16(r.eye), r.cells[pos:end], out=parts[at:at + end - pos])
            fronts[at:at + end - pos] = r.front[pos:end]
            at += end - pos
        order = argsort_stable(fronts)
        np.take(parts, order, axis=0, out=packed.view(np.complex128))
        np.take(fronts, order, out=front)
        return packed, front
    idx = np.empty((n, 4), np.int32)
    fronts = np.empty(n, np.float32)
    eyes, at, base = [], 0, 0
    for r, pos, end in spans:
        np.add(r.cells[pos:end], np.int32(base), out=idx[at:at + end - pos])
        fronts[at:at + end - pos] = r.front[pos:end]
        eyes.append(rows16(r.eye))
        at += end - pos
        base += len(r.eye)
    order = argsort_stable(fronts)
    np.take(fronts, order, out=front)
    np.take(np.concatenate(eyes), np.take(idx, order, axis=0).reshape(-1),
            out=packed.view(np.complex128).reshape(-1))
    return packed, front


def kth_front(runs: list[Run], k: int, below: float = math.inf) -> float:
    """The k-th smallest front among the runs' unswept cells, if it is at most ``below``; else inf.

    Only fronts up to a bound are gathered: ``below``, or the k-th front of a run that has k
    left (the k-th of all runs is no later), so the candidates stay near k however many
    metacells the tile has loaded.
    """
    cand = k_smallest(runs, k, below)
    return float(cand.max()) if len(cand) >= k else math.inf


def k_smallest(runs: list[Run], k: int, below: float = math.inf) -> np.ndarray:
    """The k smallest unswept fronts of the runs (all of them if fewer), unordered; only fronts up
    to ``below`` or the k-th front of a run that has k left are gathered (see :func:`kth_front`).

    Where many runs each hold fewer than k (a deep tile: hundreds of metacells), that bound is
    loose and the gather was every unswept front, each step; every run's fronts sampled with
    stride s give a tighter one: a run's j-th sample has at least j s + 1 fronts at or before
    it, so the first sample (in value order) where these guarantees add up to k bounds the k-th
    front, and about k + s per run fronts are gathered.
    """
    bound = below
    for r in runs:
        if len(r.front) - r.pos >= k:
            bound = min(bound, float(r.front[r.pos + k - 1]))
    if len(runs) > 4 and sum(min(len(r.front) - r.pos, k) for r in runs) > 4 * k:
        s = max(1, k // 32)
        samples = [r.front[r.pos:r.pos + k:s] for r in runs]
        vals = np.concatenate(samples)
        gain = np.full(len(vals), s, np.int64)
        gain[np.cumsum([0] + [len(h) for h in samples[:-1]])] = 1  # a run's first sample: itself
        order = np.argsort(vals, kind="stable")  # a run's samples stay a prefix, ties included
        i = int(np.searchsorted(np.cumsum(gain[order]), k))
        if i < len(vals):
            bound = min(bound, float(vals[order[i]]))
    heads = [r.front[r.pos:r.pos + int(np.searchsorted(r.front[r.pos:r.pos + k], bound, side="right"))]
             for r in runs]
    cand = np.concatenate(heads) if heads else np.zeros(0, np.float32)
    return np.partition(cand, k - 1)[:k] if len(cand) > k else cand


def step_bounds(best: np.ndarray, step: int) -> tuple[float, float]:
    """The ``step``-th and (``step`` + 1)-th smallest of ``best`` (inf where it has fewer);
    partitions ``best`` in place when it holds more than ``step`` values."""
    if len(best) > step:
        best.partition((step - 1, step))
        return float(best[step - 1]), float(best[step])
    return (float(best.max()) if len(best) == step else math.inf), math.inf


def sweep_one_tile(sweeper: TileSweeper, pf: Prefetcher, mcs: np.ndarray, near: np.ndarray,
                txy: tuple[int, int], step: int, st: RenderStats, cancel: Event | None,
                live: dict[int, tuple[int, int]] | None = None) -> None:
    """Sweep one tile over its metacells (ordered by nearest corner ``near``).

    A step hands the sweeper up to ``step`` cells. Before it, every metacell whose
    nearest corner lies before the step's last cell front is loaded, so the step's
    cells are the first ``step`` of the whole tile in sweep order; the sweep depth
    after the step is the smaller of the next cell front and the next unloaded corner.

    ``live`` (optional) gets, per metacell with cells in the pool, :attr:`Run.held`: the bytes
    of the run's own arrays and of an eye array shared with the cached metacell (counted by the
    cache while it holds the metacell), so the budget counts each array once.
    """
    runs: list[Run] = []
    i = steps = 0
    while not sweeper.done:
        # load every metacell whose nearest corner this step's sweep will reach; the step's k-th
        # front only drops as runs join, so the k smallest fronts are merged in, run by run
        # (a gather over every run per metacell was quadratic in a deep tile's metacells)
        # the step + 1 smallest fronts: the step-th bounds the loading, the (step + 1)-th the batch
        best = k_smallest(runs, step + 1)
        kth, bound = step_bounds(best, step)
        while i < len(mcs) and near[mcs[i]] <= kth:
            k = int(mcs[i])
            run = tile_run(pf.get(k), *txy, k=k)
            pf.release(k)  # the run holds what this tile needs of k; the cache may evict it
            st.projected_cells += len(run.front)
            if len(run.front):
                runs.append(run)
                st.pool_bytes += run.nbytes
                if live is not None:
                    live[k] = run.held
                best = np.concatenate([best, run.front[:step + 1]])
                kth, bound = step_bounds(best, step)
                best = best[:step + 1]  # partitioned by step_bounds where longer
            i += 1
        if not runs:
            break
        limit = float(near[mcs[i]]) if i < len(mcs) else math.inf
        packed, front = take(runs, limit, step, bound, sweeper.staging)
        if len(front) == 0:  # ties at the batch bound: take them, all of them (a grid plane square to
            # the view gives thousands of cells one front; bounded by ``step`` this looped forever)
            nf = min(r.next_front for r in runs)
            packed, front = take(runs, float(np.nextafter(np.float32(nf), np.float32(np.inf))), ALL,
                                 alloc=sweeper.staging)
        z = min(limit, min((r.next_front for r in runs), default=math.inf))
        st.pool_bytes = sum(r.nbytes for r in runs)
        if live is not None:
            with pf.lock:  # read by the prefetch threads (a landed read evicts to fit)
                live.clear()
                live.update((r.k, r.held) for r in runs)
            pf.poke()  # the pool shrank: reads ahead that fit now start while this step sweeps
        st.max_pool_bytes = max(st.max_pool_bytes, st.pool_bytes)
        sweeper.sweep(packed, front, z, cancel, final=not runs and i >= len(mcs))
        steps += 1
        if steps % TRIM_STEPS == 0:
            trim_heap()  # swept runs and evicted metacells leave holes in the heap as the tile goes
    st.pool_bytes = 0
    if live is not None:
        with pf.lock:
            live.clear()
