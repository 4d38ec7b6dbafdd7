"""Generated meshes: orientation, conformity, holes, determinism, cell counts."""

from __future__ import annotations

import numpy as np
import pytest

from viewer.preprocess import generate as g


def _face_counts(m) -> np.ndarray:
    faces = np.sort(m.cells[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3), axis=1)
    return np.unique(faces, axis=0, return_counts=True)[1]


ORACLES = [g.single_tet, g.cube_5tets, g.holed_mesh, g.slivers, lambda: g.layers(50), g.constant_cube]


@pytest.mark.parametrize("make", ORACLES)
def test_oracle_meshes_valid(make):
    m = make()
    assert (m.signed_volumes() > 0).all()
    assert m.cells.min() == 0 and m.cells.max() == m.n_points - 1
    assert np.unique(m.cells).size == m.n_points  # no unused vertices
    assert np.isfinite(m.points).all() and np.isfinite(m.scalar).all()
    assert _face_counts(m).max() <= 2  # conforming: a face is shared by at most two cells


def test_cube_5tets_fills_the_cube():
    m = g.cube_5tets()
    assert m.n_cells == 5
    assert np.isclose(m.signed_volumes().sum() / 6, 1.0)
    assert (_face_counts(m) == 1).sum() == 12  # 6 square faces, 2 triangles each


def test_holed_mesh_has_a_hole():
    m = g.holed_mesh(6)
    assert m.n_cells == 5 * 32 * 2
    vol = m.signed_volumes().sum() / 6
    assert np.isclose(vol, 4 * 0.6 * (1 - 4 / 36), rtol=1e-5)
    # no cell covers the centre line (0, 0, z): the bounding boxes of all cells miss it
    lo, hi = m.points[m.cells].min(axis=1), m.points[m.cells].max(axis=1)
    inside = (lo[:, 0] < 0) & (hi[:, 0] > 0) & (lo[:, 1] < 0) & (hi[:, 1] > 0)
    assert not inside.any()


def test_layers_depth_complexity():
    m = g.layers(300)
    assert m.n_cells == 5 * 4 * 300
    assert np.isclose(m.signed_volumes().sum() / 6, 1.0, rtol=1e-4)


def test_constant_cube_is_constant():
    m = g.constant_cube(0.25)
    assert m.scalar_range == (0.25, 0.25)
    assert np.isclose(m.signed_volumes().sum() / 6, 1.0, rtol=1e-5)


def test_slivers_are_thin():
    m = g.slivers()
    v = m.signed_volumes() / 6
    assert (v > 0).all() and v.min() < 1e-3


def test_demo_mesh():
    m = g.demo_mesh()
    assert abs(m.n_cells - 200_000) < 20_000
    assert (m.signed_volumes() > 0).all()
    assert _face_counts(m).max() == 2
    # the block 2 x 2 x 1.2 minus a (staircase) tunnel of radius 0.4 through its whole height
    vol = m.signed_volumes().sum() / 6
    assert abs(vol - (4.8 - 1.2 * np.pi * 0.4 ** 2)) < 0.05
    assert m.scalar_range[1] - m.scalar_range[0] > 0.5
    m2 = g.demo_mesh()
    assert np.array_equal(m.cells, m2.cells) and np.array_equal(m.points, m2.points)


@pytest.mark.parametrize("cells", [5_000, 60_000])
def test_demo_mesh_count(cells):
    assert abs(g.demo_mesh(cells).n_cells - cells) <= 0.1 * cells


# ---------------------------------------------------------------- subdivision
def _euler(m) -> int:
    cells = m.cells
    edges = np.unique(np.sort(cells[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), 1), axis=0)
    faces = np.unique(np.sort(cells[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3), 1), axis=0)
    return m.n_points - len(edges) + len(faces) - m.n_cells


def _read_ugm(path):
    from viewer.io.container import ContainerReader
    from viewer.model.mesh import TetMesh

    with ContainerReader(path, "ugm") as r:
        return TetMesh(r.read("points"), r.read("cells"), r.read("scalar"), r.meta["scalar_name"], meta=r.meta)


@pytest.mark.parametrize("memory", [64 << 20, 48 << 10])
def test_subdivide_conforming_and_linear(tmp_path, memory):
    from viewer.preprocess.source import write_ugm

    base = g.holed_mesh()
    base = type(base)(base.points, base.cells, base.points @ np.array([1.0, -2.0, 0.5], np.float32) + 3, "lin")
    write_ugm(base, tmp_path / "h.ugm")
    nv, nc = g.subdivide(tmp_path / "h.ugm", 2, tmp_path / "h4.ugm", memory=memory, progress=False)
    m = _read_ugm(tmp_path / "h4.ugm")
    assert (nv, nc) == (m.n_points, m.n_cells) and nc == 64 * base.n_cells
    assert (m.signed_volumes() > 0).all()
    assert np.isclose(m.signed_volumes().sum(), base.signed_volumes().sum(), rtol=1e-5)
    counts = _face_counts(m)
    assert counts.max() == 2 and (counts == 1).sum() == 16 * (_face_counts(base) == 1).sum()
    assert _euler(m) == _euler(base)  # same topology: midpoints are shared, nothing torn
    lin = m.points.astype(np.float64) @ [1.0, -2.0, 0.5] + 3
    assert np.allclose(m.scalar, lin, atol=1e-5)  # linear scalar interpolated exactly
    assert np.array_equal(m.points[:base.n_points], base.points)  # original vertices kept, first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.ugm", "h4.ugm"]


def test_subdivide_content_hash_and_ugn(tmp_path):
    import hashlib

    from viewer.io.ugn import UgnReader

    nv, nc = g.subdivide(g.cube_5tets(), 1, tmp_path / "c.ugm", progress=False)
    m = _read_ugm(tmp_path / "c.ugm")
    h = hashlib.sha256(m.points.tobytes() + m.scalar.tobytes() + m.cells.astype(np.int64).tobytes())
    assert m.meta["content_hash"] == h.hexdigest() and (nv, nc) == (26, 40)
    g.subdivide(g.cube_5tets(), 1, tmp_path / "c.ugn", progress=False)
    with UgnReader(tmp_path / "c.ugn") as r:
        cells = r.read(0, r.n_cells)
    xyzs = np.concatenate([m.points, m.scalar[:, None]], axis=1)
    assert np.array_equal(cells, xyzs[m.cells])


def test_cli_generate(tmp_path, capsys):
    from viewer.cli import main

    assert main(["generate", "demo", "-o", str(tmp_path / "d.ugm"), "--cells", "3000"]) == 0
    m = _read_ugm(tmp_path / "d.ugm")
    assert np.array_equal(m.cells, g.demo_mesh(3000).cells)
    assert main(["generate", "subdivide", str(tmp_path / "d.ugm"), "--levels", "1", "-o",
                 str(tmp_path / "d8.ugn"), "--quiet"]) == 0
    from viewer.io.ugn import UgnReader

    with UgnReader(tmp_path / "d8.ugn") as r:
        assert r.n_cells == 8 * m.n_cells
    assert main(["generate", "subdivide", str(tmp_path / "d.ugm"), "--levels", "1", "-o",
                 str(tmp_path / "d8.vtk")]) == 2
    assert "name the output" in capsys.readouterr().err
