"""The GPU preview for motion: the resampled grid and its .ugc section (the window showing it:
tests/app/test_app_preview.py)."""

from __future__ import annotations

import numpy as np

from viewer.preprocess.resample import interpolate_at, preview_max_dim, resample_mesh


def test_grid_values_are_the_linear_scalar_and_holes_stay_empty():
    from viewer.preprocess.generate import holed_mesh

    m = holed_mesh()
    g = resample_mesh(m, max_dim=24)
    nz, ny, nx = g.values.shape
    lo = np.asarray(g.bounds[0::2])
    h = (g.bounds[1] - g.bounds[0]) / (nx - 1)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(200):
        i, j, k = rng.integers(0, nx), rng.integers(0, ny), rng.integers(0, nz)
        want = interpolate_at(m, tuple(lo + h * np.array([i, j, k])))
        if np.isnan(want):
            assert g.inside[k, j, i] == 0          # in no cell: empty (the hole, the space around)
        elif g.inside[k, j, i]:
            assert abs(g.values[k, j, i] - want) < 1e-4
            checked += 1
    assert checked > 20 and 0.05 < g.inside.mean() < 0.95


def test_the_grid_is_sized_by_the_mesh_and_memory():
    b = (0, 10, 0, 1, 0, 1)
    assert preview_max_dim(10_000_000, b) == 128                # big mesh: the cap
    assert preview_max_dim(5, b) < 128                           # tiny mesh: no finer than its cells
    small = preview_max_dim(10_000_000, (0, 1, 0, 1, 0, 1), memory=8 << 20)
    from viewer.preprocess.resample import grid_shape

    assert np.prod(grid_shape((0, 1, 0, 1, 0, 1), small)) * 5 <= (8 << 20) // 16 + 5 * 8 ** 3


def test_metacells_store_the_preview_and_it_reads_back(tmp_path):
    from viewer.io.ugc import MetacellFile, read_preview
    from viewer.preprocess.generate import demo_mesh
    from viewer.preprocess.metacells import build_metacells

    m = demo_mesh(3000)
    p = tmp_path / "d.ugc"
    build_metacells(m, p, vertices_per_metacell=200, progress=False)
    values, inside, bounds = read_preview(p)
    want = resample_mesh(m)
    assert values.shape == want.values.shape and (inside == want.inside).all()
    lo, hi = want.scalar_range()
    assert np.abs(values - want.values * want.inside).max() <= (hi - lo) / 65534 + 1e-6   # 16-bit steps
    assert np.allclose(bounds, want.bounds)
    assert len(MetacellFile(p)) > 1                               # the metacells are there as before


def test_a_ugc_without_the_preview_section_reads_as_none(tmp_path):
    """Files written before the preview existed (or by another writer) still open: no preview, coarse CPU images."""
    from viewer.io.ugc import Metacell, UgcWriter, read_preview

    p = tmp_path / "old.ugc"
    mc = Metacell(np.arange(4), np.eye(4, 3, k=-1, dtype=np.float32), np.ones(4, np.float32),
                  np.array([[0, 1, 2, 3]]), np.ones(4, bool))
    with UgcWriter(p, {"n_vertices": 4, "n_cells": 1}) as w:
        w.add(mc)
    assert read_preview(p) is None
