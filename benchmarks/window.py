"""Viewer benchmarks: UI frame time while Blunt Fin x8 renders out of core; TF-edit re-composite time.

1. **Frame time.** The window opens Blunt Fin x8 (1.5 M cells, over the 64 MB
   budget, so ``auto`` renders it with out-of-core ZSweep, metacells streamed
   by the prefetch threads). A scripted user orbits for a while (coarse images
   follow) and then lets go (full-resolution tiles stream in). Every frame's
   time is recorded, swap included; the issue asks for under 33 ms.
2. **Re-composite.** Blunt Fin at 512 x 512: MIR projects and sorts once, then
   each transfer-function edit re-composites the cached intersections
   (``MirView.composite``) plus the window's conversion to display bytes; the
   issue asks for at most 100 ms an edit.

``python benchmarks/window.py`` (needs an X display or Xvfb); writes the
"Viewer" section of benchmarks/results.md. ``--quick`` uses a shorter script.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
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
DATA, WORK, machine, markdown_table = _c.DATA, _c.WORK, _c.machine, _c.markdown_table
ugview_cmd, write_section = _c.ugview_cmd, _c.write_section

MEMORY = 64 << 20


def ensure_inputs() -> tuple[Path, Path]:
    """Blunt Fin and Blunt Fin x8 as .ugm in benchmarks/_work/viewer (made once; a folder of its own,
    so other benchmarks rebuilding their inputs do not pull files from under this one)."""
    work = WORK / "viewer"
    work.mkdir(parents=True, exist_ok=True)
    bf, bf8 = work / "bluntfin.ugm", work / "bluntfin8.ugm"
    if not bf.exists():
        if not (DATA / "bluntfinxyz.bin").exists():
            sys.exit(f"benchmarks/window.py: {DATA} has no Blunt Fin data")
        subprocess.run(ugview_cmd("import", DATA / "bluntfinxyz.bin", "--q", DATA / "bluntfinq.bin",
                                  "-o", bf, "--quiet"), check=True)
    if not bf8.exists():
        subprocess.run(ugview_cmd("generate", "subdivide", bf, "--levels", "1", "-o", bf8, "--quiet"), check=True)
    return bf, bf8


def ensure_display() -> subprocess.Popen | None:
    """Start Xvfb when there is no DISPLAY (as tests/conftest.py does)."""
    if os.environ.get("DISPLAY"):
        return None
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        sys.exit("benchmarks/window.py: no DISPLAY and no Xvfb")
    r, w = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(w), "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        os.environ["DISPLAY"] = ":" + f.readline().strip()
    return proc


def frame_stats(ms: np.ndarray) -> list:
    return [len(ms), float(np.median(ms)), float(np.percentile(ms, 95)), float(np.percentile(ms, 99)),
            float(ms.max()), float((ms > 33.0).mean() * 100)]


def bench_frames(path: Path, size: tuple[int, int], orbit_s: float, timeout: float) -> dict:
    """Frame times of an idle window, of a drag (coarse renders) and of a full out-of-core render."""
    import glfw

    from viewer.app.interaction import default_camera
    from viewer.app.scene import open_scene
    from viewer.app.window import ViewerApp
    from viewer.model.session import Session
    from viewer.model.transfer import TransferFunction

    scene = open_scene(str(path), memory=MEMORY)
    s = Session(input=str(path), camera=default_camera(scene.bounds), size=size, memory=MEMORY,
                tf=TransferFunction.default(scene.scalar_range, scene.bounds))
    app = ViewerApp(scene, s, visible=True)
    try:
        t0 = time.perf_counter()
        app.run_until(lambda: app.full_done, timeout=timeout)   # metacells built, first full image
        first = time.perf_counter() - t0
        app.frame_times.clear()
        for _ in range(60):
            app.step()
        idle = np.array(app.frame_times) * 1000
        x0, y0, w, h = app.view_rect
        app.on_cursor_pos(None, x0 + w / 2, y0 + h / 2)
        app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
        app.frame_times.clear()
        t_end, k = time.perf_counter() + orbit_s, 0
        while time.perf_counter() < t_end:                      # a user dragging: 3 px a frame
            k += 1
            app.on_cursor_pos(None, x0 + w / 2 + 3 * k, y0 + h / 2)
            app.step()
        drag = np.array(app.frame_times) * 1000
        app.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
        app.frame_times.clear()
        t1 = time.perf_counter()
        app.run_until(lambda: app.full_done, timeout=timeout)   # the full render streams in
        full_s = time.perf_counter() - t1
        full = np.array(app.frame_times) * 1000
        st = dict(app.last_stats)
    finally:
        app.close()
    return {"idle": idle, "drag": drag, "full": full, "full_s": full_s, "first_s": first, "stats": st,
            "cells": scene.n_cells}


def bench_recomposite(path: Path, edits: int) -> dict:
    """ms per TF edit: MirView.composite at 512 x 512 and the conversion to display bytes."""
    from viewer.app import tf_edit
    from viewer.app.interaction import default_camera
    from viewer.app.scene import open_scene
    from viewer.app.scheduler import display_rgba8
    from viewer.model.transfer import TransferFunction
    from viewer.render.mir import render_mir

    scene = open_scene(str(path), memory=MEMORY)
    cam = default_camera(scene.bounds)
    tf = TransferFunction.default(scene.scalar_range, scene.bounds)
    t = time.perf_counter()
    mst: dict = {}
    view = render_mir(path, cam, tf, 512, 512, memory=MEMORY, stats=mst)
    build = time.perf_counter() - t
    comp, conv = [], []
    try:
        for k in range(edits):  # drag the upper opacity end point down, step by step
            tf = tf_edit.move_opacity_point(tf, len(tf.opacity) - 1, 0, 1.0 - 0.6 * (k + 1) / edits)
            t = time.perf_counter()
            img = view.composite(tf)
            comp.append(time.perf_counter() - t)
            t = time.perf_counter()
            display_rgba8(img, tf.background)
            conv.append(time.perf_counter() - t)
    finally:
        n = view.n_records
        view.close()
    # while a point is being dragged the window shows quarter-resolution composites first
    small = render_mir(path, cam, tf, 128, 128, memory=MEMORY)
    coarse = []
    try:
        for k in range(edits):
            tf = tf_edit.move_opacity_point(tf, len(tf.opacity) - 1, 0, 0.4 + 0.6 * (k + 1) / edits)
            t = time.perf_counter()
            display_rgba8(small.composite(tf), tf.background)
            coarse.append(time.perf_counter() - t)
    finally:
        small.close()
    return {"coarse_ms": 1000 * np.array(coarse), "build_s": build, "composite_ms": 1000 * np.array(comp), "convert_ms": 1000 * np.array(conv),
            "records": n, "cache_hit": bool(mst.get("cache_hit"))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a shorter drag and fewer edits")
    ap.add_argument("--size", default="512x512")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    os.environ.setdefault("XDG_CACHE_HOME", str(WORK / "viewer" / "cache"))
    bf, bf8 = ensure_inputs()
    xvfb = ensure_display()
    try:
        fr = bench_frames(bf8, size, orbit_s=3.0 if args.quick else 8.0, timeout=900)
    finally:
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait()
    rc = bench_recomposite(bf, edits=5 if args.quick else 15)
    load = os.getloadavg()[0]
    st = fr["stats"]
    head = ["phase", "frames", "median ms", "p95 ms", "p99 ms", "max ms", "% over 33 ms"]
    rows = [[name, *frame_stats(fr[key])] for name, key in
            (("idle window", "idle"), ("dragging (coarse renders)", "drag"), ("full render streaming", "full"))]
    body = [f"### UI frame time, Blunt Fin x8 ({fr['cells']:,} cells) out of core, {size[0]}x{size[1]} view", "",
            markdown_table(head, rows), "",
            f"Full render after the drag: {fr['full_s']:.1f} s with `{st.get('method')}` "
            f"(metacells read {st.get('metacells_read', 'n/a')}, resident max "
            f"{st.get('max_resident_metacells', 'n/a')}, {st.get('bytes_read', 0) / 2**20:.1f} MB read); "
            f"first image incl. building the metacells: {fr['first_s']:.1f} s. A frame is poll + worker "
            "results + ImGui + draw + swap (Mesa llvmpipe under Xvfb).", "",
            "### Transfer-function edit, Blunt Fin 512x512 (MIR re-composite of cached intersections)", "",
            markdown_table(["step", "median ms", "max ms"], [
                ["MirView.composite", statistics.median(rc["composite_ms"]), float(rc["composite_ms"].max())],
                ["to display bytes", statistics.median(rc["convert_ms"]), float(rc["convert_ms"].max())],
                ["while dragging: 128x128 composite + bytes", statistics.median(rc["coarse_ms"]),
                 float(rc["coarse_ms"].max())]]), "",
            f"{rc['records']:,} cached segments; "
            + (f"read from the MIR cache of an earlier run in {rc['build_s']:.1f} s." if rc["cache_hit"] else
               f"projecting and sorting them once took {rc['build_s']:.1f} s."),
            "", f"Machine: {machine()}; 1-minute load average at the end {load:.1f} (the 2 cores are shared). "
            f"`python benchmarks/window.py{' --quick' if args.quick else ''}`"]
    text = "\n".join(body)
    print(text)
    write_section("Viewer", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
