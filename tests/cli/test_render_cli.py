"""``ugview render / composite / devices`` end to end."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from viewer.cli import main
from viewer.model import Camera, TransferFunction
from viewer.preprocess import generate as gen
from viewer.render.image import read_png, to_rgb8

pytest.importorskip("pyopencl")

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from viewer.io.ugm import write_ugm

    d = tmp_path_factory.mktemp("demo")
    mesh = gen.demo_mesh(4000)
    write_ugm(d / "demo.ugm", mesh)
    return d / "demo.ugm", mesh


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viewer.cli", *argv], capture_output=True, text=True)


def test_render_demo_png_and_stats(demo, tmp_path):
    from viewer.render.mir import render_mir

    path, mesh = demo
    out, st = tmp_path / "demo.png", tmp_path / "st.json"
    rc = main(["render", str(path), "--method", "mir", "--size", "96x64", "--azimuth", "30",
               "--elevation", "20", "--cache", str(tmp_path / "c"), "--stats", str(st), "--quiet", "-o", str(out)])
    assert rc == 0
    img = read_png(out)
    assert img.shape == (64, 96, 3)
    stats = json.loads(st.read_text())
    for k in ("seconds", "phases", "segments", "peak_rss_mb", "disk_bytes", "device", "cache_entry"):
        assert k in stats
    assert set(stats["phases"]) == {"project", "sort", "composite"} and stats["segments"] > 1000
    assert Path(stats["cache_entry"]).exists() and stats["disk_bytes"] > 20 * stats["segments"]
    # the PNG is the MIR image over the background, camera and TF the CLI's defaults
    cam = Camera.reset_to(mesh.bounds).azimuth(30).elevation(20).orthogonalize_view_up()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    want = to_rgb8(render_mir(mesh, cam, tf, 96, 64, cache_dir=tmp_path / "d").image, tf.background)
    assert np.abs(img.astype(int) - want).max() <= 1
    assert img.mean() > 5  # not blank


def test_composite_equals_fresh_render(demo, tmp_path):
    path, mesh = demo
    c = str(tmp_path / "c")
    st = tmp_path / "st.json"
    assert main(["render", str(path), "--method", "mir", "--size", "80x60", "--cache", c, "--quiet",
                 "--stats", str(st), "-o", str(tmp_path / "a.png")]) == 0
    entry = json.loads(st.read_text())["cache_entry"]
    tf2 = TransferFunction.default(mesh.scalar_range, mesh.bounds).with_colormap("Viridis")
    tf2.background = [0.2, 0.2, 0.3]
    tf2.save(tmp_path / "tf2.json")
    st2 = tmp_path / "st2.json"
    assert main(["composite", entry, "--tf", str(tmp_path / "tf2.json"), "--stats", str(st2), "--quiet",
                 "-o", str(tmp_path / "re.png")]) == 0
    assert main(["render", str(path), "--method", "mir", "--size", "80x60", "--cache", str(tmp_path / "fresh"),
                 "--tf", str(tmp_path / "tf2.json"), "--quiet", "-o", str(tmp_path / "fresh.png")]) == 0
    assert np.array_equal(read_png(tmp_path / "re.png"), read_png(tmp_path / "fresh.png"))
    assert not np.array_equal(read_png(tmp_path / "re.png"), read_png(tmp_path / "a.png"))
    s2 = json.loads(st2.read_text())
    assert s2["phases"]["project"] == 0 and s2["phases"]["sort"] == 0


def test_composite_refuses_stale_and_foreign(demo, tmp_path):
    from viewer.preprocess.normalize import normalize

    path, mesh = demo
    ugn = tmp_path / "m.ugn"
    normalize(mesh, ugn, progress=False)
    st = tmp_path / "st.json"
    assert main(["render", str(ugn), "--method", "mir", "--size", "32x32", "--cache", str(tmp_path / "c"),
                 "--quiet", "--stats", str(st), "-o", str(tmp_path / "a.png")]) == 0
    entry = json.loads(st.read_text())["cache_entry"]
    tfp = tmp_path / "tf.json"
    TransferFunction.default(mesh.scalar_range).save(tfp)
    r = _run("composite", str(ugn), "--tf", str(tfp), "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "expected .mir" in r.stderr
    mesh.scalar[:] *= 0.5  # the mesh changes under the entry
    normalize(mesh, ugn, progress=False)
    r = _run("composite", entry, "--tf", str(tfp), "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2 and "stale" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("args, message", [
    (["--size", "0x64"], "must be positive"),
    (["--size", "-5"], "must be positive"),
    (["--camera", "BADCAM"], "not valid JSON"),
    (["--tf", "BADTF"], "NaN"),
])
def test_bad_input_one_line_exit_2(demo, tmp_path, args, message):
    (tmp_path / "cam.json").write_text("{ not json")
    (tmp_path / "tf.json").write_text('{"color": [[0, 1, 1, 1]], "opacity": [[0, NaN], [1, 1]]}')
    args = [a.replace("BADCAM", str(tmp_path / "cam.json")).replace("BADTF", str(tmp_path / "tf.json"))
            for a in args]
    r = _run("render", str(demo[0]), "--method", "mir", "--cache", str(tmp_path / "c"), *args,
             "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("ugview: error:") and r.stderr.count("\n") == 1 and message in r.stderr
    assert not (tmp_path / "x.png").exists()


def test_not_enough_disk(demo, tmp_path, monkeypatch, capsys):
    import shutil

    import viewer.render.mir_build as mir

    real = shutil.disk_usage
    monkeypatch.setattr(mir.shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    rc = main(["render", str(demo[0]), "--method", "mir", "--size", "64x64", "--cache", str(tmp_path / "c"),
               "--quiet", "-o", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert rc == 2 and "not enough free disk" in err and "need about" in err
    assert not (tmp_path / "x.png").exists() and not list((tmp_path / "c").glob("*.mir"))


def test_devices_marks_the_chosen_one():
    r = _run("devices")
    assert r.returncode == 0
    lines = r.stdout.splitlines()
    assert lines and sum(line.startswith("*") for line in lines) == 1


def test_npy_format_and_alpha(demo, tmp_path):
    path, _ = demo
    c = str(tmp_path / "c")
    assert main(["render", str(path), "--method", "mir", "--size", "40x30", "--cache", c, "--quiet",
                 "--format", "npy", "-o", str(tmp_path / "x.npy")]) == 0
    assert main(["render", str(path), "--method", "mir", "--size", "40x30", "--cache", c, "--quiet",
                 "--alpha", "-o", str(tmp_path / "x.png")]) == 0
    arr = np.load(tmp_path / "x.npy")
    rgba = read_png(tmp_path / "x.png")
    assert arr.shape == (30, 40, 4) and rgba.shape == (30, 40, 4)
    assert np.abs(rgba[..., 3].astype(int) - np.round(arr[..., 3] * 255)).max() <= 1


@pytest.mark.skipif(not (DATA / "bluntfinxyz.bin").exists(), reason="NASA data not present")
def test_blunt_fin_end_to_end(tmp_path):
    out, st = tmp_path / "bf.png", tmp_path / "st.json"
    r = _run("render", str(DATA / "bluntfinxyz.bin"), "--method", "mir", "--size", "160x120", "--azimuth", "40",
             "--elevation", "20", "--cache", str(tmp_path / "c"), "--stats", str(st), "-o", str(out))
    assert r.returncode == 0, r.stderr
    img = read_png(out)
    stats = json.loads(st.read_text())
    assert img.shape == (120, 160, 3) and stats["segments"] > 100_000
    lit = img.max(axis=2) > 20
    assert 0.15 < lit.mean() < 0.9  # the fin's block fills part of the frame, not all of it
    assert not lit[0].any() and not lit[-1].any()  # framed with a margin, like VTK's ResetCamera


def test_methods_agree_and_auto_picks_zsweep_for_a_small_mesh(demo, tmp_path):
    path, _ = demo
    imgs = {}
    for method in ("auto", "mir", "zsweep", "ooc"):
        st = tmp_path / f"{method}.json"
        try:
            rc = main(["render", str(path), "--method", method, "--size", "48x40", "--cache", str(tmp_path / "c"),
                       "--quiet", "--stats", str(st), "-o", str(tmp_path / f"{method}.png")])
        except ModuleNotFoundError:  # a renderer that has not landed
            continue
        assert rc == 0
        imgs[method] = read_png(tmp_path / f"{method}.png").astype(int)
        if method == "auto":
            assert json.loads(st.read_text())["method"] == "zsweep"
    for method, img in imgs.items():
        assert np.abs(img - imgs["mir"]).max() <= 1, method


def test_ugn_needs_mir(demo, tmp_path):
    from viewer.preprocess.normalize import normalize

    ugn = tmp_path / "m.ugn"
    normalize(demo[1], ugn, progress=False)
    r = _run("render", str(ugn), "--method", "zsweep", "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2 and "--method mir" in r.stderr and r.stderr.count("\n") == 1


@pytest.mark.parametrize("method", ["zsweep", "ooc"])
def test_zsweep_renders_report_progress_in_percent(demo, tmp_path, method):
    """The window's export reads `NN%|` from the render's stderr: ZSweep counts tiles like MIR rows."""
    path, _ = demo
    env = dict(os.environ, UGVIEW_PROGRESS="1")
    r = subprocess.run([sys.executable, "-m", "viewer.cli", "render", str(path), "--method", method, "--size", "96x96",
                        "--tile", "16", "--cache", str(tmp_path / "c"), "-o", str(tmp_path / "p.png")],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert re.search(r"render:\s+\d{1,3}%\|", r.stderr), r.stderr[-500:]


def test_exit_while_opencl_still_starts_is_clean():
    """A command that fails while the OpenCL prewarm thread still starts OpenCL or builds a kernel
    keeps its own exit code and a clean stderr (the thread is joined at exit; as a daemon it was
    once unwound inside the driver at shutdown: "terminate called without an active exception",
    exit -6, seen in `test_ooc.py::test_command_line_errors_and_render`)."""
    code = ("import random, sys, time\n"
            "from viewer.render.cl import opencl, prewarm\n"
            "def build(rt):\n"
            "    src = '__kernel void k(__global float *o) { o[0] = %r; }' % random.random()\n"
            "    opencl().Program(rt.context, src).build()\n"
            "    return []\n"
            "prewarm(build)\n"
            "time.sleep(float(sys.argv[1]))\n"
            "sys.exit(2)\n")
    for delay in ("0", "0.05", "0.15"):  # exit before, while and after OpenCL starts
        r = subprocess.run([sys.executable, "-c", code, delay], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "terminate" not in r.stderr, r.stderr[-300:]
