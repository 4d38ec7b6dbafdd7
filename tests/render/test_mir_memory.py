"""Bounded memory: MIR's peak RSS does not grow with the mesh nor with the image (issue 3, section 7).

Each render runs in a child ``ugview render --method mir`` whose ``--stats`` report its
own peak RSS (``ru_maxrss``). The difference between a small and a large input must
stay below 16 MB plus the budget.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pyopencl")

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BUDGET_MB = 64
SLACK_MB = 16


def _ugview(*argv: str) -> None:
    r = subprocess.run([sys.executable, "-m", "viewer.cli", *argv], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def _peak(mesh: Path, size: str, tmp: Path) -> dict:
    st = tmp / f"{mesh.stem}-{size}.json"
    _ugview("render", str(mesh), "--method", "mir", "--size", size, "--memory", f"{BUDGET_MB}M",
            "--cache", str(tmp / "cache"), "--stats", str(st), "--quiet", "-o", str(tmp / f"{mesh.stem}-{size}.png"))
    return json.loads(st.read_text())


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "bluntfinxyz.bin").exists(), reason="NASA data not present")
def test_blunt_fin_x8_at_1024_stays_within_budget(tmp_path):
    ugm = tmp_path / "bf.ugm"
    _ugview("import", str(DATA / "bluntfinxyz.bin"), "-o", str(ugm), "--quiet")
    x1, x8 = tmp_path / "bf1.ugn", tmp_path / "bf8.ugn"
    _ugview("normalize", str(ugm), "-o", str(x1), "--quiet")
    _ugview("generate", "subdivide", str(ugm), "--levels", "1", "-o", str(x8), "--quiet")
    a = _peak(x1, "1024x1024", tmp_path)
    b = _peak(x8, "1024x1024", tmp_path)
    assert b["segments"] > 1.5 * a["segments"]  # x8 really is a bigger job
    assert b["peak_rss_mb"] - a["peak_rss_mb"] < SLACK_MB + BUDGET_MB, (a["peak_rss_mb"], b["peak_rss_mb"])


@pytest.mark.slow
def test_image_512_vs_4096_stays_within_budget(tmp_path):
    from viewer.io.ugm import write_ugm
    from viewer.preprocess.generate import single_tet

    mesh = tmp_path / "tet.ugm"
    write_ugm(mesh, single_tet())
    a = _peak(mesh, "512x512", tmp_path)
    b = _peak(mesh, "4096x4096", tmp_path)
    assert b["segments"] > 50 * a["segments"]
    assert b["peak_rss_mb"] - a["peak_rss_mb"] < SLACK_MB + BUDGET_MB, (a["peak_rss_mb"], b["peak_rss_mb"])
