"""Big images within the memory budget (issue 12 part 6): 4096^2 and 8192^2 with every method.

``python benchmarks/big_image.py [--sizes 512,4096,8192] [--methods zsweep,ooc,mir] [--mir-timeout 240]``
renders, each in a child ``ugview render ... --memory 64M -o out.png`` (the default camera and
transfer function), the demo mesh (``ugview generate demo``, 200,000 cells; made once in
benchmarks/_work/big) and Blunt Fin (x1, 187,318 cells; benchmarks/_work/zsweep, as
benchmarks/zsweep.py makes it), out of core from their ``.ugc`` (built once, not timed), and
reports per render: seconds (wall of the child, and its ``--stats`` render seconds), CPU seconds
(user + system of the child, ``os.wait4``), its peak RSS, and the peak above the same command at
512 x 512. Target: some method at 8192 x 8192 within the budget (peak <= peak at 512^2 + 64 MB)
in at most 30 s. A MIR render over ``--mir-timeout`` seconds (its external sort at 8192^2), or
any other over ``--timeout``, is stopped and reported as such; ``--demo-cells 8750`` gives the
smaller demo mesh of the issue's 8192^2 figures. About 4 minutes on a quiet 2-core machine with MIR left out
(``--methods zsweep,ooc``); MIR at 8192^2 adds its own minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import WORK, machine, markdown_table, ugview_cmd  # noqa: E402

BIG = WORK / "big"
BUDGET = "64M"
TARGET_S, TARGET_MB = 30.0, 64.0


def inputs(demo_cells: int) -> dict[str, tuple[Path, Path]]:
    """Per mesh its .ugm and .ugc (built when missing)."""
    BIG.mkdir(parents=True, exist_ok=True)
    demo = BIG / f"demo-{demo_cells}.ugm"
    if not demo.exists():
        subprocess.run(ugview_cmd("generate", "demo", "--cells", demo_cells, "-o", demo, "--quiet"), check=True)
    fin = WORK / "zsweep" / "bluntfin-x1.ugm"
    if not fin.exists():
        from zsweep import prepare

        prepare(WORK / "zsweep", "x1")
    out = {}
    for name, ugm in (("demo", demo), ("Blunt Fin", fin)):
        ugc = ugm.with_suffix(".ugc")
        if not ugc.exists():
            subprocess.run(ugview_cmd("metacells", ugm, "-o", ugc, "--memory", BUDGET, "--quiet"), check=True)
        out[name] = (ugm, ugc)
    return out


def render(src: Path, method: str, size: int, tmp: Path, timeout: float) -> dict:
    """One child render: wall and render seconds, CPU seconds, peak MB; ``timeout``: stopped."""
    stats = tmp / "stats.json"
    stats.unlink(missing_ok=True)
    cmd = ugview_cmd("render", src, "--method", method, "--size", f"{size}x{size}", "--memory", BUDGET,
                     "--cache", tmp / "cache", "--stats", stats, "--quiet", "-o", tmp / "out.png")
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = t + timeout
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() > deadline:
            os.killpg(proc.pid, signal.SIGTERM)
            os.wait4(proc.pid, 0)
            return {"timeout": True, "seconds": time.perf_counter() - t}
        time.sleep(0.05)
    wall = time.perf_counter() - t
    code = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if code:
        return {"error": err.strip().splitlines()[-1] if err.strip() else f"exit {code}", "seconds": wall}
    st = json.loads(stats.read_text())
    return {"seconds": wall, "render_s": float(st.get("seconds", 0.0)), "cpu_s": ru.ru_utime + ru.ru_stime,
            "peak_mb": ru.ru_maxrss / 1024}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="512,4096,8192", help="image sides (512 first: the reference peak)")
    ap.add_argument("--methods", default="zsweep,ooc,mir")
    ap.add_argument("--meshes", default="demo,Blunt Fin")
    ap.add_argument("--mir-timeout", type=float, default=240.0, help="stop a MIR render after this long (s)")
    ap.add_argument("--timeout", type=float, default=600.0, help="stop any other render after this long (s)")
    ap.add_argument("--demo-cells", type=int, default=200_000, help="the demo mesh's --cells (default 200,000)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args()
    sizes = sorted(int(s) for s in args.sizes.split(","))
    meshes = inputs(args.demo_cells)
    rows, raw = [], []
    with tempfile.TemporaryDirectory(dir=WORK) as d:
        tmp = Path(d)
        for name in args.meshes.split(","):
            ugm, ugc = meshes[name]
            for method in args.methods.split(","):
                src = ugc if method == "ooc" else ugm
                ref = None
                for size in sizes:
                    r = render(src, method, size, tmp, args.mir_timeout if method == "mir" else args.timeout)
                    raw.append({"mesh": name, "method": method, "size": size, **r})
                    print(name, method, size, {k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()},
                          flush=True)
                    if "peak_mb" not in r:
                        rows.append([name, method, f"{size}^2", "stopped" if r.get("timeout") else r["error"],
                                     f"{r['seconds']:.0f}", "-", "-", "-", "-"])
                        continue
                    ref = r["peak_mb"] if ref is None else ref
                    over = r["peak_mb"] - ref
                    met = "yes" if r["seconds"] <= TARGET_S and over <= TARGET_MB else "no"
                    rows.append([name, method, f"{size}^2", r["seconds"], r["render_s"], r["cpu_s"], r["peak_mb"],
                                 over, met if size >= 8192 else "-"])
    table = markdown_table(["mesh", "method", "size", "child (s)", "render (s)", "CPU (s)", "peak (MB)",
                            "above its 512^2 (MB)", "8192^2 target"], rows)
    print(table)
    print(f"\n--memory {BUDGET}; target: 8192^2 in <= {TARGET_S:.0f} s and peak <= peak at 512^2 + "
          f"{TARGET_MB:.0f} MB; machine: {machine()}")
    if args.json:
        args.json.write_text(json.dumps(raw, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
