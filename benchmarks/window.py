"""The window measured as a user feels it: events injected into a real window, pixels read back.

Opens ``ugview view`` 's window (GLFW + moderngl under Xvfb, Mesa llvmpipe) on
Blunt Fin at the default size (880 x 720 view + 380 px panel = 1260 x 720) and
injects, through the same callbacks GLFW calls:

- **camera drag**: left button down in the view, the cursor moving 4 px a frame;
- **wheel zoom**: one wheel step at a time;
- **TF drag**: the top opacity point dragged down 8 px a frame in the editor;
- **double-click add**: two clicks on the opacity plot (ImGui's double-click);
- **colour-map change**: the preset the combo sets (the editor's action, no combo clicks).

After each event the window is stepped frame by frame, every frame read back
(``glReadPixels``); the *latency* of an event is the time from the event to
the end of the first frame whose view pixels differ from those before it
(a coarse image, a preview or the exact one: whatever reached the screen);
*to exact* is the time from the end of the gesture to the exact full image on
screen. UI frame times are those of the frames during the gesture (poll,
worker results, ImGui, draw, swap; the read-back is not counted).

``python benchmarks/window.py [--quick] [--x8 PATH] [--x64 PATH]``; writes the
"Window, end to end" section of benchmarks/results.md. Blunt Fin x8 / x64 are
made with ``ugview generate subdivide`` (into /tmp, not the repository).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# the benchmarks folder is not a package; keep it off sys.path so nothing there shadows `viewer`
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]


def _common():  # noqa: ANN202 - benchmarks/common.py, loaded by path
    import importlib.util

    spec = importlib.util.spec_from_file_location("ugbench_common", _HERE / "common.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ugbench_common"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


_c = _common()
DATA, machine, markdown_table, ugview_cmd, write_section = (_c.DATA, _c.machine, _c.markdown_table,
                                                             _c.ugview_cmd, _c.write_section)
MEMORY = 64 << 20
SIZE = (880, 720)


def ensure_display() -> subprocess.Popen | None:
    """Start Xvfb when there is no DISPLAY (as tests/conftest.py does)."""
    if os.environ.get("DISPLAY"):
        return None
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        sys.exit("benchmarks/window.py: no DISPLAY and no Xvfb")
    r, w = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(w), "-screen", "0", "1400x900x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        os.environ["DISPLAY"] = ":" + f.readline().strip()
    return proc


def ensure_bluntfin(work: Path) -> Path:
    bf = work / "bluntfin.ugm"
    if not bf.exists():
        subprocess.run(ugview_cmd("import", DATA / "bluntfinxyz.bin", "--q", DATA / "bluntfinq.bin",
                                  "-o", bf, "--quiet"), check=True)
    return bf


class _CameraOnly(Exception):
    """Ends a run after the camera gestures (x64: MIR views of 12 M cells take too long to build here)."""


class Probe:
    """Steps a window, reads every frame back and times events to changed pixels."""

    def __init__(self, app) -> None:  # noqa: ANN001 - ViewerApp
        self.app = app
        self.frames: list[float] = []
        self.shown: list[str] = []   # what the first changed frame of each event showed

    def frame(self) -> np.ndarray:
        t0 = time.perf_counter()
        shot = self.app.step(capture=True)
        self.frames.append(self.app.frame_times[-1])
        _ = t0
        return self.app.view_pixels(shot)

    def settle(self, timeout: float = 600.0) -> tuple[np.ndarray, float]:
        """Frames until the exact image is on screen; (pixels, seconds)."""
        t0 = time.perf_counter()
        self.frame()
        while not self.app.full_done:
            if time.perf_counter() - t0 > timeout:
                raise TimeoutError("window: no exact image")
            self.frame()
        return self.frame(), time.perf_counter() - t0

    def until_changed(self, before: np.ndarray, t_event: float, timeout: float = 30.0) -> tuple[np.ndarray, float]:
        """Frames until the view differs from ``before``; (pixels, seconds since ``t_event``)."""
        while True:
            view = self.frame()
            now = time.perf_counter()
            if not np.array_equal(view, before):
                self.shown.append(self.app.screen_status().showing)
                return view, now - t_event
            if now - t_event > timeout:
                return view, float("nan")


def gesture_drag(p: Probe, start: tuple[float, float], step: tuple[float, float], moves: int,
                 button: int, on_view: bool = True) -> dict:
    """Press, ``moves`` cursor moves (one a frame after the last change showed), release."""
    import glfw

    app = p.app
    before, _ = p.settle()
    app.on_cursor_pos(None, *start)
    p.frame()
    p.frame()
    app.on_mouse_button(None, button, glfw.PRESS, 0)
    before = p.frame()
    p.frames.clear()
    lat = []
    x, y = start
    for _ in range(moves):
        x, y = x + step[0], y + step[1]
        t = time.perf_counter()
        app.on_cursor_pos(None, x, y)
        before, dt = p.until_changed(before, t, timeout=10.0)
        lat.append(dt)
    ui = list(p.frames)
    t = time.perf_counter()
    app.on_mouse_button(None, button, glfw.RELEASE, 0)
    _, exact = p.settle()
    return {"latency": lat, "ui": ui, "exact": exact, "since_release": time.perf_counter() - t}


def gesture_repeat(p: Probe, act, n: int) -> dict:  # noqa: ANN001 - act() injects one event
    """``n`` single events, each after the exact image of the one before."""
    lat, exact, ui = [], [], []
    for k in range(n):
        before, _ = p.settle()
        p.frames.clear()
        t = time.perf_counter()
        act(k)
        _, dt = p.until_changed(before, t)
        lat.append(dt)
        _, _ = p.settle()
        exact.append(time.perf_counter() - t)
        ui += p.frames
    return {"latency": lat, "ui": ui, "exact": float(np.median(exact))}


def bench(path: Path, quick: bool, label: str, prepare_timeout: float = 600.0,
          camera_only: bool = False) -> tuple[list[list], str]:
    import glfw

    from viewer.app.interaction import default_camera
    from viewer.app.scene import open_scene
    from viewer.app.window import ViewerApp
    from viewer.model.session import Session
    from viewer.model.transfer import TransferFunction

    t_open = time.perf_counter()
    scene = open_scene(str(path), memory=MEMORY)
    s = Session(input=str(path), camera=default_camera(scene.bounds), size=SIZE, memory=MEMORY,
                tf=TransferFunction.default(scene.scalar_range, scene.bounds),
                overlays={"bounding_box": False, "wireframe": False})   # pixels: the volume's alone
    app = ViewerApp(scene, s, visible=True)
    p = Probe(app)
    rows = []
    try:
        _, first = p.settle()
        first = time.perf_counter() - t_open
        x0, y0, w, h = app.view_rect
        n = 6 if quick else 20
        p.shown.clear()
        r = gesture_drag(p, (x0 + w / 2, y0 + h / 2), (4, 0), n, glfw.MOUSE_BUTTON_LEFT)
        rows.append(["camera drag", r | {"shown": list(p.shown)}])
        p.shown.clear()

        def wheel(k: int) -> None:
            app.on_cursor_pos(None, x0 + w / 2, y0 + h / 2)
            app.on_scroll(None, 0, 1 if k % 2 == 0 else -1)

        rows.append(["wheel zoom", gesture_repeat(p, wheel, 3 if quick else 6) | {"shown": list(p.shown)}])
        if camera_only:
            raise _CameraOnly()
        ed = app.panels.tf_editor
        px, py, pw, ph = ed.plot_rect
        app.on_cursor_pos(None, px + pw / 2, py + ph / 2)      # the pointer reaches the editor first
        for _ in range(3):
            p.frame()
        p.settle()
        t_prep = time.perf_counter()
        from viewer.app.scheduler import COARSE, FULL

        be = app.backend
        while not (be.can_recomposite(app.view_state(), FULL) and be.can_recomposite(app.view_state(), COARSE)
                   and not app.scheduler.busy):                 # the MIR views built ahead (on hover)
            p.frame()
            if time.perf_counter() - t_prep > prepare_timeout:
                break
        prep = time.perf_counter() - t_prep
        proj0 = app.backend.projections
        tx, ty = ed.point_pixels[-1]
        p.shown.clear()
        r = gesture_drag(p, (tx, ty), (0, 8), n, glfw.MOUSE_BUTTON_LEFT, on_view=False)
        rows.append(["TF drag", r | {"shown": list(p.shown)}])
        p.shown.clear()

        def dclick(k: int) -> None:
            x = px + pw * (0.3 + 0.1 * k)
            y = py + ph * 0.5
            app.on_cursor_pos(None, x, y)
            app.step()
            for _ in range(2):
                app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
                app.step()
                app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
                app.step()

        rows.append(["double-click add", gesture_repeat(p, dclick, 3 if quick else 5) | {"shown": list(p.shown)}])
        p.shown.clear()
        names = [nm for nm in ed.presets if nm != ed.preset] + [ed.preset]

        def cmap(k: int) -> None:
            from viewer.app import tf_edit

            lo, hi = tf_edit.scalar_span(app.tf)
            ed.set_tf(app.tf.with_colormap(names[k % len(names)], (lo, hi)))

        rows.append(["colour-map change", gesture_repeat(p, cmap, 3 if quick else 5) | {"shown": list(p.shown)}])
        reproj = app.backend.projections - proj0
    except _CameraOnly:
        prep, reproj = float("nan"), 0
    finally:
        app.close()
    out = []
    for name, r in rows:
        lat = np.array(r["latency"]) * 1000
        ui = np.array(r["ui"]) * 1000
        shown = max(set(r["shown"]), key=r["shown"].count) if r["shown"] else "n/a"
        out.append([label, name, len(lat), shown, float(np.nanmedian(lat)), float(np.nanpercentile(lat, 95)),
                    float(np.median(ui)), float(np.percentile(ui, 95)), float(ui.max()), r["exact"]])
    if camera_only:
        return out, f"{label}: first exact image {first:.1f} s after opening (camera gestures only)."
    note = (f"{label}: first exact image {first:.1f} s after opening; MIR views built ahead on hovering the "
            f"TF editor {prep:.1f} s; projections during the TF edits: {reproj}.")
    return out, note


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer events a gesture")
    ap.add_argument("--x8", type=Path, help="Blunt Fin x8 .ugm (ugview generate subdivide --levels 1)")
    ap.add_argument("--x64", type=Path, help="Blunt Fin x64 .ugm (--levels 2; camera gestures only)")
    ap.add_argument("--skip-x1", action="store_true", help="leave Blunt Fin itself out")
    ap.add_argument("--work", type=Path, default=Path("/tmp/ugview-bench-window"))
    ap.add_argument("--no-write", action="store_true", help="print, do not write results.md")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("UGVIEW_CACHE", str(args.work / "cache"))
    os.environ.setdefault("XDG_CACHE_HOME", str(args.work / "cache"))
    inputs = [] if args.skip_x1 else [("Blunt Fin", ensure_bluntfin(args.work))]
    inputs += [(lab, p) for lab, p in (("x8", args.x8), ("x64", args.x64)) if p]
    xvfb = ensure_display()
    rows: list[list] = []
    notes: list[str] = []
    try:
        for label, path in inputs:
            r, note = bench(path, args.quick, label, camera_only=label == "x64")
            rows += r
            notes.append(note)
    finally:
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait()
    load = os.getloadavg()[0]
    head = ["mesh", "gesture", "events", "first shown", "latency median ms", "latency p95 ms", "UI frame median ms",
            "UI frame p95 ms", "UI frame max ms", "to exact s"]
    text = "\n".join([
        f"Window {SIZE[0] + 380}x{SIZE[1]} ({SIZE[0]}x{SIZE[1]} view) under Xvfb (Mesa llvmpipe), events injected "
        "through the GLFW callbacks, every frame read back; latency = event to the first changed view pixels "
        "(coarse, preview or exact), *to exact* = end of the gesture to the exact image (median for single "
        "events). UI frames exclude the read-back.", "",
        markdown_table(head, rows), "", " ".join(notes), "",
        f"Machine: {machine()}; 1-minute load average at the end {load:.1f}: the 2 cores are shared with other "
        f"agents' builds and tests, so absolute times are noisy. "
        f"`python benchmarks/window.py{' --quick' if args.quick else ''}`"])
    print(text)
    if not args.no_write:
        write_section("Window, end to end", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
