"""``ugview view`` as a user runs it: a snapshot of the demo window; a clear error without a display."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest


def _run(args, env):
    return subprocess.run([sys.executable, "-m", "viewer.cli", *args], capture_output=True, text=True,
                          env=env, timeout=180)


@pytest.mark.gl
def test_view_snapshot_of_the_demo_mesh(tmp_path, x_display):
    from viewer.render.image import read_png

    env = dict(os.environ, DISPLAY=x_display, XDG_CACHE_HOME=str(tmp_path), UGVIEW_CACHE=str(tmp_path))
    out = tmp_path / "window.png"
    r = _run(["view", "--cells", "2000", "--size", "120x420", "--method", "zsweep", "--snapshot", str(out)], env)
    assert r.returncode == 0, r.stderr
    img = read_png(out)
    from viewer.app.window import PANEL_WIDTH

    assert img.shape == (420, PANEL_WIDTH + 120, 3)
    panel, view = img[:, :PANEL_WIDTH].astype(int), img[:, PANEL_WIDTH:].astype(int)
    assert (view.sum(axis=2) > 6).mean() > 0.1                      # the volume is there
    assert np.unique(panel.reshape(-1, 3), axis=0).shape[0] > 50    # text and widgets, not a blank panel


def test_view_without_a_display_is_one_line_and_status_2(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(XDG_CACHE_HOME=str(tmp_path), UGVIEW_CACHE=str(tmp_path))
    r = _run(["view", "--cells", "500"], env)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ugview: error:")]
    assert len(lines) == 1 and "display" in lines[0]
    assert "Traceback" not in r.stderr


def test_view_help_lists_the_keys_and_how_to_quit(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), UGVIEW_CACHE=str(tmp_path))
    r = _run(["view", "--help"], env)
    assert r.returncode == 0
    assert "Esc or Q" in r.stdout and "quit" in r.stdout and "?" in r.stdout


@pytest.mark.gl
@pytest.mark.parametrize("kind", ["ugc", "ugn"])
def test_view_opens_metacells_and_normalized_files_directly(tmp_path, x_display, kind):
    """A mesh whose .ugm was never kept can still be explored from its .ugc (out of core) or .ugn (MIR)."""
    from viewer.render.image import read_png

    env = dict(os.environ, DISPLAY=x_display, XDG_CACHE_HOME=str(tmp_path), UGVIEW_CACHE=str(tmp_path))
    ugm, out = tmp_path / "demo.ugm", tmp_path / f"demo.{kind}"
    assert _run(["generate", "demo", "--cells", "2000", "-o", str(ugm), "--quiet"], env).returncode == 0
    r = _run(["metacells" if kind == "ugc" else "normalize", str(ugm), "-o", str(out), "--quiet"], env)
    assert r.returncode == 0, r.stderr
    ugm.unlink()                                                    # the mesh is gone: only the derived file
    png = tmp_path / "window.png"
    r = _run(["view", str(out), "--size", "120x420", "--snapshot", str(png)], env)
    assert r.returncode == 0, r.stderr
    from viewer.app.window import PANEL_WIDTH

    view = read_png(png)[:, PANEL_WIDTH:].astype(int)
    assert (view.sum(axis=2) > 6).mean() > 0.1
