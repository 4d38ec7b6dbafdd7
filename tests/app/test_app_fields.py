"""The window on a mesh with several fields and time steps (issue 15 part 4), under Xvfb.

A small demo mesh with fields ``a`` (the demo scalar, shifted per step) and
``b`` (a function of position and step) over four steps, written as a .ugm
version 2. One window serves the module; checks click the field list, move the
step slider, play, and compare the pixels read back with ``ugview render`` of
that field and step.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from xdisplay import gl_unavailable

pytestmark = [pytest.mark.gl, pytest.mark.usefixtures("x_display")]

SIZE = (192, 600)   # tall enough for the field list, the slider and the TF editor
CELLS = 3000
STEPS = 4
SHOTS = os.environ.get("UGVIEW_TEST_SHOTS")   # a folder: the tests save their screenshots there


def stepped_demo(path):
    from viewer.io.ugm import write_ugm
    from viewer.model.mesh import TetMesh
    from viewer.preprocess.generate import demo_mesh

    m = demo_mesh(CELLS)
    x, y, z = m.points.T

    def of(s: int) -> dict[str, np.ndarray]:
        return {"a": m.scalar + 0.3 * s, "b": 40.0 + 10.0 * np.sin(3 * x + s) * np.cos(2 * y) + 5 * z}

    first = of(0)
    mesh = TetMesh(m.points, m.cells, first["a"], "a", fields=first, times=[0.25 * s for s in range(STEPS)],
                   step_fields_of=of)
    write_ugm(path, mesh)
    return path


@pytest.fixture(scope="module")
def app(tmp_path_factory, x_display):
    glfw = pytest.importorskip("glfw")
    cache = tmp_path_factory.mktemp("cache")
    old = {k: os.environ.get(k) for k in ("XDG_CACHE_HOME", "UGVIEW_CACHE")}
    os.environ["XDG_CACHE_HOME"] = os.environ["UGVIEW_CACHE"] = str(cache)
    if not glfw.init():
        gl_unavailable(f"GLFW cannot use the display {x_display}")
    from viewer.app.interaction import default_camera
    from viewer.app.scene import open_scene
    from viewer.app.window import ViewerApp
    from viewer.model.session import Session
    from viewer.model.transfer import TransferFunction

    path = stepped_demo(tmp_path_factory.mktemp("mesh") / "stepped.ugm")
    threads = set(threading.enumerate())
    scene = open_scene(str(path))
    s = Session(input=str(scene.path), camera=default_camera(scene.bounds), method="zsweep", size=SIZE,
                tf=TransferFunction.default(scene.scalar_range, scene.bounds),
                overlays={"bounding_box": False, "wireframe": False})
    a = ViewerApp(scene, s, visible=True, settle=0.05)
    a.threads_before = threads
    a.run_until(lambda: a.full_done and a._prep is None, timeout=90)
    yield a
    a.close()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def settle(app, timeout=90.0):
    shot = app.run_until(lambda: app.full_done and app.panels.tf_editor.histogram() is not None,
                         timeout=timeout, capture=True)
    assert app.gl_errors == []
    return app.view_pixels(shot).astype(int), shot


def save(shot, name):
    if SHOTS:
        from PIL import Image

        os.makedirs(SHOTS, exist_ok=True)
        Image.fromarray(shot).save(os.path.join(SHOTS, name))


def offline(app, field=None, step=None, method="zsweep"):
    """`ugview render --field --step` of the window's camera and TF."""
    from viewer.render.dispatch import render, select_input
    from viewer.render.image import to_rgb8

    w, h = app.render_size
    src = select_input(app.scene.path, field, step, None, None)
    img = render(src, app.camera, app.tf, w, h, method=method)
    return to_rgb8(img, app.tf.background).astype(int)


def click(app, x, y):
    import glfw

    app.on_cursor_pos(None, x, y)
    app.step()
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    app.step()
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    app.step()


def test_the_panel_lists_the_fields_and_a_click_shows_another(app):
    view_a, shot = settle(app)
    save(shot, "fields-a.png")
    assert app.fields.names == ["a", "b"] and app.fields.n_steps == STEPS
    assert set(app.panels.field_rows) == {"a", "b"}
    assert np.abs(view_a - offline(app)).max() <= 1
    tf_a = app.tf
    click(app, *app.panels.field_rows["b"])
    assert app.model.field_name == "b" and app.state.field == "b"
    lo, hi = app.fields.field_range("b")
    assert app.tf != tf_a and app.tf.opacity[0][0] == pytest.approx(lo) and app.tf.opacity[-1][0] == pytest.approx(hi)
    view_b, shot = settle(app)
    save(shot, "fields-b.png")
    assert np.abs(view_b - view_a).mean() > 2
    assert np.abs(view_b - offline(app, "b", 0)).max() <= 1


def test_each_field_keeps_its_transfer_function(app):
    from viewer.app import tf_edit

    app.panels.select_field("b")
    settle(app)
    edited = tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 0.4)
    app.panels.tf_editor.set_tf(edited)
    settle(app)
    app.panels.select_field("a")
    assert app.tf == app.model.tf_of("a") and app.tf != edited
    assert np.abs(settle(app)[0] - offline(app)).max() <= 1
    click(app, *app.panels.field_rows["b"])
    assert app.tf == edited                                   # b's own edited TF is back
    assert np.abs(settle(app)[0] - offline(app, "b", 0)).max() <= 1


def test_the_histogram_follows_the_field_and_the_step(app):
    from viewer.io.ugm import UgmReader

    app.panels.select_field("b")
    app.model.set_step(2)
    settle(app)
    counts, edges = app.panels.tf_editor.histogram()
    with UgmReader(app.scene.path) as r:
        values = r.read_values("b", 2)
    assert edges[0] == pytest.approx(values.min()) and edges[-1] == pytest.approx(values.max(), rel=1e-6)
    np.testing.assert_array_equal(counts, np.histogram(values, edges)[0])
    app.model.set_step(0)
    app.panels.select_field("a")
    settle(app)
    assert app.panels.tf_editor.histogram() is app.scene.histogram


def test_the_step_slider_shows_that_step_exactly(app):
    app.panels.select_field("b")
    settle(app)
    app.model.set_step(3)
    view, shot = settle(app)
    save(shot, "fields-b-step3.png")
    assert np.abs(view - offline(app, "b", 3)).max() <= 1
    app.model.set_step(0)
    settle(app)


def test_play_advances_only_once_each_image_is_shown_and_drops_steps(app):
    """At a speed no renderer keeps up with, play skips steps instead of queuing renders."""
    app.panels.select_field("b")
    settle(app)
    from viewer.app.scheduler import ViewState

    sched = app.scheduler
    seen = []

    def on_change(old, new):
        if new.step != old.step:
            # the step moves only when the old step's exact image is on screen: one render at a time
            was = ViewState.of(old.camera, old.tf, old.method, *app.render_size, old.field, old.step)
            # (the worker may still be returning from the job whose 'done' showed it: not checked)
            seen.append((old.step or 0, new.step or 0, sched.shown_full == was))

    app.model.listeners.append(on_change)
    try:
        app.model.set_speed(30.0)
        app.model.play()
        t_end = time.perf_counter() + 3.0
        while time.perf_counter() < t_end:
            shot = app.step(capture=len(seen) == 3)
            if shot is not None:
                save(shot, "fields-playing.png")
            time.sleep(0.002)
        app.model.play(False)
    finally:
        app.model.listeners.remove(on_change)
    assert len(seen) >= 3, seen
    assert all(ok for _, _, ok in seen), seen
    assert app.panels.player.skipped > 0            # zsweep takes longer than 1/30 s a step here
    view, shot = settle(app)
    save(shot, "fields-playing-stopped.png")
    assert np.abs(view - offline(app, "b", app.model.step_index)).max() <= 1
    app.model.set_step(0)
    settle(app)


def test_the_gpu_preview_is_of_the_default_field_only(app):
    """Another field with the camera moving: coarse CPU images of that field, never the preview."""
    if app.preview is None:
        pytest.skip("no GPU preview on this GL")
    app.panels.select_field("b")
    settle(app)
    assert not app.preview_shows_state and app.scheduler.coarse_motion
    app.model.orbit(20, 0)
    for _ in range(3):
        app.step()
        assert not app.showing_preview
    assert np.abs(settle(app)[0] - offline(app, "b", 0)).max() <= 1
    app.panels.select_field("a")
    assert app.preview_shows_state
    app.model.orbit(-20, 0)
    app.step()
    assert app.showing_preview
    settle(app)


def test_mir_switches_field_and_step_with_the_camera_still(app):
    """With the MIR method, another field or step with the camera still is `ugview render --method
    mir` of that field and step."""
    app.model.set_method("mir")
    app.panels.select_field("a")
    settle(app)
    app.panels.select_field("b")
    app.model.set_step(1)
    view, shot = settle(app)
    save(shot, "fields-mir-b-step1.png")
    assert np.abs(view - offline(app, "b", 1, method="mir")).max() <= 1
    app.model.set_step(0)
    app.panels.select_field("a")
    assert np.abs(settle(app)[0] - offline(app, method="mir")).max() <= 1
    app.model.set_method("zsweep")
    settle(app)


def test_mir_field_and_step_switches_never_reproject(app):
    """As a TF edit never re-projects: once MIR's view of this camera exists, other fields and
    steps are re-composites of its cached segments (MirView.composite(field=, step=))."""
    from viewer.app.backend import mir_fields

    if not mir_fields():
        pytest.skip("MirView.composite takes no field and step: another field re-projects")
    app.model.set_method("mir")
    app.panels.select_field("a")
    settle(app)
    be = app.backend
    before = be.projections
    for field, step in (("b", 0), ("b", 2), ("a", 3), ("a", 0)):
        app.panels.select_field(field)
        app.model.set_step(step)
        view = settle(app)[0]
        assert app.last_stats["method"] == "mir re-composite"
        assert np.abs(view - offline(app, field, step, method="mir")).max() <= 1
    assert be.projections == before
    app.model.set_method("zsweep")
    settle(app)


def test_out_of_core_renders_another_field_and_step_exactly(app):
    app.model.set_method("ooc")
    app.panels.select_field("b")
    app.model.set_step(2)
    view, shot = settle(app, timeout=180)
    save(shot, "fields-ooc-b-step2.png")
    assert app.last_stats["method"] == "ooc"
    assert np.abs(view - offline(app, "b", 2, method="ooc")).max() <= 1
    app.model.set_step(0)
    app.panels.select_field("a")
    app.model.set_method("zsweep")
    settle(app)


def test_export_is_of_the_field_and_step_shown(app, tmp_path):
    from PIL import Image

    app.panels.select_field("b")
    app.model.set_step(1)
    view, _ = settle(app)
    app.panels.export_size = list(app.render_size)
    app.panels.export_path = str(tmp_path / "shot.png")
    app.panels.start_export()
    while app.exporter.running or app.exporter.proc is not None:
        app.step()
    assert "saved" in app.exporter.message, app.exporter.message
    png = np.asarray(Image.open(tmp_path / "shot.png").convert("RGB")).astype(int)
    assert np.abs(png - view).max() <= 1
    app.model.set_step(0)
    app.panels.select_field("a")
    settle(app)


def test_close_stops_every_thread(app):
    app.fields.wait()
    app.close()
    left = set(threading.enumerate()) - app.threads_before
    assert not left, f"threads left behind: {left}"


def test_a_single_field_mesh_shows_no_field_section():
    from viewer.app.fields import FieldCatalog
    from viewer.preprocess.generate import demo_mesh

    cat = FieldCatalog.of_mesh(demo_mesh(500))
    assert not cat.several and cat.n_steps == 1


def test_view_opens_on_the_field_and_step_asked_for(tmp_path, x_display):
    """`ugview view --field b --step 2`: the window shows b at step 2 with b's fitted preset, as
    `ugview render --field b --step 2` with that TF."""
    import subprocess
    import sys

    from viewer.app.fields import FieldCatalog
    from viewer.app.interaction import default_camera
    from viewer.app.window import PANEL_WIDTH
    from viewer.io.ugm import UgmReader
    from viewer.model.transfer import TransferFunction
    from viewer.render.dispatch import render, select_input
    from viewer.render.image import read_png, to_rgb8

    path = stepped_demo(tmp_path / "stepped.ugm")
    env = dict(os.environ, DISPLAY=x_display, XDG_CACHE_HOME=str(tmp_path), UGVIEW_CACHE=str(tmp_path))
    out = tmp_path / "window.png"
    r = subprocess.run([sys.executable, "-m", "viewer.cli", "view", str(path), "--field", "b", "--step", "2",
                        "--size", "120x560", "--method", "zsweep", "--snapshot", str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    img = read_png(out).astype(int)
    with UgmReader(path) as rd:
        bounds, default_range = tuple(rd.meta["bounds"]), tuple(rd.value_range())
    tf = FieldCatalog.of_ugm(path).fitted_tf("b", TransferFunction.default(default_range, bounds), bounds)
    def offline_of(field, step, tf):
        img = render(select_input(path, field, step, None, None), default_camera(bounds), tf, 120, 560,
                     method="zsweep")
        return to_rgb8(img, tf.background).astype(int)

    view = img[:, PANEL_WIDTH:]
    save(img.astype(np.uint8), "view-field-b-step2.png")
    # the bounding box (on by default) is drawn over it: its lines, and a faint shade (< 3 levels)
    d = np.abs(view - offline_of("b", 2, tf)).max(axis=2)
    assert (d > 24).mean() < 0.02 and d.mean() < 4, (d > 24).mean()
    for other in (offline_of("b", 0, tf), offline_of("b", 2, TransferFunction.default(default_range, bounds))):
        assert np.abs(view - other).max(axis=2).mean() > 20      # not step 0, not field a's TF
