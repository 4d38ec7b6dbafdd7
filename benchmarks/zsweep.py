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
**Profile and what changed** (Blunt Fin 512 x 512 in core, 6.6 M segments; perf on PoCL's kernel
objects, variants of the kernel with parts cut out, cProfile of the host). The first version
(1.1 s) spent 55 % in intersection, 40 % in sort and composite and <10 % on the host, with ~300
host round trips a frame. In order of gain: (1) **PoCL left OpenCL builtins as calls**: `fmin`,
`fmax`, `ceil`, `floor`, `dot`, `clamp`, `length` and our own `inline` helpers were out-of-line
functions (`_cl_fmin` alone was 5 % of kernel 1); `kernels/ugmath.h` has always-inlined versions,
2x on kernel 1. (2) **Scanline rasterization** (`kernels/raster.h`) instead of a 3D ray test of
every pixel of a conservative span (2.0 tests per hit): per row the crossings of the 6 edges, taken
in global vertex order so neighbours compute them bitwise alike (watertight, ties to one side), give
each face's span; a covered pixel costs one division per entry and exit face, and only pixels within
ulps of an edge fall back to the ray test (543 of 6.6 M). (3) **The sweep runs on the device**:
one work-group per tile does its batches itself (intersect, roll back and halve on overflow,
composite, size the next batch), jobs are taken from a counter longest first, so the host waits once
per launch and each core owns whole tiles (no two cores write one pixel's list). (4) **CPU
work-groups of one work item** (`ZS_SERIAL`): no atomics (a locked add per segment was 15 % of the
kernel), and cells of a batch are appended in sweep order, so the per-pixel insertion sort is nearly
linear. (5) In core the kernel **gathers cells by index** from the eye vertices (no host packing),
tile lists come from one expansion and one stable sort, and OpenCL start-up and the kernel build
overlap reading the input. (6) 32-pixel tiles in core on a CPU (5-10 % over 64; 24-48 are within
noise). (7) Host setup: depths sorted by a radix argsort (two stable 16-bit passes, 4x NumPy's
stable float sort) and tile lists from two int32 expansions: 32 -> 20 ms. (8) Session 3 (perf
annotate of the kernel object): a face picked by a computed index into the row's private arrays
kept them on the stack (a store-forwarding stall per row, 10 % of the kernel): the per-face terms are
float4 lanes picked by selects; pending segments are stored (z_back, z_front, ...) so the sort
compares one 64-bit integer; in core the next cells' vertex ids and vertices are prefetched (a cache
miss per cell-tile pair was ~5 %); lists start at 192 segments a pixel; tile lists from one
expansion (16 ms). 20 % less CPU for in-core Blunt Fin 512, 14 % out of core, images bit-identical.
Tried and dropped then: a table of the columns' NDC x, float8 edge crossings per row, a bit-mask face
test, prefetching the next pixel's list, padding the list stride, 48- and 64-pixel tiles, breaking
depth ties by the second vertex (25 % fewer sort moves, but the host's extra sort costs as much).
Before (8), single threaded:
intersection ~0.10 s (of which the cells' setup ~0.03 s: 344 k cell-tile pairs), segment
integral ~0.08 s, pending lists (append, sort, merge) ~0.15 s, host setup ~0.02 s, PNG ~0.01 s;
two cores give 1.7-1.9x on the kernel. Tried and dropped: k-major list
layout (25 % slower), batches capped at 512-8192 cells (slower), 96- and 128-pixel tiles, the
pooled lists in core (no gain measurable), a glibc mmap threshold of 16-256 KiB out of core (up
to 16 MB less peak, up to 2x slower) and one allocation per prepared metacell (slower, no less peak).
**Out of core** a tile is cut into one row strip per core (each strip re-runs the cells' setup), a
tile's last step composites it in the same launch, and the host prepares the next step (or tile)
while the device sweeps; PoCL blocks a buffer write queued behind a running kernel (even on a second
queue), which limits that overlap. At x64 the 64 MB budget holds few metacells beside a tile's
pool of loaded cells (up to 1.3 M cells for the densest tile), so metacells are re-read (see the MB
read column) and the prefetch waits dominate; with 256 MB out of core is close to in core.
**Depth of the pending lists**: Blunt Fin's boundary-layer cells are long and thin, so many segments
stay pending. In core (per-pixel lists) the capacity starts at 192 (it started at 128 before, and
grew to 256 on x8 and 512 on x64; at 128 Blunt Fin x8 at 512 x 512 took ~3,000 batches and ~90
overflow retries, at 192 ~710 and ~11, 15 % less CPU), doubling where one cell overflows. Out of core on CPU drivers, where device buffers are process memory, a strip's lists are one
pool re-laid in place when a pixel's region runs short (`ZS_POOLED`): it follows the mean depth (at
most 83 segments a pixel over a strip of x64) instead of the deepest pixel's, so x64 keeps 8 MB of
lists instead of growing to 32 MB. No segment is ever dropped. **Out-of-core memory** (x64 at 1024,
64 MB): 201 MB peak before this change, now 154-168 MB against a baseline of 108-115 MB (the same
command on a 16 x 16 image, or on Blunt Fin x1): pooled lists (-24 MB, and no old-plus-new copy at a growth), uint16
local vertex ids in prepared metacells and in the tile's pool, a metacell prepared in int32 without
gathering global ids (8.2 -> 3.3 MB of temporaries; the budget had reserved 3.9), and 20 % of the
budget held back for what the C heap keeps beyond the live arrays (~13 MB at the peak, measured from
/proc/self/smaps and tracemalloc). The cache gained the room: x64 reads 1.0 GB instead of 1.6 GB and
takes ~30 s instead of 42 s. In core x64 takes 2.5 GB (by design `auto` picks out of core there)."""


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
            # the repeats interleave the methods, so a busy spell of the shared machine hits all of them
            all_reps: dict[tuple, list] = {r: [] for r in runs}
            for _ in range(args.repeats if level == "x1" else 1):
                for method, memory in runs:
                    all_reps[(method, memory)].append(
                        render(method, ugm if method == "zsweep" else ugc, size, work, level, memory))
            for (method, memory), reps in all_reps.items():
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
        f"Blunt Fin x1 rows are the median of {args.repeats} runs (each a fresh process; the methods' runs "
        "interleaved). VTK's mappers in the "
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
