"""Preprocessing benchmark: the paper's Table 1 columns for Blunt Fin, Combustion Chamber and the
subdivided Blunt Fin series (x8, x64 and, with ``--x512``, x512), plus subdivide / normalize /
metacells seconds, the metacell build rate, file sizes and each command's peak memory.

Usage: ``python benchmarks/preprocess.py [--quick] [--x512] [--memory 64M] [--repeats 1]
[--metacells-only] [--no-write]``. Meshes are made under ``benchmarks/_work/`` (never committed)
and kept for the next run; ``--quick`` skips Blunt Fin x64 (12 M cells); ``--x512`` adds Blunt Fin
x512 (96 M cells: its .ugm is about 3.3 GB, its .ugn 6.1 GB, its .ugc 1.6 GB; on a quiet
2-core machine expect several minutes per command, see the notes it writes). Each command runs as
its own child process; its peak RSS is that child's ``ru_maxrss``.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import (  # noqa: E402
    DATA,
    WORK,
    Measurement,
    machine,
    markdown_table,
    median_of,
    run_measured,
    ugview_cmd,
    write_section,
)

HEADERS = ["data set", "vertices", "cells", ".ugm (MB)", "subdivide (s)", "normalize (s)", "normalize CPU (s)",
           "normalized (MB)", "metacells (s)", "metacells CPU (s)", "M cells/s", "metacells", "index (KB)",
           "metacell data (MB)", "peak normalize (MB)", "peak metacells (MB)"]
TARGET_RATE = 0.5  # M cells/s on 2 cores within --memory 64M (issue 12 part 3)


def _meshes(work: Path, quick: bool, x512: bool, memory: str) -> list[tuple[str, Path, float | None]]:
    """Import the NASA grids and subdivide Blunt Fin level by level (cached in the work folder);
    ``(name, .ugm, seconds of the subdivide that made it or None)``."""
    out: list[tuple[str, Path, float | None]] = []
    for name, grid in (("Blunt Fin", "bluntfinxyz.bin"), ("Combustion Chamber", "combxyz.bin")):
        ugm = work / (grid.replace("xyz.bin", "") + ".ugm")
        if not ugm.exists():
            run_measured(ugview_cmd("import", DATA / grid, "-o", ugm, "--quiet"))
        out.append((name, ugm, None))
    levels = [("Blunt Fin x8", "bluntfin8.ugm")] + ([] if quick else [("Blunt Fin x64", "bluntfin64.ugm")])
    if x512 and not quick:
        levels.append(("Blunt Fin x512", "bluntfin512.ugm"))
    src = work / "bluntfin.ugm"
    for name, file in levels:
        ugm = work / file
        seconds = None
        if not ugm.exists():
            m = run_measured(ugview_cmd("generate", "subdivide", src, "--levels", 1, "-o", ugm,
                                        "--memory", memory, "--quiet"))
            seconds = m.seconds
            print(f"  made {name}: {m.seconds:.1f} s, peak {m.peak_mb:.0f} MB", flush=True)
        out.append((name, ugm, seconds))
        src = ugm
    return out


def _with_cpu(cmd: list[str], repeats: int) -> tuple[Measurement, float]:
    """Median wall time (largest peak) of ``repeats`` runs and their median CPU seconds (user + sys
    of the child and its children: the steady figure on a shared machine)."""
    cpus: list[float] = []

    def one() -> Measurement:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        m = run_measured(cmd)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
        return m

    m = median_of(one, repeats)
    return m, statistics.median(cpus)


def _row(name: str, ugm: Path, sub_s: float | None, memory: str, repeats: int, metacells_only: bool) -> list:
    from viewer.io.ugc import describe as ugc_describe
    from viewer.io.ugm import UgmReader

    ugn, ugc = ugm.with_suffix(".ugn"), ugm.with_suffix(".ugc")
    norm, norm_cpu = None, 0.0
    if not metacells_only:
        norm, norm_cpu = _with_cpu(ugview_cmd("normalize", ugm, "-o", ugn, "--memory", memory, "--quiet"), repeats)
    meta, meta_cpu = _with_cpu(ugview_cmd("metacells", ugm, "-o", ugc, "--memory", memory, "--quiet"), repeats)
    with UgmReader(ugm) as r:
        nv, nc = r.n_points, r.n_cells
    d = ugc_describe(ugc, verify=False)
    row = [name, nv, nc, ugm.stat().st_size / (1 << 20), sub_s if sub_s is not None else "-",
           norm.seconds if norm else "-", norm_cpu if norm else "-", ugn.stat().st_size / (1 << 20) if norm else "-",
           meta.seconds, meta_cpu, nc / meta.seconds / 1e6, d["metacells"], d["index_bytes"] / 1024, d["data_bytes"] / (1 << 20),
           norm.peak_mb if norm else "-", meta.peak_mb]
    if norm:
        ugn.unlink()
    ugc.unlink()
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip Blunt Fin x64 (and x512)")
    ap.add_argument("--x512", action="store_true", help="add Blunt Fin x512 (96 M cells; long, takes the CPU)")
    ap.add_argument("--memory", default="64M", help="budget given to every command (default 64M)")
    ap.add_argument("--repeats", type=int, default=1, help="median of this many runs (default 1)")
    ap.add_argument("--metacells-only", action="store_true", help="time the metacell builds alone")
    ap.add_argument("--no-write", action="store_true", help="print only, leave results.md alone")
    args = ap.parse_args()
    if not (DATA / "bluntfinxyz.bin").exists():
        print(f"NASA data not found in {DATA}", file=sys.stderr)
        return 1
    WORK.mkdir(parents=True, exist_ok=True)
    baseline = run_measured([sys.executable, "-c", "import viewer.cli, viewer.preprocess.metacells"])
    rows = []
    for name, ugm, sub_s in _meshes(WORK, args.quick, args.x512, args.memory):
        rows.append(_row(name, ugm, sub_s, args.memory, args.repeats, args.metacells_only))
        r = dict(zip(HEADERS, rows[-1], strict=True))
        norm = "" if args.metacells_only else \
            f"normalize {r['normalize (s)']:.1f} s (CPU {r['normalize CPU (s)']:.1f} s), "
        print(f"  {name}: {norm}metacells {r['metacells (s)']:.1f} s (CPU {r['metacells CPU (s)']:.1f} s, "
              f"{r['M cells/s']:.2f} M cells/s), peak {r['peak metacells (MB)']:.0f} MB", flush=True)
    table = markdown_table(HEADERS, rows)
    print(table)
    peaks = [r[HEADERS.index("peak metacells (MB)")] for r in rows]
    notes = (f"Budget `--memory {args.memory}` for every command; median of {args.repeats} run(s); peak = "
             f"each command's own ru_maxrss (the interpreter with NumPy and ugview imported alone is "
             f"{baseline.peak_mb:.0f} MB); CPU = user + sys seconds of the command (the steady figure on a "
             f"shared machine); metacell peaks {min(peaks):.0f}-{max(peaks):.0f} MB from x1 to the "
             f"largest mesh. Target: metacells at {TARGET_RATE} M cells/s or more on 2 cores (issue 12). "
             f".ugc version 2: every field and step, uint16 local ids, stored ready for the renderer. "
             f"Subdivide (s): the `generate subdivide --levels 1` that made the mesh from the row above "
             f"(- : made by an earlier run). Metacells of at most 4096 owned vertices. Cells are after "
             f"validation (Blunt Fin loses 77 zero-volume cells of 187,395). The paper's SPX figures are "
             f"not in this repository, so they are not tabulated beside these. Machine: {machine()}.\n\n"
             f"`python benchmarks/preprocess.py`" + (" --quick" if args.quick else "")
             + (" --x512" if args.x512 else "") + (" --metacells-only" if args.metacells_only else ""))
    if not args.no_write:
        write_section("Preprocessing (Table 1)", f"{table}\n\n{notes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
