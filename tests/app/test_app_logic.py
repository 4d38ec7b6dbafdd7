"""The viewer's logic without a window: TF edits, camera interaction, the progressive scheduler."""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from viewer.app import tf_edit
from viewer.app.interaction import CameraController, axis_view, default_camera, orbit, pan, zoom
from viewer.model.camera import Camera
from viewer.model.transfer import TransferFunction


def _tf() -> TransferFunction:
    return TransferFunction(color=[[0, 0, 0, 1], [0.5, 0, 1, 0], [1, 1, 0, 0]],
                            opacity=[[0, 0], [0.5, 0.8], [1, 0.1]], unit_distance=0.5)


# ------------------------------------------------------------------ TF edits
def test_opacity_point_moves_between_its_neighbours_and_ends_keep_their_scalar():
    tf = tf_edit.move_opacity_point(_tf(), 1, 0.7, 1.4)
    assert tf.opacity[1] == [0.7, 1.0]               # opacity clamped to 1
    tf = tf_edit.move_opacity_point(tf, 1, 5.0, 0.3)  # past the right neighbour: stops before it
    assert 0.999 < tf.opacity[1][0] < 1.0 and tf.opacity[1][1] == 0.3
    tf = tf_edit.move_opacity_point(tf, 0, 0.4, 0.6)
    assert tf.opacity[0] == [0.0, 0.6]


def test_add_and_remove_opacity_points():
    tf = tf_edit.add_opacity_point(_tf(), 0.25, 0.5)
    assert [p[0] for p in tf.opacity] == [0, 0.25, 0.5, 1]
    assert float(tf.alpha(0.25)) == 0.5
    tf = tf_edit.add_opacity_point(tf, 0.25, 0.9)     # same scalar: moves the point, no duplicate
    assert len(tf.opacity) == 4 and tf.opacity[1][1] == 0.9
    tf = tf_edit.remove_opacity_point(tf, 1)
    assert [p[0] for p in tf.opacity] == [0, 0.5, 1]
    assert tf_edit.remove_opacity_point(tf, 0).opacity == tf.opacity  # the ends stay


def test_colour_points_and_rescale():
    tf = tf_edit.add_color_point(_tf(), 0.25)
    assert tf.color[1][0] == 0.25 and tf.color[1][1:] == pytest.approx([0, 0.5, 0.5])  # the colour there
    tf = tf_edit.set_color(tf, 1, (1.0, 2.0, -1.0))
    assert tf.color[1][1:] == [1.0, 1.0, 0.0]
    tf = tf_edit.remove_color_point(tf, 1)
    assert len(tf.color) == 3
    r = tf_edit.rescale(tf, 10, 30)
    assert [p[0] for p in r.opacity] == [10, 20, 30] and [p[0] for p in r.color] == [10, 20, 30]
    assert float(r.alpha(20)) == pytest.approx(0.8)
    assert tf_edit.set_unit_distance(tf, 2.0).tau(0.5) == pytest.approx(0.4)


# ------------------------------------------------------------- interaction
def test_orbit_keeps_distance_and_focal_point_and_turns_the_view():
    cam = Camera.reset_to((0, 1, 0, 1, 0, 1))
    d0, fp = cam.distance, list(cam.focal_point)
    before = np.asarray(cam.position) - fp
    orbit(cam, 100, 0)
    after = np.asarray(cam.position) - fp
    assert cam.distance == pytest.approx(d0) and cam.focal_point == fp
    angle = np.degrees(np.arccos(before @ after / (np.linalg.norm(before) * np.linalg.norm(after))))
    assert angle == pytest.approx(40.0)              # 0.4 degrees a pixel
    _, up, fwd = cam.basis()
    assert abs(np.dot(cam.view_up, fwd)) < 1e-9       # view-up kept orthogonal


def test_zoom_pan_and_axis_views():
    b = (-1, 1, -2, 2, 0, 1)
    cam = default_camera(b)
    d0 = cam.distance
    assert zoom(cam, 2.0).distance == pytest.approx(d0 / 2)
    fp = np.asarray(cam.focal_point)
    right, up, _ = cam.basis()
    pan(cam, 10, 0, 100)  # drag right: the scene follows the mouse, so the camera goes left
    assert np.dot(np.asarray(cam.focal_point) - fp, right) < 0
    v = axis_view(cam, "+X", b)
    _, _, fwd = v.basis()
    assert fwd == pytest.approx([1, 0, 0]) and v.focal_point == pytest.approx([0, 0, 0.5])
    assert axis_view(cam, "-Z", b).basis()[2] == pytest.approx([0, 0, -1])


def test_controller_maps_drags_to_modes():
    cam = Camera.reset_to((0, 1, 0, 1, 0, 1))
    c = CameraController()
    assert not c.move(cam, 5, 5, 100)                 # no button held
    c.press("zoom", 0, 50)
    d0 = cam.distance
    assert c.move(cam, 0, 40, 100) and cam.distance < d0   # drag up zooms in
    c.release()
    assert not c.move(cam, 0, 0, 100)


# --------------------------------------------------------------- scheduler
@pytest.fixture
def tiny_scene():
    from viewer.app.scene import Scene
    from viewer.preprocess.generate import cube_5tets

    m = cube_5tets()
    return Scene.from_mesh(m, Path("cube.ugm"))


def _wait(sched, cond, timeout=30.0):
    t_end = time.perf_counter() + timeout
    msgs = []
    while time.perf_counter() < t_end:
        msgs += sched.drain()
        sched.tick()
        if cond():
            return msgs
        time.sleep(0.005)
    raise AssertionError("scheduler: timed out")


def test_coarse_then_full_with_tiles_equal_to_the_reference(tiny_scene):
    from oracle import render_reference

    from viewer.app.backend import RenderBackend
    from viewer.app.scheduler import COARSE, FULL, Scheduler, ViewState, display_rgba8

    threads = set(threading.enumerate())
    cam = default_camera(tiny_scene.bounds)
    tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
    sched = Scheduler(RenderBackend(tiny_scene, force_method="reference", reference=render_reference),
                      coarse_factor=4, settle=0.05)
    try:
        state = ViewState.of(cam, tf, "auto", 24, 16)
        sched.set_view(state)
        msgs = _wait(sched, lambda: sched.shown_full == state)
        levels = [m.level for m in msgs if m.kind == "done"]
        assert levels == [COARSE, FULL]                 # the view was still: coarse first, then full
        coarse = [m for m in msgs if m.kind == "image"][0].data
        assert coarse.shape == (4, 6, 4)
        full = np.zeros((16, 24, 4), np.uint8)
        for m in msgs:
            if m.kind == "tile":
                full[m.y0:m.y0 + m.data.shape[0], m.x0:m.x0 + m.data.shape[1]] = m.data
        want = display_rgba8(render_reference(tiny_scene.mesh, cam, tf, 24, 16).astype(np.float32), tf.background)
        assert np.abs(full.astype(int) - want).max() <= 1
        assert (full[..., :3].sum(axis=2) > 0).mean() > 0.3
    finally:
        sched.close()
    assert set(threading.enumerate()) == threads        # the worker is joined


def test_a_new_view_cancels_stale_full_work_and_drops_its_tiles(tiny_scene):
    from viewer.app.scheduler import FULL, Scheduler, ViewState

    started, release = threading.Event(), threading.Event()
    seen = []

    def slow_backend(req, sink, cancel, stats, on_progress):
        """Renders bands of a real reference image, waiting between bands like a slow kernel."""
        from oracle import render_reference

        img = render_reference(tiny_scene.mesh, req.state.camera_obj(), req.state.tf_obj(),
                               req.width, req.height).astype(np.float32)
        if sink is None:
            return img
        seen.append(req.state)
        for y0 in range(0, req.height, 4):
            started.set()
            release.wait(5)
            sink.put(0, y0, img[y0:y0 + 4])  # a tile in flight when the cancel comes
            if cancel.is_set():
                from viewer.render import Cancelled
                raise Cancelled()
        return None

    cam = default_camera(tiny_scene.bounds)
    tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
    sched = Scheduler(slow_backend, coarse_factor=2, settle=0.0)
    try:
        a = ViewState.of(cam, tf, "auto", 16, 16)
        sched.set_view(a)
        _wait(sched, lambda: sched.job is not None and sched.job[1].level == FULL and started.is_set())
        stale_cancel = sched.job[2]
        b = ViewState.of(cam.copy().azimuth(30), tf, "auto", 16, 16)
        sched.set_view(b)                                 # the camera moved during the full render
        assert stale_cancel.is_set()
        release.set()
        msgs = _wait(sched, lambda: sched.shown_full == b)
        tiles = [m for m in msgs if m.kind == "tile"]
        assert len(tiles) == 4 and all(m.generation == sched.job[1].generation for m in tiles)
        assert seen == [a, b]
    finally:
        release.set()
        sched.close()


def test_a_transfer_function_change_alone_does_not_cancel_the_full_render(tiny_scene):
    """Its geometry (e.g. MIR intersections being sorted) is what the next edit re-composites."""
    from viewer.app.scheduler import FULL, Scheduler, ViewState

    gate = threading.Event()

    def backend(req, sink, cancel, stats, on_progress):
        if sink is not None:
            gate.wait(5)
        return None if sink is not None else np.zeros((req.height, req.width, 4), np.float32)

    cam = default_camera(tiny_scene.bounds)
    tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
    sched = Scheduler(backend, settle=0.0)
    try:
        sched.set_view(ViewState.of(cam, tf, "auto", 8, 8))
        _wait(sched, lambda: sched.job is not None and sched.job[1].level == FULL)
        running = sched.job[2]
        sched.set_view(ViewState.of(cam, tf_edit.set_unit_distance(tf, 3.0), "auto", 8, 8))
        assert not running.is_set()
        sched.set_view(ViewState.of(cam, tf, "auto", 9, 8))          # a new size is new geometry
        assert running.is_set()
    finally:
        gate.set()
        sched.close()


def test_tf_edits_hold_full_work_while_dragging_and_cancel_stale_recomposites(tiny_scene):
    """With a re-compositable view: a held drag gets coarse jobs only; a new TF stops a stale full composite."""
    from viewer.app.scheduler import COARSE, FULL, Scheduler, ViewState

    gate = threading.Event()
    levels = []

    class Backend:
        def can_recomposite(self, state, level=FULL):
            return True

        def __call__(self, req, sink, cancel, stats, on_progress):
            levels.append(req.level)
            if sink is not None:
                gate.wait(5)
                return None
            return np.zeros((req.height, req.width, 4), np.float32)

    cam = default_camera(tiny_scene.bounds)
    tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
    sched = Scheduler(Backend(), settle=0.0)
    try:
        a = ViewState.of(cam, tf, "auto", 8, 8)
        sched.set_view(a)
        _wait(sched, lambda: sched.job is not None and sched.job[1].level == FULL)
        running = sched.job[2]
        sched.set_view(ViewState.of(cam, tf_edit.set_unit_distance(tf, 3.0), "auto", 8, 8))
        assert running.is_set()                        # a stale re-composite is stopped at once
        gate.set()
        sched.hold_full = True                          # a widget is being dragged
        b = ViewState.of(cam, tf_edit.set_unit_distance(tf, 4.0), "auto", 8, 8)
        sched.set_view(b)
        _wait(sched, lambda: sched.shown_coarse == b)
        n = len(levels)
        time.sleep(0.1)
        sched.drain()
        sched.tick()
        assert levels[-1] == COARSE and sched.shown_full != b and len(levels) == n
        sched.hold_full = False                         # mouse-up: the full image follows
        _wait(sched, lambda: sched.shown_full == b)
    finally:
        gate.set()
        sched.close()


@pytest.mark.parametrize("method", ["zsweep", "ooc", "mir"])
def test_the_window_renders_an_extreme_scale_mesh_as_at_unit_size(method, tmp_path, monkeypatch):
    """The window's backend renders a mesh far beyond what float32 resolves (1e-14 of the demo
    mesh's size) as ugview render does: at unit size, the same image as the mesh at its own size;
    the window's camera keeps the mesh's own units."""
    import threading

    from viewer.app.backend import RenderBackend
    from viewer.app.scene import Scene
    from viewer.app.scheduler import FULL, RenderRequest, ViewState
    from viewer.io.ugm import write_ugm
    from viewer.model import Camera, TetMesh, TransferFunction
    from viewer.preprocess.generate import demo_mesh
    from viewer.render.stats import RenderStats

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    images = []
    for scale in (1.0, 1e-14):
        m = demo_mesh(1500)
        m = TetMesh(m.points.astype(np.float64) * scale, m.cells, m.scalar, m.scalar_name)
        path = tmp_path / f"m{scale:g}.ugm"
        write_ugm(path, m)
        backend = RenderBackend(Scene.from_mesh(m, path))
        assert backend.unit_size == (scale != 1.0)
        cam = Camera.reset_to(m.bounds).azimuth(30)
        tf = TransferFunction.default(m.scalar_range, m.bounds)
        req = RenderRequest(1, ViewState.of(cam, tf, method, 32, 24), FULL, 32, 24)
        images.append(backend(req, None, threading.Event(), RenderStats(), lambda d, t: None))
        backend.close()
    assert images[0][..., 3].max() > 0.2
    assert np.abs(images[0] - images[1]).max() < 1 / 255


def _recompositing_backend(levels, reqs, bands=4):
    """A backend whose every view re-composites; full jobs deliver ``bands`` row bands to the sink."""
    from viewer.app.scheduler import FULL

    class Backend:
        def can_recomposite(self, state, level=FULL):
            return True

        def __call__(self, req, sink, cancel, stats, on_progress):
            levels.append(req.level)
            reqs.append(req)
            img = np.full((req.height, req.width, 4), 0.5, np.float32)
            if sink is None:
                return img
            rows = max(1, req.height // bands)
            for y0 in range(0, req.height, rows):
                sink.put(0, y0, img[y0:y0 + rows])
                on_progress(min(req.height, y0 + rows), req.height)
            stats.method = "mir re-composite"
            sink.close()
            return None

    return Backend()


def test_a_tf_edit_at_rest_is_one_full_recomposite_shown_whole(tiny_scene):
    """Mouse-up on an opacity point (or a preset): no coarse image first, no settle wait, and the
    re-composite's bands reach the GL thread together (one frame uploads them)."""
    from viewer.app.scheduler import COARSE, FULL, Scheduler, ViewState

    levels, reqs = [], []
    sched = Scheduler(_recompositing_backend(levels, reqs), settle=10.0)   # a camera change would wait 10 s
    try:
        cam = default_camera(tiny_scene.bounds)
        tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
        a = ViewState.of(cam, tf, "auto", 8, 8)
        sched.settle = 0.0
        sched.set_view(a)
        _wait(sched, lambda: sched.shown_full == a)
        sched.settle = 10.0
        n = len(levels)
        b = ViewState.of(cam, tf_edit.set_unit_distance(tf, 3.0), "auto", 8, 8)
        sched.set_view(b)
        sched.tick()                                     # the same frame as the edit
        assert sched.job is not None and sched.job[1].level == FULL and not sched.job[1].progressive
        msgs = _wait(sched, lambda: sched.shown_full == b)
        assert levels[n:] == [FULL]                      # no coarse composite before it
        kinds = [m.kind for m in msgs]
        assert kinds == ["image", "done"]                # the four bands as one image, then its end
        assert sched.recomposite_s is not None
        # a slow re-composite (a big mesh): a coarse one shows first, then the full one tile by tile
        sched.recomposite_s = 5.0
        c = ViewState.of(cam, tf_edit.set_unit_distance(tf, 4.0), "auto", 8, 8)
        sched.set_view(c)
        _wait(sched, lambda: sched.shown_full == c)
        assert levels[n + 1:] == [COARSE, FULL] and reqs[-1].progressive
    finally:
        sched.close()


def test_a_recomposite_shown_whole_starts_at_the_gl_threads_priority(tiny_scene):
    """The fast re-composite of a TF edit runs on a thread of the GL thread's priority (on the niced
    worker it waited for the frame that submitted it); renders and progressive jobs stay niced."""
    import os

    from viewer.app.scheduler import COARSE, FULL, Scheduler, ViewState

    levels, reqs = [], []
    inner = _recompositing_backend(levels, reqs)
    seen = []

    def backend(req, sink, cancel, stats, on_progress):
        try:
            nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        except (AttributeError, OSError):
            nice = None
        seen.append((req.level, req.progressive, threading.current_thread().name, nice))
        return inner(req, sink, cancel, stats, on_progress)

    backend.can_recomposite = inner.can_recomposite
    sched = Scheduler(backend, settle=0.0)
    try:
        cam = default_camera(tiny_scene.bounds)
        tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
        a = ViewState.of(cam, tf, "auto", 8, 8)
        sched.set_view(a)
        _wait(sched, lambda: sched.shown_full == a)
        b = ViewState.of(cam, tf_edit.set_unit_distance(tf, 3.0), "auto", 8, 8)
        sched.set_view(b)
        _wait(sched, lambda: sched.shown_full == b)
        sched.recomposite_s = 5.0   # a slow re-composite: a coarse one first, then tile by tile
        c = ViewState.of(cam, tf_edit.set_unit_distance(tf, 4.0), "auto", 8, 8)
        sched.set_view(c)
        _wait(sched, lambda: sched.shown_full == c)
    finally:
        sched.close()
    whole = [s for s in seen if s[0] == FULL and not s[1]]
    others = [s for s in seen if s not in whole]
    assert whole and others and any(s[0] == COARSE for s in others)
    assert all(s[2].startswith("ugview-recomposite") for s in whole)
    assert all(s[2].startswith("ugview-render") for s in others)
    here = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    if whole[0][3] is not None:
        assert all(s[3] == here for s in whole) and all(s[3] > here for s in others)


def test_held_tiles_of_an_aborted_render_are_never_posted(tiny_scene):
    from concurrent.futures import ThreadPoolExecutor

    from viewer.app.scheduler import FULL, QueueSink, RenderRequest, ViewState, display_rgba8

    cam = default_camera(tiny_scene.bounds)
    tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
    req = RenderRequest(1, ViewState.of(cam, tf, "auto", 4, 4), FULL, 4, 4, progressive=False)
    out: queue.Queue = queue.Queue()
    with ThreadPoolExecutor(1) as converter:
        for conv in (None, converter):
            sink = QueueSink(out, req, (0.0, 0.0, 0.0), conv)
            sink.put(0, 0, np.zeros((2, 4, 4), np.float32))
            assert out.empty()
            sink.abort()
            sink.close()
            sink.flush()
            assert out.empty()
            sink = QueueSink(out, req, (0.0, 0.0, 0.0), conv)
            band = np.random.default_rng(1).random((2, 4, 4), dtype=np.float32)
            sink.put(0, 0, np.zeros((2, 4, 4), np.float32))
            sink.put(0, 2, band)
            sink.close()
            assert out.empty()                       # held until the worker's flush, just before 'done'
            sink.flush()
            assert out.qsize() == 1                  # one image: no frame shows some bands only
            m = out.get_nowait()
            assert m.kind == "image" and m.data.shape == (4, 4, 4)
            assert np.array_equal(m.data[2:], display_rgba8(band, (0.0, 0.0, 0.0)))
            assert np.array_equal(m.data[:2], display_rgba8(np.zeros((2, 4, 4), np.float32), (0.0, 0.0, 0.0)))


def test_the_display_conversion_is_the_png_writers():
    """The window's bytes equal `ugview render`'s: display_rgba8 is to_rgb8's arithmetic, alpha 255
    (values out of [0, 1], a background of each channel, odd sizes)."""
    from viewer.app.scheduler import display_rgba8
    from viewer.render.image import to_rgb8

    rng = np.random.default_rng(3)
    img = rng.random((37, 53, 4), dtype=np.float32)
    img[..., :3] *= img[..., 3:4]
    img[::5] *= 1.7
    img[::7, ::3] -= 0.2
    for bg in ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.32, 0.34, 0.43)):
        out = display_rgba8(img, bg)
        assert out.dtype == np.uint8 and out.shape == (37, 53, 4)
        assert np.array_equal(out[..., :3], to_rgb8(img, bg)) and (out[..., 3] == 255).all()


def test_a_view_waiting_to_settle_says_when_it_is_due(tiny_scene):
    """run() sleeps until then (ViewerApp.idle_wait) instead of polling every 10 ms."""
    from viewer.app.scheduler import Scheduler, ViewState

    gate = threading.Event()

    def backend(req, sink, cancel, stats, on_progress):
        gate.wait(5)
        return None if sink is not None else np.zeros((req.height, req.width, 4), np.float32)

    sched = Scheduler(backend, settle=0.5)
    sched.coarse_motion = False   # the GPU preview follows the camera: no coarse job
    try:
        cam = default_camera(tiny_scene.bounds)
        tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
        sched.set_view(ViewState.of(cam, tf, "auto", 8, 8))
        sched.tick()
        assert sched.job is None and sched.wake_at is not None
        assert abs(sched.wake_at - (sched.changed_at + 0.5)) < 1e-9
        sched.hold_full = True                           # a widget held: the mouse-up wakes it
        sched.tick()
        assert sched.wake_at is None
    finally:
        gate.set()
        sched.close()


def test_a_tf_edit_cancels_a_stale_render_that_builds_nothing_it_reuses(tiny_scene):
    """An out-of-core or ZSweep render of the old TF is worth nothing to the edit: it stops; a MIR
    view being built for this camera (what the edit re-composites) finishes."""
    from viewer.app.scheduler import FULL, Scheduler, ViewState

    gate = threading.Event()
    building = [False]

    class Backend:
        def reuses_geometry(self, state):
            return building[0]

        def __call__(self, req, sink, cancel, stats, on_progress):
            gate.wait(5)
            return None if sink is not None else np.zeros((req.height, req.width, 4), np.float32)

    cam = default_camera(tiny_scene.bounds)
    tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
    sched = Scheduler(Backend(), settle=0.0)
    try:
        for reuses in (True, False):
            building[0] = reuses
            gate.clear()
            sched.set_view(ViewState.of(cam, tf_edit.set_unit_distance(tf, 2.0 + reuses), "auto", 8, 8))
            _wait(sched, lambda: sched.job is not None and sched.job[1].level == FULL)
            running = sched.job[2]
            sched.set_view(ViewState.of(cam, tf_edit.set_unit_distance(tf, 5.0 + reuses), "auto", 8, 8))
            assert running.is_set() is (not reuses)
            gate.set()
            _wait(sched, lambda: not sched.busy)
    finally:
        gate.set()
        sched.close()


def test_a_job_ended_but_not_drained_is_not_rendered_again(tiny_scene):
    """The worker returns between a frame's drain and its tick: the tick must not start the same
    view again (its 'done' is still in the queue); it did, a second full re-composite an edit."""
    from viewer.app.scheduler import FULL, Scheduler, ViewState

    calls = []

    def backend(req, sink, cancel, stats, on_progress):
        calls.append(req.level)
        return None if sink is not None else np.zeros((req.height, req.width, 4), np.float32)

    sched = Scheduler(backend, settle=0.0)
    try:
        cam = default_camera(tiny_scene.bounds)
        tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
        a = ViewState.of(cam, tf, "auto", 8, 8)
        sched.set_view(a)
        sched.tick()
        assert sched.job is not None and sched.job[1].level == FULL
        sched.job[0].result(timeout=10)                  # ended, its messages not drained
        gen = sched.generation
        assert sched.busy
        sched.tick()
        assert sched.generation == gen and calls == [FULL]
        _wait(sched, lambda: sched.shown_full == a and not sched.busy)
        sched.tick()
        assert sched.generation == gen and calls == [FULL]
    finally:
        sched.close()


def test_a_recomposite_shown_whole_posts_no_progress(tiny_scene):
    """Each message wakes the GL thread for a frame: a re-composite shown whole (not progressive)
    posts its tiles and its end only, not a progress message a band."""
    from viewer.app.scheduler import FULL, Scheduler, ViewState

    sched = Scheduler(_recompositing_backend([], []), settle=0.0)
    try:
        cam = default_camera(tiny_scene.bounds)
        tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
        a = ViewState.of(cam, tf, "auto", 8, 8)
        sched.set_view(a)
        _wait(sched, lambda: sched.shown_full == a)
        b = ViewState.of(cam, tf_edit.set_unit_distance(tf, 3.0), "auto", 8, 8)
        sched.set_view(b)
        sched.tick()
        assert sched.job is not None and sched.job[1].level == FULL and not sched.job[1].progressive
        msgs = _wait(sched, lambda: sched.shown_full == b)
        assert "progress" not in [m.kind for m in msgs]
    finally:
        sched.close()


def test_drain_takes_uploads_up_to_its_budget_and_keeps_the_rest_in_order(tiny_scene):
    from viewer.app.scheduler import FULL, Message, Scheduler, ViewState

    sched = Scheduler(lambda *a: None, settle=0.0)
    try:
        cam = default_camera(tiny_scene.bounds)
        tf = TransferFunction.default(tiny_scene.scalar_range, tiny_scene.bounds)
        sched.set_view(ViewState.of(cam, tf, "auto", 8, 8))
        sched.tick()
        sched.job[0].result(timeout=10)
        gen = sched.generation
        while not sched.messages.empty():            # the backend's own end: not this test's
            sched.messages.get_nowait()
        tile = np.zeros((100, 100, 4), np.uint8)     # 40 kB
        for k in range(3):
            sched.messages.put(Message("tile", gen, FULL, 0, 100 * k, tile))
        sched.messages.put(Message("done", gen, FULL))
        first = sched.drain(budget_bytes=50_000)
        assert [m.kind for m in first] == ["tile"] and sched.has_messages and sched.busy
        rest = sched.drain(budget_bytes=100_000)
        assert [(m.kind, m.y0) for m in rest] == [("tile", 100), ("tile", 200), ("done", 0)]
        assert not sched.has_messages and not sched.busy
    finally:
        sched.close()


# ------------------------------------------------------------------ ImGui frames drawn in part
def test_the_changed_box_of_two_imgui_frames():
    """Triangles.changed_box: the box of the triangles one frame draws and the other does not; empty
    when both draw the same; None (draw everything) for a triangle drawn twice or common triangles
    in another order (translucent ones blend in order)."""
    pytest.importorskip("imgui_bundle")
    from viewer.app.imgui_renderer import Triangles

    def frame(ids, boxes):
        ids = np.asarray(ids, np.uint64)
        return Triangles(ids * np.uint64(7), ids * np.uint64(13), np.asarray(boxes, np.float32).reshape(-1, 4))

    a = frame([1, 2, 3], [[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]])
    assert a.changed_box(a) == (0.0, 0.0, 0.0, 0.0)
    b = frame([1, 4, 3], [[0, 0, 10, 10], [22, 25, 28, 35], [40, 40, 50, 50]])   # the second one changed
    assert b.changed_box(a) == (20.0, 20.0, 30.0, 35.0)
    c = frame([1, 3], [[0, 0, 10, 10], [40, 40, 50, 50]])                          # one removed
    assert c.changed_box(a) == (20.0, 20.0, 30.0, 30.0)
    assert frame([1, 2, 3, 5], [[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50], [1, 2, 3, 4]]).changed_box(a) \
        == (1.0, 2.0, 3.0, 4.0)                                                    # one added
    assert frame([3, 1, 2], [[40, 40, 50, 50], [0, 0, 10, 10], [20, 20, 30, 30]]).changed_box(a) is None
    assert frame([1, 1, 3], [[0, 0, 10, 10]] * 2 + [[40, 40, 50, 50]]).changed_box(a) is None
    empty = frame([], [])
    assert empty.changed_box(a) == (0.0, 0.0, 50.0, 50.0) and a.changed_box(empty) == (0.0, 0.0, 50.0, 50.0)
    # a second hash that differs: another triangle, though the first collides
    d = Triangles(a.h1.copy(), a.h2 + np.uint64(1), a.boxes)
    assert d.changed_box(a) == (0.0, 0.0, 50.0, 50.0)
