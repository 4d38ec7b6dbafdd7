"""``ugview info`` on a big own file reads its header alone unless ``--verify`` (issue 12, part 5)."""

from __future__ import annotations

import json

import pytest

from viewer.cli import main
from viewer.commands import mesh as mesh_cmd
from viewer.io.ugm import UgmReader, write_ugm
from viewer.model.mesh import TetMesh
from viewer.preprocess.generate import holed_mesh
from viewer.preprocess.metacells import build_metacells


@pytest.fixture
def files(tmp_path):
    m = holed_mesh(6)
    write_ugm(tmp_path / "h.ugm", TetMesh(m.points, m.cells, m.scalar, m.scalar_name))
    build_metacells(m, tmp_path / "h.ugc", vertices_per_metacell=30, progress=False)
    return tmp_path


def test_big_ugm_header_only_unless_verify(files, capsys, monkeypatch):
    monkeypatch.setattr(mesh_cmd, "HEADER_ONLY_BYTES", 0)  # every file counts as big
    real = UgmReader.verify
    calls = []
    monkeypatch.setattr(UgmReader, "verify", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    assert main(["info", str(files / "h.ugm"), "--json"]) == 0
    out, err = capsys.readouterr()
    rec = json.loads(out)
    assert rec["cells"] > 0 and rec["boundary_faces"] is None and not calls and "--verify" in err
    assert main(["info", str(files / "h.ugm"), "--json", "--verify"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["boundary_faces"] > 0  # read whole (every block checked as it is read)


def test_big_ugc_header_only_unless_verify(files, capsys, monkeypatch):
    monkeypatch.setattr(mesh_cmd, "HEADER_ONLY_BYTES", 0)
    p = files / "h.ugc"
    data = bytearray(p.read_bytes())
    data[200] ^= 0xFF  # inside the first metacell's bytes: only a whole check sees it
    bad = files / "bad.ugc"
    bad.write_bytes(bytes(data))
    assert main(["info", str(bad), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["metacells"] > 1
    assert main(["info", str(bad), "--verify"]) == 2
    assert capsys.readouterr().err.startswith("ugview: error:")


def test_small_own_files_are_still_checked_whole(files, capsys):
    data = bytearray((files / "h.ugc").read_bytes())
    data[200] ^= 0xFF
    (files / "bad.ugc").write_bytes(bytes(data))
    assert main(["info", str(files / "bad.ugc")]) == 2
