"""In-core ZSweep, batched for data-parallel kernels (DESIGN.md section 4; Farias & Silva 2001).

The whole indexed mesh is in memory. Per view:

1. every vertex to eye space once (:func:`viewer.render.sweep.eye_points`),
   every cell's vertices sorted by global id (the kernels' canonical order),
   cells ordered by the eye depth of their front-most vertex (one argsort);
2. cells binned to screen tiles by their projected bounding box, vectorized:
   per row band the cells whose box meets the band, per tile of the band a
   boolean mask over those (the order by front depth is kept);
3. per tile, in row-band order, a :class:`~viewer.render.sweep.TileSweeper`
   sweeps the tile's cells front to back in adaptive batches (kernel 1
   intersects, kernel 2 sorts and composites the final segments) and the
   finished tile goes to the sink at once.

The only Python loops are over tiles and batches, never over cells.

Defaults, as measured on PoCL with 2 cores (``benchmarks/results.md``, ZSweep
section, has the profile): tiles of 64 pixels (32 and 128 were slower: more
tiles re-bin and re-launch, bigger ones make the pending lists leave the
caches), 64 pending segments a pixel to start with. ``memory`` bounds the
pending lists only (the mesh is in memory anyway): a list growth that would
exceed it is a :class:`~viewer.errors.UgviewError` asking for a smaller
``--tile``. About 85 % of a render is the two kernels; kernel 2 costs what
the exact segment integral costs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from threading import Event

import numpy as np

from viewer.model import Camera, TetMesh, TransferFunction
from viewer.render.sweep import (
    cell_tiles,
    default_tile,
    eye_vertices,
    pack_cells,
    row_min,
    sort_rows4,
    sweep_tiles,
    tiles_of,
    vertex_pixels,
)

CHUNK = 1 << 20  # cells per vectorized pass (bounds the temporaries)
CAPACITY = 128  # pending segments per pixel before a batch is split (grows if one cell overflows)
LAUNCH_BYTES = 32 << 20  # packed cells per kernel launch (whole row bands; bounds the host copy)


def sweep_order(eyev: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells with vertices sorted by id, ordered by front-most vertex depth; and those depths."""
    dtype = np.int32 if len(eyev) < 2**31 else np.int64
    by_id = np.empty(cells.shape, dtype)
    front = np.empty(len(by_id), np.float32)
    for i in range(0, len(by_id), CHUNK):
        by_id[i:i + CHUNK] = sort_rows4(cells[i:i + CHUNK])[0]
        front[i:i + CHUNK] = row_min(eyev[by_id[i:i + CHUNK], 2])
    order = np.argsort(front, kind="stable")
    return by_id[order], front[order]


def bin_cells(camera: Camera, eyev: np.ndarray, cells: np.ndarray, tile: int, width: int,
              height: int) -> tuple[np.ndarray, ...]:
    """Tile ranges (tx0, tx1, ty0, ty1) of every cell, computed chunk by chunk."""
    vpix = vertex_pixels(camera, eyev, width, height)
    parts = [cell_tiles(vpix, cells[i:i + CHUNK], tile, width, height) for i in range(0, len(cells), CHUNK)]
    if not parts:
        return tuple(np.zeros(0, np.int32) for _ in range(4))
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(4))


def render_zsweep(mesh: TetMesh, camera: Camera, tf: TransferFunction, width: int, height: int, *,
                  tile: int | None = None, memory: int = 64 << 20, sink: object = None,
                  stats: dict | None = None, cancel: Event | None = None,
                  on_progress: Callable[[int, int], None] | None = None,
                  runtime: object = None) -> np.ndarray | None:
    """Render ``mesh`` with in-core ZSweep.

    Returns the premultiplied RGBA image (height, width, 4) float32 when ``sink``
    is None; otherwise streams tiles into ``sink`` (row-band order), closes it and
    returns None. ``stats`` receives counts and a time profile.

    Examples
    --------
    >>> from viewer.preprocess.generate import cube_5tets
    >>> m = cube_5tets()
    >>> cam = Camera.reset_to(m.bounds)
    >>> img = render_zsweep(m, cam, TransferFunction.default(m.scalar_range, m.bounds), 32, 32)
    >>> img.shape, bool(img[16, 16, 3] > 0.1), float(img[0, 0, 3])
    ((32, 32, 4), True, 0.0)
    """
    from viewer.render.cl import get_runtime
    from viewer.render.image import ArraySink

    t_start = time.perf_counter()
    cpu_start = time.process_time()
    rt = runtime or get_runtime()
    tile = int(tile or default_tile(rt))
    st = stats if stats is not None else {}
    st.update(method="zsweep", device=rt.name, cells=mesh.n_cells, tile=tile, width=width, height=height)
    out = sink if sink is not None else ArraySink(width, height)
    try:
        eyev = eye_vertices(camera, mesh.points, mesh.scalar)
        cells, front = sweep_order(eyev, mesh.cells)
        tx0, tx1, ty0, ty1 = bin_cells(camera, eyev, cells, tile, width, height)
        st["setup_seconds"] = time.perf_counter() - t_start
        _sweep_tiles(rt, camera, tf, out, eyev, cells, front, (tx0, tx1, ty0, ty1), tile, width, height,
                     memory, st, cancel, on_progress)
        out.close()
    except BaseException:
        out.abort()
        raise
    st["seconds"] = time.perf_counter() - t_start
    st["cpu_seconds"] = time.process_time() - cpu_start  # all threads, the driver's included
    st["us_per_cell"] = 1e6 * st["seconds"] / max(1, mesh.n_cells)
    return out.array if sink is None else None


def _launches(eyev: np.ndarray, cells: np.ndarray, front: np.ndarray, ranges: tuple[np.ndarray, ...],
              tile: int, width: int, height: int, st: dict):
    """Whole row bands of tiles per launch, with their cells packed in sweep order, until a launch
    holds ``LAUNCH_BYTES`` of packed cells (yields ``(tiles, packed, front, offsets)``)."""
    tx0, tx1, ty0, ty1 = ranges
    tiles: list[tuple[int, int, int, int]] = []
    parts: list[np.ndarray] = []
    fronts: list[np.ndarray] = []
    offsets = [0]
    band_cells = None
    st["pack_seconds"] = 0.0
    st["cells_projected"] = 0  # cells x tiles they meet

    def launch():
        out = (list(tiles), np.concatenate(parts), np.concatenate(fronts), np.array(offsets, np.int64))
        tiles.clear(), parts.clear(), fronts.clear()
        del offsets[1:]
        return out

    for x0, y0, tw, th in tiles_of(width, height, tile):
        if x0 == 0:  # a new row band: the cells whose box meets it, in sweep order
            if tiles and offsets[-1] * 64 >= LAUNCH_BYTES:
                yield launch()
            b = y0 // tile
            band_cells = np.nonzero((ty0 <= b) & (ty1 >= b))[0]
        t = x0 // tile
        sel = band_cells[(tx0[band_cells] <= t) & (tx1[band_cells] >= t)]
        t0 = time.perf_counter()
        parts.append(pack_cells(eyev, cells[sel]))
        fronts.append(front[sel])
        st["pack_seconds"] += time.perf_counter() - t0
        st["cells_projected"] += len(sel)
        tiles.append((x0, y0, tw, th))
        offsets.append(offsets[-1] + len(sel))
    if tiles:
        yield launch()


def _sweep_tiles(rt: object, camera: Camera, tf: TransferFunction, out: object, eyev: np.ndarray,
                 cells: np.ndarray, front: np.ndarray, ranges: tuple[np.ndarray, ...], tile: int, width: int,
                 height: int, memory: int, st: dict, cancel: Event | None,
                 on_progress: Callable[[int, int], None] | None) -> None:
    total = -(-width // tile) * -(-height // tile)
    done = 0
    launches = _launches(eyev, cells, front, ranges, tile, width, height, st)
    for x0, y0, img in sweep_tiles(rt, camera, tf, width, height, tile, memory, CAPACITY, st, launches, cancel):
        out.put(x0, y0, img)
        done += 1
        if on_progress is not None:
            on_progress(done, total)
    st["tiles"] = total
