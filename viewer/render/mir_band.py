"""MIR band by band of rows, in memory: project, order, composite and write each band in turn.

The host path of :func:`viewer.render.mir_build.build_entry` projects every
record once, sorts them all with the external merge sort (runs on disk) and
composites afterwards from the entry it wrote. When the mesh's cells fit a
quarter of the budget (the in-core case; Blunt Fin: 12 MB) the records need no
global sort at all: the image is cut into bands of rows whose records fit a
buffer of ``memory / 8``, and for each band, in row order,

1. ``mir_append_list`` (``kernels/mir_project.cl``) projects the cells whose
   pixel box meets the band (listed from every cell's rows, ``mir_footprints``),
   only within the band's rows: the same ray tests, so bitwise the same records,
   appended through an atomic counter, with every pixel's count;
2. the host turns the counts into every pixel's first slot; ``px_scatter`` puts
   each record in its pixel's slots and ``px_order`` sorts each pixel's few
   records by (z_front, z_back, s_front, s_back) bits (``kernels/mir_sort.cl``):
   the order of the external sort followed by :func:`~viewer.render.mir_build.canonical_ties`;
3. ``mir_composite_band`` (``kernels/mir_composite.cl``) composites the band
   from the sorted records on the device (the image goes to the sink);
4. the sorted band is read back into one of two reused host buffers and
   appended to the cache entry on a writer thread while the next band projects.

The entry is byte for byte the host path's, and so is the image. Bands are
sized from each cell's projected hull area spread over its rows (corrected by
the records-per-area ratio seen so far); a band that overflows anyway is split
in two and run again. A row expected to fill more than ``TOO_DEEP`` of the buffer, or
cells beyond the quarter of the budget, leave the render to the host path
(:func:`usable`, :class:`TooDeep`) before anything is written; a single row that overflows
anyway gets a buffer twice the size (over the budget, the price of a wrong estimate). Memory: the cells and their footprints,
two record buffers of ``memory / 8`` on the device and two on the host, one
band's pixel tables and image (at most ``memory / 16``): independent of the
image size.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from viewer.io.ugn import UgnReader
from viewer.model import Camera, TransferFunction
from viewer.progress import maybe_bar
from viewer.render import check_cancel
from viewer.render.cl import opencl
from viewer.render.image import Sink
from viewer.render.mir_build import (
    LOCAL,
    check_disk,
    global_size,
    projection_params,
)
from viewer.render.mir_cache import RECORD, EntryWriter

FILL = 0.85  # a band's expected records / the buffer: headroom for the hull areas' error
TOO_DEEP = 0.6  # a row expected to fill more than this of a band's buffer: the host path renders
CELL_BYTES = 64 + 4 + 8 + 4  # a cell's corners, its area, its rows and its place in a band's list
Progress = Callable[[int, int], None] | None


class TooDeep(Exception):
    """One row holds more records than a band's buffer: the host path renders this view."""


def usable(n_cells: int, memory: int, interp: bool) -> bool:
    """Whether the banded build takes this render: one field's records, the cells within a quarter
    of the budget."""
    if os.environ.get("UGVIEW_MIR_BANDS", "1") == "0":  # the host path, for comparisons
        return False
    return not interp and n_cells > 0 and n_cells * CELL_BYTES <= memory // 4


BAND_BYTES = 8 << 20  # a band's record buffer unless a row needs more: bigger bands only sort slower
# (Blunt Fin 512, the ZSweep section's view: one 256 MB band at --memory 2G sorted in 0.95 s, 8 MB
# bands in 0.19 s, the same entry)


def band_records(memory: int) -> int:
    """Records a band's buffer may hold: an eighth of the budget."""
    return max(4096, memory // 8 // RECORD.itemsize)


def band_start(memory: int) -> int:
    """Records a band's buffer holds at first: ``BAND_BYTES`` within :func:`band_records`."""
    full = band_records(memory)
    return min(full, max(4096, BAND_BYTES // RECORD.itemsize))


def row_estimate(area: np.ndarray, rows: np.ndarray, height: int) -> np.ndarray:
    """Expected records of every row: each cell's hull area spread evenly over its rows (float64)."""
    y0, y1 = rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64)
    live = y0 <= y1
    y0, y1, a = y0[live], y1[live], np.abs(area[live]).astype(np.float64)
    w = a / (y1 - y0 + 1)
    diff = np.bincount(y0, w, minlength=height + 1)[:height + 1]
    diff -= np.bincount(y1 + 1, w, minlength=height + 1)[:height + 1]
    return np.maximum(np.cumsum(diff[:height]), 0.0)


class BandBuilder:
    """The device buffers and kernels of one banded render (see the module docstring)."""

    def __init__(self, runtime: Any, camera: Camera, width: int, height: int, memory: int) -> None:
        self.rt, self.W, self.H = runtime, int(width), int(height)
        self.cap, self.cap_max = band_start(memory), band_records(memory)
        # a band's pixel tables (counts, first: 4 + 4 bytes) and image (16 bytes) within memory / 16
        self.max_rows = max(1, min(self.H, (memory // 16) // (24 * self.W)))
        mf = opencl().mem_flags
        self.cam = runtime.buffer(0, mf.READ_ONLY, host=projection_params(camera, width, height))
        sx, sy = camera.screen_scale(width, height)
        self.cam4 = np.array([sx, sy, float(camera.parallel_projection), 0], np.float32) \
            .view(opencl().cltypes.float4)[0]
        self._records_buffers()
        npx = self.max_rows * self.W
        self.counts = runtime.buffer(4 * npx)
        self.first = runtime.buffer(4 * (npx + 1))
        self.rgba = runtime.buffer(16 * npx)
        self.counter = runtime.buffer(4)
        self.list_buf: Any = None
        self._zero = np.zeros(1, np.uint32)
        self.seconds = {"project": 0.0, "sort": 0.0, "composite": 0.0}
        self.records, self.expected, self.splits, self.grown = 0, 0.0, 0, 0
        self.ratio = 1.0

    def _records_buffers(self) -> None:
        """The band's record buffers for ``cap`` records: appended, sorted, ranks; two host copies."""
        self.raw = self.rt.buffer(self.cap * RECORD.itemsize)
        self.sorted = self.rt.buffer(self.cap * RECORD.itemsize)
        self.ranks = self.rt.buffer(4 * self.cap)
        self.host = [np.empty(self.cap, RECORD) for _ in range(2)]  # read-back buffers, reused

    def grow(self) -> None:
        """Twice the records a band holds: for one row deeper than the estimate foresaw (the rows
        are checked against the estimate first, so this is rare; a write in flight keeps its own
        host buffer)."""
        self.cap *= 2
        self.grown += 1
        self._records_buffers()

    def load(self, reader: UgnReader, chunk: int) -> None:
        """Upload the cells and get every cell's hull area and rows."""
        t0 = time.perf_counter()
        n = reader.n_cells
        self.n_cells = n
        self.cells = self.rt.buffer(n * 64, opencl().mem_flags.READ_ONLY)
        done = 0
        for part in reader.iter_chunks(chunk):
            self.rt.write(self.cells, np.ascontiguousarray(part, np.float32), dst_offset=done * 64)
            done += len(part)
        area_buf, rows_buf, depth_buf = self.rt.buffer(4 * n), self.rt.buffer(8 * n), self.rt.buffer(4 * n)
        k = self.rt.kernel("mir_project", "mir_footprints")
        self.area, self.rows = np.empty(n, np.float32), np.empty((n, 2), np.int32)
        depth = np.empty(n, np.float32)
        with self.rt.launch_lock:
            self.rt.launch(k, global_size(n), (LOCAL,), self.cells, np.int32(n), self.cam, np.int32(self.W),
                           np.int32(self.H), area_buf, rows_buf, depth_buf)
            self.rt.read(self.area, area_buf)
            self.rt.read(self.rows, rows_buf)
            self.rt.read(depth, depth_buf)
        self.per_row = row_estimate(self.area, self.rows, self.H)
        self.cum = np.concatenate([[0.0], np.cumsum(self.per_row)])
        # the cells on screen, nearest first (a pixel's records then come about front to back)
        live = np.flatnonzero(self.rows[:, 0] <= self.rows[:, 1])
        self.near = live[np.argsort(depth[live], kind="stable")].astype(np.uint32)
        self.near_rows = self.rows[self.near]
        self.list_buf = self.rt.buffer(4 * max(1, len(self.near)), opencl().mem_flags.READ_ONLY)
        self.seconds["project"] += time.perf_counter() - t0

    def band_end(self, r0: int) -> int:
        """The last row (exclusive) of the band from row ``r0``: its expected records fill the buffer."""
        want = self.cum[r0] + FILL * self.cap / self.ratio
        r1 = int(np.searchsorted(self.cum, want, side="right")) - 1
        return max(r0 + 1, min(self.H, r1, r0 + self.max_rows))

    def cells_of(self, r0: int, r1: int) -> np.ndarray:
        """The cells whose pixel box meets rows ``[r0, r1)``, nearest first."""
        rows = self.near_rows
        return self.near[(rows[:, 0] < r1) & (rows[:, 1] >= r0)]

    def project(self, r0: int, r1: int) -> int | None:
        """Append rows ``[r0, r1)``'s records into ``raw`` and count them per pixel; their number,
        or None when they overflow the buffer."""
        t0 = time.perf_counter()
        cl, rt = opencl(), self.rt
        cells = self.cells_of(r0, r1)
        npix = (r1 - r0) * self.W
        total = np.zeros(1, np.uint32)
        if len(cells):
            k = rt.kernel("mir_project", "mir_append_list")
            with rt.launch_lock:
                rt.write(self.list_buf, cells, is_blocking=False)
                cl.enqueue_fill_buffer(rt.queue, self.counts, self._zero, 0, 4 * npix)
                rt.write(self.counter, self._zero, is_blocking=False)
                rt.launch(k, global_size(len(cells)), (LOCAL,), self.cells, self.list_buf, np.int32(len(cells)),
                          self.cam, np.int32(self.W), np.int32(self.H), np.int32(r0), np.int32(r1), self.raw,
                          np.uint32(self.cap), self.counter, self.counts, self.ranks)
                rt.read(total, self.counter)
        self.seconds["project"] += time.perf_counter() - t0
        n = int(total[0])
        if n > self.cap:
            return None
        self.records += n
        self.expected += float(self.cum[r1] - self.cum[r0])
        if self.expected > 0:
            self.ratio = max(0.5, self.records / self.expected)
        return n

    def order(self, r0: int, r1: int, n: int) -> np.ndarray:
        """Sort the band's ``n`` records into ``sorted``; every pixel's first record (u32, npix + 1)."""
        t0 = time.perf_counter()
        rt, npix = self.rt, (r1 - r0) * self.W
        counts = np.empty(npix, np.uint32)
        first = np.zeros(npix + 1, np.uint32)
        with rt.launch_lock:
            if n:
                rt.read(counts, self.counts)
                np.cumsum(counts, out=first[1:])
            else:
                counts[:] = 0
            rt.write(self.first, first, is_blocking=False)
            if n:
                p0 = np.uint32(r0 * self.W)
                rt.launch(rt.kernel("mir_sort", "px_scatter"), global_size(n), (LOCAL,), self.raw, np.uint32(n), p0,
                          self.first, self.ranks, self.sorted)
                rt.launch(rt.kernel("mir_sort", "px_order"), global_size(npix), (LOCAL,), self.sorted, self.first,
                          np.uint32(npix))
            rt.queue.finish()  # (its time is the sort's)
        self.seconds["sort"] += time.perf_counter() - t0
        return counts

    def composite(self, r0: int, r1: int, tf_buf: Any, ntf: int) -> np.ndarray:
        """The band's image, (rows, W, 4) float32."""
        t0 = time.perf_counter()
        rt, npix = self.rt, (r1 - r0) * self.W
        img = np.empty((r1 - r0, self.W, 4), np.float32)
        with rt.launch_lock:
            rt.launch(rt.kernel("mir_composite", "mir_composite_band"), global_size(npix), (LOCAL,), self.sorted,
                      self.first, np.uint32(r0 * self.W), np.int32(npix), np.int32(self.W), np.int32(self.H),
                      self.cam4, tf_buf, np.int32(ntf), self.rgba)
            rt.read(img, self.rgba)
        self.seconds["composite"] += time.perf_counter() - t0
        return img

    def fetch(self, n: int, slot: int) -> np.ndarray:
        """The band's sorted records, read into host buffer ``slot``."""
        t0 = time.perf_counter()
        out = self.host[slot][:n]
        if n:
            self.rt.read(out, self.sorted)
        self.seconds["sort"] += time.perf_counter() - t0
        return out


def build_banded(ugn: Path, key: dict[str, Any], path: Path, camera: Camera, tf: TransferFunction, runtime: Any,
                 memory: int, sink: Sink, cancel: Any = None, progress: bool = False,
                 on_progress: Progress = None, info: dict[str, Any] | None = None,
                 select: tuple[str, int] | None = None) -> dict[str, float]:
    """Render ``ugn`` band by band into ``sink`` and write its cache entry ``path``; the phases'
    seconds. Raises :class:`TooDeep` (before anything is written) when a row's expected records
    pass ``TOO_DEEP`` of a band's buffer: the host path renders that view within the budget."""
    t0 = time.perf_counter()
    W, H = int(key["width"]), int(key["height"])
    b = BandBuilder(runtime, camera, W, H, memory)
    table = np.ascontiguousarray(tf.table())
    tf_buf = runtime.resident("tf", table)
    with UgnReader(ugn, *(select or (None, None))) as r:
        b.load(r, max(256, min(1 << 16, memory // 16 // 64)))
        # the hull areas (Blunt Fin: within 0.02 % of the records): room for the entry only, no sort runs
        check_disk(path.parent, int(b.cum[-1]), factor=1.1)
        meta = {"source": str(Path(ugn).resolve()), "n_cells": r.n_cells,
                "bounds": r.meta.get("bounds"), "scalar_range": r.meta.get("scalar_range")}
    deepest = float(b.per_row.max()) if len(b.per_row) else 0.0
    if deepest > TOO_DEEP * b.cap and deepest <= TOO_DEEP * b.cap_max:  # a deep row: bigger bands
        while deepest > TOO_DEEP * b.cap:
            b.cap *= 2
        b.cap = min(b.cap, b.cap_max)
        b._records_buffers()
    if deepest > TOO_DEEP * b.cap:
        raise TooDeep(f"a row expects {b.per_row.max():.0f} records, a band holds {b.cap}")
    writes: list[Future | None] = [None, None]
    wait = 0.0
    with ThreadPoolExecutor(1, thread_name_prefix="mir-write") as pool, \
            EntryWriter(path, key, meta) as w, \
            maybe_bar("mir: render" if progress else None, H, unit="row") as pb:
        try:
            r0, slot = 0, 0
            while r0 < H:
                check_cancel(cancel)
                r1 = b.band_end(r0)
                n = b.project(r0, r1)
                while n is None:  # more records than the estimate: half the band (a row: a bigger buffer)
                    if r1 - r0 == 1:
                        b.grow()
                    else:
                        b.splits += 1
                        r1 = r0 + (r1 - r0) // 2
                    n = b.project(r0, r1)
                counts = b.order(r0, r1, n)
                sink.put(0, r0, b.composite(r0, r1, tf_buf, len(table)))
                tw = time.perf_counter()
                pending = writes[slot]
                if pending is not None:
                    pending.result()  # its host buffer is free again
                wait += time.perf_counter() - tw
                recs = b.fetch(n, slot)
                rows = counts.reshape(r1 - r0, W).sum(axis=1, dtype=np.int64)
                writes[slot] = pool.submit(w.append_rows, recs, r0, rows)
                slot ^= 1
                pb.update(r1 - r0)
                if on_progress:
                    on_progress(r1, H)
                r0 = r1
        finally:  # the entry is finished (or dropped) only once no write is in flight
            tw = time.perf_counter()
            failed = None
            for f in writes:
                if f is not None:
                    try:
                        f.result()
                    except BaseException as e:  # noqa: BLE001 - re-raised below unless another error is
                        failed = failed or e
            wait += time.perf_counter() - tw
        if failed is not None:
            raise failed
    phases = dict(b.seconds)
    phases["sort"] += wait
    # the loop's own work (band lists, the sink) counts as projection: the phases sum to the build
    phases["project"] += max(0.0, time.perf_counter() - t0 - sum(phases.values()))
    if info is not None:
        info.update({"band_splits": b.splits, "band_grown": b.grown})
    return phases
