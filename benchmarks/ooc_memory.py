"""Out-of-core peak memory against the mesh size (issue 12 part 4): Blunt Fin x64 and x512 at 256M.

``python benchmarks/ooc_memory.py [--memory 256M] [--size 1024]`` renders, each in a child
``ugview render X.ugc --method ooc`` (the camera and transfer function of benchmarks/render_speed.py),
Blunt Fin x64 (``benchmarks/_work/zsweep/bluntfin-x64.ugc``, made by render_speed.py) and x512
(``benchmarks/_work/bluntfin512.ugc``: ``ugview metacells benchmarks/_work/bluntfin512.ugm -o
benchmarks/_work/bluntfin512.ugc --memory 64M``, about 6 minutes on a quiet machine; the .ugm from
``benchmarks/preprocess.py --x512``) and reports each child's peak RSS (``os.wait4``), render
seconds, metacells read and the largest pool, and x512's peak above x64's. Target: within 32 MB.
About 1 minute on a quiet 2-core machine once the inputs exist.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import WORK, machine, markdown_table, ugview_cmd  # noqa: E402

Z = WORK / "zsweep"
INPUTS = {"Blunt Fin x64": Z / "bluntfin-x64.ugc", "Blunt Fin x512": WORK / "bluntfin512.ugc"}
TARGET_MB = 32


def child(ugc: Path, memory: str, size: int, tmp: Path) -> dict:
    import subprocess

    st = tmp / "st.json"
    cmd = ugview_cmd("render", ugc, "--method", "ooc", "--size", f"{size}x{size}", "--memory", memory,
                     "--camera", Z / "speed-cam.json", "--tf", Z / "speed-tf.json", "--stats", st, "--quiet",
                     "-o", tmp / "out.png")
    t = time.perf_counter()
    proc = subprocess.Popen(cmd)
    _, status, ru = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status):
        raise SystemExit(f"failed: {' '.join(map(str, cmd))}")
    s = json.loads(st.read_text())
    return {"wall": time.perf_counter() - t, "seconds": s["seconds"], "cpu": ru.ru_utime + ru.ru_stime,
            "peak_mb": ru.ru_maxrss / 1024, "reads": f"{s['metacells_read']} / {s['metacells_total']}",
            "pool_mb": s.get("max_pool_bytes", 0) / (1 << 20)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--memory", default="256M")
    ap.add_argument("--size", type=int, default=1024)
    args = ap.parse_args()
    missing = [str(p) for p in [*INPUTS.values(), Z / "speed-cam.json"] if not p.exists()]
    if missing:
        print("missing (see the docstring): " + ", ".join(missing), file=sys.stderr)
        return 1
    rows, peaks = [], []
    with tempfile.TemporaryDirectory(dir=WORK) as d:
        for name, ugc in INPUTS.items():
            r = child(ugc, args.memory, args.size, Path(d))
            print(name, {k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()}, flush=True)
            peaks.append(r["peak_mb"])
            rows.append([name, r["seconds"], r["cpu"], r["peak_mb"], r["reads"], r["pool_mb"]])
    print(markdown_table([f"render {args.size}x{args.size}, --memory {args.memory}", "render (s)", "CPU (s)",
                          "peak RSS (MB)", "metacells read", "largest pool (MB)"], rows))
    over = peaks[1] - peaks[0]
    print(f"\nx512's peak {over:+.0f} MB against x64's ({'met' if over <= TARGET_MB else 'MISSED'}: within "
          f"{TARGET_MB} MB); machine: {machine()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
