"""In-core ZSweep, batched for data-parallel kernels (docs/design.md section 4; Farias & Silva 2001).

The whole indexed mesh is in memory. Per view:

1. every vertex to eye space once (:func:`viewer.render.sweep.eye_points`);
   cells ordered by the eye depth of their front-most vertex (one argsort);
   the kernel puts each cell's vertex ids in ascending order itself (the
   canonical face order);
2. cells binned to screen tiles by their projected bounding box, vectorized:
   one expansion of (cell, tile) pairs and one stable sort by tile give every
   tile's cells in sweep order (:func:`tile_lists`);
3. whole row bands of tiles go to :func:`viewer.render.sweep.sweep_tiles`:
   one kernel launch sweeps many tiles, a work-group per tile, each front to
   back in adaptive batches on the device (rasterize into pending lists, sort
   and composite the final segments), and the finished tiles go to the sink
   in row-band order. The kernel reads the cells by index from the eye
   vertices; nothing is packed on the host.

The only Python loops are over launches, never over cells or batches.

Defaults, as measured on PoCL with 2 cores (``benchmarks/results.md``, ZSweep
section, has the profile): tiles of 32 pixels on a CPU, 192 pending segments a pixel
to start with (64 made Blunt Fin grow the lists once, and in core a growth
re-runs the tile; with 128 a batch that overflows is retried at half its size
and the device splits more tiles into several batches: Blunt Fin 512 x 512 took
about 290 batches and 1 retry for 256 tiles, with 192 about 130 and none, 3 %
less CPU; 256 was slower). ``memory`` bounds the pending lists only (the mesh is in
memory anyway): a list growth that would exceed it is a
:class:`~viewer.errors.UgviewError` asking for a smaller ``--tile``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from threading import Event
from typing import TYPE_CHECKING

import numpy as np

from viewer.model import Camera, TetMesh, TransferFunction
from viewer.render.stats import RenderStats

if TYPE_CHECKING:
    from viewer.render.cl import Runtime
    from viewer.render.image import Sink
from viewer.render.sweep import (
    argsort_stable,
    default_tile,
    eye_vertices,
    sweep_tiles,
    tile_lists,
    tiles_of,
    vertex_pixels,
)

CHUNK = 1 << 20  # cells per vectorized pass (bounds the temporaries)
CAPACITY = 192  # pending segments per pixel before a batch is split (grows if one cell overflows)
LAUNCH_CELLS = 1 << 20  # listed cells per kernel launch (whole row bands; bounds the list and the output)


def sweep_order(eyev: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's front-most vertex depth, and the cells in sweep order (by that depth)."""
    z = np.ascontiguousarray(eyev[:, 2])
    front = np.empty(len(cells), np.float32)
    for i in range(0, len(cells), CHUNK):
        c = cells[i:i + CHUNK]
        front[i:i + CHUNK] = np.minimum(np.minimum(np.take(z, c[:, 0]), np.take(z, c[:, 1])),
                                        np.minimum(np.take(z, c[:, 2]), np.take(z, c[:, 3])))
    return front, argsort_stable(front).astype(np.int32)


def bin_cells(camera: Camera, eyev: np.ndarray, cells: np.ndarray, tile: int, width: int,
              height: int) -> tuple[np.ndarray, ...]:
    """Tile ranges (tx0, tx1, ty0, ty1) int32 of every cell (empty: tx0 > tx1), as
    :func:`viewer.render.sweep.cell_tiles` computes them: the vertices' tile numbers first (floor
    and clip are monotonic, so the min / max over a cell's vertices commute with them), then one
    min / max of 4 gathered int16 columns per cell."""
    lo_x, hi_x, lo_y, hi_y = vertex_pixels(camera, eyev, width, height)
    ntx, nty = -(-width // tile), -(-height // tile)

    def tiles_of_vertices(v: np.ndarray, shift: float, lim: int) -> np.ndarray:
        t = np.floor(np.clip(v.astype(np.float64) - 0.5 + shift, -1, lim) / tile)
        return t.astype(np.int16 if max(ntx, nty) < 2**14 else np.int32)

    per_vertex = [(tiles_of_vertices(lo_x, -1.5, width), np.minimum),
                  (tiles_of_vertices(hi_x, 1.5, width), np.maximum),
                  (tiles_of_vertices(lo_y, -1.5, height), np.minimum),
                  (tiles_of_vertices(hi_y, 1.5, height), np.maximum)]
    out = [np.empty(len(cells), np.int32) for _ in range(4)]
    for i in range(0, len(cells), CHUNK):
        c = cells[i:i + CHUNK]
        for k, (t, fn) in enumerate(per_vertex):
            # np.take: 2-3x fancy indexing's speed on these gathers, the same values
            out[k][i:i + CHUNK] = fn(fn(np.take(t, c[:, 0]), np.take(t, c[:, 1])),
                                     fn(np.take(t, c[:, 2]), np.take(t, c[:, 3])))
    return clip_tile_ranges(out, ntx, nty)


def clip_tile_ranges(ranges: list[np.ndarray], ntx: int, nty: int) -> tuple[np.ndarray, ...]:
    """The tile ranges ``[tx0, tx1, ty0, ty1]`` (int32, unclipped) clipped to the ``ntx`` x ``nty``
    tiles in place, a range wholly off the screen made empty (tx0 = 1 > tx1 = 0)."""
    tx0, tx1, ty0, ty1 = ranges
    empty = tx1 < 0
    empty |= tx0 > ntx - 1
    empty |= ty1 < 0
    empty |= ty0 > nty - 1
    np.clip(tx0, 0, ntx - 1, out=tx0)
    np.clip(tx1, 0, ntx - 1, out=tx1)
    np.clip(ty0, 0, nty - 1, out=ty0)
    np.clip(ty1, 0, nty - 1, out=ty1)
    tx0[empty] = 1
    tx1[empty] = 0
    return tx0, tx1, ty0, ty1


def render_zsweep(mesh: TetMesh, camera: Camera, tf: TransferFunction, width: int, height: int, *,
                  tile: int | None = None, memory: int = 64 << 20, sink: Sink | None = None,
                  stats: RenderStats | dict | None = None, cancel: Event | None = None,
                  on_progress: Callable[[int, int], None] | None = None,
                  runtime: Runtime | None = None) -> np.ndarray | None:
    """Render ``mesh`` with in-core ZSweep.

    Returns the premultiplied RGBA image (height, width, 4) float32 when ``sink``
    is None; otherwise streams tiles into ``sink`` (row-band order), closes it and
    returns None. ``stats`` (a :class:`RenderStats`) receives counts and a time profile.

    Examples
    --------
    >>> from viewer.preprocess.generate import cube_5tets
    >>> m = cube_5tets()
    >>> cam = Camera.reset_to(m.bounds)
    >>> img = render_zsweep(m, cam, TransferFunction.default(m.scalar_range, m.bounds), 32, 32)
    >>> img.shape, bool(img[16, 16, 3] > 0.1), float(img[0, 0, 3])
    ((32, 32, 4), True, 0.0)
    """
    from viewer.render.cl import get_runtime, note_device
    from viewer.render.image import ArraySink

    t_start = time.perf_counter()
    cpu_start = time.process_time()
    rt = runtime or get_runtime()
    snap = rt.counters.snapshot()
    tile = int(tile or default_tile(rt, in_core=True))
    st = RenderStats.of(stats)
    st.method, st.device, st.cells, st.tile, st.width, st.height = \
        "zsweep", rt.name, mesh.n_cells, tile, width, height
    out: Sink = sink if sink is not None else ArraySink(width, height)
    try:
        eyev = eye_vertices(camera, mesh.points, mesh.scalar)
        cells4 = mesh.cells if mesh.cells.dtype == np.int32 else mesh.cells.astype(np.int32)
        with ThreadPoolExecutor(1) as pool:  # NumPy releases the GIL: bin while the main thread sorts
            binned = pool.submit(bin_cells, camera, eyev, cells4, tile, width, height)
            front, order = sweep_order(eyev, cells4)
            ranges = binned.result()
        ntx, nty = -(-width // tile), -(-height // tile)
        cells, offsets = tile_lists(ranges, order, ntx, nty)
        st.cells_projected = len(cells)  # cells x tiles they meet
        st.setup_seconds = time.perf_counter() - t_start
        _sweep_tiles(rt, camera, tf, out, (eyev, cells4, front, mesh.cells), cells, offsets, tile, width, height, memory,
                     st, cancel, on_progress)
        out.close()
    except BaseException:
        out.abort()
        raise
    st.seconds = time.perf_counter() - t_start
    st.cpu_seconds = time.process_time() - cpu_start  # all threads, the driver's included
    st.us_per_cell = 1e6 * st.seconds / max(1, mesh.n_cells)
    note_device(st, rt, snap)
    return out.array if sink is None and isinstance(out, ArraySink) else None


def _launches(cells: np.ndarray, offsets: np.ndarray, tile: int, width: int, height: int,
              memory: int | None = None):
    """Whole row bands of tiles per launch until a launch lists ``LAUNCH_CELLS`` cells, or its
    tiles' image (16 bytes a pixel) would pass a quarter of ``memory`` (at least one band)
    (yields ``(tiles, cells, offsets)`` with offsets relative to the launch)."""
    ntx = -(-width // tile)
    tiles = list(tiles_of(width, height, tile))
    band_bytes = ntx * tile * tile * 16
    max_bands = max(1, (memory // 4) // band_bytes) if memory else 1 << 30
    first = 0
    for band_end in range(ntx, len(tiles) + 1, ntx):
        if band_end == len(tiles) or offsets[band_end] - offsets[first] >= LAUNCH_CELLS \
                or band_end - first >= max_bands * ntx:
            lo, hi = int(offsets[first]), int(offsets[band_end])
            yield tiles[first:band_end], cells[lo:hi], offsets[first:band_end + 1] - lo
            first = band_end


def _sweep_tiles(rt: Runtime, camera: Camera, tf: TransferFunction, out: Sink,
                 mesh: tuple[np.ndarray, ...], cells: np.ndarray, offsets: np.ndarray,
                 tile: int, width: int, height: int, memory: int, st: RenderStats, cancel: Event | None,
                 on_progress: Callable[[int, int], None] | None) -> None:
    total = -(-width // tile) * -(-height // tile)
    done = 0
    launches = _launches(cells, offsets, tile, width, height, memory)
    for x0, y0, img in sweep_tiles(rt, camera, tf, width, height, tile, memory, CAPACITY, st, mesh, launches,
                                   cancel):
        out.put(x0, y0, img)
        done += 1
        if on_progress is not None:
            on_progress(done, total)
    st.tiles = total
