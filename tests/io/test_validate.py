"""Validation: each bad-input class is rejected or repaired, with counts."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from viewer.errors import UgviewWarning, ValidationError
from viewer.io.validate import duplicate_mask, validate
from viewer.model.mesh import TetMesh

# a unit cube of 5 right-handed tetrahedra, plus a spare vertex
CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                 [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1], [5, 5, 5]], dtype=np.float32)
FIVE = np.array([[0, 2, 5, 7], [1, 0, 2, 5], [3, 0, 7, 2], [4, 0, 5, 7], [6, 2, 7, 5]])
_e = CUBE[FIVE[:, 1:]].astype(np.float64) - CUBE[FIVE[:, :1]]
FIVE[np.linalg.det(_e) < 0] = FIVE[np.linalg.det(_e) < 0][:, [0, 2, 1, 3]]  # right-handed


def cube(cells: np.ndarray = FIVE, points: np.ndarray = CUBE, scalar: np.ndarray | None = None) -> TetMesh:
    s = np.arange(len(points), dtype=np.float32) if scalar is None else scalar
    return TetMesh(points.copy(), np.array(cells), s, "s")


def run(mesh: TetMesh) -> tuple[TetMesh, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = validate(mesh, "m.vtu")
    assert all(issubclass(w.category, UgviewWarning) for w in caught)
    return out, [str(w.message) for w in caught]


def test_good_mesh_passes_untouched():
    out, msgs = run(cube())
    assert msgs == []
    np.testing.assert_array_equal(out.cells, FIVE)
    assert (out.signed_volumes() > 0).all() and out.signed_volumes().sum() == pytest.approx(6.0)
    assert (cube().signed_volumes() > 0).all()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_coordinates(bad):
    pts = CUBE.copy()
    pts[[1, 6], 2] = bad
    with pytest.raises(ValidationError, match=r"m\.vtu: 2 vertices with NaN or Inf coordinates"):
        validate(cube(points=pts), "m.vtu")


def test_nonfinite_scalar():
    s = np.arange(9, dtype=np.float32)
    s[3] = np.nan
    with pytest.raises(ValidationError, match=r"m\.vtu: scalar 's' is NaN or Inf at 1 vertex$"):
        validate(cube(scalar=s), "m.vtu")


def test_scalar_length_mismatch():
    m = cube()
    m.scalar = m.scalar[:5]
    with pytest.raises(ValidationError, match="5 scalar values for 9 vertices"):
        validate(m, "m.vtu")


@pytest.mark.parametrize("index", [9, 100, -1])
def test_indices_out_of_range(index):
    cells = FIVE.copy()
    cells[2, 1] = index
    with pytest.raises(ValidationError, match=r"1 cell with vertex indices outside 0\.\.8"):
        validate(cube(cells), "m.vtu")


def test_zero_volume_cells_dropped_and_counted():
    flat = [[0, 1, 2, 3],   # four coplanar vertices
            [0, 0, 5, 7],   # a repeated vertex
            [0, 1, 1, 1]]
    out, msgs = run(cube(np.concatenate([FIVE, flat])))
    assert out.n_cells == 5
    assert msgs == ["m.vtu: dropped 3 zero-volume cells (of 8)"]
    assert out.meta["raw_cells"] == 8


def test_flat_tolerance_is_scale_free_and_keeps_thin_cells():
    thin = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, 1e-4]], dtype=np.float32)
    for scale in (1e-6, 1.0, 1e6):
        out, msgs = run(cube(np.concatenate([FIVE, [[0, 1, 3, 4]]]), CUBE * scale))
        assert out.n_cells == 6 and msgs == []
        out, msgs = run(TetMesh(thin * scale, [[0, 1, 2, 3]], np.zeros(4)))
        assert out.n_cells == 1 and msgs == []


def test_inverted_cells_reoriented():
    cells = FIVE.copy()
    cells[[0, 3]] = cells[[0, 3]][:, [1, 0, 2, 3]]
    before = cube(cells).signed_volumes()
    assert (before < 0).sum() == 2
    out, msgs = run(cube(cells))
    assert msgs == ["m.vtu: re-oriented 2 inverted cells (swapped two vertices)"]
    assert (out.signed_volumes() > 0).all()
    np.testing.assert_allclose(np.abs(out.signed_volumes()), np.abs(before))
    np.testing.assert_array_equal(np.sort(out.cells, axis=1), np.sort(cells, axis=1))


def test_duplicate_cells_dropped_first_kept():
    cells = np.concatenate([FIVE, FIVE[[1]][:, [3, 2, 1, 0]], FIVE[[4]], FIVE[[1]]])
    out, msgs = run(cube(cells))
    assert any("dropped 3 duplicate cells" in m for m in msgs)
    np.testing.assert_array_equal(np.sort(out.cells, axis=1), np.sort(FIVE, axis=1))
    np.testing.assert_array_equal(duplicate_mask(cells), [False] * 5 + [True] * 3)


def test_all_cells_flat_is_an_error():
    with pytest.raises(ValidationError, match="no valid cells"):
        run(cube([[0, 1, 2, 3]]))


def test_unused_vertices_stay():
    out, _ = run(cube())
    assert out.n_points == 9
