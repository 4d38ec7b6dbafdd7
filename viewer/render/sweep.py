"""The tile sweep shared by in-core and out-of-core ZSweep (docs/design.md section 4).

The sweep itself runs on the device: ``zs_sweep`` of ``kernels/zsweep.cl``
takes *jobs* (a pixel rectangle and a range of packed cells sorted by the
depth of their front-most vertex) and sweeps each job with one work-group,
batch after batch, without the host: kernel phase 1 rasterizes the batch's
cells into per-pixel pending lists of at most ``capacity`` segments, phase 2
sorts each pixel's list and composites the segments that start before the
batch's sweep depth ``Z`` (the front of the next cell, or the job's ``limit``
after its last one, so every segment starting before ``Z`` is final). Batch
sizes adapt on the device from what the fullest pixel got and keeps; an
overflowing batch is rolled back and retried at half the size, and a single
cell that overflows stops the job with a status asking the host to double the
capacity (the lists are re-laid on the device, nothing is dropped). A job
whose pixels are all opaque (T < 1 - UG_OPAQUE) stops early. Work-groups take
jobs from a counter, so each core owns whole tiles: no two cores write the
same pixel and the host waits once per launch, not once per batch.

* :class:`SweepState`: the device state of ``slots`` pixel rectangles (rays,
  counts, pending lists) and the launch of jobs on it.
* :class:`TileSweeper`: one tile at a time, fed cells in sweep order in steps
  (out-of-core ZSweep); the tile is cut into row strips, one per compute unit,
  so every core works on it (on CPU drivers interleaved every :data:`GROUP` rows).
* :func:`sweep_tiles`: whole tiles, each from reset to its final image
  (in-core ZSweep).

Out of core, packed cells are float32 ``(m, 16)``: 4 vertices x (x, y, z, s) in eye
space, ordered by increasing *global* vertex id; in core the kernel reads cells by index
and orders their vertex ids itself. Either way the kernel's canonical face order is the
same in every cell sharing a face.
Eye coordinates come from :func:`eye_points`, an element-wise float64
transform (no BLAS, whose rounding may depend on the array's length): a
vertex gets bitwise the same eye coordinates whichever array it is in.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from viewer.errors import UgviewError
from viewer.model import Camera, TransferFunction
from viewer.render import check_cancel
from viewer.render.stats import RenderStats

if TYPE_CHECKING:
    from threading import Event

    import pyopencl as cl_t

    from viewer.render.cl import Runtime

SEGMENT_BYTES = 16
FIRST_BATCH = 256
LOCAL = 64  # work-group size on GPUs (fixed: drivers build a kernel variant per local size); 1 on CPUs
RESET, FINAL, UNPARK = 1, 2, 4  # job flags (kernels/zsweep.cl)
GROW, PARKED = 1, 2  # job status: one cell overflows the pending lists; the slot is parked (nothing done)
DEPTH = 2  # TileSweeper: launches in flight (the host prepares a step while two are queued)
QUEUED_MAX = 8  # TileSweeper: finished tiles held behind a launch in flight, at most (then it is waited for)
GROUP = 16  # TileSweeper on CPU drivers: its strips take turns every GROUP rows of the tile, so an edge
#            tile's few covered rows go to both cores (contiguous halves: one often had almost nothing).
#            Blunt Fin out of core, x1 at 512 / x8 at 1024, per launch the larger of the two PoCL threads'
#            CPU, summed (the launches' critical path, one launch in flight; shared machine, load 7-9):
#            contiguous 0.29-0.31 / 1.88-2.11 s, 16 rows 0.27-0.28 / 1.70-2.01 s, the kernel's CPU the
#            same; 8 rows balanced better but set up more cells twice (a cell meeting both strips'
#            rows): x1 kernel CPU +5-30 %

VIEW_DTYPE = np.dtype([("x0", "<i4"), ("y0", "<i4"), ("tw", "<i4"), ("th", "<i4"), ("W", "<i4"),
                       ("H", "<i4"), ("sx", "<f4"), ("sy", "<f4"), ("parallel", "<i4"), ("group", "<i4"),
                       ("gstride", "<i4")])
JOB_DTYPE = np.dtype([("x0", "<i4"), ("y0", "<i4"), ("tw", "<i4"), ("th", "<i4"), ("start", "<i4"),
                      ("end", "<i4"), ("slot", "<i4"), ("flags", "<i4"), ("limit", "<f4"), ("out", "<i4"),
                      ("group", "<i4"), ("gstride", "<i4")])


def default_tile(runtime: Runtime, in_core: bool = False) -> int:
    """Tile edge in pixels: on a CPU device 32 in core (a core's pending lists stay in its L2 cache,
    and more tiles balance the cores; 5-10 % faster than 64 on Blunt Fin up to 1024 x 1024) and 64
    out of core (per tile the host gathers the cells of every metacell it meets); 128 on a GPU
    (more pixels in flight)."""
    if not _serial(runtime):
        return 128
    return 32 if in_core else 64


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


def argsort_stable(a: np.ndarray) -> np.ndarray:
    """``np.argsort(a, kind="stable")`` of float32 depths (no NaN), 4x faster: the float bits made
    order-preserving unsigned keys, then two stable passes on their 16-bit halves, which NumPy
    sorts by radix (a 32-bit key goes to timsort). -0.0 counts as +0.0, as the comparison has it."""
    a = np.asarray(a, np.float32)
    if len(a) < 1024:
        return np.argsort(a, kind="stable")
    bits = (a + np.float32(0.0)).view(np.uint32)
    key = bits ^ np.where(bits >> 31, np.uint32(0xFFFFFFFF), np.uint32(0x80000000))
    low = np.argsort((key & 0xFFFF).astype(np.uint16), kind="stable")
    return low[np.argsort((key >> 16).astype(np.uint16)[low], kind="stable")]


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


def tile_lists(ranges: tuple[np.ndarray, ...], order: np.ndarray, ntx: int, nty: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Every tile's cells in sweep order, concatenated tile after tile (row-band order), and the
    offsets (ntx * nty + 1) of each tile's run: the (cell, tile) pairs from one expansion of each
    cell over the w = wx * wy tiles of its range (int32 throughout, gathers by ``np.take``) and one
    stable sort by tile, no loop over tiles."""
    tx0, tx1, ty0, ty1 = (np.take(r, order).astype(np.int32, copy=False) for r in ranges)
    wx = tx1 - tx0 + 1
    np.maximum(wx, 0, out=wx)
    wy = ty1 - ty0 + 1
    np.maximum(wy, 0, out=wy)
    w = wx * wy
    starts = np.cumsum(w, dtype=np.int32) - w
    pos = np.repeat(np.arange(len(w), dtype=np.int32), w)  # index into `order` of every pair, ascending
    rank = np.arange(len(pos), dtype=np.int32)  # the pair's rank in its cell's range, row by row
    rank -= np.take(starts, pos)
    wxp = np.take(wx, pos)
    dy = rank // wxp
    # tile (ty0 + dy) ntx + tx0 + dx with dx = rank - dy wx
    tid = np.take(ty0 * ntx + tx0, pos)
    tid += dy * (ntx - wxp) + rank
    by_tile = np.argsort(tid.astype(np.int16) if ntx * nty < 2**15 else tid, kind="stable")
    offsets = np.zeros(ntx * nty + 1, np.int64)
    np.cumsum(np.bincount(tid, minlength=ntx * nty), out=offsets[1:])
    return np.take(order, np.take(pos, by_tile)), offsets


def strip_rows(th: int, strips: int, group: int) -> list[int]:
    """Rows of each of ``strips`` strips of a tile ``th`` rows high: contiguous (``group`` 0: the
    first strips ``ceil(th / strips)`` rows each), or interleaved in groups of ``group`` rows, strip
    k's groups starting at rows k group + m strips group.

    >>> strip_rows(64, 2, 0), strip_rows(64, 2, 8), strip_rows(50, 2, 8), strip_rows(5, 2, 0)
    ([32, 32], [32, 32], [26, 24], [3, 2])
    """
    if not group:
        per = -(-th // strips)
        return [max(0, min(per, th - k * per)) for k in range(strips)]
    stride = group * strips
    full, rest = divmod(th, stride)
    return [full * group + max(0, min(group, rest - k * group)) for k in range(strips)]


def tiles_of(width: int, height: int, tile: int):
    """Tiles (x0, y0, tw, th) in row-band order."""
    for y0 in range(0, height, tile):
        for x0 in range(0, width, tile):
            yield x0, y0, min(tile, width - x0), min(tile, height - y0)


def pooled_lists(runtime: Runtime, indexed: bool) -> bool:
    """Whether the sweep kernel keeps a slot's pending lists as one pool, re-laid in place when a
    pixel's region runs short (ZS_POOLED), instead of ``capacity`` segments for every pixel: out of core on CPU drivers, where
    device buffers are process memory and the budget counts them. The pool follows the mean depth
    of the pending lists, not the deepest pixel's (4x less on Blunt Fin x64)."""
    return _serial(runtime) and not indexed


def _serial(runtime: Runtime) -> bool:
    """The cpu kernel variant (``UGVIEW_CL_VARIANT``, else from the device): work-groups of one item."""
    return getattr(runtime, "variant", "cpu") == "cpu"


def _pocl(runtime: Runtime) -> bool:
    """The device is PoCL's (its CPU driver compiles ``__builtin_prefetch``; Oclgrind cannot)."""
    try:
        return "portable computing language" in str(runtime.device.platform.name).lower()
    except AttributeError:  # a stand-in runtime (tests)
        return False


def sweep_kernel(runtime: Runtime, indexed: bool) -> tuple[str, str, dict | None]:
    """``(program, kernel, defines)`` of the sweep kernel on this runtime. CPU drivers get
    ZS_SERIAL: a work-group is one work item sweeping its tile sequentially (no atomics);
    ZS_POOLED: see :func:`pooled_lists`; ZS_PREFETCH (in core, serial, on PoCL): software prefetch
    of the next cells' vertices."""
    defines = {"ZS_SERIAL": 1} if _serial(runtime) else {}
    if indexed:
        defines["ZS_INDEXED"] = 1
        if _serial(runtime) and _pocl(runtime):
            defines["ZS_PREFETCH"] = 1
    if pooled_lists(runtime, indexed):
        defines["ZS_POOLED"] = 1
    return "zsweep", "zs_sweep", defines or None


def compute_units(runtime: Runtime) -> int:
    return max(1, int(getattr(runtime.device, "max_compute_units", 1) or 1))


class SweepState:
    """Device state for ``slots`` pixel rectangles of at most ``npx`` pixels, and job launches on it.

    Per slot: the accumulated rays, the pending-list counts (and their copy
    from before the current batch), and ``npx x capacity`` pending segments.
    ``memory`` bounds the pending lists of all slots together: a growth past
    it is a :class:`~viewer.errors.UgviewError` asking for a smaller ``--tile``.
    """

    def __init__(self, runtime: Runtime, camera: Camera, tf: TransferFunction, width: int, height: int,
                 npx: int, slots: int, memory: int, capacity: int, stats: RenderStats | dict,
                 indexed: bool = False) -> None:
        import pyopencl as cl

        self.cl, self.rt, self.q = cl, runtime, runtime.queue
        self.serial = _serial(runtime)
        self.local = 1 if self.serial else LOCAL
        program, name, defines = sweep_kernel(runtime, indexed)
        # a kernel object of its own (the program is built once per process): its arguments stay as
        # this state set them, so a launch sets only those that changed (a pyopencl call sets all 20,
        # ~0.1 ms of a 0.15 ms enqueue on PoCL)
        self.kernel = cl.Kernel(runtime.program(program, defines), name)
        self._args: list = [None] * cast(int, self.kernel.get_info(cl.kernel_info.NUM_ARGS))
        self.pooled = pooled_lists(runtime, indexed)
        self.npx, self.slots, self.memory = int(npx), int(slots), int(memory)
        self.capacity = int(capacity)
        sx, sy = camera.screen_scale(width, height)
        self.view = np.zeros((), VIEW_DTYPE)
        self.view["W"], self.view["H"] = width, height
        self.view["sx"], self.view["sy"] = sx, sy
        self.view["parallel"] = int(bool(camera.parallel_projection))
        table = np.ascontiguousarray(tf.table())
        self.ntf = np.int32(len(table))
        self.tf_buf = runtime.resident("tf", table)
        n = self.npx * self.slots
        self.ray = runtime.buffer(16 * n)
        self.count = runtime.buffer(4 * n)
        self.saved = runtime.buffer(4 * n)
        self.slot_buf = runtime.buffer(8 * self.slots)
        self.base = runtime.buffer(4 * (self.npx + 1) * self.slots)  # ZS_POOLED regions
        self.seg = self._segments(self.capacity)
        init = np.zeros((self.slots, 2), np.int32)
        init[:, 0] = FIRST_BATCH
        runtime.write(self.slot_buf, init, is_blocking=True)
        self.first_batch = FIRST_BATCH  # a reset job starts from it; 0: from the slot's last batch size
        self._bufs: dict[str, tuple[cl_t.Buffer, int]] = {}
        # gpu variant: uploads from pinned staging on the copy queue (events the next launch waits for)
        self.overlap = not self.serial
        # out of core on PoCL's CPU driver: a launch's inputs live in host arrays the buffers use
        # (CL_MEM_USE_HOST_PTR, zero copy), filled by the host directly: a buffer write queued behind a
        # running kernel blocks there (GIL held) until the kernel ends, which ruled out queueing a
        # step while the last one runs
        self._hbufs: dict[str, tuple[cl_t.Buffer, int, np.ndarray]] = {}
        self.hostptr = self.serial and not indexed and _pocl(runtime) and self._zero_copy()
        self._staging: dict[str, tuple[np.ndarray, cl_t.Event | None]] = {}
        self._copies: list = []
        self._inputs: dict[int, tuple] = {}
        self.stats = st = RenderStats.of(stats)
        for key in ("batches", "overflow_retries", "capacity_growths", "tiles_early_out", "kernel_seconds"):
            st.setdefault(key, getattr(st, key))  # reported (in --stats) even when they stay 0

    @property
    def lists_bytes(self) -> int:
        """Device bytes of the pending segment lists now."""
        return self.npx * self.slots * self.capacity * SEGMENT_BYTES

    def _segments(self, capacity: int) -> cl_t.Buffer:
        need = self.npx * self.slots * capacity * SEGMENT_BYTES
        if need > self.memory:
            raise UgviewError(f"pending segment lists need {need >> 20} MiB for a depth complexity of "
                              f"{capacity} at this tile size, over the memory budget of "
                              f"{self.memory >> 20} MiB; use a smaller --tile or a larger --memory")
        return self.rt.buffer(need)

    def grow(self) -> None:
        """One cell overflowed: double every pixel's capacity, keeping the pending segments.

        The lists are re-laid on the device (a rectangular buffer copy), so no
        host copy of them is ever made. Pooled, each slot's pool is copied to the
        start of its doubled one (the regions stay valid; the next launch re-lays them).
        """
        old_k, new_k = self.capacity, 2 * self.capacity
        new = self._segments(new_k)
        row_old, row_new = old_k * SEGMENT_BYTES, new_k * SEGMENT_BYTES
        rows = self.npx * self.slots
        if self.pooled:
            row_old, row_new, rows = row_old * self.npx, row_new * self.npx, self.slots
        self.cl.enqueue_copy(self.q, new, self.seg, src_origin=(0, 0), dst_origin=(0, 0),
                             region=(row_old, rows), src_pitches=(row_old,), dst_pitches=(row_new,))
        self.q.finish()
        self.seg, self.capacity = new, new_k
        self.stats.capacity_growths += 1

    def _host_array(self, nbytes: int) -> np.ndarray:
        import mmap

        return np.frombuffer(mmap.mmap(-1, nbytes), np.uint8)  # page-aligned, its own pages

    def _zero_copy(self) -> bool:
        """Whether a CL_MEM_USE_HOST_PTR buffer is its host array (a host write without an enqueued
        copy is what the device reads): probed with a buffer-to-buffer copy."""
        cl, mf = self.cl, self.cl.mem_flags
        try:
            arr = self._host_array(4096)
            src = cl.Buffer(self.rt.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=arr)
            dst = cl.Buffer(self.rt.context, mf.READ_WRITE, 4096)
            arr[:] = 0x5A
            got = np.zeros(4096, np.uint8)
            cl.enqueue_copy(self.q, dst, src)
            cl.enqueue_copy(self.q, got, dst, is_blocking=True)
            return bool((got == 0x5A).all())
        except cl.Error:
            return False

    def _host_buffer(self, name: str, host: np.ndarray, flags: Any) -> cl_t.Buffer:
        """:meth:`buffer` on the zero-copy path: ``host`` copied into the buffer's own host array.
        Only for buffers no queued launch reads any more (the tags alternate, see TileSweeper)."""
        arr = self._host_view(name, host.nbytes, flags)
        buf = self._hbufs[name][0]
        if host.nbytes:
            if not (host.ctypes.data == arr.ctypes.data and host.flags.c_contiguous):  # (staged in place)
                arr[:host.nbytes] = np.ascontiguousarray(host).reshape(-1).view(np.uint8)
            self.rt.counters.bytes_to_device += int(host.nbytes)
        return buf

    def _host_view(self, name: str, nbytes: int, flags: Any) -> np.ndarray:
        """The host array of zero-copy buffer ``name``, at least ``nbytes`` (grown, not kept)."""
        buf, cap, arr = self._hbufs.get(name, (None, 0, None))
        if buf is None or arr is None or nbytes > cap:
            cap = max(nbytes, 2 * cap, 1 << 12)
            arr = self._host_array(cap)
            mf = self.cl.mem_flags
            buf = self.cl.Buffer(self.rt.context, (flags or mf.READ_WRITE) | mf.USE_HOST_PTR, hostbuf=arr)
            self.rt.counters.device_bytes_allocated += cap
            self._hbufs[name] = (buf, cap, arr)
        return arr

    def host_inputs(self, n: int, tag: int) -> tuple[np.ndarray, np.ndarray]:
        """(zero-copy path) Views of tag ``tag``'s upload arrays for ``n`` packed cells (n, 16) and
        fronts (n,): :meth:`upload` of these views copies nothing. Only for a tag no launch in
        flight uses."""
        ro = self.cl.mem_flags.READ_ONLY
        verts = self._host_view(f"verts{tag}", 64 * n, ro)[:64 * n].view(np.float32).reshape(n, 16)
        front = self._host_view(f"front{tag}", 4 * n, ro)[:4 * n].view(np.float32)
        return verts, front

    def buffer(self, name: str, host: np.ndarray, flags: Any = None) -> cl_t.Buffer:
        """A device buffer ``name`` holding ``host`` (reused while big enough). The copy is queued
        without waiting, but PoCL holds it (and the calling thread, GIL included) behind a running
        kernel, so callers upload while the queue is idle (or the state has :attr:`hostptr`)."""
        if self.hostptr:
            return self._host_buffer(name, host, flags)
        buf, cap = self._bufs.get(name, (None, 0))
        if host.nbytes > cap or buf is None:
            cap = max(host.nbytes, 2 * cap, 1 << 12)
            buf = self.rt.buffer(cap, flags or self.cl.mem_flags.READ_WRITE)
            self._bufs[name] = (buf, cap)
        if host.nbytes and self.overlap:
            self._copies.append(self._stage(name, host, buf))
        elif host.nbytes:
            self.rt.write(buf, host, is_blocking=False)
        return buf

    def _stage(self, name: str, host: np.ndarray, buf: cl_t.Buffer) -> cl_t.Event:
        """The gpu variant's upload: ``host`` copied into a pinned staging array of this name
        (:meth:`Runtime.pinned`; reused once its last copy has run) and from there to ``buf`` on
        the copy queue, so the transfer is a DMA that runs beside the host's work; the next launch
        waits for its event."""
        arr, ev = self._staging.get(name, (None, None))
        if arr is None or arr.nbytes < host.nbytes:
            arr, ev = self.rt.pinned(max(host.nbytes, 2 * (arr.nbytes if arr is not None else 0)), np.uint8), None
        if ev is not None:
            ev.wait()
        view = arr[:host.nbytes]
        view[...] = np.ascontiguousarray(host).reshape(-1).view(np.uint8)
        ev = self.rt.write(buf, view, is_blocking=False, queue=self.rt.copy_queue)
        self._staging[name] = (arr, ev)
        return ev

    def upload(self, packed: np.ndarray, front: np.ndarray, tag: int = 0) -> None:
        """Packed cells (m, 16) and their fronts (m,) for launches with this ``tag`` (not indexed).

        Two tags alternate, so a launch's cells stay on the device until the next step is uploaded
        (a strip that overflows re-runs the rest of its launch from them)."""
        host = (np.ascontiguousarray(packed, np.float32), np.ascontiguousarray(front, np.float32))
        ro = self.cl.mem_flags.READ_ONLY
        dummy = self.buffer("dummy", np.zeros(4, np.int32), ro)
        self._inputs[tag] = (self.buffer(f"verts{tag}", host[0], ro), dummy, dummy,
                             self.buffer(f"front{tag}", host[1], ro), None if self.hostptr else host)

    def upload_mesh(self, verts: np.ndarray, cellv: np.ndarray, front: np.ndarray,
                    source: np.ndarray | None = None) -> None:
        """Indexed: eye vertices (n, 4), cells' vertex ids (m, 4) int32, fronts (m,). The cells stay
        resident on the device across renders (:meth:`Runtime.resident`, keyed by ``source``, the
        mesh's own cell array that ``cellv`` was converted from)."""
        host = (np.ascontiguousarray(verts, np.float32), np.ascontiguousarray(cellv, np.int32),
                np.ascontiguousarray(front, np.float32))
        ro = self.cl.mem_flags.READ_ONLY
        cellv_buf = self.rt.resident("cellv", cellv if source is None else source, lambda: host[1])
        self._mesh = (self.buffer("verts", host[0], ro), cellv_buf, self.buffer("front", host[2], ro), host)

    def upload_list(self, cells: np.ndarray, tag: int = 0) -> None:
        """Indexed: the cells of the next launches' jobs (job ranges index this list)."""
        cells = np.ascontiguousarray(cells, np.int32)
        verts, cellv, front, _ = self._mesh
        self._inputs[tag] = (verts, cellv, self.buffer(f"list{tag}", cells, self.cl.mem_flags.READ_ONLY),
                             front, cells)

    def run(self, jobs: np.ndarray, groups: int, out: np.ndarray | None = None, tag: int = 0) -> np.ndarray:
        """Sweep ``jobs`` (JOB_DTYPE) with ``groups`` work-groups and wait; see :meth:`launch`."""
        return self.wait(self.launch(jobs, groups, out, tag))

    def launch(self, jobs: np.ndarray, groups: int, out: np.ndarray | None = None, tag: int = 0) -> tuple:
        """Start sweeping ``jobs`` (JOB_DTYPE) over the cells uploaded with ``tag``, with ``groups``
        work-groups; :meth:`wait` returns their status (n, 5): (code, first cell not swept, done,
        batches, overflow retries). ``out`` (n_out, npx, 4) receives the final tiles."""
        cl, q = self.cl, self.q
        t0 = time.perf_counter()
        n = len(jobs)
        jobs = np.ascontiguousarray(jobs)
        jobs_buf = self.buffer(f"jobs{tag}", jobs, cl.mem_flags.READ_ONLY)
        ctrl = np.zeros(4 + 5 * n, np.int32)  # job counter, then per job (code, pos, done, batches, retries)
        ctrl_buf = self.buffer(f"ctrl{tag}", ctrl)
        nout = 1 if out is None else len(out)
        out_buf, cap = self._bufs.get("out", (None, 0))
        if out_buf is None or cap < nout * self.npx * 16:
            out_buf = self.rt.buffer(nout * self.npx * 16, cl.mem_flags.WRITE_ONLY)
            self._bufs["out"] = (out_buf, nout * self.npx * 16)
        verts, cellv, cells, front, _ = self._inputs[tag]
        groups = max(1, min(int(groups), self.slots, n))
        args = (verts, cellv, cells, front, jobs_buf, np.int32(n), ctrl_buf, self.view, np.int32(self.npx),
                self.ray, self.count, self.saved, self.seg, np.int32(self.capacity), self.base, self.slot_buf,
                out_buf, self.tf_buf, self.ntf, np.int32(self.first_batch))
        for i, a in enumerate(args):
            old = self._args[i]
            if old is not a and not (isinstance(a, np.integer) and isinstance(old, np.integer) and a == old):
                self.kernel.set_arg(i, a)
                self._args[i] = a
        copies, self._copies = self._copies, []
        if copies:
            self.rt.copy_queue.flush()
        self.rt.launch(self.kernel, (groups * self.local,), (self.local,), wait_for=copies or None)
        done = [self.rt.read(ctrl, ctrl_buf, is_blocking=False)]
        if out is not None:
            done.append(self.rt.read(out, out_buf, is_blocking=False))
        q.flush()  # start it now: queued commands may wait for a flush, and the host goes on meanwhile
        self.stats.kernel_seconds += time.perf_counter() - t0
        return done, ctrl, jobs  # the host arrays stay alive until the copies ran

    def wait(self, handle: tuple) -> np.ndarray:
        t0 = time.perf_counter()
        events, ctrl, _ = handle
        self.cl.wait_for_events(events)
        status = ctrl[4:].reshape(-1, 5)
        self.stats.batches += int(status[:, 3].sum())
        self.stats.overflow_retries += int(status[:, 4].sum())
        self.stats.kernel_seconds += time.perf_counter() - t0  # the host waiting on the device
        return status


class _Tile:
    """One tile's host-side state in a :class:`TileSweeper`."""

    def __init__(self, rect: tuple[int, int, int, int], jobs: np.ndarray, strips: int) -> None:
        self.rect, self.jobs = rect, jobs
        self.strip_done = np.zeros(strips, bool)
        self.fresh = True   # no launch has reset its strips yet
        self.done = False   # every strip opaque
        self.final_out: np.ndarray | None = None  # its final image, once a final launch is queued


class TileSweeper:
    """One tile at a time on the device, fed cells in sweep order (out-of-core ZSweep).

    :meth:`begin` starts a tile, :meth:`sweep` hands it the next cells (sorted by
    front, with the depth before which no later cell starts) and :meth:`finish`
    queues what is left; :meth:`completed` returns the tiles whose last launch has
    finished and :meth:`flush` waits for the rest, in tile order. Up to :data:`DEPTH`
    launches are in flight (each with its own tag of input buffers): a step is queued
    before the previous one's status is back, so the device has the next step while the
    host prepares the one after. A strip whose single cell overflowed its lists parks its
    slot on the device; the jobs of that slot queued behind it do nothing (status PARKED)
    and are run again, in order, once the lists have grown. The tile is cut into one
    row strip per compute unit, each a job with its own state slot, so every core
    sweeps its strip of the same cells; on CPU drivers (a few strips) the strips take
    turns every :data:`GROUP` rows (the job's ``group`` and ``gstride``: the kernel maps
    the job's rows to the image's), so a tile whose cells cover only some rows still
    keeps both cores busy.
    """

    def __init__(self, runtime: Runtime, camera: Camera, tf: TransferFunction, width: int, height: int,
                 tile: int, memory: int, capacity: int = 64, stats: RenderStats | dict | None = None) -> None:
        self.tile = int(tile)
        self.strips = max(1, min(compute_units(runtime), self.tile))
        # on CPU drivers the strips interleave in groups of GROUP rows (a few strips, see GROUP); a
        # GPU's many strips (one per compute unit) stay contiguous
        self.group = GROUP if _serial(runtime) and self.strips > 1 and GROUP * self.strips < self.tile else 0
        self.strip_rows = max(strip_rows(self.tile, self.strips, self.group))
        self.stats = RenderStats.of(stats)
        self.state = SweepState(runtime, camera, tf, width, height, self.tile * self.strip_rows, self.strips,
                                memory, capacity, self.stats)
        # launches in flight, oldest first: (handle, jobs, tag, tile); the tags alternate. Where an
        # upload would block behind a running kernel (not the zero-copy path), one at a time
        self.depth = DEPTH if (self.state.hostptr or self.state.overlap) else 1
        self.pending: list[tuple] = []
        self.cur: _Tile | None = None
        self._staged: int | None = None  # the tag :meth:`staging` freed for the next launch
        self.queue: list[_Tile] = []       # finished tiles whose final launch may still run
        self.ready: list[tuple[int, int, np.ndarray]] = []
        self.tag = 0

    @property
    def done(self) -> bool:
        """The current tile is opaque everywhere (as far as the steps finished so far tell)."""
        return self.cur is not None and self.cur.done

    @property
    def lists_bytes(self) -> int:
        return self.state.lists_bytes

    @property
    def capacity(self) -> int:
        return self.state.capacity

    def begin(self, x0: int, y0: int, tw: int, th: int) -> None:
        """Start a tile: transparent rays, empty lists (the device resets them with its first launch)."""
        jobs = []
        g = self.group
        for k, rows in enumerate(strip_rows(th, self.strips, g)):
            if rows:
                r0 = k * g if g else k * -(-th // self.strips)
                jobs.append((x0, y0 + r0, tw, rows, 0, 0, k, RESET, 0.0, -1, g, g * self.strips))
        self.cur = _Tile((x0, y0, tw, th), np.array(jobs, JOB_DTYPE), self.strips)

    def staging(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Where the next :meth:`sweep`'s ``n`` packed cells (n, 16) and fronts (n,) may be written:
        the zero-copy upload arrays of the tag it will use (freed first), so they are not copied
        again; None where uploads are copies."""
        if not self.state.hostptr or self.cur is None or self.cur.done:
            return None
        if self._staged is None:
            self._staged = self._free_tag()
        return self.state.host_inputs(n, self._staged)

    def _free_tag(self) -> int:
        """A tag no launch in flight uses (waiting for the oldest ones as needed), and at most
        ``depth - 1`` launches left in flight. Waiting first also matters where the upload is a
        queued write: on PoCL one behind a running kernel blocks inside the driver call, with the
        GIL held, until the kernel ends (the wait releases the GIL)."""
        tag, self.tag = self.tag, 1 - self.tag
        while self.pending and (len(self.pending) >= self.depth or any(p[2] == tag for p in self.pending)):
            self._settle_one()
        return tag

    def sweep(self, packed: np.ndarray, front: np.ndarray, limit: float, cancel: Event | None = None,
              final: bool = False) -> None:
        """Intersect and composite ``packed`` cells (sorted by ``front``); no later cell starts before ``limit``.

        Returns once this step is queued (and launches beyond :data:`DEPTH` - 1 have finished):
        the caller prepares the next step while this one runs. :attr:`done` reflects
        the steps finished so far. ``final``: these are the tile's last cells; the same launch
        composites what is left."""
        t = self.cur
        if t is None or t.done or len(packed) == 0:
            return
        check_cancel(cancel)
        tag = self._free_tag() if self._staged is None else self._staged
        self._staged = None
        if t.done:
            return
        self.state.upload(packed, front, tag)
        jobs = t.jobs.copy()
        jobs["start"], jobs["end"] = 0, len(packed)
        jobs["limit"] = np.float32(min(limit, 3.0e38))
        jobs["flags"] = RESET if t.fresh else 0
        out = None
        if final:
            jobs["flags"] |= FINAL
            jobs["out"] = np.arange(len(jobs))
            out = t.final_out = np.empty((len(jobs), self.state.npx, 4), np.float32)
        t.fresh = False
        self.pending.append((self.state.launch(jobs, len(jobs), out, tag=tag), jobs, tag, t))

    def _settle_one(self) -> None:
        """Wait for the oldest launch in flight; a strip that overflowed with one cell gets its lists
        grown and the rest of that launch's cells (still on the device) again, a strip whose slot was
        parked gets the whole launch's cells again (the launch that parked it is older: re-run first)."""
        handle, jobs, tag, t = self.pending.pop(0)
        status = self.state.wait(handle)
        parks = bool((status[:, 0] == GROW).any())
        while True:
            t.strip_done[jobs["slot"]] = status[:, 2] != 0
            code = status[:, 0]
            redo = code != 0
            if not redo.any():
                break
            if (code == GROW).any():
                self.state.grow()
            grown = code[redo] == GROW
            jobs = jobs[redo].copy()  # the others kept their state and are through these cells
            jobs["start"] = status[redo, 1]
            jobs["flags"][grown] &= ~RESET  # a parked job did nothing, its reset included
            jobs["flags"] |= UNPARK
            if jobs["flags"][0] & FINAL:  # their final images come from this run
                part = np.empty((len(jobs), self.state.npx, 4), np.float32)
                jobs["out"] = np.arange(len(jobs))
                status = self.state.run(jobs, len(jobs), part, tag=tag)
                assert t.final_out is not None
                t.final_out[jobs["slot"]] = part
            else:
                status = self.state.run(jobs, len(jobs), tag=tag)
        if t.strip_done.all() and not t.done:
            t.done = True
            self.stats.tiles_early_out += 1
        if parks:  # the launches behind it skipped the parked strip: theirs run again now, in order,
            while self.pending:  # before any later launch reaches that strip's slot
                self._settle_one()
        self._collect()

    def finish(self) -> None:
        """The current tile has no more cells: queue its final composite (if no final step did)."""
        t, self.cur = self.cur, None
        assert t is not None, "finish() without a current tile"
        if t.final_out is None and t.fresh:  # no cells at all: transparent, as the kernel writes it
            # ((0, 0, 0, 1 - T) of reset rays); no launch (half of Blunt Fin x8's at 1024 were these)
            t.final_out = np.zeros((len(t.jobs), self.state.npx, 4), np.float32)
        if t.final_out is None:  # no final step ran (the tile went opaque first, or its last step was not final)
            tag = self._free_tag() if self._staged is None else self._staged
            self._staged = None  # (a job queued behind one that parks its slot is run again later)
            jobs = t.jobs.copy()
            jobs["start"] = jobs["end"] = 0
            jobs["limit"] = np.float32(3.0e38)
            jobs["flags"] = FINAL | (RESET if t.fresh else 0)
            jobs["out"] = np.arange(len(jobs))
            t.final_out = np.empty((len(jobs), self.state.npx, 4), np.float32)
            if tag not in self.state._inputs:
                self.state.upload(np.zeros((1, 16), np.float32), np.zeros(1, np.float32), tag)
            self.pending.append((self.state.launch(jobs, len(jobs), t.final_out, tag=tag), jobs, tag, t))
        self.queue.append(t)
        # empty tiles launch nothing, so nothing else waits for the launches in flight: without a
        # bound, the empty tiles behind an unsettled launch pile up (8192 x 8192 of the demo mesh
        # out of core: thousands of them, +160 MB)
        while len(self.queue) > QUEUED_MAX and self.pending:
            self._settle_one()
            self._collect()
        self._collect()

    def _collect(self) -> None:
        """Every queued tile that no launch in flight belongs to is complete: to :attr:`ready`."""
        while self.queue and not any(p[3] is self.queue[0] for p in self.pending):
            t = self.queue.pop(0)
            x0, y0, tw, th = t.rect
            img = np.empty((th, tw, 4), np.float32)
            assert t.final_out is not None  # a queued tile's final step ran (finish)
            for k, job in enumerate(t.jobs):
                r0, rows = int(job["y0"]) - y0, int(job["th"])
                part = t.final_out[k, :rows * tw].reshape(rows, tw, 4)
                if job["group"]:  # interleaved: groups of `group` rows every `gstride` rows
                    g, gs = int(job["group"]), int(job["gstride"])
                    for a in range(0, rows, g):
                        at = r0 + (a // g) * gs
                        img[at:at + min(g, rows - a)] = part[a:a + g]
                else:
                    img[r0:r0 + rows] = part
            self.ready.append((x0, y0, img))

    def completed(self) -> list[tuple[int, int, np.ndarray]]:
        """Tiles finished on the device since the last call, in order: (x0, y0, (th, tw, 4) image)."""
        out, self.ready = self.ready, []
        return out

    def flush(self) -> list[tuple[int, int, np.ndarray]]:
        """Wait for everything queued; the remaining tiles in order."""
        while self.pending:
            self._settle_one()
        self._collect()
        return self.completed()


def sweep_tiles(runtime: Runtime, camera: Camera, tf: TransferFunction, width: int, height: int, tile: int,
                memory: int, capacity: int, stats: RenderStats | dict, mesh: tuple[np.ndarray, ...],
                launches, cancel: Event | None = None):
    """In-core ZSweep of whole tiles. ``mesh`` is (eye vertices (n, 4), cells' vertex ids (m, 4),
    cell fronts (m,)[, the mesh's own cell array, which keys the device copy]); each launch ``(tiles, cells, offsets)`` from the ``launches``
    iterator lists tiles (x0, y0, tw, th) and tile k's cells in sweep order at
    ``cells[offsets[k]:offsets[k + 1]]``. Yields ``(x0, y0, image)`` per tile in the given order.

    Jobs run longest first (longest-processing-time order keeps the cores busy to the end);
    a job that overflows with a single cell is run again from the start after the lists grow.
    """
    from viewer.render.cl import DeviceMemoryError

    groups = compute_units(runtime) if _serial(runtime) else 4 * compute_units(runtime)
    per_slot = tile * tile * capacity * SEGMENT_BYTES
    slots = max(1, min(groups, memory // max(per_slot, 1)))
    while True:  # a device whose memory is full runs fewer tiles at once, down to one
        try:
            state = SweepState(runtime, camera, tf, width, height, tile * tile, slots, memory, capacity, stats,
                               indexed=True)
            state.upload_mesh(*mesh)
            break
        except DeviceMemoryError as e:
            if slots == 1:
                raise DeviceMemoryError(f"the mesh does not fit the memory of {runtime.name} for in-core "
                                        f"ZSweep ({e}); use --method ooc (metacells streamed) or a "
                                        f"smaller --tile") from None
            slots = max(1, slots // 2)
    state.first_batch = 0  # a group's next tile starts from the batch size its last one ended with
    for tiles, cells, offsets in launches:
        check_cancel(cancel)
        n = len(tiles)
        jobs = np.zeros(n, JOB_DTYPE)
        t = np.asarray(tiles, np.int32).reshape(n, 4)
        jobs["x0"], jobs["y0"], jobs["tw"], jobs["th"] = t.T
        jobs["start"], jobs["end"] = offsets[:-1], offsets[1:]
        jobs["slot"], jobs["flags"], jobs["limit"], jobs["out"] = -1, RESET | FINAL, 3.0e38, np.arange(n)
        order = np.argsort(-(jobs["end"] - jobs["start"]), kind="stable")
        state.upload_list(cells)
        out = np.empty((n, state.npx, 4), np.float32)
        todo = jobs[order]
        while len(todo):
            status = state.run(todo, slots, out)
            grow = status[:, 0] == GROW
            state.stats.tiles_early_out += int(status[~grow, 2].sum())
            todo = todo[grow]
            if len(todo):
                state.grow()
        for k, (x0, y0, tw, th) in enumerate(tiles):
            yield x0, y0, out[k, :tw * th].reshape(th, tw, 4)
