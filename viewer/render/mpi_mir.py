"""Distributed MIR over MPI (mpi4py): projection by cells, sort and composite by rows of pixels.

As the Design of issue 14 (docs/distributed.md):

1. **Cells**: rank ``r`` of ``N`` projects a range of the normalized cells of the shared ``.ugn``
   with the single process's :class:`~viewer.render.mir_build.Projector`: whole blocks of
   :data:`CELL_BLOCK` cells, cut so that the ranges cost about the same by the estimate of 2.
   (:func:`cell_cuts`: the expected records, plus a little a cell).
2. **Pixel ranges**: every rank first estimates the records of each image row from the screen
   boxes of its cells (:func:`screen_rows` of every 4th cell, on the host, no projection; within 1 %
   of the true total on Blunt Fin, the 2-rank cut within 3 % of even, where a sample of 16 K
   cells in slices was 20 % to 80 % off); the ranks sum it (an all-reduce) and cut the rows into
   ``N`` ranges of about equal weight (records, plus a little per pixel: :func:`row_cuts`).
   Rank ``k`` owns rows ``[cuts[k], cuts[k + 1])``. The ranges are whole rows, so each rank's
   part is an ordinary MIR cache entry whose other rows are empty.
3. **Bounded rounds, no lock-step**: each rank sends each record to the rank owning its pixel
   in rounds of at most ``memory / 16 / N`` bytes of its own records, grouped by destination: a
   message (``Isend`` of numpy buffers, no pickling) to each other rank, its own part straight to
   its sort; whatever the others sent is received as it arrives (``Improbe`` / ``Mrecv``), so no
   rank waits for another's pace at every round. At most 2 of a rank's rounds are on their way
   at once, so a rank that does not take its records holds the senders up (the memory bound);
   an empty message ends a rank's records, and an error on one rank reaches the others as a
   message that stops their exchange at once. The exchange runs on a thread of its own, up to
   ``memory / 8`` of received records ahead of the sort, with a pool of buffers used again
   (:class:`Rounds`).
4. **Sort**: each rank feeds what it receives to the project's external sort
   (:func:`viewer.preprocess.extsort.external_sort`, within ``memory / 4``), puts the ties in
   the canonical order (:func:`viewer.render.mir_build.canonical_ties`) and writes its part of
   the cache entry. The single process's sorted stream restricted to a rank's rows is exactly
   what that rank writes, so the image is bit for bit the single process's.
5. **Composite**: each rank composites its part (:class:`~viewer.render.mir.MirView`) and
   sends its rows, band by band, to rank 0, which streams them into the sink in row order (a
   rank keeps at most ``memory / 8`` of bands in flight; rank 0 holds one band).

**Cache**: part ``k`` of ``N`` is the entry keyed by the single process's key plus
``{"part": k, "parts": N}`` (its own file, named by that key's digest, in the shared cache
folder); its meta records its ``rows`` and the file names of all ``parts``. A render under the
same ``N`` finds every part and only composites; a part missing or damaged on any rank makes
every rank build its part again. :func:`composite_parts` re-composites such an entry on any
number of ranks (rank ``r`` takes parts ``r, r + size, ...``), one process included.
"""

from __future__ import annotations

import contextlib
import functools
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from viewer.render.stats import RenderStats

TAG_BAND, TAG_CDONE, TAG_STOP = 21, 22, 23
TAG_REC, TAG_FAIL = 24, 25    # the exchange's records (an empty message: the sender's last) and a rank's error
BOX_STRIDE = 4                # the row estimate takes every 4th cell (systematic, not clustered)
EXCHANGE_SHARE = 4            # 1/4 of --memory, taken from the sort's half, for the exchange: what is
                              # queued ahead of the sort (AHEAD_SHARE) and this rank's sends on their way
PROJECT_SHARE = 32            # 1/32 of --memory: a projected batch (the projector's buffer, 2 queued, 1 being filled)
AHEAD_SHARE = 8               # 1/8 of --memory: records received ahead of the sort (on the exchange thread)
PIXEL_WEIGHT = 1 / 8          # a pixel's compositing cost in records (for the row cuts)
CELL_BLOCK = 4096             # cells are split among the ranks in whole blocks (a multiple of BOX_STRIDE)
CELL_COST = 4                 # a cell's projection cost in records besides its records (assumed: the
                              # projector tests about twice a record's pixels in a cell's box)


class PeerFailed(Exception):
    """Another rank reported an error in a round: this rank stops (its own message is the peer's)."""


class Stopped(Exception):
    """Rank 0 stopped the composite (an error there or elsewhere)."""


def _wait(req: Any) -> None:
    delay = 1e-4
    while not req.Test():
        time.sleep(delay)
        delay = min(delay * 2, 2e-3)


# ------------------------------------------------------------------ pixel ranges
def row_cuts(hist: np.ndarray, width: int, parts: int) -> np.ndarray:
    """Rows ``[cuts[k], cuts[k + 1])`` for each of ``parts`` ranks, of about equal weight: the
    expected records of each row plus :data:`PIXEL_WEIGHT` a pixel.

    >>> row_cuts(np.array([0, 0, 100, 100, 0, 0]), 8, 2).tolist()
    [0, 3, 6]
    >>> row_cuts(np.zeros(4), 8, 4).tolist()
    [0, 1, 2, 3, 4]
    """
    w = np.asarray(hist, np.float64) + PIXEL_WEIGHT * width
    cum = np.concatenate([[0.0], np.cumsum(w)])
    targets = cum[-1] * np.arange(1, parts) / parts
    inner = np.searchsorted(cum, targets, side="left")
    cuts = np.concatenate([[0], inner, [len(w)]]).astype(np.int64)
    return np.maximum.accumulate(np.clip(cuts, 0, len(w)))


def cell_range(n: int, rank: int, size: int) -> tuple[int, int]:
    return n * rank // size, n * (rank + 1) // size


def cell_cuts(block_records: np.ndarray, n: int, block: int, parts: int) -> np.ndarray:
    """Cells ``[cuts[k], cuts[k + 1])`` for each of ``parts`` ranks to project, whole blocks of
    ``block`` cells of about equal cost: the expected records of each block (its cells' screen
    boxes) plus :data:`CELL_COST` a cell. An equal number of cells a rank gave one of Blunt Fin x8's
    2 ranks 21 % more records to project than the other, and the rounds go at the slower one's pace.

    >>> cell_cuts(np.array([0, 0, 4096 * 12, 0.]), 4 * 4096, 4096, 2).tolist()
    [0, 8192, 16384]
    >>> cell_cuts(np.zeros(3), 10000, 4096, 4).tolist()
    [0, 4096, 4096, 8192, 10000]
    """
    nb = len(block_records)
    counts = np.full(nb, float(block))
    if nb:
        counts[-1] = n - block * (nb - 1)
    cum = np.concatenate([[0.0], np.cumsum(np.asarray(block_records, np.float64) + CELL_COST * counts)])
    targets = cum[-1] * np.arange(1, parts) / parts
    inner = np.searchsorted(cum, targets, side="left")
    # the block boundary nearer the target
    inner = np.where((inner > 0) & (targets - cum[np.maximum(inner - 1, 0)] < cum[np.minimum(inner, nb)] - targets),
                     inner - 1, inner)
    bounds = np.maximum.accumulate(np.clip(np.concatenate([[0], inner, [nb]]), 0, nb))
    return np.minimum(bounds * block, n).astype(np.int64)


# ------------------------------------------------------------------ rounds
class Rounds:
    """The rounds that move records to the rank owning their pixel (:meth:`received_records`).

    The buffers come from a pool of byte buffers, each used again once nothing refers to it any
    more (a send on its way, or the records the sort holds until it has sorted their run): fresh
    arrays a round (above the process's 1 MiB mmap threshold, so fresh pages every time) cost
    Blunt Fin x8's 2 ranks 0.9 M more page faults than one process. The records' destinations
    and masks are kept from round to round.

    A round's records are grouped straight from the projected batches into the send buffer (no
    staging copy), as bytes: a copy of RECORD, a structured dtype, goes field by field in NumPy
    (14 ns a record, against 1.3 ns for its bytes). The projector's batches come in long runs of
    one destination (Blunt Fin x8 at 1024 x 1024 on 2 ranks: 1 to about 1000 runs in a round of
    419 K records), so a piece whose runs average :data:`RUN_MIN` records or more is grouped by
    copying its runs (3 ns a record), any other by one compress a destination of its records seen
    as 20-byte voids (8 ns a record on 2 ranks), or beyond :data:`PARTITION_MAX` ranks by a take in
    the stable order of the destinations; a round of one piece and one destination is sent as it
    is. (A compress or take of RECORD itself: 34 to 40 ns a record.)"""

    PARTITION_MAX = 16  # up to this many ranks, records of short runs are grouped by one compress a destination
    RUN_MIN = 64        # a piece of runs of at least this many records on average is grouped by copying runs

    def __init__(self, comm: Any, bounds: np.ndarray, round_records: int, inflight: int = 2) -> None:
        self.comm, self.size = comm, comm.Get_size()
        self.bounds = np.asarray(bounds, np.uint64)  # pixel ids: rank k owns [bounds[k], bounds[k + 1])
        # a record's key is its pixel << 32 | ...: key >= b << 32 exactly where pixel >= b (pixel ids < 2 ** 32)
        self._thresholds = self.bounds[1:-1] << np.uint64(32)
        self._ddtype = np.dtype(np.uint8 if self.size <= 256 else np.uint16)
        self.round_records = int(round_records)
        self.inflight_max = max(1, int(inflight))  # rounds whose sends may be on their way at once
        self.closed = False
        self.count = 0
        self.sent = self.received = 0
        self.waited = 0.0
        self._dest = np.empty(0, self._ddtype)
        self._mask = np.empty(0, bool)
        self._mask2 = np.empty(0, bool)
        self._pool: list[np.ndarray] = []  # byte buffers, for the rounds' sends and the records received
        self._fail_reqs: list[Any] = []
        self.halt = threading.Event()  # set: the exchange ends at its next step (this rank stops)
        self.new_buffers = 0
        self.pool_peak = 0  # the most bytes the pool held
        self.copied = 0  # records copied into a send buffer (a round sent as it is copies none)
        # where the exchange's time goes: grouping the records, held up by the other ranks (its sends
        # not taken yet, or at the end their last records), in the MPI calls, waiting for the projection
        self.prep_seconds = self.head_wait = self.data_seconds = self.batch_wait = 0.0
        self.queue_wait = 0.0  # the exchange thread held up by the sort (the queue ahead of it full)
        self.data_cpu = 0.0  # CPU of the exchange thread in the MPI calls

    def _ensure(self, n: int) -> None:
        if len(self._dest) < n:
            cap = max(n, self.round_records)
            self._dest = np.empty(cap, self._ddtype)
            self._mask = np.empty(cap, bool)
            self._mask2 = np.empty(cap, bool)

    def _buffer(self, nbytes: int) -> np.ndarray:
        """``nbytes`` bytes (uint8) of a pool buffer that nothing else refers to (views of it hold
        it: a send on its way, records the sort still holds), the smallest that fits, or of a new one.
        Free buffers too small for it are dropped (the pool stays about what is in use), and a new
        one is rounded up to an eighth of a round, so a buffer fits most later rounds."""
        best: np.ndarray | None = None
        small = []
        for i in range(len(self._pool)):  # (no enumerate: its kept tuple is one more reference)
            buf = self._pool[i]
            # references: the pool's list, this loop's name and getrefcount's argument
            if sys.getrefcount(buf) <= 3:
                if len(buf) >= nbytes:
                    if best is None or len(buf) < len(best):
                        best = buf
                else:
                    small.append(i)
        if best is None:
            for i in reversed(small):
                del self._pool[i]
            gran = max(1 << 16, self.round_records * 20 // 8)
            best = np.empty(-(-max(nbytes, 1) // gran) * gran, np.uint8)
            self._pool.append(best)
            self.new_buffers += 1
            self.pool_peak = max(self.pool_peak, sum(len(b) for b in self._pool))
        return best[:nbytes]

    def _receive_buffer(self, n: int, words: int) -> np.ndarray:
        """``(n, words)`` uint32 of a pool buffer (:meth:`_buffer`)."""
        return self._buffer(4 * n * words).view(np.uint32).reshape(n, words)

    def release(self) -> None:
        """Drop the buffers (the records the sort still holds stay alive through their views)."""
        self._pool = []
        self._dest = np.empty(0, self._ddtype)
        self._mask = self._mask2 = np.empty(0, bool)

    def _destinations(self, keys: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Each record's owning rank, from its ``keys`` (a strided view will do), into ``out`` (kept)."""
        thr, n = self._thresholds, len(keys)
        if len(thr) == 0:
            out[:] = 0
        elif self.size <= self.PARTITION_MAX:  # uint8: one comparison a bound, summed
            np.greater_equal(keys, thr[0], out=out.view(bool))
            tmp = self._mask2[:n]
            for t in thr[1:]:
                np.greater_equal(keys, t, out=tmp)
                np.add(out, tmp.view(np.uint8), out=out)
        else:
            out[:] = np.searchsorted(thr, keys, side="right")
        return out

    def _group(self, recs: np.ndarray | list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The records of ``recs`` (an array, or pieces of one round in order) grouped by destination
        rank, in their order within each (stable), and the counts. The result is the send buffer,
        or the one piece itself where all of it goes to one rank."""
        pieces = [p for p in ([recs] if isinstance(recs, np.ndarray) else recs) if len(p)]
        size = self.size
        counts = np.zeros(size, np.int64)
        if not pieces:
            return np.zeros(0, np.uint8), counts
        dtype = pieces[0].dtype
        item = dtype.itemsize
        n = sum(len(p) for p in pieces)
        self._ensure(n)
        # 1. destinations and runs of each piece, and the counts
        plans: list[tuple[np.ndarray, Any, Any]] = []
        pos = 0
        for p in pieces:
            m = len(p)
            d = self._destinations(p["key"], self._dest[pos:pos + m])
            pos += m
            change = self._mask[:max(0, m - 1)]
            np.not_equal(d[1:], d[:-1], out=change)
            ends = np.flatnonzero(change)
            if (len(ends) + 1) * self.RUN_MIN <= m:  # long runs: copied as they are
                starts = np.concatenate([[0], ends + 1])
                ends = np.concatenate([ends + 1, [m]])
                rd = d[starts]
                counts += np.bincount(rd, ends - starts, minlength=size).astype(np.int64)
                plans.append((p, (starts.tolist(), ends.tolist(), rd.tolist()), None))
            else:
                pc = np.bincount(d, minlength=size).astype(np.int64)
                counts += pc
                plans.append((p, None, (d, pc)))
        if len(pieces) == 1 and (counts == n).any() and pieces[0].flags.c_contiguous:
            return pieces[0], counts  # one destination: sent as it is
        # 2. each piece's groups at their places in the send buffer
        send = self._buffer(n * item).view(dtype)
        sendb, sendv = send.view(np.uint8), send.view(f"V{item}")
        cur = np.concatenate([[0], np.cumsum(counts)[:-1]]).tolist()
        for p, runs, short in plans:
            p = np.ascontiguousarray(p)
            if runs is not None:
                src = p.view(np.uint8)
                for s, e, r in zip(*runs, strict=True):
                    o = cur[r]
                    sendb[item * o:item * (o + e - s)] = src[item * s:item * e]
                    cur[r] = o + e - s
                continue
            d, pc = short
            pv = p.view(f"V{item}")
            if size > self.PARTITION_MAX:
                order = np.argsort(d, kind="stable")  # small unsigned integers: a radix sort (linear)
                a = 0
                for r in np.flatnonzero(pc).tolist():
                    c = int(pc[r])
                    np.take(pv, order[a:a + c], out=sendv[cur[r]:cur[r] + c])
                    a += c
                    cur[r] += c
                continue
            mask = self._mask[:len(p)]
            for r in np.flatnonzero(pc).tolist():
                c = int(pc[r])
                np.equal(d, r, out=mask)
                np.compress(mask, pv, out=sendv[cur[r]:cur[r] + c])
                cur[r] += c
        self.copied += n
        return send, counts

    def received_records(self, source: _Feed) -> Iterator[np.ndarray]:
        """The records this rank owns, from every rank, as they come; ``source``: this rank's
        projected records.

        No lock-step: each round of this rank's records (at most ``round_records``, grouped by
        destination) goes to each other rank as a message of its own (``Isend``), its own part
        straight to the sort, and whatever the others sent is received (``Improbe`` / ``Mrecv``)
        as it arrives. The other ranks need not be at the same point: on one host MPICH moves a
        large message by a single copy by the receiver (CMA), with the sender busy elsewhere, so a
        rank projecting or sorting does not hold up another's exchange as the collective rounds
        did (each rank then waited for the slower at every round's header and data, 126 rounds at
        Blunt Fin x64). At most ``inflight`` rounds of this rank's are on their way at once (the
        memory bound: a rank not taking its records holds the senders up once they reach it), and
        an empty message ends a rank's records (MPI keeps a sender's messages in order). The sends
        are synchronous (``Issend``: through once the receiver has matched them), so a small
        message sent eagerly counts as on its way too, and no receiver buffers more than the senders'
        2 rounds each however many ranks send to it. An error
        on a rank reaches the others as a message (``TAG_FAIL``, :meth:`fail`): they stop at once."""
        from mpi4py import MPI

        from viewer.render.mir_cache import RECORD

        comm, size = self.comm, self.size
        me = comm.Get_rank()
        words = RECORD.itemsize // 4
        R = self.round_records
        pending: deque[np.ndarray] = deque()
        npend, exhausted, end_sent, ended = 0, False, False, 0
        inflight: deque[tuple[list[Any], Any]] = deque()
        status = MPI.Status()
        empty = np.zeros(0, np.uint32)
        delay = 1e-4
        try:
            while not self.halt.is_set():
                busy = False
                t0, c0 = time.perf_counter(), time.thread_time()
                if comm.Iprobe(source=MPI.ANY_SOURCE, tag=TAG_FAIL):
                    raise PeerFailed()
                received: list[np.ndarray] = []
                while len(received) < size:  # what has arrived (a round's worth at most, then the sort)
                    msg = comm.Improbe(source=MPI.ANY_SOURCE, tag=TAG_REC, status=status)
                    if msg is None:
                        break
                    n = status.Get_count(MPI.UINT32_T) // words
                    if n == 0:
                        msg.Recv([empty, MPI.UINT32_T])
                        ended += 1
                        continue
                    recv = self._receive_buffer(n, words)
                    msg.Recv([recv, MPI.UINT32_T])
                    self.received += n
                    received.append(recv.view(RECORD).reshape(n))
                while inflight and MPI.Request.Testall(inflight[0][0]):
                    inflight.popleft()
                self.data_seconds += time.perf_counter() - t0
                self.data_cpu += time.thread_time() - c0
                for recv in received:
                    yield recv
                busy = bool(received)
                del received
                if not end_sent and len(inflight) < self.inflight_max:
                    tb = time.perf_counter()
                    while not exhausted and npend < R:  # the projected batches at hand
                        b = source.get(0.0 if busy else delay)
                        if b is _EMPTY:
                            break
                        if b is None:
                            exhausted = True
                        elif len(b):
                            pending.append(b)
                            npend += len(b)
                    self.batch_wait += time.perf_counter() - tb
                    if npend >= R or (exhausted and npend):
                        tp = time.perf_counter()
                        take = self._take(pending, min(R, npend))
                        npend -= sum(len(p) for p in take)
                        send, counts = self._group(take)
                        del take
                        rows = send.view(np.uint32).reshape(len(send), words)
                        self.prep_seconds += time.perf_counter() - tp
                        t1, c1 = time.perf_counter(), time.thread_time()
                        reqs, mine, off = [], None, 0
                        for d, c in enumerate(counts.tolist()):
                            if c and d == me:
                                mine = rows[off:off + c]
                            elif c:
                                reqs.append(comm.Issend([rows[off:off + c], MPI.UINT32_T], dest=d, tag=TAG_REC))
                            off += c
                        self.data_seconds += time.perf_counter() - t1
                        self.data_cpu += time.thread_time() - c1
                        self.count += 1
                        self.sent += len(send) - (0 if mine is None else len(mine))
                        if reqs:
                            inflight.append((reqs, send))
                        del send, rows
                        if mine is not None:  # a copy: the send buffer goes back once its sends are through
                            own = self._receive_buffer(len(mine), words)
                            own[...] = mine
                            del mine
                            self.received += len(own)
                            yield own.view(RECORD).reshape(len(own))
                            del own
                        busy = True
                    elif exhausted:  # this rank's last: an empty message to every other rank
                        inflight.append(([comm.Isend([empty, MPI.UINT32_T], dest=d, tag=TAG_REC)
                                          for d in range(size) if d != me], None))
                        end_sent = busy = True
                    elif not busy:
                        delay = min(delay * 2, 2e-3)
                        continue  # waited for the projection (source.get) already
                if end_sent and ended == size - 1 and not inflight:
                    self.closed = True
                    return
                if busy:
                    delay = 1e-4
                else:  # held up by the other ranks: its sends not taken yet, or their records to come
                    tw = time.perf_counter()
                    time.sleep(delay)
                    self.head_wait += time.perf_counter() - tw
                    delay = min(delay * 2, 2e-3)
        finally:
            self.waited = self.head_wait
            self.release()

    @staticmethod
    def _take(pending: deque[np.ndarray], n: int) -> list[np.ndarray]:
        """The first ``n`` pending records, as views of the pending batches in order (the rest of
        a batch left pending); the round groups them straight into its send buffer."""
        out: list[np.ndarray] = []
        while n > 0:
            piece = pending.popleft()
            m = min(len(piece), n)
            out.append(piece[:m])
            n -= m
            if m < len(piece):
                pending.appendleft(piece[m:])
        return out

    def fail(self) -> None:
        """After an error on this rank (its exchange thread ended): tell every other rank, which stops
        its exchange at once (its sends to this rank and this rank's to it are left: the exchange has
        a communicator of its own)."""
        if not self.closed:
            from mpi4py import MPI

            me = self.comm.Get_rank()
            flag = np.ones(1, np.uint32)
            self._fail_reqs = [self.comm.Isend([flag, MPI.UINT32_T], dest=d, tag=TAG_FAIL)
                               for d in range(self.size) if d != me]
            self._fail_flag = flag
            self.closed = True


_EMPTY = object()  # _Feed.get: nothing ready yet


class _Feed:
    """``items`` produced on a worker thread, at most ``depth`` ahead; :meth:`get` waits at most
    ``timeout`` (the exchange polls MPI between), :meth:`close` stops and joins the worker."""

    def __init__(self, items: Iterator[Any], depth: int) -> None:
        import queue
        import threading

        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._items = items
        self._done = False
        self._thread = threading.Thread(target=self._work, name="mir-project", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        import queue

        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        try:
            for item in self._items:
                if not self._put((None, item)):
                    return
            self._put((None, None))
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._put((e, None))
        finally:
            close = getattr(self._items, "close", None)
            if close:
                close()

    def get(self, timeout: float) -> Any:
        """The next item, None after the last, or :data:`_EMPTY` if none came within ``timeout``."""
        import queue

        if self._done:
            return None
        try:
            err, item = self._q.get(timeout=timeout) if timeout > 0 else self._q.get_nowait()
        except queue.Empty:
            return _EMPTY
        if err is not None:
            raise err
        if item is None:
            self._done = True
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


# ------------------------------------------------------------------ the build
def part_key(base: dict[str, Any], part: int, parts: int) -> dict[str, Any]:
    return {**base, "part": int(part), "parts": int(parts)}


def build_part(comm: Any, ugn: Path, base: dict[str, Any], paths: list[Path], cuts: np.ndarray,
               cells: tuple[int, int], proj: Any, memory: int, meta: dict[str, Any], cancel: Any,
               st: dict[str, Any]) -> None:
    """Collective: project this rank's ``cells`` (a range), exchange, sort and write this rank's part."""
    from viewer.io.ugn import UgnReader
    from viewer.preprocess.extsort import external_sort
    from viewer.render import check_cancel
    from viewer.render.mir_build import PREFETCH, _sort_key, canonical_ties, in_background
    from viewer.render.mir_cache import RECORD, EntryWriter

    rank, size = comm.Get_rank(), comm.Get_size()
    W = int(base["width"])
    chunk_cells = max(256, min(1 << 16, memory // 16 // 64))
    out_records = max(1024, memory // 16 // RECORD.itemsize)
    xc = comm.Dup()  # the exchange's own: what an error leaves in flight stays there
    rounds = Rounds(xc, np.asarray(cuts, np.uint64) * np.uint64(W),
                    max(4096, memory // 16 // RECORD.itemsize // size))
    # what is queued ahead of the sort (a message or this rank's own part of a round: at most
    # round_records records each) holds up to memory / AHEAD_SHARE; the sort's runs get the rest of its half
    ahead = max(2, memory // AHEAD_SHARE // (rounds.round_records * RECORD.itemsize))
    sort_memory = max(1 << 20, memory // 2 - memory // EXCHANGE_SHARE)
    t0 = time.perf_counter()
    projected = [t0]
    try:
        with UgnReader(ugn) as r:
            lo, hi = cells

            def batches() -> Iterator[np.ndarray]:
                for s in range(lo, hi, chunk_cells):
                    check_cancel(cancel)
                    yield from proj.project(r.read(s, min(hi, s + chunk_cells)))

            source = _Feed(batches(), PREFETCH)

            def incoming() -> Iterator[np.ndarray]:
                for recs in rounds.received_records(source):
                    tq = time.perf_counter()
                    yield recs  # back when the queue ahead of the sort had room: a full one holds the rounds up
                    rounds.queue_wait += time.perf_counter() - tq
                projected[0] = time.perf_counter()

            # the rounds run on their own thread, ahead of the sort: a rank sorting a run does not
            # hold up the others' rounds (its projection runs on a third thread)
            received = in_background(incoming(), ahead)

            key = part_key(base, rank, size)
            try:
                ordered = external_sort(received, _sort_key, sort_memory,
                                        tmpdir=paths[rank].parent, out_records=out_records)
                with EntryWriter(paths[rank], key, meta) as w:
                    for piece in canonical_ties(ordered):
                        check_cancel(cancel)
                        w.append(piece)
            finally:  # the exchange's thread ends first (no two threads in MPI), then the projection's
                rounds.halt.set()
                with contextlib.suppress(Exception):
                    received.close()  # type: ignore[attr-defined]
                with contextlib.suppress(Exception):
                    source.close()
    except PeerFailed:
        raise
    except BaseException:
        rounds.fail()
        raise
    xc.Free()
    from viewer.render.ooc import trim_heap

    # before the composite: what the sort's merge freed stays in the RSS until trimmed (the
    # composite then peaked ~170 MB above it)
    trim_heap()
    end = time.perf_counter()
    st.update(project=projected[0] - t0, sort=end - projected[0], cells=hi - lo, records_projected=proj.records,
              records=w.n, rounds=rounds.count, round_wait=rounds.waited, records_sent=rounds.sent,
              head_wait=rounds.head_wait, data_seconds=rounds.data_seconds, batch_wait=rounds.batch_wait,
              prep_seconds=rounds.prep_seconds, receive_buffers=rounds.new_buffers, rounds_ahead=ahead,
              pool_peak_mb=rounds.pool_peak / 1e6,
              queue_wait=rounds.queue_wait, data_cpu=rounds.data_cpu)


# ------------------------------------------------------------------ the composite
class _Forward:
    """A sink for one part's :meth:`MirView.composite`: keeps the part's rows, hands them on."""

    def __init__(self, r0: int, r1: int, put: Callable[[int, np.ndarray], None]) -> None:
        self.r0, self.r1, self._put = r0, r1, put

    def put(self, x0: int, y0: int, band: np.ndarray) -> None:
        a, b = max(self.r0, y0), min(self.r1, y0 + band.shape[0])
        if b > a:
            self._put(a, np.ascontiguousarray(band[a - y0:b - y0]))

    def close(self) -> None:
        pass

    def abort(self) -> None:
        pass


def _composite_part(path: Path, rows: tuple[int, int], tf: Any, rt: Any, memory: int,
                    put: Callable[[int, np.ndarray], None]) -> None:
    from viewer.render.mir import MirView
    from viewer.render.mir_cache import MirEntry

    if rows[1] <= rows[0]:
        return
    with MirView(MirEntry(path), runtime=rt, memory=memory, resident_bytes=0) as view:
        view.composite(tf, _Forward(rows[0], rows[1], put))


class _BandSender:
    """A rank's bands to rank 0: at most ``limit`` bytes in flight; stops when rank 0 says so."""

    def __init__(self, comm: Any, limit: int) -> None:
        self.comm, self.limit = comm, max(1, int(limit))
        self.inflight: deque[tuple[Any, int]] = deque()
        self.bytes = 0
        self.stopped = False
        self.waited = 0.0

    def check_stop(self) -> None:
        if not self.stopped and self.comm.Iprobe(source=0, tag=TAG_STOP):
            self.comm.recv(source=0, tag=TAG_STOP)
            self.stopped = True
        if self.stopped:
            raise Stopped()

    def send(self, part: int, y0: int, band: np.ndarray) -> None:
        self.check_stop()
        self.inflight.append((self.comm.isend((part, y0, band), dest=0, tag=TAG_BAND), band.nbytes))
        self.bytes += band.nbytes
        t0 = time.perf_counter()
        delay = 1e-4
        while self.inflight and (self.bytes > self.limit or self.inflight[0][0].test()[0]):
            req, n = self.inflight[0]
            if req.test()[0]:
                self.inflight.popleft()
                self.bytes -= n
                delay = 1e-4
            else:
                self.check_stop()
                time.sleep(delay)
                delay = min(delay * 2, 2e-3)
        self.waited += time.perf_counter() - t0

    def end(self, failed: bool) -> None:
        """Tell rank 0 this rank is done, let it drain what is in flight, take its final stop."""
        self.comm.send(bool(failed), dest=0, tag=TAG_CDONE)
        for req, _ in self.inflight:
            while not req.test()[0]:
                time.sleep(1e-3)
        self.inflight.clear()
        if not self.stopped:
            delay = 1e-4
            while not self.comm.Iprobe(source=0, tag=TAG_STOP):
                time.sleep(delay)
                delay = min(delay * 2, 2e-3)
            self.comm.recv(source=0, tag=TAG_STOP)
            self.stopped = True


def composite_parts(comm: Any, parts: list[tuple[Path, tuple[int, int]]], tf: Any, rt: Any, memory: int,
                    sink: Any, on_progress: Callable[[int, int], None] | None = None) -> dict[str, float]:
    """Collective (``comm`` None: one process): composite every part, rank ``r`` taking parts
    ``r, r + size, ...``; rank 0 streams the rows into ``sink`` in order (it does not close it).
    Returns this rank's ``{"composite": s, "waited": s}``. Raises this rank's error, or
    :class:`Stopped` / ``RuntimeError`` where another rank's error stopped it (agree afterwards)."""
    rank = comm.Get_rank() if comm is not None else 0
    size = comm.Get_size() if comm is not None else 1
    height = max(r[1] for _, r in parts) if parts else 0
    t0 = time.perf_counter()
    if rank != 0:
        sender = _BandSender(comm, memory // 8)
        failed = False
        try:
            for k in range(rank, len(parts), size):
                path, rows = parts[k]
                _composite_part(path, rows, tf, rt, memory, functools.partial(sender.send, k))
        except Stopped:
            pass
        except BaseException:
            failed = True
            raise
        finally:
            sender.end(failed)
        return {"composite": time.perf_counter() - t0, "waited": sender.waited}
    done = [0]
    waited = 0.0

    def put(y0: int, band: np.ndarray) -> None:
        sink.put(0, y0, band)
        done[0] = y0 + band.shape[0]
        if on_progress is not None:
            on_progress(done[0], height)

    live = set(range(1, size))
    stop_sent: set[int] = set()

    def stop_all() -> None:
        for w in sorted(set(range(1, size)) - stop_sent):
            comm.send(None, dest=w, tag=TAG_STOP)
            stop_sent.add(w)

    error: BaseException | None = None
    try:
        for k, (path, rows) in enumerate(parts):
            owner = k % size
            if owner == 0:
                _composite_part(path, rows, tf, rt, memory, put)
                continue
            y = rows[0]
            tw = time.perf_counter()
            while y < rows[1]:
                tag, msg = _recv_any(comm, owner)
                if tag == TAG_CDONE:
                    live.discard(owner)
                    raise PeerFailed()  # its own error is what the ranks agree on
                _, y0, band = msg
                put(y0, band)
                y = y0 + band.shape[0]
            waited += time.perf_counter() - tw
    except BaseException as e:  # noqa: BLE001 - the other ranks are stopped and drained first
        error = e
    if comm is not None:
        if error is not None:
            stop_all()
        for w in sorted(live):  # what is still in flight, then each rank's end
            while True:
                tag, _ = _recv_any(comm, w)
                if tag == TAG_CDONE:
                    break
        stop_all()
    if error is not None:
        raise error
    return {"composite": time.perf_counter() - t0, "waited": waited}


def _recv_any(comm: Any, source: int) -> tuple[int, Any]:
    from mpi4py import MPI

    status = MPI.Status()
    delay = 1e-4
    while not comm.Iprobe(source=source, tag=MPI.ANY_TAG, status=status):
        time.sleep(delay)
        delay = min(delay * 2, 2e-3)
    tag = status.Get_tag()
    return tag, comm.recv(source=source, tag=tag)


# ------------------------------------------------------------------ the render
def part_list(entry: Any) -> list[tuple[Path, tuple[int, int]]] | None:
    """The parts of the distributed entry ``entry`` (an open MirEntry), or None for a whole entry."""
    names, cuts = entry.meta.get("part_files"), entry.meta.get("row_cuts")
    if not isinstance(names, list) or not isinstance(cuts, list) or len(cuts) != len(names) + 1:
        return None
    folder = Path(entry.path).parent
    return [(folder / str(n), (int(cuts[k]), int(cuts[k + 1]))) for k, n in enumerate(names)]


def render_mir_parallel(comm: Any, source: Any, camera: Any, tf: Any, width: int, height: int, *,
                        memory: int, cache_dir: Any, sink: Any, stats: RenderStats, runtime: Any = None,
                        cancel: Any = None, on_progress: Callable[[int, int], None] | None = None,
                        everywhere: bool = False) -> RenderStats:
    """Collective: MIR of ``source`` (a ``.ugn``, or what rank 0 has normalized into the shared cache
    already) over the ranks of ``comm``; rank 0 streams the image into ``sink`` (it does not close it)."""
    from viewer.render import mpi as M
    from viewer.render.cl import get_runtime
    from viewer.render.mir import check_size, peak_rss_mb
    from viewer.render.mir_build import Projector, check_disk
    from viewer.render.mir_cache import (
        RECORD,
        MirEntry,
        cache_folder,
        entry_key,
        entry_path,
        find_entry,
        prepare_ugn,
        prune_entries,
        ugn_fingerprint,
    )

    rank, size = comm.Get_rank(), comm.Get_size()
    t_start = time.perf_counter()
    cpu0 = time.process_time()
    check_size(width, height)
    rt = runtime or get_runtime()
    cdir = cache_folder(cache_dir)

    def prepare() -> Path:
        return prepare_ugn(source, cdir, memory, progress=False)

    def nothing() -> None:
        return None

    first = M.phase(comm, prepare if rank == 0 else nothing, everywhere)  # rank 0 fills the cache first
    rest = M.phase(comm, prepare if rank != 0 else nothing, everywhere)
    ugn = Path(first if rank == 0 else rest)
    M.barrier(comm)
    t_render = time.perf_counter()

    def setup() -> tuple[Any, ...]:
        from viewer.io.ugn import UgnReader

        base = entry_key(ugn_fingerprint(ugn), camera, width, height)
        with UgnReader(ugn) as r:
            n = r.n_cells
            meta = {"source": str(Path(ugn).resolve()), "n_cells": n, "bounds": r.meta.get("bounds"),
                    "scalar_range": r.meta.get("scalar_range")}
            # the estimate: this rank's share of whole blocks, every BOX_STRIDE-th cell of the mesh
            # (the same cells whatever N: reads start on blocks, which are multiples of the stride)
            b0, b1 = cell_range(-(-n // CELL_BLOCK), rank, size)
            lo, hi = b0 * CELL_BLOCK, min(n, b1 * CELL_BLOCK)
            # batches of memory / 32 (one process: / 16): a rank also holds the exchange's buffers
            proj = Projector(rt, camera, width, height, memory // PROJECT_SHARE // RECORD.itemsize)
            hist = np.zeros(height, np.float64)  # the cells' screen boxes: the expected records per row
            blocks = np.zeros(b1 - b0, np.float64)  # and per block of cells
            step = max(1, max(1024, memory // 8 // 64) // CELL_BLOCK) * CELL_BLOCK
            for s in range(lo, hi, step):  # neighbours are alike
                r0, r1, w = screen_boxes(r.read(s, min(hi, s + step))[::BOX_STRIDE], camera, width, height)
                hist += BOX_STRIDE * rows_of_boxes(r0, r1, w, height)
                blk = (s - lo + BOX_STRIDE * np.arange(len(w))) // CELL_BLOCK
                blocks += np.bincount(blk, BOX_STRIDE * w * (r1 - r0), minlength=len(blocks))
        return base, meta, n, hist, blocks, proj

    base, meta, n, hist, blocks, proj = M.phase(comm, setup, everywhere)
    tot = np.zeros_like(hist)
    _wait(comm.Iallreduce(hist, tot))
    cuts = row_cuts(tot, width, size)
    split = cell_cuts(np.concatenate(comm.allgather(blocks)), n, CELL_BLOCK, size)
    lo, hi = int(split[rank]), int(split[rank + 1])
    paths = [entry_path(cdir, part_key(base, k, size)) for k in range(size)]
    meta = {**meta, "rows": [int(cuts[rank]), int(cuts[rank + 1])], "row_cuts": [int(c) for c in cuts],
            "part_files": [p.name for p in paths]}

    def lookup() -> bool:
        e = find_entry(paths[rank], part_key(base, rank, size))
        if e is None:
            return False
        with e:
            return e.meta.get("row_cuts") == meta["row_cuts"]

    mine = M.phase(comm, lookup, everywhere)
    hit = bool(_allmin(comm, int(mine)))
    bst: dict[str, Any] = {}
    if not hit:
        def build() -> None:
            with contextlib.suppress(OSError):
                paths[rank].unlink()
            expected = int(tot[cuts[rank]:cuts[rank + 1]].sum())
            check_disk(cdir, expected)

        M.phase(comm, build, everywhere)
        error: BaseException | None = None
        # a rank killed outright (mpiexec then kills the others) leaves its part's temporary and
        # its sort's runs in the cache: its watcher removes them once it is gone
        watcher = M.watch_temporaries([cdir])
        try:
            build_part(comm, ugn, base, paths, cuts, (lo, hi), proj, memory, meta, cancel, bst)
        except PeerFailed:
            pass
        except Exception as e:  # noqa: BLE001 - agreed below
            error = e
        finally:
            M.stop_watching(watcher)
        M.raise_agreed(comm, M.agree(comm, error), everywhere)
        if rank == 0:  # the parts are the newest entries (just written): pruned last
            # (no touch of the other ranks' parts: a new mtime made each rank check every CRC of
            # its part again in the composite, its verification being remembered by mtime)
            with contextlib.suppress(OSError):
                prune_entries(cdir, keep=paths[0])
    t_built = time.perf_counter()
    parts = [(paths[k], (int(cuts[k]), int(cuts[k + 1]))) for k in range(size)]
    error = None
    cst: dict[str, float] = {}
    try:
        cst = composite_parts(comm, parts, tf, rt, memory, sink if rank == 0 else None, on_progress)
    except (Stopped, PeerFailed):
        pass
    except Exception as e:  # noqa: BLE001 - agreed below
        error = e
    seconds = time.perf_counter() - t_render
    nrec = disk = 0
    with contextlib.suppress(Exception):
        with MirEntry(paths[rank]) as ent:
            nrec = ent.n_records
        disk = paths[rank].stat().st_size
    waits = float(bst.get("round_wait", 0.0)) + float(cst.get("waited", 0.0))
    entry = {"rank": rank, "host": socket.gethostname(), "seconds": round(seconds, 4),
             "busy_seconds": round(max(0.0, seconds - waits), 4),
             "cpu_seconds": round(time.process_time() - cpu0, 4),
             "rows": meta["rows"], "tiles": 0, "cells_read": int(bst.get("cells", 0)),
             "bytes_read": int(bst.get("cells", 0)) * 64, "records": int(nrec),
             "records_projected": int(bst.get("records_projected", 0)), "rounds": int(bst.get("rounds", 0)),
             "round_wait_seconds": round(float(bst.get("round_wait", 0.0)), 4),
             "round_header_wait_seconds": round(float(bst.get("head_wait", 0.0)), 4),
             "round_prep_seconds": round(float(bst.get("prep_seconds", 0.0)), 4),
             "receive_buffers": int(bst.get("receive_buffers", 0)),
             "exchange_buffers_peak_mb": round(float(bst.get("pool_peak_mb", 0.0)), 1), "rounds_ahead": int(bst.get("rounds_ahead", 0)),
             "sort_held_rounds_seconds": round(float(bst.get("queue_wait", 0.0)), 4),
             "round_data_seconds": round(float(bst.get("data_seconds", 0.0)), 4),
             "round_data_cpu_seconds": round(float(bst.get("data_cpu", 0.0)), 4),
             "projection_wait_seconds": round(float(bst.get("batch_wait", 0.0)), 4),
             "project_seconds": round(float(bst.get("project", 0.0)), 4),
             "sort_seconds": round(float(bst.get("sort", 0.0)), 4),
             "composite_seconds": round(float(cst.get("composite", 0.0)), 4),
             "disk_bytes": int(disk), "peak_rss_mb": round(peak_rss_mb(), 1)}
    msg = M.agree(comm, error)
    gathered = comm.gather(entry, root=0)
    M.raise_agreed(comm, msg, everywhere)
    st = stats
    st.method, st.width, st.height, st.memory = "mir", int(width), int(height), int(memory)
    st.cache_entry, st.cache_hit = str(paths[0]), hit
    st.device = rt.name
    if rank == 0:
        ranks = list(gathered)
        busy = [r["busy_seconds"] for r in ranks]
        st.phases = {"project": float(bst.get("project", 0.0)), "sort": float(bst.get("sort", 0.0)),
                     "composite": float(cst.get("composite", 0.0))}
        st.segments = sum(r["records"] for r in ranks)
        st.disk_bytes = sum(r["disk_bytes"] for r in ranks)
        st.peak_rss_mb = max(r["peak_rss_mb"] for r in ranks)
        st.cells = int(n)
        st["ranks"] = ranks
        st["cells_read"] = sum(r["cells_read"] for r in ranks)
        st.bytes_read = sum(r["bytes_read"] for r in ranks)
        st["mpi"] = {"size": size, "row_cuts": [int(c) for c in cuts], "rounds": max(r["rounds"] for r in ranks),
                     "build_seconds": round(t_built - t_render, 4),
                     "load_imbalance": round(max(busy) / max(1e-9, sum(busy) / len(busy)) - 1.0, 4)}
    st.seconds = time.perf_counter() - t_render
    if rank == 0:  # the job's: the ranks left the barrier at slightly different times
        st.seconds = max(st.seconds, *(r["seconds"] for r in gathered))
    st.build_seconds += t_render - t_start
    st.cpu_seconds = time.process_time() - cpu0
    return st


def _allmin(comm: Any, v: int) -> int:
    from mpi4py import MPI

    a, b = np.array([v], np.int64), np.zeros(1, np.int64)
    _wait(comm.Iallreduce(a, b, op=MPI.MIN))
    return int(b[0])


def screen_rows(cells: np.ndarray, camera: Any, width: int, height: int) -> np.ndarray:
    """Expected records per image row of ``cells`` ((k, 4, 4) float32, x y z s per vertex), from
    each cell's screen bounding box: half its width (a tetrahedron's projection fills about half
    its box) on every row it spans. Every cell counts (no sampling error); only the shape is
    approximate, the same way for every part of the image.

    >>> from viewer.model import Camera
    >>> cam = Camera(position=(0, 0, 5), focal_point=(0, 0, 0), view_up=(0, 1, 0))
    >>> tet = np.array([[[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]], np.float32)
    >>> h = screen_rows(tet, cam, 64, 64)
    >>> bool(h[:32].sum() > 0), float(h[33:].sum())
    (True, 0.0)
    """
    return rows_of_boxes(*screen_boxes(cells, camera, width, height), height)


def screen_boxes(cells: np.ndarray, camera: Any, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each cell's rows ``[r0, r1)`` (int64) and expected records a row ``w`` (float64; 0 for a
    cell off screen or behind the eye: then ``r1 == r0``), as :func:`screen_rows` counts them."""
    k = len(cells)
    if k == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0, np.float64)
    right, up, fwd = (np.asarray(v, np.float32) for v in camera.basis())
    pos = np.asarray(camera.position, np.float32)
    c = np.asarray(cells, np.float32)
    rx, ry, rz = c[:, :, 0] - pos[0], c[:, :, 1] - pos[1], c[:, :, 2] - pos[2]  # (k, 4) each

    def eye(b: np.ndarray) -> np.ndarray:  # as mir_project.cl computes eye coordinates
        return rx * b[0] + ry * b[1] + rz * b[2]

    sx, sy = camera.screen_scale(width, height)
    X, Y = eye(right), eye(up)
    if camera.parallel_projection:
        valid = np.ones(k, bool)
    else:
        z = eye(fwd)
        valid = np.asarray((z > 0).all(axis=1))
        z = np.where(z > 0, z, np.float32(1))
        X, Y = X / z, Y / z
    px = (X / np.float32(sx) + 1) * np.float32(0.5 * width)
    py = (1 - Y / np.float32(sy)) * np.float32(0.5 * height)

    def lo_hi(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.minimum(np.minimum(a[:, 0], a[:, 1]), np.minimum(a[:, 2], a[:, 3])),
                np.maximum(np.maximum(a[:, 0], a[:, 1]), np.maximum(a[:, 2], a[:, 3])))

    (xa, xb), (ya, yb) = lo_hi(px), lo_hi(py)
    x0, x1 = np.clip(xa, 0, width), np.clip(xb, 0, width)
    r0 = np.clip(np.floor(ya + 0.5), 0, height).astype(np.int64)  # rows whose centres it spans
    r1 = np.clip(np.floor(yb + 0.5), 0, height).astype(np.int64)
    keep = valid & (r1 > r0) & (x1 > x0)
    w = np.where(keep, 0.5 * (x1 - x0), 0).astype(np.float64)
    return r0, np.where(keep, r1, r0), w


def rows_of_boxes(r0: np.ndarray, r1: np.ndarray, w: np.ndarray, height: int) -> np.ndarray:
    """The expected records per row of :func:`screen_boxes`: ``w`` on every row of ``[r0, r1)``."""
    hist = np.bincount(r0, w, minlength=height + 1) - np.bincount(r1, w, minlength=height + 1)
    return np.cumsum(hist)[:height]
