"""One external merge sort for every out-of-core pass (docs/design.md section 3).

Normalization, metacell construction, subdivision and the MIR renderer's
intersection sort all sort NumPy structured records that may not fit in
memory. :func:`external_sort` cuts the input into sorted *runs* of budget
size, writes them to temporary files, and merges them k ways **block by
block**: from every run's current block it takes the records whose key is not
past the smallest of the blocks' last keys, sorts that batch with a stable
``argsort`` and emits it. No Python loop ever runs per record.

The sort is stable (equal keys keep their input order), so callers can build
keys from a few fields and rely on input order for the rest.

Examples
--------
>>> import numpy as np, tempfile
>>> rec = np.zeros(1000, dtype=[("k", "<u4"), ("v", "<f4")])
>>> rec["k"] = np.random.default_rng(0).integers(0, 50, 1000)
>>> out = np.concatenate(list(external_sort([rec], lambda r: r["k"], 8 << 10, tempfile.gettempdir())))
>>> bool(np.all(np.diff(out["k"].astype(int)) >= 0))
True
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TypeVar

import numpy as np

from viewer.errors import UgviewError
from viewer.io.atomic import (
    TMP_TAG,
    clean_stale_temporaries,
    disk_error,
    open_exclusive,
    write_array,
)
from viewer.progress import maybe_bar

KeyFunc = Callable[[np.ndarray], np.ndarray]
T = TypeVar("T")

MAX_FAN_IN = 256  # more runs than this are merged in several passes
# Smallest merge block worth a batch: each batch costs a few NumPy calls per run, so a small budget
# merges fewer runs at a time (more passes) rather than many runs through tiny blocks.
MIN_BLOCK = 2048
_INDEX_BYTES = 8  # argsort's int64 result, per record


def sortable_f32(x: np.ndarray) -> np.ndarray:
    """Map float32 values to uint32 so that unsigned order equals float order.

    Positive floats get the sign bit set; negative floats are bit-inverted
    (so -0.0 sorts just below +0.0). NaN sorts above +inf.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.array([3.5, -1.0, 0.0, -7.25, 2.0], dtype=np.float32)
    >>> bool(np.array_equal(np.argsort(sortable_f32(x)), np.argsort(x)))
    True
    """
    u = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    neg = (u >> np.uint32(31)).astype(bool)
    return np.where(neg, ~u, u | np.uint32(0x80000000))


def pack_key(hi: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """One uint64 key ordered by ``hi`` first and ``lo`` second (both uint32 ranges).

    Examples
    --------
    >>> import numpy as np
    >>> pack_key(np.array([1, 0], np.uint32), np.array([0, 5], np.uint32)).tolist()
    [4294967296, 5]
    """
    return (np.asarray(hi).astype(np.uint64) << np.uint64(32)) | np.asarray(lo).astype(np.uint32).astype(np.uint64)


def background(items: Iterable[T], depth: int = 1) -> Iterator[T]:
    """``items`` produced on a worker thread, at most ``depth`` ahead of the consumer.

    The passes are NumPy work that mostly releases the GIL (sorts, gathers, file reads and
    writes), so a producer stage (a merge and its gather) on the worker and the consumer (the
    next sort's runs) on the caller's thread use two cores. An exception in the producer is
    raised in the consumer; a consumer that stops early (an error, Ctrl-C) stops the producer
    and waits for it, so its temporary files are gone when this generator is closed.

    >>> list(background(iter(range(5))))
    [0, 1, 2, 3, 4]
    """
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    done = object()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        it = iter(items)
        try:
            for item in it:
                if not put((None, item)):
                    break
            else:
                put((None, done))
        except BaseException as e:  # handed to the consumer
            put((e, None))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    worker = threading.Thread(target=run, name="ugview-stage", daemon=True)
    worker.start()
    try:
        while True:
            err, item = q.get()
            if err is not None:
                raise err
            if item is done:
                return
            yield item
    finally:
        stop.set()
        worker.join()


def announce(message: str) -> None:
    """One line on stderr saying what a long step is building, where its progress bars show
    (a terminal, or UGVIEW_PROGRESS set; never when quiet): a render that builds metacells or a
    normalized file first says so before the bars start."""
    import os
    import sys

    from viewer import progress as _progress

    if _progress._quiet or not (sys.stderr.isatty() or os.environ.get("UGVIEW_PROGRESS")):
        return
    from tqdm import tqdm

    tqdm.write(f"ugview: {message}", file=sys.stderr)


def source_name(mesh: object) -> str:
    """A mesh source as messages name it: its file name, or 'the mesh' for one in memory."""
    return Path(mesh).name if isinstance(mesh, (str, Path)) else "the mesh"


def work_folder(out_path: str | Path, tmpdir: str | Path | None = None) -> Path:
    """The folder for a pass's temporaries: ``tmpdir``, else the output's folder (which must exist).

    Stale temporaries of killed runs there are removed first.
    """
    out = Path(out_path)
    folder = Path(tmpdir) if tmpdir is not None else (out.parent if str(out.parent) else Path("."))
    if not folder.is_dir():
        raise UgviewError(f"{out}: folder {folder} " +
                          ("is a file, not a folder" if folder.exists() else "does not exist"))
    clean_stale_temporaries(folder)
    return folder


def display_folder(path: str | Path) -> Path:
    """The folder to name in messages: ``path`` without our private temporary folders below it."""
    p = Path(path)
    while TMP_TAG in p.name and p.parent != p:
        p = p.parent
    return p


@contextlib.contextmanager
def private_folder(base: str | Path, tag: str) -> Iterator[Path]:
    """A fresh folder ``.ug<tag>.ugtmp-<pid>.*`` in ``base``, removed however the block ends.

    The pid after the tag lets :func:`~viewer.io.atomic.clean_stale_temporaries` remove it
    after a SIGKILL; failing to make it (a read-only or full folder) is one clear error.
    """
    try:
        path = Path(tempfile.mkdtemp(prefix=f".ug{tag}{TMP_TAG}{os.getpid()}.", dir=base))
    except OSError as e:
        raise disk_error(display_folder(base), e, temporary=True) from None
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _record_cost(dtype: np.dtype, key_bytes: int) -> int:
    # one copy in a buffer, one in the sorted output, its key and its argsort index; plain values
    # sorted as they are (key_bytes 0): a merge block and its batch, sorted in place, within half
    # the budget (what the records' merge holds of them: the rest is the stages around a merge)
    if not key_bytes:
        return 4 * dtype.itemsize
    return 2 * dtype.itemsize + key_bytes + _INDEX_BYTES


def _take(recs: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``recs[order]``; structured records are moved as rows of a 2-D integer view.

    NumPy gathers a structured array element by element through its generic copy;
    ``take`` along axis 0 of an (n, itemsize / 4) uint32 view moves each row as one
    block, about 3x faster for 16 to 24 byte records (measured for MIR's 20-byte ones).
    """
    size = recs.dtype.itemsize
    if recs.dtype.names is None or not recs.flags.c_contiguous or recs.ndim != 1 or size % 4:
        return recs[order]
    rows = recs.view(np.uint32).reshape(len(recs), size // 4)
    return np.take(rows, order, axis=0).view(recs.dtype).reshape(len(order))


def stable_argsort(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")``, faster for integer keys that leave room for an index.

    NumPy's stable argsort is a timsort or radix sort; its plain ``sort`` of uint64 is
    vectorized (AVX-512/AVX2 here: 14x faster than the stable argsort of 1 M keys). Where
    ``key << b | index`` fits 64 bits (``b`` bits for the indices), sorting those packed
    values gives the stable order, ties broken by index. Other keys take the argsort.

    >>> stable_argsort(np.array([3, 1, 3, 0, 1], np.uint64)).tolist()
    [3, 1, 4, 0, 2]
    """
    n = len(keys)
    if n < 64 or keys.dtype.kind not in "ui" or keys.dtype.itemsize > 8:
        return np.argsort(keys, kind="stable")
    bits = max(1, int(n - 1).bit_length())
    hi = int(keys.max())
    if (keys.dtype.kind == "i" and int(keys.min()) < 0) or hi >> (64 - bits):
        return np.argsort(keys, kind="stable")
    packed = keys.astype(np.uint64)  # one array of n, shifted and or-ed in place
    np.left_shift(packed, np.uint64(bits), out=packed)
    step = 1 << 16
    index = np.arange(step, dtype=np.uint64)
    for i in range(0, n, step):
        part = packed[i:i + step]
        part |= index[:len(part)]
        index += np.uint64(step)
    packed.sort()
    packed &= np.uint64((1 << bits) - 1)
    return packed.view(np.int64)


def _sort_run(buf: np.ndarray, key: KeyFunc | None) -> np.ndarray:
    if key is None:
        buf.sort()
        return buf
    order = stable_argsort(np.asarray(key(buf)))
    return _take(buf, order)


class _RunReader:
    """Reads one sorted run file block by block (plain reads, no mmap)."""

    def __init__(self, path: Path, dtype: np.dtype, n: int, block: int, key: KeyFunc | None) -> None:
        self.f = open(path, "rb")
        self.dtype, self.left, self.block, self.key = dtype, n, block, key
        self.recs = np.empty(0, dtype)
        self.keys = np.empty(0, np.uint64)
        self.refill()

    def refill(self) -> None:
        """Load the next block when the current one is used up."""
        if len(self.recs) or not self.left:
            return
        take = min(self.block, self.left)
        self.recs = np.fromfile(self.f, dtype=self.dtype, count=take)
        if len(self.recs) != take:
            raise UgviewError(f"{self.f.name}: temporary sort run is truncated (removed or overwritten "
                              "while the sort ran)")
        self.left -= take
        self.keys = self.recs if self.key is None else self.key(self.recs)

    @property
    def done(self) -> bool:
        return not len(self.recs) and not self.left

    def take_upto(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        r, k = self.recs[:count], self.keys[:count]
        self.recs, self.keys = self.recs[count:], self.keys[count:]
        return r, k

    def close(self) -> None:
        self.f.close()


def _merge_runs(paths: list[tuple[Path, int]], dtype: np.dtype, key: KeyFunc | None, memory: int,
                key_bytes: int) -> Iterator[np.ndarray]:
    """k-way merge of sorted runs (in input order, for stability), one vectorized batch at a time."""
    k = len(paths)
    block = max(1, memory // ((k + 2) * _record_cost(dtype, key_bytes)))
    readers = [_RunReader(p, dtype, n, block, key) for p, n in paths]
    try:
        while True:
            live = [r for r in readers if not r.done]
            if not live:
                return
            yield _merge_batch(live, key is None)
            for r in live:
                r.refill()
    finally:
        for r in readers:
            r.close()


def _merge_batch(live: list[_RunReader], plain: bool = False) -> np.ndarray:
    """All records that can be emitted now, sorted.

    ``bound`` is the smallest last key among blocks whose run continues on disk.
    Runs before the first run ending exactly at ``bound`` take keys <= bound;
    that run takes its whole block; later runs take keys < bound only, because
    the bounding run may still hold equal keys that must come first (stability).
    """
    limiting = [i for i, r in enumerate(live) if r.left]
    if not limiting:
        counts = [len(r.recs) for r in live]
    else:
        lasts = [live[i].keys[-1] for i in limiting]
        bound = min(lasts)
        first = limiting[int(np.argmin(np.array(lasts)))]  # argmin picks the first of equals
        counts = [len(r.recs) if i == first else
                  int(np.searchsorted(r.keys, bound, side="right" if i < first else "left"))
                  for i, r in enumerate(live)]
    parts = [r.take_upto(c) for r, c in zip(live, counts, strict=True) if c]
    recs = np.concatenate([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
    if len(parts) == 1:
        return recs.copy()
    if plain:  # the values are the keys: one in-place sort of the fresh concatenation
        recs.sort()
        return recs
    keys = np.concatenate([p[1] for p in parts])
    return _take(recs, stable_argsort(keys))


class _RunStore:
    """Temporary run files in a private folder that is removed however the sort ends."""

    def __init__(self, tmpdir: str | Path | None) -> None:
        base = Path(tmpdir) if tmpdir is not None else Path(tempfile.gettempdir())
        clean_stale_temporaries(base)  # runs left by a killed sort
        # The name carries our pid after TMP_TAG, so clean_stale_temporaries finds it if we are killed.
        self.base = display_folder(base)  # named in errors
        try:
            self.dir = Path(tempfile.mkdtemp(prefix=f".ugsort{TMP_TAG}{os.getpid()}.", dir=base))
        except OSError as e:
            raise disk_error(self.base, e, temporary=True) from None
        self.count = 0

    def write(self, recs: np.ndarray) -> tuple[Path, int]:
        path = self.dir / f"run{self.count:06d}"
        self.count += 1
        try:
            with open_exclusive(path) as f:  # O_EXCL | O_NOFOLLOW in the private folder
                write_array(f, recs, self.base, temporary=True)
        except OSError as e:  # open or close failed (the write itself raises UgviewError)
            raise disk_error(self.base, e, temporary=True) from None
        return path, len(recs)

    def remove(self, path: Path) -> None:
        with contextlib.suppress(OSError):
            path.unlink()

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def _drain(buf: list[np.ndarray]) -> np.ndarray:
    """Concatenate and forget the pieces, so only one copy is alive while sorting."""
    arr = np.concatenate(buf) if len(buf) > 1 else buf[0].copy()
    buf.clear()
    return arr


def _form_runs(chunks: Iterable[np.ndarray], key: KeyFunc | None, run_len: int,
               store_factory: Callable[[], _RunStore]) -> tuple[list[tuple[Path, int]], np.ndarray | None,
                                                                  _RunStore | None, np.dtype | None]:
    """Cut the input into sorted runs; a single run stays in memory (no temp files)."""
    if key is None:
        return _form_plain_runs(chunks, run_len, store_factory)
    buf: list[np.ndarray] = []
    filled = 0
    runs: list[tuple[Path, int]] = []
    store: _RunStore | None = None
    dtype = None
    for chunk in chunks:
        chunk = np.asarray(chunk)
        dtype = chunk.dtype
        while len(chunk):
            take = min(len(chunk), run_len - filled)
            buf.append(chunk[:take])
            filled += take
            chunk = chunk[take:]
            if filled == run_len:
                run = _sort_run(_drain(buf), key)
                filled = 0
                store = store or store_factory()
                runs.append(store.write(run))
                del run
    tail = _sort_run(_drain(buf), key) if buf else None
    if tail is not None and runs:
        assert store is not None
        runs.append(store.write(tail))
        tail = None
    return runs, tail, store, dtype


def _form_plain_runs(chunks: Iterable[np.ndarray], run_len: int, store_factory: Callable[[], _RunStore]
                     ) -> tuple[list[tuple[Path, int]], np.ndarray | None, _RunStore | None, np.dtype | None]:
    """:func:`_form_runs` of plain values: chunks copied into one run buffer, reused run after run
    (no fresh allocation to fault in), sorted in place."""
    buf: np.ndarray | None = None
    filled = 0
    runs: list[tuple[Path, int]] = []
    store: _RunStore | None = None
    for chunk in chunks:
        chunk = np.asarray(chunk).reshape(-1)
        if buf is None:
            buf = np.empty(run_len, chunk.dtype)
        while len(chunk):
            take = min(len(chunk), run_len - filled)
            buf[filled:filled + take] = chunk[:take]
            filled += take
            chunk = chunk[take:]
            if filled == run_len:
                buf.sort()
                store = store or store_factory()
                runs.append(store.write(buf))
                filled = 0
    if buf is None:
        return runs, None, store, None
    tail = buf[:filled]
    tail.sort()
    if runs and filled:
        assert store is not None
        runs.append(store.write(tail))
    return runs, (None if runs else tail), store, buf.dtype


def external_sort(chunks: Iterable[np.ndarray], key: KeyFunc | None, memory: int, tmpdir: str | Path | None = None,
                  progress: str | None = None, out_records: int | None = None) -> Iterator[np.ndarray]:
    """Sort structured records that need not fit in memory; yield them in sorted chunks.

    Parameters
    ----------
    chunks : iterable of structured (or plain) 1-D arrays, all of one dtype
    key : maps a chunk of records to a 1-D sortable key array (same length); None: plain integer
        values sorted as they are, in place (``np.sort``, no argsort or gather; equal
        values are alike, so the order is the stable one), a run a budget's worth of them
    memory : budget in bytes for the sort's buffers (runs, merge blocks, keys, indices)
    tmpdir : folder for the temporary run files (a private sub-folder is made and always removed)
    progress : description for a progress bar over the merged records, or None
    out_records : largest chunk yielded when everything fits one run (default: the run length),
        and with ``key=None`` by the merge too

    Yields
    ------
    numpy.ndarray
        Consecutive sorted pieces; their concatenation is the stably sorted input.
    """
    it = iter(chunks)
    first = next(it, None)
    while first is not None and len(first) == 0:
        first = next(it, None)
    if first is None:
        return
    if key is None and first.dtype.kind not in "ui":
        raise TypeError("key=None sorts plain integers, not structured records or floats")
    key_bytes = 0 if key is None else np.asarray(key(first[:1])).dtype.itemsize
    run_len = max(1, memory // (first.dtype.itemsize if key is None else _record_cost(first.dtype, key_bytes)))
    store: _RunStore | None = None

    def factory() -> _RunStore:
        nonlocal store
        store = _RunStore(tmpdir)
        return store

    try:
        runs, tail, _, dtype = _form_runs(_chain(first, it), key, run_len, factory)
        if tail is not None:
            step = out_records or run_len
            for i in range(0, len(tail), step):
                yield tail[i:i + step]
            return
        assert store is not None and dtype is not None
        merged = _merge_all(runs, store, dtype, key, memory, key_bytes, progress)
        if key is None and out_records:  # a batch of small values is many records downstream
            for out in merged:
                for i in range(0, len(out), out_records):
                    yield out[i:i + out_records]
        else:
            yield from merged
    finally:
        if store is not None:
            store.close()


def _chain(first: np.ndarray, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    yield first
    yield from rest


def _merge_all(runs: list[tuple[Path, int]], store: _RunStore, dtype: np.dtype, key: KeyFunc | None,
               memory: int, key_bytes: int, progress: str | None) -> Iterator[np.ndarray]:
    """Merge passes of at most ``fan_in`` runs until one pass can stream the result."""
    fan_in = max(2, min(MAX_FAN_IN, memory // (_record_cost(dtype, key_bytes) * MIN_BLOCK) - 2))
    while len(runs) > fan_in:
        merged: list[tuple[Path, int]] = []
        for g in range(0, len(runs), fan_in):
            group = runs[g:g + fan_in]
            merged.append(_merge_to_file(group, store, dtype, key, memory, key_bytes))
            for p, _ in group:
                store.remove(p)
        runs = merged
    with maybe_bar(progress, sum(n for _, n in runs), unit="rec") as pb:
        for out in _merge_runs(runs, dtype, key, memory, key_bytes):
            pb.update(len(out))
            yield out


def _merge_to_file(group: list[tuple[Path, int]], store: _RunStore, dtype: np.dtype, key: KeyFunc | None,
                   memory: int, key_bytes: int) -> tuple[Path, int]:
    path = store.dir / f"run{store.count:06d}"
    store.count += 1
    n = 0
    try:
        with open_exclusive(path) as f:
            for out in _merge_runs(group, dtype, key, memory, key_bytes):
                write_array(f, out, store.base, temporary=True)
                n += len(out)
    except OSError as e:
        raise disk_error(store.base, e, temporary=True) from None
    return path, n
