"""Metacell file ``.ugc`` (paper, "Out-of-core ZSweep").

One container file, kind ``'ugc'``, version 1, with two arrays:

``"data"`` (uint8)
    every metacell's bytes, one after another. A metacell with ``nv``
    vertices and ``nc`` cells is ``ids`` int64 (nv), ``points`` float32
    (nv, 3), ``scalar`` float32 (nv), ``cells`` int32 (nc, 4) local vertex
    indices: ``24 nv + 16 nc`` bytes. Owned vertices come first (a local
    index below ``n_owned`` is owned by this metacell).
``"index"`` (structured, one row per metacell, :data:`INDEX_DTYPE`)
    ``bbox_min``/``bbox_max`` (of all its vertices, so its cells lie inside),
    ``n_vertices``, ``n_owned``, ``n_cells``, ``offset`` (bytes from the start
    of ``"data"``), ``nbytes``, and ``crc32`` of the metacell's own bytes,
    checked on every :meth:`MetacellFile.read` (so a renderer can read one
    metacell without touching the rest).

Meta: ``n_metacells``, ``n_vertices`` (of the mesh), ``n_cells`` (distinct
cells of the mesh; the index's ``n_cells`` sum counts repeats),
``bounds``, ``scalar_name``, ``scalar_range``, ``vertices_per_metacell``,
``slabs`` (metacells per axis before empty ones are dropped),
``source_content_hash``.
"""

from __future__ import annotations

import os
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError
from viewer.io.container import ContainerReader, ContainerWriter

KIND = "ugc"
VERSION = 1
INDEX_DTYPE = np.dtype([("bbox_min", "<f4", (3,)), ("bbox_max", "<f4", (3,)), ("n_vertices", "<u4"),
                        ("n_owned", "<u4"), ("n_cells", "<u4"), ("offset", "<u8"), ("nbytes", "<u8"),
                        ("crc32", "<u4")])


@dataclass
class Metacell:
    """One metacell: its vertices (owned first) and the cells incident to its owned vertices."""

    ids: np.ndarray  # (nv,) int64 global vertex ids
    points: np.ndarray  # (nv, 3) float32
    scalar: np.ndarray  # (nv,) float32
    cells: np.ndarray  # (nc, 4) int32 local indices
    n_owned: int

    @property
    def nbytes(self) -> int:
        return metacell_bytes(len(self.ids), len(self.cells))


def metacell_bytes(n_vertices: int, n_cells: int) -> int:
    return 24 * int(n_vertices) + 16 * int(n_cells)


def encode(mc: Metacell) -> bytes:
    """The on-disk bytes of one metacell."""
    parts = (np.ascontiguousarray(mc.ids, "<i8"), np.ascontiguousarray(mc.points, "<f4"),
             np.ascontiguousarray(mc.scalar, "<f4"), np.ascontiguousarray(mc.cells, "<i4"))
    return b"".join(p.tobytes() for p in parts)


def decode(raw: bytes, nv: int, nc: int, n_owned: int) -> Metacell:
    buf = np.frombuffer(raw, np.uint8)
    ids = buf[:8 * nv].view("<i8")
    points = buf[8 * nv:20 * nv].view("<f4").reshape(nv, 3)
    scalar = buf[20 * nv:24 * nv].view("<f4")
    cells = buf[24 * nv:24 * nv + 16 * nc].view("<i4").reshape(nc, 4)
    return Metacell(ids, points, scalar, cells, n_owned)


class UgcWriter:
    """Stream metacells into a new ``.ugc`` (atomic). Call :meth:`add` per metacell in order."""

    def __init__(self, path: str | Path, meta: dict[str, Any]) -> None:
        self._w = ContainerWriter(path, KIND, VERSION)
        self._meta = meta
        self._rows: list[tuple] = []
        self._offset = 0
        self._preview: Any = None

    def add_preview(self, grid: Any) -> None:
        """The optional GPU preview (a :class:`viewer.preprocess.resample.PreviewGrid`): array ``"preview"``
        uint16 (nz, ny, nx), meta ``preview_bounds`` (its corner points) and ``preview_range``."""
        self._preview = grid

    def __enter__(self) -> UgcWriter:
        self._w.__enter__()
        self._w.begin_array("data", np.uint8)
        return self

    def add(self, mc: Metacell) -> None:
        raw = encode(mc)
        lo = mc.points.min(axis=0) if len(mc.points) else np.zeros(3)
        hi = mc.points.max(axis=0) if len(mc.points) else np.zeros(3)
        self._rows.append((lo, hi, len(mc.ids), mc.n_owned, len(mc.cells), self._offset, len(raw),
                           zlib.crc32(raw)))
        self._w.append(np.frombuffer(raw, np.uint8))
        self._offset += len(raw)

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:  # never swallows the exception
        if et is None:
            self._w.end_array()
            self._w.add_array("index", np.array(self._rows, dtype=INDEX_DTYPE))
            self._w.meta.update(self._meta, n_metacells=len(self._rows))
            if self._preview is not None:   # 2 bytes a point: 0 outside, 1..65535 the scalar over its range
                g = self._preview
                lo, hi = g.scalar_range()
                q = 1 + np.rint((g.values - lo) / ((hi - lo) or 1.0) * 65534).clip(0, 65534)
                self._w.add_array("preview", np.where(g.inside > 0, q, 0).astype(np.uint16))
                self._w.meta.update(preview_bounds=[float(v) for v in g.bounds], preview_range=[lo, hi])
        self._w.__exit__(et, ev, tb)


def read_preview(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[float]] | None:
    """The ``.ugc``'s preview grid ``(values, inside, bounds)``, or None when the file has none."""
    with ContainerReader(Path(path), KIND, versions=(VERSION,)) as r:
        if "preview" not in r.arrays:
            return None
        r.check_meta({"preview_bounds": "bounds", "preview_range": "range"})
        q, bounds, rng = r.read("preview"), r.meta.get("preview_bounds"), r.meta.get("preview_range")
    if q.ndim != 3 or q.dtype != np.uint16 or bounds is None or rng is None:
        raise FormatError(Path(path), "preview array or its header entries are wrong (corrupt file)")
    inside = (q > 0).astype(np.uint8)
    values = (rng[0] + (q.astype(np.float32) - 1) * np.float32((rng[1] - rng[0]) / 65534)) * inside
    return values.astype(np.float32), inside, bounds


class MetacellFile:
    """Checked reads of a ``.ugc``: the index whole, metacells one at a time (thread-safe).

    Examples
    --------
    >>> import tempfile, os, numpy as np
    >>> p = os.path.join(tempfile.mkdtemp(), "m.ugc")
    >>> mc = Metacell(np.arange(4), np.eye(4, 3, k=-1, dtype=np.float32), np.ones(4, np.float32),
    ...               np.array([[0, 1, 2, 3]]), 4)
    >>> with UgcWriter(p, {"n_vertices": 4, "n_cells": 1}) as w:
    ...     w.add(mc)
    >>> f = MetacellFile(p)
    >>> len(f.index), f.read(0).cells.tolist()
    (1, [[0, 1, 2, 3]])
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        with ContainerReader(self.path, KIND, versions=(VERSION,)) as r:
            if r.dtype("index") != INDEX_DTYPE or r.dtype("data") != np.uint8:
                raise FormatError(self.path, "index or data array has the wrong type")
            self.index: np.ndarray = r.read("index")
            r.check_meta({"n_metacells": "int", "n_vertices": "int", "n_cells": "int", "scalar_name": "str",
                          "source_content_hash": "str?", "bounds": "bounds", "scalar_range": "range",
                          "vertices_per_metacell": "int", "slabs": "int"})
            self.meta: dict[str, Any] = r.meta
            self._data_offset = int(r.arrays["data"]["offset"])
            self.data_bytes = int(r.arrays["data"]["nbytes"])
            self.index_bytes = int(r.arrays["index"]["nbytes"])
        self._check_index()
        self._fd = os.open(self.path, os.O_RDONLY)
        self._lock = threading.Lock()  # only guards close(); reads use pread, safe from many threads

    def _check_index(self) -> None:
        ix = self.index
        expect = 24 * ix["n_vertices"].astype(np.uint64) + 16 * ix["n_cells"].astype(np.uint64)
        if (ix["nbytes"] != expect).any() or (ix["offset"] + ix["nbytes"] > self.data_bytes).any():
            raise FormatError(self.path, "metacell index disagrees with the data size (corrupt file)")
        if self.meta.get("n_metacells", len(ix)) != len(ix):
            raise FormatError(self.path, f"header says {self.meta['n_metacells']} metacells, the index has "
                              f"{len(ix)} (corrupt file)")
        if (ix["n_owned"] > ix["n_vertices"]).any():
            raise FormatError(self.path, "metacell index has more owned than stored vertices (corrupt file)")

    def __len__(self) -> int:
        return len(self.index)

    def read(self, k: int) -> Metacell:
        """Metacell ``k``, its checksum verified (FormatError names the metacell)."""
        row = self.index[k]
        nbytes = int(row["nbytes"])
        raw = os.pread(self._fd, nbytes, self._data_offset + int(row["offset"]))
        if len(raw) != nbytes:
            raise FormatError(self.path, f"metacell {k} truncated")
        if zlib.crc32(raw) != int(row["crc32"]):
            raise FormatError(self.path, f"metacell {k} checksum mismatch")
        mc = decode(raw, int(row["n_vertices"]), int(row["n_cells"]), int(row["n_owned"]))
        if len(mc.cells) and (mc.cells.min() < 0 or mc.cells.max() >= len(mc.ids)):
            raise FormatError(self.path, f"metacell {k} has cell indices out of range")
        return mc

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
        with ContainerReader(path, KIND, versions=(VERSION,)) as r:
            r.verify()
    with MetacellFile(path) as f:
        m = f.meta
        return {"kind": KIND, "vertices": m.get("n_vertices"), "cells": m.get("n_cells"),
                "bounds": m.get("bounds"), "scalar": m.get("scalar_name"), "scalar_range": m.get("scalar_range"),
                "boundary_faces": None, "boundary_surfaces": None, "metacells": len(f),
                "index_bytes": f.index_bytes, "data_bytes": f.data_bytes}
