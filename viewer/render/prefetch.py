"""Prefetch threads for out-of-core ZSweep: read metacells ahead of the sweep, within a budget.

The renderer knows, before it starts, the order in which it will need
metacells (tile by tile, each tile's metacells by nearest corner): the
*need sequence*. A :class:`Prefetcher` walks it ahead of the sweep with a
small :class:`~concurrent.futures.ThreadPoolExecutor`, so disk reads (and the
per-view NumPy preparation of a metacell, which releases the GIL in its big
array operations) overlap the kernels. Loaded metacells stay resident in an
LRU cache while the budget allows, so a metacell needed by the next tile of
the band is not read again; a metacell is *pinned* while the sweep of the
current tile needs it and evictable once the sweep has passed its farthest
corner. Admission: resident + in-flight bytes stay within the budget, except
that a metacell the sweep needs *now* is always loaded (the renderer checks
up front that the largest one fits).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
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
                 external: Callable[[], int] | None = None) -> None:
        self.load, self.estimate = load, estimate
        self.external = external or (lambda: 0)
        self.seq, self.cursor = list(sequence), 0
        self.budget, self.workers = int(budget), int(workers)
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ugview-prefetch") \
            if workers > 0 else None
        self.cache: OrderedDict[int, tuple[Any, int]] = OrderedDict()
        self.inflight: dict[int, tuple[Future, int]] = {}
        self.pinned: set[int] = set()
        self.lock = threading.Lock()
        self.stats = st = RenderStats.of(stats)
        for key in ("metacells_read", "prefetch_hits", "max_resident_metacells", "prefetch_waits_seconds"):
            st.setdefault(key, getattr(st, key))  # reported (in --stats) even when they stay 0

    # ------------------------------------------------------------ sweep side
    def get(self, k: int) -> Any:
        """Metacell ``k``'s value, pinned; blocks until read if it is not resident yet."""
        with self.lock:
            self._advance(k)
            if k in self.cache:
                self.cache.move_to_end(k)
                self.pinned.add(k)
                self.stats.prefetch_hits += 1
                value = self.cache[k][0]
                self._schedule()
                return value
            fut, est = self.inflight.pop(k, (None, 0))
        if fut is None:
            fut = self._submit_now(k)
        elif fut.done():
            self.stats.prefetch_hits += 1
        t0 = time.perf_counter()
        value, nbytes = fut.result()
        self.stats.prefetch_waits_seconds += time.perf_counter() - t0
        with self.lock:
            self.cache[k] = (value, nbytes)
            self.pinned.add(k)
            self._evict()
            self._schedule()
        return value

    def release(self, k: int) -> None:
        """The sweep has passed metacell ``k``'s farthest corner: it may be evicted."""
        with self.lock:
            self.pinned.discard(k)

    def release_all(self) -> None:
        with self.lock:
            self.pinned.clear()

    def close(self) -> None:
        if self.pool is not None:
            for fut, _ in self.inflight.values():
                fut.cancel()
            self.pool.shutdown(wait=True, cancel_futures=True)
        self.cache.clear()
        self.inflight.clear()

    # -------------------------------------------------------------- internal
    def _advance(self, k: int) -> None:
        while self.cursor < len(self.seq) and self.seq[self.cursor] != k:
            self.cursor += 1
        self.cursor += 1

    def _submit_now(self, k: int) -> Future:
        self.stats.metacells_read += 1
        if self.pool is None:
            fut: Future = Future()
            fut.set_result(self.load(k))
            return fut
        return self.pool.submit(self.load, k)

    def _resident(self) -> int:
        return (sum(n for _, n in self.cache.values()) + sum(e for _, e in self.inflight.values())
                + int(self.external()))

    def _window(self) -> set[int]:
        return set(self.seq[self.cursor:self.cursor + 4 * max(1, self.workers) + 4])

    def _evict(self) -> None:
        """Drop least recently used, unpinned metacells not needed soon, down to the budget."""
        soon = self._window()
        over = self._resident() - self.budget
        for k in list(self.cache):
            if over <= 0:
                break
            if k in self.pinned or k in soon:
                continue
            over -= self.cache.pop(k)[1]
        count = len(self.cache) + len(self.inflight)
        self.stats.max_resident_metacells = max(self.stats.max_resident_metacells, count)

    def _schedule(self) -> None:
        """Start reads for the next needed metacells while the budget and the thread count allow."""
        if self.pool is None:
            return
        seen: set[int] = set()
        for k in self.seq[self.cursor:self.cursor + 64]:
            if len(self.inflight) >= 2 * self.workers:
                break
            if k in seen or k in self.cache or k in self.inflight:
                seen.add(k)
                continue
            seen.add(k)
            est = int(self.estimate(k))
            if self._resident() + est > self.budget:
                self._evict()
                if self._resident() + est > self.budget:
                    break
            self.stats.metacells_read += 1
            self.inflight[k] = (self.pool.submit(self.load, k), est)
        count = len(self.cache) + len(self.inflight)
        self.stats.max_resident_metacells = max(self.stats.max_resident_metacells, count)
