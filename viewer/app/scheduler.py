"""Progressive, cancellable render jobs off the UI thread (napari's async slicing, for volumes).

The GL thread builds a small frozen :class:`RenderRequest`, the scheduler runs
it on a :class:`~concurrent.futures.ThreadPoolExecutor`, and the results come
back as messages on a queue that the GL thread drains once a frame (uploads
happen there). Policy, all decided on the GL thread in :meth:`Scheduler.tick`:

- while the camera moves, a coarse image (a fraction of the resolution)
  follows it; at most one coarse job runs, the newest camera waits in a
  one-slot mailbox so a fast mouse never starves the display;
- when the view has been still for ``settle`` seconds, a full-resolution job
  starts and its tiles replace the coarse image as they finish;
- a newer view cancels a stale full job (its ``cancel`` event; renderers check
  it between tiles) and every message of an old generation is dropped.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from viewer.model.camera import Camera
from viewer.model.transfer import TransferFunction
from viewer.render import Cancelled
from viewer.render.stats import RenderStats

if TYPE_CHECKING:
    from viewer.render.image import Sink

COARSE = "coarse"
FULL = "full"
PREPARE = "prepare-"   # + level: build what a transfer-function edit re-composites, no image
TF_SETTLE = 0.0        # a transfer-function edit, the camera still: its full image (a re-composite) at once
UPLOAD_BUDGET = 8 << 20   # pixel bytes uploaded a frame at most (the window's whole image is 2.5 MB)
COARSE_FIRST_S = 0.3   # a full re-composite slower than this is preceded by a coarse one (big meshes)


@dataclass(frozen=True)
class ViewState:
    """What an image depends on: camera, transfer function, method, size, field and step.

    Camera and transfer function are frozen model values (:mod:`viewer.model.values`),
    so two states compare (and hash) by value in microseconds, without JSON.
    """

    camera: Camera
    tf: TransferFunction
    method: str
    width: int
    height: int
    field: str | None = None   # None: the mesh's default field (viewer.app.state)
    step: int | None = None    # None: step 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera", self.camera.frozen())
        object.__setattr__(self, "tf", self.tf.frozen())

    @classmethod
    def of(cls, camera: Camera, tf: TransferFunction, method: str, width: int, height: int,
           field: str | None = None, step: int | None = None) -> ViewState:
        return cls(camera, tf, method, int(width), int(height), field, step or None)

    def camera_obj(self) -> Camera:
        """A mutable copy of the camera (renderers may change theirs)."""
        return self.camera.copy()

    def tf_obj(self) -> TransferFunction:
        return self.tf.copy()

    def same_geometry(self, other: ViewState | None) -> bool:
        """True when only the transfer function differs (a re-composite can serve it)."""
        return self.same_camera(other) and (self.field, self.step) == (other.field, other.step)  # type: ignore[union-attr]

    def same_camera(self, other: ViewState | None) -> bool:
        """True when only the transfer function, field or step differ."""
        return other is not None and (self.camera, self.method, self.width, self.height) == \
            (other.camera, other.method, other.width, other.height)

    def other_selection(self, other: ViewState | None) -> bool:
        """The same camera showing another field or step."""
        return self.same_camera(other) and (self.field, self.step) != (other.field, other.step)  # type: ignore[union-attr]


@dataclass(frozen=True)
class RenderRequest:
    """One job: a view at a level (coarse or full) with its generation number."""

    generation: int
    state: ViewState
    level: str
    width: int
    height: int
    progressive: bool = True   # tiles posted as they come (False: all at the end, one frame shows them)


@dataclass
class Message:
    """From a worker to the GL thread: ``kind`` is 'tile', 'image', 'done' or 'failed'."""

    kind: str
    generation: int
    level: str
    x0: int = 0
    y0: int = 0
    data: np.ndarray | None = None
    seconds: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    text: str = ""


def display_rgba8(image: np.ndarray, background: tuple[float, ...]) -> np.ndarray:
    """Premultiplied float RGBA -> what the window shows: 8-bit RGB over the background, alpha 255,
    by the PNG writer's arithmetic (:func:`viewer.render.image.to_rgb8`) in float32, done on the
    worker, so the window's pixels equal ``ugview render``'s and GL only copies bytes."""
    from viewer.render.image import to_rgb8

    return to_rgb8(np.asarray(image, np.float32), background, alpha_255=True)


WORKER_NICE = 10


def lower_thread_priority(nice: int = WORKER_NICE) -> None:
    """Run this thread (and the threads it starts, e.g. PoCL's, which inherit it) below the UI.

    On Linux the nice value is per thread; with few cores the GL thread then gets
    the CPU it needs for its frames while a render saturates the rest.
    """
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):  # not Linux, or not permitted: keep the default priority
        pass


class QueueSink:
    """A tile sink (:class:`viewer.render.image.Sink`) posting each tile, ready to upload, to the GL
    thread's queue. After :meth:`abort` (a cancelled or failed render) it posts nothing more.

    A request that is not progressive (a fast re-composite, shown whole) holds its tiles until
    :meth:`flush`, which the worker calls just before its 'done': the GL thread then uploads the
    image and marks it exact in one frame instead of two. Its tiles' display conversion runs on
    ``converter`` (a thread) when given, overlapping the next band's composite.
    """

    def __init__(self, out: queue.Queue, request: RenderRequest, background: tuple[float, ...],
                 converter: ThreadPoolExecutor | None = None) -> None:
        self.out, self.request, self.background = out, request, background
        self.converter = converter if not request.progressive else None
        self.tiles = 0
        self.aborted = False
        self.held: list[Future | Message] = []   # a request that is not progressive: its tiles, until flush

    def _message(self, x0: int, y0: int, tile: np.ndarray) -> Message:
        return Message("tile", self.request.generation, self.request.level, x0, y0,
                       display_rgba8(tile, self.background))

    def put(self, x0: int, y0: int, tile: np.ndarray) -> None:
        if self.aborted:
            return
        if self.request.progressive:
            self.out.put(self._message(x0, y0, tile))
        elif self.converter is not None:
            self.held.append(self.converter.submit(self._message, x0, y0, tile))
        else:
            self.held.append(self._message(x0, y0, tile))
        self.tiles += 1

    def close(self) -> None:
        """The renderer's last tile is in (held tiles wait for :meth:`flush`)."""

    def flush(self) -> None:
        """Post the held tiles as one image (a fast re-composite shown whole: each band a frame of
        uploads and drawing on the GL thread would only slow the render down, and a frame that
        uploaded some bands only would show a half-new image)."""
        held, self.held = self.held, []
        if not held:
            return
        tiles = [m.result() if isinstance(m, Future) else m for m in held]
        if self.aborted:
            return
        req = self.request
        if len(tiles) == 1 and (tiles[0].x0, tiles[0].y0) == (0, 0):
            image = tiles[0].data
        else:
            image = np.zeros((req.height, req.width, 4), np.uint8)
            for m in tiles:
                assert m.data is not None
                th, tw = m.data.shape[:2]
                image[m.y0:m.y0 + th, m.x0:m.x0 + tw] = m.data[:req.height - m.y0, :req.width - m.x0]
        self.out.put(Message("image", req.generation, req.level, data=image))

    def abort(self) -> None:
        self.aborted = True
        self.held = []


# backend(request, sink_or_None, cancel, stats, on_progress) -> array or None
Backend = Callable[[RenderRequest, "Sink | None", threading.Event, RenderStats, Callable], Any]


class Scheduler:
    """Owns the worker pool and the progressive policy; every public method runs on the GL thread."""

    def __init__(self, backend: Backend, coarse_factor: int = 4, settle: float = 0.12,
                 workers: int = 1) -> None:
        # one worker: the renderers' cached OpenCL kernels hold their arguments (render/cl.py)
        self.backend = backend
        self.coarse_factor = coarse_factor
        self.settle = settle
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ugview-render",
                                       initializer=lower_thread_priority)
        # a full re-composite expected fast (a transfer-function edit, shown whole) runs here, at the
        # GL thread's priority: on the niced worker it waited for the frame that submitted it (GL
        # thread and llvmpipe's threads on both cores, 10-25 ms) before its first kernel launch.
        # Jobs never overlap (one at a time, busy), so the kernels' cached arguments stay safe.
        self.fast_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ugview-recomposite")
        self.messages: queue.Queue[Message] = queue.Queue()
        self._pending: deque[Message] = deque()   # drained from the queue, left for the next frame (budget)
        self.generation = 0
        self.target: ViewState | None = None      # the latest view asked for
        self.changed_at = 0.0
        self.shown_full: ViewState | None = None  # the view whose full image is complete
        self.shown_coarse: ViewState | None = None
        self.job: tuple[Future, RenderRequest, threading.Event] | None = None
        self.ended = 0   # the generation of the last job whose final message (done, failed, cancelled) was drained
        self.progress = (0, 0)                   # tiles done / expected for the running full job
        self.last_done: Message | None = None
        self.last_error = ""
        self.prepare_levels: tuple[str, ...] = ()   # what to build ahead at rest: the window sets it
        self.hold_full = False   # the window holds full renders while a widget is dragged (coarse follow)
        self.coarse_motion = True   # coarse renders follow the camera (False: the window's GPU preview does)
        self.prepared: set[tuple] = set()
        self.recomposite_s: float | None = None   # seconds of the last full re-composite (the next one's guess)
        self.wake_at: float | None = None   # when a view waiting to settle is due (run() sleeps until then)
        self.trace: list[tuple[float, str]] | None = None   # (perf_counter, event) when set (benchmarks)
        self.closed = False

    def _log(self, event: str) -> None:
        if self.trace is not None:
            self.trace.append((time.perf_counter(), event))

    # ----------------------------------------------------------- requests
    def set_view(self, state: ViewState) -> None:
        """The view to show now; cheap to call every frame (only a change does anything)."""
        if state == self.target:
            return
        self.target = state
        self.changed_at = time.perf_counter()
        job = self.job
        if job and job[1].level != COARSE and not job[0].done():
            if not state.same_geometry(job[1].state):
                # stale full work: stop it now. A transfer-function change alone does not stop it:
                # its geometry (e.g. the MIR intersections being sorted) is what the next edit reuses.
                job[2].set()
            elif job[1].level == FULL and self._recomposites(job[1].state, FULL):
                job[2].set()  # a stale re-composite: redoing it for the new TF costs one composite
            elif job[1].level == FULL and not self._reuses(job[1].state):
                job[2].set()  # a plain render of a stale TF (ZSweep, out of core): the edit needs its own

    def _reuses(self, state: ViewState) -> bool:
        """The running render builds what a TF edit re-composites (backends without the hook: yes)."""
        fn = getattr(self.backend, "reuses_geometry", None)
        return True if fn is None else bool(fn(state))

    def _recomposites(self, state: ViewState, level: str) -> bool:
        fn = getattr(self.backend, "can_recomposite", None)
        return bool(fn and fn(state, level))

    @property
    def busy(self) -> bool:
        """A job runs, or has ended but its results are not drained yet: a job whose worker
        returned between a frame's :meth:`drain` and its :meth:`tick` is not over (starting the
        next job then re-rendered the same view: its 'done' was still in the queue)."""
        job = self.job
        if job is None:
            return False
        if not job[0].done():
            return True
        if job[0].cancelled() or job[0].exception() is not None:
            return False   # never ran (closed), or died without its final message
        return self.ended != job[1].generation

    def tick(self) -> None:
        """Start the next job if the worker is free (call once a frame)."""
        if self.closed or self.target is None or self.busy:
            return
        t = self.target
        settle = self.settle
        tf_edit = (t.same_geometry(self.shown_full) or t.same_geometry(self.shown_coarse)) \
            and self._recomposites(t, FULL)
        if tf_edit:
            settle = min(settle, TF_SETTLE)   # a TF edit: the full image is one composite away
        elif t.other_selection(self.shown_full):
            settle = 0.0   # another field or step, the camera still (the slider, play): its image now
        now = time.perf_counter()
        still = now - self.changed_at >= settle and not self.hold_full
        self.wake_at = None
        if self.shown_full == t:
            self._prepare(t)
            return
        if still and tf_edit and self.shown_coarse != t and self._coarse_first() \
                and self._recomposites(t, COARSE):
            self._submit(t, COARSE)   # a slow full re-composite (a big mesh): a coarse one first
        elif still:
            self._submit(t, FULL)
        else:
            if not self.hold_full:
                self.wake_at = self.changed_at + settle
            if self.shown_coarse != t and (self.coarse_motion or self._recomposites(t, COARSE)):
                self._submit(t, COARSE)

    def _coarse_first(self) -> bool:
        """A TF edit at rest goes straight to the full re-composite when the last one was fast
        (a coarse one before it would only delay it); a slow one gets a coarse image first."""
        return self.recomposite_s is not None and self.recomposite_s > COARSE_FIRST_S

    def _prepare(self, t: ViewState) -> None:
        """The exact image is on screen and the worker idle: build ahead what an edit of the
        transfer function re-composites (the backend says what; ``prepare_levels`` which)."""
        needs = getattr(self.backend, "needs_prepare", None)
        if needs is None:
            return
        for level in self.prepare_levels:
            key = (level, t.camera, t.method, t.width, t.height, t.field, t.step)
            if key not in self.prepared and needs(t, level):
                self.prepared.add(key)
                self._submit(t, PREPARE + level)
                return

    def _submit(self, state: ViewState, level: str) -> None:
        self.generation += 1
        f = 1 if level.endswith(FULL) else self.coarse_factor
        w, h = max(1, state.width // f), max(1, state.height // f)
        # a re-composite expected fast shows whole (a slow one, or a render, tile by tile)
        progressive = not (level == FULL and self._recomposites(state, FULL) and not self._coarse_first())
        req = RenderRequest(self.generation, state, level, w, h, progressive)
        cancel = threading.Event()
        if level == FULL:
            self.progress = (0, 0)
        self._log(f"submit {level} {self.generation}")
        fut = (self.pool if progressive or level != FULL else self.fast_pool).submit(self._run, req, cancel)
        self.job = (fut, req, cancel)

    # ------------------------------------------------------------ worker
    def _run(self, req: RenderRequest, cancel: threading.Event) -> None:
        t0 = time.perf_counter()
        stats = RenderStats()
        try:
            if cancel.is_set():
                raise Cancelled()
            background = tuple(req.state.tf_obj().background)
            # a re-composite's bands are converted on this thread as they come (0.8 ms a band of 880 x 180;
            # a niced converter thread beside the composite only ran once PoCL's threads were done)
            sink = QueueSink(self.messages, req, background) if req.level == FULL else None

            def on_progress(done: int, total: int) -> None:
                # a progressive full render's tiles (the status line's fraction); a re-composite shown
                # whole posts none: each message wakes the GL thread for a frame (10-15 ms of llvmpipe
                # CPU) that the composite needs
                if req.level == FULL and req.progressive:
                    self.messages.put(Message("progress", req.generation, req.level, done, total))

            self._log(f"start {req.level} {req.generation}")
            image = self.backend(req, sink, cancel, stats, on_progress)
            self._log(f"rendered {req.level} {req.generation}")
            if cancel.is_set():
                raise Cancelled()
            if sink is not None:
                sink.flush()   # held tiles (a re-composite shown whole) just before its 'done'
            if image is not None:
                self.messages.put(Message("image", req.generation, req.level,
                                          data=display_rgba8(image, background)))
            self.messages.put(Message("done", req.generation, req.level,
                                      seconds=time.perf_counter() - t0, stats=stats.as_dict()))
            self._log(f"posted {req.level} {req.generation}")
        except Cancelled:
            self.messages.put(Message("cancelled", req.generation, req.level))
        except Exception as e:  # shown in the window; the UI must survive a failed render
            text = f"{type(e).__name__}: {e}"
            self.messages.put(Message("failed", req.generation, req.level, text=text,
                                      stats={"traceback": traceback.format_exc()}))

    # ------------------------------------------------------------ GL side
    @property
    def has_messages(self) -> bool:
        """Messages wait to be drained (in the queue, or left over by the last drain's budget)."""
        return bool(self._pending) or not self.messages.empty()

    def drain(self, budget_bytes: int = UPLOAD_BUDGET) -> list[Message]:
        """Messages of live jobs, up to a budget of pixel bytes to upload (tile uploads must not
        stall the frame; the GL thread uploads what this returns): once it is spent, the next tile
        or image waits for the next frame, and so does everything after it; other messages cost
        nothing to take. The first upload is always taken.

        'done' updates what is shown; stale generations are dropped here.
        """
        out: list[Message] = []
        uploads = 0   # bytes
        while True:
            if self._pending:
                m = self._pending.popleft()
            else:
                try:
                    m = self.messages.get_nowait()
                except queue.Empty:
                    break
            if not self.job or m.generation != self.job[1].generation:
                continue
            if self.job[2].is_set() and m.kind in ("tile", "image"):
                continue  # cancelled: tiles still in flight belong to a camera no longer shown
            if m.kind in ("tile", "image") and m.data is not None:
                if uploads and uploads + m.data.nbytes > budget_bytes:
                    self._pending.appendleft(m)
                    break
                uploads += m.data.nbytes
            req = self.job[1]
            if m.kind in ("done", "failed", "cancelled"):
                self.ended = m.generation
            if m.level.startswith(PREPARE):
                if m.kind == "failed":
                    self.last_error = m.text
                continue
            if m.kind == "done":
                self.last_done = m
                self.last_error = ""
                if m.level == FULL:
                    self.shown_full = req.state
                    if str(m.stats.get("method", "")).endswith("re-composite"):
                        self.recomposite_s = m.seconds
                self.shown_coarse = req.state
            elif m.kind == "failed":
                self.last_error = m.text
                self.shown_full = self.shown_coarse = req.state  # do not retry the same view forever
            elif m.kind == "progress":
                self.progress = (m.x0, m.y0)
            out.append(m)
        return out

    def close(self) -> None:
        """Cancel everything and join the worker (no thread is left behind)."""
        self.closed = True
        if self.job:
            self.job[2].set()
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.fast_pool.shutdown(wait=True, cancel_futures=True)
