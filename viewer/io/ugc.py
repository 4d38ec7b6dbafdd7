"""Metacell file ``.ugc`` (paper, "Out-of-core ZSweep").

One container file, kind ``'ugc'``, version 2. The geometry is stored once, the
values of every field and step beside it; metacells are stored ready for the
renderer, so reading one is one ``pread`` into a buffer and views of it:

``"data"`` (uint8)
    every metacell's bytes, one after another, each a multiple of 8 bytes. A
    metacell with ``nv`` vertices and ``nc`` cells is ``ids`` int64 (nv, in
    increasing global id: the local order is the global one, which the renderer's
    tie breaks use), ``points`` float32 (nv, 3), ``scalar`` float32 (nv: the
    default field at step 0), ``cells`` (nc, 4) local vertex indices, each row in
    increasing order, uint16 where ``nv <= 65536`` else int32, ``owned`` uint8 (nv:
    1 where this metacell owns the vertex), zero padding: :func:`metacell_bytes`.
``"index"`` (structured, one row per metacell, :data:`INDEX_DTYPE`)
    ``bbox_min``/``bbox_max`` (of all its vertices, so its cells lie inside),
    ``n_vertices``, ``n_owned``, ``n_cells``, ``offset`` (bytes from the start
    of ``"data"``), ``nbytes``, ``crc32`` of the metacell's own bytes (checked on
    every :meth:`MetacellFile.read`, so a renderer reads one metacell without
    touching the rest) and ``first_value``: where its values start in every
    ``values`` array (the sum of ``n_vertices`` before it).
``"values.<k>.<s>"`` float32 (sum of ``n_vertices``,) and ``"crc.<k>.<s>"`` uint32 (metacells,)
    field ``k`` (index into meta ``fields``) at step ``s``, every metacell's
    vertices in its local order, and the CRC-32 of each metacell's values; for
    every field and step but (0, 0), which is ``scalar`` in ``data``.
``"preview"`` (uint16, optional): the window's GPU preview grid.

Meta: ``n_metacells``, ``n_vertices`` (of the mesh), ``n_cells`` (distinct
cells of the mesh; the index's ``n_cells`` sum counts repeats), ``bounds``,
``scalar_name`` (= ``fields[0]``), ``scalar_range`` (of the default field at step 0),
``fields``, ``times`` (``[]``: one step), ``ranges`` ({array name: [min, max]}
of every field and step, ``scalar`` for (0, 0)), ``vertices_per_metacell``,
``slabs`` (metacells per axis before empty ones are dropped), ``source_content_hash``.

A version-1 file (owned vertices first, int32 cells, one field) is refused with
a message to rebuild it.
"""

from __future__ import annotations

import math
import os
import threading
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError, UgviewError
from viewer.io.container import ContainerReader, ContainerWriter
from viewer.io.selection import FieldSteps

KIND = "ugc"
VERSION = 2
INDEX_DTYPE = np.dtype([("bbox_min", "<f4", (3,)), ("bbox_max", "<f4", (3,)), ("n_vertices", "<u4"),
                        ("n_owned", "<u4"), ("n_cells", "<u4"), ("offset", "<u8"), ("nbytes", "<u8"),
                        ("crc32", "<u4"), ("first_value", "<u8")])


@dataclass
class Metacell:
    """One metacell: its vertices in increasing global id, which of them it owns, and the cells
    incident to its owned vertices (local indices, each row increasing)."""

    ids: np.ndarray     # (nv,) int64 global vertex ids, increasing
    points: np.ndarray  # (nv, 3) float32
    scalar: np.ndarray  # (nv,) float32: the selected field at the selected step
    cells: np.ndarray   # (nc, 4) uint16 (nv <= 65536) or int32 local indices, rows increasing
    owned: np.ndarray   # (nv,) bool

    @property
    def n_owned(self) -> int:
        return int(np.count_nonzero(self.owned))

    @property
    def nbytes(self) -> int:
        return metacell_bytes(len(self.ids), len(self.cells))


def cell_dtype(n_vertices: int) -> np.dtype:
    """The stored type of a metacell's local cell indices: uint16 where they fit, else int32."""
    return np.dtype("<u2") if int(n_vertices) <= 1 << 16 else np.dtype("<i4")


def metacell_bytes(n_vertices: int, n_cells: int) -> int:
    """Stored bytes of a metacell: ``25 nv + 4 w nc`` (``w`` the index width) rounded up to 8."""
    nv, nc = int(n_vertices), int(n_cells)
    return -(-(25 * nv + 4 * cell_dtype(nv).itemsize * nc) // 8) * 8


def _index_bytes(nv: np.ndarray, nc: np.ndarray) -> np.ndarray:
    nv, nc = nv.astype(np.uint64), nc.astype(np.uint64)
    w = np.where(nv <= 1 << 16, 2, 4).astype(np.uint64)
    return (25 * nv + 4 * w * nc + 7) // 8 * 8


def encode(mc: Metacell) -> bytes:
    """The on-disk bytes of one metacell."""
    nv = len(mc.ids)
    parts = [np.ascontiguousarray(mc.ids, "<i8").tobytes(), np.ascontiguousarray(mc.points, "<f4").tobytes(),
             np.ascontiguousarray(mc.scalar, "<f4").tobytes(),
             np.ascontiguousarray(mc.cells, cell_dtype(nv)).tobytes(),
             np.ascontiguousarray(mc.owned, np.uint8).tobytes()]
    raw = b"".join(parts)
    return raw + bytes(metacell_bytes(nv, len(mc.cells)) - len(raw))


def decode(buf: np.ndarray, nv: int, nc: int) -> Metacell:
    """Views of a metacell's bytes (``buf`` uint8, at least :func:`metacell_bytes` long)."""
    w = cell_dtype(nv)
    a, b, c, d = 8 * nv, 20 * nv, 24 * nv, 24 * nv + 4 * w.itemsize * nc
    return Metacell(buf[:a].view("<i8"), buf[a:b].view("<f4").reshape(nv, 3), buf[b:c].view("<f4"),
                    buf[c:d].view(w).reshape(nc, 4), buf[d:d + nv].view(np.bool_))


def values_name(k: int, step: int) -> str:
    """The array of field ``k`` at ``step`` (``scalar`` for the default field at step 0, in ``data``)."""
    return "scalar" if (k, step) == (0, 0) else f"values.{k}.{step}"


class UgcWriter:
    """Stream metacells into a new ``.ugc`` (atomic): :meth:`add` per metacell in order, then
    :meth:`add_values` for every field and step but (0, 0)."""

    def __init__(self, path: str | Path, meta: dict[str, Any]) -> None:
        self._w = ContainerWriter(path, KIND, VERSION)
        self._meta = dict(meta)
        self._rows: list[tuple] = []
        self._offset = 0
        self._slots = 0
        self._preview: Any = None
        self._data_open = False
        self._ranges: dict[str, list[float]] = {}
        self._slo, self._shi = math.inf, -math.inf

    def add_preview(self, grid: Any) -> None:
        """The optional GPU preview (a :class:`viewer.preprocess.resample.PreviewGrid`): array ``"preview"``
        uint16 (nz, ny, nx), meta ``preview_bounds`` (its corner points) and ``preview_range``."""
        self._preview = grid

    def __enter__(self) -> UgcWriter:
        self._w.__enter__()
        self._w.begin_array("data", np.uint8)
        self._data_open = True
        return self

    def update_meta(self, **entries: Any) -> None:
        """Header entries known only once the metacells are written (bounds, ranges)."""
        self._meta.update(entries)

    @property
    def scalar_range(self) -> list[float]:
        """``[min, max]`` of the default field at step 0 over the metacells added so far."""
        return [self._slo, self._shi] if self._rows else [0.0, 0.0]

    @property
    def n_slots(self) -> int:
        """Values per field and step: every metacell's vertices, so far."""
        return self._slots

    def add(self, mc: Metacell) -> tuple[np.ndarray, np.ndarray]:
        """Append one metacell; returns its ``(bbox_min, bbox_max)``."""
        raw = encode(mc)
        lo = mc.points.min(axis=0) if len(mc.points) else np.zeros(3, np.float32)
        hi = mc.points.max(axis=0) if len(mc.points) else np.zeros(3, np.float32)
        if len(mc.scalar):
            self._slo, self._shi = min(self._slo, float(mc.scalar.min())), max(self._shi, float(mc.scalar.max()))
        self._rows.append((lo, hi, len(mc.ids), mc.n_owned, len(mc.cells), self._offset, len(raw),
                           zlib.crc32(raw), self._slots))
        self._w.append(np.frombuffer(raw, np.uint8))
        self._offset += len(raw)
        self._slots += len(mc.ids)
        return lo, hi

    def _end_data(self) -> None:
        if self._data_open:
            self._w.end_array()
            self._data_open = False
            self._ranges["scalar"] = [self._slo, self._shi] if self._rows else [0.0, 0.0]

    def add_values(self, k: int, step: int, chunks: Iterable[np.ndarray]) -> None:
        """Field ``k`` at ``step``: float32 chunks that together are every slot's value in order."""
        self._end_data()
        name = values_name(k, step)
        first = np.array([r[8] for r in self._rows] + [self._slots], np.int64)
        crcs = np.zeros(len(self._rows), np.uint32)
        lo, hi = math.inf, -math.inf
        pos, mc, crc = 0, 0, 0
        self._w.begin_array(name, np.dtype("<f4"))
        for chunk in chunks:
            chunk = np.ascontiguousarray(chunk, "<f4").reshape(-1)
            if not len(chunk):
                continue
            lo, hi = min(lo, float(chunk.min())), max(hi, float(chunk.max()))
            self._w.append(chunk)
            raw = chunk.view(np.uint8).data
            end, i = pos + len(chunk), 0
            while mc < len(self._rows) and first[mc + 1] <= end:  # metacells ending in this chunk
                j = int(first[mc + 1] - pos)
                crcs[mc] = zlib.crc32(raw[4 * i:4 * j], crc)
                crc, i, mc = 0, j, mc + 1
            crc = zlib.crc32(raw[4 * i:], crc)
            pos = end
        self._w.end_array()
        if pos != self._slots:
            raise ValueError(f"values of {name}: {pos} given for {self._slots} slots")
        self._w.add_array(f"crc.{k}.{step}", crcs)
        self._ranges[name] = [lo, hi] if pos else [0.0, 0.0]

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:  # never swallows the exception
        if et is None:
            self._end_data()
            self._w.add_array("index", np.array(self._rows, dtype=INDEX_DTYPE))
            self._w.meta.update(self._meta, n_metacells=len(self._rows), ranges=self._ranges)
            self._w.meta.setdefault("fields", [self._meta.get("scalar_name", "scalar")])
            self._w.meta.setdefault("times", [])
            if self._preview is not None:   # 2 bytes a point: 0 outside, 1..65535 the scalar over its range
                g = self._preview
                lo, hi = g.scalar_range()
                q = 1 + np.rint((g.values - lo) / ((hi - lo) or 1.0) * 65534).clip(0, 65534)
                self._w.add_array("preview", np.where(g.inside > 0, q, 0).astype(np.uint16))
                self._w.meta.update(preview_bounds=[float(v) for v in g.bounds], preview_range=[lo, hi])
        self._w.__exit__(et, ev, tb)


def _open(path: Path) -> ContainerReader:
    """The container of a ``.ugc``; a version-1 file is refused with what to do."""
    try:
        return ContainerReader(path, KIND, versions=(VERSION,))
    except FormatError:
        try:
            with ContainerReader(path, KIND, versions=(1,)):
                old = True
        except FormatError:
            old = False
        if old:
            raise UgviewError(f"{path}: metacell file of an older ugview (.ugc version 1, one field, "
                              "not stored ready for the renderer); rebuild it with `ugview metacells MESH "
                              f"-o {path.name}`") from None
        raise


def read_preview(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[float]] | None:
    """The ``.ugc``'s preview grid ``(values, inside, bounds)``, or None when the file has none."""
    with _open(Path(path)) as r:
        if "preview" not in r.arrays:
            return None
        r.check_meta({"preview_bounds": "bounds", "preview_range": "range"})
        q, bounds, rng = r.read("preview"), r.meta.get("preview_bounds"), r.meta.get("preview_range")
    if q.ndim != 3 or q.dtype != np.uint16 or bounds is None or rng is None:
        raise FormatError(Path(path), "preview array or its header entries are wrong (corrupt file)")
    inside = (q > 0).astype(np.uint8)
    values = (rng[0] + (q.astype(np.float32) - 1) * np.float32((rng[1] - rng[0]) / 65534)) * inside
    return values.astype(np.float32), inside, bounds


class MetacellFile(FieldSteps):
    """Checked reads of a ``.ugc``: the index whole, metacells one at a time (thread-safe).

    ``field`` and ``step`` (or :meth:`select`) choose the values a read gives as ``scalar``
    (default: the default field at step 0, stored with the geometry: one read a metacell;
    another field or step reads its ``4 nv`` bytes of values too).

    Examples
    --------
    >>> import tempfile, os, numpy as np
    >>> p = os.path.join(tempfile.mkdtemp(), "m.ugc")
    >>> mc = Metacell(np.arange(4), np.eye(4, 3, k=-1, dtype=np.float32), np.ones(4, np.float32),
    ...               np.array([[0, 1, 2, 3]]), np.ones(4, bool))
    >>> with UgcWriter(p, {"n_vertices": 4, "n_cells": 1}) as w:
    ...     _ = w.add(mc)
    >>> f = MetacellFile(p)
    >>> len(f.index), f.read(0).cells.tolist()
    (1, [[0, 1, 2, 3]])
    """

    def __init__(self, path: str | Path, field: str | None = None, step: int | None = None) -> None:
        self.path = Path(path)
        with _open(self.path) as r:
            if r.dtype("index") != INDEX_DTYPE or r.dtype("data") != np.uint8:
                raise FormatError(self.path, "index or data array has the wrong type")
            self.index: np.ndarray = r.read("index")
            r.check_meta({"n_metacells": "int", "n_vertices": "int", "n_cells": "int", "scalar_name": "str",
                          "source_content_hash": "str?", "bounds": "bounds", "scalar_range": "range",
                          "vertices_per_metacell": "int", "slabs": "int"})
            self._meta: dict[str, Any] = r.meta
            self._data_offset = int(r.arrays["data"]["offset"])
            self.data_bytes = int(r.arrays["data"]["nbytes"])
            self.index_bytes = int(r.arrays["index"]["nbytes"])
            self._arrays = {n: dict(a) for n, a in r.arrays.items()}
            self._crcs = {n: r.read(n) for n in r.arrays if n.startswith("crc.")}
        self._check_index()
        self._k, self._step = 0, 0
        self.select(field, step)
        self._fd = os.open(self.path, os.O_RDONLY)
        self._lock = threading.Lock()  # only guards close(); reads use pread, safe from many threads
        self._local = threading.local()  # each thread's reusable read buffer
        # blocks whose checksum and ids were verified by an earlier read through this descriptor (a
        # renderer reads a metacell again after evicting it: the check is of the bytes, once is enough)
        self._verified: set[tuple[int, int, int]] = set()

    def _check_index(self) -> None:
        ix = self.index
        if (ix["nbytes"] != _index_bytes(ix["n_vertices"], ix["n_cells"])).any() \
                or (ix["offset"] + ix["nbytes"] > self.data_bytes).any():
            raise FormatError(self.path, "metacell index disagrees with the data size (corrupt file)")
        if self._meta.get("n_metacells", len(ix)) != len(ix):
            raise FormatError(self.path, f"header says {self._meta['n_metacells']} metacells, the index has "
                              f"{len(ix)} (corrupt file)")
        if (ix["n_owned"] > ix["n_vertices"]).any():
            raise FormatError(self.path, "metacell index has more owned than stored vertices (corrupt file)")
        slots = np.concatenate([[0], np.cumsum(ix["n_vertices"].astype(np.uint64))])
        if not np.array_equal(ix["first_value"], slots[:-1]):
            raise FormatError(self.path, "metacell index's value offsets are wrong (corrupt file)")
        self.n_slots = int(slots[-1])
        fields = self.fields
        if len(set(fields)) != len(fields) or fields[0] != self._meta.get("scalar_name", fields[0]):
            raise FormatError(self.path, "header entry 'fields' is wrong (corrupt file)")
        for k in range(len(fields)):
            for s in range(self.n_steps):
                if (k, s) == (0, 0):
                    continue
                a, c = self._arrays.get(values_name(k, s)), self._crcs.get(f"crc.{k}.{s}")
                if a is None or c is None:
                    raise FormatError(self.path, f"has no values of field {fields[k]!r} at step {s} "
                                      "(corrupt or truncated)")
                if a["dtype"] != np.dtype("<f4") or a["shape"] != [self.n_slots] or len(c) != len(ix):
                    raise FormatError(self.path, f"values of field {fields[k]!r} at step {s} have the wrong "
                                      "size (corrupt file)")

    # ---------------------------------------------------------------- fields and steps
    @property
    def _header(self) -> dict[str, Any]:
        return self._meta

    def value_range(self) -> tuple[float, float]:
        """``[min, max]`` of the selected field at the selected step (from the header)."""
        name = values_name(self._k, self._step)
        got = (self._meta.get("ranges") or {}).get(name) or (self._meta.get("scalar_range") if name == "scalar"
                                                               else None)
        if got is None:
            raise FormatError(self.path, f"header has no range of {name!r} (corrupt file)")
        return float(got[0]), float(got[1])

    @property
    def meta(self) -> dict[str, Any]:
        """The header, with ``scalar_name`` and ``scalar_range`` of the selection."""
        if (self._k, self._step) == (0, 0):
            return self._meta
        meta = dict(self._meta)
        meta["scalar_name"], meta["scalar_range"], meta["step"] = self.scalar_name, list(self.value_range()), \
            self._step
        return meta

    # ---------------------------------------------------------------- reads
    def __len__(self) -> int:
        return len(self.index)

    def _buffer(self, nbytes: int) -> np.ndarray:
        buf = getattr(self._local, "buf", None)
        if buf is None or len(buf) < nbytes:
            buf = np.empty(max(nbytes, 2 * len(buf) if buf is not None else nbytes), np.uint8)
            self._local.buf = buf
        return buf

    def _pread(self, k: int, into: np.ndarray, offset: int) -> None:
        got = os.preadv(self._fd, [into.data], offset) if len(into) else 0
        if got != len(into):
            raise FormatError(self.path, f"metacell {k} truncated")

    def read(self, k: int, reuse: bool = False) -> Metacell:
        """Metacell ``k``, its checksums verified (FormatError names the metacell) the first time
        this file object reads it (a renderer reads an evicted metacell again: the same bytes).

        ``reuse``: its arrays are views of this thread's read buffer, valid until the thread's
        next ``reuse`` read (a renderer that derives new arrays from them at once); otherwise
        they own a buffer of their own.
        """
        row = self.index[k]
        nbytes, nv, nc = int(row["nbytes"]), int(row["n_vertices"]), int(row["n_cells"])
        other = (self._k, self._step) != (0, 0)
        total = nbytes + (4 * nv if other else 0)
        buf = self._buffer(total)[:total] if reuse else np.empty(total, np.uint8)
        geo = buf[:nbytes]
        self._pread(k, geo, self._data_offset + int(row["offset"]))
        seen = (k, -1, -1) in self._verified
        if not seen and zlib.crc32(geo.data) != int(row["crc32"]):
            raise FormatError(self.path, f"metacell {k} checksum mismatch")
        mc = decode(geo, nv, nc)
        if other:
            name = values_name(self._k, self._step)
            vals = buf[nbytes:]
            self._pread(k, vals, int(self._arrays[name]["offset"]) + 4 * int(row["first_value"]))
            key = (k, self._k, self._step)
            if key not in self._verified:
                if zlib.crc32(vals.data) != int(self._crcs[f"crc.{self._k}.{self._step}"][k]):
                    raise FormatError(self.path, f"metacell {k}: values of field {self.scalar_name!r} at step "
                                      f"{self._step} checksum mismatch")
                self._verified.add(key)
            mc.scalar = vals.view("<f4")
        if not seen:
            if nc and int(mc.cells.max()) >= nv:
                raise FormatError(self.path, f"metacell {k} has cell indices out of range")
            self._verified.add((k, -1, -1))
        return mc

    def read_bytes(self, k: int) -> int:
        """Bytes one read of metacell ``k`` takes (its geometry, and its values of another field or step)."""
        extra = 4 * int(self.index["n_vertices"][k]) if (self._k, self._step) != (0, 0) else 0
        return int(self.index["nbytes"][k]) + extra

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1

    def __enter__(self) -> MetacellFile:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_fd", -1) >= 0:
            self.close()


def describe(path: str | Path, verify: bool = True) -> dict[str, Any]:
    """Summary for ``ugview info`` (``cells`` is the mesh's distinct cell count); ``verify``: every
    block of the data and the index checked ("is this file whole?"), else the header and index alone."""
    if verify:
        with _open(Path(path)) as r:
            r.verify()
    with MetacellFile(path) as f:
        m = f.meta
        return {"kind": KIND, "vertices": m.get("n_vertices"), "cells": m.get("n_cells"),
                "bounds": m.get("bounds"), "scalar": m.get("scalar_name"), "scalar_range": m.get("scalar_range"),
                "boundary_faces": None, "boundary_surfaces": None, "metacells": len(f),
                "index_bytes": f.index_bytes, "data_bytes": f.data_bytes, "fields": f.fields, "times": f.times}
