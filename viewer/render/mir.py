"""MIR, memory-insensitive rendering (Farias & Silva 2001; docs/design.md section 4), on OpenCL.

1. **Project** (``kernels/mir_project.cl``, driven by :mod:`viewer.render.mir_build`):
   the normalized ``.ugn`` file is streamed in chunks of cells; per chunk a
   cheap pass gives every cell its projected hull area (its expected number of
   (cell, pixel) hits), consecutive cells are packed into batches by it, and
   one ray-test pass per batch appends the records (pixel, z_front, z_back,
   s_front, s_back) through an atomic counter. Eye coordinates are computed in
   the kernel from the camera basis as floats, the same way for every vertex,
   so shared faces agree bitwise (``raytet.h`` is watertight). A batch holds at
   most ``memory / 16`` bytes of records; one that overflows is re-run in
   pieces, and a cell with more hits than that (a tetrahedron filling a huge
   image) is written in windows of rows. No record is ever dropped.
2. **Sort**: the batches, projected on a worker thread, feed
   :func:`viewer.preprocess.extsort.external_sort` (the project's one external
   sort; its runs go to disk in the cache folder) on the main thread, keyed by
   the u64 ``pixel << 32 | sortable_f32(z_front)`` that the kernel writes into
   each record, within ``memory / 2``. Records of equal key (two cells giving
   one pixel the same z_front) are then put in a fixed order by their payload,
   so the cache entry and the image are the same run to run although the
   append order is not. The sorted stream is the cache entry
   (:mod:`viewer.render.mir_cache`).
3. **Composite** (``kernels/mir_composite.cl``): one work item per pixel walks
   its segments front to back with the exact integral of ``integrate.h``
   (empty space between segments contributes nothing; early termination at
   opacity 0.999); the image goes to the sink band by band of rows. A band's
   records are read from the entry in pieces of at most ``memory / 8`` bytes;
   a pixel whose segments straddle two pieces continues its ray state.
   :meth:`MirView.composite` re-composites with a new transfer function
   without projecting or sorting; from its second call on it keeps all records
   resident on the device when they fit ``resident_bytes`` (the
   transfer-function editor's path); from then on it keeps every pixel's scalar range and the last
   image, and an edit composites again only the pixels whose range meets the table rows that
   changed (:func:`changed_span`; the same bits as a whole composite). From a mesh of several fields or time
   steps the entry also keeps each segment's vertex ids and barycentric weights
   (:mod:`viewer.render.mir_fields`), and ``composite(tf, field=, step=)``
   composites another field or step from them (``mir_composite_fields``): the
   full render's image of it without projecting or sorting.

**Banded build** (:mod:`viewer.render.mir_band`, the usual case): when the mesh's cells fit a
quarter of the budget and the entry keeps no re-interpolation data, steps 1-3 run band by
band of rows instead: each band's cells (listed nearest first) are projected within the band's
rows, their records put in pixel order by a counting scatter and a per-pixel sort on the device
(the order above, ties included: the entry is byte for byte the same), composited from there and
written to the entry on a writer thread: no external sort, and the entry is not read back to
composite. A row deeper than a band's buffer, or cells beyond the quarter, take the path above.
A streamed composite of an entry the cache memo has verified takes pieces of whole rows without a
per-block CRC: on a CPU device each piece is a read-only map of the file handed to the kernel as it
is (no read, no copy; two pieces mapped at a time), elsewhere it is read straight into a mapped
device buffer while the other piece composites. A view that never goes resident builds only the
streamed kernels (``MIR_STREAMED_ONLY``), and in the cpu variant a work item of
``mir_composite_piece`` composites 8 consecutive pixels from one binary search.

Memory: a 4 MB chunk of cells, up to 3 projection batches of ``memory/16``
(two queued, one being written) plus their device buffer, the sort's
``memory/2``, composite pieces of ``memory/8`` (host and device) and one band
of output (``memory/16``): independent of mesh size and of image size. Device
buffers are allocated once and reused (PoCL does not give freed buffers back
promptly). Measured peak RSS: Blunt Fin x1 vs x8 at 1024 x 1024 differ by
5-35 MB; single tetrahedron at 512 vs 4096 by a few MB (tests/render/test_mir_memory.py).

Speed (benchmarks/results.md, "MIR speed (issue 12, part 6)" and "MIR (Table 2)", PoCL on 2 shared
CPU cores): the banded build renders Blunt Fin 512 x 512 in about 0.6 of the host path's time
(1.4 against 2.1 CPU seconds, interleaved runs on a loaded machine). Before it:
Blunt Fin 512 x 512 renders in about 3 to 4.6 s wall (about 3.2 s of CPU time,
so about 1.6 to 2.3 s on two idle cores) with the former two ray-test passes;
one pass (hull-area packing, atomic append) cut a render's CPU time by about
a quarter (median 3.8 -> 2.9 s, wall 2.4 -> 2.1 s, 9 runs each, same machine); a resident re-composite takes about
0.43 s of CPU time (0.19 to 0.7 s wall), above the 0.1 s target: the exact
segment integral per segment dominates. Since then a ray keeps its transfer-function interval
from segment to segment (no table walk for a segment within it, ``mir_segment``) and the common
small-depth piece is a shorter polynomial (``mir_piece``): a resident re-composite of Blunt Fin
at 880 x 720 (13.1 M segments) takes 0.16 instead of 0.21 CPU seconds on the shared machine.
"""

from __future__ import annotations

import contextlib
import resource
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError, UgviewError
from viewer.model import Camera, TetMesh, TransferFunction
from viewer.progress import maybe_bar
from viewer.render import check_cancel
from viewer.render.cl import opencl
from viewer.render.image import ArraySink, Sink
from viewer.render.mir_build import LOCAL, build_entry, global_size
from viewer.render.mir_cache import (
    INTERP_WORDS,
    RECORD,
    MirEntry,
    cache_folder,
    entry_key,
    entry_path,
    find_entry,
    pixel_of,
    prepare_ugn,
    prune_entries,
    ugn_fingerprint,
)
from viewer.render.stats import RenderStats

DEFAULT_MEMORY = 64 << 20
DEFAULT_RESIDENT = 512 << 20
Progress = Callable[[int, int], None] | None

def check_size(width: int, height: int) -> None:
    if int(width) <= 0 or int(height) <= 0:
        raise UgviewError(f"image size must be positive, got {width}x{height}")
    if int(width) * int(height) >= 1 << 32:
        raise UgviewError(f"image {width}x{height} has too many pixels for 32-bit pixel ids")


PIECE_RUN = 8  # mir_composite_piece's pixels a work item in the cpu variant
LAST_IMAGE_BYTES = 64 << 20  # the edit shortcut keeps the last image (16 bytes a pixel) up to this size


def changed_span(old: np.ndarray, new: np.ndarray) -> tuple[float, float] | None:
    """The scalar interval outside which two transfer-function tables (``TransferFunction.table()``)
    read the same rows: from the last row below the lowest changed one to the first above the
    highest (rows in one table only, or different, are changed), infinite where none; None when the
    tables are the same.

    Examples
    --------
    >>> t = np.zeros((4, 8), np.float32); t[:, 0] = [0, 1, 2, 3]
    >>> u = t.copy(); u[2, 4] = 0.5
    >>> changed_span(t, u), changed_span(t, t)
    ((1.0, 3.0), None)
    """
    a = {r.tobytes(): float(r[0]) for r in np.asarray(old, np.float32)}
    b = {r.tobytes(): float(r[0]) for r in np.asarray(new, np.float32)}
    changed = [v for k, v in a.items() if k not in b] + [v for k, v in b.items() if k not in a]
    if not changed:
        return None
    cmin, cmax = min(changed), max(changed)
    s = sorted(set(a.values()) | set(b.values()))
    below = [x for x in s if x < cmin]
    above = [x for x in s if x > cmax]
    return (below[-1] if below else -np.inf), (above[0] if above else np.inf)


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
                 resident_bytes: int = DEFAULT_RESIDENT, fields_source: Any = None) -> None:
        from viewer.render.cl import get_runtime

        self.entry = entry if isinstance(entry, MirEntry) else MirEntry(entry)
        # where another field's or step's vertex values come from (mir_fields.FieldSource): given
        # (a mesh in memory), else opened from the entry's meta when first needed
        self._fields_source = fields_source
        self._values: tuple[tuple[str, int], Any] | None = None  # (field, step), device buffer or None
        self._aux_resident: Any = None
        self._trusted: bool | None = None  # verified whole in its present state (cache memo): no CRC per read
        self.rt = runtime or get_runtime()
        self.memory, self.resident_bytes = int(memory), int(resident_bytes)
        self.values_bytes = max(1 << 20, self.memory // 4)  # vertex values held at once, else gathered in chunks
        self.width, self.height = self.entry.width, self.entry.height
        self.camera = self.entry.camera
        self.image: np.ndarray | None = None
        self._resident: Any = None
        # the edit shortcut (resident records with the first table, own field): every pixel's scalar
        # range (lo, hi) over its segments, and the table and image of the last whole composite
        self._ranges: tuple[np.ndarray, np.ndarray] | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._bufs: dict[str, Any] = {}
        self._calls = 0
        self._streamed_only: bool | None = None  # _defines(), decided once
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
            # four bands or more: a stale re-composite stops at the next band (cancel), and a window
            # shows the new image band by band
            return max(1, min(self.height, (64 << 20) // (16 * self.width), max(64, -(-self.height // 4))))
        return max(1, min(self.height, (self.memory // 16) // (16 * self.width)))

    def _fits_device(self) -> bool:
        dev = self.rt.device
        n = self.entry.nbytes
        return 0 < n <= min(self.resident_bytes, dev.max_mem_alloc_size, dev.global_mem_size // 2)

    def _make_resident(self) -> None:
        """Upload the records, and every pixel's first record (so a composite needs no search)."""
        cl = opencl()
        # a verified entry on a CPU device is read straight into the buffer, mapped (its memory is
        # the process's): no CRC per block, no copies (x8 at 880 x 720, 510 MB: 1.36 -> about 0.5 s)
        mapped = self.rt.is_cpu and self._is_trusted()
        flags = cl.mem_flags.READ_ONLY | (cl.mem_flags.ALLOC_HOST_PTR if mapped else 0)
        buf = self.rt.buffer(self.entry.nbytes, flags)
        step = max(1, (8 << 20) // RECORD.itemsize)
        npx = self.width * self.height
        # the offsets table (8 bytes a pixel) only where it is no bigger than the records themselves:
        # a small mesh in a huge image keeps the binary search instead
        counts = np.zeros(npx, np.int64) if 8 * (npx + 1) <= self.entry.nbytes else None
        keep = counts is not None and 16 * npx <= LAST_IMAGE_BYTES
        lo = np.full(npx, np.inf, np.float32) if keep else None
        hi = np.full(npx, -np.inf, np.float32) if keep else None
        for s in range(0, self.entry.n_records, step):
            e = min(self.entry.n_records, s + step)
            if mapped:
                recs, _ = cl.enqueue_map_buffer(self.rt.queue, buf, cl.map_flags.WRITE_INVALIDATE_REGION,
                                                s * RECORD.itemsize, (e - s,), RECORD, is_blocking=True)
                try:
                    self.entry.read_into(s, e, recs)
                except BaseException:
                    recs.base.release(self.rt.queue)
                    raise
            else:
                recs = self.entry.read(s, e)
            if counts is not None:
                pix = pixel_of(recs["key"])
                counts += np.bincount(pix, minlength=npx)
                if lo is not None and hi is not None and len(recs):
                    # each pixel's scalar range (records in pixel order: one reduceat a chunk; NaN stays)
                    at = np.flatnonzero(np.r_[True, pix[1:] != pix[:-1]])
                    pu = pix[at]
                    lo[pu] = np.minimum(lo[pu], np.minimum.reduceat(np.minimum(recs["sf"], recs["sb"]), at))
                    hi[pu] = np.maximum(hi[pu], np.maximum.reduceat(np.maximum(recs["sf"], recs["sb"]), at))
            if mapped:
                recs.base.release(self.rt.queue)
                self.rt.counters.bytes_to_device += (e - s) * RECORD.itemsize
            else:
                self.rt.write(buf, recs, dst_offset=s * RECORD.itemsize)
            del recs
        self._first = None
        if counts is not None:
            first = np.zeros(npx + 1, np.uint64)
            np.cumsum(counts, out=first[1:])
            self._first = self.rt.buffer(0, cl.mem_flags.READ_ONLY, host=first)
        self.rt.queue.finish()
        self._resident = buf
        self._ranges = (lo, hi) if lo is not None and hi is not None else None

    def _aux_bytes(self) -> int:
        return self.entry.n_records * 4 * INTERP_WORDS

    def _make_aux_resident(self) -> None:
        """Upload the re-interpolation rows too (for composites of other fields and steps)."""
        cl = opencl()
        buf = self.rt.buffer(self._aux_bytes(), cl.mem_flags.READ_ONLY)
        step = max(1, (8 << 20) // (4 * INTERP_WORDS))
        for s in range(0, self.entry.n_records, step):
            self.rt.write(buf, self.entry.read_interp(s, s + step), dst_offset=s * 4 * INTERP_WORDS)
        self.rt.queue.finish()
        self._aux_resident = buf

    # ------------------------------------------------------------ fields and steps
    @property
    def fields(self) -> list[str]:
        """The fields this view re-composites (its mesh's; [] when the entry cannot)."""
        return list(self.entry.fields.get("names") or [])

    @property
    def times(self) -> list[float]:
        """The time of every step this view re-composites ([] for one step)."""
        return [float(t) for t in self.entry.fields.get("times") or []]

    @property
    def field(self) -> str | None:
        """The field (and :attr:`step`) of the entry's own scalars."""
        return self.entry.fields.get("field") if self.entry.has_interp else None

    @property
    def step(self) -> int:
        return int(self.entry.fields.get("step") or 0)

    def _source(self) -> Any:
        from viewer.render.mir_fields import FieldSource

        if self._fields_source is not None:
            return self._fields_source
        f = self.entry.fields
        path = f.get("path")
        if not path:
            raise UgviewError(f"{self.path}: its mesh was in memory; render the mesh again to composite another "
                              "field or step")
        if not Path(path).is_file():
            raise UgviewError(f"{self.path}: its mesh {path} is gone; render it again")
        src = FieldSource(Path(path), field=str(f.get("field")), step=int(f.get("step") or 0))
        if src.content_hash != f.get("content_hash") or src.n_points != f.get("n_points"):
            raise UgviewError(f"{self.path}: stale cache entry: its mesh {path} has changed since; render it again")
        self._fields_source = src
        return src

    def selection(self, field: str | None = None, step: int | None = None,
                  time: float | None = None) -> tuple[str, int] | None:
        """The checked ``(field, step)`` a composite of these arguments shows, or None for the entry's own."""
        from viewer.render.mir_fields import check_selection

        if field is None and step is None and time is None:
            return None
        if not self.entry.has_interp:
            raise UgviewError(f"{self.path}: this cache entry keeps no re-interpolation data (it was rendered "
                              "without --keep-fields, from a mesh of one field and one step, or by an older "
                              "ugview); render the .ugm of several fields or steps again with --method mir "
                              "--keep-fields to composite another field or step")
        sel = check_selection(self.entry.fields, field, step, time, str(self.path))
        return None if sel == (self.field, self.step) else sel

    def _values_table(self, sel: tuple[str, int]) -> Any:
        """The device buffer of the selection's vertex values, or None where they do not fit a
        quarter of the budget (then gathered on the host in chunks of vertices)."""
        if self._values is not None and self._values[0] == sel:
            return self._values[1]
        src = self._source()
        buf = None
        if 4 * src.n_points <= self.values_bytes:
            vals = np.empty(max(1, src.n_points), np.float32)
            chunk = 1 << 20
            for v0 in range(0, src.n_points, chunk):
                vals[v0:v0 + chunk] = src.values(sel[0], sel[1], v0, min(src.n_points, v0 + chunk))
            buf = self.rt.buffer(vals.nbytes, opencl().mem_flags.READ_ONLY, host=vals)
        self._values = (sel, buf)
        return buf

    def _blocks(self, name: str, start: int, stop: int) -> tuple[np.ndarray, int]:
        """Rows ``[start, stop)`` of the entry's array ``name`` as the whole 1 MiB blocks holding them
        (u8, read once, not copied again) and the rows' byte offset in them; every block's CRC is
        checked unless the entry was verified whole in its present state (the cache's memo)."""
        from viewer.render.mir_cache import _memo_get, key_digest

        r = self.entry._r
        a = r.arrays[name]
        row = RECORD.itemsize if name == "records" else 4 * INTERP_WORDS
        bb = int(a["block_bytes"])
        b0, b1 = start * row // bb, -(-(stop * row) // bb)
        raw = r.read_raw(int(a["offset"]) + b0 * bb, min(b1 * bb, int(a["nbytes"])) - b0 * bb)
        if self._trusted is None:
            self._trusted = _memo_get(self.path.parent, self.path) == "mir:" + key_digest(self.entry.key)
        if not self._trusted:
            import zlib

            mv = memoryview(raw)
            for k in range(b0, b1):
                if zlib.crc32(mv[(k - b0) * bb:(k - b0 + 1) * bb]) != a["crc32"][k]:
                    raise FormatError(self.path, f"checksum mismatch in array {name!r} block {k} (corrupt file)")
        return np.frombuffer(raw, np.uint8), start * row - b0 * bb

    def _regathered(self, recs: np.ndarray, aux: np.ndarray, sel: tuple[str, int]) -> np.ndarray:
        """``recs`` with the scalars of ``sel``, gathered on the host vertex chunk by vertex chunk
        (the vertex values larger than the budget allows at once)."""
        from viewer.render.mir_fields import gather

        src = self._source()
        chunk = max(1 << 16, self.memory // 8 // 4)
        out = (np.zeros(len(recs), np.float32), np.zeros(len(recs), np.float32))
        lo, hi = int(aux[:, :4].min()), int(aux[:, :4].max()) + 1
        for v0 in range(lo, hi, chunk):
            gather(aux, src.values(sel[0], sel[1], v0, min(hi, v0 + chunk)), v0, out)
        recs = recs.copy()
        recs["sf"], recs["sb"] = out
        return recs

    def adopt(self, records: Any, first: Any = None) -> None:
        """Composite from ``records``, this entry's records already sorted on the device (the device
        sort of :mod:`viewer.render.mir_sort`), with ``first`` the per-pixel first-record table or
        None: nothing is uploaded again."""
        self._resident, self._first = records, first

    def _launch(self, rec_buf: Any, n: int, pix0: int, npix: int, tf_buf: Any, ntf: int, state: Any,
                sbase: int = 0) -> None:
        k = self.rt.kernel("mir_composite", "mir_composite", self._defines())
        with self.rt.launch_lock:
            self.rt.launch(k, global_size(npix), (LOCAL,), rec_buf, np.uint64(n), np.uint32(pix0), np.int32(npix),
                           np.int32(self.width), np.int32(self.height), self._cam4.view(opencl().cltypes.float4)[0],
                           tf_buf, np.int32(ntf), state, np.int32(sbase))

    @property
    def _run(self) -> np.int32:
        """Pixels a work item of ``mir_composite_piece`` composites in turn: 8 in the cpu variant
        (one binary search for 8 pixels' records: about a fifth of the kernel's CPU less at 512 x 512),
        1 on GPUs (a work item a pixel)."""
        return np.int32(PIECE_RUN if self.rt.serial else 1)

    def _piece_size(self, npix: int) -> tuple[int]:
        return global_size(-(-npix // int(self._run)))

    def _defines(self) -> dict[str, object] | None:
        """The defines of the streamed kernels' program: for a view that never goes resident (the
        composite command, the distributed ranks) the program of those kernels alone
        (``MIR_STREAMED_ONLY``: about 13 of PoCL's 75-80 CPU ms of building it from its cache
        less), unless this runtime has built the whole program already (a render's)."""
        if self._streamed_only is None:
            self._streamed_only = self.resident_bytes <= 0 and not self.rt.built("mir_composite")
        return {"MIR_STREAMED_ONLY": 1} if self._streamed_only else None

    def _buffer(self, name: str, nbytes: int) -> Any:
        """A device buffer kept for reuse (PoCL does not hand freed buffers back promptly)."""
        b = self._bufs.get(name)
        if b is None or b.size < nbytes:
            b = self._bufs[name] = self.rt.buffer(max(64, nbytes))
        return b

    def _is_trusted(self) -> bool:
        """The entry was verified whole in its present state (the cache's memo): no CRC per read."""
        from viewer.render.mir_cache import _memo_get, key_digest

        if self._trusted is None:
            self._trusted = _memo_get(self.path.parent, self.path) == "mir:" + key_digest(self.entry.key)
        return self._trusted

    def _piece_buffers(self, records: int) -> list[Any]:
        """Two device buffers of ``records`` records the host can map (ALLOC_HOST_PTR: the CPU
        device's own memory, no copy), kept for reuse."""
        bufs = self._bufs.get("pieces")
        if bufs is None or bufs[0].size < records * RECORD.itemsize:
            mf = opencl().mem_flags
            bufs = self._bufs["pieces"] = [self.rt.buffer(records * RECORD.itemsize, mf.READ_ONLY | mf.ALLOC_HOST_PTR)
                                           for _ in range(2)]
        return bufs

    def _band_streamed(self, r0: int, r1: int, tf_buf: Any, ntf: int) -> np.ndarray | None:
        """:meth:`_band` streamed from a trusted entry in pieces of whole rows; None where a row's
        records outgrow a piece (then :meth:`_band` pieces them). On a CPU device each piece is a
        window of the file mapped read-only and handed to the kernel as it is (the device's memory is
        the process's: no read, no copy); elsewhere it is read straight into a mapped device buffer
        while the other piece composites."""
        W, ro = self.width, self.entry.row_offsets
        piece = max(1024, self.memory // 8 // RECORD.itemsize)
        if int(np.diff(ro[r0:r1 + 1]).max(initial=0)) > piece:
            return None
        if self.rt.is_cpu:
            return self._band_file_mapped(r0, r1, tf_buf, ntf, piece)
        cl = opencl()
        npix = (r1 - r0) * W
        rgba = self._buffer("rgba", 16 * npix)
        bufs = self._piece_buffers(min(piece, max(1, int(ro[r1] - ro[r0]))))
        cap = bufs[0].size // RECORD.itemsize
        k = self.rt.kernel("mir_composite", "mir_composite_piece", self._defines())
        cam = self._cam4.view(cl.cltypes.float4)[0]
        q = self.rt.copy_queue  # maps and unmaps beside the kernels of the main queue
        done: list[Any] = [None, None]
        a, slot = r0, 0
        while a < r1:
            b = min(r1, max(a + 1, int(np.searchsorted(ro, ro[a] + cap, side="right")) - 1))
            s, e = int(ro[a]), int(ro[b])
            wait = []
            if e > s:
                arr, _ = cl.enqueue_map_buffer(q, bufs[slot], cl.map_flags.WRITE_INVALIDATE_REGION, 0, (e - s,),
                                               RECORD, wait_for=[done[slot]] if done[slot] is not None else None,
                                               is_blocking=True)
                try:
                    self.entry.read_into(s, e, arr)
                finally:
                    wait = [arr.base.release(q)]
                    del arr
                q.flush()
                self.rt.counters.bytes_to_device += (e - s) * RECORD.itemsize
            with self.rt.launch_lock:
                done[slot] = self.rt.launch(k, self._piece_size((b - a) * W), (LOCAL,), bufs[slot], np.uint32(0),
                                            np.uint64(e - s), np.uint32(a * W), np.int32((b - a) * W), np.int32(W),
                                            np.int32(self.height), cam, tf_buf, np.int32(ntf), rgba,
                                            np.int32((a - r0) * W), self._run, wait_for=wait or None)
            self.rt.queue.flush()
            a, slot = b, slot ^ 1
        img = np.empty((r1 - r0, W, 4), np.float32)
        self.rt.read(img, rgba)
        return img

    def _band_file_mapped(self, r0: int, r1: int, tf_buf: Any, ntf: int, piece: int) -> np.ndarray:
        """:meth:`_band_streamed` on a CPU device: every piece of at most ``piece`` records of whole
        rows is a read-only map of the entry's bytes (page-aligned: the kernel skips to the records)
        wrapped as a device buffer (``USE_HOST_PTR``), unmapped once its kernel is done: two pieces of
        at most ``memory / 8`` bytes of the file are mapped at a time, one composited while the
        next is queued."""
        import mmap

        cl = opencl()
        W, ro = self.width, self.entry.row_offsets
        npix = (r1 - r0) * W
        rgba = self._buffer("rgba", 16 * npix)
        k = self.rt.kernel("mir_composite", "mir_composite_piece", self._defines())
        cam = self._cam4.view(cl.cltypes.float4)[0]
        fd, base = self.entry.records_location()
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR
        held: list[Any] = []  # (map, buffer, event) of the pieces queued: two at most
        try:
            a = r0
            while a < r1:
                b = min(r1, max(a + 1, int(np.searchsorted(ro, ro[a] + piece, side="right")) - 1))
                s, e = int(ro[a]), int(ro[b])
                if e > s:
                    if len(held) == 2:  # the older piece's kernel done: its map goes
                        _, old, ev = held.pop(0)
                        ev.wait()
                        old.release()
                    lo, hi = base + s * RECORD.itemsize, base + e * RECORD.itemsize
                    at = lo - lo % mmap.ALLOCATIONGRANULARITY
                    m = mmap.mmap(fd, hi - at, access=mmap.ACCESS_READ, offset=at)
                    buf = cl.Buffer(self.rt.context, flags, hostbuf=np.frombuffer(m, np.uint8))
                    with self.rt.launch_lock:
                        ev = self.rt.launch(k, self._piece_size((b - a) * W), (LOCAL,), buf, np.uint32(lo - at),
                                            np.uint64(e - s), np.uint32(a * W), np.int32((b - a) * W), np.int32(W),
                                            np.int32(self.height), cam, tf_buf, np.int32(ntf), rgba,
                                            np.int32((a - r0) * W), self._run)
                    held.append((m, buf, ev))
                    self.rt.queue.flush()
                else:  # rows without segments: clear
                    with self.rt.launch_lock:
                        self.rt.launch(k, self._piece_size((b - a) * W), (LOCAL,), rgba, np.uint32(0), np.uint64(0),
                                       np.uint32(a * W), np.int32((b - a) * W), np.int32(W), np.int32(self.height),
                                       cam, tf_buf, np.int32(ntf), rgba, np.int32((a - r0) * W), self._run)
                a = b
            img = np.empty((r1 - r0, W, 4), np.float32)
            self.rt.read(img, rgba)
        finally:
            self.rt.queue.finish()  # no kernel still reads a map that goes away
            for _, buf, _ in held:
                buf.release()
            held.clear()
        return img

    def _band_resident(self, r0: int, r1: int, tf_buf: Any, ntf: int) -> np.ndarray:
        """:meth:`_band` from the resident records: the kernel starts every ray clear and writes the
        band's (rgb, 1 - T) itself, read straight into the image (no ray state uploaded, no pass
        over it here: 10 MB of copies less a re-composite at 880 x 720)."""
        img, done = self._band_resident_queue(r0, r1, tf_buf, ntf)
        done.wait()
        return img

    def _band_resident_queue(self, r0: int, r1: int, tf_buf: Any, ntf: int) -> tuple[np.ndarray, Any]:
        """:meth:`_band_resident` queued: the image and the event of its read (the queue is in order,
        so a band queued next writes the shared output buffer only after this read)."""
        W = self.width
        npix = (r1 - r0) * W
        if int(self.entry.row_offsets[r1]) == int(self.entry.row_offsets[r0]):
            # no segments: clear (rgb 0, alpha 0)
            return np.zeros((r1 - r0, W, 4), np.float32), opencl().enqueue_marker(self.rt.queue)
        img = np.empty((r1 - r0, W, 4), np.float32)
        rgba = self._buffer("rgba", img.nbytes)
        cam = self._cam4.view(opencl().cltypes.float4)[0]
        with self.rt.launch_lock:
            if self._first is None:  # each pixel's first record by binary search
                k = self.rt.kernel("mir_composite", "mir_composite_piece")
                self.rt.launch(k, self._piece_size(npix), (LOCAL,), self._resident, np.uint32(0),
                               np.uint64(self.entry.n_records),
                               np.uint32(r0 * W), np.int32(npix), np.int32(W), np.int32(self.height), cam, tf_buf,
                               np.int32(ntf), rgba, np.int32(0), self._run)
            else:
                k = self.rt.kernel("mir_composite", "mir_composite_resident_rgba")
                self.rt.launch(k, global_size(npix), (LOCAL,), self._resident, self._first, np.uint32(r0 * W),
                               np.int32(npix), np.int32(W), np.int32(self.height), cam, tf_buf, np.int32(ntf), rgba)
        done = self.rt.read(img, rgba, is_blocking=False)
        self.rt.queue.flush()
        return img, done

    def _band_edit(self, r0: int, r1: int, tf_buf: Any, ntf: int, redo: np.ndarray, last: np.ndarray) -> np.ndarray:
        """The band of an edit: the last image's (``last``), with the pixels ``redo`` (True: their
        segments' scalars meet the changed part of the table) composited again."""
        W = self.width
        img = last[r0:r1].copy()
        idx = np.flatnonzero(redo[r0 * W:r1 * W]).astype(np.uint32)
        if idx.size:
            lst = self._buffer("redo", idx.nbytes)
            self.rt.write(lst, idx)
            rgba = self._buffer("rgba", 16 * idx.size)
            k = self.rt.kernel("mir_composite", "mir_composite_list")
            with self.rt.launch_lock:
                self.rt.launch(k, global_size(idx.size), (LOCAL,), self._resident, self._first, np.uint32(r0 * W),
                               lst, np.int32(idx.size), np.int32(W), np.int32(self.height),
                               self._cam4.view(opencl().cltypes.float4)[0], tf_buf, np.int32(ntf), rgba)
            vals = np.empty((idx.size, 4), np.float32)
            self.rt.read(vals, rgba)
            img.reshape(-1, 4)[idx] = vals
        return img

    def _redo(self, table: np.ndarray) -> np.ndarray | None:
        """The pixels a composite with ``table`` must compute again after the last whole one (None:
        all of them). A pixel's rays read only the table rows from the last at or below its lowest
        scalar to the first above its highest; one whose range misses every changed row (with the
        unchanged rows around them) gets the same bits as before (the kernel's result does not depend
        on where its table walk starts). The same function: no pixel."""
        if self._last is None or self._ranges is None or self._first is None:
            return None
        span = changed_span(self._last[0], table)
        lo, hi = self._ranges
        if span is None:
            return np.zeros(lo.shape, bool)
        return ~((hi < span[0]) | (lo > span[1]))  # NaN ranges: redone

    def _band(self, r0: int, r1: int, tf_buf: Any, ntf: int, sel: tuple[str, int] | None = None) -> np.ndarray:
        W = self.width
        if sel is not None:
            return self._band_fields(r0, r1, tf_buf, ntf, sel)
        if self._resident is not None:
            return self._band_resident(r0, r1, tf_buf, ntf)
        if self._is_trusted():
            img = self._band_streamed(r0, r1, tf_buf, ntf)
            if img is not None:
                return img
        npix = (r1 - r0) * W
        st = np.zeros((npix, 4), np.float32)
        st[:, 3] = 1.0
        a, b = int(self.entry.row_offsets[r0]), int(self.entry.row_offsets[r1])
        if b > a:
            state = self._buffer("state", st.nbytes)
            self.rt.write(state, st)
            piece = max(1024, self.memory // 8 // RECORD.itemsize)
            rb = self._buffer("records", min(b - a, piece) * RECORD.itemsize)
            for s in range(a, b, piece):
                recs = self.entry.read(s, min(b, s + piece))
                self.rt.write(rb, recs)
                # only the pixels this piece holds segments of (records are in pixel order)
                p0, p1 = (int(x) for x in pixel_of(recs["key"][[0, -1]]))
                self._launch(rb, len(recs), p0, p1 - p0 + 1, tf_buf, ntf, state, p0 - r0 * W)
            self.rt.read(st, state)
        st[:, 3] = 1.0 - st[:, 3]
        return st.reshape(r1 - r0, W, 4)

    def _band_fields(self, r0: int, r1: int, tf_buf: Any, ntf: int, sel: tuple[str, int]) -> np.ndarray:
        """:meth:`_band` of another field or step: the scalars re-interpolated from the interp rows."""
        W = self.width
        npix = (r1 - r0) * W
        st = np.zeros((npix, 4), np.float32)
        st[:, 3] = 1.0
        a, b = int(self.entry.row_offsets[r0]), int(self.entry.row_offsets[r1])
        vals = self._values_table(sel)
        cam = self._cam4.view(opencl().cltypes.float4)[0]
        if b > a:
            state = self._buffer("state", st.nbytes)
            self.rt.write(state, st)
            if vals is not None and self._resident is not None and self._aux_resident is not None:
                if self._first is None:
                    k = self.rt.kernel("mir_composite", "mir_composite_fields")
                    args = [self._resident, self._aux_resident, np.uint64(self.entry.n_records), np.uint32(r0 * W),
                            np.int32(npix), np.int32(W), np.int32(self.height), cam, tf_buf, np.int32(ntf), state,
                            np.int32(0), vals, np.uint32(0), np.uint32(0)]
                else:
                    k = self.rt.kernel("mir_composite", "mir_composite_fields_resident")
                    args = [self._resident, self._aux_resident, self._first, np.uint32(r0 * W), np.int32(npix),
                            np.int32(W), np.int32(self.height), cam, tf_buf, np.int32(ntf), state, vals]
                with self.rt.launch_lock:
                    self.rt.launch(k, global_size(npix), (LOCAL,), *args)
            else:
                # pieces of records and their interp rows: memory / 8 in all
                piece = max(1024, self.memory // 8 // (RECORD.itemsize + 4 * INTERP_WORDS))
                n0 = min(b - a, piece)
                slack = 2 * (1 << 20) + 64  # whole blocks: up to one more at each end
                rb = self._buffer("records", n0 * RECORD.itemsize + slack)
                ab = self._buffer("interp", n0 * 4 * INTERP_WORDS + slack)
                for s in range(a, b, piece):
                    e = min(b, s + piece)
                    if vals is None:  # vertex values beyond the budget: gathered here, then composited
                        recs, aux = self.entry.read(s, e), self.entry.read_interp(s, e)
                        p0, p1 = (int(x) for x in pixel_of(recs["key"][[0, -1]]))
                        self.rt.write(rb, self._regathered(recs, aux, sel))
                        self._launch(rb, len(recs), p0, p1 - p0 + 1, tf_buf, ntf, state, p0 - r0 * W)
                        continue
                    # the file's blocks as they are (checked once, no copy) and where the rows start in them
                    raw_r, off_r = self._blocks("records", s, e)
                    raw_a, off_a = self._blocks("interp", s, e)
                    keys = raw_r[off_r:off_r + (e - s) * RECORD.itemsize].view(RECORD)["key"][[0, -1]]
                    p0, p1 = (int(x) for x in pixel_of(keys))
                    self.rt.write(rb, raw_r)
                    self.rt.write(ab, raw_a)
                    k = self.rt.kernel("mir_composite", "mir_composite_fields")
                    with self.rt.launch_lock:
                        self.rt.launch(k, global_size(p1 - p0 + 1), (LOCAL,), rb, ab, np.uint64(e - s),
                                       np.uint32(p0), np.int32(p1 - p0 + 1), np.int32(W), np.int32(self.height),
                                       cam, tf_buf, np.int32(ntf), state, np.int32(p0 - r0 * W), vals,
                                       np.uint32(off_r), np.uint32(off_a))
            self.rt.read(st, state)
        st[:, 3] = 1.0 - st[:, 3]
        return st.reshape(r1 - r0, W, 4)

    def composite(self, tf: TransferFunction, sink: Sink | None = None, *, cancel: Any = None,
                  on_progress: Progress = None, progress: bool = False,
                  stats: RenderStats | dict | None = None, field: str | None = None, step: int | None = None,
                  time: float | None = None) -> np.ndarray | None:
        """Composite the cached segments with ``tf``; the (h, w, 4) array, or None with a sink.

        ``field`` and ``step`` (or ``time``: the nearest step) composite another field or time
        step of the same mesh (the entry's :attr:`fields` and :attr:`times`) from the entry's
        re-interpolation data, without projecting: the image of a full render of that field
        and step. Thread-safe (calls on one view are serialized). ``on_progress(rows_done, height)``.
        """
        with self._lock:
            return self._composite(tf, sink, cancel, on_progress, progress, stats, self.selection(field, step, time))

    def _composite(self, tf: TransferFunction, sink: Sink | None, cancel: Any, on_progress: Progress,
                   progress: bool, stats: RenderStats | dict | None,
                   sel: tuple[str, int] | None = None) -> np.ndarray | None:
        from viewer.render.cl import note_device

        t0 = time.perf_counter()
        snap = self.rt.counters.snapshot()
        self._calls += 1
        if self._resident is None and self._calls >= 2 and self._fits_device():
            self._make_resident()
        if (sel is not None and self._resident is not None and self._aux_resident is None and self._calls >= 2
                and 0 < self.entry.nbytes + self._aux_bytes() <= self.resident_bytes):
            self._make_aux_resident()
        table = np.ascontiguousarray(tf.table())
        tf_buf = self.rt.resident("tf", table)
        out = sink if sink is not None else ArraySink(self.width, self.height)
        rows = self._band_rows()
        redo = self._redo(table) if sel is None else None
        last, self._last = self._last, None  # kept again only when this composite is whole
        keep = (np.empty((self.height, self.width, 4), np.float32)
                if sel is None and self._ranges is not None and self._first is not None else None)
        composited = 0  # pixels composited (an edit's shortcut redoes only those its change can reach)
        try:
            with maybe_bar("mir: composite" if progress else None, self.height, unit="row") as pb:
                def edited(r0: int, r1: int) -> int | None:
                    """The pixels of the band the edit's shortcut composites again; None: the band
                    is composited whole (no shortcut, or the edit changes most of it: a list of
                    most pixels costs more)."""
                    if redo is None or last is None:
                        return None
                    n = int(np.count_nonzero(redo[r0 * self.width:r1 * self.width]))
                    return n if 2 * n <= (r1 - r0) * self.width else None

                ahead: tuple[int, np.ndarray, Any] | None = None  # the next band, queued
                for r0 in range(0, self.height, rows):
                    check_cancel(cancel)
                    r1 = min(self.height, r0 + rows)
                    n_redo = edited(r0, r1)
                    if n_redo is not None and redo is not None and last is not None:
                        band = self._band_edit(r0, r1, tf_buf, len(table), redo, last[1])
                        composited += n_redo
                    elif ahead is not None and ahead[0] == r0:
                        ahead[2].wait()
                        band = ahead[1]
                        composited += (r1 - r0) * self.width
                    else:
                        band = self._band(r0, r1, tf_buf, len(table), sel)
                        composited += (r1 - r0) * self.width
                    ahead = None
                    n1 = min(self.height, r1 + rows)
                    if r1 < self.height and sel is None and self._resident is not None and edited(r1, n1) is None:
                        # the next whole band's kernel runs while this one goes to the sink
                        ahead = (r1, *self._band_resident_queue(r1, n1, tf_buf, len(table)))
                    if keep is not None:
                        keep[r0:r1] = band
                    out.put(0, r0, band)
                    pb.update(r1 - r0)
                    if on_progress:
                        on_progress(r1, self.height)
            out.close()
        except BaseException:
            out.abort()
            raise
        if keep is not None:
            self._last = (table, keep)
        if stats is not None:
            st = RenderStats.of(stats)
            st.composite = time.perf_counter() - t0
            st.resident = self._resident is not None
            st["composited_pixels"] = composited
            note_device(st, self.rt, snap, LOCAL)
        if sink is None:
            self.image = out.array  # type: ignore[attr-defined]
            return self.image
        return None

    def close(self) -> None:
        self._resident = self._first = self._aux_resident = self._values = None
        self._ranges = self._last = None
        self._bufs.clear()
        self.entry.close()

    def __enter__(self) -> MirView:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------ render
def _render_banded(ugn: Path, key: dict[str, Any], path: Path, camera: Camera, tf: TransferFunction, rt: Any,
                   memory: int, sink: Sink | None, cancel: Any, progress: bool, on_progress: Progress,
                   keep: dict[str, Any], interp: bool,
                   select: tuple[str, int] | None) -> tuple[dict[str, float], np.ndarray | None] | None:
    """The banded build (:mod:`viewer.render.mir_band`) where it applies: its phases and image (None
    with a sink); None where the host path renders (nothing written then)."""
    from viewer.io.ugn import UgnReader
    from viewer.render import mir_band

    if interp:
        return None
    with UgnReader(ugn) as r:
        n_cells = r.n_cells
    if not mir_band.usable(n_cells, memory, interp):
        return None
    out = sink if sink is not None else ArraySink(int(key["width"]), int(key["height"]))
    info: dict[str, Any] = {}
    try:
        phases = mir_band.build_banded(ugn, key, path, camera, tf, rt, memory, out, cancel, progress, on_progress,
                                       info, select)
        out.close()
    except mir_band.TooDeep:
        out.abort()
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    except BaseException:
        out.abort()
        raise
    keep["sort"] = "band"
    keep["band_splits"] = info.get("band_splits", 0)
    keep["band_grown"] = info.get("band_grown", 0)
    return phases, (out.array if sink is None else None)  # type: ignore[attr-defined]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _ugn_selection(ugn: Path, field: str | None, step: int | None) -> tuple[str, int] | None:
    """``(field, step)`` of the normalized file to project, checked; None for its default."""
    if field is None and step is None:
        return None
    from viewer.io.ugn import UgnReader

    with UgnReader(ugn, field, step) as r:
        sel = r.selection
        return None if sel == (r.fields[0], 0) else sel


def render_mir(source: str | Path | TetMesh, camera: Camera, tf: TransferFunction, width: int, height: int,
               *, memory: int = DEFAULT_MEMORY, cache_dir: str | Path | None = None, sink: Sink | None = None,
               stats: RenderStats | dict | None = None, cancel: Any = None, on_progress: Progress = None,
               runtime: Any = None, progress: bool = False,
               resident_bytes: int = DEFAULT_RESIDENT, fields: Any = "auto", field: str | None = None,
               step: int | None = None) -> MirView:
    """Render with MIR; the returned :class:`MirView` re-composites (``.image``: the array when no sink).

    ``source`` is a ``.ugn`` path, or a ``.ugm`` / importable mesh path (or a TetMesh),
    which is normalized into the cache first. The sorted intersection file is
    reused when the cache holds one for the same mesh content, camera and size.
    ``on_progress(done, total)`` counts cells while projecting (called from the
    projection worker thread), then rows while compositing; in the banded build
    (:mod:`viewer.render.mir_band`) rows done, from this thread. ``stats`` gets
    ``seconds``, ``phases`` {project, sort, composite}, ``segments``, ``peak_rss_mb``,
    ``disk_bytes``, ``device``, ``cache_entry``, ``cache_hit`` (the entry was there),
    ``build_seconds`` (normalizing the mesh into the cache, apart from ``seconds``).

    ``fields``: where the other fields and steps of the same geometry are (a
    :class:`viewer.render.mir_fields.FieldSource`), ``"auto"`` (default: the ``.ugm`` or
    TetMesh rendered, or the ``.ugm`` a ``--field``/``--step`` selection was cut from, when
    it has several fields or steps): the entry then keeps the re-interpolation data
    and :meth:`MirView.composite` takes ``field=`` and ``step=``; ``"select"``: the same
    source only picks the normalized file (a selection ``.ugm`` projects its original's), and the
    entry keeps no re-interpolation data (about half the projection and sort time); None: neither.

    ``field`` and ``step`` project that field at that step of a ``.ugn`` (version 2) or of a
    ``.ugm``'s normalized file, which holds every field and step: no new normalization. A
    one-field selection ``.ugm`` (``render --field/--step``) is projected the same way from the
    normalized file of the ``.ugm`` it was cut from.
    """
    from viewer.render.cl import get_runtime, note_device
    from viewer.render.mir_fields import source_of

    t0 = time.perf_counter()
    check_size(width, height)
    rt = runtime or get_runtime()
    snap = rt.counters.snapshot()
    cdir = cache_folder(cache_dir)
    t_prep = time.perf_counter()
    fsrc = source_of(source) if isinstance(fields, str) and fields in ("auto", "select") else fields
    normalized_of: str | Path | TetMesh = source
    if field is None and step is None and fsrc is not None and fsrc.path is not None \
            and not isinstance(source, TetMesh) and Path(fsrc.path).resolve() != Path(source).resolve():
        # a selection .ugm: the original's normalized file holds every field and step
        normalized_of, field, step = fsrc.path, fsrc.field, fsrc.step
    if isinstance(fields, str) and fields == "select":
        fsrc = None  # the fields only say which normalized file to project; no re-interpolation data
    ugn = prepare_ugn(normalized_of, cdir, memory, progress=progress)
    t_prep = time.perf_counter() - t_prep
    t0 += t_prep  # ``seconds`` is the render; normalizing an input is ``build_seconds``
    select = _ugn_selection(ugn, field, step)
    if fsrc is not None and select is not None:  # the entry's own scalars: the selection
        fsrc.field, fsrc.step = select
    key = entry_key(ugn_fingerprint(ugn), camera, width, height, interp=fsrc is not None)
    if fsrc is not None and fsrc.path is not None:
        # a later ``composite --field`` reads the other fields from this file: an entry of the same
        # content from another path (another checkout, since deleted) must not be the hit
        key["source"] = str(Path(fsrc.path).resolve())
    if select is not None:
        key["select"] = list(select)  # the cells' fingerprint is the geometry and default field's
    path = entry_path(cdir, key)
    phases = {"project": 0.0, "sort": 0.0, "composite": 0.0}
    entry = find_entry(path, key)
    hit = entry is not None
    keep: dict[str, Any] = {}  # the device sort's buffer, which the view composites from
    image: np.ndarray | None = None
    if entry is None:
        with contextlib.suppress(OSError):
            path.unlink()  # a stale or damaged entry under this name is rebuilt
        banded = _render_banded(ugn, key, path, camera, tf, rt, memory, sink, cancel, progress, on_progress,
                                keep, interp=fsrc is not None, select=select)
        if banded is not None:
            phases.update(banded[0])
            image = banded[1]
        else:
            phases.update(build_entry(ugn, key, path, camera, rt, memory, cancel, progress, on_progress, keep,
                                      fields=fsrc, select=select))
        prune_entries(cdir, keep=path)
        entry = MirEntry(path, expect=key)
    view = MirView(entry, runtime=rt, memory=memory, resident_bytes=resident_bytes,
                   fields_source=fsrc if fsrc is not None and fsrc.mesh is not None else None)
    if "resident" in keep:
        view.adopt(*keep["resident"])
    if "band_splits" in keep:  # composited band by band while building
        view.image = image
        view._calls = 1  # the next composite is the second: it may make the records resident
    else:
        cstats = RenderStats()
        view.composite(tf, sink, cancel=cancel, on_progress=on_progress, progress=progress, stats=cstats)
        phases["composite"] = cstats.composite
    if stats is not None:
        st = RenderStats.of(stats)
        st.method, st.seconds, st.phases, st.segments = "mir", time.perf_counter() - t0, phases, view.n_records
        st.peak_rss_mb, st.disk_bytes, st.device = peak_rss_mb(), path.stat().st_size, rt.name
        st.cache_entry, st.cache_hit, st.width, st.height = str(path), hit, int(width), int(height)
        st.memory = int(memory)
        st.build_seconds += t_prep
        if "sort" in keep:
            st["mir_sort"] = keep["sort"]  # where the records were sorted: "device", "host" or "band"
        if "band_splits" in keep:
            st["band_splits"] = keep["band_splits"]  # banded build: bands run again in two halves
            st["band_grown"] = keep["band_grown"]  # ... and rows deeper than a band (buffer doubled)
        note_device(st, rt, snap, LOCAL)
    return view
