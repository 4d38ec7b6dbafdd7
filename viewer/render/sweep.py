"""The tile sweep shared by in-core and out-of-core ZSweep (DESIGN.md section 4).

A :class:`TileSweeper` owns one screen tile's OpenCL state: per pixel a
pending list of at most ``capacity`` segments and the accumulated ray. The
caller feeds it cells in front-to-back order of their front-most vertex
(:meth:`TileSweeper.sweep`); it cuts them into batches, and per batch runs
``zs_intersect`` (kernel 1, a work item per cell) and ``zs_composite``
(kernel 2, a work item per pixel) of ``kernels/zsweep.cl``. The sweep depth
``Z`` of a batch is the front depth of the next cell, or the caller's
``limit`` after the last one (out of core: the nearest corner of the
metacells not loaded yet), so every segment starting before ``Z`` is final.

Batch size is adaptive: after a batch that fits, the next is sized from
what the fullest pixel got per cell of this one and from the room left in the
fullest list (kernel 2 reports both); after an overflow (a pixel's list
would exceed ``capacity``) it halves. An overflowed batch
is rolled back (the per-pixel counts are restored from a device-side copy
taken before it) and retried smaller; a single cell that still overflows
doubles the capacity. No segment is ever dropped. A tile whose pixels are all
opaque (T < 1 - UG_OPAQUE) stops early.

Packed cells are float32 ``(m, 16)``: 4 vertices x (x, y, z, s) in eye space,
ordered by increasing *global* vertex id (:func:`pack_cells`), so the
kernel's canonical face order is the same in every cell sharing a face.
Eye coordinates come from :func:`eye_points`, an element-wise float64
transform (no BLAS, whose rounding may depend on the array's length): a
vertex gets bitwise the same eye coordinates whichever array it is in.
"""

from __future__ import annotations

import math
import time

import numpy as np

from viewer.errors import UgviewError
from viewer.model import Camera, TransferFunction

SEGMENT_BYTES = 16
ROWS_PER_ITEM = 8  # a big cell is intersected by several work items of this many rows
FIRST_BATCH = 256
MAX_BATCH = 1 << 16
LOCAL = 64  # fixed work-group size: PoCL builds a kernel variant per local size, so never let it vary


def _grid(n: int) -> tuple[int]:
    return (-(-max(n, 1) // LOCAL) * LOCAL,)

VIEW_DTYPE = np.dtype([("x0", "<i4"), ("y0", "<i4"), ("tw", "<i4"), ("th", "<i4"), ("W", "<i4"),
                       ("H", "<i4"), ("sx", "<f4"), ("sy", "<f4"), ("parallel", "<i4")])


def default_tile(runtime: object) -> int:
    """Tile edge in pixels: 64 on a CPU device (caches, 2 cores), 128 on a GPU (more pixels in flight)."""
    return 64 if getattr(runtime, "is_cpu", True) else 128


def eye_points(camera: Camera, points: np.ndarray) -> np.ndarray:
    """World points (n, 3) -> eye coordinates float32 (n, 3), bitwise independent of n."""
    right, up, fwd = camera.basis()
    rel = [points[:, k].astype(np.float64) - camera.position[k] for k in range(3)]
    out = np.empty((len(points), 3), np.float32)
    for k, axis in enumerate((right, up, fwd)):
        out[:, k] = (rel[0] * axis[0] + rel[1] * axis[1]) + rel[2] * axis[2]
    return out


def eye_vertices(camera: Camera, points: np.ndarray, scalar: np.ndarray) -> np.ndarray:
    """(n, 4) float32 rows (x_eye, y_eye, z_eye, s)."""
    ev = np.empty((len(points), 4), np.float32)
    ev[:, :3] = eye_points(camera, points)
    ev[:, 3] = scalar
    return ev


def row_min(a: np.ndarray) -> np.ndarray:
    """Minimum of each row of an (m, k) array, column by column (NumPy reduces short rows slowly)."""
    out = a[:, 0].copy()
    for c in range(1, a.shape[1]):
        np.minimum(out, a[:, c], out=out)
    return out


def row_max(a: np.ndarray) -> np.ndarray:
    out = a[:, 0].copy()
    for c in range(1, a.shape[1]):
        np.maximum(out, a[:, c], out=out)
    return out


def sort_rows4(keys: np.ndarray, payload: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Sort each row of (m, 4) ``keys`` ascending (a 5-comparator network, column-wise), permuting
    ``payload`` alike; returns copies."""
    k = [keys[:, c].copy() for c in range(4)]
    p = [payload[:, c].copy() for c in range(4)] if payload is not None else None
    for a, b in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        swap = k[b] < k[a]
        k[a], k[b] = np.where(swap, k[b], k[a]), np.where(swap, k[a], k[b])
        if p is not None:
            p[a], p[b] = np.where(swap, p[b], p[a]), np.where(swap, p[a], p[b])
    return np.stack(k, axis=1), (np.stack(p, axis=1) if p is not None else None)


def pack_cells(eyev: np.ndarray, cells_by_id: np.ndarray) -> np.ndarray:
    """(m, 16) float32 packed cells; ``cells_by_id`` rows sorted by increasing global vertex id."""
    return eyev[cells_by_id].reshape(-1, 16)


def cell_fronts(packed: np.ndarray) -> np.ndarray:
    """Eye depth of every packed cell's front-most vertex (m,) float32."""
    return row_min(packed[:, 2::4])


def vertex_pixels(camera: Camera, eyev: np.ndarray, width: int, height: int) -> tuple[np.ndarray, ...]:
    """Per vertex continuous pixel (x, y) as (x_lo, x_hi, y_lo, y_hi) float32 arrays.

    A vertex at or behind the eye (perspective) gets -inf/+inf, so a cell using
    it covers the whole screen (conservative).
    """
    sx, sy = camera.screen_scale(width, height)
    x, y, z = (eyev[:, k].astype(np.float64) for k in range(3))
    if camera.parallel_projection:
        nx, ny = x / sx, y / sy
        behind = np.zeros(len(z), bool)
    else:
        behind = ~(z > 1e-6)
        with np.errstate(divide="ignore", invalid="ignore"):
            nx, ny = x / (z * sx), y / (z * sy)
    px = ((nx + 1) * 0.5 * width).astype(np.float32)
    py = ((1 - ny) * 0.5 * height).astype(np.float32)
    lo_x, hi_x = np.where(behind, -np.inf, px), np.where(behind, np.inf, px)
    lo_y, hi_y = np.where(behind, -np.inf, py), np.where(behind, np.inf, py)
    return lo_x.astype(np.float32), hi_x.astype(np.float32), lo_y.astype(np.float32), hi_y.astype(np.float32)


def cell_tiles(vpix: tuple[np.ndarray, ...], cells: np.ndarray, tile: int, width: int,
               height: int) -> tuple[np.ndarray, ...]:
    """Inclusive tile ranges (tx0, tx1, ty0, ty1) int32 of each cell's projected bbox (empty: tx0 > tx1)."""
    lo_x, hi_x, lo_y, hi_y = vpix
    ntx, nty = -(-width // tile), -(-height // tile)
    out = []
    for arr, fn, lim in ((lo_x, row_min, width), (hi_x, row_max, width),
                         (lo_y, row_min, height), (hi_y, row_max, height)):
        v = fn(arr[cells]).astype(np.float64)
        # the pixel centres within a pixel of the box (as zs_cover), as a tile number
        v = np.clip(v - 0.5 + (-1.5 if fn is row_min else 1.5), -1, lim)
        out.append(np.floor(v / tile))
    tx0, tx1, ty0, ty1 = out
    empty = (tx1 < 0) | (tx0 > ntx - 1) | (ty1 < 0) | (ty0 > nty - 1)
    tx0, tx1 = np.clip(tx0, 0, ntx - 1).astype(np.int32), np.clip(tx1, 0, ntx - 1).astype(np.int32)
    ty0, ty1 = np.clip(ty0, 0, nty - 1).astype(np.int32), np.clip(ty1, 0, nty - 1).astype(np.int32)
    tx0[empty] = 1
    tx1[empty] = 0
    return tx0, tx1, ty0, ty1


def check_cancel(cancel: object) -> None:
    """Raise :class:`viewer.render.Cancelled` if the ``cancel`` event is set."""
    if cancel is not None and cancel.is_set():
        from viewer.render import Cancelled

        raise Cancelled()


def tiles_of(width: int, height: int, tile: int):
    """Tiles (x0, y0, tw, th) in row-band order."""
    for y0 in range(0, height, tile):
        for x0 in range(0, width, tile):
            yield x0, y0, min(tile, width - x0), min(tile, height - y0)


class TileSweeper:
    """One tile's pending lists and rays on the device; see the module docstring."""

    def __init__(self, runtime: object, camera: Camera, tf: TransferFunction, width: int, height: int,
                 tile: int, memory: int, capacity: int = 64, stats: dict | None = None) -> None:
        import pyopencl as cl

        self.cl, self.rt = cl, runtime
        self.q = runtime.queue
        self.k_int = runtime.kernel("zsweep", "zs_intersect")
        self.k_comp = runtime.kernel("zsweep", "zs_composite")
        self.k_reset = runtime.kernel("zsweep", "zs_reset")
        self.npx_max = tile * tile
        self.memory = int(memory)
        self.capacity = int(capacity)
        sx, sy = camera.screen_scale(width, height)
        self.view = np.zeros((), VIEW_DTYPE)
        self.view["W"], self.view["H"] = width, height
        self.view["sx"], self.view["sy"] = sx, sy
        self.view["parallel"] = int(bool(camera.parallel_projection))
        mf = cl.mem_flags
        table = np.ascontiguousarray(tf.table())
        self.ntf = np.int32(len(table))
        self.tf_buf = cl.Buffer(runtime.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=table)
        self.ray = cl.Buffer(runtime.context, mf.READ_WRITE, 16 * self.npx_max)
        self.count = cl.Buffer(runtime.context, mf.READ_WRITE, 4 * self.npx_max)
        self.saved = cl.Buffer(runtime.context, mf.READ_WRITE, 4 * self.npx_max)
        self.flags = cl.Buffer(runtime.context, mf.READ_WRITE, 16)
        self.seg = self._segments(self.capacity)
        self.cells_buf, self.cells_cap = None, 0
        self.items_buf, self.items_cap = None, 0
        self.flags_host = np.zeros(4, np.int32)
        self.zero2 = np.zeros(4, np.int32)
        self.batch = FIRST_BATCH
        self.stats = stats if stats is not None else {}
        for key in ("batches", "overflow_retries", "capacity_growths", "tiles_early_out"):
            self.stats.setdefault(key, 0)
        self.stats.setdefault("kernel_seconds", 0.0)
        self.done = False

    @property
    def lists_bytes(self) -> int:
        """Device bytes of the pending segment lists now."""
        return self.npx_max * self.capacity * SEGMENT_BYTES

    def _segments(self, capacity: int) -> object:
        need = self.npx_max * capacity * SEGMENT_BYTES
        if need > self.memory:
            raise UgviewError(f"pending segment lists need {need >> 20} MiB for a depth complexity of "
                              f"{capacity} at this tile size, over the memory budget of "
                              f"{self.memory >> 20} MiB; use a smaller --tile or a larger --memory")
        return self.cl.Buffer(self.rt.context, self.cl.mem_flags.READ_WRITE, need)

    # ------------------------------------------------------------------ tile
    def begin(self, x0: int, y0: int, tw: int, th: int) -> None:
        """Start a tile: transparent rays, empty lists."""
        self.view["x0"], self.view["y0"], self.view["tw"], self.view["th"] = x0, y0, tw, th
        self.npx = tw * th
        self.k_reset(self.q, _grid(self.npx), (LOCAL,), self.ray, self.count, np.int32(self.npx))
        self.done = False

    def finish(self) -> np.ndarray:
        """Composite what is left and return the tile (th, tw, 4) float32 premultiplied RGBA."""
        if not self.done:
            self._composite(math.inf)
        out = np.empty((self.npx, 4), np.float32)
        self.cl.enqueue_copy(self.q, out, self.ray, is_blocking=True)
        out[:, 3] = 1.0 - out[:, 3]
        return out.reshape(int(self.view["th"]), int(self.view["tw"]), 4)

    # ----------------------------------------------------------------- sweep
    def _rows(self, packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each cell's conservative pixel rows inside the tile (j0 > j1: none), as zs_cover."""
        y, z = packed[:, 1::4].astype(np.float64), packed[:, 2::4].astype(np.float64)
        sy, h = float(self.view["sy"]), int(self.view["H"])
        y0, th = int(self.view["y0"]), int(self.view["th"])
        if self.view["parallel"]:
            ny = y / sy
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                ny = np.where(z > 1e-6, y / (z * sy), np.nan)
        py = (1 - ny) * 0.5 * h
        behind = np.isnan(py).any(axis=1)
        lo = np.where(behind, y0, np.floor(np.nan_to_num(row_min(py), nan=0) - 1.5))
        hi = np.where(behind, y0 + th - 1, np.ceil(np.nan_to_num(row_max(py), nan=0) + 0.5))
        return np.clip(lo, y0, y0 + th).astype(np.int32), np.clip(hi, y0 - 1, y0 + th - 1).astype(np.int32)

    def upload(self, packed: np.ndarray) -> np.ndarray:
        """Put packed cells and their work items on the device; returns each cell's first item (m + 1)."""
        packed = np.ascontiguousarray(packed, np.float32)
        j0, j1 = self._rows(packed)
        n_items = np.maximum(0, (j1 - j0 + ROWS_PER_ITEM) // ROWS_PER_ITEM)
        start = np.zeros(len(packed) + 1, np.int64)
        np.cumsum(n_items, out=start[1:])
        cell = np.repeat(np.arange(len(packed), dtype=np.int32), n_items)
        rank = np.arange(len(cell), dtype=np.int32) - start[:-1][cell].astype(np.int32)
        items = np.zeros((len(cell), 4), np.int32)
        items[:, 0] = cell
        items[:, 1] = j0[cell] + rank * ROWS_PER_ITEM
        items[:, 2] = np.minimum(items[:, 1] + ROWS_PER_ITEM - 1, j1[cell])
        self.cells_buf, self.cells_cap = self._fit(self.cells_buf, self.cells_cap, packed)
        self.items_buf, self.items_cap = self._fit(self.items_buf, self.items_cap, items)
        self._pinned = (packed, items)  # keep the host arrays alive for the non-blocking copies
        return start

    def _fit(self, buf: object, cap: int, host: np.ndarray) -> tuple[object, int]:
        if host.nbytes > cap:
            cap = max(host.nbytes, 2 * cap, 1 << 16)
            buf = self.cl.Buffer(self.rt.context, self.cl.mem_flags.READ_ONLY, cap)
        if host.nbytes:
            self.cl.enqueue_copy(self.q, buf, host, is_blocking=False)
        return buf, cap

    def sweep(self, packed: np.ndarray, front: np.ndarray, limit: float, cancel: object = None) -> None:
        """Intersect and composite ``packed`` cells (sorted by ``front``); no later cell starts before ``limit``."""
        if self.done or len(packed) == 0:
            return
        start = self.upload(packed)
        pos, n = 0, len(packed)
        while pos < n and not self.done:
            check_cancel(cancel)
            b = min(self.batch, n - pos)
            z = float(front[pos + b]) if pos + b < n else limit
            if self._batch(int(start[pos]), int(start[pos + b] - start[pos]), z):
                pos += b
                self.batch = self._next_batch(b)
            elif b > 1:
                self.batch = max(1, b // 2)
            else:
                self._grow()

    def _next_batch(self, b: int) -> int:
        """Size the next batch so that its fullest pixel still fits: the last batch of ``b`` cells
        gave a pixel at most ``flags[2]`` segments and left at most ``flags[3]`` pending."""
        added, kept = int(self.flags_host[2]), int(self.flags_host[3])
        if added == 0:
            return min(4 * b, MAX_BATCH)
        room = max(self.capacity - kept, 1)
        return int(np.clip(0.75 * room * b / added, 1, min(4 * b, MAX_BATCH)))

    def _batch(self, first: int, n: int, z: float) -> bool:
        """One batch of ``n`` work items from ``first``; False (rolled back) on overflow."""
        cl, q = self.cl, self.q
        t0 = time.perf_counter()
        cl.enqueue_copy(q, self.flags, self.zero2, is_blocking=False)
        cl.enqueue_copy(q, self.saved, self.count, byte_count=4 * self.npx)
        if n:
            self.k_int(q, _grid(n), (LOCAL,), self.cells_buf, self.items_buf, np.int32(first), np.int32(n),
                       self.view, self.ray, self.count, self.seg, np.int32(self.capacity), self.flags)
        self._launch_composite(z)
        cl.enqueue_copy(q, self.flags_host, self.flags, is_blocking=True)
        self.stats["batches"] += 1
        self.stats["kernel_seconds"] += time.perf_counter() - t0
        if self.flags_host[0]:
            cl.enqueue_copy(q, self.count, self.saved, byte_count=4 * self.npx)
            self.stats["overflow_retries"] += 1
            return False
        if self.flags_host[1] == 0:
            self.done = True
            self.stats["tiles_early_out"] += 1
        return True

    def _launch_composite(self, z: float) -> None:
        zf = np.float32(min(z, 3.0e38))
        self.k_comp(self.q, _grid(self.npx), (LOCAL,), self.view, zf, self.ray, self.count, self.saved,
                    self.seg, np.int32(self.capacity), self.tf_buf, self.ntf, self.flags)

    def _composite(self, z: float) -> None:
        self.cl.enqueue_copy(self.q, self.flags, self.zero2, is_blocking=False)
        # every list is sorted now (kernel 2 ran after the last batch): all of it counts as kept
        self.cl.enqueue_copy(self.q, self.saved, self.count, byte_count=4 * self.npx)
        self._launch_composite(z)

    def _grow(self) -> None:
        """A single cell overflowed: double every pixel's capacity, keeping the pending segments.

        The lists are re-laid on the device (a rectangular buffer copy), so no
        host copy of them is ever made.
        """
        old_k, new_k = self.capacity, 2 * self.capacity
        new = self._segments(new_k)
        row_old, row_new = old_k * SEGMENT_BYTES, new_k * SEGMENT_BYTES
        self.cl.enqueue_copy(self.q, new, self.seg, src_origin=(0, 0), dst_origin=(0, 0),
                             region=(row_old, self.npx_max), src_pitches=(row_old,), dst_pitches=(row_new,))
        self.q.finish()
        self.seg, self.capacity = new, new_k
        self.stats["capacity_growths"] += 1
