"""MIR benchmark: the paper's Table 2 (projection, ordering, compositing, total), re-composite, VTK peers.

For Blunt Fin and Combustion Chamber at each size, a child ``ugview render --method mir``
with a fresh cache folder reports its phases (``--stats``: ``seconds`` excludes the
interpreter start-up) and the wrapper measures its peak RSS. Re-composite: the cache
entry is opened in this process with :class:`viewer.render.mir.MirView` and re-composited
with another transfer function, streamed from disk (``resident_bytes=0``) and with the
sorted segments resident on the OpenCL device (the editor's path; median of 5). VTK's
three mappers render the same mesh with the same camera and transfer function
(benchmarks/vtk_peers.py); PSNR is against ugview's 8-bit PNG.

``python benchmarks/mir.py [--sizes 512,1024,2048] [--vtk-sizes 512] [--bf8]`` writes the
"MIR (Table 2)" section of benchmarks/results.md; ``python benchmarks/mir.py --speed [--repeats 4]
[--big 8192]`` the "MIR speed (issue 12, part 6)" section (about 1 minute; ``--big 8192`` adds the
demo mesh at 8192 x 8192, minutes and about 14 GB of cache entry); ``python benchmarks/mir.py
--window [--repeats 9]`` the re-composite of Blunt Fin x1 and x8 at the window's size (issue 13).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root first

from common import DATA, WORK, machine, markdown_table, run_measured, ugview_cmd, write_section  # noqa: E402

SETS = {"Blunt Fin": "bluntfinxyz.bin", "Combustion Chamber": "combxyz.bin"}
TITLE = "MIR (Table 2)"

FINDINGS = """\
**Profile** (Blunt Fin 512 x 512, 6.6 M segments; cProfile of the Python side, perf on PoCL's kernel
objects, kernels timed alone). *Projection* writes every ray-cell record in one pass (an atomic
append, batches sized from each cell's projected area) on a worker thread while the main thread
sorts runs, so on 2 cores most of the sort hides behind it (the "sort" column is what is left after
the last record: the final merge and the entry write). *Sort*: the external merge sort of
viewer/preprocess/extsort.py with runs of `memory / 2`; about a third is `argsort` of the u64 keys,
a third the gathers of the 20-byte records (rows of a 2-D uint32 view), a third writing and reading
runs and the entry (CRC-32 per MiB). *Compositing* is the exact segment integral. What changed the
numbers most: PoCL left OpenCL builtins (`fmin`, `fmax`, `ceil`, `dot`, `clamp` ...) as out-of-line
calls; `kernels/ugmath.h` inlines them (projection and composite both); the transfer-function table
carries `1 / (s - s_prev)` so a look-up needs no division (re-composite 82 -> 55 ms); resident
records come with every pixel's first-record offset, so a re-composite does no binary search. A
re-composite streamed from the cache file reads, CRC-checks and copies the whole entry (126 MB at
512 x 512); resident records avoid that from the second edit on (the viewer's case). No GPU was lent
to this session."""


def _prepare(name: str, work: Path) -> tuple[Path, Path]:
    ugm, ugn = work / f"{Path(SETS[name]).stem}.ugm", work / f"{Path(SETS[name]).stem}.ugn"
    if not ugm.exists():
        run_measured(ugview_cmd("import", DATA / SETS[name], "-o", ugm, "--quiet"))
    if not ugn.exists():
        run_measured(ugview_cmd("normalize", ugm, "-o", ugn, "--quiet"))
    return ugm, ugn


def _view(ugn: Path):
    from viewer.io.ugn import UgnReader
    from viewer.model import Camera, TransferFunction

    with UgnReader(ugn) as r:
        bounds, srange = r.meta["bounds"], r.meta["scalar_range"]
    cam = Camera.reset_to(bounds).azimuth(30).elevation(20).orthogonalize_view_up()
    return cam, TransferFunction.default(srange, bounds), bounds, srange


def _render(ugn: Path, size: int, work: Path, cam, tf) -> tuple[dict, float, Path]:
    cache = work / f"cache-{ugn.stem}-{size}"
    shutil.rmtree(cache, ignore_errors=True)
    cam.save(work / "cam.json")
    tf.save(work / "tf.json")
    st, png = work / f"{ugn.stem}-{size}.json", work / f"{ugn.stem}-{size}.png"
    m = run_measured(ugview_cmd("render", ugn, "--method", "mir", "--size", f"{size}x{size}", "--camera",
                                work / "cam.json", "--tf", work / "tf.json", "--cache", cache, "--stats", st,
                                "--quiet", "-o", png))
    return json.loads(st.read_text()), m.peak_mb, png


def _recomposite(entry: str, tf2) -> tuple[float, float]:
    from viewer.render.mir import MirView

    with MirView(entry, resident_bytes=0) as v:
        v.composite(tf2)  # builds the kernel in this process
        t = time.perf_counter()
        v.composite(tf2)
        streamed = time.perf_counter() - t
    with MirView(entry, resident_bytes=4 << 30) as v:
        v.composite(tf2)
        times = []
        for _ in range(5):
            t = time.perf_counter()
            v.composite(tf2)
            times.append(time.perf_counter() - t)
    return streamed, statistics.median(times)


def _peers(ugm: Path, png: Path, size: int, cam, tf) -> list[list]:
    from vtk_peers import MAPPERS, psnr, render_vtk, to_vtk_grid

    from viewer.io import load
    from viewer.render.image import read_png

    ours = read_png(png)
    grid = to_vtk_grid(load(ugm))
    rows = []
    for kind in MAPPERS:
        img, seconds = render_vtk(grid, cam, tf, size, size, kind)
        from viewer.render.image import PngSink  # keep the peer's picture beside ours

        rows.append([MAPPERS[kind], seconds, psnr(img, ours)])
        _save_rgb(png.with_name(f"{png.stem}-{kind}.png"), img, PngSink)
    return rows


def _save_rgb(path: Path, rgb, sink_cls) -> None:
    import numpy as np

    rgba = np.concatenate([rgb.astype(np.float32) / 255, np.ones(rgb.shape[:2] + (1,), np.float32)], -1)
    s = sink_cls(path, rgb.shape[1], rgb.shape[0])
    s.put(0, 0, rgba)
    s.close()


def _scaling(work: Path, levels: int, size: int) -> str:
    """Blunt Fin x1, x8, x64...: peak RSS and time of one MIR render each (the budget holds)."""
    ugm, ugn1 = _prepare("Blunt Fin", work)
    rows, base = [], None
    for level in range(levels + 1):
        ugn = ugn1 if level == 0 else work / f"bluntfin-x{8 ** level}.ugn"
        if not ugn.exists():
            run_measured(ugview_cmd("generate", "subdivide", ugm, "--levels", level, "-o", ugn, "--quiet"))
        cam, tf, _, _ = _view(ugn1)
        st, peak, _ = _render(ugn, size, work, cam, tf)
        base = peak if base is None else base
        rows.append([f"Blunt Fin x{8 ** level}", st.get("segments"), st["seconds"], st["phases"]["project"],
                     st["phases"]["sort"], st["phases"]["composite"], peak, peak - base, st["disk_bytes"] / (1 << 20)])
        print(rows[-1], flush=True)
        Path(st["cache_entry"]).unlink(missing_ok=True)
    return "\n\n".join([
        markdown_table(["mesh", "segments", "total (s)", "project (s)", "sort (s)", "composite (s)", "peak (MB)",
                        "peak - x1 (MB)", "entry (MB)"], rows),
        f"MIR at {size} x {size}, `--memory 64M`: the peak RSS of the render's own process (interpreter, NumPy, "
        "PoCL included) stays flat as the mesh grows 64-fold; the issue allows 16 MB plus the budget. "
        f"Machine: {machine()}.",
        f"`python benchmarks/mir.py --scaling {levels} --scaling-size {size}`"])


SPEED_TITLE = "MIR speed (issue 12, part 6)"
SPEED_FINDINGS = """\
**What changed** (viewer/render/mir_band.py): where the cells fit a quarter of the budget, MIR no
longer sorts all records on the host. Bands of rows, each expected to fill a `memory / 8` buffer,
are projected in turn (the band's cells nearest first, with every pixel's count and each record's
place among its pixel's), counting-scattered and per-pixel insertion-sorted on the device (the
external sort's order and tie rule: the entry is byte for byte the host path's), composited there
and written to the entry on a writer thread; the entry is not read back. Kernel CPU seconds per
Blunt Fin 512 render, measured alone on the shared machine: projection 0.55, scatter 0.115, per-pixel
sort 0.11 (0.235 before the nearest-first lists), composite 0.10-0.15, read-back 0.03, entry CRC 0.06.
A streamed `composite` of an entry the cache memo has verified reads pieces of whole rows straight
into mapped device buffers (no CRC per read, no copies; 0.36 -> 0.15 CPU s in process); `ugview
render` had dropped its own entry's memo by touching it, so every composite after a render checked
the whole file. What the composite command's `seconds` still hold beyond the compositing: importing
pyopencl, PoCL's start and the kernel build (about 0.4 CPU s for a 16 x 16 entry on the shared
machine), which is why it misses 0.1 x a render that itself got faster. The 8192 x 8192 demo render
keeps its peak flat (4096 x 4096: 142.7 MB against 128.2 MB at 512) but costs about 150 ns of CPU a
segment (0.70 G segments at 8192: about 100 CPU s), so it cannot meet 30 s on 2 cores.

**The composite command's start-up** (profiled on the shared machine, CPU ms, loaded): importing
pyopencl 70-110 (a third of it pytools' `importlib.metadata`), PoCL's platform and device probe 6-9,
building `kernels/mir_composite.cl` with PoCL's cache hit 55-90 (a program of the piece kernel alone
about 50; from a PoCL binary 25, but fetching that binary the first time makes PoCL compile every
kernel: 5.7 s, so no binary cache), the kernel object 6, PNG conversion and deflate about 35; all in
`seconds`, as in the render's. Cut: `numpy.ma` (np.union1d in the table, 20-30), tqdm's
multiprocessing lock (about 10) and `mpi_mir` (8) are no longer imported; a start-up thread for
OpenCL beside the entry's opening gave nothing measurable on 2 busy cores (dropped). The composite
kernel itself is about 25 % cheaper (a ray keeps its table interval: `mir_segment`). Paired runs,
Blunt Fin 512 (load 7-8): child CPU median 0.696 -> 0.654 s, `seconds` 0.577 -> 0.542. The 0.1 x
target stays out of reach while OpenCL's start (about 0.15 CPU s) is in both commands' seconds.

**Since** (2026-12-24, later session): on a CPU device a streamed composite maps each piece of the
trusted entry read-only and hands the map to the kernel as a `USE_HOST_PTR` buffer (no read into
mapped buffers: 149 -> 128 CPU ms in process, peak RSS of the command 126 -> 115 MB); a view that
never goes resident builds the streamed kernels alone (`MIR_STREAMED_ONLY`: PoCL's cache-hit build
78 -> 65 CPU ms; most of it is clang preprocessing the source for PoCL's cache key, so inlining the
headers gains nothing); a work item of `mir_composite_piece` composites 8 pixels from one binary search
(the per-pixel search was about a fifth of the kernel; whole entry in one launch 97 -> 90 CPU ms). Paired command runs, Blunt Fin 512 (10 each, load
3.7-5.5): `seconds` median 0.378 -> 0.310 s, child CPU 0.831 -> 0.737 s, the PNG byte-identical.
Left as it is: a PoCL binary cache (fetching the binary of even the one-kernel program compiles it
for 8.7 s), a start-up thread (its `seconds` were no better on the loaded machine), an 8-pixel SIMD
form of the segment walk (bit-identical, but no faster than the scalar loop in PoCL's code: 44 % of
steps have a lane leaving its table interval, which goes scalar). What is left in `seconds` on a
quieter moment (CPU ms): pyopencl import 41-54, PoCL context 13-15, build and kernel 68-105, composite
including the PNG 143-174 (wall 92-109)."""


def _cpu_children() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _measured(cmd: list, env: dict | None = None) -> tuple[float, float]:
    """``run_measured(cmd)`` with ``env`` set: the child's peak RSS (MB) and CPU seconds (user + sys)."""
    import os

    saved = {k: os.environ.get(k) for k in (env or {})}
    os.environ.update(env or {})
    try:
        c = _cpu_children()
        m = run_measured(cmd)
        return m.peak_mb, _cpu_children() - c
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _speed(work: Path, repeats: int, big: int) -> str:
    """Blunt Fin 512 x 512: MIR banded (this session) and the host path (UGVIEW_MIR_BANDS=0), the
    composite command of the entry and vtkProjectedTetrahedraMapper, interleaved, medians."""
    ugm, ugn = _prepare("Blunt Fin", work)
    cam, tf, _, _ = _view(ugn)
    cam.save(work / "speed-cam.json")
    tf.save(work / "speed-tf.json")
    tf.with_colormap("Viridis").save(work / "speed-tf2.json")
    cache = work / "speed-cache"
    runs: dict[str, list[tuple[float, float, float]]] = {k: [] for k in ("band", "host", "composite", "pt")}
    phases: dict[str, list[dict]] = {"band": [], "host": []}
    render_speed = Path(__file__).with_name("render_speed.py")
    for rep in range(repeats):
        for kind in ("band", "host"):
            shutil.rmtree(cache, ignore_errors=True)
            st_path = work / f"speed-{kind}.json"
            peak, cpu = _measured(ugview_cmd("render", ugn, "--method", "mir", "--size", "512x512", "--camera",
                                             work / "speed-cam.json", "--tf", work / "speed-tf.json", "--memory",
                                             "64M", "--cache", cache, "--stats", st_path, "--quiet", "-o",
                                             work / f"speed-{kind}.png"),
                                  {"UGVIEW_MIR_BANDS": "1" if kind == "band" else "0"})
            st = json.loads(st_path.read_text())
            runs[kind].append((st["seconds"], cpu, peak))
            phases[kind].append(st["phases"])
            if kind == "band":  # the composite command of the entry just made, streamed from the file
                c_path = work / "speed-composite.json"
                cpeak, ccpu = _measured(ugview_cmd("composite", st["cache_entry"], "--tf", work / "speed-tf2.json",
                                                   "--stats", c_path, "--quiet", "-o", work / "speed-composite.png"))
                runs["composite"].append((json.loads(c_path.read_text())["seconds"], ccpu, cpeak))
        c = _cpu_children()
        out = subprocess.run([sys.executable, str(render_speed), "--vtk-child", str(ugm), "512",
                              str(work / "speed-cam.json"), str(work / "speed-tf.json")],
                             capture_output=True, text=True, check=True)
        pt = json.loads(out.stdout.strip().splitlines()[-1])
        runs["pt"].append((min(pt["first"], pt["warm"]), _cpu_children() - c, pt["peak_mb"]))
        print(rep, {k: v[-1] for k, v in runs.items()}, flush=True)
    shutil.rmtree(cache, ignore_errors=True)
    med = {k: [statistics.median(r[i] for r in v) for i in range(3)] for k, v in runs.items()}
    ph = {k: {p: statistics.median(d[p] for d in v) for p in ("project", "sort", "composite")}
          for k, v in phases.items()}
    names = {"band": "MIR full render, banded (`ugview render --method mir`)",
             "host": "MIR full render, host path (`UGVIEW_MIR_BANDS=0`: external sort, then composite)",
             "composite": "`ugview composite ENTRY` (streamed from the cache file)",
             "pt": "vtkProjectedTetrahedraMapper (faster of first / second Render())"}
    rows = [[names[k], med[k][0], med[k][1], med[k][2],
             (f"{ph[k]['project']:.3f} / {ph[k]['sort']:.3f} / {ph[k]['composite']:.3f}" if k in ph else "")]
            for k in names]
    band, pt, comp = med["band"][0], med["pt"][0], med["composite"][0]
    parts = [markdown_table(["Blunt Fin 512 x 512", "seconds (median)", "CPU s (child, median)", "peak (MB)",
                             "project / sort / composite (s)"], rows),
             f"MIR total {band:.3f} s = {band / pt:.2f} x PT ({'met' if band <= 5 * pt else 'MISSED'}: <= 5 x); "
             f"host path {med['host'][0]:.3f} s ({med['host'][0] / band:.2f} x the banded); composite "
             f"{comp:.3f} s = {comp / band:.2f} x the full render ({'met' if comp <= 0.1 * band else 'MISSED'}: "
             f"<= 0.1 x). Seconds are each command's own `--stats` (no interpreter start-up; device set-up "
             f"and kernel builds included), PT's its Render(); {repeats} interleaved repeats. Machine: {machine()}."]
    if big:
        parts.append(_big(work, big))
    parts.append(SPEED_FINDINGS)
    parts.append(f"`python benchmarks/mir.py --speed --repeats {repeats}" + (f" --big {big}`" if big else "`"))
    return "\n\n".join(parts)


def _big(work: Path, size: int) -> str:
    """The demo mesh of about 8,750 cells at ``size`` and at 512 x 512 with ``--memory 64M``."""
    demo = work / "demo8750.ugm"
    if not demo.exists():
        run_measured(ugview_cmd("generate", "demo", "--cells", "8750", "-o", demo, "--quiet"))
    rows = []
    for s in (512, size):
        cache = work / "big-cache"
        shutil.rmtree(cache, ignore_errors=True)
        st_path = work / f"big-{s}.json"
        peak, cpu = _measured(ugview_cmd("render", demo, "--method", "mir", "--size", f"{s}x{s}", "--memory", "64M",
                                         "--cache", cache, "--stats", st_path, "--quiet", "-o", work / f"big-{s}.png"))
        st = json.loads(st_path.read_text())
        rows.append([f"{s}x{s}", st["segments"], st["seconds"], cpu, peak, st.get("mir_sort"),
                     st["disk_bytes"] / (1 << 20)])
        print(rows[-1], flush=True)
        shutil.rmtree(cache, ignore_errors=True)
    return "\n\n".join([
        markdown_table(["demo mesh (8,820 cells), --memory 64M", "segments", "seconds", "CPU s", "peak (MB)", "sort",
                        "entry (MB)"], rows),
        f"Target: {size} x {size} in <= 30 s with a peak within 64 MB of the 512 x 512 one "
        f"(here {rows[1][4] - rows[0][4]:.0f} MB above it)."])


WINDOW_TITLE = "MIR re-composite at the window's size (issue 13, part 2)"


def _cpu_self() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)  # PoCL's worker threads are this process's
    return r.ru_utime + r.ru_stime


def _window(work: Path, repeats: int) -> str:
    """Blunt Fin x1 and x8 at the window's default size and camera (880 x 720, the view an edit
    re-composites): the MIR entry rendered once, then :meth:`MirView.composite` from resident
    records (the window's path) with the default and the viridis transfer function in turn."""
    import numpy as np

    from viewer.app.interaction import default_camera
    from viewer.io.ugn import UgnReader
    from viewer.model import TransferFunction
    from viewer.render.mir import MirView

    rows = []
    for level in ("x1", "x8"):
        ugm, ugn = WORK / f"bluntfin-{level}.ugm", work / f"bluntfin-{level}.ugn"
        if not ugm.exists():
            print(f"skip {level}: {ugm} missing (benchmarks/preprocess.py makes it)")
            continue
        if not ugn.exists():
            run_measured(ugview_cmd("normalize", ugm, "-o", ugn, "--quiet"))
        with UgnReader(ugn) as r:
            bounds, srange = r.meta["bounds"], r.meta["scalar_range"]
        cam, tf = default_camera(bounds), TransferFunction.default(srange, bounds)
        cam.save(work / "window-cam.json")
        tf.save(work / "window-tf.json")
        cache = work / "window-cache"
        shutil.rmtree(cache, ignore_errors=True)
        st_path = work / f"window-{level}.json"
        run_measured(ugview_cmd("render", ugn, "--method", "mir", "--size", "880x720", "--camera",
                                work / "window-cam.json", "--tf", work / "window-tf.json", "--cache", cache,
                                "--stats", st_path, "--quiet", "-o", work / f"window-{level}.png"))
        st = json.loads(st_path.read_text())
        tfs = [tf, tf.with_colormap("Viridis")]
        with MirView(st["cache_entry"]) as v:
            v.composite(tfs[1])
            v.composite(tfs[0])  # from the second composite on the records are resident
            walls, cpus = [], []
            for i in range(repeats):
                t, c = time.perf_counter(), _cpu_self()
                img = v.composite(tfs[(i + 1) % 2])  # never the function of the call before (no-op edit)
                walls.append(time.perf_counter() - t)
                cpus.append(_cpu_self() - c)
            resident = v._resident is not None
        assert img is not None and np.isfinite(img).all()
        rows.append([f"Blunt Fin {level}", st["segments"], "yes" if resident else "no (streamed)",
                     statistics.median(walls) * 1000, min(walls) * 1000, statistics.median(cpus) * 1000])
        print(rows[-1], flush=True)
        shutil.rmtree(cache, ignore_errors=True)
    return "\n\n".join([
        markdown_table(["880 x 720, the window's camera", "segments", "resident", "composite (ms, median)",
                        "composite (ms, min)", "CPU ms (median, PoCL threads included)"], rows),
        f"`MirView.composite` alone (no display conversion, no window), {repeats} calls alternating the "
        f"default and the viridis transfer function, after two that make the records resident. Machine: "
        f"{machine()}.",
        f"`python benchmarks/mir.py --window --repeats {repeats}`"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="512,1024,2048")
    ap.add_argument("--vtk-sizes", default="512")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--no-write", action="store_true", help="print the section instead of writing results.md")
    ap.add_argument("--scaling", type=int, default=0, metavar="K",
                    help="instead: Blunt Fin x1 .. x8^K memory scaling (2 = up to x64)")
    ap.add_argument("--scaling-size", type=int, default=1024)
    ap.add_argument("--work", type=Path, default=WORK / "mir", help="scratch folder (default benchmarks/_work/mir)")
    ap.add_argument("--speed", action="store_true",
                    help="instead: issue 12 part 6 (Blunt Fin 512: banded vs host path, composite, PT)")
    ap.add_argument("--repeats", type=int, default=4, help="--speed: interleaved repeats (--window: composites)")
    ap.add_argument("--window", action="store_true",
                    help="instead: issue 13 part 2, Blunt Fin x1 and x8 re-composited at 880 x 720 (resident)")
    ap.add_argument("--big", type=int, default=0, metavar="SIZE",
                    help="--speed: also the demo mesh at SIZE x SIZE (8192: about 14 GB of cache entry)")
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    if args.window:
        body = _window(work, max(args.repeats, 3))
        print(body) if args.no_write else write_section(WINDOW_TITLE, body)
        return 0
    if args.speed:
        body = _speed(work, args.repeats, args.big)
        print(body) if args.no_write else write_section(SPEED_TITLE, body)
        return 0
    if args.scaling:
        body = _scaling(work, args.scaling, args.scaling_size)
        print(body) if args.no_write else write_section("MIR memory scaling", body)
        return 0
    sizes = [int(s) for s in args.sizes.split(",") if s]
    vtk_sizes = {int(s) for s in args.vtk_sizes.split(",") if s}
    table, peers = [], []
    device = "?"
    for name in args.sets.split(","):
        if not (DATA / SETS[name]).exists():
            print(f"skip {name}: {DATA / SETS[name]} missing")
            continue
        ugm, ugn = _prepare(name, work)
        cam, tf, bounds, srange = _view(ugn)
        tf2 = tf.with_colormap("Viridis")
        for size in sizes:
            st, peak, png = _render(ugn, size, work, cam, tf)
            device = st["device"]
            streamed, resident = _recomposite(st["cache_entry"], tf2)
            ph = st["phases"]
            table.append([name, f"{size}x{size}", st["segments"], ph["project"], ph["sort"], ph["composite"],
                          st["seconds"], streamed, resident, peak, st["disk_bytes"] / (1 << 20)])
            print(table[-1], flush=True)
            if size in vtk_sizes:
                for row in _peers(ugm, png, size, cam, tf):
                    peers.append([name, f"{size}x{size}", *row])
                    print(peers[-1], flush=True)
            Path(st["cache_entry"]).unlink(missing_ok=True)
    body = "\n\n".join([
        markdown_table(["data set", "image", "segments", "project (s)", "sort (s)", "composite (s)", "total (s)",
                        "re-composite streamed (s)", "re-composite resident (s)", "peak (MB)", "entry (MB)"], table),
        f"MIR, `--memory 64M`, OpenCL device: {device}. Camera: the default framing, azimuth 30, elevation 20; "
        "transfer function: the default (cool to warm, opacity ramp, unit distance = diagonal / 10); "
        "re-composite with viridis. Total = the render's own `seconds` (no interpreter start-up). "
        f"Targets on 2 cores: Blunt Fin 512 x 512 total <= 2 s, re-composite <= 0.1 s. Machine: {machine()}.",
        "Peers, same camera and transfer function (first `Render()`, setup included), PSNR of their 8-bit "
        "image against ugview's:",
        markdown_table(["data set", "image", "VTK mapper", "seconds", "PSNR vs ugview (dB)"], peers) if peers
        else "(no VTK runs)",
        FINDINGS,
        "`python benchmarks/mir.py --sizes " + args.sizes + " --vtk-sizes " + args.vtk_sizes + "`",
    ])
    if args.no_write:
        print(body)
    else:
        write_section(TITLE, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
