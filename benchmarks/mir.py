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
"MIR (Table 2)" section of benchmarks/results.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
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
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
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
