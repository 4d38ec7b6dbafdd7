"""``ugview import`` / ``ugview info`` and the boundary topology they report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from viewer.cli import main
from viewer.io.plot3d import hex_tetrahedra
from viewer.io.ugm import read_ugm, write_ugm
from viewer.model.mesh import TetMesh
from viewer.model.topology import boundary_faces, boundary_surfaces

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BLUNTFIN = DATA / "bluntfinxyz.bin"
needs_data = pytest.mark.skipif(not BLUNTFIN.exists(), reason="NASA grids missing")
KEYS = ["kind", "vertices", "cells", "bounds", "scalar", "scalar_range", "boundary_faces",
        "boundary_surfaces", "fields", "times"]


def grid(dims: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    i, j, k = np.meshgrid(*(np.arange(d, dtype=np.float64) for d in dims), indexing="ij")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1)
    return pts, hex_tetrahedra(dims)


def enclosed_volume(points: np.ndarray, faces: np.ndarray) -> float:
    """Divergence theorem: the volume the faces enclose, positive if they face outwards."""
    a, b, c = (points[faces[:, k]].astype(np.float64) for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


# ------------------------------------------------------------------ topology
def test_cube_of_five_tets():
    pts, cells = grid((2, 2, 2))
    faces = boundary_faces(cells)
    assert faces.shape == (12, 3)
    assert boundary_surfaces(faces) == 1
    assert enclosed_volume(pts, faces) == pytest.approx(1.0)


def test_block_with_a_cavity_has_two_surfaces():
    pts, cells = grid((4, 4, 4))
    centre = pts[cells].mean(axis=1)
    keep = ~((np.abs(centre - 1.5) < 0.5).all(axis=1))  # hollow out the middle hexahedron
    faces = boundary_faces(cells[keep])
    assert len(faces) == 2 * 6 * 9 + 2 * 6
    assert boundary_surfaces(faces) == 2
    assert enclosed_volume(pts, faces) == pytest.approx(27 - 1)


def test_block_with_a_tunnel_has_one_surface_and_separate_pieces_count():
    pts, cells = grid((4, 4, 2))
    centre = pts[cells].mean(axis=1)
    keep = ~((np.abs(centre[:, :2] - 1.5) < 0.5).all(axis=1))  # a hole through it: a torus
    assert boundary_surfaces(boundary_faces(cells[keep])) == 1
    two = np.concatenate([cells, cells + len(pts)])
    assert boundary_surfaces(boundary_faces(two)) == 2


def test_boundary_faces_against_unique_counts():
    pts, cells = grid((5, 4, 3))
    faces = boundary_faces(cells)
    all_faces = np.sort(cells[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    uniq, counts = np.unique(all_faces, axis=0, return_counts=True)
    np.testing.assert_array_equal(np.unique(np.sort(faces, axis=1), axis=0), uniq[counts == 1])
    assert enclosed_volume(pts, faces) == pytest.approx(4 * 3 * 2)


# ------------------------------------------------------------------ CLI
@needs_data
def test_info_json_on_bluntfin(capsys):
    assert main(["info", str(BLUNTFIN), "--json"]) == 0
    out, err = capsys.readouterr()
    rec = json.loads(out)
    assert list(rec) == KEYS
    assert rec["kind"] == "plot3d" and rec["scalar"] == "density"
    assert rec["vertices"] == 40_960 and rec["cells"] == 187_395 - 77
    assert len(rec["bounds"]) == 6 and rec["bounds"][0] < rec["bounds"][1]
    assert rec["bounds"][4] == 0.0  # the z = 0 wall
    assert rec["scalar_range"] == pytest.approx([0.1926, 4.9775], rel=1e-4)
    assert rec["boundary_surfaces"] == 1
    # the block's 6,758 boundary quads as triangles, less what the dropped flat cells had
    assert 13_000 < rec["boundary_faces"] <= 2 * 2 * (39 * 31 + 39 * 31 + 31 * 31)
    assert err.strip().splitlines() == [
        f"ugview: warning: {BLUNTFIN}: dropped 77 zero-volume cells (of 187,395)"]


@needs_data
def test_import_then_info_on_ugm(tmp_path, capsys):
    out_path = tmp_path / "bf.ugm"
    assert main(["import", str(BLUNTFIN), "-o", str(out_path), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["info", str(out_path), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["kind"] == "ugm" and rec["cells"] == 187_318 and rec["vertices"] == 40_960
    faces = boundary_faces(read_ugm(out_path).cells)
    assert rec["boundary_faces"] == len(faces)


def test_info_human_output_is_aligned(tmp_path, capsys):
    pts, cells = grid((3, 3, 3))
    write_ugm(tmp_path / "g.ugm", TetMesh(pts, cells, pts[:, 0], "x"))
    assert main(["info", str(tmp_path / "g.ugm")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == KEYS
    columns = {len(ln) - len(ln[len(ln.split()[0]):].lstrip()) for ln in lines}
    assert len(columns) == 1  # every value starts in the same column
    assert lines[6].split()[1] == "48"


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viewer.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=60)


def test_user_errors_exit_2_with_one_line(tmp_path):
    (tmp_path / "image.vtu").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    (tmp_path / "noise.ugm").write_bytes(bytes(range(256)))
    for args in (["info", "absent.vtk"], ["info", "image.vtu"], ["info", "noise.ugm"],
                 ["import", "image.vtu", "-o", "out.ugm"], ["info", "."]):
        r = run_cli(*args, cwd=tmp_path)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("ugview: error: "), (args, r.stderr)


def test_failed_import_leaves_the_good_output_untouched(tmp_path, capsys):
    pts, cells = grid((3, 3, 3))
    good = tmp_path / "out.ugm"
    write_ugm(good, TetMesh(pts, cells, pts[:, 0], "x"))
    before = good.read_bytes()
    bad = tmp_path / "bad.vtk"
    bad.write_text("# vtk DataFile Version 4.2\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 4 float\n"
                   "0 0 0 1 0 0 0 1 0 0 0 nan\nCELLS 1 5\n4 0 1 2 3\nCELL_TYPES 1\n10\n"
                   "POINT_DATA 4\nSCALARS s float\nLOOKUP_TABLE default\n0 1 2 3\n")
    assert main(["import", str(bad), "-o", str(good)]) == 2
    assert "NaN or Inf" in capsys.readouterr().err
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.vtk", "out.ugm"]


def test_info_on_a_big_ugm_skips_the_boundary(tmp_path, capsys, monkeypatch):
    from viewer.commands import mesh as mesh_cmd

    pts, cells = grid((3, 3, 3))
    write_ugm(tmp_path / "g.ugm", TetMesh(pts, cells, pts[:, 0], "x"))
    monkeypatch.setattr(mesh_cmd, "TOPOLOGY_CELL_LIMIT", 10)
    assert main(["info", str(tmp_path / "g.ugm"), "--json"]) == 0
    out, err = capsys.readouterr()
    rec = json.loads(out)
    assert rec["cells"] == 40 and rec["boundary_faces"] is None and rec["bounds"][1] == 2.0
    assert "not computed" in err


def test_import_output_must_be_ugm(tmp_path, capsys):
    pts, cells = grid((2, 2, 2))
    write_ugm(tmp_path / "a.ugm", TetMesh(pts, cells, pts[:, 0], "x"))
    assert main(["import", str(tmp_path / "a.ugm"), "-o", str(tmp_path / "b.vtk")]) == 2
    assert "*.ugm" in capsys.readouterr().err
    assert main(["import", str(tmp_path / "a.ugm"), "-o", str(tmp_path / "b.ugm")]) == 0
    assert "8 vertices, 5 cells" in capsys.readouterr().out
