"""One image, three methods: ZSweep, out-of-core ZSweep and MIR agree within 1/255 at every pixel
on Blunt Fin and Combustion Chamber at 512 x 512 from three views."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from viewer.model import Camera, TransferFunction

pytest.importorskip("pyopencl")

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
SETS = {"bluntfin": ("bluntfinxyz.bin", "bluntfinq.bin"), "comb": ("combxyz.bin", "combq.bin")}
VIEWS = [(0.0, 0.0, False), (60.0, 30.0, False), (-125.0, -25.0, True)]  # azimuth, elevation, parallel
SIZE = 512
TOL = 1 / 255


@pytest.fixture(scope="module", params=sorted(SETS))
def dataset(request, tmp_path_factory):
    import warnings

    from viewer.io import load
    from viewer.preprocess.metacells import build_metacells

    xyz, q = (DATA / f for f in SETS[request.param])
    if not xyz.exists() or not q.exists():
        pytest.skip(f"NASA grid {xyz.name} not found in {DATA}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mesh = load(xyz, q=q)
    ugc = tmp_path_factory.mktemp(request.param) / "m.ugc"
    build_metacells(mesh, ugc, progress=False)
    return request.param, mesh, ugc


@pytest.mark.slow
@pytest.mark.parametrize("view", VIEWS, ids=[f"az{a:g}-el{e:g}{'-par' if p else ''}" for a, e, p in VIEWS])
def test_three_methods_agree(dataset, view, tmp_path):
    mir = pytest.importorskip("viewer.render.mir")
    from viewer.render.ooc import render_ooc
    from viewer.render.zsweep import render_zsweep

    name, mesh, ugc = dataset
    az, el, parallel = view
    cam = Camera.reset_to(mesh.bounds).azimuth(az).elevation(el)
    cam.parallel_projection = parallel
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    zs = render_zsweep(mesh, cam, tf, SIZE, SIZE)
    oc = render_ooc(ugc, cam, tf, SIZE, SIZE)
    view_m = mir.render_mir(mesh, cam, tf, SIZE, SIZE, cache_dir=tmp_path)
    mi = view_m.image
    view_m.close()
    assert zs[..., 3].max() > 0.2 and (zs[..., 3] > 0.01).mean() > 0.1, "the view must show the data"
    assert np.abs(zs - oc).max() < TOL
    assert np.abs(zs - mi).max() < TOL
    assert np.abs(oc - mi).max() < TOL


SMALL = {"demo": lambda g: g.demo_mesh(3000), "holed": lambda g: g.holed_mesh(6)}


@pytest.mark.parametrize("name", sorted(SMALL))
def test_three_methods_agree_small_meshes(name, cl_variant, tmp_path):
    """The same agreement on small non-convex meshes with holes, in both kernel variants."""
    from viewer.preprocess import generate
    from viewer.preprocess.metacells import build_metacells
    from viewer.render.mir import render_mir
    from viewer.render.ooc import render_ooc
    from viewer.render.zsweep import render_zsweep

    mesh = SMALL[name](generate)
    ugc = tmp_path / "m.ugc"
    build_metacells(mesh, ugc, vertices_per_metacell=200, progress=False)
    for az, el, parallel in VIEWS:
        cam = Camera.reset_to(mesh.bounds).azimuth(az).elevation(el)
        cam.parallel_projection = parallel
        tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
        zs = render_zsweep(mesh, cam, tf, 72, 64, tile=16)
        oc = render_ooc(ugc, cam, tf, 72, 64, tile=16)
        view = render_mir(mesh, cam, tf, 72, 64, cache_dir=tmp_path / "cache")
        mi = view.image
        view.close()
        assert zs[..., 3].max() > 0.2
        assert np.abs(zs - oc).max() < TOL
        assert np.abs(zs - mi).max() < TOL
