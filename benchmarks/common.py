"""Helpers shared by the benchmark scripts: measured child runs, medians, tables, results.md sections."""

from __future__ import annotations

import os
import platform
import re
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results.md"
WORK = ROOT / "benchmarks" / "_work"

# Runs the command as its own child and prints that child's peak RSS (KiB on Linux). One wrapper per
# measurement, because RUSAGE_CHILDREN keeps the maximum over every child a process has waited for.
_WRAPPER = ("import resource, subprocess, sys, time\n"
            "t = time.perf_counter()\n"
            "r = subprocess.run(sys.argv[1:])\n"
            "t = time.perf_counter() - t\n"
            "print('UGBENCH', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode, t)\n")


@dataclass
class Measurement:
    seconds: float
    peak_bytes: int
    returncode: int

    @property
    def peak_mb(self) -> float:
        return self.peak_bytes / (1 << 20)


def run_measured(cmd: Sequence[str], cwd: str | Path | None = None, check: bool = True) -> Measurement:
    """Run ``cmd`` in a child process; its wall time and peak RSS (ru_maxrss of that child alone)."""
    out = subprocess.run([sys.executable, "-c", _WRAPPER, *map(str, cmd)], cwd=cwd, capture_output=True,
                         text=True)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("UGBENCH")][-1].split()
    m = Measurement(float(line[3]), int(line[1]) * 1024, int(line[2]))
    if check and m.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({m.returncode}): {out.stderr.strip()[-2000:]}")
    return m


def ugview_cmd(*args: Any) -> list[str]:
    """The ugview command line, run with this interpreter."""
    return [sys.executable, "-m", "viewer.cli", *map(str, args)]


def median_of(fn: Callable[[], Measurement], repeats: int) -> Measurement:
    """Median time (and the largest peak) of ``repeats`` runs."""
    runs = [fn() for _ in range(max(1, repeats))]
    return Measurement(statistics.median(r.seconds for r in runs), max(r.peak_bytes for r in runs),
                       max(r.returncode for r in runs))


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t = time.perf_counter()
    value = fn()
    return time.perf_counter() - t, value


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table; numbers right-aligned."""
    cells = [[_fmt(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    text = [bool(rows) and isinstance(rows[0][i], str) for i in range(len(headers))]  # text left, numbers right
    head = "| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |"
    rule = "|" + "|".join(("-" * (w + 2)) if t else ("-" * (w + 1) + ":") for w, t in zip(widths, text, strict=True)) + "|"
    body = ["| " + " | ".join(c.ljust(w) if t else c.rjust(w) for c, w, t in zip(r, widths, text, strict=True)) + " |"
            for r in cells]
    return "\n".join([head, rule, *body])


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return "n/a" if v is None else str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return f"{v:,.2f}"
    return str(v)


def machine() -> str:
    """One line describing where the numbers were taken."""
    import numpy

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, "
            f"NumPy {numpy.__version__}, {time.strftime('%Y-%m-%d')}")


def write_section(title: str, body: str, path: Path = RESULTS) -> None:
    """Replace (or append) the ``## title`` section of results.md, keeping the other sections."""
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    section = f"## {title}\n\n{body.strip()}\n"
    pattern = re.compile(rf"^## {re.escape(title)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section + "\n", text).rstrip() + "\n"
    else:
        text = text.rstrip() + "\n\n" + section
    path.write_text(text)
