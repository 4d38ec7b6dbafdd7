"""MIR against the float64 oracle (max abs difference < 1/255 at every pixel), and its cache."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from oracle import render_reference

from viewer.errors import FormatError
from viewer.model import Camera, TransferFunction
from viewer.preprocess import generate as gen

pytest.importorskip("pyopencl")
from viewer.render import Cancelled  # noqa: E402
from viewer.render.mir import MirView, render_mir  # noqa: E402
from viewer.render.mir_cache import MirEntry, find_entry, pixel_of, z_front_of  # noqa: E402

TOL = 1 / 255


def _cam(mesh, parallel: bool, az: float = 30, el: float = 20) -> Camera:
    cam = Camera.reset_to(mesh.bounds).azimuth(az).elevation(el).orthogonalize_view_up()
    cam.parallel_projection = parallel
    return cam


def _check(mesh, cam, tf, w, h, tmp_path, min_alpha=0.05, **kw):
    view = render_mir(mesh, cam, tf, w, h, cache_dir=tmp_path, **kw)
    ref = render_reference(mesh, cam, tf, w, h)
    assert ref[..., 3].max() > min_alpha  # the view really sees the mesh
    err = np.abs(view.image - ref).max()
    assert err < TOL, f"max abs difference {err:.5f} >= 1/255"
    return view, ref


MESHES = {
    "single_tet": (gen.single_tet, 30, 20),
    "cube_5tets": (gen.cube_5tets, 35, 25),
    "holed": (gen.holed_mesh, 20, 50),   # oblique across the hole: rays leave and re-enter
    "slivers": (gen.slivers, 10, 60),
}


@pytest.mark.parametrize("parallel", [False, True], ids=["perspective", "parallel"])
@pytest.mark.parametrize("name", list(MESHES))
def test_matches_oracle(name, parallel, tmp_path, cl_variant):
    make, az, el = MESHES[name]
    mesh = make()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    if name == "slivers":  # thin cells: make them visible
        tf.unit_distance = 0.002
    _check(mesh, _cam(mesh, parallel, az, el), tf, 48, 40, tmp_path, min_alpha=0.05)


def test_holed_mesh_rays_reenter(tmp_path):
    mesh = gen.holed_mesh()
    cam = _cam(mesh, False, 20, 50)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    view, _ = _check(mesh, cam, tf, 48, 40, tmp_path)
    # some pixel has two segments with a gap between them (the ray leaves and re-enters)
    with MirEntry(view.path) as e:
        r = e.read(0, e.n_records)
    p, zf = pixel_of(r["key"]), z_front_of(r["key"])
    same = p[1:] == p[:-1]
    gap = zf[1:][same] - r["zb"][:-1][same]
    assert gap.max() > 0.05


def grid(n: int):
    u = np.arange(n + 1, dtype=np.float64)
    points, cells = gen.hex_grid_tets(np.stack(np.meshgrid(u, u, u, indexing="ij"), -1))
    from viewer.model import TetMesh

    s = np.sin(points[:, 0]) + 0.3 * points[:, 1] * points[:, 2] / n
    return TetMesh(points, cells, s.astype(np.float32), "s")


@pytest.mark.parametrize("parallel", [False, True], ids=["perspective", "parallel"])
def test_rays_through_shared_edges_and_vertices(parallel, tmp_path, cl_variant):
    mesh = grid(3)
    if parallel:
        # 0.5 world units a pixel, offset a quarter: every other ray runs bitwise along grid lines
        cam = Camera(position=[0.25, 0.25, 20.0], focal_point=[0.25, 0.25, 1.5], view_up=[0, 1, 0],
                     parallel_projection=True, parallel_scale=4.0)
        w = h = 16
    else:
        # the eye on a grid diagonal's extension: the centre ray runs through vertices (0,0,0)..(3,3,3)
        cam = Camera(position=[-3.0, -3.0, -3.0], focal_point=[1.5, 1.5, 1.5], view_up=[0, 0, 1])
        w = h = 25
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    view, ref = _check(mesh, cam, tf, w, h, tmp_path, min_alpha=0.3)
    # no crack and no double counting: a constant field gives opacity 1 - exp(-tau L) exactly
    mesh.scalar[:] = 1.0
    const = TransferFunction(color=[[0, 1, 1, 1], [2, 1, 1, 1]], opacity=[[0, 0.4], [2, 0.4]], unit_distance=1.0)
    v2 = render_mir(mesh, cam, const, w, h, cache_dir=tmp_path)
    L = _box_lengths(cam, w, h, (0, 3, 0, 3, 0, 3))
    assert np.abs(v2.image[..., 3] - (1 - np.exp(-0.4 * L))).max() < TOL


def _box_lengths(cam: Camera, w: int, h: int, b) -> np.ndarray:
    """World path length of every pixel ray inside an axis-aligned box (slab method, float64)."""
    o, d = cam.rays(w, h)
    right, up, fwd = cam.basis()
    R = np.stack([right, up, fwd])  # eye -> world
    # the simulation-of-simplicity rule of raytet.h: a ray in a face plane counts as moved by
    # eps * x_eye + eps^2 * y_eye, so the box is half-open on its right and top faces
    ow = o @ R + np.asarray(cam.position) + 1e-9 * right + 1e-12 * up
    dw = d @ R
    lo, hi = np.array(b[0::2], float), np.array(b[1::2], float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - ow) / dw, (hi - ow) / dw
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1).clip(0)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.clip(tmax - tmin, 0, None) * np.linalg.norm(dw, axis=-1)


@pytest.mark.parametrize("parallel", [False, True], ids=["perspective", "parallel"])
def test_constant_scalar_closed_form(parallel, tmp_path):
    mesh = gen.constant_cube(1.0, n=3)
    cam = _cam(mesh, parallel, 25, 30)
    tau = 0.9 / 0.7
    tf = TransferFunction(color=[[0, 1, 0.5, 0.2], [2, 1, 0.5, 0.2]], opacity=[[0, 0.9], [2, 0.9]],
                          unit_distance=0.7)
    view = render_mir(mesh, cam, tf, 40, 40, cache_dir=tmp_path)
    L = _box_lengths(cam, 40, 40, mesh.bounds)
    alpha = 1 - np.exp(-tau * L)
    assert alpha.max() > 0.5
    img = view.image.astype(np.float64)
    assert np.abs(img[..., 3] - alpha).max() < TOL
    assert np.abs(img[..., :3] - alpha[..., None] * [1, 0.5, 0.2]).max() < TOL


@pytest.mark.parametrize("parallel", [False, True], ids=["perspective", "parallel"])
def test_narrow_opacity_peak_between_colour_points(parallel, tmp_path):
    mesh = grid(3)
    lo, hi = mesh.scalar_range
    m = lo + 0.55 * (hi - lo)
    e = 0.01 * (hi - lo)
    tf = TransferFunction(color=[[lo, 0.1, 0.2, 1.0], [hi, 1.0, 0.3, 0.0]],
                          opacity=[[lo, 0.0], [m - e, 0.0], [m, 1.0], [m + e, 0.0], [hi, 0.0]],
                          unit_distance=0.05)
    cam = _cam(mesh, parallel, 30, 25)
    view, ref = _check(mesh, cam, tf, 32, 32, tmp_path, min_alpha=0.2)
    # the peak is narrower than most cells: segments cross it between their end scalars
    ends = np.abs(mesh.scalar - m) < e
    assert ends.mean() < 0.1


def test_recomposite_equals_fresh_render_and_cache_hit(tmp_path):
    mesh = gen.demo_mesh(3000)
    cam = _cam(mesh, False)
    tf1 = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    tf2 = tf1.with_colormap("Viridis")
    tf2.opacity = [[mesh.scalar_range[0], 0.0], [0.5, 0.8], [mesh.scalar_range[1], 0.1]]
    tf2.validate()
    st: dict = {}
    view = render_mir(mesh, cam, tf1, 64, 48, cache_dir=tmp_path / "a", stats=st)
    assert not st["cache_hit"] and st["segments"] == view.n_records > 0
    again = view.composite(tf2)
    again2 = view.composite(tf2)  # second call: records resident on the device
    fresh = render_mir(mesh, cam, tf2, 64, 48, cache_dir=tmp_path / "b").image
    assert np.array_equal(again, fresh) and np.array_equal(again2, fresh)
    assert np.abs(again - view.composite(tf1)).max() > 0.05
    st2: dict = {}
    render_mir(mesh, cam, tf1, 64, 48, cache_dir=tmp_path / "a", stats=st2)
    assert st2["cache_hit"] and st2["phases"]["project"] == 0.0
    assert st2["cache_entry"] == st["cache_entry"]


def test_small_memory_gives_the_same_image(tmp_path):
    """Tiny budget: many sort runs, windowed projection of big cells, pieces that split pixels."""
    mesh = gen.cube_5tets()
    cam = _cam(mesh, False)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    big = render_mir(mesh, cam, tf, 120, 100, cache_dir=tmp_path / "big")
    small = render_mir(mesh, cam, tf, 120, 100, cache_dir=tmp_path / "small", memory=64 << 10)
    assert small.n_records == big.n_records
    assert np.array_equal(small.image, big.image)
    ref = render_reference(mesh, cam, tf, 120, 100)
    assert np.abs(small.image - ref).max() < TOL


def test_stale_and_foreign_entries(tmp_path):
    mesh = gen.cube_5tets()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    cam_a, cam_b = _cam(mesh, False, 10), _cam(mesh, False, 70)
    va = render_mir(mesh, cam_a, tf, 32, 32, cache_dir=tmp_path)
    vb = render_mir(mesh, cam_b, tf, 32, 32, cache_dir=tmp_path)
    key_a = va.entry.key
    va.close()
    vb.close()
    # a foreign entry (another camera) put where A's entry belongs is refused and rebuilt
    va.path.write_bytes(vb.path.read_bytes())
    assert find_entry(va.path, key_a) is None
    with pytest.raises(FormatError, match="another mesh, camera"):
        MirEntry(va.path, expect=key_a)
    st: dict = {}
    again = render_mir(mesh, cam_a, tf, 32, 32, cache_dir=tmp_path, stats=st)
    assert not st["cache_hit"]
    assert np.abs(again.image - render_reference(mesh, cam_a, tf, 32, 32)).max() < TOL
    # a truncated entry is refused
    data = again.path.read_bytes()
    again.close()
    again.path.write_bytes(data[: len(data) // 2])
    assert find_entry(again.path, key_a) is None


def test_cancel(tmp_path):
    mesh = gen.cube_5tets()
    ev = threading.Event()
    ev.set()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    with pytest.raises(Cancelled):
        render_mir(mesh, _cam(mesh, False), tf, 32, 32, cache_dir=tmp_path, cancel=ev)
    assert not list(tmp_path.glob("*.mir"))


def test_mirview_reopens_entry(tmp_path):
    mesh = gen.single_tet()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    v = render_mir(mesh, _cam(mesh, True), tf, 24, 24, cache_dir=tmp_path)
    with MirView(v.path) as w:
        assert np.array_equal(w.composite(tf), v.image)
        assert w.camera.to_dict() == v.camera.to_dict()


def test_tall_thin_image_many_bands(tmp_path):
    """8 x 3000 pixels with a 64 KB budget: ~100 bands of rows streamed into a PNG."""
    from viewer.render.image import PngSink, read_png

    mesh = gen.single_tet()
    cam = _cam(mesh, True, 20, 10)
    cam.parallel_scale *= 0.25  # the tall thin frame cuts through the cell
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    render_mir(mesh, cam, tf, 8, 3000, cache_dir=tmp_path, memory=64 << 10,
               sink=PngSink(tmp_path / "t.png", 8, 3000, tf.background))
    ref = render_reference(mesh, cam, tf, 8, 3000, over_background=True)
    got = read_png(tmp_path / "t.png").astype(int)
    assert ref[..., 3].max() > 0.3
    assert np.abs(got - (np.clip(ref[..., :3], 0, 1) * 255 + 0.5).astype(int)).max() <= 1


def test_eye_inside_the_mesh(tmp_path):
    """Cells reaching behind the eye plane: their footprint is the whole screen, clipped at depth 0."""
    mesh = grid(2)
    cam = Camera(position=[0.7, 0.9, 1.1], focal_point=[2.0, 1.5, 1.2], view_up=[0, 0, 1], view_angle=70)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    _check(mesh, cam, tf, 40, 30, tmp_path, min_alpha=0.3)


def test_view_that_misses_the_mesh(tmp_path):
    mesh = gen.cube_5tets()
    cam = Camera(position=[5, 5, 5], focal_point=[10, 10, 10])  # the mesh is behind the eye
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    st: dict = {}
    v = render_mir(mesh, cam, tf, 32, 32, cache_dir=tmp_path, stats=st)
    assert st["segments"] == 0 and v.image.shape == (32, 32, 4) and not v.image.any()
    assert not v.composite(tf).any()


def test_cache_is_pruned_least_recently_used_first(tmp_path, monkeypatch):
    import os

    from viewer.render.mir_cache import prune_entries

    mesh = gen.cube_5tets()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    views = [render_mir(mesh, _cam(mesh, False, az), tf, 32, 32, cache_dir=tmp_path) for az in (0, 40, 80, 120)]
    for i, v in enumerate(views):
        v.close()
        os.utime(v.path, (1000 + i, 1000 + i))
    render_mir(mesh, _cam(mesh, False, 0), tf, 32, 32, cache_dir=tmp_path).close()  # a hit: touched
    sizes = [v.path.stat().st_size for v in views]
    freed = prune_entries(tmp_path, keep=views[3].path, limit=sum(sizes) - sizes[1])
    left = {p.name for p in tmp_path.glob("*.mir")}
    assert freed == sizes[1] and left == {views[i].path.name for i in (0, 2, 3)}  # LRU went first
    assert prune_entries(tmp_path, keep=views[3].path, limit=0) > 0
    assert [p.name for p in tmp_path.glob("*.mir")] == [views[3].path.name]  # never the one in use
    monkeypatch.setenv("UGVIEW_CACHE_MAX", "1K")  # renders prune as they go
    render_mir(mesh, _cam(mesh, False, 160), tf, 32, 32, cache_dir=tmp_path).close()
    assert len(list(tmp_path.glob("*.mir"))) == 1


@pytest.mark.parametrize("parallel", [False, True], ids=["perspective", "parallel"])
def test_zoomed_in_cells_far_off_screen(parallel, tmp_path):
    """Vertices project hundreds of screens away: no row pruning for them, still exact."""
    mesh = grid(2)
    cam = Camera(position=[0.93, 1.07, -6.0], focal_point=[0.93, 1.07, 1.0], view_up=[0.2, 1, 0],
                 view_angle=0.3, parallel_projection=parallel, parallel_scale=0.02)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    _check(mesh, cam, tf, 24, 24, tmp_path, min_alpha=0.3)


@pytest.mark.parametrize("mesh_name, size", [("holed", 24), ("tet", 200)])
def test_resident_recomposite_equals_streamed(mesh_name, size, tmp_path):
    """From the second composite on the records are resident: with a per-pixel offsets table (many
    records a pixel) or with the binary search (a small mesh in a big image); both equal streaming."""
    mesh = gen.holed_mesh(6) if mesh_name == "holed" else gen.single_tet()
    cam = Camera.reset_to(mesh.bounds).azimuth(30).elevation(15)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    tf2 = TransferFunction(color=tf.color, opacity=[[p[0], min(1.0, 2 * p[1])] for p in tf.opacity],
                           unit_distance=tf.unit_distance)
    with render_mir(mesh, cam, tf, size, size, cache_dir=tmp_path) as view:
        streamed = view.composite(tf2)
        resident = view.composite(tf2)
        assert view._resident is not None
        assert (view._first is not None) == (mesh_name == "holed")
        assert np.array_equal(streamed, resident)
        assert resident[..., 3].max() > 0.05


def test_an_edit_recomposites_only_the_pixels_it_can_change(tmp_path):
    """With the records resident, an edit of part of the transfer function composites again only the
    pixels whose segments' scalars meet the changed rows; the image is bit for bit a whole
    composite's, and the same function again composites nothing."""
    mesh = grid(6)
    lo, hi = mesh.scalar_range
    cam = _cam(mesh, False)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    tf.opacity = [[lo + (hi - lo) * f, a] for f, a in ((0, 0.0), (0.25, 0.3), (0.5, 0.1), (0.75, 0.6), (1, 1.0))]
    edit = TransferFunction.from_dict(tf.to_dict())
    edit.opacity[-1] = [hi, 0.2]  # the top point: only the pixels reaching above the 0.75 point
    view = render_mir(mesh, cam, tf, 48, 40, cache_dir=tmp_path, fields=None)
    view.composite(tf)  # the second composite: records resident
    assert view._resident is not None and view._first is not None
    st: dict = {}
    img = view.composite(edit, stats=st).copy()
    assert 0 < st["composited_pixels"] < 48 * 40
    with MirView(view.path) as fresh:  # whole composites of the edited function, streamed and resident
        whole = [fresh.composite(edit).copy(), fresh.composite(edit).copy()]
    assert np.array_equal(img, whole[0]) and np.array_equal(img, whole[1])
    again: dict = {}
    assert np.array_equal(view.composite(edit, stats=again), img) and again["composited_pixels"] == 0
    back: dict = {}
    other = tf.with_colormap("Viridis")
    with MirView(view.path) as fresh:
        assert np.array_equal(view.composite(other, stats=back), fresh.composite(other))
    assert back["composited_pixels"] == 48 * 40  # every colour changed: every pixel
    view.close()
