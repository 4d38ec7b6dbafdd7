"""The MIR cache: normalized meshes and sorted intersection files, keyed by content.

A **cache entry** is the sorted intersection file of one view (docs/design.md
section 4): a container of kind ``'mir'`` (magic ``UGVMIRX``), version
:data:`VERSION`, with

- ``records``: :data:`RECORD` rows sorted by (pixel, z_front): ``key`` is the
  little-endian u64 ``pixel << 32 | sortable_f32(z_front)``, then ``zb``,
  ``sf``, ``sb`` float32 (20 bytes a segment);
- ``row_offsets``: u64 (height + 1,), the first record of every image row;
- ``interp`` (only from a mesh of several fields or steps): u32 (n, 7), per record the
  re-interpolation data of :mod:`viewer.render.mir_fields` (another field or step is
  composited from it without projecting), with meta ``fields`` naming the mesh;
- meta ``key``: what the entry was made from (mesh fingerprint, camera,
  width, height, projection version), ``digest`` (SHA-256 of the key's
  canonical JSON, also the file name), ``source`` (the ``.ugn`` path),
  ``n_records``, ``bounds``, ``scalar_range``.

Opening an entry checks the container (magic, version, sizes, CRCs), that the
stored key hashes to the stored digest, and, when the caller knows what it
wants, that the key is the wanted one: a stale or foreign entry is never used
(:func:`find_entry` returns None and the renderer rebuilds it;
:class:`MirEntry` with ``expect`` raises).

The **mesh fingerprint** is a SHA-256 over the ``.ugn`` cells array's shape
and its per-MiB-block CRC-32 list, which the container already stores: a
content hash that costs nothing to compute, even for a 6 GB file.

Importable meshes and ``.ugm`` files are normalized once into the cache as
``<hash>.ugn`` (:func:`prepare_ugn`), and metacells built once as ``<hash>.ugc``
(:func:`derived_path`), named by the **content** of their source: a ``.ugm``'s
recorded content hash once every block's CRC has been verified, an importable
file's SHA-256. Nothing in the cache is trusted by its name: a derived file
records its source's content hash (``source_content_hash``) and is used only if
that matches and its blocks verify; a ``.mir`` entry only if its key matches and
its blocks verify. A mismatch or a corrupt file is a cache miss: the file is
removed and rebuilt, with one ``ugview: warning:`` line. To keep hits cheap a
verified file is remembered (in ``verified.json`` in the cache folder) by its
path, device, inode, size and modification time, and verified again when any
of them changes; inputs are verified the same way, so a corrupted input is
never hidden by a cache hit. Entries beyond ``UGVIEW_CACHE_MAX``
(default 8 GiB) are removed least recently used first (:func:`prune_entries`).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import os
import sys
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError, UgviewError, UgviewWarning
from viewer.io.container import ContainerReader, ContainerWriter, detect_kind
from viewer.model import Camera, TetMesh

KIND = "mir"
VERSION = 1
PROJECTION_VERSION = 1  # bump when kernels/mir_project.cl changes what it emits
RECORD = np.dtype([("key", "<u8"), ("zb", "<f4"), ("sf", "<f4"), ("sb", "<f4")])
DEFAULT_CACHE_MAX = 8 << 30


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/ugview``, else ``~/.cache/ugview``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ugview"


def cache_folder(cache_dir: str | Path | None) -> Path:
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UgviewError(f"{d}: cannot create the cache folder ({e.strerror})") from None
    return d


def pixel_of(key: np.ndarray) -> np.ndarray:
    """Pixel ids (u32) of record keys."""
    return (np.asarray(key, np.uint64) >> np.uint64(32)).astype(np.uint32)


def z_front_of(key: np.ndarray) -> np.ndarray:
    """z_front (float32) of record keys: the inverse of ``sortable_f32``."""
    u = (np.asarray(key, np.uint64) & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    top = (u >> np.uint32(31)).astype(bool)
    return np.where(top, u & np.uint32(0x7FFFFFFF), ~u).view(np.float32)


# ------------------------------------------------------------------ meshes
def ugn_fingerprint(path: str | Path) -> str:
    """Content fingerprint of a ``.ugn`` file (its cells' block CRCs, and those of every other
    field and step of a version 2 file: two files that differ only in a field other than the
    default must not share a cache entry of that field; see the module docstring)."""
    with ContainerReader(path, "ugn", versions=(1, 2)) as r:  # .ugn 2: fields and steps too
        a = r.arrays["cells"]
        parts: dict = {"shape": a["shape"], "block": a["block_bytes"], "crc": a["crc32"]}
        others = sorted(n for n in r.arrays if n != "cells")
        if others:
            parts["values"] = [[n, r.arrays[n]["crc32"]] for n in others]
        text = json.dumps(parts)
    return hashlib.sha256(text.encode()).hexdigest()


def _mesh_hash(mesh: TetMesh) -> str:
    """The content of a mesh in memory: points, cells and, since a normalized file holds every
    field of every step, each of them (names, times and values; one field at one step hashes as
    before, so existing cache files stay valid)."""
    h = hashlib.sha256()
    for a in (mesh.points, mesh.scalar, mesh.cells.astype(np.int64)):
        h.update(np.ascontiguousarray(a).tobytes())
    names = mesh.field_names
    if len(names) > 1 or mesh.n_steps > 1:
        h.update(repr((names, [float(t) for t in mesh.times], int(mesh.step or 0))).encode())
        for step in range(mesh.n_steps):
            fields = mesh.step_fields(step)
            for name in names:
                h.update(np.ascontiguousarray(fields[name], np.float32).tobytes())
    return h.hexdigest()


def _file_hash(path: Path) -> str:
    """A cheap identity of an importable file: resolved path, size, modification time."""
    st = path.stat()
    return hashlib.sha256(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()


def prepare_ugn(source: str | Path | TetMesh, cache_dir: Path, memory: int, progress: bool = True) -> Path:
    """The ``.ugn`` to render: ``source`` itself (verified), or its normalized copy in the cache
    (made once, checked against the source's content before every use; see :func:`derived_path`)."""
    from viewer.preprocess.normalize import normalize

    if not isinstance(source, TetMesh):
        path = Path(source)
        if not path.exists():
            raise UgviewError(f"{path}: no such file")
        kind = detect_kind(path)
        if kind == "ugn":
            source_hash(path, cache_dir)  # every block verified (once per change of the file)
            return path
        if kind in ("ugc", "mir"):
            raise UgviewError(f"{path}: is a .{kind} file; MIR renders a mesh (.ugm, .ugn or importable)")
    return derived_path(source, "ugn", cache_dir,
                        lambda src, out: normalize(src, out, memory=memory, tmpdir=cache_dir, progress=progress))


# ------------------------------------------------------- trust: content hashes, verified files
MEMO_NAME = "verified.json"
ANY_VERSION = tuple(range(1, 256))  # verification reads blocks only; the format's reader checks its version
MEMO_ENTRIES = 1024
_memo_lock = threading.Lock()
_process_memo: dict[str, str] = {}


def _identity(path: Path) -> str:
    """What must stay the same for a verified file to count as verified: path, device, inode,
    size, modification time (ns)."""
    st = os.stat(path)
    return f"{os.path.realpath(path)}|{st.st_dev}|{st.st_ino}|{st.st_size}|{st.st_mtime_ns}"


def _memo_path(cache_dir: Path) -> Path:
    return Path(cache_dir) / MEMO_NAME


def _memo_load(cache_dir: Path) -> dict[str, str]:
    try:
        with open(_memo_path(cache_dir), "rb") as f:
            d = json.loads(f.read(8 << 20))
    except (OSError, ValueError, RecursionError):
        return {}
    if not isinstance(d, dict):
        return {}
    return {k: v for k, v in d.items() if isinstance(k, str) and isinstance(v, str)}


def _memo_get(cache_dir: Path, path: Path) -> str | None:
    try:
        ident = _identity(path)
    except OSError:
        return None
    with _memo_lock:
        hit = _process_memo.get(ident)
    return hit if hit is not None else _memo_load(cache_dir).get(ident)


def remember_verified(cache_dir: Path, path: Path, value: str) -> None:
    """Record that ``path``, as it is now, was verified and holds ``value`` (a content hash)."""
    from viewer.io.atomic import atomic_file

    try:
        ident = _identity(path)
    except OSError:
        return
    with _memo_lock:
        _process_memo[ident] = value
        d = _memo_load(cache_dir)
        d.pop(ident, None)
        d[ident] = value
        prefix = ident.split("|", 1)[0] + "|"
        d = {k: v for k, v in d.items() if not k.startswith(prefix) or k == ident}  # older states of it
        items = list(d.items())[-MEMO_ENTRIES:]
        with contextlib.suppress(UgviewError, OSError):
            with atomic_file(_memo_path(cache_dir)) as f:
                f.write(json.dumps(dict(items)).encode())


def forget_verified(cache_dir: Path, path: Path) -> None:
    with contextlib.suppress(OSError), _memo_lock:
        _process_memo.pop(_identity(path), None)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while True:
                b = f.read(8 << 20)
                if not b:
                    break
                h.update(b)
    except OSError as e:
        raise UgviewError(f"{path}: cannot read ({e.strerror})") from None
    return h.hexdigest()


def _verified_hash(path: Path) -> str:
    """Read all of ``path`` and return its content hash; a corrupt own file raises FormatError."""
    kind = detect_kind(path)
    if kind in ("ugm", "ugn", "ugc"):
        with ContainerReader(path, kind, versions=ANY_VERSION) as r:  # its own reader checks the version
            r.verify()  # every block's CRC-32
            if kind == "ugm" and isinstance(r.meta.get("content_hash"), str):
                return r.meta["content_hash"]
        if kind == "ugn":
            return ugn_fingerprint(path)
    return _sha256_file(path)


def source_hash(path: str | Path, cache_dir: Path) -> str:
    """The content hash of an input, read and verified whole the first time it is seen in this
    state (path, device, inode, size, mtime), remembered after. A corrupt own file raises."""
    path = Path(path)
    hit = _memo_get(cache_dir, path)
    if hit is not None:
        return hit
    value = _verified_hash(path)
    remember_verified(cache_dir, path, value)
    return value


def _problem_with(out: Path, kind: str, want: str) -> str | None:
    """Why the derived file ``out`` cannot be used for a source of content hash ``want``, or None."""
    if kind == "ugc":  # metacells of an older format (version 1) are made again
        from viewer.io.ugc import VERSION as UGC_VERSION

        with open(out, "rb") as f:  # the preamble: magic (8 bytes), version (u32)
            if int.from_bytes(f.read(12)[8:12], "little") != UGC_VERSION:
                return "is of an older format"
    if _memo_get(out.parent, out) == f"{kind}:{want}":
        return None
    try:
        with ContainerReader(out, kind, versions=ANY_VERSION) as r:
            got = r.meta.get("source_content_hash")
            if got != want:
                return "was made from another mesh"
            r.verify()
    except FormatError as e:
        return f"is damaged ({e.problem})"
    remember_verified(out.parent, out, f"{kind}:{want}")
    return None


def _warn_rebuild(path: Path, problem: str) -> None:
    warnings.warn(UgviewWarning(f"cache file {path} {problem}; removed, made again"), stacklevel=3)


def derived_lookup(source: str | Path | TetMesh, kind: str, cache_dir: Path,
                   build: Callable[[str | Path | TetMesh, Path], object]) -> tuple[Path, bool]:
    """``(path, hit)`` of the file of ``kind`` (``'ugn'``, ``'ugc'``) derived from ``source`` in the cache.

    The name is the source's content hash (:func:`source_hash`; for a mesh in memory, a hash
    of its arrays). An existing file is used only when it records that hash as its
    ``source_content_hash`` and every block verifies (once per change of the file); else it
    is removed and ``build(src, out)`` makes it again, with one warning. ``src`` is what to
    build from, carrying the hash to record: the ``.ugm`` path itself, or the mesh (an
    importable file is loaded) with ``meta["content_hash"]`` set.
    """
    cache_dir = Path(cache_dir)
    if isinstance(source, TetMesh):
        want, path = _mesh_hash(source), None
    else:
        path = Path(source)
        want = source_hash(path, cache_dir)
    out = cache_dir / f"{want[:40]}.{kind}"
    if out.exists():
        problem = _problem_with(out, kind, want)
        if problem is None:
            return out, True
        _warn_rebuild(out, problem)
        forget_verified(cache_dir, out)
        with contextlib.suppress(OSError):
            out.unlink()
    if path is not None and detect_kind(path) == "ugm":
        src: str | Path | TetMesh = path  # its recorded content hash is ``want``
    else:
        if path is not None:
            from viewer.io import load

            mesh = load(str(path))
        else:
            assert isinstance(source, TetMesh)  # path is None only for a mesh in memory
            mesh = source
        src = copy.copy(mesh)
        src.meta = {**getattr(mesh, "meta", {}), "content_hash": want}
    build(src, out)
    remember_verified(cache_dir, out, f"{kind}:{want}")
    return out, False


def derived_path(source: str | Path | TetMesh, kind: str, cache_dir: Path,
                 build: Callable[[str | Path | TetMesh, Path], object]) -> Path:
    """The path of :func:`derived_lookup`."""
    return derived_lookup(source, kind, cache_dir, build)[0]


# ----------------------------------------------------------------- entries
def entry_key(fingerprint: str, camera: Camera, width: int, height: int, interp: bool = False) -> dict[str, Any]:
    """What an entry is made of; ``interp``: it keeps the re-interpolation data (another entry)."""
    key = {"format": VERSION, "projection": PROJECTION_VERSION, "mesh": fingerprint,
           "camera": camera.to_dict(), "width": int(width), "height": int(height)}
    if interp:
        key["interp"] = 1
    return key


def key_digest(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def entry_path(cache_dir: Path, key: dict[str, Any]) -> Path:
    return cache_dir / f"{key_digest(key)[:40]}.mir"


INTERP_WORDS = 7  # u32 words of an ``interp`` row (viewer.render.mir_fields)


class EntryWriter:
    """Streams sorted records into a new cache entry and counts records per row.

    With ``interp``, :meth:`append` takes wide records (RECORD followed by the 7-word
    ``interp`` column, :data:`viewer.render.mir_fields.WIDE`): the records go to the entry
    as they come, the interp rows to a file beside it, copied in after the records.
    """

    def __init__(self, path: Path, key: dict[str, Any], meta: dict[str, Any], interp: bool = False) -> None:
        self.path, self.key = path, key
        self._aux_path = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.interp")
        self._aux: Any = open(self._aux_path, "wb") if interp else None
        self.width, self.height = key["width"], key["height"]
        self._w = ContainerWriter(path, KIND, VERSION)
        self._w.meta.update(meta)
        self._w.meta.update({"key": key, "digest": key_digest(key)})
        self._rows = np.zeros(self.height, np.int64)
        self._last = -1
        self.n = 0

    def __enter__(self) -> EntryWriter:
        self._w.__enter__()
        self._w.begin_array("records", RECORD)
        return self

    def append(self, recs: np.ndarray) -> None:
        if not len(recs):
            return
        if self._aux is not None:
            rows = np.ascontiguousarray(recs).view(np.uint32).reshape(len(recs), -1)
            self._aux.write(np.ascontiguousarray(rows[:, 5:5 + INTERP_WORDS]).data)
            recs = rows[:, :5].copy().view(RECORD).reshape(len(recs))
        first = int(recs["key"][0])
        if first < self._last:
            raise RuntimeError("internal error: intersection records out of order")
        self._last = int(recs["key"][-1])
        self._rows += np.bincount(pixel_of(recs["key"]) // np.uint32(self.width), minlength=self.height)
        self._w.append(recs)
        self.n += len(recs)

    def append_rows(self, recs: np.ndarray, row0: int, rows: np.ndarray) -> None:
        """:meth:`append` of records whose per-row counts the caller knows: ``rows[i]`` records of
        row ``row0 + i`` (the banded build's; no pass over the keys to count them)."""
        if not len(recs):
            return
        if self._aux is not None:
            raise RuntimeError("internal error: counted rows of wide records")
        first = int(recs["key"][0])
        if first < self._last or int(rows.sum()) != len(recs):
            raise RuntimeError("internal error: intersection records out of order")
        self._last = int(recs["key"][-1])
        self._rows[row0:row0 + len(rows)] += rows
        self._w.append(recs)
        self.n += len(recs)

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:
        try:
            if et is None:
                self._w.end_array()
                offsets = np.zeros(self.height + 1, np.uint64)
                np.cumsum(self._rows, out=offsets[1:].view(np.int64))
                self._w.add_array("row_offsets", offsets)
                self._w.meta["n_records"] = self.n
                if self._aux is not None:
                    self._copy_interp()
        except BaseException:
            self._drop_aux()
            self._w.__exit__(*sys.exc_info())
            raise
        self._drop_aux()
        self._w.__exit__(et, ev, tb)
        if et is None:  # written and renamed: its first use need not read it all again
            remember_verified(self.path.parent, self.path, "mir:" + key_digest(self.key))


    def _copy_interp(self) -> None:
        self._aux.close()
        self._w.begin_array("interp", np.dtype("<u4"), (INTERP_WORDS,))
        step = 1 << 18
        with open(self._aux_path, "rb") as f:
            while True:
                rows = np.fromfile(f, np.uint32, count=step * INTERP_WORDS)
                if not len(rows):
                    break
                self._w.append(rows.reshape(-1, INTERP_WORDS))
        self._w.end_array()

    def _drop_aux(self) -> None:
        if self._aux is not None:
            self._aux.close()
            with contextlib.suppress(OSError):
                self._aux_path.unlink()
            self._aux = None


class MirEntry:
    """A checked, open cache entry: meta, row offsets, and chunked record reads.

    Parameters
    ----------
    path : the ``.mir`` file
    expect : the key it must have (None: any, e.g. ``ugview composite ENTRY``)
    """

    def __init__(self, path: str | Path, expect: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self._r = ContainerReader(self.path, KIND, versions=(VERSION,))
        try:
            self._check(expect)
        except BaseException:
            self._r.close()
            raise

    def _fail(self, problem: str) -> FormatError:
        return FormatError(self.path, problem)

    def _check(self, expect: dict[str, Any] | None) -> None:
        m = self._r.meta
        key = m.get("key")
        if not isinstance(key, dict) or key_digest(key) != m.get("digest"):
            raise self._fail("cache entry key does not match its digest (corrupt or foreign entry)")
        if key.get("format") != VERSION or key.get("projection") != PROJECTION_VERSION:
            raise self._fail("cache entry was made by another ugview version (stale); render again")
        if expect is not None and key != expect:
            raise self._fail("cache entry is for another mesh, camera or image size (stale or foreign)")
        if "records" not in self._r.arrays or "row_offsets" not in self._r.arrays:
            raise self._fail("cache entry lacks its arrays (corrupt)")
        if self._r.dtype("records") != RECORD:
            raise self._fail("cache entry records have the wrong layout")
        self.key = key
        self.width, self.height = int(key["width"]), int(key["height"])
        self.row_offsets = self._r.read("row_offsets").astype(np.int64)
        n = self._r.rows("records")
        if (len(self.row_offsets) != self.height + 1 or self.row_offsets[0] != 0
                or self.row_offsets[-1] != n or np.any(np.diff(self.row_offsets) < 0)):
            raise self._fail("cache entry row offsets disagree with its records (corrupt)")
        if "interp" in self._r.arrays:
            a = self._r.arrays["interp"]
            if (a["dtype"] != np.dtype("<u4") or tuple(a["shape"]) != (n, INTERP_WORDS)
                    or not isinstance(m.get("fields"), dict)):
                raise self._fail("cache entry re-interpolation data disagree with its records (corrupt)")
        self.camera = Camera.from_dict(key["camera"])
        self.meta = m

    @property
    def n_records(self) -> int:
        return int(self.row_offsets[-1])

    @property
    def nbytes(self) -> int:
        return self.n_records * RECORD.itemsize

    def read(self, start: int, stop: int) -> np.ndarray:
        return self._r.read_rows("records", start, stop)

    def records_location(self) -> tuple[int, int]:
        """(file descriptor, byte offset of record 0) of the open entry: where a reader that maps
        the file (:meth:`viewer.render.mir.MirView._band_file_mapped`) finds the records; as with
        :meth:`read_into`, only for an entry verified whole in its present state."""
        return self._r._f.fileno(), int(self._r.arrays["records"]["offset"])

    def read_into(self, start: int, stop: int, out: np.ndarray) -> None:
        """Records ``[start, stop)`` read straight into ``out`` (RECORD, at least that long), their
        CRCs **not** checked: only for an entry verified whole in its present state (the cache's
        memo), like :meth:`viewer.render.mir.MirView._blocks`."""
        a = self._r.arrays["records"]
        nbytes = (stop - start) * RECORD.itemsize
        f = self._r._f
        f.seek(int(a["offset"]) + start * RECORD.itemsize)
        mv = out.reshape(-1).view(np.uint8).data[:nbytes]
        got = 0
        while got < nbytes:
            k = f.readinto(mv[got:])
            if not k:
                raise FormatError(self.path, "truncated while reading")
            got += k

    @property
    def has_interp(self) -> bool:
        """Whether the entry keeps what re-interpolates another field or step (mir_fields)."""
        return "interp" in self._r.arrays

    @property
    def fields(self) -> dict[str, Any]:
        """The meta ``fields`` (path, content_hash, names, times, field, step) or {}."""
        f = self.meta.get("fields")
        return f if isinstance(f, dict) and self.has_interp else {}

    def read_interp(self, start: int, stop: int) -> np.ndarray:
        """``interp`` rows ``[start, stop)``: u32 (k, 7)."""
        return self._r.read_rows("interp", start, stop)

    def check_source(self) -> None:
        """Refuse an entry whose source ``.ugn`` still exists but has changed since (stale)."""
        src = self.meta.get("source")
        if src and Path(src).exists():
            try:
                now = ugn_fingerprint(src)
            except FormatError:
                return
            if now != self.key["mesh"]:
                raise self._fail(f"stale cache entry: its mesh {src} has changed since; render it again")

    def close(self) -> None:
        self._r.close()

    def __enter__(self) -> MirEntry:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def find_entry(path: Path, key: dict[str, Any]) -> MirEntry | None:
    """The entry at ``path`` if it exists, is sound and has exactly ``key``; else None (rebuild).

    A hit is touched, so :func:`prune_entries` keeps recently used entries longest.
    A corrupt or foreign file under the entry's name is a miss with one warning (the caller
    removes it and renders again); every block is verified the first time an entry is used in
    its current state (path, device, inode, size, mtime), remembered after.
    """
    if not path.exists():
        return None
    want = "mir:" + key_digest(key)
    try:
        entry = MirEntry(path, expect=key)
    except FormatError as e:
        _warn_rebuild(path, f"is damaged or foreign ({e.problem})")
        return None
    if _memo_get(path.parent, path) != want:
        try:
            entry._r.verify()
        except FormatError as e:
            entry.close()
            _warn_rebuild(path, f"is damaged ({e.problem})")
            return None
        except BaseException:
            entry.close()
            raise
        remember_verified(path.parent, path, want)
    with contextlib.suppress(OSError):
        os.utime(path)
        remember_verified(path.parent, path, want)  # utime changed its mtime
    return entry


def touch_entry(path: Path) -> None:
    """Mark an entry used now (its mtime: ``composite --last``, :func:`prune_entries`), keeping it
    verified if it was (the memo is keyed by the mtime too: a later composite streams it unchecked)."""
    path = Path(path)
    was = _memo_get(path.parent, path)
    with contextlib.suppress(OSError):
        os.utime(path)
        if was is not None:
            remember_verified(path.parent, path, was)


def cache_limit() -> int:
    """Bytes of ``.mir`` entries a cache folder may hold: ``UGVIEW_CACHE_MAX`` (e.g. ``20G``), else 8 GiB."""
    text = os.environ.get("UGVIEW_CACHE_MAX", "").strip().upper()
    if not text:
        return DEFAULT_CACHE_MAX
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}.get(text[-1:], 1)
    try:
        return int(float(text.rstrip("KMGTB") or "0") * mult)
    except ValueError:
        raise UgviewError(f"UGVIEW_CACHE_MAX={text!r} is not a size (e.g. 8G)") from None


def prune_entries(folder: Path, keep: Path | None = None, limit: int | None = None) -> int:
    """Remove the least recently used ``.mir`` entries until the folder's entries fit ``limit``.

    ``keep`` (the entry just made or used) is never removed. Returns the bytes freed.
    Every view makes its own entry (each can be gigabytes), so without a bound the
    cache would fill the disk.
    """
    limit = cache_limit() if limit is None else limit
    entries = []
    for p in folder.glob("*.mir"):
        with contextlib.suppress(OSError):
            st = p.stat()
            entries.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in entries)
    freed = 0
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= limit:
            break
        if keep is not None and p.resolve() == Path(keep).resolve():
            continue
        with contextlib.suppress(OSError):
            p.unlink()
            total -= size
            freed += size
    return freed
