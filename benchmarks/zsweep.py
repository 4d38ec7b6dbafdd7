"""ZSweep benchmark: the paper's Tables 3 and 4 (in-core and out-of-core ZSweep) beside VTK's mappers.

For Blunt Fin x1, x8, x64 (1:8 subdivisions, built once into benchmarks/_work/zsweep) and each
image size, a child ``ugview render --method zsweep`` (the .ugm, in core) and ``--method ooc``
(the .ugc metacells, ``--memory 64M``) reports its own ``seconds`` (``--stats``: the render,
not the interpreter start-up nor, in core, reading the mesh) and the wrapper measures the
child's peak RSS. VTK's three mappers render Blunt Fin x1 with the same camera and transfer
function in the same run (benchmarks/vtk_peers.py); PSNR is against ugview's 8-bit PNG.

``python benchmarks/zsweep.py [--sets x1,x8,x64] [--sizes 512,1024,2048] [--skip x64:2048,...]
[--vtk-sizes 512]`` writes the "ZSweep (Tables 3 and 4)" section of benchmarks/results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import DATA, WORK, machine, markdown_table, run_measured, ugview_cmd, write_section  # noqa: E402

TITLE = "ZSweep (Tables 3 and 4)"
LEVELS = {"x1": 0, "x8": 1, "x64": 2}
OOC_MEMORY = "64M"
INCORE_MEMORY = "2G"  # in core the mesh is resident anyway; the budget only bounds the pending lists

FINDINGS = """\
**Profile** (Blunt Fin 512 x 512 in core, OpenCL event times of each kernel plus cProfile of the
Python side; about 6.6 M segments): kernel 1 (intersection) ~55 %, kernel 2 (sort and composite)
~40 %, everything on the host (eye transform, sweep order, tile binning, packing, the Python loop
over ~300 batches, launches of 20-100 us each) under 10 %; the main thread spends ~80 % of the
render blocked in the per-batch flag read, i.e. waiting for the kernels. Kernel 2 is bound by the
exact segment integral (`ug_segment`: table walk over the 33 breakpoints of the default transfer
function, double-precision Psi per piece), the same cost MIR's composite pays for the same
segments (0.7-0.85 s, MIR section); a float Psi was tried and was not faster on PoCL. Findings that
changed the code: (1) PoCL builds a kernel variant per work-group size, so letting it pick the local
size per launch cost ~0.15 s a new batch size (10x slower renders): launches use a fixed local size
of 64; (2) one big boundary cell looping over thousands of pixels serialized a batch on one core:
cells are split into work items of 8 rows, and each row tests only the span of the projected
hull; (3) batches sized by doubling overflowed in 45 of 137 batches: kernel 2 now reports the
fullest pixel's new and kept counts and the next batch is sized to fit (7 retries);
(4) NumPy reductions along short rows (`min(axis=1)` of (m, 4), `argsort(axis=1)`) dominated the
per-metacell preparation: column-wise reductions and a 5-comparator sorting network cut it from
12.6 to ~5 ms a metacell (x64); (5) kernel 2 sorts only the new segments and merges them with the
kept ones (5 % at x8). **Depth of the pending lists**: Blunt Fin's boundary-layer cells are long
and thin, so a cell's front-most vertex is often far in front of where a ray enters it and many
segments stay pending: the per-pixel capacity grows from 64 to 128 (x1), 256 (x8) and 512 (x64),
i.e. 32 MB of lists for a 64 x 64 tile at x64. ZSweep's premise of short lists does not hold for
such grids; no segment is dropped, but the lists and the pool of loaded, unswept cells (27 MB at
x64) take most of a 64 MB budget. **Out of core**: per-view preparation of a metacell (eye
coordinates, ownership of the front-most vertex, tile ranges) runs on the prefetch threads; with
64 MB at x64 the cache holds few metacells besides the lists and the pool, so metacells are read
5.7 times on average (2,907 reads, 1.6 GB) and the main thread waits 17 s for them; with 256 MB
they are read 1.3 times and out of core is as fast as in core. Peak RSS out of core: 115 MB (x1),
168 MB (x8), 214 MB (x64) at `--memory 64M`, against ~105 MB for the interpreter with PoCL loaded:
at x64 that is about 45 MB over the budget (the grown lists while being re-laid, the upload
buffers and allocator slack are not all accounted). After this run, `render_ooc` fixes glibc's
mmap threshold at 1 MiB and its heaps at 2 (`limit_allocator_slack`): x64 at 1024 x 1024 then
peaked at 184 MB (CPU 59.7 s, same metacell reads), about 15 MB over budget plus baseline. In core
x64 takes 2.3 GB. The targets against
VTK are missed: in-core ZSweep is 14x faster than vtkUnstructuredGridVolumeZSweepMapper (26 s here)
but 3.5x slower than vtkProjectedTetrahedraMapper (0.53 s, approximate: 41.5 dB against our exact
image); reaching them needs a cheaper exact integral (a Psi table) or fewer pending segments, not
less host overhead. Not run for time: x8 at 2048 and x64 at 512 and 2048."""


def prepare(work: Path, level: str) -> tuple[Path, Path]:
    """The .ugm and .ugc of Blunt Fin at this subdivision level (built once)."""
    ugm, ugc = work / f"bluntfin-{level}.ugm", work / f"bluntfin-{level}.ugc"
    if not ugm.exists():
        base = work / "bluntfin-x1.ugm"
        if not base.exists():
            run_measured(ugview_cmd("import", DATA / "bluntfinxyz.bin", "-o", base, "--quiet"))
        if LEVELS[level]:
            from viewer.preprocess.subdivide import subdivide

            subdivide(base, LEVELS[level], ugm, memory=256 << 20, progress=False)
    if not ugc.exists():
        from viewer.preprocess.metacells import build_metacells

        build_metacells(ugm, ugc, memory=256 << 20, progress=False)
    return ugm, ugc


def view(ugc: Path):
    from viewer.io.ugc import MetacellFile
    from viewer.model import Camera, TransferFunction

    with MetacellFile(ugc) as f:
        bounds, srange = f.meta["bounds"], f.meta["scalar_range"]
    cam = Camera.reset_to(bounds).azimuth(30).elevation(20).orthogonalize_view_up()
    return cam, TransferFunction.default(srange, bounds)


def render(method: str, src: Path, size: int, work: Path, tag: str, memory: str | None = None
           ) -> tuple[dict, float, Path]:
    st, png = work / f"{tag}-{method}-{size}-{memory}.json", work / f"{tag}-{method}-{size}-{memory}.png"
    memory = memory or (OOC_MEMORY if method == "ooc" else INCORE_MEMORY)
    m = run_measured(ugview_cmd("render", src, "--method", method, "--size", f"{size}x{size}", "--camera",
                                work / "cam.json", "--tf", work / "tf.json", "--memory", memory, "--stats", st,
                                "--quiet", "-o", png))
    return json.loads(st.read_text()), m.peak_mb, png


def peers(ugm: Path, png: Path, size: int, cam, tf, repeats: int = 1) -> list[list]:
    from vtk_peers import MAPPERS, psnr, render_vtk, to_vtk_grid

    from viewer.io import load
    from viewer.render.image import read_png

    ours = read_png(png)[..., :3]
    grid = to_vtk_grid(load(ugm))
    rows = []
    for kind in ("projected", "zsweep", "raycast"):
        times = []
        for _ in range(repeats):  # each a fresh mapper and window, timed by its first Render()
            img, seconds = render_vtk(grid, cam, tf, size, size, kind)
            times.append(seconds)
        rows.append([MAPPERS[kind], f"{size}x{size}", statistics.median(times), psnr(img, ours)])
        print(rows[-1], flush=True)
    return rows


def targets(table: list[list], peer_rows: list[list]) -> list[str]:
    """The issue's speed targets, each with what was measured."""
    def sec(level: str, size: int, method: str) -> float | None:
        for r in table:
            if r[0] == f"Blunt Fin {level}" and r[2] == f"{size}x{size}" and r[3] == method:
                return r[4]
        return None

    out = []
    zs = sec("x1", 512, "zsweep")
    vt = {r[0]: r[2] for r in peer_rows if r[1] == "512x512"}
    if zs is not None and vt:
        pt, vz = vt.get("vtkProjectedTetrahedraMapper"), vt.get("vtkUnstructuredGridVolumeZSweepMapper")
        out.append(f"in-core ZSweep, Blunt Fin 512x512: {zs:.2f} s vs vtkProjectedTetrahedraMapper {pt:.2f} s "
                   f"({'met' if zs <= pt else 'MISSED'}: at least as fast); vs vtkUnstructuredGridVolumeZSweepMapper "
                   f"{vz:.2f} s = {vz / zs:.1f}x ({'met' if vz / zs >= 50 else 'MISSED'}: >= 50x)")
    for size in (512, 1024, 2048):
        a, b = sec("x1", size, "zsweep"), sec("x1", size, "ooc")
        if a is not None and b is not None:
            out.append(f"out of core within 2x of in core, Blunt Fin {size}x{size}: {b:.2f} s vs {a:.2f} s = "
                       f"{b / a:.2f}x ({'met' if b <= 2 * a else 'MISSED'})")
    for label in ("ooc", "ooc 256M"):
        x64 = sec("x64", 1024, label)
        if x64 is not None:
            out.append(f"Blunt Fin x64 at 1024x1024 out of core ({label}): {x64:.1f} s "
                       f"({'met' if x64 <= 60 else 'MISSED'}: <= 60 s)")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="x1,x8,x64")
    ap.add_argument("--sizes", default="512,1024,2048")
    ap.add_argument("--methods", default="zsweep,ooc")
    ap.add_argument("--skip", default="", help="level:size pairs not to run, e.g. x64:2048")
    ap.add_argument("--vtk-sizes", default="512")
    ap.add_argument("--extra-ooc", default="x64:1024:256M",
                    help="level:size:memory runs of ooc with another budget, comma-separated")
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of each x1 render and each VTK mapper (the median is reported)")
    ap.add_argument("--no-write", action="store_true", help="print the section instead of writing results.md")
    args = ap.parse_args()
    if not (DATA / "bluntfinxyz.bin").exists():
        print(f"Blunt Fin not found in {DATA}")
        return 1
    work = WORK / "zsweep"
    work.mkdir(parents=True, exist_ok=True)
    skip = {s for s in args.skip.split(",") if s}
    table, peer_rows, device = [], [], "?"
    t_run = time.time()
    load0 = os.getloadavg()[0]
    for level in args.sets.split(","):
        ugm, ugc = prepare(work, level)
        cam, tf = view(ugc)
        cam.save(work / "cam.json")
        tf.save(work / "tf.json")
        for size in [int(s) for s in args.sizes.split(",")]:
            if f"{level}:{size}" in skip:
                continue
            runs = [(m, None) for m in args.methods.split(",")]
            runs += [("ooc", e.split(":")[2]) for e in args.extra_ooc.split(",") if e.startswith(f"{level}:{size}:")]
            for method, memory in runs:
                reps = []
                for _ in range(args.repeats if level == "x1" else 1):
                    reps.append(render(method, ugm if method == "zsweep" else ugc, size, work, level, memory))
                reps.sort(key=lambda r: r[0]["seconds"])
                st, peak, png = reps[len(reps) // 2]  # the median run
                peak = max(r[1] for r in reps)
                device = st["device"]
                row = [f"Blunt Fin {level}", st["cells"], f"{size}x{size}",
                       method + (f" {memory}" if memory else ""), st["seconds"], st["cpu_seconds"],
                       st["us_per_cell"], peak, st["batches"], st["overflow_retries"], st["capacity_growths"],
                       st.get("metacells_read", "-"), st.get("bytes_read", 0) / 2**20 if method == "ooc" else "-",
                       st.get("prefetch_waits_seconds", "-")]
                table.append(row)
                print(row, flush=True)
                if level == "x1" and method == "zsweep" and str(size) in args.vtk_sizes.split(","):
                    peer_rows += peers(ugm, png, size, cam, tf, args.repeats)
    body = "\n\n".join([
        markdown_table(["data set", "cells", "image", "method", "seconds", "CPU s", "us / cell", "peak (MB)",
                        "batches",
                        "overflow retries", "list growths", "metacells read", "MB read", "prefetch waits (s)"],
                       table),
        f"`zsweep` = in core (`--memory {INCORE_MEMORY}`, the mesh read from a .ugm first, not timed); `ooc` = out "
        f"of core from the .ugc metacells (`--memory {OOC_MEMORY}`, 2 prefetch threads). Seconds = the render's own "
        "`seconds`, CPU s its process CPU time (all threads: the OpenCL driver's and the prefetch threads'), "
        "us / cell = seconds per cell; peak = the child's ru_maxrss (the interpreter with NumPy, PyOpenCL and PoCL loaded is "
        "about 100 MB of it). Camera: default framing, azimuth 30, elevation 20; transfer function: the default "
        f"(cool to warm, opacity ramp, unit distance = diagonal / 10). OpenCL device: {device}. "
        f"Machine: {machine()}; wall time of this run {time.time() - t_run:.0f} s; 1-minute load average "
        f"{load0:.1f} at the start and {os.getloadavg()[0]:.1f} at the end (the 2 cores are shared with other "
        "jobs, so wall seconds are pessimistic; CPU s is the steadier measure).",
        f"Blunt Fin x1 rows are the median of {args.repeats} runs (each a fresh process). VTK's mappers in the "
        "same run, same camera and transfer function (first `Render()` of a fresh mapper and window, setup "
        f"included; median of {args.repeats}), PSNR of their 8-bit image against ugview's in-core ZSweep PNG:",
        markdown_table(["VTK mapper", "image", "seconds", "PSNR vs ugview (dB)"], peer_rows) if peer_rows
        else "(no VTK runs)",
        "Targets (2 CPU cores):\n\n" + "\n".join(f"- {t}" for t in targets(table, peer_rows)),
        FINDINGS,
        f"`python benchmarks/zsweep.py --sets {args.sets} --sizes {args.sizes} --repeats {args.repeats}"
        + (f" --skip {args.skip}" if args.skip else "") + "`",
    ])
    if args.no_write:
        print(body)
    else:
        write_section(TITLE, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
