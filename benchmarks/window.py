"""The window measured as a user feels it: events injected into a real window, pixels read back.

One command makes the issue's table (Blunt Fin, x8 and x64; camera drag, wheel zoom,
transfer-function drag, double-click add, colour-map change):

    python benchmarks/window.py

It opens ``ugview view`` 's window (GLFW + moderngl under Xvfb, Mesa llvmpipe) at the default
size (880 x 720 view + 380 px panel = 1260 x 720) on each mesh and injects, through the same
callbacks GLFW calls (each injection posts an empty GLFW event, as a real event wakes the loop):

- **camera drag**: left button down in the view, the cursor moving 4 px at a time;
- **wheel zoom**: one wheel step at a time;
- **TF drag**: the top opacity point dragged down 8 px at a time in the editor;
- **double-click add**: two clicks on the opacity plot (ImGui's double-click);
- **colour-map change**: the preset the combo sets (the editor's action, no combo clicks).

Frames run as in ``ugview view`` (:meth:`ViewerApp.wait` then :meth:`ViewerApp.step`: the UI
thread sleeps until an event, a worker's message or a settle deadline), every frame read back
(``glReadPixels``, whose time is left out of every figure: a user's frame has none). The *latency*
of an event is the time from the event to the end of the first frame whose view pixels differ from
those before it (a coarse image, the preview or the exact one:
whatever reached the screen); *to exact* is the time from the end of the gesture to the exact
image on screen (the median over a gesture's events on Blunt Fin, where each event waits for its
exact image; after the gesture's last event on x8 and x64). UI frame times are those of every
frame from the gesture's first event to its exact image (poll, worker results, ImGui, draw, swap;
the read-back is left out). For the transfer-function gestures the notes split the time to the
exact image (from the scheduler's trace): event to the job's start, the re-composite with the
display conversion, and its arrival to the frame that shows it.

A frame with nothing new on screen is neither drawn nor swapped (it still counts as a UI frame,
a short one). On stderr, each gesture's frames by part (``ViewerApp.phases``: events, results
(uploads), schedule, panels, imgui, preview, draw, finish, swap), as the median ms of each part,
the GL thread's CPU share, and every frame over 33 ms with its parts as wall/CPU ms: wall far
above CPU in ``finish`` or ``swap`` is llvmpipe's rasterizer threads at work (their CPU is in the
note: the process's and theirs during the TF gestures), in a pure-Python part the GIL or the OS.
The run uses a 1 ms GIL switch interval, as ``ugview view`` does.

Inputs are made once into ``--work`` (default /tmp/ugview-bench-window) and reused: Blunt Fin
imported, x8 and x64 by ``ugview generate subdivide --levels 1`` / ``2``, and x64's metacells by
``ugview metacells`` (x64 is opened as its ``.ugc``, out of core: transfer-function edits re-render
it; x1 and x8 open the ``.ugm``, whose edits re-composite MIR views built when the pointer reaches
the editor). Building x64 and its metacells the first time takes minutes; then the whole run
takes about 5 minutes on 2 idle cores. ``--only x1,x8`` runs a subset, ``--quick`` fewer events,
``--tf-only`` the transfer-function gestures alone (``--only x1 --quick --tf-only``: about a minute).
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
    """Start Xvfb when there is no DISPLAY (as tests/app/xdisplay.py does): it has 30, 60 then
    120 s to report its display number, else it is killed and started again."""
    import select

    if os.environ.get("DISPLAY"):
        return None
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        sys.exit("benchmarks/window.py: no DISPLAY and no Xvfb")
    for wait in (30.0, 60.0, 120.0):
        r, w = os.pipe()
        proc = subprocess.Popen([xvfb, "-displayfd", str(w), "-screen", "0", "1400x900x24", "-nolisten", "tcp"],
                                pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(w)
        text, t_end = b"", time.monotonic() + wait
        while not text.endswith(b"\n") and time.monotonic() < t_end:
            if select.select([r], [], [], max(0.0, t_end - time.monotonic()))[0]:
                chunk = os.read(r, 64)
                if not chunk:
                    break   # it exited
                text += chunk
        os.close(r)
        if text.strip().isdigit():
            os.environ["DISPLAY"] = ":" + text.strip().decode()
            return proc
        proc.kill()
        proc.wait()
    sys.exit("benchmarks/window.py: Xvfb did not start (3 tries)")


def ensure_bluntfin(work: Path) -> Path:
    bf = work / "bluntfin.ugm"
    if not bf.exists():
        subprocess.run(ugview_cmd("import", DATA / "bluntfinxyz.bin", "--q", DATA / "bluntfinq.bin",
                                  "-o", bf, "--quiet"), check=True)
    return bf


def ensure_input(work: Path, label: str) -> Path:
    """The mesh a row of the table opens, made once into ``work`` (x64: its metacells)."""
    bf = ensure_bluntfin(work)
    if label == "Blunt Fin":
        return bf
    levels = {"x8": 1, "x64": 2}[label]
    ugm = work / f"bluntfin{8 ** levels}.ugm"
    if not ugm.exists():
        print(f"window.py: making Blunt Fin {label} ({ugm}), once", file=sys.stderr)
        subprocess.run(ugview_cmd("generate", "subdivide", bf, "--levels", levels, "-o", ugm, "--quiet"),
                       check=True)
    if label != "x64":
        return ugm
    ugc = ugm.with_suffix(".ugc")
    ok = ugc.exists() and subprocess.run(ugview_cmd("info", ugc), capture_output=True).returncode == 0
    if not ok:   # missing, or of an older ugview
        print(f"window.py: building x64's metacells ({ugc}), once", file=sys.stderr)
        subprocess.run(ugview_cmd("metacells", ugm, "-o", ugc, "--memory", "256M", "--quiet"), check=True)
    return ugc


def save_png(path: Path, rgb: np.ndarray) -> None:
    """An (h, w, 3) uint8 capture as a PNG (the renderers' PNG writer, alpha 1)."""
    from viewer.render.image import PngSink

    h, w = rgb.shape[:2]
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb / np.float32(255.0)
    with PngSink(path, w, h) as sink:
        sink.put(0, 0, rgba)


class Probe:
    """Runs a window's frames as ``ugview view`` does, reads each back, times events to changed pixels."""

    def __init__(self, app) -> None:  # noqa: ANN001 - ViewerApp
        self.app = app
        self.frames: list[float] = []
        self.phases: list[dict] = []   # each frame's parts (ViewerApp.phases): wall and GL-thread CPU
        self.shown: list[str] = []   # what the first changed frame of each event showed

    def inject(self, fn, *args) -> float:  # noqa: ANN001 - a GLFW callback
        """Call a callback as GLFW would and wake the loop (a real event does); the time it happened."""
        import glfw

        t = time.perf_counter()
        fn(None, *args)
        glfw.post_empty_event()
        return t

    def frame(self) -> np.ndarray:
        self.app.wait()
        shot = self.app.step(capture=True)
        self.frames.append(self.app.frame_times[-1])
        phases = getattr(self.app, "phases", None)   # (an older ViewerApp has none: A/B runs)
        if phases is not None:
            self.phases.append(dict(phases.frames[-1], drawn=self.app.frame_drawn))
        # the end of the last frame as a user sees it: the capture's read-back (before the swap) left out
        self.t_frame = time.perf_counter() - getattr(self.app, "read_s", 0.0)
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
            now = self.t_frame
            if not np.array_equal(view, before):
                self.shown.append(self.app.screen_status().showing)
                return view, now - t_event
            if now - t_event > timeout:
                return view, float("nan")

    def exact_after(self, t_event: float) -> float:
        """Frames until the exact image; seconds from ``t_event`` to the end of the frame showing it
        (the last frame's, when the exact image was the first change on screen: a frame more would
        only wait for an event, up to half a second)."""
        if self.app.full_done and getattr(self, "t_frame", 0.0) > t_event:
            return self.t_frame - t_event
        self.frame()
        while not self.app.full_done:
            self.frame()
        return self.t_frame - t_event


def gesture_drag(p: Probe, start: tuple[float, float], step: tuple[float, float], moves: int,
                 button: int) -> dict:
    """Press, ``moves`` cursor moves (each after the last one's change showed), release."""
    import glfw

    app = p.app
    p.settle()
    p.inject(app.on_cursor_pos, *start)
    p.frame()
    p.inject(app.on_mouse_button, button, glfw.PRESS, 0)
    before = p.frame()
    p.frames.clear()
    p.phases.clear()
    lat = []
    x, y = start
    for _ in range(moves):
        x, y = x + step[0], y + step[1]
        t = p.inject(app.on_cursor_pos, x, y)
        before, dt = p.until_changed(before, t, timeout=10.0)
        lat.append(dt)
    t = p.inject(app.on_mouse_button, button, glfw.RELEASE, 0)
    exact = p.exact_after(t)
    return {"latency": lat, "ui": list(p.frames), "phases": list(p.phases), "exact": exact, "exact_all": [exact],
            "t_release": t}


def gesture_repeat(p: Probe, act, n: int, each: bool, on_exact=None) -> dict:  # noqa: ANN001
    """``n`` single events (``act(k)`` injects one, returns its time); with ``each`` every one waits
    for its exact image, else only the last (the others wait for their first changed pixels and a
    quarter of a second); ``on_exact(t_event, seconds)`` after each exact image."""
    lat, exact = [], []
    before, _ = p.settle()
    p.frames.clear()
    p.phases.clear()
    for k in range(n):
        t = act(k)
        before, dt = p.until_changed(before, t)
        lat.append(dt)
        if each or k == n - 1:
            exact.append(p.exact_after(t))
            if on_exact is not None:
                on_exact(t, exact[-1])
            before = p.frame()
        else:
            t_end = time.perf_counter() + 0.25
            while time.perf_counter() < t_end:
                before = p.frame()
    return {"latency": lat, "ui": list(p.frames), "phases": list(p.phases), "exact": float(np.median(exact)),
            "exact_all": exact}


def _split(trace: list[tuple[float, str]], t_event: float, t_exact: float) -> tuple[float, float, float] | None:
    """(event -> the full job's start, its render with the display conversion, posted -> on screen)
    in seconds, for the last full job of the trace between the event and the exact image."""
    start = rendered = posted = None
    for t, what in trace:
        if not t_event <= t <= t_exact:
            continue
        kind, level = what.split()[:2]
        if level != "full":
            continue
        if kind == "start":
            start, rendered, posted = t, None, None
        elif kind == "rendered" and start is not None:
            rendered = t
        elif kind == "posted" and rendered is not None:
            posted = t
    if start is None or rendered is None or posted is None:
        return None
    return start - t_event, posted - start, t_exact - posted


PARTS = ("events", "results", "schedule", "panels", "imgui", "preview", "draw", "finish", "swap")


def thread_cpu() -> tuple[float, float]:
    """CPU seconds (user + sys) of this process and of its llvmpipe rasterizer threads so far."""
    tick = os.sysconf("SC_CLK_TCK")
    lp = 0.0
    for d in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            if (d / "comm").read_text().startswith("llvmpipe"):
                st = (d / "stat").read_text().rsplit(")", 1)[1].split()
                lp += (int(st[11]) + int(st[12])) / tick
        except OSError:
            pass
    t = os.times()
    return t.user + t.system, lp


def phase_summary(name: str, phases: list[dict], long_ms: float = 33.0) -> str:
    """One gesture's frames by part (ViewerApp.phases): the median wall ms of each part and its share
    of the median frame, the GL thread's CPU share of all frames' wall, and each frame over
    ``long_ms``: its parts over 2 ms as wall/CPU ms (wall minus CPU: the GL thread waited, for the
    GIL, the OS or llvmpipe's rasterizer threads)."""
    if not phases:
        return f"{name}: no frames"
    tot = np.array([f["total"] for f in phases]) * 1000
    med = {k: float(np.median([f.get(k, (0.0, 0.0))[0] for f in phases])) * 1000 for k in PARTS}
    frame_med = float(np.median(tot[:, 0]))
    parts = ", ".join(f"{k} {v:.1f}" for k, v in med.items() if v >= 0.05)
    drawn = sum(bool(f.get("drawn", True)) for f in phases)
    out = [f"{name}: {len(phases)} frames ({drawn} drawn), median {frame_med:.1f} ms (GL-thread CPU {tot[:, 1].sum() / max(tot[:, 0].sum(), 1e-9):.0%} "
           f"of the wall); median ms by part: {parts}"]
    for f in phases:
        w, c = f["total"]
        if w * 1000 > long_ms:
            big = sorted(((k, v) for k, v in f.items() if k in PARTS), key=lambda kv: -kv[1][0])
            desc = ", ".join(f"{k} {v[0] * 1000:.1f}/{v[1] * 1000:.1f}" for k, v in big if v[0] * 1000 >= 2.0)
            out.append(f"  long frame {w * 1000:.1f} ms (CPU {c * 1000:.1f}): {desc}")
    return "\n".join(out)


def bench(path: Path, quick: bool, label: str, prepare_timeout: float = 600.0,
          shot: Path | None = None, tf_only: bool = False) -> tuple[list[list], str]:
    import glfw

    from viewer.app import tf_edit
    from viewer.app.interaction import default_camera
    from viewer.app.scene import open_scene
    from viewer.app.scheduler import COARSE, FULL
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
    splits: list[tuple[float, float, float]] = []
    drag_split: tuple[float, float, float] | None = None
    try:
        _, first = p.settle()
        first = time.perf_counter() - t_open
        # the gestures start once the window's preparation is in (histogram, boundary, GPU preview):
        # a drag begun before then is followed by CPU renders, at a time that varied run to run
        while app._prep is not None:
            p.frame()
        each = first < 15.0   # a mesh whose exact image takes long: exact after each gesture's last event
        x0, y0, w, h = app.view_rect
        n = 6 if quick else 20
        n1 = 3 if quick else (6 if each else 4)
        p.shown.clear()
        if not tf_only:
            r = gesture_drag(p, (x0 + w / 2, y0 + h / 2), (4, 0), n, glfw.MOUSE_BUTTON_LEFT)
            rows.append(["camera drag", r | {"shown": list(p.shown)}])
            p.shown.clear()

            def wheel(k: int) -> float:
                p.inject(app.on_cursor_pos, x0 + w / 2, y0 + h / 2)
                return p.inject(app.on_scroll, 0, 1 if k % 2 == 0 else -1)

            rows.append(["wheel zoom", gesture_repeat(p, wheel, n1, each) | {"shown": list(p.shown)}])
        ed = app.panels.tf_editor
        px, py, pw, ph = ed.plot_rect
        p.inject(app.on_cursor_pos, px + pw / 2, py + ph / 2)      # the pointer reaches the editor first
        for _ in range(3):
            p.frame()
        p.settle()
        t_prep = time.perf_counter()
        be = app.backend
        mir = getattr(be, "tf_edits_use_mir", False)
        while mir and not (be.can_recomposite(app.view_state(), FULL) and be.can_recomposite(app.view_state(), COARSE)
                           and not app.scheduler.busy):                 # the MIR views built ahead (on hover)
            p.frame()
            if time.perf_counter() - t_prep > prepare_timeout:
                break
        prep = time.perf_counter() - t_prep
        proj0 = getattr(be, "projections", 0)
        cpu0, lp0, wall0 = *thread_cpu(), time.perf_counter()
        app.scheduler.trace = trace = []
        tx, ty = ed.point_pixels[-1]
        p.shown.clear()
        r = gesture_drag(p, (tx, ty), (0, 8), n, glfw.MOUSE_BUTTON_LEFT)
        rows.append(["TF drag", r | {"shown": list(p.shown)}])
        drag_split = _split(trace, r["t_release"], r["t_release"] + r["exact"])
        p.shown.clear()

        def timed(act):  # noqa: ANN001, ANN202 - each event's trace starts empty
            def run(k: int) -> float:
                trace.clear()
                return act(k)
            return run

        def split(t: float, dt: float) -> None:   # the time to this event's exact image, split
            sp = _split(trace, t, t + dt)
            if sp is not None:
                splits.append(sp)

        def dclick(k: int) -> float:
            x = px + pw * (0.3 + 0.1 * k)
            y = py + ph * (0.5 + 0.05 * (k % 3))
            p.inject(app.on_cursor_pos, x, y)
            app.step()
            for i in range(2):
                p.inject(app.on_mouse_button, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
                app.step()
                t = p.inject(app.on_mouse_button, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
                if i == 0:
                    app.step()
            return t   # from the mouse-up of the second click

        r = gesture_repeat(p, timed(dclick), n1, each, split)
        rows.append(["double-click add", r | {"shown": list(p.shown)}])
        p.shown.clear()
        # the other presets in turn: no event returns to the colour map the gesture started from (its
        # exact image would be the one already shown)
        names = [nm for nm in ed.presets if nm != ed.preset]

        def cmap(k: int) -> float:
            lo, hi = tf_edit.scalar_span(app.tf)
            t = time.perf_counter()
            ed.set_tf(app.tf.with_colormap(names[k % len(names)], (lo, hi)))
            glfw.post_empty_event()
            return t

        r = gesture_repeat(p, timed(cmap), n1, each, split)
        rows.append(["colour-map change", r | {"shown": list(p.shown)}])
        reproj = getattr(be, "projections", 0) - proj0
        cpu1, lp1, wall1 = *thread_cpu(), time.perf_counter()
        app.scheduler.trace = None
        if shot is not None:   # the whole window after the edits, exact image on screen (to look at)
            save_png(shot, app.step(capture=True))
    finally:
        app.close()
    out = []
    for name, r in rows:
        print(phase_summary(f"{label}, {name}", r.get("phases", [])), file=sys.stderr, flush=True)
        lat = np.array(r["latency"]) * 1000
        ui = np.array(r["ui"]) * 1000
        shown = max(set(r["shown"]), key=r["shown"].count) if r["shown"] else "n/a"
        out.append([label, name, len(lat), shown, float(np.nanmedian(lat)), float(np.nanpercentile(lat, 95)),
                    float(np.median(ui)), float(np.percentile(ui, 95)), float(ui.max()), int((ui > 33.0).sum()),
                    len(ui), r["exact"] * 1000])
    how = f"MIR views built ahead on hovering the TF editor in {prep:.1f} s; " if mir else \
        "transfer-function edits re-render out of core (no MIR for a .ugc); "
    note = (f"{label} ({scene.n_cells:,} cells, {Path(path).suffix}): first exact image {first:.1f} s after "
            f"opening; {how}projections during the TF edits: {reproj}.")
    n_frames = sum(len(r["ui"]) for name, r in rows if name not in ("camera drag", "wheel zoom"))
    note += (f" Window process during the TF gestures: {cpu1 - cpu0:.1f} CPU s in {wall1 - wall0:.1f} s "
             f"(llvmpipe's rasterizer threads {lp1 - lp0:.1f} s; {n_frames} UI frames timed).")
    if drag_split is not None:
        a, b, c = (x * 1000 for x in drag_split)
        note += (f" Time to the exact image after the TF drag's mouse-up: {a:.0f} ms to the start of the full job "
                 f"(a coarse re-composite of the last move may run), {b:.0f} ms its render, {c:.0f} ms to the frame "
                 "that shows it.")
    if splits:
        a, b, c = (float(np.median([sp[i] for sp in splits])) * 1000 for i in range(3))
        note += (f" Time to the exact image of a double-click or colour-map edit, median of {len(splits)}: "
                 f"{a:.0f} ms from the event to the start of the full job, {b:.0f} ms its render "
                 f"(re-composite and display conversion), {c:.0f} ms from its result to the frame that shows it.")
    return out, note


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer events a gesture")
    ap.add_argument("--only", default="x1,x8,x64", help="meshes, comma-separated: x1 (Blunt Fin), x8, x64")
    ap.add_argument("--work", type=Path, default=Path("/tmp/ugview-bench-window"))
    ap.add_argument("--no-write", action="store_true", help="print, do not write results.md")
    ap.add_argument("--tf-only", action="store_true", help="the transfer-function gestures only (no camera drag, wheel)")
    args = ap.parse_args()
    # as `ugview view` runs (viewer.cli._process_settings): a 1 ms GIL switch interval, so the GL
    # thread does not wait up to 5 ms for the GIL behind a worker's Python after each GL call
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
    t_start = time.perf_counter()
    args.work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("UGVIEW_CACHE", str(args.work / "cache" / "ugview"))
    os.environ.setdefault("XDG_CACHE_HOME", str(args.work / "cache"))
    labels = {"x1": "Blunt Fin", "x8": "x8", "x64": "x64"}
    wanted = [labels[k.strip()] for k in args.only.split(",") if k.strip()]
    inputs = [(lab, ensure_input(args.work, lab)) for lab in wanted]
    t_inputs = time.perf_counter() - t_start
    xvfb = ensure_display()
    rows: list[list] = []
    notes: list[str] = []
    loads = [os.getloadavg()[0]]
    try:
        for label, path in inputs:
            r, note = bench(path, args.quick, label, shot=args.work / f"window-{label.replace(' ', '-')}.png",
                            tf_only=args.tf_only)
            rows += r
            notes.append(note)
            print("\n".join(map(str, r)), note, sep="\n", file=sys.stderr, flush=True)   # as each mesh ends
            loads.append(os.getloadavg()[0])
    finally:
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait()
    head = ["mesh", "gesture", "events", "first shown", "latency median ms", "latency p95 ms", "UI frame median ms",
            "UI frame p95 ms", "UI frame max ms", "frames > 33 ms", "frames", "to exact ms"]
    cmd = "python benchmarks/window.py" + (" --quick" if args.quick else "") + (" --tf-only" if args.tf_only else "") + \
        (f" --only {args.only}" if args.only != "x1,x8,x64" else "")
    text = "\n".join([
        f"Window {SIZE[0] + 380}x{SIZE[1]} ({SIZE[0]}x{SIZE[1]} view) under Xvfb (Mesa llvmpipe), events injected "
        "through the GLFW callbacks, frames run as in `ugview view` and every one read back; latency = event to "
        "the first changed view pixels (coarse, preview or exact), *to exact* = end of the gesture to the exact "
        "image (Blunt Fin: median over the events, each waiting for its exact image; x8, x64: after the last "
        "event). UI frames: every frame from the gesture's first event to its exact image, read-back left out.",
        "", markdown_table(head, rows), "", " ".join(notes), "",
        f"Machine: {machine()}; 1-minute load average {', '.join(f'{x:.1f}' for x in loads)} (before and after "
        f"each mesh). `{cmd}`: {time.perf_counter() - t_start:.0f} s ({t_inputs:.0f} s of it making or checking "
        "the inputs)."])
    print(text)
    if not args.no_write:
        write_section("Window, end to end", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
