"""Preprocessing benchmark: the paper's Table 1 columns for Blunt Fin, Combustion Chamber and the
subdivided Blunt Fin series, plus normalize / metacells seconds and peak memory.

Usage: ``python benchmarks/preprocess.py [--quick] [--memory 64M] [--repeats 1]``. Meshes are made
under ``benchmarks/_work/`` (never committed); ``--quick`` skips Blunt Fin x64 (12 M cells).
Each command runs as its own child process; its peak RSS is that child's ``ru_maxrss``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import (  # noqa: E402
    DATA,
    WORK,
    machine,
    markdown_table,
    median_of,
    run_measured,
    ugview_cmd,
    write_section,
)

HEADERS = ["data set", "vertices", "cells", "metacell index (KB)", "metacell data (MB)", "metacells",
           "normalized (MB)", "normalize (s)", "metacells (s)", "peak (MB)"]


def _meshes(work: Path, quick: bool, memory: str) -> list[tuple[str, Path]]:
    """Import the NASA grids and subdivide Blunt Fin (cached in the work folder)."""
    out = []
    for name, grid in (("Blunt Fin", "bluntfinxyz.bin"), ("Combustion Chamber", "combxyz.bin")):
        ugm = work / (grid.replace("xyz.bin", "") + ".ugm")
        if not ugm.exists():
            run_measured(ugview_cmd("import", DATA / grid, "-o", ugm, "--quiet"))
        out.append((name, ugm))
    levels = [("Blunt Fin x8", "bluntfin8.ugm")] + ([] if quick else [("Blunt Fin x64", "bluntfin64.ugm")])
    src = work / "bluntfin.ugm"
    for name, file in levels:
        ugm = work / file
        if not ugm.exists():
            m = run_measured(ugview_cmd("generate", "subdivide", src, "--levels", 1, "-o", ugm,
                                        "--memory", memory, "--quiet"))
            print(f"  made {name}: {m.seconds:.1f} s, peak {m.peak_mb:.0f} MB", flush=True)
        out.append((name, ugm))
        src = ugm
    return out


def _row(name: str, ugm: Path, memory: str, repeats: int) -> list:
    from viewer.io.ugc import describe as ugc_describe
    from viewer.io.ugm import UgmReader

    ugn, ugc = ugm.with_suffix(".ugn"), ugm.with_suffix(".ugc")
    norm = median_of(lambda: run_measured(ugview_cmd("normalize", ugm, "-o", ugn, "--memory", memory,
                                                     "--quiet")), repeats)
    meta = median_of(lambda: run_measured(ugview_cmd("metacells", ugm, "-o", ugc, "--memory", memory,
                                                     "--quiet")), repeats)
    with UgmReader(ugm) as r:
        nv, nc = r.n_points, r.n_cells
    d = ugc_describe(ugc)
    row = [name, nv, nc, d["index_bytes"] / 1024, d["data_bytes"] / (1 << 20), d["metacells"],
           ugn.stat().st_size / (1 << 20), norm.seconds, meta.seconds, max(norm.peak_mb, meta.peak_mb)]
    ugn.unlink()
    ugc.unlink()
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip Blunt Fin x64")
    ap.add_argument("--memory", default="64M", help="budget given to every command (default 64M)")
    ap.add_argument("--repeats", type=int, default=1, help="median of this many runs (default 1)")
    ap.add_argument("--no-write", action="store_true", help="print only, leave results.md alone")
    args = ap.parse_args()
    if not (DATA / "bluntfinxyz.bin").exists():
        print(f"NASA data not found in {DATA}", file=sys.stderr)
        return 1
    WORK.mkdir(parents=True, exist_ok=True)
    baseline = run_measured([sys.executable, "-c", "import viewer.cli, viewer.preprocess.metacells"])
    rows = []
    for name, ugm in _meshes(WORK, args.quick, args.memory):
        rows.append(_row(name, ugm, args.memory, args.repeats))
        print(f"  {name}: done", flush=True)
    table = markdown_table(HEADERS, rows)
    print(table)
    notes = (f"Budget `--memory {args.memory}` for every command; median of {args.repeats} run(s); peak = "
             f"the larger ru_maxrss of the two commands' own processes (the interpreter with NumPy and "
             f"ugview imported alone is {baseline.peak_mb:.0f} MB). Metacells of at most 4096 owned "
             f"vertices. Cells are after validation (Blunt Fin loses 77 zero-volume cells of 187,395). "
             f"Machine: {machine()}.\n\n`python benchmarks/preprocess.py`"
             + (" --quick (x64 skipped)" if args.quick else ""))
    if not args.no_write:
        write_section("Preprocessing (Table 1)", f"{table}\n\n{notes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
