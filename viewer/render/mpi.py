"""Distributed ZSweep over MPI (mpi4py): image-space tiles farmed out to the ranks.

As the parallel ZSweep of Farias & Silva, the image is cut into screen tiles,
many more than ranks, and the ranks take them dynamically:

* **tiles in chunks**: the tiles in row-band order are cut into chunks of up to
  :data:`MAX_CHUNK` consecutive tiles (neighbours along a band), at least
  :data:`CHUNKS_PER_RANK` chunks a rank, and cut further where the tiles are heavy
  (:func:`chunks_by_weight`); a rank sweeps a whole chunk before it
  takes the next, so its consecutive tiles reuse its resident metacells
  (out of core) and one kernel launch covers a chunk (in core);
* **rank 0 dispatches** the chunks to whichever rank asks first, the heaviest first by an
  estimate every rank can make (the cells listed per tile in core, the cells of the metacells a
  tile meets out of core) among the chunks within the window of bands below; it also renders:
  a thread of its own answers the other ranks' requests (and takes their tiles) while rank 0's
  kernels run, the only thread of rank 0 that calls MPI during the render; every
  other rank keeps :data:`REQUESTS_AHEAD` requests in flight so its next chunk is
  there before it needs it;
* **finished tiles go to rank 0**, which puts them into the sink in row-band
  order. Only the bands ahead of the first incomplete one are buffered, and no
  chunk is handed out beyond :func:`window_bands` bands ahead of it, so what rank
  0 buffers is bounded (at most an eighth of ``--memory``) and no image is ever
  whole in memory where the sink streams;
* every rank reads its input itself: the whole mesh in core (ZSweep), or the
  metacells its tiles need from the same ``.ugc`` (out-of-core ZSweep), on a
  shared file system;
* in core the set-up is shared, not repeated: each rank finds the fronts, tile ranges
  and bands of ``1/N`` of the cells and an ``Iallgatherv`` gives every rank the whole
  (:func:`shared_cells`); no rank sorts the whole mesh by depth, each sorts only the cells of
  the chunks it gets, as it lists them (:class:`ChunkLists`).

MIR is distributed by :mod:`viewer.render.mpi_mir` (cells split for the projection, rows of
pixels for the sort and the composite); :func:`render_array` and ``ugview render`` call it.

Errors are agreed collectively (:func:`agree`) at each phase boundary: set-up
(arguments, inputs, outputs), the render, and rank 0's closing of the outputs.
An error on any rank ends every rank with exit status 2 and one ``ugview:
error:`` line, from rank 0. All waiting is a non-blocking test and a short sleep
(:func:`wait`), so idle ranks do not spin on shared cores. A rank killed outright
ends the job through ``mpiexec``; rank 0 starts a watcher process
(:func:`watch_temporaries`) that removes its temporaries if it dies that way.

:func:`world` decides whether MPI is in use: only where a launcher's variables
are in the environment (``PMI_SIZE``, ``OMPI_COMM_WORLD_SIZE``, ``PMIX_RANK``...)
is ``mpi4py`` imported, so a plain run never pays MPI's start-up; with one rank
nothing changes. On MPI, each rank's CPU driver gets ``cores / ranks on this
host`` threads unless ``POCL_CPU_MAX_CU_COUNT`` (PoCL 4+) or
``POCL_MAX_PTHREAD_COUNT`` (PoCL 3) is set, and ``UGVIEW_CL_DEVICE`` may list
one device per local rank, comma separated.

Examples
--------
>>> chunks_of(10, 4, ranks=2)
[(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7), (7, 8), (8, 9), (9, 10)]
>>> [c for c in chunks_of(64, 8, ranks=2)][:2]
[(0, 4), (4, 8)]
>>> launched_size({"PMI_SIZE": "4"}), launched_size({}), launched_size({"PMIX_RANK": "0"})
(4, 1, None)
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np

from viewer.errors import UgviewError
from viewer.render.stats import RenderStats

MAX_CHUNK = 16        # tiles in a chunk at most
CHUNKS_PER_RANK = 8   # chunks a rank at least (dynamic balance near the end of the image)
REQUESTS_AHEAD = 2    # requests a worker keeps in flight
BANDS_PER_RANK = 8    # in core: whole bands are the chunks while there are at least this many a rank
TAG_REQ, TAG_WORK, TAG_TILE, TAG_ERR, TAG_DONE, TAG_WEIGHTS = 11, 12, 13, 14, 15, 16
# variables a launcher sets: the job's size where known, else only that it is an MPI launch
SIZE_VARS = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")
LAUNCH_VARS = ("PMIX_RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK", "MPI_LOCALNRANKS")
THREAD_VARS = ("POCL_CPU_MAX_CU_COUNT", "POCL_MAX_PTHREAD_COUNT")


# ------------------------------------------------------------------- start
def launched_size(env: Any = None) -> int | None:
    """The job size the launcher's variables give: 1 for no launcher, None for a launch of unknown size."""
    env = os.environ if env is None else env
    for v in SIZE_VARS:
        if env.get(v, "").strip().isdigit():
            return int(env[v])
    return None if any(v in env for v in LAUNCH_VARS) else 1


def world(configure: bool = True) -> Any:
    """``MPI.COMM_WORLD`` when this process is one of several MPI ranks, else None.

    ``mpi4py`` is imported only under a launcher (:func:`launched_size`); ``UGVIEW_MPI=0``
    turns MPI off. ``configure``: set this rank's OpenCL threads or device (:func:`configure_local`)
    before OpenCL starts.
    """
    if os.environ.get("UGVIEW_MPI", "") == "0":
        return None
    n = launched_size()
    if n == 1:
        return None
    try:
        from mpi4py import MPI
    except ImportError:
        if n is None:
            return None
        raise UgviewError(f"started by an MPI launcher with {n} ranks, but mpi4py is not installed "
                          f"(pip install 'ugview[mpi]'); or set UGVIEW_MPI=0 to run each copy alone") from None
    comm = MPI.COMM_WORLD
    if comm.Get_size() <= 1:
        return None
    if configure:
        configure_local(comm)
    return comm


def local_ranks(comm: Any) -> tuple[int, int]:
    """(this rank's number on its host, ranks on its host)."""
    from mpi4py import MPI

    local = comm.Split_type(MPI.COMM_TYPE_SHARED)
    try:
        return local.Get_rank(), local.Get_size()
    finally:
        local.Free()


def configure_local(comm: Any, env: Any = None) -> dict[str, str]:
    """Before OpenCL starts: ``cores / local ranks`` CPU-driver threads, and the local rank's entry of
    a comma-separated ``UGVIEW_CL_DEVICE``. Returns what it set."""
    env = os.environ if env is None else env
    lr, ln = local_ranks(comm)
    return configure_env(lr, ln, env)


def configure_env(local_rank: int, local_size: int, env: Any) -> dict[str, str]:
    """The settings of :func:`configure_local` for a rank of a host (tests call it directly).

    >>> e = {"UGVIEW_CL_DEVICE": "0:0,0:1"}
    >>> sorted(configure_env(1, 2, e).items())[-1], e["UGVIEW_CL_DEVICE"]
    (('UGVIEW_CL_DEVICE', '0:1'), '0:1')
    """
    done: dict[str, str] = {}
    if not any(v in env for v in THREAD_VARS):
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cores = os.cpu_count() or 1
        n = str(max(1, cores // max(1, local_size)))
        for v in THREAD_VARS:
            env[v] = done[v] = n
    dev = env.get("UGVIEW_CL_DEVICE", "")
    if "," in dev:
        parts = [p.strip() for p in dev.split(",") if p.strip()]
        if parts:
            env["UGVIEW_CL_DEVICE"] = done["UGVIEW_CL_DEVICE"] = parts[local_rank % len(parts)]
    return done


def check_method(method: str) -> None:
    """Every method runs under MPI: MIR through :mod:`viewer.render.mpi_mir` (kept for callers)."""


# ------------------------------------------------------------------ waiting
def wait(req: Any, poll: Callable[[], None] | None = None) -> Any:
    """Wait for a request by testing and sleeping (MPICH's blocking waits spin a core)."""
    delay = 1e-4
    while True:
        done, value = req.test()
        if done:
            return value
        if poll is not None:
            poll()
        time.sleep(delay)
        delay = min(delay * 2, 5e-3)


def _iallreduce_max(comm: Any, value: int) -> int:
    from mpi4py import MPI

    send, recv = np.array([value], np.int64), np.zeros(1, np.int64)
    req = comm.Iallreduce(send, recv, op=MPI.MAX)
    delay = 1e-4
    while not req.Test():
        time.sleep(delay)
        delay = min(delay * 2, 5e-3)
    return int(recv[0])


def barrier(comm: Any) -> None:
    req = comm.Ibarrier()
    delay = 1e-4
    while not req.Test():
        time.sleep(delay)
        delay = min(delay * 2, 5e-3)


def describe(e: BaseException) -> str:
    """One line for an exception; a bug's traceback goes to this rank's stderr as well."""
    if isinstance(e, UgviewError):
        return str(e)
    if isinstance(e, OSError):
        return f"{e.filename + ': ' if getattr(e, 'filename', None) else ''}{e.strerror or e}"
    traceback.print_exception(type(e), e, e.__traceback__, file=sys.stderr)
    return f"internal error: {type(e).__name__}: {e}"


def agree(comm: Any, error: BaseException | str | None) -> str | None:
    """Collective: None when no rank had an error, else the first failing rank's message (on every rank)."""
    msg = None if error is None else (error if isinstance(error, str) else describe(error))
    if not _iallreduce_max(comm, 0 if msg is None else 1):
        return None
    msgs = comm.allgather(msg)
    for r, m in enumerate(msgs):
        if m is not None:
            return m if r == 0 else f"rank {r} on {comm_host(comm, r)}: {m}"
    return "an error on another rank"


_HOSTS: list[str] | None = None


def comm_host(comm: Any, r: int) -> str:
    return _HOSTS[r] if _HOSTS and r < len(_HOSTS) else "?"


def phase(comm: Any, fn: Callable[[], Any], everywhere: bool = False) -> Any:
    """Run ``fn`` on every rank, then agree: its result, or a UgviewError (rank 0; every rank with
    ``everywhere``, as the Python API wants) / :class:`RankFailed` (the others)."""
    result, error = None, None
    try:
        result = fn()
    except Exception as e:  # noqa: BLE001 - every rank must reach the agreement
        error = e
    raise_agreed(comm, agree(comm, error), everywhere)
    return result


class RankFailed(SystemExit):
    """Ends a rank other than 0 after an agreed error: exit status 2, nothing printed (rank 0 prints it)."""

    def __init__(self) -> None:
        super().__init__(2)


def raise_agreed(comm: Any, msg: str | None, everywhere: bool = False) -> None:
    if msg is None:
        return
    if everywhere or comm.Get_rank() == 0:
        raise UgviewError(msg)
    raise RankFailed()


def hosts(comm: Any) -> list[str]:
    global _HOSTS
    _HOSTS = comm.allgather(socket.gethostname())
    return _HOSTS


# -------------------------------------------------------------------- tiles
def chunks_of(n_tiles: int, ntx: int, ranks: int) -> list[tuple[int, int]]:
    """Consecutive tile ranges ``[a, b)`` in row-band order: at least :data:`CHUNKS_PER_RANK` a rank,
    at most :data:`MAX_CHUNK` tiles and never more than a band."""
    size = max(1, min(MAX_CHUNK, ntx, n_tiles // max(1, CHUNKS_PER_RANK * ranks)))
    return [(a, min(a + size, n_tiles)) for a in range(0, n_tiles, size)]


def chunks_by_weight(weights: np.ndarray, ntx: int, ranks: int) -> list[tuple[int, int]]:
    """:func:`chunks_of` cut further where the estimated weights are heavy: a chunk ends before it
    would weigh more than ``total / (CHUNKS_PER_RANK * ranks)`` (a tile heavier than that is a
    chunk of its own), so that heaviest-first dispatch can balance the ranks.

    >>> chunks_by_weight(np.array([1, 1, 1, 1, 9, 1, 1, 1.]), 8, 1)
    [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7), (7, 8)]
    >>> chunks_by_weight(np.array([1, 1, 1, 1, 8, 1, 1, 1.]), 8, 1)[:1]
    [(0, 1)]
    """
    w = np.asarray(weights, np.float64) + 1.0  # a tile costs something even when empty
    cap = w.sum() / max(1, CHUNKS_PER_RANK * ranks)
    out = []
    for a, b in chunks_of(len(w), ntx, ranks):
        start, acc = a, 0.0
        for t in range(a, b):
            if t > start and acc + w[t] > cap:
                out.append((start, t))
                start, acc = t, 0.0
            acc += w[t]
        out.append((start, b))
    return out


def window_bands(width: int, tile: int, n_bands: int, memory: int) -> int:
    """Bands rank 0 may buffer ahead of the first incomplete one: an eighth of ``memory``, at least 2."""
    band = tile * width * 16
    return int(max(2, min(n_bands, (memory // 8) // max(1, band))))


def band_chunks(n_tiles: int, ntx: int, ranks: int) -> list[tuple[int, int]] | None:
    """In core, the chunks when the image has at least :data:`BANDS_PER_RANK` bands a rank: every
    band of tiles is one chunk (one launch, its cells listed and sorted once, its cost known from the
    set-up's exchange without a per-tile estimate: :func:`band_weights`); else None (chunks of
    tiles within bands, :func:`chunks_by_weight`).

    >>> band_chunks(1024, 32, 2)[:2], band_chunks(1024, 32, 8)
    ([(0, 32), (32, 64)], None)
    """
    n_bands = -(-n_tiles // ntx)
    if n_bands < BANDS_PER_RANK * ranks:
        return None
    return [(a, min(a + ntx, n_tiles)) for a in range(0, n_tiles, ntx)]


def band_weights(ranges: tuple[np.ndarray, ...], nty: int) -> np.ndarray:
    """The cells listed per band of tiles (a cell counts once for each tile it meets: the sum of
    :func:`tile_weights` over the band's tiles), from the cells' tile ranges by a difference array
    over the bands: two bincounts, no expansion.

    >>> r = (np.array([0, 1, 0]), np.array([1, 0, 0]), np.array([0, 0, 1]), np.array([1, 0, 1]))
    >>> band_weights(r, 2).tolist()
    [2, 3]
    """
    tx0, tx1, ty0, ty1 = ranges
    w = np.maximum(np.asarray(tx1, np.int64) - tx0 + 1, 0)
    w[np.asarray(ty0) > np.asarray(ty1)] = 0
    d = np.bincount(ty0, weights=w, minlength=nty + 1)[:nty + 1]
    d[:nty + 1] -= np.bincount(np.asarray(ty1, np.int64) + 1, weights=w, minlength=nty + 1)[:nty + 1]
    return np.rint(np.cumsum(d[:nty])).astype(np.int64)


class Master:
    """Rank 0's side of the farm: hands out chunks, gathers tiles, streams complete bands to ``sink``."""

    def __init__(self, comm: Any, tiles: list[tuple[int, int, int, int]], ntx: int, sink: Any,
                 memory: int, on_progress: Callable[[int, int], None] | None = None) -> None:
        self.comm, self.tiles, self.ntx, self.sink = comm, tiles, ntx, sink
        self.n_bands = -(-len(tiles) // ntx)
        self.chunks = chunks_of(len(tiles), ntx, comm.Get_size())
        self.window = window_bands(sink.width if hasattr(sink, "width") else tiles[-1][0] + tiles[-1][2],
                                   tiles[0][3], self.n_bands, memory)
        self.next = 0                          # chunks handed out: order[:next]
        self.order = list(range(len(self.chunks)))
        self.cost: list[float] | None = None
        self.stopped = False
        self.waiting: deque[int] = deque()
        self.live = set(range(1, comm.Get_size()))
        self.band_have = [0] * self.n_bands
        self.buf: dict[int, dict[int, np.ndarray]] = {}
        self.emitted = 0
        self.done_tiles = 0
        self.max_buffered = 0
        self.on_progress = on_progress
        self.sink_error: BaseException | None = None
        # rank 0 serves the other ranks on a thread of its own while its kernels run (a request
        # answered only between rank 0's launches left the other rank idle: Blunt Fin x8 in core,
        # rank 1 waited 1.5 s of 6.5 s for its chunks); the lock guards the dispatch and the sink
        self.lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self.serve_error: BaseException | None = None
        self.serve_cpu = 0.0  # the serving thread's CPU seconds

    # --------------------------------------------------------- dispatch
    def _band_of(self, t: int) -> int:
        return t // self.ntx

    def set_weights(self, weights: np.ndarray) -> None:
        """Estimated cost of every tile (cells listed in core, metacell cells out of core): from now
        on the heaviest chunk within the window goes first (longest-processing-time order)."""
        if self.next:  # chunks already handed out keep their cut
            raise RuntimeError("set_weights after the dispatch began")
        w = np.asarray(weights, np.float64)
        chunks = chunks_by_weight(w, self.ntx, self.comm.Get_size())
        self.set_chunks(chunks, [float(w[a:b].sum()) + (b - a) for a, b in chunks])

    def set_chunks(self, chunks: list[tuple[int, int]], cost: list[float]) -> None:
        """Chunks and their estimated costs given (in core, whole bands: :func:`band_chunks`): the
        heaviest within the window goes first, as after :meth:`set_weights`."""
        if self.next:
            raise RuntimeError("set_chunks after the dispatch began")
        self.chunks = list(chunks)
        self.order = list(range(len(self.chunks)))
        self.cost = [float(c) for c in cost]

    def take(self) -> tuple[int, int] | None | Literal[False]:
        """The next chunk, None when none is left (or after an error), False when the window is full.

        Chunks go in row-band order, or with :meth:`set_weights` the heaviest first among those
        whose bands lie within the window (the sink still gets whole bands in order)."""
        if self.stopped or self.next >= len(self.chunks):
            return None
        limit = self.emitted + self.window
        if self.cost is None:
            a, b = self.chunks[self.order[self.next]]
            if self._band_of(b - 1) >= limit:
                return False
            self.next += 1
            return a, b
        best = -1
        for i in range(self.next, len(self.order)):  # remaining chunks, in row-band order
            c = self.order[i]
            if self._band_of(self.chunks[c][1] - 1) >= limit:
                break
            if best < 0 or self.cost[c] > self.cost[self.order[best]]:
                best = i
        if best < 0:
            return False
        c = self.order.pop(best)
        self.order.insert(self.next, c)
        self.next += 1
        return self.chunks[c]

    def _answer_waiting(self) -> None:
        while self.waiting:
            c = self.take()
            if c is False:
                return
            r = self.waiting.popleft()
            self.comm.send(c, dest=r, tag=TAG_WORK)

    def service(self) -> bool:
        """Handle every message that has arrived (requests, tiles, errors, ends); never blocks long.
        Returns whether there was one."""
        from mpi4py import MPI

        status = MPI.Status()
        handled = False
        while self.comm.Iprobe(source=MPI.ANY_SOURCE, tag=MPI.ANY_TAG, status=status):
            handled = True
            src, tag = status.Get_source(), status.Get_tag()
            msg = self.comm.recv(source=src, tag=tag)
            if tag == TAG_REQ:
                self.waiting.append(src)
            elif tag == TAG_TILE:
                self.put(*msg)
            elif tag == TAG_ERR:
                self.stop()
            elif tag == TAG_DONE:
                self.live.discard(src)
        self._answer_waiting()
        return handled

    @property
    def serving(self) -> bool:
        return self._thread is not None

    def serve_in_background(self) -> None:
        """From now on a thread serves the other ranks (the only thread of this rank calling MPI
        until :meth:`stop_serving`); call it once the weights are set."""
        if self._thread is None and self.live:
            self._halt.clear()
            self._thread = threading.Thread(target=self._serve, name="ugview-mpi-dispatch", daemon=True)
            self._thread.start()

    def _serve(self) -> None:
        delay = 1e-4
        c0 = time.thread_time()
        try:
            while not self._halt.is_set():
                with self.lock:
                    busy = self.service()
                delay = 1e-4 if busy else min(delay * 2, 2e-3)
                self._halt.wait(delay)
        except BaseException as e:  # noqa: BLE001 - agreed at the end of the render
            self.serve_error = e
            with self.lock:
                self.stop()
        finally:
            self.serve_cpu += time.thread_time() - c0

    def stop_serving(self) -> None:
        """End the serving thread (before :meth:`finish`, which serves on the calling thread)."""
        if self._thread is not None:
            self._halt.set()
            self._thread.join()
            self._thread = None

    def stop(self) -> None:
        """After an error anywhere: no more chunks; every request is answered with None."""
        self.stopped = True

    # --------------------------------------------------------- gathering
    def put(self, t: int, img: np.ndarray) -> None:
        if self.stopped:
            return
        band = self._band_of(t)
        self.buf.setdefault(band, {})[t] = img
        self.band_have[band] += 1
        self.max_buffered = max(self.max_buffered, sum(len(v) for v in self.buf.values()))
        while self.emitted < self.n_bands:
            need = min(self.ntx, len(self.tiles) - self.emitted * self.ntx)
            if self.band_have[self.emitted] < need:
                break
            for k, im in sorted(self.buf.pop(self.emitted).items()):
                x0, y0 = self.tiles[k][:2]
                try:
                    self.sink.put(x0, y0, im)
                except BaseException as e:  # a full disk: agreed at the end of the render
                    self.sink_error = self.sink_error or e
                    self.stop()
                    return
                self.done_tiles += 1
                if self.on_progress is not None:
                    self.on_progress(self.done_tiles, len(self.tiles))
            self.emitted += 1

    # ------------------------------------------------------------ rank 0
    def chunks_for_self(self, flush: Callable[[], None], waited: list[float]) -> Iterator[tuple[int, int]]:
        """Rank 0's own chunks (the serving thread answers the others meanwhile); while the window is
        full it delivers its pending tiles and waits."""
        self.serve_in_background()
        while True:
            with self.lock:
                if not self.serving:
                    self.service()
                c = self.take()
            if c is None:
                return
            if c is False:
                t0 = time.perf_counter()
                flush()
                delay = 1e-4
                while c is False:
                    time.sleep(delay)
                    delay = min(delay * 2, 2e-3)
                    with self.lock:
                        if not self.serving:
                            self.service()
                        c = self.take()
                waited[0] += time.perf_counter() - t0
                if c is None:
                    return
            yield c

    def finish(self) -> None:
        """Serve until every other rank has ended (and, without an error, every band is out)."""
        self.stop_serving()
        delay = 1e-4
        while self.live or (not self.stopped and self.emitted < self.n_bands):
            self.service()
            if self.stopped:
                while self.waiting:
                    self.comm.send(None, dest=self.waiting.popleft(), tag=TAG_WORK)
            time.sleep(delay)
            delay = min(delay * 2, 2e-3)


class Worker:
    """A rank other than 0: asks for chunks ahead, sends its finished tiles to rank 0."""

    def __init__(self, comm: Any) -> None:
        self.comm = comm
        self.replies: deque[Any] = deque()
        self.sends: list[Any] = []
        self.ended = False

    def _ask(self) -> None:
        while not self.ended and len(self.replies) < REQUESTS_AHEAD:
            self.comm.send(0, dest=0, tag=TAG_REQ)
            self.replies.append(self.comm.irecv(source=0, tag=TAG_WORK))

    def chunks(self, flush: Callable[[], None], waited: list[float]) -> Iterator[tuple[int, int]]:
        while True:
            self._ask()
            if not self.replies:
                return
            req = self.replies[0]
            done, c = req.test()
            if not done:
                t0 = time.perf_counter()
                flush()  # the tiles still on the device may be what rank 0's window waits for
                c = wait(req, self._reap)
                waited[0] += time.perf_counter() - t0
            self.replies.popleft()
            if c is None:
                self.ended = True
                self.drain()
                return
            yield c

    def deliver(self, t: int, img: np.ndarray) -> None:
        self.sends.append(self.comm.isend((t, np.ascontiguousarray(img)), dest=0, tag=TAG_TILE))
        self._reap()

    def _reap(self) -> None:
        self.sends = [s for s in self.sends if not s.test()[0]]

    def drain(self) -> None:
        """Wait for the replies still due and the tiles still being sent."""
        self.ended = True
        while self.replies:
            wait(self.replies.popleft())
        for s in self.sends:
            wait(s)
        self.sends = []

    def fail(self) -> None:
        self.comm.send(None, dest=0, tag=TAG_ERR)

    def end(self) -> None:
        self.comm.send(None, dest=0, tag=TAG_DONE)


# ----------------------------------------------------------- rank renderers
class _Source:
    """What a rank's renderer sees: its chunks (lazily), where its tiles go, the time it waited."""

    def __init__(self, comm: Any, master: Master | None, tiles: list, ntx: int) -> None:
        self.comm, self.master, self.tiles, self.ntx = comm, master, tiles, ntx
        self.worker = None if master is not None else Worker(comm)
        self.index = {(x0, y0): k for k, (x0, y0, _, _) in enumerate(tiles)}
        self.waited = [0.0]
        self.count = 0

    def chunks(self, flush: Callable[[], None] = lambda: None) -> Iterator[tuple[int, int]]:
        if self.master is not None:
            return self.master.chunks_for_self(flush, self.waited)
        assert self.worker is not None  # every rank but 0 has one
        return self.worker.chunks(flush, self.waited)

    def deliver(self, x0: int, y0: int, img: np.ndarray) -> None:
        t = self.index[(x0, y0)]
        self.count += 1
        if self.master is not None:
            img = np.array(img, np.float32)
            with self.master.lock:
                self.master.put(t, img)
                if not self.master.serving:
                    self.master.service()
        else:
            assert self.worker is not None
            self.worker.deliver(t, img)

    def poll(self) -> None:
        if self.master is not None and not self.master.serving:
            with self.master.lock:
                self.master.service()


def tile_weights(ranges: tuple[np.ndarray, ...], ntx: int, nty: int) -> np.ndarray:
    """Cells listed per tile (row-band order) from the cells' tile ranges, without listing them:
    a 2-D difference array of the rectangles, summed up both axes."""
    keep = np.flatnonzero((ranges[0] <= ranges[1]) & (ranges[2] <= ranges[3]))
    tx0, tx1, ty0, ty1 = (np.take(np.asarray(r, np.int64 if (ntx + 1) * (nty + 1) >= 2**31 else np.int32), keep)
                          for r in ranges)
    w = ntx + 1
    n = (nty + 1) * w
    a, b = ty0 * w, (ty1 + 1) * w
    d = np.bincount(a + tx0, minlength=n)
    d -= np.bincount(a + tx1 + 1, minlength=n)
    d -= np.bincount(b + tx0, minlength=n)
    d += np.bincount(b + tx1 + 1, minlength=n)
    grid = d.reshape(nty + 1, w).cumsum(axis=0).cumsum(axis=1)
    return grid[:nty, :ntx].ravel()


def shared_tile_weights(src: Any, ranges: tuple[np.ndarray, ...], ntx: int, nty: int) -> np.ndarray | None:
    """:func:`tile_weights` with the cells shared among the ranks, summed on rank 0 (None on the
    others): rank 0 alone summing every cell held the other ranks up before their first chunk
    (they wait for the dispatch, which waits for the weights). Point to point, not a collective:
    a rank that failed before sending its part sends its error instead (:meth:`Worker.fail`), and
    rank 0 then stops the dispatch rather than wait."""
    comm = getattr(src, "comm", None)
    if comm is None or comm.Get_size() == 1:
        return tile_weights(ranges, ntx, nty)
    from mpi4py import MPI

    n, rank, size = len(ranges[0]), comm.Get_rank(), comm.Get_size()
    lo, hi = n * rank // size, n * (rank + 1) // size
    mine = np.ascontiguousarray(tile_weights(tuple(r[lo:hi] for r in ranges), ntx, nty), np.int64)
    if rank != 0:  # pickled, as every message rank 0's service() may take (and drop, after an error)
        comm.send(mine, dest=0, tag=TAG_WEIGHTS)
        return None
    total = mine.copy()
    pending, status, delay = set(range(1, size)), MPI.Status(), 1e-4
    while pending:
        if comm.Iprobe(source=MPI.ANY_SOURCE, tag=TAG_WEIGHTS, status=status):
            total += comm.recv(source=status.Get_source(), tag=TAG_WEIGHTS)
            pending.discard(status.Get_source())
            delay = 1e-4
        elif comm.Iprobe(source=MPI.ANY_SOURCE, tag=TAG_ERR, status=status):
            comm.recv(source=status.Get_source(), tag=TAG_ERR)
            if src.master is not None:
                src.master.stop()  # that rank's own error is what the ranks agree on
            break
        else:
            time.sleep(delay)
            delay = min(delay * 2, 2e-3)
    return total


def _columns(cells: np.ndarray) -> list[np.ndarray]:
    """The cells' 4 vertex columns as the index type ``np.take`` uses (it converts int32 indices on
    every call otherwise: 8 bytes a cell of fresh pages per gather)."""
    return [np.ascontiguousarray(cells[:, k], np.intp) for k in range(4)]


def cell_fronts(eyev: np.ndarray, cells: np.ndarray | list[np.ndarray]) -> np.ndarray:
    """Each cell's front-most vertex depth, bitwise as :func:`viewer.render.zsweep.sweep_order`
    gives it (an exact minimum), without its sort. ``cells``: (m, 4), or its :func:`_columns`."""
    cols = _columns(cells) if isinstance(cells, np.ndarray) else cells
    z = np.ascontiguousarray(eyev[:, 2])
    front = np.take(z, cols[0])
    other = np.empty_like(front)
    for c in cols[1:]:
        np.take(z, c, out=other, mode="clip")  # valid indices: "clip" is not buffered as "raise" is
        np.minimum(front, other, out=front)
    return front


def bin_share(camera: Any, eyev: np.ndarray, cells: np.ndarray | list[np.ndarray], tile: int, width: int,
              height: int) -> tuple[np.ndarray, ...]:
    """:func:`viewer.render.zsweep.bin_cells`, bit for bit (the same operations on the same values:
    the vertices' tile numbers, then the min / max of 4 gathered columns a cell), with fewer
    temporaries: the index columns converted once (:func:`_columns`, shared with
    :func:`cell_fronts`), the gathers and reductions in place. With the 1 MiB mmap threshold that
    ``ugview render`` sets, every big temporary is fresh pages the kernel faults in and zeroes:
    ``bin_cells`` on half of Blunt Fin x8 (a rank's share of 2) took 35 K faults and 0.15 s of CPU,
    three times its arithmetic. The tests compare it with ``bin_cells``."""
    from viewer.render.sweep import vertex_pixels
    from viewer.render.zsweep import clip_tile_ranges

    cols = _columns(cells) if isinstance(cells, np.ndarray) else cells
    lo_x, hi_x, lo_y, hi_y = vertex_pixels(camera, eyev, width, height)
    ntx, nty = -(-width // tile), -(-height // tile)
    small = np.int16 if max(ntx, nty) < 2**14 else np.int32
    scratch = np.empty(len(lo_x), np.float64)
    m = len(cols[0])
    a, b = np.empty(m, small), np.empty(m, small)
    out = []
    for v, shift, lim, fn in ((lo_x, -1.5, width, np.minimum), (hi_x, 1.5, width, np.maximum),
                              (lo_y, -1.5, height, np.minimum), (hi_y, 1.5, height, np.maximum)):
        np.copyto(scratch, v)  # floor(clip(v - 0.5 + shift, -1, lim) / tile), as bin_cells has it
        np.subtract(scratch, 0.5, out=scratch)
        np.add(scratch, shift, out=scratch)
        np.clip(scratch, -1, lim, out=scratch)
        np.divide(scratch, tile, out=scratch)
        np.floor(scratch, out=scratch)
        t = scratch.astype(small)
        np.take(t, cols[0], out=a, mode="clip")  # valid indices: "clip" is not buffered as "raise" is
        for c in cols[1:]:
            np.take(t, c, out=b, mode="clip")
            fn(a, b, out=a)
        out.append(a.astype(np.int32))
    return clip_tile_ranges(out, ntx, nty)


def band_groups(ranges: tuple[np.ndarray, ...], n_bands: int, base: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The cells of every band of tiles (ids ``base + i``, ascending), band after band, and the
    cells of each band (``n_bands``): the (cell, band) pairs of one expansion and one stable sort
    by band (an empty range meets no band).

    >>> r = (np.array([0, 1, 0]), np.array([0, 0, 0]), np.array([1, 0, 0]), np.array([1, 0, 1]))
    >>> items, counts = band_groups(r, 2, base=10)
    >>> items.tolist(), counts.tolist()
    ([12, 10, 12], [1, 2])
    """
    tx0, tx1, ty0, ty1 = ranges
    span = np.subtract(ty1, ty0, dtype=np.int32)  # in place where it can: fewer fresh pages
    span += 1
    np.maximum(span, 0, out=span)
    span[tx0 > tx1] = 0
    item = np.repeat(np.arange(len(span), dtype=np.int32), span)
    starts = np.cumsum(span, dtype=np.int32)
    starts -= span
    band = np.arange(len(item), dtype=np.int32)  # the band of each (cell, band) pair
    band -= np.take(starts, item)
    band += np.take(np.asarray(ty0, np.int32), item)
    by = np.argsort(band.astype(np.uint16) if n_bands < 2**16 else band, kind="stable")
    items = np.take(item, by)
    if base:
        items += np.int32(base)
    return items, np.bincount(band, minlength=n_bands)[:n_bands].astype(np.int64)


def allgather_parts(comm: Any, parts: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """Collective: every rank's 1-D arrays, each concatenated in rank order (``Allgatherv``); and
    the lengths (ranks, parts). Call it once every rank is known to be there (after :func:`agree`):
    blocking, so MPI moves the data at once (an ``Iallgatherv`` tested between sleeps took 130 ms
    for Blunt Fin x8's 30 MB, against a few here), and nobody spins long waiting."""
    size = comm.Get_size()
    lens = np.zeros((size, len(parts)), np.int64)
    comm.Allgather(np.array([len(p) for p in parts], np.int64), lens)
    out = []
    for j, p in enumerate(parts):
        c = lens[:, j]
        whole = np.empty(int(c.sum()), p.dtype)
        comm.Allgatherv(np.ascontiguousarray(p), [whole, (c.tolist(), (np.cumsum(c) - c).tolist())])
        out.append(whole)
    return out, lens


def merge_bands(items: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every rank's :func:`band_groups` (``items`` concatenated in rank order, ``counts`` (ranks,
    bands)) as one: each band's cells from rank 0's on (ascending, as the ranks' cell ranges are),
    and the offsets of each band's run."""
    ends = np.cumsum(counts.ravel()).reshape(counts.shape)
    starts = ends - counts
    pieces = [items[starts[r, b]:ends[r, b]] for b in range(counts.shape[1]) for r in range(counts.shape[0])]
    offsets = np.zeros(counts.shape[1] + 1, np.int64)
    np.cumsum(counts.sum(axis=0), out=offsets[1:])
    return (np.concatenate(pieces) if pieces else items[:0]), offsets


class ChunkLists:
    """In core, the cells of a chunk's tiles in sweep order, listed when the chunk comes: a rank
    lists only its own tiles, from the cells of the chunk's band (every band's cells, in id order,
    from :func:`band_groups`), and sorts only those by their fronts: no rank sorts the whole mesh,
    nor lists the whole image as one process does. The same cells in the same order as
    :func:`viewer.render.sweep.tile_lists` gives each tile (a stable sort of a band's cells by front,
    in id order, keeps the whole mesh's sweep order among them)."""

    def __init__(self, ranges: tuple[np.ndarray, ...], front: np.ndarray, ntx: int, nty: int,
                 bands: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.ranges = tuple(np.asarray(r) for r in ranges)  # tx0, tx1, ty0, ty1 by cell id
        self.front, self.ntx, self.nty = np.asarray(front, np.float32), ntx, nty
        self._by_band = bands

    def _bands(self) -> tuple[np.ndarray, np.ndarray]:
        """Every band's cells, band after band, and the offsets of each band's run (once)."""
        if self._by_band is None:
            items, counts = band_groups(self.ranges, self.nty)
            offsets = np.zeros(self.nty + 1, np.int64)
            np.cumsum(counts, out=offsets[1:])
            self._by_band = (items, offsets)
        return self._by_band

    def _meeting_rows(self, r0: int, r1: int) -> np.ndarray:
        cells, offsets = self._bands()
        nb = len(offsets) - 1
        runs = [cells[offsets[r]:offsets[r + 1]] for r in range(r0, r1 + 1) if r < nb]
        if not runs:
            return cells[:0]
        sel = runs[0]
        for more in runs[1:]:  # a chunk across bands (a band's width not a multiple of the chunk's)
            sel = np.union1d(sel, more)
        return sel

    @staticmethod
    def _one_band(sel: np.ndarray, tx0: np.ndarray, tx1: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
        """The chunk's tiles are consecutive columns of one band: the (cell, column) pairs of one
        expansion, one stable sort by column, and the columns' runs are the tiles' lists in order
        (what :func:`viewer.render.sweep.tile_lists` gives, without its rows' expansion and copies)."""
        wx = np.subtract(tx1, tx0, dtype=np.int32)
        wx += 1
        # repeats, not gathers by a pair's cell: no int64 index arrays (26 bytes a pair, not 38)
        first = np.cumsum(wx, dtype=np.int32)
        np.subtract(tx0, first, out=first)
        first += wx  # a pair's column = its cell's first column + its place among the cell's pairs
        col = np.repeat(first, wx)
        del first
        col += np.arange(len(col), dtype=np.int32)
        by = np.argsort(col.astype(np.uint16) if w < 2**16 else col, kind="stable")
        offsets = np.zeros(w + 1, np.int64)
        np.cumsum(np.bincount(col, minlength=w), out=offsets[1:])
        del col
        return np.take(np.repeat(sel, wx), by), offsets

    def __call__(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(cells, offsets) of tiles ``a`` to ``b - 1``, offsets relative to the chunk."""
        from viewer.render.sweep import argsort_stable, tile_lists

        ntx = self.ntx
        r0, r1 = a // ntx, (b - 1) // ntx
        c0, c1 = (a % ntx, (b - 1) % ntx) if r0 == r1 else (0, ntx - 1)
        sel = self._meeting_rows(r0, r1).astype(np.intp)  # converted once, not at every gather
        R = self.ranges
        # np.take: several times fancy indexing's speed on these gathers; the columns first, the
        # rows only of the cells that meet the chunk's columns
        tx0, tx1 = np.take(R[0], sel), np.take(R[1], sel)
        if c0 > 0 or c1 < ntx - 1:  # a whole band's cells all meet it
            keep = np.flatnonzero((tx0 <= c1) & (tx1 >= c0))
            sel, tx0, tx1 = np.take(sel, keep), np.take(tx0, keep), np.take(tx1, keep)
        by_front = argsort_stable(np.take(self.front, sel))  # sweep order among the chunk's cells
        ids, tx0, tx1 = np.take(sel, by_front), np.take(tx0, by_front), np.take(tx1, by_front)
        del by_front
        sel = ids.astype(np.int32)  # the kernel's list type
        w, h = c1 - c0 + 1, r1 - r0 + 1
        np.clip(tx0, c0, c1, out=tx0)
        np.clip(tx1, c0, c1, out=tx1)
        tx0 -= c0
        tx1 -= c0
        if r0 == r1:  # one band (every chunk but where a band's width is no multiple of the chunk's)
            return self._one_band(sel, tx0, tx1, w)
        ty0, ty1 = np.take(R[2], ids), np.take(R[3], ids)
        np.clip(ty0, r0, r1, out=ty0)
        np.clip(ty1, r0, r1, out=ty1)
        ty0 -= r0
        ty1 -= r0
        lc, loff = tile_lists((tx0, tx1, ty0, ty1), np.arange(len(sel), dtype=np.int32), w, h)
        cells = np.take(sel, lc)
        parts, offsets = [], [0]
        for t in range(a, b):
            lt = (t // ntx - r0) * w + (t % ntx - c0)
            parts.append(cells[loff[lt]:loff[lt + 1]])
            offsets.append(offsets[-1] + len(parts[-1]))
        return (np.concatenate(parts) if parts else cells[:0]), np.asarray(offsets, np.int64)


def shared_cells(src: Any, camera: Any, eyev: np.ndarray, cells4: np.ndarray, tile: int, width: int,
                 height: int, st: RenderStats | None = None
                 ) -> tuple[np.ndarray, tuple[np.ndarray, ...], tuple[np.ndarray, np.ndarray], np.ndarray]:
    """In core, every cell's front, tile range and band, the cells shared among the ranks: each rank
    computes those of ``1/N`` of the cells (by id) and :func:`allgather_parts` gives every rank the
    whole (a rank repeating them for the whole mesh cost 2 ranks about 0.3 s each of Blunt Fin x8's
    2 s). An error in a rank's share is agreed first (collective), so no rank waits in the exchange
    for one that failed: every rank raises it. Returns (front, ranges, (band cells, band offsets),
    cells listed per band (:func:`band_weights`, the in-core dispatch's estimate))."""
    comm = getattr(src, "comm", None)
    size = comm.Get_size() if comm is not None else 1
    rank = comm.Get_rank() if comm is not None else 0
    m = len(cells4)
    nty = -(-height // tile)
    lo, hi = m * rank // size, m * (rank + 1) // size
    error: BaseException | None = None
    c0 = time.process_time()
    try:
        cols = _columns(cells4[lo:hi])
        front = cell_fronts(eyev, cols)
        ranges = bin_share(camera, eyev, cols, tile, width, height)
        del cols
        items, counts = band_groups(ranges, nty, base=lo)
        bw = band_weights(ranges, nty)
    except Exception as e:  # noqa: BLE001 - agreed below
        if size == 1:
            raise
        error = e
    if size == 1:
        offsets = np.zeros(nty + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        return front, ranges, (items, offsets), bw
    t0, c1 = time.perf_counter(), time.process_time()
    if st is not None:
        st["share_cpu_seconds"] = c1 - c0
    msg = agree(comm, error)
    if msg is not None:
        raise UgviewError(msg)
    parts, _ = allgather_parts(comm, [front, *ranges, items, np.ascontiguousarray(counts, np.int64), bw])
    front, tx0, tx1, ty0, ty1, items, counts, bw = parts
    bands = merge_bands(items, counts.reshape(size, nty))
    if st is not None:  # the exchange, waiting for the slowest rank's share included
        st["exchange_seconds"] = time.perf_counter() - t0
        st["exchange_cpu_seconds"] = time.process_time() - c1
    return front, (tx0, tx1, ty0, ty1), bands, bw.reshape(size, nty).sum(axis=0)


def _zsweep_rank(mesh: Any, camera: Any, tf: Any, width: int, height: int, tile: int, memory: int,
                 src: _Source, st: RenderStats, cancel: Any, rt: Any) -> None:
    """In-core ZSweep of the chunks this rank gets: render_zsweep's eye space, the cells' fronts,
    tile ranges and bands shared among the ranks (:func:`shared_cells`), then each chunk's tiles
    listed in sweep order (:class:`ChunkLists`) and swept in one launch."""
    from viewer.render import zsweep as Z
    from viewer.render.sweep import eye_vertices, sweep_tiles

    t0, c0 = time.perf_counter(), time.process_time()
    eyev = eye_vertices(camera, mesh.points, mesh.scalar)
    cells4 = mesh.cells if mesh.cells.dtype == np.int32 else mesh.cells.astype(np.int32)
    st["eye_cpu_seconds"] = time.process_time() - c0
    front, ranges, bands, per_band = shared_cells(src, camera, eyev, cells4, tile, width, height, st)
    ntx, nty = -(-width // tile), -(-height // tile)
    tiles = src.tiles
    comm = getattr(src, "comm", None)
    whole = band_chunks(len(tiles), ntx, comm.Get_size() if comm is not None else 1)
    if whole is not None:  # whole bands: their costs are known on every rank from the exchange
        if src.master is not None:
            src.master.set_chunks(whole, [float(per_band[a // ntx]) + (b - a) for a, b in whole])
    else:  # chunks within bands: each tile's estimate, summed on rank 0
        tw, cw = time.perf_counter(), time.process_time()
        weights = shared_tile_weights(src, ranges, ntx, nty)
        st["weights_seconds"] = time.perf_counter() - tw
        st["weights_cpu_seconds"] = time.process_time() - cw
        if src.master is not None and weights is not None:
            src.master.set_weights(weights)
    lists = ChunkLists(ranges, front, ntx, nty, bands)
    listed = [0]
    st["setup_seconds"] = time.perf_counter() - t0
    st["setup_cpu_seconds"] = time.process_time() - c0  # no kernel runs yet: this rank's set-up work
    st["list_seconds"] = st["list_cpu_seconds"] = 0.0

    def launches() -> Iterator[tuple]:
        for a, b in src.chunks():
            tl, cl = time.perf_counter(), time.process_time()
            cells, offsets = lists(a, b)
            st["list_seconds"] += time.perf_counter() - tl
            st["list_cpu_seconds"] += time.process_time() - cl
            listed[0] += len(cells)
            yield tiles[a:b], cells, offsets

    for x0, y0, img in sweep_tiles(rt, camera, tf, width, height, tile, memory, Z.CAPACITY, st,
                                   (eyev, cells4, front, mesh.cells), launches(), cancel):
        src.deliver(x0, y0, img)
    st.cells_projected = listed[0]


def _ooc_rank(path: Path, camera: Any, tf: Any, width: int, height: int, tile: int, memory: int,
              src: _Source, st: RenderStats, cancel: Any, rt: Any, prefetch: int = 2) -> None:
    """Out-of-core ZSweep of this rank's chunks, with render_ooc's pieces; the prefetcher's need
    sequence grows by each chunk's metacells as the chunk arrives."""
    from viewer.io.ugc import MetacellFile
    from viewer.render import check_cancel
    from viewer.render import ooc as O
    from viewer.render.prefetch import Prefetcher
    from viewer.render.sweep import TileSweeper

    t0 = time.perf_counter()
    with MetacellFile(path) as f:
        st.cells, st.metacells_total, st.bytes_read = int(f.meta.get("n_cells", 0)), len(f.index), 0
        budget, step = O.check_budget(f, memory, tile, prefetch)
        near, _, mtiles = O.metacell_screen(f.index, camera, tile, width, height)
        lists = O.metacell_tile_lists(near, mtiles, tile, width, height)
        if src.master is not None:
            src.master.set_weights(ooc_weights(lists, f.index))
        st["setup_seconds"] = time.perf_counter() - t0
        lock = threading.Lock()
        st["cells_read"] = 0

        def load(k: int) -> tuple[Any, int]:
            prep = O.prepare(f, k, camera, tile, width, height)
            with lock:
                st["bytes_read"] += int(f.index["nbytes"][k])
                st["cells_read"] += int(f.index["n_cells"][k])
            return prep, prep.nbytes

        sweeper = TileSweeper(rt, camera, tf, width, height, tile, memory, capacity=O.CAPACITY, stats=st)
        base_lists = sweeper.lists_bytes

        def external() -> int:
            return st["pool_bytes"] + sweeper.lists_bytes - base_lists

        st["pool_bytes"] = 0
        st["projected_cells"] = 0
        pf = Prefetcher(load, lambda k: O.estimate_bytes(f.index, k), [], budget, prefetch, st, external)

        def flush() -> None:
            for x0, y0, img in sweeper.flush():
                src.deliver(x0, y0, img)

        try:
            for a, b in src.chunks(flush):
                with pf.lock:  # this chunk's need sequence, in sweep order
                    pf.seq.extend(int(k) for t in range(a, b) for k in lists[t])
                for t in range(a, b):
                    check_cancel(cancel)
                    src.poll()
                    x0, y0, tw, th = src.tiles[t]
                    sweeper.begin(x0, y0, tw, th)
                    O.sweep_one_tile(sweeper, pf, lists[t], near, (x0 // tile, y0 // tile), step, st, cancel)
                    sweeper.finish()
                    pf.release_all()
                    for tx0, ty0, img in sweeper.completed():
                        src.deliver(tx0, ty0, img)
            flush()
        finally:
            pf.close()


def ooc_weights(lists: list[np.ndarray], index: np.ndarray) -> np.ndarray:
    """Out of core, each tile's estimated cost: the cells of the metacells it meets."""
    n = index["n_cells"].astype(np.float64)
    return np.array([n[np.asarray(k, np.int64)].sum() for k in lists])


def _rusage() -> Any:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF)


def _rusage_since(ru0: Any) -> dict[str, float]:
    """This process's system CPU seconds and minor page faults since ``ru0`` (fresh pages that the
    kernel zeroes: with glibc's mmap threshold at 1 MiB every big temporary is some)."""
    ru = _rusage()
    return {"sys_cpu_seconds": round(ru.ru_stime - ru0.ru_stime, 4), "minor_faults": int(ru.ru_minflt - ru0.ru_minflt)}


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


SUMMED = ("bytes_read", "metacells_read", "batches", "overflow_retries", "capacity_growths", "tiles_early_out",
          "cells_projected", "projected_cells", "prefetch_hits", "launches", "bytes_to_device",
          "bytes_from_device")


def render_parallel(comm: Any, method: str, source: Any, camera: Any, tf: Any, width: int, height: int, *,
                    memory: int = 64 << 20, tile: int | None = None, sink: Any = None,
                    stats: RenderStats | dict | None = None, cancel: Any = None,
                    on_progress: Callable[[int, int], None] | None = None, runtime: Any = None,
                    input_bytes: int = 0, everywhere: bool = False) -> RenderStats:
    """Collective: render with ``method`` ('zsweep' or 'ooc') over the ranks of ``comm``.

    ``source``: the mesh (a :class:`~viewer.model.TetMesh`, read by each rank) for zsweep, the
    ``.ugc`` path for ooc. ``sink``: rank 0's (the other ranks' is ignored); rank 0 closes it, or
    aborts it on any rank's error. Every rank returns its :class:`RenderStats`; rank 0's has the
    job's totals and ``ranks``, one entry per rank. Errors are agreed: a UgviewError on rank 0,
    :class:`RankFailed` elsewhere.
    """
    from viewer.render.cl import get_runtime, note_device
    from viewer.render.sweep import default_tile, tiles_of

    check_method(method)
    rank, size = comm.Get_rank(), comm.Get_size()
    if _HOSTS is None or len(_HOSTS) != size:
        hosts(comm)
    st = RenderStats.of(stats)
    t_start = time.perf_counter()
    cpu0 = time.process_time()
    master = None

    def setup() -> Any:
        nonlocal master
        rt = runtime or get_runtime()
        own_tile = int(tile or default_tile(rt, in_core=method == "zsweep"))
        return rt, own_tile

    rt, own_tile = phase(comm, setup, everywhere)
    the_tile = comm.bcast(own_tile, root=0)  # every rank cuts the same tiles
    snap = rt.counters.snapshot() if hasattr(rt, "counters") else None
    tiles = list(tiles_of(width, height, the_tile))
    ntx = -(-width // the_tile)
    if rank == 0:
        master = Master(comm, tiles, ntx, sink, memory, on_progress)
    src = _Source(comm, master, tiles, ntx)
    budget = memory  # rank 0's bands wait within its --memory too
    if master is not None:
        budget = max(memory // 2, memory - master.window * the_tile * width * 16)
    barrier(comm)
    t_render = time.perf_counter()
    cpu_render = time.process_time()
    ru0 = _rusage()
    error: BaseException | None = None
    try:
        if method == "zsweep":
            _zsweep_rank(source, camera, tf, width, height, the_tile, budget, src, st, cancel, rt)
            st.cells = source.n_cells
            st["cells_read"] = source.n_cells
            st.bytes_read = int(input_bytes)
        else:
            _ooc_rank(Path(source), camera, tf, width, height, the_tile, budget, src, st, cancel, rt)
    except Exception as e:  # noqa: BLE001 - agreed below, so no rank waits for a dead one
        error = e
    if rank == 0:
        assert master is not None  # rank 0 runs the master
        master.stop_serving()
        if error is not None:
            master.stop()
        try:
            master.finish()
        except BaseException as e:  # noqa: BLE001 - agreed below
            error = error or e
        error = error or master.sink_error or master.serve_error
        st["serve_cpu_seconds"] = master.serve_cpu
    else:
        w = src.worker
        assert w is not None
        if error is not None:
            w.fail()
        with contextlib.suppress(Exception):
            w.drain()
        w.end()
    seconds = time.perf_counter() - t_render
    if snap is not None:  # this rank's launches and bytes moved (summed over the ranks below)
        note_device(st, rt, snap)
    entry = {"rank": rank, "host": socket.gethostname(), "seconds": round(seconds, 4),
             "busy_seconds": round(max(0.0, seconds - src.waited[0]), 4),
             "cpu_seconds": round(time.process_time() - cpu_render, 4), "tiles": src.count,
             "wait_seconds": round(src.waited[0], 4), "setup_seconds": round(float(st.get("setup_seconds", 0.0)), 4),
             "list_seconds": round(float(st.get("list_seconds", 0.0)), 4),
             **{k: round(float(st[k]), 4) for k in ("setup_cpu_seconds", "exchange_seconds", "weights_seconds", "eye_cpu_seconds",
                                   "share_cpu_seconds", "exchange_cpu_seconds", "weights_cpu_seconds",
                                   "list_cpu_seconds", "serve_cpu_seconds")
                if k in st},
             **_rusage_since(ru0),
             "kernel_seconds": round(float(st.get("kernel_seconds", 0.0)), 4), "launches": int(st.get("launches", 0)),
             "cells_read": int(st.get("cells_read", 0)), "bytes_read": int(st.bytes_read),
             "peak_rss_mb": round(peak_rss_mb(), 1)}
    counters = {k: st.get(k, 0) for k in SUMMED}
    msg = agree(comm, error)
    gathered = comm.gather((entry, counters), root=0)
    if msg is not None:
        if rank == 0 and sink is not None:
            sink.abort()
        raise_agreed(comm, msg, everywhere)
    st.method, st.width, st.height, st.tile, st.tiles = method, width, height, the_tile, len(tiles)
    if rank == 0:
        ranks = [g[0] for g in gathered]
        for k in SUMMED:
            total = sum(g[1].get(k, 0) or 0 for g in gathered)
            if total:
                st[k] = total
        busy = [r["busy_seconds"] for r in ranks]
        assert master is not None
        st["ranks"] = ranks
        st["mpi"] = {"size": size, "chunks": len(master.chunks), "chunk_tiles": master.chunks[0][1]
                     - master.chunks[0][0], "window_bands": master.window,
                     "max_buffered_tiles": master.max_buffered,
                     "load_imbalance": round(max(busy) / max(1e-9, sum(busy) / len(busy)) - 1.0, 4)}
        st["cells_read"] = sum(r["cells_read"] for r in ranks)
    st.seconds = time.perf_counter() - t_start
    st.cpu_seconds = time.process_time() - cpu0
    st.us_per_cell = 1e6 * st.seconds / max(1, st.cells)
    return st


def render_array(comm: Any, source: Any, view: Callable[[Any, Any], tuple[Any, Any]], width: int, height: int, *,
                 method: str = "auto", memory: int = 64 << 20, cache_dir: Any = None, tile: int | None = None,
                 progress: bool = False, stats: RenderStats | dict | None = None, field: str | None = None,
                 step: int | None = None) -> np.ndarray | None:
    """Collective, for the Python API (``viewer.render(..., comm=MPI.COMM_WORLD)``): the (h, w, 4)
    float32 premultiplied RGBA image on rank 0, None on the others.

    ``source``: a path or a :class:`~viewer.model.TetMesh` (each rank's own). ``view(bounds,
    scalar_range) -> (camera, tf)``; ``field`` / ``step`` select within a ``.ugm`` path. Whatever
    goes into the cache is built by rank 0 first. An error on any rank is a
    :class:`~viewer.errors.UgviewError` on every rank.
    """
    from viewer.model import TetMesh
    from viewer.render.image import ArraySink
    from viewer.render.renderers import choose_method, metacells_for

    rank = comm.Get_rank()
    hosts(comm)

    def in_turn(fn: Callable[[], Any]) -> Any:
        first = phase(comm, fn if rank == 0 else lambda: None, True)
        rest = phase(comm, fn if rank != 0 else lambda: None, True)
        return first if rank == 0 else rest

    def resolve() -> tuple[Any, dict]:
        if isinstance(source, TetMesh):
            return source, {"kind": "tetmesh", "cells": source.n_cells, "points": source.n_points,
                            "bounds": source.bounds, "scalar_range": source.scalar_range}
        from viewer.render.dispatch import resolve_input

        return resolve_input(source, method, cache_dir, memory, progress and rank == 0)

    if not isinstance(source, TetMesh) and (field is not None or step is not None):
        from viewer.render.dispatch import select_input

        source = in_turn(lambda: select_input(source, field, step, None, cache_dir))
    path, info = in_turn(resolve)

    def choose() -> tuple[Any, Any, str]:
        cam, tf = view(info["bounds"], info["scalar_range"])
        chosen = choose_method(method, info["kind"], info["cells"], info["points"], memory)
        check_method(chosen)
        return cam, tf, chosen

    cam, tf, chosen = phase(comm, choose, True)
    st = RenderStats.of(stats)
    nbytes = 0
    if chosen == "mir":
        from viewer.render.mpi_mir import render_mir_parallel

        sink = ArraySink(width, height) if rank == 0 else None
        render_mir_parallel(comm, path, cam, tf, width, height, memory=memory, cache_dir=cache_dir, sink=sink,
                            stats=st, everywhere=True)
        if sink is None:
            return None
        sink.close()
        return sink.array
    if chosen == "ooc":
        src = in_turn(lambda: metacells_for(path, cache_dir, memory, progress and rank == 0, st))
    elif isinstance(path, TetMesh):
        src = path
    else:
        from viewer.io import load

        src = phase(comm, lambda: load(path), True)
        nbytes = os.path.getsize(path)
    sink = ArraySink(width, height) if rank == 0 else None
    render_parallel(comm, chosen, src, cam, tf, width, height, memory=memory, tile=tile, sink=sink, stats=st,
                    input_bytes=nbytes, everywhere=True)
    if sink is None:  # every rank but 0
        return None
    sink.close()
    return sink.array


# --------------------------------------------------------- killed outright
WATCHER = r"""
import os, shutil, sys, time
sys.stdin.buffer.read()            # returns when the rank ends, however it ends
pid, tag = int(sys.argv[1]), sys.argv[2] + sys.argv[1] + "."
for _ in range(600):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        break
    except OSError:
        pass
    time.sleep(0.05)
else:
    sys.exit(0)
for d in sys.argv[3:]:
    try:
        names = os.listdir(d)
    except OSError:
        continue
    for n in names:
        if tag in n:
            p = os.path.join(d, n)
            try:
                if os.path.isdir(p) and not os.path.islink(p):
                    shutil.rmtree(p, ignore_errors=True)  # an external sort's runs
                else:
                    os.unlink(p)
            except OSError:
                pass
"""


def watch_temporaries(folders: list[str | Path]) -> Any:
    """Start a watcher that removes this process's temporaries in ``folders`` once it has died
    (``mpiexec`` ends the other ranks with SIGKILL when one dies: no clean-up of their own runs).
    Returns the watcher; :func:`stop_watching` ends it after a normal exit."""
    import subprocess

    from viewer.io.atomic import TMP_TAG

    dirs = sorted({str(Path(f).resolve()) for f in folders})
    try:
        return subprocess.Popen([sys.executable, "-c", WATCHER, str(os.getpid()), TMP_TAG, *dirs],
                                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, close_fds=True)
    except OSError:
        return None


def stop_watching(proc: Any) -> None:
    if proc is None:
        return
    with contextlib.suppress(Exception):
        proc.kill()
        proc.wait(5)
    with contextlib.suppress(Exception):
        proc.stdin.close()


__all__ = ["Master", "RankFailed", "Worker", "agree", "check_method", "chunks_of", "configure_env",
           "configure_local", "launched_size", "phase", "render_array", "render_parallel", "watch_temporaries", "window_bands",
           "world"]
