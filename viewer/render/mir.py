"""MIR, memory-insensitive rendering (Farias & Silva 2001; DESIGN.md section 4), on OpenCL.

1. **Project** (``kernels/mir_project.cl``): the normalized ``.ugn`` file is
   streamed in chunks of cells; per chunk a count pass gives every cell's
   number of (cell, pixel) hits, a prefix sum gives its output offset, and a
   write pass emits the records (pixel, z_front, z_back, s_front, s_back) in
   cell order. A batch holds at most ``memory / 8`` bytes of records; a cell
   with more hits than that (a tetrahedron filling a huge image) is written in
   windows of rows. No record is ever dropped; the order is deterministic.
2. **Sort**: the batches feed :func:`viewer.preprocess.extsort.external_sort`
   (the project's one external sort; sorted runs go to disk in the cache
   folder) with the u64 key ``pixel << 32 | sortable_f32(z_front)``, which the
   kernel writes into each record, within ``memory / 2``. The sorted stream is
   the cache entry (:mod:`viewer.render.mir_cache`).
3. **Composite** (``kernels/mir_composite.cl``): one work item per pixel walks
   its segments front to back with the exact integral of ``integrate.h``; the
   image goes to the sink band by band of rows. Band records are read from
   the entry in pieces of at most ``memory / 4`` bytes; a pixel whose segments
   straddle two pieces continues its ray state. :meth:`MirView.composite`
   re-composites with a new transfer function without projecting or sorting;
   from its second call on it keeps all records resident on the device when
   they fit ``resident_bytes`` (the transfer-function editor's path).

Memory: chunk input ~1 MB, projection batch ``memory/8`` (host) + the same on
the device, sort ``memory/2``, composite pieces ``memory/4`` (host + device)
and a band of output; independent of mesh size and of image size.

Measured (benchmarks/mir.py, benchmarks/results.md): on PoCL with 2 CPU cores
projection and sorting dominate; see the results file for the profile.
"""

from __future__ import annotations

import contextlib
import queue
import resource
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import UgviewError
from viewer.io.ugn import UgnReader
from viewer.model import Camera, TetMesh, TransferFunction
from viewer.preprocess.extsort import external_sort, maybe_bar
from viewer.render import Cancelled
from viewer.render.image import ArraySink, Sink
from viewer.render.mir_cache import (
    RECORD,
    EntryWriter,
    MirEntry,
    cache_folder,
    entry_key,
    entry_path,
    find_entry,
    pixel_of,
    prepare_ugn,
    ugn_fingerprint,
)

DEFAULT_MEMORY = 64 << 20
DEFAULT_RESIDENT = 512 << 20
PREFETCH = 2  # projected batches queued ahead of the sort
Progress = Callable[[int, int], None] | None


def _cl() -> Any:
    import pyopencl as cl

    return cl


def _check_cancel(cancel: Any) -> None:
    if cancel is not None and cancel.is_set():
        raise Cancelled()


def check_size(width: int, height: int) -> None:
    if int(width) <= 0 or int(height) <= 0:
        raise UgviewError(f"image size must be positive, got {width}x{height}")
    if int(width) * int(height) >= 1 << 32:
        raise UgviewError(f"image {width}x{height} has too many pixels for 32-bit pixel ids")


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


# -------------------------------------------------------------- compositing
class MirView:
    """One view's sorted intersections: re-composite them with any transfer function.

    Parameters
    ----------
    entry : an open :class:`MirEntry` or the path of a ``.mir`` cache entry
    runtime : OpenCL runtime (default :func:`viewer.render.cl.get_runtime`)
    memory : budget for streamed compositing (record pieces and one band of output)
    resident_bytes : from the second :meth:`composite` on, keep all records on the device
        if they need at most this many bytes (0: never)

    Examples
    --------
    >>> view = render_mir(cube_5tets(), camera, tf, 64, 64)          # doctest: +SKIP
    >>> img = view.composite(tf.with_colormap("Viridis"))           # doctest: +SKIP
    """

    def __init__(self, entry: MirEntry | str | Path, runtime: Any = None, memory: int = DEFAULT_MEMORY,
                 resident_bytes: int = DEFAULT_RESIDENT) -> None:
        from viewer.render.cl import get_runtime

        self.entry = entry if isinstance(entry, MirEntry) else MirEntry(entry)
        self.rt = runtime or get_runtime()
        self.memory, self.resident_bytes = int(memory), int(resident_bytes)
        self.width, self.height = self.entry.width, self.entry.height
        self.camera = self.entry.camera
        self.image: np.ndarray | None = None
        self._resident: Any = None
        self._bufs: dict[str, Any] = {}
        self._calls = 0
        self._lock = threading.Lock()  # one composite at a time: they share the state buffers
        sx, sy = self.camera.screen_scale(self.width, self.height)
        self._cam4 = np.array([sx, sy, float(self.camera.parallel_projection), 0], np.float32)

    @property
    def path(self) -> Path:
        return self.entry.path

    @property
    def n_records(self) -> int:
        return self.entry.n_records

    def _band_rows(self) -> int:
        if self._resident is not None:
            return max(1, min(self.height, (64 << 20) // (16 * self.width)))
        return max(1, min(self.height, (self.memory // 16) // (16 * self.width)))

    def _fits_device(self) -> bool:
        dev = self.rt.device
        n = self.entry.nbytes
        return 0 < n <= min(self.resident_bytes, dev.max_mem_alloc_size, dev.global_mem_size // 2)

    def _make_resident(self) -> None:
        cl = _cl()
        buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY, self.entry.nbytes)
        step = max(1, (8 << 20) // RECORD.itemsize)
        for s in range(0, self.entry.n_records, step):
            recs = self.entry.read(s, s + step)
            cl.enqueue_copy(self.rt.queue, buf, recs, dst_offset=s * RECORD.itemsize)
        self.rt.queue.finish()
        self._resident = buf

    def _launch(self, rec_buf: Any, n: int, pix0: int, npix: int, tf_buf: Any, ntf: int, state: Any,
                sbase: int = 0) -> None:
        k = self.rt.kernel("mir_composite", "mir_composite")
        with self.rt.launch_lock:
            k(self.rt.queue, _global(npix), (LOCAL,), rec_buf, np.uint64(n), np.uint32(pix0), np.int32(npix),
              np.int32(self.width), np.int32(self.height), self._cam4.view(_cl().cltypes.float4)[0],
              tf_buf, np.int32(ntf), state, np.int32(sbase))

    def _buffer(self, name: str, nbytes: int) -> Any:
        """A device buffer kept for reuse (PoCL does not hand freed buffers back promptly)."""
        b = self._bufs.get(name)
        if b is None or b.size < nbytes:
            b = self._bufs[name] = _cl().Buffer(self.rt.context, _cl().mem_flags.READ_WRITE, max(64, nbytes))
        return b

    def _band(self, r0: int, r1: int, tf_buf: Any, ntf: int) -> np.ndarray:
        cl = _cl()
        W = self.width
        npix = (r1 - r0) * W
        st = np.zeros((npix, 4), np.float32)
        st[:, 3] = 1.0
        a, b = int(self.entry.row_offsets[r0]), int(self.entry.row_offsets[r1])
        if b > a:
            state = self._buffer("state", st.nbytes)
            cl.enqueue_copy(self.rt.queue, state, st)
            if self._resident is not None:
                self._launch(self._resident, self.entry.n_records, r0 * W, npix, tf_buf, ntf, state)
            else:
                piece = max(1024, self.memory // 8 // RECORD.itemsize)
                rb = self._buffer("records", min(b - a, piece) * RECORD.itemsize)
                for s in range(a, b, piece):
                    recs = self.entry.read(s, min(b, s + piece))
                    cl.enqueue_copy(self.rt.queue, rb, recs)
                    # only the pixels this piece holds segments of (records are in pixel order)
                    p0, p1 = (int(x) for x in pixel_of(recs["key"][[0, -1]]))
                    self._launch(rb, len(recs), p0, p1 - p0 + 1, tf_buf, ntf, state, p0 - r0 * W)
            cl.enqueue_copy(self.rt.queue, st, state)
        st[:, 3] = 1.0 - st[:, 3]
        return st.reshape(r1 - r0, W, 4)

    def composite(self, tf: TransferFunction, sink: Sink | None = None, *, cancel: Any = None,
                  on_progress: Progress = None, progress: bool = False,
                  stats: dict | None = None) -> np.ndarray | None:
        """Composite the cached segments with ``tf``; the (h, w, 4) array, or None with a sink.

        Thread-safe (calls on one view are serialized). ``on_progress(rows_done, height)``.
        """
        with self._lock:
            return self._composite(tf, sink, cancel, on_progress, progress, stats)

    def _composite(self, tf: TransferFunction, sink: Sink | None, cancel: Any, on_progress: Progress,
                   progress: bool, stats: dict | None) -> np.ndarray | None:
        cl = _cl()
        t0 = time.perf_counter()
        self._calls += 1
        if self._resident is None and self._calls >= 2 and self._fits_device():
            self._make_resident()
        table = tf.table()
        tf_buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=table)
        out = sink if sink is not None else ArraySink(self.width, self.height)
        rows = self._band_rows()
        try:
            with maybe_bar("mir: composite" if progress else None, self.height, unit="row") as pb:
                for r0 in range(0, self.height, rows):
                    _check_cancel(cancel)
                    r1 = min(self.height, r0 + rows)
                    out.put(0, r0, self._band(r0, r1, tf_buf, len(table)))
                    pb.update(r1 - r0)
                    if on_progress:
                        on_progress(r1, self.height)
            out.close()
        except BaseException:
            out.abort()
            raise
        if stats is not None:
            stats["composite"] = time.perf_counter() - t0
            stats["resident"] = self._resident is not None
        if sink is None:
            self.image = out.array  # type: ignore[attr-defined]
            return self.image
        return None

    def close(self) -> None:
        self._resident = None
        self._bufs.clear()
        self.entry.close()

    def __enter__(self) -> MirView:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------ render
def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def render_mir(source: str | Path | TetMesh, camera: Camera, tf: TransferFunction, width: int, height: int,
               *, memory: int = DEFAULT_MEMORY, cache_dir: str | Path | None = None, sink: Sink | None = None,
               stats: dict | None = None, cancel: Any = None, on_progress: Progress = None,
               runtime: Any = None, progress: bool = False,
               resident_bytes: int = DEFAULT_RESIDENT) -> MirView:
    """Render with MIR; the returned :class:`MirView` re-composites (``.image``: the array when no sink).

    ``source`` is a ``.ugn`` path, or a ``.ugm`` / importable mesh path (or a TetMesh),
    which is normalized into the cache first. The sorted intersection file is
    reused when the cache holds one for the same mesh content, camera and size.
    ``on_progress(done, total)`` counts cells while projecting (called from the
    projection worker thread), then rows while compositing. ``stats`` gets
    ``seconds``, ``phases`` {project, sort, composite}, ``segments``, ``peak_rss_mb``,
    ``disk_bytes``, ``device``, ``cache_entry``, ``cache_hit``.
    """
    from viewer.render.cl import get_runtime

    t0 = time.perf_counter()
    check_size(width, height)
    rt = runtime or get_runtime()
    cdir = cache_folder(cache_dir)
    ugn = prepare_ugn(source, cdir, memory, progress=progress)
    key = entry_key(ugn_fingerprint(ugn), camera, width, height)
    path = entry_path(cdir, key)
    phases = {"project": 0.0, "sort": 0.0, "composite": 0.0}
    entry = find_entry(path, key)
    hit = entry is not None
    if entry is None:
        with contextlib.suppress(OSError):
            path.unlink()  # a stale or damaged entry under this name is rebuilt
        phases.update(build_entry(ugn, key, path, camera, rt, memory, cancel, progress, on_progress))
        entry = MirEntry(path, expect=key)
    view = MirView(entry, runtime=rt, memory=memory, resident_bytes=resident_bytes)
    cstats: dict = {}
    view.composite(tf, sink, cancel=cancel, on_progress=on_progress, progress=progress, stats=cstats)
    phases["composite"] = cstats["composite"]
    if stats is not None:
        stats.update({"method": "mir", "seconds": time.perf_counter() - t0, "phases": phases,
                      "segments": view.n_records, "peak_rss_mb": peak_rss_mb(),
                      "disk_bytes": path.stat().st_size, "device": rt.name, "cache_entry": str(path),
                      "cache_hit": hit, "width": int(width), "height": int(height), "memory": int(memory)})
    return view
