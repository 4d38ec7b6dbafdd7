"""Normalization: each cell exactly once, in cell order, with the right vertex values."""

from __future__ import annotations

import numpy as np
import pytest

from viewer.errors import FormatError
from viewer.io.ugn import UgnReader, describe
from viewer.preprocess import generate as g
from viewer.preprocess.normalize import normalize
from viewer.preprocess.source import write_ugm


def _expected(m) -> np.ndarray:
    xyzs = np.concatenate([m.points, m.scalar[:, None]], axis=1)
    return xyzs[m.cells]


def _read_all(path) -> np.ndarray:
    with UgnReader(path) as r:
        return np.concatenate(list(r.iter_chunks(777)))


@pytest.mark.parametrize("memory", [64 << 20, 64 << 10])
def test_normalize_ugm_matches_gather(tmp_path, memory):
    m = g.demo_mesh(20_000)
    # shuffle the vertex numbering so the sort really matters
    perm = np.random.default_rng(0).permutation(m.n_points)
    inv = np.argsort(perm)
    m = type(m)(m.points[perm], inv[m.cells], m.scalar[perm], "demo")
    write_ugm(m, tmp_path / "m.ugm")
    n = normalize(tmp_path / "m.ugm", tmp_path / "m.ugn", memory=memory, progress=False)
    assert n == m.n_cells
    out = _read_all(tmp_path / "m.ugn")
    assert out.shape == (m.n_cells, 4, 4)
    assert np.array_equal(out, _expected(m))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ugm", "m.ugn"]  # no stray temporaries


@pytest.mark.parametrize("memory", [64 << 20, 16 << 10])  # values gathered directly / by the kept corners
def test_packed_and_record_corner_sorts_write_the_same_file(tmp_path, monkeypatch, memory):
    """Corners sorted as packed vertex<<b|position values or as (vertex, position) records: the same
    bytes, fields and steps beyond the default included (their values through the kept corners)."""
    from viewer.io.ugm import write_ugm as write_series
    from viewer.model.mesh import TetMesh
    from viewer.preprocess import normalize as nz

    m = g.demo_mesh(6_000)
    perm = np.random.default_rng(2).permutation(m.n_points)
    pts, cells, s = m.points[perm], np.argsort(perm)[m.cells], m.scalar[perm]
    steps = [{"A": s + k, "B": (pts[:, 0] * (k + 1)).astype(np.float32)} for k in range(2)]
    steps[0]["A"] = s
    mesh = TetMesh(pts, cells, s, "A", fields=steps[0], times=[0.0, 1.0], step_fields_of=lambda k: steps[k])
    write_series(tmp_path / "m.ugm", mesh)
    normalize(tmp_path / "m.ugm", tmp_path / "packed.ugn", memory=memory, progress=False)
    monkeypatch.setattr(nz, "PACKED_BITS", 0)
    normalize(tmp_path / "m.ugm", tmp_path / "records.ugn", memory=memory, progress=False)
    assert (tmp_path / "packed.ugn").read_bytes() == (tmp_path / "records.ugn").read_bytes()
    assert np.array_equal(_read_all(tmp_path / "records.ugn"), np.concatenate([pts, s[:, None]], axis=1)[cells])


def test_normalize_meta_and_describe(tmp_path):
    m = g.holed_mesh()
    write_ugm(m, tmp_path / "h.ugm")
    normalize(tmp_path / "h.ugm", tmp_path / "h.ugn", progress=False)
    d = describe(tmp_path / "h.ugn")
    assert d["kind"] == "ugn" and d["cells"] == m.n_cells and d["vertices"] is None
    assert np.allclose(d["bounds"], m.bounds)
    assert np.allclose(d["scalar_range"], m.scalar_range)
    with UgnReader(tmp_path / "h.ugn") as r:
        assert r.meta["source_content_hash"] and len(r.meta["source_content_hash"]) == 64


def test_normalize_in_memory_mesh(tmp_path):
    m = g.single_tet()
    normalize(m, tmp_path / "t.ugn", progress=False)
    assert np.array_equal(_read_all(tmp_path / "t.ugn"), _expected(m))


def test_ugn_reader_rejects_corruption(tmp_path):
    normalize(g.cube_5tets(), tmp_path / "c.ugn", progress=False)
    raw = bytearray((tmp_path / "c.ugn").read_bytes())
    raw[40] ^= 0xFF
    (tmp_path / "bad.ugn").write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="checksum"):
        _read_all(tmp_path / "bad.ugn")
    (tmp_path / "short.ugn").write_bytes(bytes(raw[:100]))
    with pytest.raises(FormatError):
        UgnReader(tmp_path / "short.ugn")
    write_ugm(g.cube_5tets(), tmp_path / "c.ugm")
    with pytest.raises(FormatError, match="ugm"):
        UgnReader(tmp_path / "c.ugm")


def test_normalize_rejects_bad_indices(tmp_path):
    m = g.cube_5tets()
    m.cells[2, 1] = 99
    write_ugm(m, tmp_path / "bad.ugm")
    with pytest.raises(FormatError, match="out of range"):
        normalize(tmp_path / "bad.ugm", tmp_path / "bad.ugn", progress=False)
    assert not (tmp_path / "bad.ugn").exists()


def test_cli_normalize(tmp_path, capsys):
    from viewer.cli import main

    write_ugm(g.holed_mesh(), tmp_path / "h.ugm")
    assert main(["normalize", str(tmp_path / "h.ugm"), "-o", str(tmp_path / "h.ugn"), "--memory", "1M"]) == 0
    assert "320 cells" in capsys.readouterr().out
    assert np.array_equal(_read_all(tmp_path / "h.ugn"), _expected(g.holed_mesh()))
    assert main(["normalize", str(tmp_path / "h.ugm"), "-o", str(tmp_path / "h.ugc")]) == 2
    assert main(["normalize", str(tmp_path / "missing.ugm"), "-o", str(tmp_path / "m.ugn"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "h.ugc: name the output *.ugn" in err and "missing.ugm" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        main(["normalize", str(tmp_path / "h.ugm"), "-o", str(tmp_path / "x.ugn"), "--memory", "lots"])
