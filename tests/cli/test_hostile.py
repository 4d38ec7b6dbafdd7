"""Issue 11, hostile input and faults: one test (or a few) per numbered defect.

Each case ends in a correct result or one ``ugview: error:`` line with exit status 2, and
never changes a file the user had. Most run the CLI in-process; signals need a child.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from viewer.cli import main
from viewer.io.ugm import write_ugm
from viewer.preprocess.generate import demo_mesh

UGVIEW = [sys.executable, "-m", "viewer.cli"]
SCRIPT = Path(sys.executable).with_name("ugview")  # the console script (its start-up is what SIGINT hits)
TF = {"color": [[0, 0, 0, 1], [1, 1, 0, 0]], "opacity": [[0, 0], [1, 1]], "unit_distance": 1.0}


def run(capsys, *args) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err.strip().splitlines()


def one_error(rc: int, err: list[str], *words: str) -> None:
    assert rc == 2, err
    errors = [e for e in err if not e.startswith("ugview: warning:")]
    assert len(errors) == 1 and errors[0].startswith("ugview: error: "), err
    for w in words:
        assert w.lower() in errors[0].lower(), (w, errors[0])


def digest(p: Path) -> bytes:
    return p.read_bytes()


@pytest.fixture(scope="module")
def meshes(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("meshes")
    write_ugm(d / "a.ugm", demo_mesh(1500), source="test a")
    write_ugm(d / "b.ugm", demo_mesh(4000), source="test b")
    return {"a": d / "a.ugm", "b": d / "b.ugm"}


@pytest.fixture()
def work(tmp_path, meshes) -> Path:
    for p in meshes.values():
        (tmp_path / p.name).write_bytes(p.read_bytes())
    (tmp_path / "tf.json").write_text(json.dumps(TF))
    return tmp_path


def render(capsys, work: Path, *extra, out="o.npy", size="32x32", cache="cache", inp="a.ugm"):
    return run(capsys, "render", work / inp, "--size", size, "--cache", work / cache, "-o", work / out,
               "--quiet", *extra)


# ------------------------------------------------------------------ 1. outputs that are inputs
@pytest.mark.parametrize("args", [
    ("--stats", "a.ugm"), ("-o", "a.ugm"), ("--stats", "o.npy"), ("--stats", "tf.json", "--tf", "tf.json"),
    ("-o", "link.png")])
def test_1_an_output_that_is_an_input_or_another_output_is_refused_before_work(work, capsys, args):
    (work / "link.png").symlink_to("a.ugm")
    before = {p.name: digest(p) for p in work.iterdir() if p.is_file()}
    argv = ["render", work / "a.ugm", "--size", "16x16", "--cache", work / "cache", "--quiet", "-o", work / "o.npy"]
    for k in range(0, len(args), 2):
        opt, val = args[k], work / args[k + 1]
        if opt == "-o":
            argv[argv.index("-o") + 1] = val
        else:
            argv += [opt, val]
    one_error(*run(capsys, *argv))
    assert {p.name: digest(p) for p in work.iterdir() if p.is_file()} == before
    assert not (work / "cache").exists()  # refused before any work


def test_1_composite_import_and_preprocessing_refuse_their_inputs(work, capsys):
    before = digest(work / "a.ugm")
    one_error(*run(capsys, "import", work / "a.ugm", "-o", work / "a.ugm"), "overwrite the input")
    (work / "a.ugn").symlink_to("a.ugm")
    one_error(*run(capsys, "normalize", work / "a.ugm", "-o", work / "a.ugn", "--quiet"), "overwrite the input")
    assert digest(work / "a.ugm") == before
    assert render(capsys, work, "--method", "mir", "--stats", work / "s.json")[0] == 0
    entry = json.loads((work / "s.json").read_text())["cache_entry"]
    kept = Path(entry).read_bytes()
    one_error(*run(capsys, "composite", entry, "--tf", work / "tf.json", "-o", entry), "overwrite the input")
    one_error(*run(capsys, "composite", entry, "--tf", work / "tf.json", "-o", work / "c.png",
                   "--stats", work / "c.png"), "same file")
    assert Path(entry).read_bytes() == kept


# ------------------------------------------------------------------ 2. exclusive temporaries
def test_2_an_output_that_is_a_symlink_is_replaced_not_written_through(work, capsys):
    victim = work / "victim.txt"
    victim.write_text("keep me")
    (work / "o.png").symlink_to(victim)
    assert render(capsys, work, out="o.png")[0] == 0
    assert victim.read_text() == "keep me"
    assert (work / "o.png").is_file() and not (work / "o.png").is_symlink()


def test_2_every_file_created_beside_outputs_is_created_exclusively(work, capsys):
    """An audit hook sees every open: each one that may create a file under the work folder
    carries O_EXCL (temporaries, sort runs, the cache), except the inputs read."""
    seen: list[tuple[str, int]] = []
    active = [str(work)]

    def hook(event, args):  # audit hooks cannot be removed: it goes inert when the test ends
        if active and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            path, flags = str(os.fsdecode(args[0])), args[2] if len(args) > 2 else 0
            if isinstance(flags, int) and path.startswith(active[0]):
                seen.append((path, flags))

    sys.addaudithook(hook)
    try:
        for method in ("mir", "zsweep", "ooc"):
            assert render(capsys, work, "--method", method, "--stats", work / f"{method}.json",
                          out=f"{method}.png")[0] == 0
        assert run(capsys, "normalize", work / "b.ugm", "-o", work / "b.ugn", "--quiet", "--memory", "1M")[0] == 0
        assert run(capsys, "metacells", work / "b.ugm", "-o", work / "b.ugc", "--quiet", "--memory", "1M")[0] == 0
        assert run(capsys, "generate", "subdivide", work / "a.ugm", "--levels", "1", "-o", work / "s.ugm",
                   "--quiet", "--memory", "1M")[0] == 0
    finally:
        active.clear()
    creating = [(p, f) for p, f in seen if f & os.O_CREAT]
    assert creating, "the audit hook saw no file being created"
    plain = [(p, hex(f)) for p, f in creating if not f & os.O_EXCL]
    assert plain == []


# ------------------------------------------------------------------ 3. 4. 5. cache trust
def _cache_files(cache: Path, suffix: str) -> list[Path]:
    return sorted(cache.glob(f"*{suffix}"))


@pytest.mark.parametrize("method, suffix", [("mir", ".ugn"), ("ooc", ".ugc")])
def test_3_another_meshs_derived_file_under_this_name_is_a_miss(work, capsys, method, suffix):
    import meshio  # importable files take the derived path through the cache

    for name in ("a", "b"):
        m = demo_mesh(1500 if name == "a" else 4000)
        meshio.write(work / f"{name}.vtu", meshio.Mesh(m.points, [("tetra", m.cells)],
                                                       point_data={"density": m.scalar}))
    assert render(capsys, work, "--method", method, inp="a.vtu", out="a1.npy", cache="ca")[0] == 0
    assert render(capsys, work, "--method", method, inp="b.vtu", out="b1.npy", cache="cb")[0] == 0
    (mine,), (theirs,) = _cache_files(work / "ca", suffix), _cache_files(work / "cb", suffix)
    mine.write_bytes(theirs.read_bytes())
    for p in (work / "ca").glob("*.mir"):
        p.unlink()
    rc, err = render(capsys, work, "--method", method, inp="a.vtu", out="a2.npy", cache="ca")
    assert rc == 0 and any("another mesh" in e for e in err), err
    assert np.array_equal(np.load(work / "a1.npy"), np.load(work / "a2.npy"))


def _flip(p: Path, at: int) -> None:
    b = bytearray(p.read_bytes())
    b[at] ^= 0xFF
    p.write_bytes(bytes(b))


def test_4_a_corrupt_cache_entry_is_removed_rebuilt_and_warned_once(work, capsys):
    assert render(capsys, work, "--method", "mir", out="a1.npy")[0] == 0
    (entry,) = _cache_files(work / "cache", ".mir")
    _flip(entry, 100)
    rc, err = render(capsys, work, "--method", "mir", out="a2.npy")
    assert rc == 0 and sum("warning" in e for e in err) == 1, err
    rc, err = render(capsys, work, "--method", "mir", out="a3.npy")
    assert rc == 0 and not err, err
    assert np.array_equal(np.load(work / "a1.npy"), np.load(work / "a3.npy"))
    (ugn,) = _cache_files(work / "cache", ".ugn")
    _flip(ugn, 200)
    rc, err = render(capsys, work, "--method", "mir", out="a4.npy")
    assert rc == 0 and any("damaged" in e for e in err), err
    assert np.array_equal(np.load(work / "a1.npy"), np.load(work / "a4.npy"))


@pytest.mark.parametrize("method", ["mir", "ooc"])
def test_5_a_cache_hit_does_not_hide_a_corrupted_input(work, capsys, method):
    assert render(capsys, work, "--method", method)[0] == 0
    _flip(work / "a.ugm", 40)  # in the first array's first block
    one_error(*render(capsys, work, "--method", method, out="o2.npy"), "checksum")


def test_5_a_ugn_input_is_verified_before_its_entry_is_used(work, capsys):
    assert run(capsys, "normalize", work / "a.ugm", "-o", work / "a.ugn", "--quiet")[0] == 0
    assert render(capsys, work, inp="a.ugn")[0] == 0
    _flip(work / "a.ugn", 40)
    one_error(*render(capsys, work, inp="a.ugn", out="o2.npy"), "checksum")


# ------------------------------------------------------------------ 6. 7. 13. 14. JSON values
@pytest.mark.parametrize("name, doc, words", [
    ("tf", dict(TF, unit_distance=1e-300), ["unit_distance", "float32"]),
    ("tf", dict(TF, opacity=[[0, 0], [1, 1e39]]), ["[0, 1]"]),
    ("tf", dict(TF, opacity=[[0, 0], [1, 2]]), ["[0, 1]"]),
    ("camera", {"position": [1e39, 0, 0]}, ["float32"]),
    ("camera", {"position": [0, 0, 1], "parallel_projection": "false"}, ["true or false"]),
    ("camera", {"view_angle": True}, ["number"]),
    ("tf", dict(TF, opacity=[[0, "0"], [1, 1]]), ["opacity"]),
    ("session", {"size": 5}, ["size"]),
    ("session", {"size": [640, True]}, ["size"]),
    ("session", {"input": 5}, ["input"]),
    ("session", {"method": 3}, ["method"]),
    ("session", {"camera": {"parallel_projection": 0}}, ["true or false"]),
])
def test_6_7_14_json_values_are_checked_strictly(work, capsys, name, doc, words):
    f = work / f"{name}.json"
    f.write_text(json.dumps(doc))
    opt = {"tf": "--tf", "camera": "--camera", "session": "--session"}[name]
    one_error(*render(capsys, work, opt, f), *words)


@pytest.mark.parametrize("content, words", [
    (b'{"color": [[0, 0, 0, 0]], "opacity": [[0, 1]], "x": "\xff\xfe"}', ["utf-8"]),
    (b"[" * 100_000 + b"]" * 100_000, ["nested"]),
    (b'{"color": [[0, 0, 0, 0]], "opacity": [[0, NaN]]}', ["json"]),
])
def test_13_unreadable_json_is_one_line(work, capsys, content, words):
    (work / "bad.json").write_bytes(content)
    for opt in ("--tf", "--camera", "--session"):
        one_error(*render(capsys, work, opt, work / "bad.json"), *words)


def _rewrite_directory(src: Path, dst: Path, change) -> None:
    import zlib

    from viewer.io.container import TRAILER, TRAILER_MAGIC

    b = src.read_bytes()
    _, off, n, _, _ = TRAILER.unpack(b[-TRAILER.size:])
    text = change(b[off:off + n])
    dst.write_bytes(b[:off] + text + TRAILER.pack(TRAILER_MAGIC, off, len(text), zlib.crc32(text), 0))


@pytest.mark.parametrize("change, words", [
    (lambda t: t[:-1] + b',"x":' + b"[" * 100_000 + b"]" * 100_000 + b"}", ["nested"]),
    (lambda t: json.dumps(dict(json.loads(t), meta={**json.loads(t)["meta"], "bounds": "abc"})).encode(),
     ["bounds"]),
])
def test_13_own_file_headers_are_checked(work, capsys, change, words):
    _rewrite_directory(work / "a.ugm", work / "x.ugm", change)
    one_error(*run(capsys, "info", work / "x.ugm"), *words)
    one_error(*render(capsys, work, inp="x.ugm"), *words)


def test_6_a_mesh_at_extreme_scales_renders_the_image_of_unit_size(work, capsys):
    """Meshes outside the float32 kernels' range are moved to unit size at the boundary
    (commands.render.unit_size): the same image as the mesh at its own size."""
    from viewer.io import load

    m = load(str(work / "a.ugm"))
    for method in ("mir", "zsweep", "ooc"):
        assert render(capsys, work, "--method", method, out=f"unit_{method}.npy")[0] == 0
    for f in (1e-30, 1e-18, 1e18, 1e30):
        m2 = type(m)(points=m.points * f, cells=m.cells, scalar=m.scalar, scalar_name=m.scalar_name)
        write_ugm(work / "s.ugm", m2, source="scaled")
        for method in ("mir", "zsweep", "ooc"):
            rc, err = render(capsys, work, "--method", method, inp="s.ugm", out="s.npy")
            assert rc == 0, (f, method, err)
            img = np.load(work / "s.npy")
            assert np.isfinite(img).all()
            assert np.abs(img - np.load(work / f"unit_{method}.npy")).max() < 1e-4, (f, method)


def test_6_a_camera_float32_cannot_place_is_refused(work, capsys):
    (work / "far.json").write_text(json.dumps({"position": [1e30, 0, 0], "focal_point": [0, 0, 0]}))
    one_error(*render(capsys, work, "--camera", work / "far.json"), "camera")


# ------------------------------------------------------------------ 8. constant scalar
def test_8_a_constant_scalar_shows_with_the_default_transfer_function(work, capsys):
    from viewer.io import load

    m = load(str(work / "a.ugm"))
    m2 = type(m)(points=m.points, cells=m.cells, scalar=np.full(m.n_points, 7.0), scalar_name="c")
    write_ugm(work / "c.ugm", m2, source="constant")
    for method in ("mir", "zsweep"):
        assert render(capsys, work, "--method", method, inp="c.ugm", out=f"c_{method}.npy")[0] == 0
        assert np.load(work / f"c_{method}.npy")[..., 3].max() > 0.3


# ------------------------------------------------------------------ 9. memory for huge images
def test_9_auto_picks_mir_for_an_image_zsweep_cannot_hold_and_explicit_zsweep_is_refused(work, capsys):
    from viewer.commands.render import method_for_size

    assert method_for_size("auto", "ugm", 512, 512, None, 64 << 20) == "auto"
    assert method_for_size("auto", "ugm", 65536, 65536, None, 64 << 20) == "mir"
    one_error(*render(capsys, work, "--method", "zsweep", "--memory", "4M", size="16384x64"), "--memory", "4M")


def test_9_zsweep_launches_hold_at_most_a_quarter_of_the_budget_of_tile_images():
    from viewer.render.zsweep import _launches

    tile, w, h, memory = 32, 8192, 4096, 64 << 20
    ntiles = (w // tile) * (h // tile)
    offsets = np.zeros(ntiles + 1, np.int64)
    launches = list(_launches(np.zeros(0, np.int32), offsets, tile, w, h, memory))
    assert len(launches) > 1
    assert max(len(t) for t, _, _ in launches) * tile * tile * 16 <= memory // 4
    assert sum(len(t) for t, _, _ in launches) == ntiles


# ------------------------------------------------------------------ 10. 11. 12. 16. arguments
@pytest.mark.parametrize("size", ["99999999999999999999x1", "3000000000x1", "20000000x1", "0x5", "ax1"])
def test_10_sizes(work, capsys, size):
    one_error(*render(capsys, work, size=size), "--size")


@pytest.mark.parametrize("args", [("--tile", "-1"), ("--tile", "100000"), ("--azimuth", "inf"),
                                  ("--elevation", "nan"), ("--memory", "1e400"), ("--memory", "1e99999")])
def test_11_12_bad_numbers_are_refused_by_the_parser(work, capsys, args):
    with pytest.raises(SystemExit) as e:
        main(["render", str(work / "a.ugm"), "-o", str(work / "o.png"), *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("ugview render: error:")


def test_16_an_unwritable_stats_path_is_refused_before_the_image(work, capsys):
    one_error(*render(capsys, work, "--stats", work / "nodir" / "s.json", out="o.png"), "nodir")
    assert not (work / "o.png").exists()


def test_16_an_output_that_is_a_device_or_pipe_is_refused(work, capsys):
    os.mkfifo(work / "fifo")
    one_error(*render(capsys, work, out="fifo"), "not a regular file")
    one_error(*render(capsys, work, "--stats", "/dev/null"), "not a regular file")
    assert (work / "fifo").is_fifo() and Path("/dev/null").is_char_device()


# ------------------------------------------------------------------ 15. 17. 18. signals, warnings
@pytest.mark.skipif(not SCRIPT.exists(), reason="the ugview console script is not installed")
def test_15_sigint_at_start_up_is_quiet(work):
    for delay in (0.0, 0.01, 0.03, 0.05, 0.08, 0.15):
        p = subprocess.Popen([str(SCRIPT), "render", str(work / "a.ugm"), "--size", "64x64", "--cache",
                              str(work / "cache"), "-o", str(work / "o.png"), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        ours = str(Path(__file__).resolve().parents[2] / "viewer")
        if err.startswith("Fatal Python error: init_") or ("Traceback" in err and ours not in err):
            continue  # CPython's start-up or the import of viewer/__init__.py itself, before any line
            # of ugview runs (the first line installs the quiet handler): out of our reach
        assert "Traceback" not in err and "error generated" not in err, (delay, err)
        # -SIGINT: the signal came before the interpreter set its handlers (nothing ran yet)
        assert p.returncode in (0, 130, -signal.SIGINT), (delay, p.returncode, err)
        assert [n for n in os.listdir(work) if ".ugtmp-" in n] == []


def test_17_numpy_warnings_become_ugview_warning_lines(capsys):
    from viewer.cli import _warnings_as_lines

    with warnings.catch_warnings():
        _warnings_as_lines()
        with np.errstate(all="warn"):
            np.float32(1) / np.float32(0)
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(e.startswith("ugview: warning: ") for e in err), err


def test_18_sigterm_cleans_temporaries_like_sigint(tmp_path):
    write_ugm(tmp_path / "m.ugm", demo_mesh(60_000), source="big")
    p = subprocess.Popen([*UGVIEW, "normalize", str(tmp_path / "m.ugm"), "-o", str(tmp_path / "m.ugn"),
                          "--memory", "1M", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not any(".ugtmp-" in n for n in os.listdir(tmp_path)):
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert "Traceback" not in err
    if p.returncode == 0:  # finished first: nothing to clean
        return
    assert p.returncode == 130 and "interrupted" in err
    assert [n for n in os.listdir(tmp_path) if ".ugtmp-" in n] == []
    assert not (tmp_path / "m.ugn").exists()


def test_18_sigterm_during_a_render_cleans_its_temporaries(work):
    p = subprocess.Popen([*UGVIEW, "render", str(work / "b.ugm"), "--method", "mir", "--size", "1024x1024",
                          "--cache", str(work / "cache"), "--memory", "1M", "-o", str(work / "o.png"), "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    seen = False
    while time.time() < deadline and p.poll() is None and not seen:
        seen = any(".ugtmp-" in n for d in (work, work / "cache") if d.exists() for n in os.listdir(d))
        time.sleep(0.005)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert "Traceback" not in err
    left = [n for d in (work, work / "cache") if d.exists() for n in os.listdir(d) if ".ugtmp-" in n]
    assert left == []
    if p.returncode != 0:
        assert p.returncode == 130 and not (work / "o.png").exists()


def test_15_the_compilers_stray_summary_line_is_dropped_and_the_rest_kept(capfd):
    from viewer.errors import quiet_compiler_noise

    with quiet_compiler_noise():
        os.write(2, b"kept before\n1 error generated.\n2 warnings and 1 error generated.\nkept after\n")
    assert capfd.readouterr().err == "kept before\nkept after\n"


@pytest.mark.skipif(not SCRIPT.exists(), reason="the ugview console script is not installed")
def test_15_sigint_during_a_cold_kernel_build_prints_no_compiler_error(work):
    env = dict(os.environ, POCL_KERNEL_CACHE="0")  # every build compiles
    for delay in (0.5, 0.9, 1.3):
        p = subprocess.Popen([str(SCRIPT), "render", str(work / "a.ugm"), "--method", "zsweep", "--size", "32x32",
                              "--cache", str(work / "cache"), "-o", str(work / "o.png"), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=180)
        assert "generated." not in err and "Traceback" not in err, (delay, err)
        assert p.returncode in (0, 130), (delay, p.returncode, err)
