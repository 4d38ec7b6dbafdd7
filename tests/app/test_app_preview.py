"""The window shows the GPU preview while the camera moves and the exact image at rest (the
preview's grid itself: tests/preprocess/test_preview.py)."""

from __future__ import annotations

import numpy as np
import pytest

PSNR_MIN_DB = 30.0   # over the mesh's pixels; measured 33.5 dB (demo mesh, 3000 cells), 45 dB (Blunt Fin)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(float), b.astype(float)
    m = (a.sum(axis=-1) > 12) | (b.sum(axis=-1) > 12)     # the mesh, not the black around it
    mse = ((a - b)[m] ** 2).mean()
    return float("inf") if mse == 0 else 10 * np.log10(255 ** 2 / mse)


@pytest.mark.gl
def test_window_shows_the_preview_while_the_camera_moves_and_exact_at_rest(tmp_path, x_display):
    import os

    glfw = pytest.importorskip("glfw")
    os.environ["XDG_CACHE_HOME"] = os.environ["UGVIEW_CACHE"] = str(tmp_path)
    if not glfw.init():
        pytest.skip("gl: no display")
    from viewer.app.interaction import default_camera
    from viewer.app.scene import open_scene
    from viewer.app.window import ViewerApp
    from viewer.model.session import Session
    from viewer.model.transfer import TransferFunction
    from viewer.render.dispatch import render
    from viewer.render.image import PngSink, to_rgb8

    scene = open_scene(None, demo_cells=3000)
    s = Session(input=str(scene.path), camera=default_camera(scene.bounds), method="zsweep", size=(200, 200),
                tf=TransferFunction.default(scene.scalar_range, scene.bounds),
                overlays={"bounding_box": False, "wireframe": False})
    app = ViewerApp(scene, s, visible=True, settle=0.05)
    try:
        shot = app.run_until(lambda: app.full_done and app._prep is None, timeout=120, capture=True)
        assert app.preview is not None and app.screen_status().showing == "exact"
        exact = app.view_pixels(shot)
        w, h = app.render_size
        app.preview.scale = 1
        app.preview.render(app.camera, app.tf, w, h)
        psnr = _psnr(app.preview.read(), exact)
        print(f"preview vs exact PSNR {psnr:.1f} dB (over the mesh's pixels)")
        assert psnr >= PSNR_MIN_DB
        # a drag: the preview shows the new camera at once, no CPU coarse render follows it
        x0, y0, vw, vh = app.view_rect
        app.on_cursor_pos(None, x0 + vw / 2, y0 + vh / 2)
        app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
        for k in range(1, 4):
            app.on_cursor_pos(None, x0 + vw / 2 + 15 * k, y0 + vh / 2)
            moving = app.step(capture=True)
            assert app.screen_status().showing == "preview"
        app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
        assert np.abs(app.view_pixels(moving).astype(int) - exact).mean() > 1      # it turned
        hh, ww = moving.shape[:2]
        sink = PngSink(tmp_path / "moving.png", ww, hh)
        sink.put(0, 0, np.concatenate([moving / np.float32(255), np.ones((hh, ww, 1), np.float32)], axis=-1))
        sink.close()
        # at rest: the exact image, equal to `ugview render`
        still = app.view_pixels(app.run_until(lambda: app.full_done, timeout=120, capture=True)).astype(int)
        assert app.screen_status().showing == "exact"
        want = to_rgb8(render(scene.path, app.camera, app.tf, w, h, method="zsweep"), app.tf.background)
        assert np.abs(still - want).max() <= 1
    finally:
        app.close()
