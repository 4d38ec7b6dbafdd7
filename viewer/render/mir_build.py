"""MIR steps 1 and 2: project the normalized cells to segments, sort them into a cache entry.

See :mod:`viewer.render.mir` for the method. Here: :class:`Projector` runs the
``kernels/mir_project.cl`` area and append passes over chunks of cells (one
ray-test pass; batches of at most ``memory / 16`` bytes of records; a cell with
more hits than a batch holds is written in windows of rows),
:func:`estimate_records` samples the count kernel for the disk check, and
:func:`build_entry` feeds the batches, produced on a worker thread
(:func:`in_background`), to the project's one external sort and streams the
sorted records, their ties put in a fixed order (:func:`canonical_ties`), into
the entry.
"""

from __future__ import annotations

import itertools
import queue
import shutil
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import UgviewError
from viewer.io.ugn import UgnReader
from viewer.model import Camera
from viewer.preprocess.extsort import external_sort
from viewer.progress import maybe_bar
from viewer.render import check_cancel
from viewer.render.cl import opencl
from viewer.render.mir_cache import INTERP_WORDS, RECORD, EntryWriter, pixel_of

PREFETCH = 2  # projected batches queued ahead of the sort
Progress = Callable[[int, int], None] | None


def projection_params(camera: Camera, width: int, height: int) -> np.ndarray:
    """The 16-float camera buffer of mir_project.cl: eye, right, up, forward, sx, sy, parallel."""
    right, up, fwd = camera.basis()
    sx, sy = camera.screen_scale(width, height)
    c = np.zeros(16, np.float32)
    c[0:3], c[3:6], c[6:9], c[9:12] = camera.position, right, up, fwd
    c[12:15] = sx, sy, float(camera.parallel_projection)
    return c


LOCAL = 64  # fixed work-group size: PoCL specializes (compiles) a kernel per local size


def global_size(n: int) -> tuple[int]:
    """The launch size for ``n`` work items: whole work-groups of LOCAL."""
    return (max(1, -(-n // LOCAL)) * LOCAL,)


def _sort_key(recs: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(recs["key"])


# --------------------------------------------------------------- projection
FILL = 0.9  # a batch's expected records / its capacity: headroom for the error of the hull areas
RATIO_MIN = 0.5  # lowest records-per-area correction (Blunt Fin: 0.9998)


class Projector:
    """Runs mir_area and mir_append over chunks of cells; yields record batches (RECORD arrays).

    One ray-test pass per cell: mir_area gives each cell of a chunk its
    projected hull area (its expected record count, without a ray test), and
    consecutive cells are packed into batches expected to fill ``FILL`` of the
    ``cap``-record buffer (the areas corrected by the records-per-area ratio
    seen so far; Blunt Fin: 0.9998). mir_append then appends each batch's
    records through an atomic counter. A batch that overflows anyway is re-run
    in smaller pieces; a single cell with more hits than a batch holds is
    written in windows of rows. No record is dropped; their order within a
    batch is not deterministic (see :func:`canonical_ties`).
    """

    def __init__(self, runtime: Any, camera: Camera, width: int, height: int, batch_records: int,
                 interp: bool = False) -> None:
        from viewer.render.mir_fields import WIDE

        cl = opencl()
        self.rt, self.W, self.H = runtime, int(width), int(height)
        # interp: wide records (mir_append_interp) with the cells' vertex ids and weights
        self.interp = bool(interp)
        self.dtype = WIDE if interp else RECORD
        self.ids_buf: Any = None
        self.cam = runtime.buffer(0, cl.mem_flags.READ_ONLY, host=projection_params(camera, width, height))
        self.cap = max(self.W, int(batch_records))
        self.count_k = runtime.kernel("mir_project", "mir_count")
        self.area_k = runtime.kernel("mir_project", "mir_area")
        self.append_k = runtime.kernel("mir_project", "mir_append_interp" if interp else "mir_append")
        self.out = runtime.buffer(self.cap * self.dtype.itemsize, cl.mem_flags.WRITE_ONLY)
        self.counter = runtime.buffer(4)
        self._bufs: dict[str, Any] = {}
        self.records = 0  # records projected so far ...
        self.expected = 0.0  # ... and their cells' summed hull areas
        self.ratio = 1.0  # records per pixel of hull area: corrects the areas when packing batches
        self.reruns = 0  # overflowing batches (each re-run in pieces)
        self.seconds = 0.0

    def buffer(self, name: str, nbytes: int) -> Any:
        """A device buffer kept for reuse: PoCL does not hand freed buffers back to the OS promptly."""
        b = self._bufs.get(name)
        if b is None or b.size < nbytes:
            b = self._bufs[name] = self.rt.buffer(max(nbytes, 64))
        return b

    def upload(self, name: str, host: np.ndarray) -> Any:
        b = self.buffer(name, host.nbytes)
        self.rt.write(b, np.ascontiguousarray(host))
        return b

    def _args(self, first: int, n: int, rows: tuple[int, int]) -> list[Any]:
        return [np.int32(first), np.int32(n), self.cam, np.int32(self.W), np.int32(self.H),
                np.int32(rows[0]), np.int32(rows[1])]

    def count(self, cells_buf: Any, first: int, n: int, counts_buf: Any, rows: tuple[int, int]) -> np.ndarray:
        """Records of each of cells ``first .. first + n`` within ``rows`` (mir_count)."""
        with self.rt.launch_lock:
            self.rt.launch(self.count_k, global_size(n), (LOCAL,), cells_buf, *self._args(first, n, rows), counts_buf)
            counts = np.empty(n, np.uint32)
            self.rt.read(counts, counts_buf, src_offset=4 * first)
        return counts

    def _append(self, cells_buf: Any, first: int, n: int, rows: tuple[int, int]) -> tuple[np.ndarray, int]:
        """One mir_append launch: its records (the first ``cap`` of them) and its true record count."""
        total = np.zeros(1, np.uint32)
        with self.rt.launch_lock:
            self.rt.write(self.counter, total)
            extra = [self.ids_buf] if self.interp else []
            self.rt.launch(self.append_k, global_size(n), (LOCAL,), cells_buf, *self._args(first, n, rows),
                           self.out, np.uint32(self.cap), self.counter, *extra)
            self.rt.read(total, self.counter)
            recs = np.empty(min(int(total[0]), self.cap), self.dtype)
            if len(recs):
                self.rt.read(recs, self.out)
        return recs, int(total[0])

    def areas(self, cells_buf: Any, k: int) -> np.ndarray:
        """Expected records of each of the chunk's ``k`` cells (mir_area; negative: a loose upper bound)."""
        buf = self.buffer("areas", 4 * k)
        out = np.empty(k, np.float32)
        with self.rt.launch_lock:
            self.rt.launch(self.area_k, global_size(k), (LOCAL,), cells_buf, np.int32(0), np.int32(k), self.cam,
                           np.int32(self.W), np.int32(self.H), buf)
            self.rt.read(out, buf)
        return out

    def project(self, cells: np.ndarray, ids: np.ndarray | None = None) -> Iterator[np.ndarray]:
        """All records of a chunk of ``(k, 4, 4)`` float32 cells, in batches of at most ``cap``;
        with ``interp``, ``ids`` are the chunk's vertex ids (u32 (k, 4)) and the records wide."""
        t0 = time.perf_counter()
        k = len(cells)
        cells_buf = self.upload("cells", cells)
        if self.interp:
            if ids is None or ids.shape != (k, 4):
                raise RuntimeError("internal error: wide MIR records need the chunk's vertex ids")
            self.ids_buf = self.upload("ids", np.ascontiguousarray(ids, dtype=np.uint32))
        area = self.areas(cells_buf, k)
        ends = np.cumsum(np.abs(area), dtype=np.float64)  # packing: every cell's estimate
        fair = np.cumsum(np.maximum(area, 0.0), dtype=np.float64)  # ratio: the hull estimates only
        self.seconds += time.perf_counter() - t0
        start = 0
        while start < k:
            before = float(ends[start - 1]) if start else 0.0
            stop = int(np.searchsorted(ends, before + FILL * self.cap / self.ratio, side="right"))
            stop = min(k, max(start + 1, stop))
            self.records += yield from self._batch(cells_buf, start, stop - start)
            self.expected += float(fair[stop - 1]) - (float(fair[start - 1]) if start else 0.0)
            # below 1 it makes batches bigger: bounded, as a wrong guess then costs re-runs
            self.ratio = max(RATIO_MIN, self.records / max(self.expected, 1.0))
            start = stop

    def _batch(self, cells_buf: Any, first: int, n: int) -> Generator[np.ndarray, None, int]:
        """Yield the records of cells ``first .. first + n`` in batches of at most ``cap``; return their count."""
        t0 = time.perf_counter()
        recs, total = self._append(cells_buf, first, n, (0, self.H))
        self.seconds += time.perf_counter() - t0
        if total <= self.cap:
            if total:
                yield recs
            return total
        # overflow (``total`` is then only a lower bound): nothing of this launch is kept
        self.reruns += 1
        if n == 1:  # one cell with more hits than a batch holds: windows of rows
            return (yield from self._windows(cells_buf, first))
        pieces = min(n, max(2, -(-total // int(FILL * self.cap))))
        cuts = np.linspace(first, first + n, pieces + 1).astype(np.int64)
        done = 0
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            if b > a:
                done += yield from self._batch(cells_buf, int(a), int(b - a))
        return done

    def _windows(self, cells_buf: Any, c: int) -> Generator[np.ndarray, None, int]:
        step = max(1, self.cap // self.W)  # a convex cell meets each ray once: <= W hits a row
        done = 0
        for r0 in range(0, self.H, step):
            t0 = time.perf_counter()
            recs, total = self._append(cells_buf, c, 1, (r0, min(self.H, r0 + step)))
            self.seconds += time.perf_counter() - t0
            if total > self.cap:
                raise RuntimeError(f"mir_append: {total} hits in {step} rows of {self.W} pixels")
            if total:
                done += total
                yield recs
        return done


def estimate_records(reader: UgnReader, projector: Projector, samples: int = 64, per: int = 256) -> int:
    """Expected record count from the count kernel (mir_count) on ``samples`` evenly spread slices of cells."""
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


def check_disk(folder: Path, records: int, record_bytes: int = RECORD.itemsize, factor: float = 2.2) -> int:
    """Raise UgviewError unless ``folder`` has room for the entry and the sort runs beside it
    (``factor``: the bytes needed per byte of records; 2.2: runs and the entry coexist at the end)."""
    need = int(records * record_bytes * factor) + (1 << 20)
    free = shutil.disk_usage(folder).free
    if need > free:
        raise UgviewError(f"{folder}: not enough free disk for the MIR intersection file: need about "
                          f"{_fmt_bytes(need)}, {_fmt_bytes(free)} free (use --cache DIR on a bigger disk, "
                          "or a smaller --size)")
    return need


def build_entry(ugn: Path, key: dict[str, Any], path: Path, camera: Camera, runtime: Any, memory: int,
                cancel: Any = None, progress: bool = True, on_progress: Progress = None,
                keep: dict[str, Any] | None = None, fields: Any = None,
                select: tuple[str, int] | None = None) -> dict[str, float]:
    """Project and sort into the cache entry ``path``; returns ``{"project": s, "sort": s}``.

    ``fields``: a :class:`viewer.render.mir_fields.FieldSource` of the same cells; the entry
    then keeps the re-interpolation data of every record (its ``interp`` array), sorted on
    the host. ``select``: the ``(field, step)`` of the ``.ugn`` to project (default: its default
    field at step 0).

    In the gpu variant, when the records fit the device, they are sorted there
    (:mod:`viewer.render.mir_sort`) and ``keep["resident"]`` receives the sorted device buffer
    (and the per-pixel first-record table, or None) for the view to composite from.
    """
    from viewer.render import mir_sort

    t0 = time.perf_counter()
    W, H = key["width"], key["height"]
    chunk_cells = max(256, min(1 << 16, memory // 16 // 64))  # 4 MB of cells at 64M: few launches
    interp = fields is not None
    rec_bytes = (RECORD.itemsize + 4 * INTERP_WORDS) if interp else RECORD.itemsize
    out_records = max(1024, memory // 16 // rec_bytes)
    with UgnReader(ugn, *(select or (None, None))) as r:
        if interp and (fields.n_cells != r.n_cells or fields.n_points >= 1 << 32):
            raise RuntimeError(f"internal error: {ugn} has {r.n_cells} cells, its fields source {fields.n_cells}")
        proj = Projector(runtime, camera, W, H, memory // 16 // rec_bytes, interp=interp)
        expected = estimate_records(r, proj)
        check_disk(path.parent, expected, rec_bytes)
        meta = {"source": str(Path(ugn).resolve()), "n_cells": r.n_cells,
                "bounds": r.meta.get("bounds"), "scalar_range": r.meta.get("scalar_range")}
        if interp:
            meta["fields"] = fields.describe()

        projected_at = [t0]

        def batches() -> Iterator[np.ndarray]:
            done = 0
            with maybe_bar("mir: project" if progress else None, r.n_cells, unit="cell") as pb:
                ids = fields.iter_cells(chunk_cells) if interp else itertools.repeat(None)
                for chunk, chunk_ids in zip(r.iter_chunks(chunk_cells), ids, strict=False):
                    check_cancel(cancel)
                    yield from proj.project(chunk, chunk_ids)
                    done += len(chunk)
                    pb.update(len(chunk))
                    if on_progress:
                        on_progress(done, r.n_cells)
            projected_at[0] = time.perf_counter()

        dev = None
        if not interp and mir_sort.wanted(runtime, expected):
            dev = mir_sort.DeviceRecords.for_expected(runtime, expected)
            source: Iterator[np.ndarray] = batches()
            for batch in source:
                if not dev.append(batch):  # more records than the estimate: the host sorts
                    source = itertools.chain(dev.pieces(out_records), [batch], source)
                    dev = None
                    break
        if dev is not None:
            dev.sort(W * H)
            npx = W * H
            counts = np.zeros(npx, np.int64) if 8 * (npx + 1) <= dev.n * RECORD.itemsize else None
            with EntryWriter(path, key, meta) as w:
                for piece in dev.pieces(out_records):
                    check_cancel(cancel)
                    w.append(piece)
                    if counts is not None:
                        counts += np.bincount(pixel_of(piece["key"]), minlength=npx)
            if keep is not None:
                first = None
                if counts is not None:
                    table = np.zeros(npx + 1, np.uint64)
                    np.cumsum(counts, out=table[1:])
                    first = runtime.buffer(0, host=table)
                keep["resident"] = (dev.buf, first)
                keep["sort"] = "device"
        else:
            if interp or not mir_sort.wanted(runtime, expected):
                # projection runs on a worker thread (its kernels release the GIL) while this thread
                # sorts the runs (NumPy's argsort and take release it too): both cores stay busy
                source = in_background(batches(), PREFETCH)
            ordered = external_sort(source, _sort_key, max(1 << 20, memory // 2), tmpdir=path.parent,
                                    progress="mir: sort" if progress else None, out_records=out_records)
            with EntryWriter(path, key, meta, interp=interp) as w:
                for piece in canonical_ties(ordered):
                    check_cancel(cancel)
                    w.append(piece)
            if keep is not None:
                keep["sort"] = "host"
    end = time.perf_counter()
    return {"project": projected_at[0] - t0, "sort": end - projected_at[0]}


def _rows(recs: np.ndarray) -> np.ndarray:
    """Records as an (n, 5) uint32 view (wide records: (n, 12)): NumPy copies structured records
    field by field, rows as blocks."""
    return np.ascontiguousarray(recs).view(np.uint32).reshape(len(recs), recs.dtype.itemsize // 4)


def _records(rows: np.ndarray) -> np.ndarray:
    from viewer.render.mir_fields import WIDE

    return rows.view(RECORD if rows.shape[1] * 4 == RECORD.itemsize else WIDE).reshape(len(rows))


def _order_ties(recs: np.ndarray) -> np.ndarray:
    """``recs`` (sorted by key) with each run of equal keys ordered by its payload bits."""
    k = recs["key"]
    eq = k[1:] == k[:-1]
    if not eq.any():
        return recs
    tied = np.zeros(len(recs), bool)
    tied[1:] |= eq
    tied[:-1] |= eq
    idx = np.flatnonzero(tied)
    rows = _rows(recs).copy()
    sub = rows[idx]  # columns: key (2), z_back, s_front, s_back (wide: then the interp words)
    cols = tuple(sub[:, c] for c in range(sub.shape[1] - 1, 1, -1))
    rows[idx] = sub[np.lexsort((*cols, k[idx]))]  # the key keeps each run in place
    return _records(rows)


def canonical_ties(pieces: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    """The sorted stream with records of equal key (same pixel and z_front) in a fixed order.

    Projection appends records in whatever order the work items reach their
    atomic counter, and the stable sort keeps that order among equal keys. Two
    cells can give one pixel positive-length segments with the same z_front
    (Blunt Fin 512 x 512: 281 of 6.6 M records), and compositing depends on
    their order, so each such run is ordered by its (z_back, s_front, s_back)
    bits: the entry, and every image, is the same run to run. The last key's
    records of a piece wait for the next piece, so a run never straddles two.
    """
    held: np.ndarray | None = None
    for piece in pieces:
        if not len(piece):
            continue
        k = piece["key"]
        if held is not None:
            j = int(np.searchsorted(k, held["key"][0], side="right"))
            if j:
                held = _records(np.concatenate([_rows(held), _rows(piece[:j])]))
            if j == len(piece):
                continue
            yield _order_ties(held)
            piece, k = piece[j:], k[j:]
        cut = int(np.searchsorted(k, k[-1], side="left"))
        held = _records(_rows(piece[cut:]).copy())  # the sort may reuse the piece's memory
        if cut:
            yield _order_ties(piece[:cut])
    if held is not None:
        yield _order_ties(held)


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
