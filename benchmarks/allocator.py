"""The glibc mmap threshold per method (issue 12 part 4): MIR's system time and out of core's peak.

``python benchmarks/allocator.py [--repeats 3]`` runs, as child processes, ``ugview render`` of
Blunt Fin (x1, benchmarks/_work/zsweep) at 1024 x 1024 with ``--memory 64M``:

* ``--method mir`` (a fresh cache each time) with the threshold the CLI now gives MIR (64 MiB,
  ``viewer.render.ooc.MIR_MMAP_THRESHOLD``) and with the 1 MiB that every render had before;
* ``--method ooc`` of Blunt Fin x64 (its ``.ugc``) with its 1 MiB (unchanged) and, to show why it
  keeps it, with 64 MiB;

each child's user and system seconds and peak RSS (its own rusage, ``os.wait4``); medians of
``--repeats``, interleaved. The "before" setting is forced by calling ``limit_allocator_slack`` (once per process)
with the other method before ``viewer.cli.main`` runs. About 3 minutes on a quiet 2-core machine
(x64's ooc renders are most of it; ``--skip-ooc`` leaves them out).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import WORK, machine, markdown_table  # noqa: E402

Z = WORK / "zsweep"
CHILD = ("import sys; from viewer.render.ooc import limit_allocator_slack; limit_allocator_slack({as_!r}); "
         "import viewer.cli; sys.exit(viewer.cli.main(sys.argv[1:]))")


def child(src: Path, method: str, as_: str, tmp: Path) -> tuple[float, float, float, float]:
    """(wall, user, sys seconds, peak MB) of one render whose allocator is set as for ``as_``."""
    argv = ["render", str(src), "--method", method, "--size", "1024x1024", "--memory", "64M",
            "--camera", str(Z / "speed-cam.json"), "--tf", str(Z / "speed-tf.json"), "--quiet",
            "--cache", str(tmp / f"cache-{time.monotonic_ns()}"), "-o", str(tmp / "out.png")]
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(as_=as_)] + argv)
    _, status, ru = os.wait4(proc.pid, 0)  # this child's own rusage (RUSAGE_CHILDREN's peak is a running max)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"render failed ({proc.returncode}): {' '.join(argv)}")
    return time.perf_counter() - t, ru.ru_utime, ru.ru_stime, ru.ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-ooc", action="store_true", help="MIR only")
    args = ap.parse_args()
    x1, x64 = Z / "bluntfin-x1.ugm", Z / "bluntfin-x64.ugc"
    for p in (x1, x64, Z / "speed-cam.json"):
        if not p.exists():
            print(f"{p} missing: run benchmarks/render_speed.py once first", file=sys.stderr)
            return 1
    cases = [("Blunt Fin x1 mir", x1, "mir", "mir", "64 MiB (now)"), ("Blunt Fin x1 mir", x1, "mir", "ooc", "1 MiB (before)")]
    if not args.skip_ooc:
        cases += [("Blunt Fin x64 ooc", x64, "ooc", "ooc", "1 MiB (now, as before)"),
                  ("Blunt Fin x64 ooc", x64, "ooc", "mir", "64 MiB (not used)")]
    got: dict[int, list] = {i: [] for i in range(len(cases))}
    with tempfile.TemporaryDirectory(dir=WORK) as tmp:
        for _ in range(args.repeats):
            for i, (_, src, method, as_, _) in enumerate(cases):
                got[i].append(child(src, method, as_, Path(tmp)))
                print(cases[i][0], cases[i][4], [round(v, 2) for v in got[i][-1]], flush=True)
    rows = []
    for i, (name, _, _, _, label) in enumerate(cases):
        med = [statistics.median(r[j] for r in got[i]) for j in range(4)]
        rows.append([name, label, *med])
    print(markdown_table(["render (1024 x 1024, 64M)", "mmap threshold", "wall (s)", "user (s)", "sys (s)",
                          "peak (MB)"], rows))
    print(f"\nmedians of {args.repeats}, interleaved; machine: {machine()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
