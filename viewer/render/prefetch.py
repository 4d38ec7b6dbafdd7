"""Prefetch threads for out-of-core ZSweep: read metacells ahead of the sweep, within a budget.

The renderer knows, before it starts, the order in which it will need
metacells (tile by tile, each tile's metacells by nearest corner): the
*need sequence*. A :class:`Prefetcher` walks it ahead of the sweep with a
small :class:`~concurrent.futures.ThreadPoolExecutor`, so disk reads (and the
per-view NumPy preparation of a metacell, which releases the GIL in its big
array operations) overlap the kernels. Loaded metacells stay resident while
the budget allows; when it does not, the resident metacell whose next use in
the need sequence is farthest away is evicted (Belady's rule, optimal for a
known sequence: a metacell never needed again goes first). A read ahead is
admitted only where it fits, after evicting metacells needed *later* than it
(never one needed sooner, which would only be read again). A metacell is
*pinned* while the sweep of the current tile needs it. A metacell the sweep
needs *now* is always loaded (the renderer checks up front that the largest
one fits).

A finished read lands in the cache at once (on its worker thread) and the next
read starts there, so read-ahead runs as deep as the budget allows, not only as
far as the sweep's last request; :meth:`poke` lets the sweep say that it freed
memory (its pool of cells shrank).
"""

from __future__ import annotations

import threading
import time
from bisect import bisect_left
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from typing import Any

from viewer.render.stats import RenderStats


class Prefetcher:
    """Budgeted read-ahead over a known need sequence.

    Parameters
    ----------
    load : ``load(k) -> (value, nbytes)``, run on a worker thread.
    estimate : ``estimate(k) -> bytes`` before loading (for admission).
    sequence : metacell ids in the order :meth:`get` will ask for them.
    budget : bytes for resident + in-flight metacells.
    workers : prefetch threads (0: read synchronously when needed).
    external : ``external() -> bytes`` the renderer holds outside the cache (its pool
        of unswept cells, grown pending lists); the cache shrinks to make room.
    policy : ``'belady'`` (evict the metacell needed farthest ahead; default) or ``'lru'`` (least
        recently used: the policy before the need sequence was used, kept to measure against).
    stats : :class:`RenderStats` (or a dict) updated with ``metacells_read``, ``bytes_read`` (by ``load``'s caller),
        ``prefetch_hits``, ``prefetch_waits_seconds``, ``max_resident_metacells``.

    Examples
    --------
    >>> p = Prefetcher(lambda k: (k * 10, 1), lambda k: 1, [3, 1, 3], budget=10, workers=1, stats={})
    >>> [p.get(k) for k in (3, 1, 3)], p.stats["metacells_read"]
    ([30, 10, 30], 2)
    >>> p.close()
    """

    def __init__(self, load: Callable[[int], tuple[Any, int]], estimate: Callable[[int], int],
                 sequence: Sequence[int], budget: int, workers: int, stats: RenderStats | dict,
                 external: Callable[[], int] | None = None, policy: str = "belady") -> None:
        if policy not in ("belady", "lru"):
            raise ValueError(f"unknown eviction policy {policy!r}")
        self.load, self.estimate, self.policy = load, estimate, policy
        self.last_used: dict[int, int] = {}  # for 'lru': cursor at the last get
        self.external = external or (lambda: 0)
        self.seq, self.cursor = [int(k) for k in sequence], 0
        self._scan = 0  # positions below it (from the cursor) are resident or in flight: see _schedule
        self.budget, self.workers = int(budget), int(workers)
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ugview-prefetch") \
            if workers > 0 else None
        self.cache: dict[int, tuple[Any, int]] = {}
        self.uses: dict[int, list[int]] = {}  # per metacell its positions in seq (indexed lazily: seq may grow)
        self._indexed = 0
        self.inflight: dict[int, tuple[Future, int]] = {}  # reads not landed yet (running, queued or failed)
        self.pinned: set[int] = set()
        self.lock = threading.RLock()  # a read's done-callback may run inside _schedule (already done)
        self.closed = False
        self.stats = st = RenderStats.of(stats)
        for key in ("metacells_read", "prefetch_hits", "max_resident_metacells", "prefetch_waits_seconds"):
            st.setdefault(key, getattr(st, key))  # reported (in --stats) even when they stay 0

    # ------------------------------------------------------------ sweep side
    def get(self, k: int) -> Any:
        """Metacell ``k``'s value, pinned; blocks until read if it is not resident yet."""
        with self.lock:
            self._advance(k)
            self.last_used[k] = self.cursor
            if k in self.cache:
                self.pinned.add(k)
                self.stats.prefetch_hits += 1
                value = self.cache[k][0]
                self._schedule()
                return value
            fut, est = self.inflight.get(k, (None, 0))
            if fut is None:
                fut = self._submit_now(k)
                if self.pool is not None:
                    self.inflight[k] = (fut, int(self.estimate(k)))
            elif fut.done():
                self.stats.prefetch_hits += 1
            self.pinned.add(k)  # landing, it stays
        t0 = time.perf_counter()
        try:
            value, nbytes = fut.result()
        finally:
            self.stats.prefetch_waits_seconds += time.perf_counter() - t0
        with self.lock:
            if self.inflight.get(k, (None,))[0] is fut:  # not landed by its callback
                self.inflight.pop(k)
            if k not in self.cache:
                self.cache[k] = (value, nbytes)
            self._evict()
            self._schedule()
        return value

    def poke(self) -> None:
        """The renderer freed memory (see ``external``): start the reads that fit now."""
        with self.lock:
            self._schedule()

    def release(self, k: int) -> None:
        """The sweep has passed metacell ``k``'s farthest corner: it may be evicted."""
        with self.lock:
            self.pinned.discard(k)

    def release_all(self) -> None:
        with self.lock:
            self.pinned.clear()

    def close(self) -> None:
        with self.lock:
            self.closed = True
        if self.pool is not None:
            for fut, _ in self.inflight.values():
                fut.cancel()
            self.pool.shutdown(wait=True, cancel_futures=True)
        self.cache.clear()
        self.inflight.clear()

    # -------------------------------------------------------------- internal
    def _advance(self, k: int) -> None:
        """Move the cursor past the next use of ``k`` (uses skipped by the sweep, e.g. of a tile
        that went opaque early, are passed over)."""
        p = self.next_use(k)
        if p < len(self.seq):
            self.cursor = int(p) + 1

    def next_use(self, k: int) -> float:
        """Position in the need sequence of the next use of ``k`` at or after the cursor (inf: none)."""
        for i in range(self._indexed, len(self.seq)):  # mpi ranks extend seq chunk by chunk
            self.uses.setdefault(int(self.seq[i]), []).append(i)
        self._indexed = len(self.seq)
        p = self.uses.get(k)
        if not p:
            return float("inf")
        j = bisect_left(p, self.cursor)
        return p[j] if j < len(p) else float("inf")

    def _submit_now(self, k: int) -> Future:
        self.stats.metacells_read += 1
        if self.pool is None:
            fut: Future = Future()
            fut.set_result(self.load(k))
            return fut
        fut = self.pool.submit(self.load, k)
        fut.add_done_callback(partial(self._landed, k))
        return fut

    def _landed(self, k: int, fut: Future) -> None:
        """A read finished (on its worker thread): into the cache, and the next reads started. A
        failed read stays in ``inflight`` for :meth:`get` to raise."""
        if fut.cancelled() or fut.exception() is not None:
            return
        with self.lock:
            if self.closed or self.inflight.get(k, (None,))[0] is not fut:
                return
            self.inflight.pop(k)
            self.cache[k] = fut.result()
            self._evict()
            self._schedule()

    def _running(self) -> int:
        return sum(1 for fut, _ in self.inflight.values() if not fut.done())

    def _resident(self) -> int:
        return (sum(n for _, n in self.cache.values()) + sum(e for _, e in self.inflight.values())
                + int(self.external()))

    def _evict(self, need: int = 0, before: float = -1.0) -> bool:
        """Evict unpinned metacells, farthest next use first, until ``need`` more bytes fit the
        budget; only those next used after position ``before``. Returns whether it fits."""
        over = self._resident() + need - self.budget
        if over > 0:
            victims = sorted(((self.next_use(k), k) for k in self.cache if k not in self.pinned), reverse=True)
            if self.policy == "lru":  # oldest use first, any next use
                victims = sorted(((float("inf"), k) for k in self.cache if k not in self.pinned),
                                 key=lambda v: self.last_used.get(v[1], -1))
            for nxt, k in victims:
                if over <= 0 or nxt <= before:
                    break
                over -= self.cache.pop(k)[1]
                self._scan = 0  # the resident prefix may have a hole now
        count = len(self.cache) + len(self.inflight)
        self.stats.max_resident_metacells = max(self.stats.max_resident_metacells, count)
        return over <= 0

    def _schedule(self) -> None:
        """Start reads for the next needed metacells while the thread count allows, each only where it
        fits the budget after evicting metacells needed later than it. The positions from the cursor
        up to :attr:`_scan` are known resident (or being read) and are not looked at again: called
        after every get, step and landed read, the scan of all 64 positions was a tenth of the main
        thread's CPU in small renders where every metacell stays resident; an eviction resets it."""
        if self.pool is None or self.closed:
            return
        running = self._running()
        end = min(len(self.seq), self.cursor + 64)
        pos = max(self.cursor, self._scan)
        while pos < end and running < 2 * self.workers:
            k = self.seq[pos]
            if k not in self.cache and k not in self.inflight:
                est = int(self.estimate(k))
                # (evicts only metacells next needed after pos: none of the known resident prefix)
                if not self._evict(est, before=pos):
                    break
                self.inflight[k] = (self._submit_now(k), est)
                running += 1
            pos += 1
            self._scan = pos  # every position before it (from the cursor) is resident or in flight
        count = len(self.cache) + len(self.inflight)
        self.stats.max_resident_metacells = max(self.stats.max_resident_metacells, count)
