"""The window under Xvfb: a real GL context, synthetic input events, framebuffer read-back.

One window on a small demo mesh serves the whole module (opening GL, ImGui
and OpenCL costs seconds); the last test closes it and checks that no thread
is left. Each check compares pixels read back from the framebuffer.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from xdisplay import gl_unavailable

pytestmark = [pytest.mark.gl, pytest.mark.usefixtures("x_display")]

SIZE = (192, 440)  # tall enough for the side panel to show the TF editor
CELLS = 3000


@pytest.fixture(scope="module")
def app(tmp_path_factory, x_display):
    import os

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

    threads = set(threading.enumerate())
    scene = open_scene(None, demo_cells=CELLS)
    s = Session(input=str(scene.path), camera=default_camera(scene.bounds), method="zsweep", size=SIZE,
                tf=TransferFunction.default(scene.scalar_range, scene.bounds),
                overlays={"bounding_box": False, "wireframe": False})
    a = ViewerApp(scene, s, visible=True, settle=0.05)
    a.threads_before = threads
    a.run_until(lambda: a.full_done and a._prep is None, timeout=60)
    yield a
    a.close()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def settle(app, timeout=60.0):
    """Frames until the full image of the current view is on screen; the framebuffer's view region."""
    shot = app.run_until(lambda: app.full_done, timeout=timeout, capture=True)
    assert app.gl_errors == []
    return app.view_pixels(shot).astype(int)


def offline(app, tf=None, method="zsweep"):
    """What `ugview render` computes for the window's camera and TF (same dispatcher, same PNG arithmetic)."""
    from viewer.render.dispatch import render
    from viewer.render.image import to_rgb8

    tf = tf or app.tf
    w, h = app.render_size
    img = render(app.scene.path, app.camera, tf, w, h, method=method)
    return to_rgb8(img, tf.background).astype(int)


def frames(app, n=2):
    for _ in range(n):
        app.step()


REFERENCE = Path(__file__).resolve().parents[1] / "data" / "window-demo.png"


def test_window_matches_its_reference_screenshot(app):
    """The whole window (panel and volume) against a stored screenshot, within a tolerance (as vispy's
    and PyVista's image tests): a change in what the window draws, its layout, fonts, colours or
    image, shows here. ``UGVIEW_UPDATE_REFERENCE=1`` writes the reference anew (look at it)."""
    import os

    from PIL import Image

    settle(app)
    shot = app.run_until(lambda: True, capture=True).astype(int)
    if os.environ.get("UGVIEW_UPDATE_REFERENCE") == "1" or not REFERENCE.exists():
        REFERENCE.parent.mkdir(exist_ok=True)
        Image.fromarray(shot.astype(np.uint8)).save(REFERENCE)
        pytest.skip(f"wrote the reference screenshot {REFERENCE}")
    ref = np.asarray(Image.open(REFERENCE).convert("RGB")).astype(int)
    assert shot.shape == ref.shape, "the window's size changed"
    diff = np.abs(shot - ref).max(axis=2)
    # the volume is exact up to rounding; text and lines are drawn by llvmpipe alike every run:
    # allow a few stray pixels (a changing number in the stats) and small differences everywhere
    assert diff.mean() < 1.0, f"mean difference {diff.mean():.2f}"
    assert (diff > 24).mean() < 0.01, f"{(diff > 24).mean():.2%} of the pixels differ by more than 24"


def test_window_shows_the_volume_equal_to_the_offline_render(app):
    view = settle(app)
    assert view.shape == (SIZE[1], SIZE[0], 3)
    covered = (view.sum(axis=2) > 6).mean()
    assert 0.2 < covered < 0.95                      # the mesh, with background around it
    want = offline(app)
    assert np.abs(view - want).max() <= 1


def test_left_drag_orbits_and_the_image_follows(app):
    import glfw

    before, cam0 = settle(app), app.camera.copy()
    x0, y0, w, h = app.view_rect
    cx, cy = x0 + w / 2, y0 + h / 2
    app.on_cursor_pos(None, cx, cy)
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    for k in range(1, 6):                            # a drag over several frames: coarse images follow
        app.on_cursor_pos(None, cx + 12 * k, cy)
        app.step()
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    assert app.camera.distance == pytest.approx(cam0.distance)
    assert np.linalg.norm(np.subtract(app.camera.position, cam0.position)) > 0.1 * cam0.distance
    after = settle(app)
    assert np.abs(after - before).mean() > 2
    assert np.abs(after - offline(app)).max() <= 1


def test_wheel_zooms_and_r_resets(app):
    import glfw

    from viewer.app.interaction import default_camera

    x0, y0, w, h = app.view_rect
    app.on_cursor_pos(None, x0 + w / 2, y0 + h / 2)
    d0 = app.camera.distance
    app.on_scroll(None, 0, 2)
    assert app.camera.distance == pytest.approx(d0 / 1.1 ** 2)
    zoomed = settle(app)
    app.on_key(None, glfw.KEY_R, 0, glfw.PRESS, 0)
    assert app.camera.to_dict() == default_camera(app.scene.bounds).to_dict()
    reset = settle(app)
    assert (zoomed.sum(axis=2) > 6).mean() > (reset.sum(axis=2) > 6).mean()  # closer: bigger on screen


def test_dragging_an_opacity_point_recomposites_the_cached_mir_view(app):
    import glfw

    before = settle(app)
    editor = app.panels.tf_editor
    tf0 = app.tf.copy()
    x, y = editor.point_pixels[-1]                  # the last opacity point (max scalar, opacity 1)
    app.on_cursor_pos(None, x, y)
    frames(app)
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    frames(app)
    for k in range(1, 5):
        app.on_cursor_pos(None, x, y + 15 * k)
        frames(app, 1)
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    frames(app)
    assert app.tf.opacity[-1][0] == tf0.opacity[-1][0]
    assert app.tf.opacity[-1][1] < 0.8               # dragged down
    first = settle(app, timeout=90)                  # the first edit builds the MIR view of this camera
    assert np.abs(first - before).mean() > 1
    assert np.abs(first - offline(app)).max() <= 1
    # a second edit with the camera still: only a re-composite of the cached intersections
    from viewer.app import tf_edit

    editor.set_tf(tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 1.0))
    second = settle(app)
    assert app.last_stats["method"] == "mir re-composite"
    assert np.abs(second - offline(app)).max() <= 1
    # a further edit at rest: the full re-composite at once, no coarse one before it (when the last
    # one was fast: say so, a loaded machine may have made it slow)
    app.scheduler.recomposite_s = 0.0
    editor.set_tf(tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 0.5))
    seen = []
    app.run_until(lambda: seen.append((app.last_stats.get("level"), app.last_stats.get("method")))
                  or app.full_done, timeout=60)
    assert ("coarse", "mir re-composite") not in seen and seen[-1] == ("full", "mir re-composite")
    # where the full re-composite is slow (a big mesh), a coarse one shows first
    app.scheduler.recomposite_s = 10.0
    editor.set_tf(tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 0.7))
    seen = []
    app.run_until(lambda: seen.append((app.last_stats.get("level"), app.last_stats.get("method")))
                  or app.full_done, timeout=60)
    assert ("coarse", "mir re-composite") in seen and seen[-1] == ("full", "mir re-composite")


def test_a_double_click_adds_a_point_whose_full_image_starts_before_the_mouse_up(app):
    """The second press of a double-click adds the point: one edit, not a drag, so its full
    re-composite starts at once instead of coarse images held until the mouse-up."""
    import glfw

    settle(app)
    editor = app.panels.tf_editor
    x, y, w, h = editor.plot_rect
    n0 = len(app.tf.opacity)
    app.on_cursor_pos(None, x + 0.35 * w, y + 0.5 * h)
    frames(app)
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    app.step()
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    app.step()
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    app.step()                                       # the mouse is still down
    assert len(app.tf.opacity) == n0 + 1
    assert editor.discrete_edit and not app.scheduler.hold_full
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    shot = settle(app)
    assert np.abs(shot - offline(app)).max() <= 1


def test_edits_with_a_still_camera_never_reproject(app):
    """Pointer on the TF editor: the MIR views are built ahead once; every edit after is a composite."""
    from viewer.app import tf_edit
    from viewer.app.scheduler import COARSE, FULL

    settle(app)
    editor = app.panels.tf_editor
    x, y, w, h = editor.plot_rect
    app.on_cursor_pos(None, x + w / 2, y + h / 2)       # hover the plot
    be = app.backend
    app.run_until(lambda: be.can_recomposite(app.view_state(), FULL)
                  and be.can_recomposite(app.view_state(), COARSE) and not app.scheduler.busy, timeout=90)
    before = be.projections
    for k in range(4):
        editor.set_tf(tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 0.3 + 0.15 * k))
        for _ in range(3):
            app.step()                                   # a coarse composite follows
        shot = settle(app)
        assert app.last_stats["method"] == "mir re-composite"
        assert np.abs(shot - offline(app)).max() <= 1
    assert be.projections == before
    # a TF widget dragged with the camera still: the coarse re-composites follow, no GPU preview drawn
    from dataclasses import replace

    vs = app.view_state()
    app.coarse_state = replace(vs, tf=tf_edit.set_unit_distance(app.tf, 7.0).frozen())
    app.scheduler.hold_full = True
    assert app._coarse_follows_tf_drag(vs)
    app.scheduler.hold_full = False
    assert not app._coarse_follows_tf_drag(vs)


def _mir_views_ready(app):
    """The pointer on the TF editor until both MIR views of this camera are built (edits re-composite)."""
    from viewer.app.scheduler import COARSE, FULL

    settle(app)
    x, y, w, h = app.panels.tf_editor.plot_rect
    app.on_cursor_pos(None, x + w / 2, y + h / 2)
    be = app.backend
    app.run_until(lambda: be.can_recomposite(app.view_state(), FULL)
                  and be.can_recomposite(app.view_state(), COARSE) and not app.scheduler.busy, timeout=90)
    settle(app)


def test_the_mouse_up_of_a_tf_drag_starts_the_exact_image_in_its_frame_without_a_preview(app):
    """At the mouse-up of a TF drag the coarse re-composite of its last move may have ended just after
    the frame drained the worker's messages: the frame takes them before its tick, so the exact image
    starts in that frame (it waited for the next one, behind a frame that drew the GPU preview), and
    while that coarse image of this very view is still coming, no preview is drawn."""
    import threading
    from concurrent.futures import Future
    from dataclasses import replace

    import glfw

    from viewer.app import tf_edit
    from viewer.app.scheduler import COARSE, FULL, RenderRequest

    _mir_views_ready(app)
    sched = app.scheduler
    # a coarse re-composite of this very view on its way: the coarse image of the last move stays
    vs = app.view_state()
    saved, saved_coarse = sched.job, app.coarse_state
    app.coarse_state = replace(vs, tf=tf_edit.set_unit_distance(app.tf, 7.0).frozen())
    sched.job = (Future(), RenderRequest(sched.generation + 1, vs, COARSE, 8, 8), threading.Event())
    try:
        assert not sched.hold_full and app._coarse_follows_tf_drag(vs)
    finally:
        sched.job, app.coarse_state = saved, saved_coarse
    editor = app.panels.tf_editor
    x, y = editor.point_pixels[-1]
    app.on_cursor_pos(None, x, y)
    frames(app)
    app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    frames(app)
    for k in range(1, 20):                           # until a move's coarse re-composite is the job
        app.on_cursor_pos(None, x, y + 3 * k)
        app.step()
        job = sched.job
        if job and job[1].level == COARSE and job[1].state == app.view_state() and not job[0].done():
            break
        app.run_until(lambda: not sched.busy, timeout=30)
    else:
        pytest.fail("no coarse re-composite followed the drag")
    assert sched.hold_full
    job[0].result(timeout=30)                         # it ends ...
    drain = sched.drain
    calls = []
    sched.drain = lambda *a, **k: [] if not calls and not calls.append(1) else drain(*a, **k)
    try:                                              # ... just after the mouse-up frame's first drain
        app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
        app.step()
    finally:
        sched.drain = drain
    assert not sched.hold_full and sched.job[1].level == FULL and sched.job[1].state == app.view_state()
    assert not app.showing_preview and app.coarse_state == app.view_state()
    shot = settle(app)
    assert np.abs(shot - offline(app)).max() <= 1


def test_the_status_line_says_what_the_frame_of_a_widget_edit_shows(app, monkeypatch):
    """An edit made by a widget (inside the panel's frame): the status line drawn in that very frame
    says what the view shows in it (the previous exact image, held for a fast re-composite), not what
    the frame before showed ('exact image')."""
    from viewer.app import tf_edit

    _mir_views_ready(app)
    app.scheduler.recomposite_s = 0.0
    editor = app.panels.tf_editor
    draw, draw_status = app.panels.draw, app.panels.draw_status
    drawn = []

    def panel_with_an_edit():
        draw()
        if not drawn:   # as a widget does: the TF changes while the panel is drawn
            editor.set_tf(tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 0.55))

    monkeypatch.setattr(app.panels, "draw", panel_with_an_edit)
    monkeypatch.setattr(app.panels, "draw_status", lambda st: (drawn.append(st), draw_status(st)))
    app.step()
    assert drawn[0] == app.screen_status() and drawn[0].showing == "previous"
    assert drawn[0].line() == "previous image, re-compositing"
    monkeypatch.undo()
    shot = settle(app)
    assert np.abs(shot - offline(app)).max() <= 1


def test_a_fast_recomposite_keeps_the_previous_exact_image_until_the_new_one(app):
    """An edit with the camera still whose re-composite is expected fast (the last one's time): the
    previous exact image stays on screen, the panel says so, no GPU preview is drawn (its CPU goes to
    the composite), and the next image on screen is the new exact one. A slow one shows the edit at once."""
    import time

    from viewer.app import tf_edit
    from viewer.app.window import HOLD_S

    before = settle(app)
    editor = app.panels.tf_editor
    n = len(app.tf.opacity) - 1
    app.scheduler.recomposite_s = 0.0                 # the last re-composite was fast
    renders = app.preview.renders if app.preview is not None else 0
    editor.set_tf(tf_edit.move_opacity_point(app.tf, n, 0, 0.45))
    held, late = [], False
    while not app.full_done:
        shot = app.view_pixels(app.step(capture=True)).astype(int)
        late |= time.perf_counter() - app.scheduler.changed_at >= HOLD_S
        if app.holding_previous:
            assert app.screen_status().showing == "previous" and not app.showing_preview
            held.append(np.abs(shot - before).max())
    assert held and max(held) == 0                   # the previous exact image, unchanged
    if not late:                                     # (a loaded machine may run past the hold)
        assert app.preview is None or app.preview.renders == renders
    after = settle(app)
    assert np.abs(after - offline(app)).max() <= 1 and np.abs(after - before).max() > 0
    # the last re-composite was slow: no hold, the edit shows at once (preview or coarse)
    app.scheduler.recomposite_s = 10.0
    editor.set_tf(tf_edit.move_opacity_point(app.tf, n, 0, 0.65))
    app.step()
    assert not app.holding_previous
    settle(app)


def test_the_colour_map_combo_follows_a_change_made_elsewhere(app):
    """A colour map set by a script or a session (not the combo) shows as that preset in the combo;
    a colour point edited shows 'custom' (and the preset it came from stays what new fields fit)."""
    from viewer.app import tf_edit

    editor = app.panels.tf_editor
    lo, hi = tf_edit.scalar_span(app.tf)
    name = next(n for n in editor.presets if n != editor.preset_shown)
    editor.set_tf(app.tf.with_colormap(name, (lo, hi)))
    frames(app)
    assert editor.preset_shown == name and editor.preset == name
    app.model.set_tf(tf_edit.set_color(app.tf, 1, (1.0, 0.0, 0.5)))
    frames(app)
    assert editor.preset_shown == "custom" and editor.preset == name
    settle(app)


def test_a_cleared_full_image_is_zeroed_by_its_first_partial_tile_only(app):
    """clear_full writes nothing (it was a whole-texture upload in the frame of every camera move):
    a partial first tile zeroes the rest (not covered: the coarse image or preview shows there), a
    whole image replaces it all."""
    from viewer.app.gl_image import GLImage

    img = GLImage(app.ctx)
    try:
        img.resize(6, 4)
        full = np.full((4, 6, 4), 200, np.uint8)
        img.put_tile(0, 0, full)
        assert img.complete and not img.stale
        img.clear_full()
        assert img.stale and not img.complete
        img.put_tile(2, 1, np.full((2, 3, 4), 7, np.uint8))
        tex = np.frombuffer(img.full.read(), np.uint8).reshape(4, 6, 4)
        assert (tex[1:3, 2:5] == 7).all() and tex.sum() == 7 * 4 * 6   # the rest zeroed: alpha 0
        img.clear_full()
        img.put_tile(0, 0, full)
        assert img.complete and (np.frombuffer(img.full.read(), np.uint8) == 200).all()
    finally:
        img.release()


def test_a_frame_with_nothing_new_is_neither_drawn_nor_swapped_and_a_change_is(app):
    """An idle frame keeps the window as it is (on llvmpipe a drawn frame costs 10-15 ms of CPU);
    its capture is the screen's; an edit, a camera move or a lost window (refresh) draws again."""
    before = settle(app)
    frames(app, 2)
    app.step()
    assert not app.frame_drawn
    kept = app.view_pixels(app.step(capture=True)).astype(int)
    assert not app.frame_drawn and np.array_equal(kept, before)
    app._drawn_key = None   # what a redraw of the same view would show: the same pixels
    assert np.array_equal(app.view_pixels(app.step(capture=True)).astype(int), before) and app.frame_drawn
    app.on_refresh(None)
    app.step()
    assert app.frame_drawn
    from viewer.app import tf_edit

    old = app.tf
    app.model.set_tf(tf_edit.set_unit_distance(old, old.unit_distance * 2.0))
    app.step()
    assert app.frame_drawn   # the panel shows the edit at once
    parts = {app.drawn_part}
    while not app.full_done:
        app.step()
        parts.add(app.drawn_part)
    changed = settle(app)
    assert np.abs(changed - before).max() > 0
    # where the swap keeps the back buffer the panel and the view were drawn apart: the window they
    # make is the one a whole frame draws
    assert parts <= {"all", "panel", "view", "panel+view", "tiles", "panel+tiles"} and \
        (not app._preserved or parts & {"panel", "view", "panel+view", "tiles", "panel+tiles"})
    window = app.step(capture=True)
    app._drawn_key = None
    assert np.array_equal(app.step(capture=True), window) and app.drawn_part == "all"
    app.model.set_tf(old)
    assert np.abs(settle(app) - before).max() <= 2   # a re-composite now: each within 1/255 of the oracle


def test_a_panel_drawn_in_part_equals_the_panel_drawn_whole(app):
    """Where the swap keeps the back buffer, a frame whose panel changed draws only the box around
    the triangles ImGui draws now and did not before (or the other way round): after every such frame
    of a series of edits (colour maps, points, the status line, a camera move) the panel equals the
    same ImGui frame drawn whole, and most of them drew less than the whole panel."""
    from imgui_bundle import imgui

    from viewer.app import tf_edit

    settle(app)
    editor = app.panels.tf_editor
    lo, hi = tf_edit.scalar_span(app.tf)
    tf0 = app.tf
    names = [n for n in editor.presets if n != editor.preset][:3]
    edits = [lambda n=n: editor.set_tf(app.tf.with_colormap(n, (lo, hi))) for n in names]
    edits += [lambda: editor.set_tf(tf_edit.move_opacity_point(app.tf, len(app.tf.opacity) - 1, 0, 0.6)),
              lambda: editor.set_tf(tf_edit.add_opacity_point(app.tf, 0.5 * (lo + hi), 0.3)),
              lambda: app.model.orbit(15.0, 0.0), lambda: app.model.set_tf(tf0)]
    compared, partial = 0, 0
    _, _, vw, _ = app.gl_viewport()
    for edit in edits:
        edit()
        for _ in range(400):
            shot = app.step(capture=True)
            if app.frame_drawn and app.drawn_part in ("panel", "panel+view", "panel+tiles"):
                rect = app.drawn_panel_rect
                partial += rect is not None and rect[2] * rect[3] < app.gl_viewport()[0] * app._fb_size[1]
                fw, fh = app._fb_size
                app.ctx.screen.use()
                app.ctx.clear(*app.panels.background((0.11, 0.11, 0.12)), viewport=(0, 0, fw - vw, fh))
                app.ui.render(imgui.get_draw_data())           # the same ImGui frame, whole
                whole = app.read_screen()
                assert np.array_equal(whole[:, :fw - vw], shot[:, :fw - vw]), f"{app.drawn_part} {rect}"
                compared += 1
            if app.full_done and not app.scheduler.busy:
                break
            time.sleep(0.005)
        app._drawn_key = None   # the back buffer was drawn over above: the next frame draws whole
    if app._preserved:
        assert compared >= len(edits) and partial >= compared // 2
    settle(app)


def test_tiles_of_a_streaming_render_drawn_alone_make_the_whole_frame(app):
    """While a full render streams its tiles over the coarse image, a frame copies only the tiles
    that arrived (where the swap keeps the back buffer): after each one the window equals a frame
    drawn whole, and so does the exact image at the end."""
    from viewer.app.gl_image import GLImage

    img = GLImage(app.ctx)
    try:
        img.resize(8, 6)
        img.set_coarse(np.full((2, 2, 4), 90, np.uint8))
        img.put_tile(0, 0, np.full((3, 8, 4), 200, np.uint8))
        assert not img.can_draw_damage()   # not drawn since the coarse image came
        img.draw((0, 0, 8, 6), (0.0, 0.0, 0.0))
        img.put_tile(0, 3, np.full((3, 8, 4), 210, np.uint8))
        assert img.can_draw_damage() and img.damage == [(0, 3, 8, 3)]
        for x in range(0, 8, 2):   # side by side tiles: one row to copy
            img.put_tile(x, 0, np.full((1, 2, 4), 220, np.uint8))
        assert img.can_draw_damage() and img.damage == [(0, 0, 8, 1), (0, 3, 8, 3)]
        for k in range(40):        # scattered ones: more than a frame copies alone
            img.put_tile(k % 8, 1 + k % 2, np.full((1, 1, 4), 230, np.uint8)) if k % 3 else None
        assert not img.can_draw_damage()
        img.clear_full()
        assert not img.can_draw_damage()
    finally:
        img.release()
    settle(app)
    drain = app.scheduler.drain
    app.scheduler.drain = lambda: drain(budget_bytes=1)   # one tile a frame: several frames of tiles
    try:
        app.model.orbit(25.0, 0.0)
        parts, compared = [], 0
        for _ in range(2000):
            shot = app.step(capture=True)
            parts.append(app.drawn_part if app.frame_drawn else "-")
            if app.frame_drawn and app.drawn_part in ("tiles", "panel+tiles"):
                app._drawn_key = None   # the same frame drawn whole (no message drained between)
                app._draw_ui_frame(capture=True)
                assert app.drawn_part == "all"
                assert np.array_equal(app.view_pixels(app.read_screen()), app.view_pixels(shot))
                compared += 1
            if app.full_done:
                break
    finally:
        app.scheduler.drain = drain
    assert app.full_done and set(parts) <= {"-", "all", "panel", "view", "panel+view", "tiles", "panel+tiles"}
    assert compared or not app._preserved   # the tiles came over several frames
    final = app.step(capture=True)
    app._drawn_key = None
    assert np.array_equal(app.step(capture=True), final)
    assert np.abs(app.view_pixels(final).astype(int) - offline(app)).max() <= 1


def test_resizing_the_window_renders_at_the_new_size(app):
    import glfw

    ww, wh = glfw.get_window_size(app.window)
    glfw.set_window_size(app.window, ww + 40, wh + 20)
    app.run_until(lambda: app.render_size == (SIZE[0] + 40, SIZE[1] + 20), timeout=10)
    view = settle(app)
    assert view.shape == (SIZE[1] + 20, SIZE[0] + 40, 3)
    assert np.abs(view - offline(app)).max() <= 1
    glfw.set_window_size(app.window, ww, wh)
    app.run_until(lambda: app.render_size == SIZE, timeout=10)


def test_screenshot_export_in_the_background_equals_the_window(app, tmp_path):
    from viewer.render.image import read_png

    view = settle(app)
    app.panels.export_size = list(app.render_size)
    app.panels.export_path = str(tmp_path / "shot.png")
    app.panels.start_export()
    n = 0
    while app.exporter.running or app.exporter.proc is not None:
        app.step()                                  # the window keeps drawing meanwhile
        n += 1
    assert "saved" in app.exporter.message, app.exporter.message
    assert n > 3
    png = read_png(tmp_path / "shot.png").astype(int)
    assert png.shape == view.shape
    assert np.abs(png - view).max() <= 1


def test_bounding_box_overlay_is_drawn_over_the_volume(app):
    plain = settle(app)
    app.model.set_overlays(bounding_box=True)
    boxed = app.view_pixels(app.step(capture=True)).astype(int)
    app.model.set_overlays(bounding_box=False)
    changed = np.abs(boxed - plain).sum(axis=2) > 30
    assert 0.002 < changed.mean() < 0.1             # thin lines, not a fill
    assert app.gl_errors == []


def test_overlay_edges_behind_the_front_surface_are_hidden(app):
    """With the boundary's depth pre-pass, box edges behind the mesh are not drawn; without, they are."""
    plain = settle(app)
    ov = app.overlays
    assert ov.has_depth
    app.model.set_overlays(bounding_box=True)
    with_depth = np.abs(app.view_pixels(app.step(capture=True)).astype(int) - plain).sum(axis=2) > 30
    surface, ov._surface = ov._surface, None          # as for a mesh that is not in memory
    try:
        no_depth = np.abs(app.view_pixels(app.step(capture=True)).astype(int) - plain).sum(axis=2) > 30
    finally:
        ov._surface = surface
        app.model.set_overlays(bounding_box=False)
    assert with_depth.sum() < 0.9 * no_depth.sum()    # the hidden edges are gone
    assert (with_depth & ~no_depth).sum() <= 0.02 * with_depth.sum()  # and nothing new appears


def test_session_saved_from_the_window_reopens_the_same_view(app, tmp_path):
    from viewer.model.session import Session

    settle(app)
    app.model.set_camera(app.camera.copy().azimuth(25).orthogonalize_view_up())
    want = settle(app)
    path = tmp_path / "view.json"
    app.to_session().save(path)
    saved = Session.load(path)
    assert saved.input == str(app.scene.path.resolve()) and saved.size == app.render_size
    app.reset_camera()
    assert np.abs(settle(app) - want).mean() > 1
    app.apply_session(saved)
    assert np.abs(settle(app) - want).max() <= 1


def test_question_mark_shows_the_keys_and_esc_hides_them(app):
    import glfw

    plain = settle(app)
    x0, y0, w, h = app.view_rect
    app.on_cursor_pos(None, x0 + w / 2, y0 + h / 2)
    app.on_char(None, ord("?"))
    assert app.show_help
    shown = app.view_pixels(app.run_until(lambda: True, capture=True)).astype(int)
    assert (np.abs(shown - plain).sum(axis=2) > 30).mean() > 0.05   # the list is drawn over the view
    app.on_key(None, glfw.KEY_ESCAPE, 0, glfw.PRESS, 0)             # Esc closes the list, not the window
    assert not app.show_help and not glfw.window_should_close(app.window)
    assert np.abs(settle(app) - plain).max() <= 1


def test_the_panel_says_which_image_is_on_screen(app):
    settle(app)
    st = app.screen_status()
    assert st.showing == "exact" and st.line() == "exact image" and st.note == ""
    assert app.first_image_s is not None
    app.model.orbit(30, 0)
    app.step()
    st = app.screen_status()
    assert st.showing != "exact"


def test_close_stops_every_thread(app):
    app.close()
    left = set(threading.enumerate()) - app.threads_before
    assert not left, f"threads left behind: {left}"
