"""The one container behind every ugview file format (docs/design.md section 3).

Layout, all little-endian::

    preamble   16 bytes   magic (8 bytes), version (u32), flags (u32, 0)
    arrays     ...        each array's raw bytes, contiguous, in the order written
    directory  JSON       {"meta": {...}, "arrays": {name: {dtype, shape, offset,
                           nbytes, block_bytes, crc32: [one per block]}}}
    trailer    32 bytes   b"UGVDIR\\0\\0", directory offset (u64), directory size (u64),
                          CRC-32 of the directory (u32), 0 (u32)

The directory sits at the end so arrays of unknown length can be streamed
(normalization, subdivision, metacells). Readers check the magic, the version,
that the trailer's offsets agree with the file size *before* allocating
anything, that every array lies inside the file and matches its dtype and
shape, and the CRC-32 of every block they read. Writes go through
:func:`viewer.io.atomic.atomic_file` (an exclusive temporary, renamed into place).
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from viewer.errors import FormatError, ValidationError
from viewer.io.atomic import atomic_file, disk_error
from viewer.model.jsonfile import parse_json_text

PREAMBLE = struct.Struct("<8sII")
TRAILER = struct.Struct("<8sQQII")
TRAILER_MAGIC = b"UGVDIR\0\0"
BLOCK_BYTES = 1 << 20

MAGICS = {
    "ugm": b"UGVMESH\0",  # indexed mesh
    "ugn": b"UGVNORM\0",  # normalized tetrahedra, 64 bytes a cell
    "ugc": b"UGVMCEL\0",  # metacells: index + data
    "mir": b"UGVMIRX\0",  # MIR sorted intersection cache
}
KIND_OF_MAGIC = {v: k for k, v in MAGICS.items()}
# header entries checked in every file (when present): counts, bounds and scalar range
COMMON_META = {"n_cells": "int", "n_points": "int", "n_metacells": "int", "n_records": "int",
               "bounds": "bounds", "scalar_range": "range", "content_hash": "str?",
               "source_content_hash": "str?"}


def detect_kind(path: str | Path) -> str | None:
    """``'ugm' | 'ugn' | 'ugc' | 'mir'`` from the file's first 8 bytes, or None for a foreign file."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError:
        return None
    return KIND_OF_MAGIC.get(head)


def _dtype_descr(dt: np.dtype) -> Any:
    return np.lib.format.dtype_to_descr(dt)


def _descr_dtype(descr: Any) -> np.dtype:
    if isinstance(descr, list):
        descr = [tuple(x) if isinstance(x, list) else x for x in descr]
        descr = [(n, _descr_dtype(t) if isinstance(t, list) else t, *rest) for n, t, *rest in descr]
    return np.lib.format.descr_to_dtype(descr)


class ContainerWriter:
    """Stream arrays into a new container file, atomically.

    Examples
    --------
    >>> import tempfile, os, numpy as np
    >>> p = os.path.join(tempfile.mkdtemp(), "a.ugm")
    >>> with ContainerWriter(p, "ugm", version=1) as w:
    ...     w.meta["name"] = "demo"
    ...     w.add_array("x", np.arange(10, dtype=np.float32))
    >>> r = ContainerReader(p, "ugm")
    >>> r.meta["name"], r.read("x")[-1]
    ('demo', np.float32(9.0))
    """

    def __init__(self, path: str | Path, kind: str, version: int, block_bytes: int = BLOCK_BYTES) -> None:
        self.path = Path(path)
        self.kind = kind
        self.version = version
        self.block_bytes = block_bytes
        self.meta: dict[str, Any] = {}
        self._arrays: dict[str, dict[str, Any]] = {}
        self._current: str | None = None
        self._stack = ExitStack()
        self._f: BinaryIO | None = None

    def __enter__(self) -> ContainerWriter:
        self._f = self._stack.enter_context(atomic_file(self.path))  # exclusive temporary, renamed
        try:
            self._write(PREAMBLE.pack(MAGICS[self.kind], self.version, 0))
        except BaseException:
            if not self._stack.__exit__(*__import__("sys").exc_info()):
                raise
        return self

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:  # never swallows the exception
        try:
            if et is None:
                self._finish()
        except BaseException:
            self._stack.__exit__(*__import__("sys").exc_info())
            raise
        self._stack.__exit__(et, ev, tb)

    def _write(self, b: bytes | memoryview) -> None:
        assert self._f is not None
        try:
            self._f.write(b)
        except OSError as e:
            raise disk_error(self.path, e) from None

    def begin_array(self, name: str, dtype: np.dtype | type | str, tail_shape: tuple[int, ...] = ()) -> None:
        """Start an array whose rows arrive by :meth:`append`; its length is counted."""
        if self._current is not None:
            self.end_array()
        if name in self._arrays:
            raise ValueError(f"array {name!r} written twice")
        assert self._f is not None
        self._arrays[name] = {"dtype": np.dtype(dtype), "tail": tuple(tail_shape), "offset": self._f.tell(),
                              "nbytes": 0, "crc32": [], "_crc": 0, "_fill": 0}
        self._current = name

    def append(self, rows: np.ndarray) -> None:
        a = self._arrays[self._current]  # type: ignore[index]
        rows = np.ascontiguousarray(rows, dtype=a["dtype"])
        if rows.shape[1:] != a["tail"]:
            raise ValueError(f"rows of shape {rows.shape[1:]} appended to an array of rows {a['tail']}")
        mv = rows.reshape(-1).view(np.uint8).data
        pos = 0
        while pos < len(mv):
            take = min(len(mv) - pos, self.block_bytes - a["_fill"])
            piece = mv[pos:pos + take]
            a["_crc"] = zlib.crc32(piece, a["_crc"])
            a["_fill"] += take
            pos += take
            if a["_fill"] == self.block_bytes:
                a["crc32"].append(a["_crc"])
                a["_crc"], a["_fill"] = 0, 0
        self._write(mv)
        a["nbytes"] += len(mv)

    def end_array(self) -> None:
        a = self._arrays[self._current]  # type: ignore[index]
        if a["_fill"]:
            a["crc32"].append(a["_crc"])
            a["_crc"], a["_fill"] = 0, 0
        self._current = None

    def add_array(self, name: str, arr: np.ndarray) -> None:
        arr = np.asarray(arr)
        self.begin_array(name, arr.dtype, arr.shape[1:])
        step = max(1, (16 << 20) // max(1, arr[:1].nbytes or 1))
        for i in range(0, max(arr.shape[0], 0), step):
            self.append(arr[i:i + step])
        self.end_array()

    def _finish(self) -> None:
        if self._current is not None:
            self.end_array()
        assert self._f is not None
        arrays = {}
        for name, a in self._arrays.items():
            row = int(np.prod(a["tail"], dtype=np.int64)) * a["dtype"].itemsize
            arrays[name] = {"dtype": _dtype_descr(a["dtype"]),
                            "shape": [a["nbytes"] // row if row else 0, *a["tail"]],
                            "offset": a["offset"], "nbytes": a["nbytes"],
                            "block_bytes": self.block_bytes, "crc32": a["crc32"]}
        text = json.dumps({"meta": self.meta, "arrays": arrays}, separators=(",", ":")).encode()
        offset = self._f.tell()
        self._write(text)
        self._write(TRAILER.pack(TRAILER_MAGIC, offset, len(text), zlib.crc32(text), 0))
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
        except OSError as e:
            raise disk_error(self.path, e) from None


class ContainerReader:
    """Checked, chunked reads from a container file. Nothing is memory-mapped."""

    def __init__(self, path: str | Path, kind: str, versions: tuple[int, ...] = (1,)) -> None:
        self.path = Path(path)
        self.kind = kind
        try:
            self.size = os.path.getsize(self.path)
            self._f = open(self.path, "rb")
        except OSError as e:
            raise FormatError(self.path, f"cannot open ({e.strerror})") from None
        try:
            self._parse(versions)
        except BaseException:
            self._f.close()
            raise

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> ContainerReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _fail(self, problem: str) -> FormatError:
        return FormatError(self.path, problem)

    def _parse(self, versions: tuple[int, ...]) -> None:
        want = MAGICS[self.kind]
        if self.size < PREAMBLE.size + TRAILER.size:
            head = self._f.read(8)
            if head == want:
                raise self._fail(f"truncated: {self.size} bytes, shorter than the header")
            raise self._fail(f"not a .{self.kind} file (unknown or missing header)")
        magic, version, _flags = PREAMBLE.unpack(self._f.read(PREAMBLE.size))
        if magic != want:
            other = KIND_OF_MAGIC.get(magic)
            raise self._fail(f"is a .{other} file, expected .{self.kind}" if other
                             else f"not a .{self.kind} file (foreign header)")
        if version not in versions:
            raise self._fail(f"format version {version} is not supported (this ugview reads {list(versions)})")
        self._f.seek(self.size - TRAILER.size)
        tmagic, off, n, crc, _ = TRAILER.unpack(self._f.read(TRAILER.size))
        if tmagic != TRAILER_MAGIC:
            raise self._fail("truncated or incomplete (no directory at the end of the file)")
        if off < PREAMBLE.size or off + n + TRAILER.size != self.size:
            raise self._fail("header sizes disagree with the file length (truncated or corrupt)")
        self._f.seek(off)
        text = self._f.read(n)
        if zlib.crc32(text) != crc:
            raise self._fail("directory checksum mismatch (corrupt file)")
        try:
            d = parse_json_text(text, "directory")
            if not isinstance(d, dict) or not isinstance(d.get("meta"), dict) \
                    or not isinstance(d.get("arrays"), dict):
                raise ValueError("expected an object with 'meta' and 'arrays' objects")
            self.meta: dict[str, Any] = d["meta"]
            self.arrays: dict[str, dict[str, Any]] = d["arrays"]
            for name, a in self.arrays.items():
                if not isinstance(a, dict):
                    raise ValueError(f"array {name!r} is not described by an object")
                a["dtype"] = _descr_dtype(a["dtype"])
                self._check_array(name, a, off)
        except (KeyError, TypeError, ValueError, SyntaxError, RecursionError, ValidationError) as e:
            raise self._fail(f"malformed directory ({str(e)[:120] or type(e).__name__})") from None
        self.check_meta(COMMON_META)  # what every reader and `info` take from the header

    def _check_array(self, name: str, a: dict[str, Any], data_end: int) -> None:
        def whole(key: str) -> int:  # JSON ints only: no floats, strings or booleans
            v = a[key]
            if type(v) is not int:
                raise ValueError(f"array {name!r}: {key} is {v!r}, not a whole number")
            return v

        if a["dtype"].hasobject or a["dtype"].itemsize == 0:
            raise ValueError(f"array {name!r} has an unusable dtype {a['dtype']}")
        if not isinstance(a["shape"], list) or not a["shape"] or any(type(x) is not int for x in a["shape"]):
            raise ValueError(f"array {name!r}: shape {a['shape']!r} is not a list of whole numbers")
        if whole("block_bytes") <= 0:
            raise ValueError(f"array {name!r}: block size {a['block_bytes']} is not positive")
        whole("offset"), whole("nbytes")
        if not isinstance(a["crc32"], list) or any(type(x) is not int for x in a["crc32"]):
            raise ValueError(f"array {name!r}: block checksums are not a list of whole numbers")
        shape = list(a["shape"])
        if any(x < 0 for x in shape):
            raise self._fail(f"array {name!r} has a negative size")
        expect = math.prod(shape) * a["dtype"].itemsize
        if expect != a["nbytes"]:
            raise self._fail(f"array {name!r} size {a['nbytes']} disagrees with its shape {shape}")
        if a["offset"] < PREAMBLE.size or a["offset"] + a["nbytes"] > data_end:
            raise self._fail(f"array {name!r} lies outside the file (truncated or corrupt)")
        if len(a["crc32"]) != -(-a["nbytes"] // a["block_bytes"]):
            raise self._fail(f"array {name!r} has a wrong number of block checksums")
        a["shape"] = shape

    def check_meta(self, schema: dict[str, str]) -> None:
        """Check the types of the meta entries that are present.

        ``schema`` maps a key to ``"int"`` (a count >= 0), ``"str"``, ``"str?"`` (or null),
        ``"bounds"`` (6 finite numbers, min <= max per axis) or ``"range"`` (2 finite numbers, min <= max).
        """
        for key, kind in schema.items():
            if key not in self.meta:
                continue
            v = self.meta[key]
            if kind == "int":
                ok = type(v) is int and v >= 0
            elif kind in ("str", "str?"):
                ok = isinstance(v, str) or (kind == "str?" and v is None)
            else:
                n = 6 if kind == "bounds" else 2
                ok = (isinstance(v, list) and len(v) == n
                      and all(type(x) in (int, float) and math.isfinite(x) for x in v)
                      and all(v[k] <= v[k + 1] for k in range(0, n, 2)))
            if not ok:
                raise self._fail(f"header entry {key!r} is {str(v)[:60]!r}, not a valid {kind.rstrip('?')} "
                                 "(corrupt file)")

    def verify(self) -> None:
        """Check the CRC of every block of every array (streamed, one block in memory at a time)."""
        for name, a in self.arrays.items():
            bb = a["block_bytes"]
            for k in range(len(a["crc32"])):
                n = min(bb, a["nbytes"] - k * bb)
                if zlib.crc32(self.read_raw(a["offset"] + k * bb, n)) != a["crc32"][k]:
                    raise self._fail(f"checksum mismatch in array {name!r} block {k} (corrupt file)")

    # ------------------------------------------------------------- reading
    def rows(self, name: str) -> int:
        return int(self._info(name)["shape"][0])

    def dtype(self, name: str) -> np.dtype:
        return self._info(name)["dtype"]

    def _info(self, name: str) -> dict[str, Any]:
        if name not in self.arrays:
            raise self._fail(f"has no array {name!r}")
        return self.arrays[name]

    def read_raw(self, offset: int, nbytes: int) -> bytes:
        """Bytes at an absolute offset (the caller checks them, e.g. a metacell's own CRC)."""
        self._f.seek(offset)
        b = self._f.read(nbytes)
        if len(b) != nbytes:
            raise self._fail("truncated while reading")
        return b

    def read_rows(self, name: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of an array; every block they touch is CRC-checked."""
        a = self._info(name)
        n = a["shape"][0]
        start, stop = max(0, start), min(n, stop)
        tail = tuple(a["shape"][1:])
        row = math.prod(tail) * a["dtype"].itemsize
        if stop <= start or row == 0:
            return np.empty((0, *tail), dtype=a["dtype"])
        bb = a["block_bytes"]
        b0, b1 = start * row // bb, -(-(stop * row) // bb)
        raw = self.read_raw(a["offset"] + b0 * bb, min(b1 * bb, a["nbytes"]) - b0 * bb)
        mv = memoryview(raw)
        for k in range(b0, b1):
            if zlib.crc32(mv[(k - b0) * bb:(k - b0 + 1) * bb]) != a["crc32"][k]:
                raise self._fail(f"checksum mismatch in array {name!r} block {k} (corrupt file)")
        lo = start * row - b0 * bb
        return np.frombuffer(raw, dtype=np.uint8, count=(stop - start) * row, offset=lo) \
            .view(a["dtype"]).reshape(stop - start, *tail).copy()

    def iter_rows(self, name: str, chunk_bytes: int = 8 << 20) -> Iterator[np.ndarray]:
        a = self._info(name)
        row = max(1, math.prod(a["shape"][1:]) * a["dtype"].itemsize)
        step = max(1, chunk_bytes // row)
        for i in range(0, a["shape"][0], step):
            yield self.read_rows(name, i, i + step)

    def read(self, name: str) -> np.ndarray:
        return self.read_rows(name, 0, self.rows(name))
