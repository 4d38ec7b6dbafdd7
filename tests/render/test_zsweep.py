"""In-core ZSweep vs the float64 oracle: every pixel within 1/255, perspective and parallel."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from oracle import render_reference

from viewer.model import Camera, TetMesh, TransferFunction
from viewer.preprocess import generate

pytest.importorskip("pyopencl")

from viewer.render import Cancelled  # noqa: E402
from viewer.render.image import ArraySink  # noqa: E402
from viewer.render.zsweep import render_zsweep  # noqa: E402

TOL = 1 / 255


def grid_edges_case() -> tuple[TetMesh, Camera, int]:
    """tests/render/test_raytet.py's exact-through-edges view: half the rays run along shared faces and edges."""
    from test_raytet import cube_grid

    mesh = cube_grid(3)
    cam = Camera(position=[0.25, 0.25, 20.0], focal_point=[0.25, 0.25, 1.5], view_up=[0, 1, 0],
                 parallel_projection=True, parallel_scale=4.0)
    return mesh, cam, 16


def narrow_peak_tf(mesh: TetMesh) -> TransferFunction:
    lo, hi = mesh.scalar_range
    mid, w = (lo + hi) / 2, (hi - lo) / 40
    return TransferFunction(color=[[lo, 0, 0, 1], [hi, 1, 0.5, 0]],
                            opacity=[[lo, 0], [mid - w, 0], [mid, 1], [mid + w, 0], [hi, 0]],
                            unit_distance=0.05)


def oracle_cases() -> list[tuple[str, TetMesh, Camera, TransferFunction, int]]:
    """(name, mesh, camera, tf, size) for every oracle mesh, perspective and parallel."""
    meshes = {"single_tet": generate.single_tet(), "cube_5tets": generate.cube_5tets(),
              "holed": generate.holed_mesh(6), "slivers": generate.slivers(),
              "constant": generate.constant_cube(1.0, 2)}
    out = []
    for name, m in meshes.items():
        for parallel in (False, True):
            cam = Camera.reset_to(m.bounds).azimuth(25).elevation(20)
            cam.parallel_projection = parallel
            tf = TransferFunction.default(m.scalar_range, m.bounds)
            if name == "slivers":  # thin cells: a dense medium so that they show
                tf.unit_distance = 0.01
            if name == "constant":
                tf = TransferFunction(color=[[0, 0.2, 0.8, 1], [2, 1, 1, 1]], opacity=[[0, 0.5], [2, 0.5]],
                                      unit_distance=0.7)
            out.append((f"{name}-{'par' if parallel else 'persp'}", m, cam, tf, 28))
    m = generate.holed_mesh(6)
    out.append(("holed-peak", m, Camera.reset_to(m.bounds).azimuth(-30).elevation(35), narrow_peak_tf(m), 28))
    m, cam, size = grid_edges_case()
    out.append(("grid-edges", m, cam, TransferFunction.default(m.scalar_range, m.bounds), size))
    # looking straight down the hole: rays leave and re-enter / miss the mesh
    m = generate.holed_mesh(6)
    out.append(("holed-axis", m, Camera.reset_to(m.bounds), TransferFunction.default(m.scalar_range, m.bounds), 24))
    # the eye inside the mesh: cells reaching behind the eye plane take the 3D ray test over the tile
    m = small_grid(2)
    tf = TransferFunction.default(m.scalar_range, m.bounds)
    out.append(("eye-inside", m, Camera(position=[0.7, 0.9, 1.1], focal_point=[2.0, 1.5, 1.2], view_up=[0, 0, 1],
                                        view_angle=70), tf, 28))
    # zoomed in: vertices project hundreds of screens away (the rasterizer hands them to the ray test)
    for parallel in (False, True):
        cam = Camera(position=[0.93, 1.07, -6.0], focal_point=[0.93, 1.07, 1.0], view_up=[0.2, 1, 0],
                     view_angle=0.3, parallel_projection=parallel, parallel_scale=0.02)
        out.append((f"zoomed-{'par' if parallel else 'persp'}", m, cam, tf, 20))
    return out


def small_grid(n: int) -> TetMesh:
    """A cube of n^3 hexahedra split into tetrahedra, with a smooth scalar."""
    u = np.arange(n + 1, dtype=np.float64)
    points, cells = generate.hex_grid_tets(np.stack(np.meshgrid(u, u, u, indexing="ij"), -1))
    s = np.sin(points[:, 0]) + 0.3 * points[:, 1] * points[:, 2] / n
    return TetMesh(points, cells, s.astype(np.float32), "s")


CASES = oracle_cases()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_oracle(case, cl_variant):
    name, mesh, cam, tf, size = case
    ref = render_reference(mesh, cam, tf, size, size + 3)
    st: dict = {}
    got = render_zsweep(mesh, cam, tf, size, size + 3, tile=8, stats=st)
    assert ref[..., 3].max() > 0.05, "the view must show the mesh"
    assert np.abs(got - ref).max() < TOL
    assert st["batches"] > 0 and st["tiles"] == -(-size // 8) * -(-(size + 3) // 8)


def test_constant_closed_form():
    mesh = generate.constant_cube(1.0, 2)
    cam = Camera.reset_to(mesh.bounds)
    cam.parallel_projection = True
    tf = TransferFunction(color=[[0, 1, 1, 1], [2, 1, 1, 1]], opacity=[[0, 0.7], [2, 0.7]], unit_distance=1.3)
    got = render_zsweep(mesh, cam, tf, 16, 16, tile=8)
    inside = got[..., 3] > 0
    assert inside.sum() > 50
    assert np.allclose(got[inside, 3], 1 - np.exp(-0.7 / 1.3), atol=1e-5)  # unit cube seen face on
    assert np.allclose(got[inside, 0], got[inside, 3], atol=1e-5)


def test_deep_layers_overflow_never_drops(monkeypatch):
    """Hundreds of thin layers seen along the stack: batches overflow, are split and retried."""
    import viewer.render.zsweep as zs

    monkeypatch.setattr(zs, "CAPACITY", 8)
    mesh = generate.layers(300)
    cam = Camera.reset_to(mesh.bounds).elevation(12).azimuth(8)
    tf = TransferFunction(color=[[0, 1, 0, 0], [1, 0, 0, 1]], opacity=[[0, 0.01], [1, 0.04]], unit_distance=1.0)
    st: dict = {}
    got = render_zsweep(mesh, cam, tf, 12, 12, tile=12, stats=st)
    ref = render_reference(mesh, cam, tf, 12, 12)
    assert st["overflow_retries"] > 0
    assert np.abs(got - ref).max() < TOL
    assert ref[..., 3].max() > 0.02


def test_early_termination_stops_opaque_tiles():
    mesh = generate.constant_cube(1.0, 3)
    cam = Camera.reset_to(mesh.bounds)
    cam.parallel_projection = True
    cam.parallel_scale = 0.3  # every pixel sees the cube
    tf = TransferFunction(color=[[0, 1, 1, 1], [2, 1, 1, 1]], opacity=[[0, 1], [2, 1]], unit_distance=0.05)
    st: dict = {}
    got = render_zsweep(mesh, cam, tf, 16, 16, tile=8, stats=st)
    assert st["tiles_early_out"] == 4
    assert got[..., 3].min() > 0.999


def test_streams_tiles_in_band_order_and_cancels():
    mesh = generate.holed_mesh(6)
    cam = Camera.reset_to(mesh.bounds).azimuth(20)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    seen = []

    class Recorder(ArraySink):
        def put(self, x0, y0, tile):
            seen.append((y0, x0))
            super().put(x0, y0, tile)

    sink = Recorder(20, 13)
    assert render_zsweep(mesh, cam, tf, 20, 13, tile=8, sink=sink) is None
    assert seen == sorted(seen) and len(seen) == 6 and sink.closed
    assert np.array_equal(sink.array, render_zsweep(mesh, cam, tf, 20, 13, tile=8))
    stop = threading.Event()
    stop.set()
    with pytest.raises(Cancelled):
        render_zsweep(mesh, cam, tf, 20, 13, tile=8, cancel=stop)


def test_progress_and_tile_independence():
    mesh = generate.holed_mesh(6)
    cam = Camera.reset_to(mesh.bounds).azimuth(40).elevation(-20)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    calls = []
    a = render_zsweep(mesh, cam, tf, 30, 22, tile=7, on_progress=lambda d, t: calls.append((d, t)))
    b = render_zsweep(mesh, cam, tf, 30, 22, tile=64)
    assert calls[-1] == (20, 20)
    assert np.abs(a - b).max() < 1e-6


def test_tile_lists_match_a_loop_over_tiles():
    """Binning by vertex tile numbers and one stable sort give each tile its cells in sweep order."""
    from viewer.render.sweep import cell_tiles, eye_vertices, tile_lists, vertex_pixels
    from viewer.render.zsweep import bin_cells, sweep_order

    mesh = generate.holed_mesh(6)
    for cam, size, tile in ((Camera.reset_to(mesh.bounds).azimuth(30), 50, 8),
                            (Camera.reset_to(mesh.bounds).dolly(3.0), 40, 7)):
        eyev = eye_vertices(cam, mesh.points, mesh.scalar)
        by_id = mesh.cells.astype(np.int32)
        front, order = sweep_order(eyev, by_id)
        assert np.all(np.diff(front[order]) >= 0)
        ranges = bin_cells(cam, eyev, by_id, tile, size, size + 5)
        ref = cell_tiles(vertex_pixels(cam, eyev, size, size + 5), by_id, tile, size, size + 5)
        assert all(np.array_equal(a, b) for a, b in zip(ranges, ref, strict=True))
        ntx, nty = -(-size // tile), -(-(size + 5) // tile)
        cells, offsets = tile_lists(ranges, order, ntx, nty)
        tx0, tx1, ty0, ty1 = (r[order] for r in ranges)
        spans = ((tx1 - tx0 + 1) * (ty1 - ty0 + 1)).clip(0)
        assert len(cells) == spans.sum() and spans.max() > 1  # some cells meet several tiles
        for ty in range(nty):
            for tx in range(ntx):
                want = order[(tx0 <= tx) & (tx1 >= tx) & (ty0 <= ty) & (ty1 >= ty)]
                t = ty * ntx + tx
                assert np.array_equal(cells[offsets[t]:offsets[t + 1]], want)


def test_argsort_stable_matches_numpy():
    """The radix argsort of depths is NumPy's stable argsort: ties in input order, -0.0 == +0.0,
    negative depths (behind the eye) first."""
    from viewer.render.sweep import argsort_stable

    rng = np.random.default_rng(3)
    for n in (10, 5000, 70000):
        a = (rng.standard_normal(n) * 50).astype(np.float32)
        a[::5] = a[1]  # many ties
        a[2::7] = -0.0
        a[3::11] = 0.0
        a[4::13] = np.float32(3.0e38)
        a[6::17] = -np.inf
        np.testing.assert_array_equal(argsort_stable(a), np.argsort(a, kind="stable"))


def test_prefetch_only_where_the_driver_compiles_it():
    """ZS_PREFETCH (software prefetch, which Oclgrind cannot run) is built for the in-core cpu variant
    on PoCL only: not out of core, not in the gpu variant, not on another platform."""
    from types import SimpleNamespace

    from viewer.render.sweep import sweep_kernel

    def runtime(variant, platform):
        return SimpleNamespace(variant=variant, device=SimpleNamespace(platform=SimpleNamespace(name=platform)))

    pocl, grind = "Portable Computing Language", "Oclgrind"
    assert sweep_kernel(runtime("cpu", pocl), indexed=True)[2] == {"ZS_SERIAL": 1, "ZS_INDEXED": 1, "ZS_PREFETCH": 1}
    assert "ZS_PREFETCH" not in sweep_kernel(runtime("cpu", pocl), indexed=False)[2]
    assert "ZS_PREFETCH" not in sweep_kernel(runtime("cpu", grind), indexed=True)[2]
    assert sweep_kernel(runtime("gpu", pocl), indexed=True)[2] == {"ZS_INDEXED": 1}
