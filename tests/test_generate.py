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
