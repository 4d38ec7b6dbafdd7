"""The Python API (viewer.render, viewer.load, viewer.Camera, viewer.TransferFunction) and the doctests."""

from __future__ import annotations

import doctest
import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import viewer
from viewer.errors import UgviewError
from viewer.render.image import read_png

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from viewer.io.ugm import write_ugm
    from viewer.preprocess.generate import demo_mesh

    mesh = demo_mesh(4000)
    path = tmp_path_factory.mktemp("api") / "demo.ugm"
    write_ugm(path, mesh)
    return path, mesh


def _cli_png(path, tmp_path, *args):
    from viewer.cli import main

    out = tmp_path / f"cli-{len(list(tmp_path.iterdir()))}.png"
    assert main(["render", str(path), "--quiet", "-o", str(out), *args]) == 0
    return read_png(out)


@pytest.mark.parametrize("method", ["zsweep", "mir"])
def test_render_equals_the_command_lines_png(demo, tmp_path, method):
    path, mesh = demo
    cache = tmp_path / "cache"
    cli = _cli_png(path, tmp_path, "--method", method, "--size", "48x36", "--cache", str(cache))
    img = viewer.render(str(path), size=(48, 36), method=method, memory="64M", cache=cache)
    assert img.dtype == np.uint8 and img.shape == (36, 48, 3)
    assert np.array_equal(img, cli)
    assert img.mean() > 5
    # a TetMesh and a meshio.Mesh of the same mesh give the same image
    assert np.array_equal(viewer.render(mesh, size=(48, 36), method=method, cache=cache), cli)
    meshio = pytest.importorskip("meshio")
    mm = meshio.Mesh(mesh.points, [("tetra", mesh.cells)], point_data={mesh.scalar_name: mesh.scalar})
    assert np.array_equal(viewer.render(mm, size=(48, 36), method=method, cache=cache), cli)


def test_camera_tf_and_alpha_as_the_command_line(demo, tmp_path):
    path, mesh = demo
    cam = viewer.Camera.reset_to(mesh.bounds).azimuth(30).elevation(20).orthogonalize_view_up()
    tf = viewer.TransferFunction.from_preset("Viridis", mesh.scalar_range, mesh.bounds)
    cam.save(tmp_path / "cam.json")
    tf.save(tmp_path / "tf.json")
    cli = _cli_png(path, tmp_path, "--method", "zsweep", "--size", "40x30", "--camera", str(tmp_path / "cam.json"),
                   "--tf", str(tmp_path / "tf.json"))
    for c, t in ((cam, tf), (cam.to_dict(), tf.to_dict())):
        assert np.array_equal(viewer.render(path, camera=c, tf=t, size=(40, 30), method="zsweep"), cli)
    npy = tmp_path / "a.npy"
    from viewer.cli import main

    assert main(["render", str(path), "--method", "zsweep", "--size", "40x30", "--camera", str(tmp_path / "cam.json"),
                 "--quiet", "-o", str(npy)]) == 0
    rgba = viewer.render(path, camera=cam, size=(40, 30), method="zsweep", alpha=True)
    assert rgba.dtype == np.float32 and rgba.shape == (30, 40, 4)
    assert np.array_equal(rgba, np.load(npy))


def test_clear_errors(demo):
    path, mesh = demo
    with pytest.raises(UgviewError, match="no field 'pressure'"):
        viewer.render(mesh, field="pressure", size=(8, 8))
    with pytest.raises(UgviewError, match="'pressure'"):  # the .ugm reader's words
        viewer.render(path, field="pressure", size=(8, 8))
    with pytest.raises(UgviewError, match="no step 3"):
        viewer.render(mesh, step=3, size=(8, 8))
    with pytest.raises(UgviewError, match="step"):
        viewer.render(path, step=3, size=(8, 8))
    with pytest.raises(UgviewError, match="size"):
        viewer.render(mesh, size=(0, 8))
    with pytest.raises(UgviewError, match="memory"):
        viewer.render(mesh, memory="lots")
    with pytest.raises(UgviewError, match="cannot render a dict"):
        viewer.render({"points": 1})
    with pytest.raises(UgviewError, match="unknown render method"):
        viewer.render(mesh, method="fast", size=(8, 8))

    class Comm:
        def __init__(self, n):
            self.n = n

        def Get_size(self):  # noqa: N802 - mpi4py's name
            return self.n

    with pytest.raises(UgviewError, match="must be an mpi4py communicator"):  # tests/render/test_mpi.py runs MPI
        viewer.render(mesh, comm=Comm(4), size=(8, 8))
    assert viewer.render(mesh, comm=Comm(1), size=(8, 6), method="zsweep").shape == (6, 8, 3)
    # the default field and step are accepted by name
    assert viewer.render(mesh, field=mesh.scalar_name, step=0, size=(8, 6), method="zsweep").shape == (6, 8, 3)


def test_pyvista_grid_if_installed(demo):
    pv = pytest.importorskip("pyvista")
    _, mesh = demo
    grid = pv.UnstructuredGrid({pv.CellType.TETRA: mesh.cells}, mesh.points)
    grid.point_data[mesh.scalar_name] = mesh.scalar
    assert np.array_equal(viewer.render(grid, size=(24, 16), method="zsweep"),
                          viewer.render(mesh, size=(24, 16), method="zsweep"))


def test_import_viewer_needs_no_gui_and_no_numpy():
    code = ("import sys, viewer; assert callable(viewer.render); "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('numpy', 'moderngl', 'glfw', 'imgui_bundle')]; "
            "assert not bad, bad; print(viewer.TransferFunction.__name__, viewer.Camera.__name__)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["TransferFunction", "Camera"]


# ----------------------------------------------------------------- doctests
def _modules_with_examples() -> list[str]:
    out = []
    for p in sorted((ROOT / "viewer").rglob("*.py")):
        if ">>>" in p.read_text():
            out.append(".".join(p.relative_to(ROOT).with_suffix("").parts))
    return out


@pytest.mark.parametrize("name", _modules_with_examples())
def test_module_examples(name):
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.failed == 0, f"{name}: {res.failed} of {res.attempted} examples failed"


@pytest.mark.parametrize("doc", sorted((ROOT / "docs").glob("*.md")), ids=lambda p: p.name)
def test_docs_examples(doc, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    res = doctest.testfile(str(doc), module_relative=False,
                           optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.failed == 0, f"{doc.name}: {res.failed} of {res.attempted} examples failed"


def test_field_of_a_multi_field_file_as_the_command_line(demo, tmp_path):
    from viewer.io.ugm import write_ugm
    from viewer.model import TetMesh

    _, mesh = demo
    two = TetMesh(mesh.points, mesh.cells, mesh.scalar, "demo", {},
                  fields={"demo": mesh.scalar, "height": mesh.points[:, 2].astype(np.float32)})
    path = tmp_path / "two.ugm"
    write_ugm(path, two)
    cli = _cli_png(path, tmp_path, "--method", "zsweep", "--size", "32x24", "--field", "height")
    assert np.array_equal(viewer.render(path, field="height", size=(32, 24), method="zsweep"), cli)
    assert np.array_equal(viewer.render(two, field="height", size=(32, 24), method="zsweep"), cli)
    assert not np.array_equal(viewer.render(two, size=(32, 24), method="zsweep"), cli)


def test_view_opens_the_window_on_a_mesh(demo, tmp_path, monkeypatch):
    """The wiring of viewer.view (the window itself is tested with a display in test_app_window)."""
    import viewer.app.window as window

    monkeypatch.setenv("UGVIEW_CACHE", str(tmp_path / "cache"))
    opened = []

    class FakeApp:
        def __init__(self, scene, session, *, visible=True):
            opened.append((scene, session, visible))

        def run(self):
            opened.append("ran")

        def close(self):
            opened.append("closed")

    monkeypatch.setattr(window, "ViewerApp", FakeApp)
    path, mesh = demo
    tf = viewer.TransferFunction.from_preset("Viridis", mesh.scalar_range)
    viewer.view(mesh, tf=tf, method="mir", size=(320, 200))
    scene, session, visible = opened[0]
    assert opened[1:] == ["ran", "closed"] and visible
    assert scene.n_cells == mesh.n_cells and Path(scene.path).exists() and Path(scene.path).suffix == ".ugm"
    assert session.method == "mir" and session.size == (320, 200) and session.tf == tf
    opened.clear()
    viewer.view(path)
    assert opened[0][0].path == path and opened[0][1].input == str(path)


@pytest.mark.parametrize("scale", [1e-13, 1e14])
def test_a_mesh_at_an_extreme_scale_renders_the_unit_size_image(scale, tmp_path):
    """The Python API moves a mesh the float32 renderers cannot resolve to unit size, as
    ``ugview render`` does (viewer.render.limits), for a TetMesh and for a file."""
    import numpy as np

    import viewer
    from viewer.io.ugm import write_ugm
    from viewer.model import TetMesh
    from viewer.preprocess.generate import demo_mesh

    m = demo_mesh(2000)
    big = TetMesh(m.points.astype(np.float64) * scale, m.cells, m.scalar, m.scalar_name)
    want = viewer.render(m, size=(40, 32), method="zsweep")
    got = viewer.render(big, size=(40, 32), method="zsweep")
    assert want[..., :].max() > 20 and np.abs(got.astype(int) - want).max() <= 1
    path = tmp_path / "scaled.ugm"
    write_ugm(path, big)
    got_file = viewer.render(path, size=(40, 32), method="zsweep", cache=tmp_path / "cache")
    assert np.abs(got_file.astype(int) - want).max() <= 1
