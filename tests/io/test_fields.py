"""Several point fields and time steps: the model, .ugm version 2, import and info."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest

from viewer.cli import main
from viewer.errors import UgviewError, UgviewWarning, ValidationError
from viewer.io import load
from viewer.io.container import ContainerWriter
from viewer.io.plot3d import hex_tetrahedra
from viewer.io.ugm import UgmReader, read_ugm, write_ugm
from viewer.model.mesh import LazyFields, TetMesh

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BLUNTFIN = DATA / "bluntfinxyz.bin"


def block(dims=(3, 3, 3)) -> tuple[np.ndarray, np.ndarray]:
    i, j, k = np.meshgrid(*(np.arange(d, dtype=np.float64) for d in dims), indexing="ij")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1)
    return pts, hex_tetrahedra(dims)


def stepped_mesh(steps: int, calls: list[int] | None = None) -> TetMesh:
    """A mesh with fields a, b over ``steps`` steps; step s has a = x + s, b = 10 s + z."""
    pts, cells = block()

    def of(s: int) -> dict[str, np.ndarray]:
        if calls is not None:
            calls.append(s)
        return {"a": pts[:, 0] + s, "b": 10.0 * s + pts[:, 2]}

    first = of(0)
    return TetMesh(pts, cells, first["a"], "a", fields=first, times=[0.5 * s for s in range(steps)],
                   step_fields_of=of)


def test_model_fields_and_select():
    m = stepped_mesh(4)
    assert m.field_names == ["a", "b"] and m.n_steps == 4 and m.times == [0, 0.5, 1.0, 1.5]
    assert m.nearest_step(1.2) == 2 and m.nearest_step(-9) == 0
    s = m.select("b", 3)
    assert s.scalar_name == "b" and s.step == 3
    np.testing.assert_allclose(s.scalar, 30 + m.points[:, 2])
    assert np.shares_memory(s.points, m.points) and np.shares_memory(s.cells, m.cells)  # not copied
    with pytest.raises(IndexError):
        m.step_fields(4)
    single = TetMesh(m.points, m.cells, m.scalar, "a")
    assert list(single.fields) == ["a"] and single.times == [] and single.n_steps == 1


def test_ugm_keeps_every_field_and_step_and_reads_lazily(tmp_path):
    calls: list[int] = []
    m = stepped_mesh(5, calls)
    calls.clear()
    write_ugm(tmp_path / "s.ugm", m)
    assert calls == [1, 2, 3, 4]  # each step fetched once, in order, step 0 from memory
    with UgmReader(tmp_path / "s.ugm") as r:
        assert r.fields == ["a", "b"] and r.times == [0, 0.5, 1.0, 1.5, 2.0] and r.n_steps == 5
        assert r.value_range("b", 4) == (40.0, 42.0)
        np.testing.assert_allclose(r.read_values("a", 2), m.points[:, 0] + 2)
        hash0 = r.meta["content_hash"]
        r.select("b", 3)
        assert r.scalar_name == "b" and r.meta["scalar_range"] == [30.0, 32.0]
        assert r.meta["content_hash"] != hash0  # derived files of another field/step are others
        np.testing.assert_allclose(np.concatenate([s for _, s in r.iter_points(7)]), 30 + m.points[:, 2])
    mesh = read_ugm(tmp_path / "s.ugm", field="b", step=2)
    assert isinstance(mesh.fields, LazyFields) and mesh.fields.loaded() == ["b"]
    np.testing.assert_allclose(mesh.scalar, 20 + m.points[:, 2])
    other = mesh.step_fields(4)
    assert isinstance(other, LazyFields) and other.loaded() == []
    np.testing.assert_allclose(other["a"], m.points[:, 0] + 4)
    assert other.loaded() == ["a"]
    via_load = load(tmp_path / "s.ugm", scalar="a", time=1.4)
    assert via_load.step == 3
    with pytest.raises(UgviewError, match="no field 'c'; it has a, b"):
        load(tmp_path / "s.ugm", scalar="c")
    with pytest.raises(UgviewError, match="no step 5"):
        load(tmp_path / "s.ugm", step=5)


def test_nan_in_a_later_step_is_refused_naming_it(tmp_path):
    m = stepped_mesh(3)
    base = m.step_fields_of

    def bad(s):
        f = dict(base(s))
        if s == 2:
            f["b"] = f["b"].copy()
            f["b"][4] = np.nan
        return f

    m.step_fields_of = bad
    with pytest.raises(ValidationError, match="field 'b' at step 2 is NaN or Inf at 1 vertices"):
        write_ugm(tmp_path / "n.ugm", m)
    assert not (tmp_path / "n.ugm").exists()


def test_one_field_is_still_version_1_and_old_files_read(tmp_path):
    pts, cells = block()
    m = TetMesh(pts, cells, pts[:, 0], "s")
    write_ugm(tmp_path / "one.ugm", m)
    assert (tmp_path / "one.ugm").read_bytes()[8:12] == (1).to_bytes(4, "little")
    old = tmp_path / "old.ugm"  # written as ugview did before fields and steps
    with ContainerWriter(old, "ugm", version=1) as w:
        w.add_array("points", m.points)
        w.add_array("scalar", m.scalar)
        w.add_array("cells", m.cells)
        w.meta.update({"scalar_name": "s"})
    for p in (tmp_path / "one.ugm", old):
        with UgmReader(p) as r:
            assert r.fields == ["s"] and r.times == []
        got = load(p)
        assert list(got.fields) == ["s"] and got.times == []
        np.testing.assert_allclose(got.scalar, pts[:, 0])


def test_import_keeps_every_point_field_and_averages_cell_data(tmp_path, capsys):
    pts, cells = block()
    src = meshio.Mesh(pts, [("tetra", cells)],
                      point_data={"t": pts[:, 0], "u": pts[:, 1] * 2, "v": pts[:, :3].copy()},
                      cell_data={"c": [np.arange(len(cells), dtype=np.float64)]})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        src.write(tmp_path / "f.vtu")
    with pytest.warns(UgviewWarning, match="'c' is cell data; averaged"):
        mesh = load(tmp_path / "f.vtu", scalar="u")
    assert mesh.field_names == ["u", "t", "v", "c"]
    np.testing.assert_allclose(mesh.fields["v"], np.linalg.norm(pts, axis=1), rtol=1e-6)
    assert main(["import", str(tmp_path / "f.vtu"), "-o", str(tmp_path / "f.ugm"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "f.ugm"), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["fields"] == ["t", "u", "v", "c"] and rec["times"] == [] and rec["scalar"] == "t"
    np.testing.assert_allclose(read_ugm(tmp_path / "f.ugm", field="u").scalar, pts[:, 1] * 2)


@pytest.mark.skipif(not BLUNTFIN.exists(), reason="NASA grids missing")
def test_plot3d_import_keeps_q_and_derived_fields(tmp_path, capsys):
    assert main(["import", str(BLUNTFIN), "-o", str(tmp_path / "bf.ugm"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "bf.ugm"), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["scalar"] == "density" and rec["fields"][0] == "density"
    assert {"pressure", "mach_number", "temperature", "entropy", "vorticity_magnitude"} <= set(rec["fields"])
    direct = load(BLUNTFIN)
    again = read_ugm(tmp_path / "bf.ugm", field="mach_number")
    np.testing.assert_array_equal(again.scalar, direct.fields["mach_number"])


# ---------------------------------------------------------------- render --field / --step / --time
@pytest.fixture(scope="module")
def stepped_ugm(tmp_path_factory):
    from viewer.preprocess.generate import demo_mesh

    d = tmp_path_factory.mktemp("stepped")
    base = demo_mesh(3000)
    p = base.points.astype(np.float64)

    def of(s: int) -> dict[str, np.ndarray]:
        return {"a": base.scalar + 0.1 * s, "b": np.sin(3 * p[:, 0] + s) * np.cos(2 * p[:, 1]) + 0.2 * s}

    first = of(0)
    mesh = TetMesh(base.points, base.cells, first["a"], "a", fields=first, times=[0.0, 0.5, 1.0],
                   step_fields_of=of)
    write_ugm(d / "multi.ugm", mesh)
    refs = {}
    for field, step in (("a", 0), ("b", 2)):
        values = of(step)[field]
        refs[field, step] = d / f"ref-{field}{step}.ugm"
        write_ugm(refs[field, step], TetMesh(base.points, base.cells, values, field))
    return d / "multi.ugm", refs


def _render(tmp_path, path, method, *extra, cache="cache"):
    from viewer.render.image import read_png

    out = tmp_path / f"{method}-{abs(hash((str(path), extra))) % 10**8}.png"
    rc = main(["render", str(path), "--method", method, "--size", "48x40", "--azimuth", "25", "--quiet",
               "--cache", str(tmp_path / cache), "-o", str(out), *extra])
    assert rc == 0
    return read_png(out).astype(int)


@pytest.mark.parametrize("method", ["mir", "zsweep", "ooc"])
def test_render_field_and_step_equal_the_one_field_mesh(tmp_path, stepped_ugm, method):
    pytest.importorskip("pyopencl")
    multi, refs = stepped_ugm
    default = _render(tmp_path, multi, method)
    assert np.abs(default - _render(tmp_path, refs["a", 0], method, cache="ref")).max() <= 1
    chosen = _render(tmp_path, multi, method, "--field", "b", "--step", "2")
    want = _render(tmp_path, refs["b", 2], method, cache="ref")
    assert np.abs(chosen - want).max() <= 1
    assert np.abs(chosen - default).max() > 10  # not the default's cached files
    nearest = _render(tmp_path, multi, method, "--field", "b", "--time", "0.9")
    assert np.array_equal(nearest, chosen)


def test_selection_needs_a_ugm_and_known_names(tmp_path, stepped_ugm, capsys):
    multi, refs = stepped_ugm
    vtu = tmp_path / "m.vtu"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.Mesh(*block()[:1], [("tetra", block()[1])], point_data={"s": block()[0][:, 0]}).write(vtu)
    for path, extra, words in ((vtu, ["--field", "s"], "import it into a .ugm first"),
                               (multi, ["--field", "zz"], "no field 'zz'; it has a, b"),
                               (multi, ["--step", "3"], "no step 3")):
        rc = main(["render", str(path), "--quiet", "--cache", str(tmp_path / "c"), "-o",
                   str(tmp_path / "x.png"), *extra])
        assert rc == 2 and words in capsys.readouterr().err
    assert main(["info", str(multi), "--json", "--field", "b", "--time", "0.6"]) == 0
    rec = json.loads(capsys.readouterr().out)
    with UgmReader(multi) as r:
        assert rec["scalar"] == "b" and rec["scalar_range"] == pytest.approx(list(r.value_range("b", 1)))
    assert rec["times"] == [0.0, 0.5, 1.0] and rec["fields"] == ["a", "b"]
