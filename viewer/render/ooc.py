"""Out-of-core ZSweep over metacells (DESIGN.md section 4; Farias & Silva 2001, "Out-of-core ZSweep").

Per view, from the metacell index alone: every metacell's bounding box is
projected (its 8 corners) to a screen rectangle and to the eye depths of its
nearest and farthest corners. Per screen tile, in row-band order:

* the metacells whose rectangle meets the tile, ordered by nearest corner;
* the sweep keeps a *pool* of cells from the metacells loaded so far, in order
  of their front-most vertex; a metacell is loaded (merged into the pool) when
  the sweep reaches its nearest corner, and released (evictable) once the sweep
  passes its farthest corner;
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
depth, their tile ranges). Prepared metacells stay cached while the budget
allows, so adjacent tiles do not re-read them. Memory: the budget covers the
resident metacells, the prefetch queue and the tile's pending lists; it does
not depend on the image size or on the mesh size (only on the metacell size).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from threading import Event

import numpy as np

from viewer.errors import UgviewError
from viewer.io.ugc import MetacellFile
from viewer.model import Camera, TransferFunction
from viewer.render.prefetch import Prefetcher
from viewer.render.sweep import (
    SEGMENT_BYTES,
    TileSweeper,
    cell_tiles,
    default_tile,
    eye_vertices,
    tiles_of,
    vertex_pixels,
)

PREPARED_BYTES_PER_CELL = 64 + 4 + 16 + 16  # packed, front, tile ranges, sort temporaries
CAPACITY = 64


@dataclass
class Prepared:
    """The cells one metacell projects in this view, ordered by front-most vertex depth."""

    packed: np.ndarray  # (m, 16) float32
    front: np.ndarray   # (m,) float32
    tiles: tuple[np.ndarray, ...]  # tx0, tx1, ty0, ty1 (int32)

    @property
    def nbytes(self) -> int:
        return self.packed.nbytes + self.front.nbytes + sum(t.nbytes for t in self.tiles)


def owned_front_cells(ids: np.ndarray, cells: np.ndarray, n_owned: int, z: np.ndarray) -> np.ndarray:
    """Local cells (vertices sorted by global id) whose front-most vertex this metacell owns.

    Front-most: minimum eye depth ``z``, ties broken by the smaller global id
    (``argmin`` takes the first minimum and the vertices are in id order).
    """
    gid = ids[cells]
    order = np.argsort(gid, axis=1, kind="stable")
    by_id = np.take_along_axis(cells, order, axis=1)
    slot = np.argmin(z[by_id], axis=1)
    front_vertex = by_id[np.arange(len(by_id)), slot]
    return by_id[front_vertex < n_owned]


def prepare(f: MetacellFile, k: int, camera: Camera, tile: int, width: int, height: int) -> Prepared:
    """Read metacell ``k`` and prepare it for this view (runs on a prefetch thread)."""
    mc = f.read(k)
    ev = eye_vertices(camera, mc.points, mc.scalar)
    cells = owned_front_cells(mc.ids, mc.cells.astype(np.int64), mc.n_owned, ev[:, 2])
    tiles = cell_tiles(vertex_pixels(camera, ev, width, height), cells, tile, width, height)
    visible = tiles[0] <= tiles[1]
    cells = cells[visible]
    front = ev[cells, 2].min(axis=1)
    order = np.argsort(front, kind="stable")
    cells = cells[order]
    return Prepared(ev[cells].reshape(-1, 16), front[order], tuple(t[visible][order] for t in tiles))


def metacell_screen(index: np.ndarray, camera: Camera, tile: int, width: int,
                    height: int) -> tuple[np.ndarray, ...]:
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


def render_ooc(metacells_path: str | Path, camera: Camera, tf: TransferFunction, width: int, height: int, *,
               tile: int | None = None, memory: int = 64 << 20, prefetch: int = 2, sink: object = None,
               stats: dict | None = None, cancel: Event | None = None,
               on_progress: Callable[[int, int], None] | None = None,
               runtime: object = None) -> np.ndarray | None:
    """Render a ``.ugc`` metacell file with out-of-core ZSweep (see the module docstring).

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
    from viewer.render.cl import get_runtime
    from viewer.render.image import ArraySink

    t_start = time.perf_counter()
    rt = runtime or get_runtime()
    tile = int(tile or default_tile(rt))
    st = stats if stats is not None else {}
    with MetacellFile(metacells_path) as f:
        n_mc = len(f.index)
        st.update(method="ooc", device=rt.name, cells=int(f.meta.get("n_cells", 0)), tile=tile, width=width,
                  height=height, metacells_total=n_mc, bytes_read=0)
        budget = _check_budget(f, memory, tile)
        out = sink if sink is not None else ArraySink(width, height)
        try:
            _render(f, camera, tf, width, height, tile, memory, budget, prefetch, out, st, cancel, on_progress, rt)
            out.close()
        except BaseException:
            out.abort()
            raise
    st["seconds"] = time.perf_counter() - t_start
    st["us_per_cell"] = 1e6 * st["seconds"] / max(1, st["cells"])
    return out.array if sink is None else None


def _estimate(index: np.ndarray, k: int) -> int:
    return int(index["nbytes"][k]) + PREPARED_BYTES_PER_CELL * int(index["n_cells"][k])


def _check_budget(f: MetacellFile, memory: int, tile: int) -> int:
    """Bytes left for metacells; a clear error when the largest metacell does not fit."""
    lists = tile * tile * CAPACITY * SEGMENT_BYTES
    budget = int(memory) - lists
    if len(f.index) == 0:
        return max(budget, 0)
    sizes = f.index["nbytes"].astype(np.int64) + PREPARED_BYTES_PER_CELL * f.index["n_cells"].astype(np.int64)
    largest = int(sizes.max())
    if budget < largest:
        raise UgviewError(f"{f.path}: memory budget {memory >> 20} MiB is smaller than the largest metacell "
                          f"({largest / 2**20:.1f} MiB prepared, plus {lists >> 20} MiB of pending lists); "
                          f"rebuild the metacells with a smaller --vertices-per-metacell or raise --memory")
    return budget


def _tile_lists(near: np.ndarray, tiles: tuple[np.ndarray, ...], tile: int, width: int,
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


def _render(f: MetacellFile, camera: Camera, tf: TransferFunction, width: int, height: int, tile: int,
            memory: int, budget: int, prefetch: int, out: object, st: dict, cancel: Event | None,
            on_progress: Callable[[int, int], None] | None, rt: object) -> None:
    near, far, mtiles = metacell_screen(f.index, camera, tile, width, height)
    lists = _tile_lists(near, mtiles, tile, width, height)

    def load(k: int) -> tuple[Prepared, int]:
        prep = prepare(f, k, camera, tile, width, height)
        st["bytes_read"] += int(f.index["nbytes"][k])  # += on an int is atomic enough under the GIL
        return prep, prep.nbytes

    pf = Prefetcher(load, lambda k: _estimate(f.index, k), np.concatenate(lists + [np.zeros(0, int)]).tolist(),
                    budget, prefetch, st)
    sweeper = TileSweeper(rt, camera, tf, width, height, tile, memory, capacity=CAPACITY, stats=st)
    st["projected_cells"] = 0
    try:
        for t, (x0, y0, tw, th) in enumerate(tiles_of(width, height, tile)):
            sweeper.begin(x0, y0, tw, th)
            _sweep_tile(sweeper, pf, lists[t], near, far, (x0 // tile, y0 // tile), st, cancel)
            out.put(x0, y0, sweeper.finish())
            pf.release_all()
            if on_progress is not None:
                on_progress(t + 1, len(lists))
    finally:
        pf.close()
    st["tiles"] = len(lists)


def _tile_cells(prep: Prepared, tx: int, ty: int) -> tuple[np.ndarray, np.ndarray]:
    tx0, tx1, ty0, ty1 = prep.tiles
    sel = np.nonzero((tx0 <= tx) & (tx1 >= tx) & (ty0 <= ty) & (ty1 >= ty))[0]
    return prep.packed[sel], prep.front[sel]


def _merge(pool: tuple[np.ndarray, np.ndarray], new: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, ...]:
    """Merge two front-sorted cell sets (stable: pool first among equals)."""
    (pp, pfr), (npk, nfr) = pool, new
    if len(pfr) == 0:
        return npk, nfr
    if len(nfr) == 0:
        return pp, pfr
    at = np.searchsorted(pfr, nfr, side="right") + np.arange(len(nfr))
    mask = np.zeros(len(pfr) + len(nfr), bool)
    mask[at] = True
    packed = np.empty((len(mask), 16), np.float32)
    front = np.empty(len(mask), np.float32)
    packed[mask], front[mask] = npk, nfr
    packed[~mask], front[~mask] = pp, pfr
    return packed, front


def _sweep_tile(sweeper: TileSweeper, pf: Prefetcher, mcs: np.ndarray, near: np.ndarray, far: np.ndarray,
                txy: tuple[int, int], st: dict, cancel: Event | None) -> None:
    pool: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 16), np.float32), np.zeros(0, np.float32))
    active: list[int] = []
    i = 0
    while not sweeper.done:
        # load every metacell whose nearest corner the sweep has reached
        while i < len(mcs) and (len(pool[1]) == 0 or near[mcs[i]] <= pool[1][0]):
            k = int(mcs[i])
            new = _tile_cells(pf.get(k), *txy)
            st["projected_cells"] += len(new[1])
            pool = _merge(pool, new)
            active.append(k)
            i += 1
        if len(pool[1]) == 0:
            break
        limit = float(near[mcs[i]]) if i < len(mcs) else math.inf
        take = max(1, int(np.searchsorted(pool[1], limit, side="left")))
        z = min(limit, float(pool[1][take])) if take < len(pool[1]) else limit
        sweeper.sweep(pool[0][:take], pool[1][:take], z, cancel)
        pool = (pool[0][take:], pool[1][take:])
        # metacells whose farthest corner the sweep has passed are no longer needed by this tile
        for k in [k for k in active if far[k] < z]:
            pf.release(k)
            active.remove(k)
