"""MIR steps 1 and 2: project the normalized cells to segments, sort them into a cache entry.

See :mod:`viewer.render.mir` for the method. Here: :class:`Projector` runs the
``kernels/mir_project.cl`` count and write passes over chunks of cells (batches
of at most ``memory / 16`` bytes of records; a cell with more hits than a batch
holds is written in windows of rows), :func:`estimate_records` samples the
count pass for the disk check, and :func:`build_entry` feeds the batches,
produced on a worker thread (:func:`in_background`), to the project's one
external sort and streams the sorted records into the entry.
"""

from __future__ import annotations

import queue
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import UgviewError
from viewer.io.ugn import UgnReader
from viewer.model import Camera
from viewer.preprocess.extsort import external_sort, maybe_bar
from viewer.render import Cancelled
from viewer.render.mir_cache import RECORD, EntryWriter

PREFETCH = 2  # projected batches queued ahead of the sort
Progress = Callable[[int, int], None] | None


def _cl() -> Any:
    import pyopencl as cl

    return cl


def _check_cancel(cancel: Any) -> None:
    if cancel is not None and cancel.is_set():
        raise Cancelled()


def projection_params(camera: Camera, width: int, height: int) -> np.ndarray:
    """The 16-float camera buffer of mir_project.cl: eye, right, up, forward, sx, sy, parallel."""
    right, up, fwd = camera.basis()
    sx, sy = camera.screen_scale(width, height)
    c = np.zeros(16, np.float32)
    c[0:3], c[3:6], c[6:9], c[9:12] = camera.position, right, up, fwd
    c[12:15] = sx, sy, float(camera.parallel_projection)
    return c


LOCAL = 64  # fixed work-group size: PoCL specializes (compiles) a kernel per local size


def _global(n: int) -> tuple[int]:
    return (max(1, -(-n // LOCAL)) * LOCAL,)


def _sort_key(recs: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(recs["key"])


# --------------------------------------------------------------- projection
class Projector:
    """Runs mir_count / mir_write over chunks of cells; yields record batches (RECORD arrays)."""

    def __init__(self, runtime: Any, camera: Camera, width: int, height: int, batch_records: int) -> None:
        cl = _cl()
        self.rt, self.W, self.H = runtime, int(width), int(height)
        self.cam = cl.Buffer(runtime.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                             hostbuf=projection_params(camera, width, height))
        self.cap = max(self.W, int(batch_records))
        self.count_k = runtime.kernel("mir_project", "mir_count")
        self.write_k = runtime.kernel("mir_project", "mir_write")
        self.out = cl.Buffer(runtime.context, cl.mem_flags.WRITE_ONLY, self.cap * RECORD.itemsize)
        self._bufs: dict[str, Any] = {}
        self.seconds = 0.0

    def buffer(self, name: str, nbytes: int) -> Any:
        """A device buffer kept for reuse: PoCL does not hand freed buffers back to the OS promptly."""
        cl = _cl()
        b = self._bufs.get(name)
        if b is None or b.size < nbytes:
            b = self._bufs[name] = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, max(nbytes, 64))
        return b

    def upload(self, name: str, host: np.ndarray) -> Any:
        b = self.buffer(name, host.nbytes)
        _cl().enqueue_copy(self.rt.queue, b, np.ascontiguousarray(host))
        return b

    def _args(self, first: int, n: int, rows: tuple[int, int]) -> list[Any]:
        return [np.int32(first), np.int32(n), self.cam, np.int32(self.W), np.int32(self.H),
                np.int32(rows[0]), np.int32(rows[1])]

    def count(self, cells_buf: Any, first: int, n: int, counts_buf: Any, rows: tuple[int, int]) -> np.ndarray:
        cl = _cl()
        with self.rt.launch_lock:
            self.count_k(self.rt.queue, _global(n), (LOCAL,), cells_buf, *self._args(first, n, rows), counts_buf)
            counts = np.empty(n, np.uint32)
            cl.enqueue_copy(self.rt.queue, counts, counts_buf, src_offset=4 * first)
        return counts

    def _write(self, cells_buf: Any, first: int, n: int, rows: tuple[int, int], offsets_buf: Any,
               base: int, m: int) -> np.ndarray:
        cl = _cl()
        recs = np.empty(m, RECORD)
        if m:
            with self.rt.launch_lock:
                self.write_k(self.rt.queue, _global(n), (LOCAL,), cells_buf, *self._args(first, n, rows),
                             offsets_buf, np.uint64(base), self.out)
                cl.enqueue_copy(self.rt.queue, recs, self.out)
        return recs

    def project(self, cells: np.ndarray) -> Iterator[np.ndarray]:
        """All records of a chunk of ``(k, 4, 4)`` float32 cells, in batches of at most ``cap``."""
        t0 = time.perf_counter()
        k = len(cells)
        cells_buf = self.upload("cells", cells)
        counts_buf = self.buffer("counts", 4 * k)
        counts = self.count(cells_buf, 0, k, counts_buf, (0, self.H))
        ends = np.cumsum(counts, dtype=np.uint64)
        offsets = ends - counts
        offsets_buf = self.upload("offsets", offsets)
        self.seconds += time.perf_counter() - t0
        start = 0
        while start < k:
            t0 = time.perf_counter()
            base = int(offsets[start])
            stop = int(np.searchsorted(ends, base + self.cap, side="right"))
            if stop == start:  # one cell with more hits than a batch holds: windows of rows
                batches = self._windows(cells_buf, start, counts_buf, offsets_buf, base)
                stop = start + 1
            else:
                batches = iter([self._write(cells_buf, start, stop - start, (0, self.H), offsets_buf,
                                            base, int(ends[stop - 1]) - base)])
            self.seconds += time.perf_counter() - t0
            yield from batches
            start = stop

    def _windows(self, cells_buf: Any, c: int, counts_buf: Any, offsets_buf: Any,
                 base: int) -> Iterator[np.ndarray]:
        step = max(1, self.cap // self.W)  # a convex cell meets each ray once: <= W hits a row
        for r0 in range(0, self.H, step):
            t0 = time.perf_counter()
            rows = (r0, min(self.H, r0 + step))
            m = int(self.count(cells_buf, c, 1, counts_buf, rows)[0])
            recs = self._write(cells_buf, c, 1, rows, offsets_buf, base, m)
            self.seconds += time.perf_counter() - t0
            if m:
                yield recs


def estimate_records(reader: UgnReader, projector: Projector, samples: int = 64, per: int = 256) -> int:
    """Expected record count from the count pass on ``samples`` evenly spread slices of cells."""
    n = reader.n_cells
    if n == 0:
        return 0
    starts = np.unique(np.linspace(0, max(0, n - per), min(samples, max(1, n // per))).astype(np.int64))
    cells = np.concatenate([reader.read(int(s), int(s) + per) for s in starts])
    counts = projector.count(projector.upload("cells", cells), 0, len(cells),
                             projector.buffer("counts", 4 * len(cells)), (0, projector.H))
    return int(round(float(counts.mean()) * n))


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return str(n)


def check_disk(folder: Path, records: int) -> int:
    """Raise UgviewError unless ``folder`` has room for the entry and the sort runs beside it."""
    need = int(records * RECORD.itemsize * 2.2) + (1 << 20)  # runs and the entry coexist at the end
    free = shutil.disk_usage(folder).free
    if need > free:
        raise UgviewError(f"{folder}: not enough free disk for the MIR intersection file: need about "
                          f"{_fmt_bytes(need)}, {_fmt_bytes(free)} free (use --cache DIR on a bigger disk, "
                          "or a smaller --size)")
    return need


def build_entry(ugn: Path, key: dict[str, Any], path: Path, camera: Camera, runtime: Any, memory: int,
                cancel: Any = None, progress: bool = True, on_progress: Progress = None) -> dict[str, float]:
    """Project and sort into the cache entry ``path``; returns ``{"project": s, "sort": s}``."""
    t0 = time.perf_counter()
    W, H = key["width"], key["height"]
    chunk_cells = max(256, min(1 << 16, memory // 16 // 64))  # 4 MB of cells at 64M: few launches
    with UgnReader(ugn) as r:
        proj = Projector(runtime, camera, W, H, memory // 16 // RECORD.itemsize)
        check_disk(path.parent, estimate_records(r, proj))
        meta = {"source": str(Path(ugn).resolve()), "n_cells": r.n_cells,
                "bounds": r.meta.get("bounds"), "scalar_range": r.meta.get("scalar_range")}

        projected_at = [t0]

        def batches() -> Iterator[np.ndarray]:
            done = 0
            with maybe_bar("mir: project" if progress else None, r.n_cells, unit="cell") as pb:
                for chunk in r.iter_chunks(chunk_cells):
                    _check_cancel(cancel)
                    yield from proj.project(chunk)
                    done += len(chunk)
                    pb.update(len(chunk))
                    if on_progress:
                        on_progress(done, r.n_cells)
            projected_at[0] = time.perf_counter()

        # projection runs on a worker thread (its kernels release the GIL) while this thread
        # sorts the runs (NumPy's argsort and take release it too): both cores stay busy
        ordered = external_sort(in_background(batches(), PREFETCH), _sort_key, max(1 << 20, memory // 2),
                                tmpdir=path.parent, progress="mir: sort" if progress else None,
                                out_records=max(1024, memory // 16 // RECORD.itemsize))
        with EntryWriter(path, key, meta) as w:
            for piece in ordered:
                _check_cancel(cancel)
                w.append(piece)
    end = time.perf_counter()
    return {"project": projected_at[0] - t0, "sort": end - projected_at[0]}


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def in_background(items: Iterator[Any], depth: int) -> Iterator[Any]:
    """Iterate ``items`` on a worker thread, at most ``depth`` items ahead; exceptions are re-raised here."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(done)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            put(_Failure(e))
        finally:
            close = getattr(items, "close", None)
            if close:
                close()

    t = threading.Thread(target=work, name="mir-project", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, _Failure):
                raise item.exc
            yield item
    finally:
        stop.set()
        t.join()
