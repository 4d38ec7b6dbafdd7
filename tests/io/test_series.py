"""Time series readers: .pvd, XDMF with time, numbered file sets, PLOT3D Q files; into one .ugm."""

from __future__ import annotations

import json
import sys
import tracemalloc
import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest

from viewer.cli import main
from viewer.errors import UgviewError
from viewer.io import kind_of, load
from viewer.io.plot3d import hex_tetrahedra
from viewer.io.ugm import UgmReader


def block(dims=(4, 3, 3)) -> tuple[np.ndarray, np.ndarray]:
    i, j, k = np.meshgrid(*(np.arange(d, dtype=np.float64) for d in dims), indexing="ij")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1)
    return pts, hex_tetrahedra(dims)


def step_values(pts: np.ndarray, t: float) -> dict[str, np.ndarray]:
    return {"temp": pts[:, 0] + 10 * t, "rho": pts[:, 2] * (1 + t)}


def write_vtu(path: Path, pts: np.ndarray, cells: np.ndarray, t: float) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.Mesh(pts, [("tetra", cells)], point_data=step_values(pts, t)).write(path)
    return path


def run(capsys, *args) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def info(capsys, path: Path) -> dict:
    rc, out, _ = run(capsys, "info", path, "--json")
    assert rc == 0
    return json.loads(out)


def check_steps(ugm: Path, pts: np.ndarray, times: list[float]) -> None:
    with UgmReader(ugm) as r:
        assert r.times == times and r.fields == ["temp", "rho"]
        for s, t in enumerate(times):
            for name, want in step_values(pts, t).items():
                np.testing.assert_allclose(r.read_values(name, s), want, rtol=1e-6)


def test_pvd_collection_imports_every_step(tmp_path, capsys):
    pts, cells = block()
    times = [0.0, 0.5, 1.25]
    for k, t in enumerate(times):
        write_vtu(tmp_path / f"f{k}.vtu", pts, cells, t)
    entries = "".join(f'<DataSet timestep="{t}" part="0" file="f{k}.vtu"/>\n'
                      for k, t in reversed(list(enumerate(times))))  # listed out of order
    pvd = tmp_path / "run.pvd"
    pvd.write_text(f'<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n<Collection>\n'
                   f"{entries}</Collection>\n</VTKFile>\n")
    assert kind_of(pvd) == "series"
    rc, out, _ = run(capsys, "import", pvd, "-o", tmp_path / "run.ugm")
    assert rc == 0 and "3 steps" in out
    check_steps(tmp_path / "run.ugm", pts, times)
    rec = info(capsys, tmp_path / "run.ugm")
    assert rec["times"] == times and rec["fields"] == ["temp", "rho"]
    mesh = load(pvd, step=2)
    np.testing.assert_allclose(mesh.scalar, pts[:, 0] + 12.5, rtol=1e-6)


def test_xdmf_time_series_imports_every_step(tmp_path, capsys):
    pts, cells = block()
    times = [0.0, 0.25, 0.75]
    path = tmp_path / "ts.xdmf"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with meshio.xdmf.TimeSeriesWriter(path, data_format="XML") as w:
            w.write_points_cells(pts, [("tetra", cells)])
            for t in times:
                w.write_data(t, point_data=step_values(pts, t))
    assert kind_of(path) == "series"
    assert run(capsys, "import", path, "-o", tmp_path / "ts.ugm", "--quiet")[0] == 0
    check_steps(tmp_path / "ts.ugm", pts, times)
    assert info(capsys, tmp_path / "ts.ugm")["times"] == times


def test_numbered_file_set_in_numeric_order(tmp_path, capsys):
    pts, cells = block()
    for n in (1, 2, 10):
        write_vtu(tmp_path / f"step_{n}.vtu", pts, cells, float(n))
    assert run(capsys, "import", "--series", tmp_path / "step_*.vtu", "-o", tmp_path / "s.ugm", "--quiet")[0] == 0
    check_steps(tmp_path / "s.ugm", pts, [1.0, 2.0, 10.0])  # 10 after 2, not after 1
    rc, _, err = run(capsys, "import", "--series", tmp_path / "none_*.vtu", "-o", tmp_path / "n.ugm")
    assert rc == 2 and "no file matches" in err


def test_a_step_with_other_geometry_is_refused(tmp_path, capsys):
    pts, cells = block()
    write_vtu(tmp_path / "a_0.vtu", pts, cells, 0.0)
    p2, c2 = block((3, 3, 3))
    write_vtu(tmp_path / "a_1.vtu", p2, c2, 1.0)
    rc, _, err = run(capsys, "import", "--series", tmp_path / "a_*.vtu", "-o", tmp_path / "a.ugm")
    assert rc == 2 and "step 1" in err and "share their geometry" in err
    assert not (tmp_path / "a.ugm").exists()


def test_plot3d_q_files_are_a_time_series(tmp_path, capsys):
    dims = (3, 3, 2)
    pts, _ = block(dims)
    n = len(pts)
    (tmp_path / "gxyz.bin").write_bytes(np.array(dims, ">i4").tobytes() + pts.T.astype(">f4").tobytes())
    for k, t in enumerate((0.0, 0.1, 0.2)):
        q = np.vstack([np.full(n, 1.0 + k), np.zeros((3, n)), np.full(n, 3.0)])
        (tmp_path / f"flow_{k}.q").write_bytes(np.array(dims, ">i4").tobytes()
                                              + np.array([0.5, 0, 1e6, t], ">f4").tobytes()
                                              + q.astype(">f4").tobytes())
    assert run(capsys, "import", tmp_path / "gxyz.bin", "--q", tmp_path / "flow_*.q", "-o",
               tmp_path / "g.ugm", "--quiet")[0] == 0
    with UgmReader(tmp_path / "g.ugm") as r:
        np.testing.assert_allclose(r.times, [0.0, 0.1, 0.2], rtol=1e-6)
        np.testing.assert_allclose(r.read_values("density", 2), 3.0)
        assert "pressure" in r.fields


def _import_peak(folder: Path, steps: int, pts: np.ndarray, cells: np.ndarray) -> int:
    for k in range(steps):
        write_vtu(folder / f"m_{k}.vtu", pts, cells, float(k))
    from viewer.io.series import expand_pattern
    from viewer.io.ugm import write_ugm

    tracemalloc.start()
    try:
        files = expand_pattern(str(folder / "m_*.vtu"))
        write_ugm(folder / "m.ugm", load(files[0], series=files))
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_series_import_memory_does_not_grow_with_steps(tmp_path):
    pts, cells = block((30, 30, 30))  # 27,000 vertices: 216 KB of values a step
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    few = _import_peak(tmp_path / "a", 3, pts, cells)
    many = _import_peak(tmp_path / "b", 15, pts, cells)
    with UgmReader(tmp_path / "b" / "m.ugm") as r:
        assert r.n_steps == 15
    assert many - few < 1 << 20, (few, many)  # 12 more steps would add 2.6 MB if all were held


def test_multi_part_pvd_is_refused(tmp_path):
    pts, cells = block()
    write_vtu(tmp_path / "p0.vtu", pts, cells, 0.0)
    (tmp_path / "m.pvd").write_text('<VTKFile type="Collection"><Collection>'
                                    '<DataSet timestep="0" part="0" file="p0.vtu"/>'
                                    '<DataSet timestep="0" part="1" file="p0.vtu"/>'
                                    "</Collection></VTKFile>")
    with pytest.raises(UgviewError, match="multi-part"):
        load(tmp_path / "m.pvd")


# ---------------------------------------------------------------- ugview animate
@pytest.fixture(scope="module")
def wave(tmp_path_factory):
    from viewer.io.ugm import write_ugm
    from viewer.model.mesh import TetMesh
    from viewer.model.transfer import TransferFunction
    from viewer.preprocess.generate import demo_mesh

    d = tmp_path_factory.mktemp("wave")
    base = demo_mesh(3000)
    p = base.points.astype(np.float64)

    def of(s):
        return {"a": np.sin(3 * p[:, 0] + 0.8 * s) * np.cos(2 * p[:, 1])}

    first = of(0)
    write_ugm(d / "wave.ugm", TetMesh(base.points, base.cells, first["a"], "a", fields=first,
                                      times=[0.1 * s for s in range(4)], step_fields_of=of))
    TransferFunction.default((-1.0, 1.0), base.bounds).save(d / "tf.json")
    return d / "wave.ugm", d / "tf.json"


def _png(path):
    from viewer.render.image import read_png

    return read_png(path).astype(int)


def test_animate_steps_equal_render_of_each_step(tmp_path, wave, capsys):
    pytest.importorskip("pyopencl")
    ugm, tf = wave
    common = ["--size", "40x32", "--tf", str(tf), "--cache", str(tmp_path / "c"), "--quiet"]
    assert main(["animate", str(ugm), "--steps", "1:4", "--method", "zsweep", *common, "-o",
                 str(tmp_path / "frames")]) == 0
    frames = sorted((tmp_path / "frames").glob("frame_*.png"))
    assert [f.name for f in frames] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    for k, step in enumerate((1, 2, 3)):
        assert main(["render", str(ugm), "--step", str(step), "--method", "zsweep", *common, "-o",
                     str(tmp_path / f"r{step}.png")]) == 0
        assert np.array_equal(_png(frames[k]), _png(tmp_path / f"r{step}.png"))
    assert not np.array_equal(_png(frames[0]), _png(frames[2]))  # the steps differ
    assert main(["animate", str(ugm), "--orbit", "90", "--frames", "3", "--step", "2", "--method", "zsweep",
                 *common, "-o", str(tmp_path / "orbit")]) == 0
    assert main(["render", str(ugm), "--step", "2", "--azimuth", "30", "--method", "zsweep", *common,
                 "-o", str(tmp_path / "o30.png")]) == 0
    assert np.array_equal(_png(tmp_path / "orbit" / "frame_0001.png"), _png(tmp_path / "o30.png"))


def test_animate_mp4_and_without_imageio_ffmpeg(tmp_path, wave, capsys, monkeypatch):
    pytest.importorskip("pyopencl")
    ugm, tf = wave
    common = ["--size", "40x32", "--tf", str(tf), "--cache", str(tmp_path / "c"), "--quiet"]
    try:
        import imageio_ffmpeg
    except ImportError:  # the movie extra is not installed: only the refusal below is checked
        imageio_ffmpeg = None
    if imageio_ffmpeg is not None:
        assert main(["animate", str(ugm), *common, "-o", str(tmp_path / "m.mp4")]) == 0
        reader = imageio_ffmpeg.read_frames(str(tmp_path / "m.mp4"))
        meta = next(reader)
        assert tuple(meta["size"]) == (40, 32) and sum(1 for _ in reader) == 4
    capsys.readouterr()
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    assert main(["animate", str(ugm), *common, "-o", str(tmp_path / "n.mp4")]) == 2
    assert "imageio-ffmpeg" in capsys.readouterr().err and not (tmp_path / "n.mp4").exists()
    assert main(["animate", str(ugm), "--steps", "7:9", *common, "-o", str(tmp_path / "x")]) == 2
    assert "no step of 0..3" in capsys.readouterr().err


def test_info_reads_a_q_pattern_as_steps(tmp_path, capsys):
    dims = (3, 3, 2)
    pts, _ = block(dims)
    n = len(pts)
    (tmp_path / "gxyz.bin").write_bytes(np.array(dims, ">i4").tobytes() + pts.T.astype(">f4").tobytes())
    for k in range(2):
        q = np.vstack([np.full(n, 1.0 + k), np.zeros((3, n)), np.full(n, 3.0)])
        (tmp_path / f"q{k}.bin").write_bytes(np.array(dims, ">i4").tobytes()
                                             + np.array([0.5, 0, 1e6, 0.5 * k], ">f4").tobytes()
                                             + q.astype(">f4").tobytes())
    rc, out, _ = run(capsys, "info", tmp_path / "gxyz.bin", "--q", tmp_path / "q*.bin", "--json", "--step", "1")
    rec = json.loads(out)
    assert rc == 0 and rec["times"] == [0.0, 0.5] and rec["scalar_range"] == [2.0, 2.0]
