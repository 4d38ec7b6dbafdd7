"""Bad input and bad luck: full disks, interruptions, corrupt and foreign files, bad arguments.

The standard: a clear one-line error (exit status 2), never a traceback for a
user mistake, never a half-written output where a good one was, no temporaries
left behind. Most tests run the CLI in-process (``viewer.cli.main``); those that
interrupt or need a real full file system run ``ugview`` as a child.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from viewer.cli import main
from viewer.errors import UgviewError
from viewer.io import container as container_mod
from viewer.io.ugm import write_ugm
from viewer.preprocess import extsort, metacells, subdivide
from viewer.preprocess.generate import demo_mesh

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
UGVIEW = [sys.executable, "-m", "viewer.cli"]


# ---------------------------------------------------------------- helpers
def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".ugtmp-" in p.name)


def run_main(capsys, *args: str) -> tuple[int, list[str]]:
    """Run the CLI in-process; returns (status, stderr lines)."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def assert_one_line_error(rc: int, err: list[str], *words: str) -> None:
    assert rc == 2, err
    errors = [e for e in err if not e.startswith("ugview: warning:")]
    assert len(errors) == 1 and errors[0].startswith("ugview: error: "), err
    assert "Traceback" not in "\n".join(err)
    for w in words:
        assert w.lower() in errors[0].lower(), (w, errors[0])


@pytest.fixture(scope="module")
def mesh_file(tmp_path_factory) -> Path:
    """A ~20,000-cell demo mesh as .ugm (shared by the module: it is only read)."""
    p = tmp_path_factory.mktemp("mesh") / "m.ugm"
    write_ugm(p, demo_mesh(20_000), source="test")
    return p


@pytest.fixture()
def work(tmp_path, mesh_file) -> Path:
    """A folder with the input mesh and a known good output of every kind."""
    shutil.copy(mesh_file, tmp_path / "m.ugm")
    write_ugm(tmp_path / "s.ugm", demo_mesh(2000), source="test")
    for name in ("good.ugm", "good.ugn", "good.ugc"):
        (tmp_path / name).write_bytes(b"a good file " + name.encode())
    return tmp_path


# ---------------------------------------------------------------- 1. full disk
class _FullDisk:
    """File-object proxy whose writes fail with ENOSPC once ``budget`` bytes are spent."""

    def __init__(self, f, state: dict) -> None:
        self._f, self._state = f, state

    def write(self, b) -> int:
        n = memoryview(b).nbytes
        if self._state["left"] < n:
            raise OSError(errno.ENOSPC, "No space left on device")
        self._state["left"] -= n
        return self._f.write(b)

    def __getattr__(self, name):
        return getattr(self._f, name)


@pytest.fixture()
def disk_fills(monkeypatch):
    """``set(budget)``: every ugview write (outputs and temporaries) fails after ``budget`` bytes."""
    from viewer.io import atomic

    state = {"left": 1 << 62}

    real = atomic.write_array

    def write_array(f, arr, path, temporary=False):
        return real(_FullDisk(f, state), arr, path, temporary)

    for mod in (extsort, metacells, subdivide):
        monkeypatch.setattr(mod, "write_array", write_array)
    real_write = container_mod.ContainerWriter._write

    def _write(self, b):
        if not isinstance(self._f, _FullDisk):
            self._f = _FullDisk(self._f, state)
        return real_write(self, b)

    monkeypatch.setattr(container_mod.ContainerWriter, "_write", _write)

    def set_budget(budget: int) -> None:
        state["left"] = budget
    return set_budget


PASSES = {
    "normalize": ("normalize", "m.ugm", "-o", "good.ugn", "--memory", "1M", "--quiet"),
    "metacells": ("metacells", "m.ugm", "-o", "good.ugc", "--memory", "1M", "--quiet"),
    "subdivide": ("generate", "subdivide", "m.ugm", "--levels", "1", "-o", "good.ugm", "--memory", "1M",
                  "--quiet"),
    "subdivide2": ("generate", "subdivide", "s.ugm", "--levels", "2", "-o", "good.ugn", "--memory", "1M",
                   "--quiet"),
    "import": ("import", "m.ugm", "-o", "good.ugm", "--quiet"),
    "demo": ("generate", "demo", "--cells", "5000", "-o", "good.ugm", "--quiet"),
}


@pytest.mark.parametrize("name", list(PASSES))
def test_disk_full_part_way_keeps_the_good_file(work, capsys, monkeypatch, disk_fills, name):
    """ENOSPC at several points of every pass (temporaries and output): one line, exit 2,
    the old output byte-identical, no temporaries left."""
    monkeypatch.chdir(work)
    args = PASSES[name]
    out = work / args[args.index("-o") + 1]
    before = digest(out)
    budgets = {"subdivide2": [0, 500_000, 3_000_000], "import": [0, 20_000, 300_000],
               "demo": [0, 20_000, 100_000]}.get(name, [0, 20_000, 300_000, 1_500_000])
    for budget in budgets:
        disk_fills(budget)
        rc, err = run_main(capsys, *args)
        assert_one_line_error(rc, err, "disk full")
        assert ".ugtmp-" not in err[-1] and "/run0" not in err[-1]  # names the folder, not our temporaries
        assert digest(out) == before
        assert temporaries(work) == []
    disk_fills(1 << 62)
    assert run_main(capsys, *args)[0] == 0  # and with space it works
    assert digest(out) != before and temporaries(work) == []


def _mount_tmpfs(folder: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                       capture_output=True)
    return r.returncode == 0


@pytest.mark.slow
def test_really_full_disk_on_a_small_tmpfs(tmp_path):
    """A real 2 MiB file system: import / normalize / metacells / subdivide into it, and the
    external sort's temporaries on it via --tmpdir, with a good output already there."""
    full = tmp_path / "full"
    full.mkdir()
    if not _mount_tmpfs(full, "2M"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        good = full / "good.ugm"
        write_ugm(good, demo_mesh(2000))
        before = digest(good)
        big = tmp_path / "big.ugm"
        write_ugm(big, demo_mesh(100_000))  # 3.5 MB: neither it nor its products fit in 2 MiB
        runs = [["import", big, "-o", good], ["normalize", big, "-o", full / "o.ugn"],
                ["metacells", big, "-o", full / "o.ugc"],
                ["generate", "subdivide", big, "--levels", "1", "-o", good],
                # output on a big disk, temporaries on the full one
                ["normalize", big, "-o", tmp_path / "o.ugn", "--tmpdir", full, "--memory", "1M"],
                ["metacells", big, "-o", tmp_path / "o.ugc", "--tmpdir", full, "--memory", "1M"]]
        for args in runs:
            r = subprocess.run([*UGVIEW, *map(str, args), "--quiet"], capture_output=True, text=True)
            err = r.stderr.strip().splitlines()
            assert r.returncode == 2, r.stderr
            assert len(err) == 1 and "disk full" in err[0] or "needs at least" in err[0], r.stderr
            assert digest(good) == before
            assert sorted(p.name for p in full.iterdir()) == ["good.ugm"]
            assert temporaries(tmp_path) == []
    finally:
        subprocess.run(["umount", str(full)], capture_output=True)


def test_output_alone_too_big_for_the_disk_is_refused_up_front(work, capsys, monkeypatch):
    from viewer.commands import preprocess as pre

    monkeypatch.setattr(pre, "_free_bytes", lambda folder: 1000)
    for args in (PASSES["normalize"], PASSES["metacells"], PASSES["subdivide"], PASSES["demo"]):
        rc, err = run_main(capsys, *[a if a != "m.ugm" else work / "m.ugm" for a in args[:-1]],
                           "--quiet")
        assert_one_line_error(rc, err, "needs at least", "free")


def test_huge_levels_are_refused_with_an_estimate(work, capsys, monkeypatch):
    monkeypatch.chdir(work)
    rc, err = run_main(capsys, "generate", "subdivide", "m.ugm", "--levels", "6", "-o", "x.ugm")
    assert_one_line_error(rc, err, "6 levels", "cells", "needs at least")
    assert f"{19_600 * 8 ** 6:,} cells" in err[0]  # the cell count is exact
    rc, err = run_main(capsys, "generate", "subdivide", "m.ugm", "--levels", "40", "-o", "x.ugm")
    assert_one_line_error(rc, err, "beyond what ugview can index")
    assert not (work / "x.ugm").exists()


def test_subdivided_counts_are_lower_bounds():
    from viewer.commands.preprocess import subdivided_counts
    from viewer.preprocess.generate import holed_mesh
    from viewer.preprocess.subdivide import subdivide as run

    m = holed_mesh()
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        nv, nc = run(m, 2, Path(d) / "h.ugm", progress=False)
    v, t = subdivided_counts(m.n_points, m.n_cells, 2)
    assert t == nc == 64 * m.n_cells
    assert v <= nv < 1.5 * v


# ---------------------------------------------------------------- 2. interrupted runs
INTERRUPTIBLE = {
    "normalize": ["normalize", "big.ugm", "-o", "out.ugn"],
    "metacells": ["metacells", "big.ugm", "-o", "out.ugc"],
    "subdivide": ["generate", "subdivide", "big.ugm", "--levels", "1", "-o", "out.ugm"],
}


def _interrupt_part_way(folder: Path, args: list[str], sig: int) -> tuple[int, str]:
    """Start ``ugview args``, wait until its temporaries exist (it is part way), send ``sig``."""
    p = subprocess.Popen([*UGVIEW, *args, "--memory", "4M", "--quiet"], cwd=folder,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not temporaries(folder):
        assert p.poll() is None and time.monotonic() < deadline, f"{args[0]} ended before it was interrupted"
        time.sleep(0.005)
    time.sleep(0.1)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    return p.returncode, err


@pytest.mark.slow
def test_interrupted_runs_leave_the_old_output_and_clean_up(tmp_path):
    """Ctrl-C and SIGTERM: exit 130, one line, old output intact, temporaries gone at once. SIGKILL: old
    output intact; the next run removes the killed run's temporaries and succeeds."""
    write_ugm(tmp_path / "big.ugm", demo_mesh(250_000), source="test")
    for name, args in INTERRUPTIBLE.items():
        out = tmp_path / args[-1]
        out.write_bytes(b"old good output")
        rc, err = _interrupt_part_way(tmp_path, args, signal.SIGINT)
        assert rc == 130 and err.strip().splitlines() == ["ugview: interrupted"], (name, rc, err)
        assert out.read_bytes() == b"old good output" and temporaries(tmp_path) == [], name
        rc, err = _interrupt_part_way(tmp_path, args, signal.SIGTERM)  # `kill`: as Ctrl-C
        assert rc == 130 and err.strip().splitlines() == ["ugview: interrupted"], (name, rc, err)
        assert out.read_bytes() == b"old good output" and temporaries(tmp_path) == [], name
        rc, err = _interrupt_part_way(tmp_path, args, signal.SIGKILL)
        assert rc == -signal.SIGKILL, err
        assert out.read_bytes() == b"old good output" and temporaries(tmp_path), name
        r = subprocess.run([*UGVIEW, *args, "--quiet"], cwd=tmp_path, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert temporaries(tmp_path) == [] and out.read_bytes() != b"old good output", name


# ---------------------------------------------------------------- 5. arguments
@pytest.mark.parametrize("value, words", [("0", "must be positive"), ("-5", "must be positive"),
                                          ("garbage", "not a size"), ("inf", "not a size"),
                                          ("nan", "not a size"), ("64X", "not a size")])
def test_bad_memory_values_are_refused_by_the_parser(work, capsys, value, words):
    with pytest.raises(SystemExit) as e:
        main(["normalize", str(work / "m.ugm"), "-o", str(work / "x.ugn"), "--memory", value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


def test_memory_sizes_parse():
    from viewer.commands.preprocess import parse_memory

    assert parse_memory("64M") == 64 << 20
    assert parse_memory("1e3") == 1000
    assert parse_memory("2GiB") == 2 << 30
    assert parse_memory("1T") == 1 << 40
    assert parse_memory("512k") == 512 << 10


def test_tiny_memory_works_and_says_the_minimum(work, capsys):
    rc, err = run_main(capsys, "normalize", work / "m.ugm", "-o", work / "x.ugn", "--memory", "10", "--quiet")
    assert rc == 0
    assert err == ["ugview: warning: --memory 10 bytes is below the minimum of 1M; using 1M"]
    from viewer.io.ugn import UgnReader

    with UgnReader(work / "x.ugn") as r:
        assert r.n_cells == 19_600


def test_memory_beyond_the_ram_is_refused(work, capsys):
    rc, err = run_main(capsys, "metacells", work / "m.ugm", "-o", work / "x.ugc", "--memory", "1000T")
    assert_one_line_error(rc, err, "more than this machine's memory")


def test_demo_too_big_for_memory_is_refused(work, capsys):
    rc, err = run_main(capsys, "generate", "demo", "--cells", "1000000000000", "-o", work / "d.ugm")
    assert_one_line_error(rc, err, "made in memory", "subdivide")


@pytest.mark.parametrize("args", [
    ("normalize", "m.ugm", "-o", "nodir/x.ugn"), ("metacells", "m.ugm", "-o", "nodir/x.ugc"),
    ("generate", "subdivide", "m.ugm", "--levels", "1", "-o", "nodir/x.ugm"),
    ("import", "m.ugm", "-o", "nodir/x.ugm"), ("generate", "demo", "-o", "nodir/x.ugm"),
    ("normalize", "m.ugm", "-o", "x.ugn", "--tmpdir", "nodir")])
def test_output_into_a_missing_folder(work, capsys, monkeypatch, args):
    monkeypatch.chdir(work)
    rc, err = run_main(capsys, *args)
    assert_one_line_error(rc, err, "nodir", "does not exist")


@pytest.mark.parametrize("args", [
    ("generate", "subdivide", "m.ugm", "--levels", "1", "-o", "m.ugm"),
    ("generate", "subdivide", "link.ugm", "--levels", "1", "-o", "m.ugm"),
    ("generate", "subdivide", "hard.ugm", "--levels", "1", "-o", "m.ugm"),
    ("normalize", "m.ugn", "-o", "m.ugn")])
def test_output_equal_to_the_input_is_refused(work, capsys, monkeypatch, args):
    monkeypatch.chdir(work)
    (work / "link.ugm").symlink_to("m.ugm")
    os.link(work / "m.ugm", work / "hard.ugm")
    shutil.copy(work / "m.ugm", work / "m.ugn")  # a .ugm named .ugn: read by content
    before = digest(work / "m.ugm")
    rc, err = run_main(capsys, *args)
    assert_one_line_error(rc, err, "overwrite the input")
    assert digest(work / "m.ugm") == before


def test_import_onto_its_own_input_is_refused(work, capsys, monkeypatch):
    """Every command refuses an output that is one of its inputs, import too (issue 11)."""
    monkeypatch.chdir(work)
    before = digest(work / "m.ugm")
    assert_one_line_error(*run_main(capsys, "import", "m.ugm", "-o", "m.ugm", "--quiet"), "overwrite the input")
    assert digest(work / "m.ugm") == before


@pytest.mark.parametrize("args, words", [
    (("normalize", "m.ugm", "-o", "x.ugm"), "*.ugn"), (("metacells", "m.ugm", "-o", "x.ugn"), "*.ugc"),
    (("import", "m.ugm", "-o", "x.ugn"), "*.ugm"), (("generate", "demo", "-o", "x.ugc"), "*.ugm"),
    (("generate", "subdivide", "m.ugm", "--levels", "1", "-o", "x.ugc"), "*.ugm or *.ugn"),
    (("normalize", "m.ugm", "-o", "x"), "*.ugn")])
def test_output_extension_mismatch(work, capsys, monkeypatch, args, words):
    monkeypatch.chdir(work)
    rc, err = run_main(capsys, *args)
    assert_one_line_error(rc, err, words)


def test_output_that_is_a_folder(work, capsys, monkeypatch):
    monkeypatch.chdir(work)
    (work / "dir.ugn").mkdir()
    (work / "dir.ugm").mkdir()
    rc, err = run_main(capsys, "normalize", "m.ugm", "-o", "dir.ugn")
    assert_one_line_error(rc, err, "is a folder")
    rc, err = run_main(capsys, "import", "m.ugm", "-o", "dir.ugm")
    assert_one_line_error(rc, err, "dir.ugm")
    assert (work / "dir.ugn").is_dir() and temporaries(work) == []


@pytest.mark.parametrize("args", [("generate", "demo", "--cells", "0", "-o", "d.ugm"),
                                  ("generate", "demo", "--cells", "-3", "-o", "d.ugm"),
                                  ("generate", "subdivide", "m.ugm", "--levels", "0", "-o", "d.ugm"),
                                  ("generate", "subdivide", "m.ugm", "--levels", "-1", "-o", "d.ugm"),
                                  ("metacells", "m.ugm", "--vertices-per-metacell", "0", "-o", "d.ugc")])
def test_counts_below_one_are_refused(work, capsys, monkeypatch, args):
    monkeypatch.chdir(work)
    with pytest.raises(SystemExit) as e:
        main(list(args))
    assert e.value.code == 2
    assert "must be at least 1" in capsys.readouterr().err
    assert not (work / "d.ugm").exists()


def test_read_only_output_folder(work, capsys):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    ro = work / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        for args in (("import", work / "m.ugm", "-o", ro / "x.ugm"),
                     ("normalize", work / "m.ugm", "-o", ro / "x.ugn")):
            rc, err = run_main(capsys, *args)
            assert_one_line_error(rc, err, "permission denied")
    finally:
        ro.chmod(0o755)


def test_unwritable_temporary_is_one_line(work, capsys, monkeypatch):
    """Opening the output's temporary fails (as in a read-only folder, which root cannot test)."""
    import tempfile

    real_mkstemp = tempfile.mkstemp

    def failing_mkstemp(*a, **k):  # every temporary beside an output is made by mkstemp (O_EXCL)
        if ".ugtmp-" in str(k.get("prefix", "")):
            raise PermissionError(errno.EACCES, "Permission denied", str(k.get("dir")))
        return real_mkstemp(*a, **k)

    monkeypatch.setattr(tempfile, "mkstemp", failing_mkstemp)
    for args in (("import", work / "m.ugm", "-o", work / "x.ugm"),
                 ("normalize", work / "m.ugm", "-o", work / "x.ugn")):
        rc, err = run_main(capsys, *args)
        assert_one_line_error(rc, err, "permission denied")
    monkeypatch.undo()
    assert temporaries(work) == []


# ---------------------------------------------------------------- 3. corrupt own files
@pytest.fixture(scope="module")
def own_files(tmp_path_factory, mesh_file) -> dict[str, Path]:
    """A small .ugm, .ugn and .ugc (the .ugm's products)."""
    from viewer.preprocess.metacells import build_metacells
    from viewer.preprocess.normalize import normalize

    d = tmp_path_factory.mktemp("own")
    ugm = d / "s.ugm"
    write_ugm(ugm, demo_mesh(3000), source="test")
    normalize(ugm, d / "s.ugn", progress=False)
    build_metacells(ugm, d / "s.ugc", 200, progress=False)
    return {"ugm": ugm, "ugn": d / "s.ugn", "ugc": d / "s.ugc"}


def _consumers(path: Path, out: Path) -> list[tuple[str, ...]]:
    return [("info", path), ("info", path, "--json"), ("import", path, "-o", out / "o.ugm"),
            ("normalize", path, "-o", out / "o.ugn"), ("metacells", path, "-o", out / "o.ugc"),
            ("generate", "subdivide", path, "--levels", "1", "-o", out / "o.ugm")]


def _damaged(data: bytes) -> dict[str, bytes]:
    n = len(data)
    out = {"empty": b"", "header only": data[:16], "half preamble": data[:8],
           "cut in the data": data[:n // 2], "cut in the directory": data[:n - 60],
           "cut in the trailer": data[:n - 10], "appended": data + b"junk"}
    for where, off in (("data", n // 3), ("directory", n - 50), ("trailer", n - 20)):
        b = bytearray(data)
        b[off] ^= 0x40
        out[f"flip in the {where}"] = bytes(b)
    return out


@pytest.mark.parametrize("kind", ["ugm", "ugn", "ugc"])
def test_damaged_own_files_give_one_line_everywhere(tmp_path, capsys, own_files, kind):
    data = own_files[kind].read_bytes()
    for what, bad in _damaged(data).items():
        p = tmp_path / f"bad.{kind}"
        p.write_bytes(bad)
        for args in _consumers(p, tmp_path):
            rc, err = run_main(capsys, *args, *(["--quiet"] if args[0] != "info" else []))
            assert_one_line_error(rc, err, "bad." + kind)
            assert not any((tmp_path / f"o.{k}").exists() for k in ("ugm", "ugn", "ugc"))
            assert temporaries(tmp_path) == [], (what, args)


@pytest.mark.parametrize("kind, words", [("ugm", "checksum mismatch in array 'points'"),
                                         ("ugn", "checksum mismatch in array 'cells'"),
                                         ("ugc", "checksum mismatch in array 'data'")])
def test_flipped_data_byte_names_the_array(tmp_path, capsys, own_files, kind, words):
    """``info`` checks every block: a flipped byte in the data is found, and named."""
    b = bytearray(own_files[kind].read_bytes())
    b[100] ^= 1
    p = tmp_path / f"f.{kind}"
    p.write_bytes(bytes(b))
    rc, err = run_main(capsys, "info", p)
    assert_one_line_error(rc, err, words)


def test_flipped_metacell_byte_names_the_metacell(tmp_path, own_files):
    from viewer.errors import FormatError
    from viewer.io.ugc import MetacellFile

    with MetacellFile(own_files["ugc"]) as f:
        row = f.index[3]
        start = f._data_offset + int(row["offset"])
    b = bytearray(own_files["ugc"].read_bytes())
    b[start + 5] ^= 1
    p = tmp_path / "m.ugc"
    p.write_bytes(bytes(b))
    with MetacellFile(p) as f:  # opening reads only the index: the renderer reads metacells one by one
        f.read(2)
        with pytest.raises(FormatError, match="metacell 3 checksum mismatch"):
            f.read(3)


@pytest.mark.parametrize("real, named", [("ugn", "ugm"), ("ugc", "ugm"), ("ugc", "ugn"), ("ugn", "ugc")])
def test_own_file_with_the_wrong_extension(tmp_path, capsys, own_files, real, named):
    p = tmp_path / f"x.{named}"
    shutil.copy(own_files[real], p)
    rc, err = run_main(capsys, "normalize", p, "-o", tmp_path / "o.ugn")
    assert_one_line_error(rc, err, f".{real}", "not a mesh")
    capsys.readouterr()
    assert main(["info", str(p), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == real


def test_info_names_the_real_kind(tmp_path, capsys, own_files):
    p = tmp_path / "x.ugm"
    shutil.copy(own_files["ugn"], p)
    capsys.readouterr()
    assert main(["info", str(p), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "ugn"


def test_directory_and_missing_inputs(tmp_path, capsys):
    (tmp_path / "d.ugm").mkdir()
    for args in _consumers(tmp_path / "d.ugm", tmp_path):
        assert_one_line_error(*run_main(capsys, *args), "is a directory")
    for args in _consumers(tmp_path / "none.ugm", tmp_path):
        assert_one_line_error(*run_main(capsys, *args), "no such file")


def test_unreadable_input(tmp_path, own_files):
    if os.geteuid() == 0:
        pytest.skip("root reads files whatever their mode")
    p = tmp_path / "u.ugm"
    shutil.copy(own_files["ugm"], p)
    q = tmp_path / "uxyz.bin"
    q.write_bytes(b"\0" * 100)
    p.chmod(0)
    q.chmod(0)
    for f in (p, q):
        r = subprocess.run([*UGVIEW, "info", str(f)], capture_output=True, text=True)
        assert r.returncode == 2 and "Permission denied" in r.stderr and len(r.stderr.splitlines()) == 1


def test_unreadable_input_says_permission_denied(tmp_path, capsys, monkeypatch):
    """(As root, simulate it.) A file we cannot open is not an 'unknown file type'."""
    p = tmp_path / "gridxyz.bin"
    p.write_bytes(b"\0" * 100)
    real_open = open

    def deny(file, mode="r", *a, **k):
        if str(file) == str(p):
            raise PermissionError(errno.EACCES, "Permission denied", str(file))
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr("builtins.open", deny)
    assert_one_line_error(*run_main(capsys, "info", p), "cannot open", "permission denied")


def _rewrite_directory(path: Path, change) -> None:
    """Edit a container's JSON directory and re-seal it with a valid CRC (a crafted file)."""
    data = path.read_bytes()
    off, n = struct.unpack("<QQ", data[-24:-8])
    d = json.loads(data[off:off + n])
    change(d)
    text = json.dumps(d).encode()
    path.write_bytes(data[:off] + text + struct.pack("<8sQQII", b"UGVDIR\0\0", off, len(text),
                                                     zlib.crc32(text), 0))


@pytest.mark.parametrize("change", [
    lambda d: d.__setitem__("arrays", []), lambda d: d.__setitem__("meta", [1]),
    lambda d: next(iter(d["arrays"].values())).__setitem__("block_bytes", 0),
    lambda d: next(iter(d["arrays"].values())).__setitem__("offset", 16.5),
    lambda d: next(iter(d["arrays"].values())).__setitem__("shape", "abc"),
    lambda d: next(iter(d["arrays"].values())).__setitem__("dtype", "|O"),
    lambda d: next(iter(d["arrays"].values())).__setitem__("crc32", ["x"]),
    lambda d: d["meta"].__setitem__("bounds", "x"), lambda d: d["meta"].__setitem__("scalar_name", [1]),
    lambda d: d["meta"].__setitem__("scalar_range", [2, 1])],
    ids=["arrays-list", "meta-list", "block-0", "offset-float", "shape-str", "dtype-object", "crc-str",
         "bounds-str", "name-list", "range-reversed"])
@pytest.mark.parametrize("kind", ["ugm", "ugn", "ugc"])
def test_crafted_directories_are_refused(tmp_path, capsys, own_files, kind, change):
    p = tmp_path / f"c.{kind}"
    shutil.copy(own_files[kind], p)
    _rewrite_directory(p, change)
    assert_one_line_error(*run_main(capsys, "info", p), f"c.{kind}")


def test_ugm_with_nan_or_inverted_cells_written_through_the_api(tmp_path, capsys):
    from viewer.model.mesh import TetMesh

    m = demo_mesh(3000)
    p = m.points.copy()
    p[5] = np.nan
    write_ugm(tmp_path / "nan.ugm", TetMesh(p, m.cells, m.scalar, "demo"))
    for args in _consumers(tmp_path / "nan.ugm", tmp_path):
        assert_one_line_error(*run_main(capsys, *args), "nan")
    cells = m.cells.copy()
    cells[:3] = cells[:3][:, [0, 2, 1, 3]]
    write_ugm(tmp_path / "inv.ugm", TetMesh(m.points, cells, m.scalar, "demo"))
    rc, err = run_main(capsys, "import", tmp_path / "inv.ugm", "-o", tmp_path / "fixed.ugm", "--quiet")
    assert rc == 0 and err == [f"ugview: warning: {tmp_path / 'inv.ugm'}: re-oriented 3 inverted cells "
                               "(swapped two vertices)"]
    from viewer.io.ugm import read_ugm

    assert (read_ugm(tmp_path / "fixed.ugm").signed_volumes() > 0).all()


# ---------------------------------------------------------------- 4. foreign inputs
def _grid_files(folder: Path, dims=(5, 4, 3), q_dims=None, nan_at=None, q_size=None) -> Path:
    i, j, k = np.meshgrid(*(np.arange(d) for d in dims), indexing="ij")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)]).astype(np.float32)
    if nan_at is not None:
        pts[0, nan_at] = np.nan
    (folder / "gxyz.bin").write_bytes(struct.pack(">3i", *dims) + pts.astype(">f4").tobytes())
    qd = q_dims or dims
    body = np.ones(5 * int(np.prod(qd)) if q_size is None else q_size, ">f4").tobytes()
    (folder / "gq.bin").write_bytes(struct.pack(">3i", *qd) + np.zeros(4, ">f4").tobytes() + body)
    return folder / "gxyz.bin"


@pytest.mark.parametrize("name, content, words", [
    ("pic.vtu", b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 20, "cannot read as .vtu"),
    ("r.vtk", np.random.default_rng(1).bytes(5000), "not a valid .vtk file"),
    ("r.msh", np.random.default_rng(2).bytes(5000), "cannot read as .msh"),
    ("r.bin", np.random.default_rng(3).bytes(5000), "unknown file type"),
    ("r.xyz", np.random.default_rng(4).bytes(5000), "unknown file type"),
    ("e.vtk", b"", "cannot read as .vtk"),
    ("huge.vtk", b"# vtk DataFile Version 4.2\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 900000000 float\n",
     "header claims 900,000,000 points"),
    ("hugexyz.bin", struct.pack(">3i", 1 << 30, 1 << 30, 1 << 30) + b"\0" * 100, "header claims")])
def test_foreign_files(tmp_path, capsys, name, content, words):
    p = tmp_path / name
    p.write_bytes(content)
    for args in (("import", p, "-o", tmp_path / "o.ugm"), ("info", p), ("normalize", p, "-o", tmp_path / "o.ugn")):
        assert_one_line_error(*run_main(capsys, *args), words)
    assert not (tmp_path / "o.ugm").exists()


def test_plot3d_q_with_other_dims(tmp_path, capsys):
    g = _grid_files(tmp_path, q_dims=(5, 4, 4))
    assert_one_line_error(*run_main(capsys, "import", g, "-o", tmp_path / "o.ugm"),
                          "gq.bin", "(5, 4, 4) disagree with the grid's (5, 4, 3)")


def test_plot3d_q_claiming_more_than_it_holds(tmp_path, capsys):
    g = _grid_files(tmp_path, q_size=10)
    assert_one_line_error(*run_main(capsys, "import", g, "-o", tmp_path / "o.ugm"), "gq.bin", "truncated")
    (tmp_path / "gq.bin").write_bytes(struct.pack(">3i", 100000, 100000, 100000) + b"\0" * 200)
    assert_one_line_error(*run_main(capsys, "import", g, "-o", tmp_path / "o.ugm"), "gq.bin", "disagree")


def test_plot3d_grid_with_nan(tmp_path, capsys):
    g = _grid_files(tmp_path, nan_at=7)
    assert_one_line_error(*run_main(capsys, "import", g, "-o", tmp_path / "o.ugm"),
                          "1 vertex with NaN or Inf coordinates")


def test_plot3d_grid_one_point_thick(tmp_path, capsys):
    g = _grid_files(tmp_path, dims=(5, 4, 1))
    assert_one_line_error(*run_main(capsys, "import", g, "-o", tmp_path / "o.ugm"),
                          "has no cells", "5x4x1 grid")


def test_q_file_that_is_a_directory(tmp_path, capsys):
    g = _grid_files(tmp_path)
    assert_one_line_error(*run_main(capsys, "import", g, "--q", tmp_path, "-o", tmp_path / "o.ugm"),
                          "is a directory")


def test_meshio_format_needing_a_missing_package(tmp_path, capsys, monkeypatch):
    from meshio._helpers import reader_map

    def needs_h5py(path):
        raise ModuleNotFoundError("No module named 'h5py'", name="h5py")

    monkeypatch.setitem(reader_map, "vtu", needs_h5py)
    p = tmp_path / "x.vtu"
    p.write_bytes(b"<VTKFile/>")
    assert_one_line_error(*run_main(capsys, "import", p, "-o", tmp_path / "o.ugm"),
                          "needs the Python package 'h5py'")


# ---------------------------------------------------------------- 6. help and README
OWN_COMMANDS = [("import",), ("info",), ("normalize",), ("metacells",), ("generate",), ("generate", "demo"),
                ("generate", "subdivide")]


def _subparser(names: tuple[str, ...]):
    import argparse

    from viewer.cli import build_parser

    p = build_parser()
    for name in names:
        sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
        p = sub.choices[name]
    return p


@pytest.mark.parametrize("names", OWN_COMMANDS, ids=" ".join)
def test_every_option_and_argument_is_explained(names):
    import argparse

    p = _subparser(names)
    assert p.description, names
    for a in p._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        assert a.help and a.help != argparse.SUPPRESS, (names, a.dest)
    text = p.format_help()
    for a in p._actions:
        for flag in a.option_strings:
            assert flag in text


def test_help_mentions_what_the_commands_do_with_memory_and_temporaries():
    for names in (("normalize",), ("metacells",), ("generate", "subdivide")):
        text = " ".join(_subparser(names).format_help().split())
        assert "--memory SIZE" in text and "at least 1M" in text and "--tmpdir DIR" in text
    assert "every block's checksum is verified" in " ".join(_subparser(("info",)).format_help().split())


@pytest.mark.slow
def test_readme_tour_lines_run_as_written(tmp_path):
    """Every Tour line of the README, from a checkout beside ../shared, as a new user types it
    (comments stripped; `view` needs a window: the viewer's tests cover it)."""
    if not (DATA / "bluntfinxyz.bin").exists():
        pytest.skip("NASA data not found in ../shared/data")
    root = Path(__file__).resolve().parents[2]
    readme = (root / "README.md").read_text()
    tour = readme.split("## Tour", 1)[1].split("```")[1]
    lines = [ln.split("#", 1)[0].split() for ln in tour.strip().splitlines()]
    lines = [ln for ln in lines if ln and ln[1] != "view"]
    assert len(lines) >= 9
    repo = tmp_path / "checkout"
    repo.mkdir()
    (repo / "assets").symlink_to(root / "assets")
    (tmp_path / "shared").symlink_to(DATA.parent)
    for line in lines:
        r = subprocess.run([*UGVIEW, *line[1:], *(["--quiet"] if line[1] == "render" else [])],
                           cwd=repo, capture_output=True, text=True)
        assert r.returncode == 0, (line, r.stderr)
    info = subprocess.run([*UGVIEW, "info", "bluntfin8.ugm", "--json"], cwd=repo, capture_output=True, text=True)
    assert json.loads(info.stdout)["cells"] == 8 * 187_318
    assert all((repo / f).stat().st_size > 1000
               for f in ("bluntfin.png", "bluntfin-mir.png", "shock.png", "bluntfin-ooc.png"))


# ---------------------------------------------------------------- odds and ends a user meets
def test_q_file_for_a_mesh_that_is_not_plot3d(work, capsys):
    assert_one_line_error(*run_main(capsys, "import", work / "m.ugm", "--q", work / "q.bin", "-o", work / "x.ugm"),
                          "--q gives the Q file of a PLOT3D grid", ".ugm")


def test_output_folder_that_is_a_file(work, capsys):
    for args in (("import", work / "m.ugm", "-o", work / "m.ugm" / "x.ugm"),
                 ("normalize", work / "m.ugm", "-o", work / "m.ugm" / "x.ugn")):
        assert_one_line_error(*run_main(capsys, *args), "is a file, not a folder")


def test_output_name_too_long(work, capsys):
    rc, err = run_main(capsys, "normalize", work / "m.ugm", "-o", work / ("a" * 300 + ".ugn"), "--quiet")
    assert_one_line_error(rc, err, "file name too long")
    assert temporaries(work) == []


def test_info_into_a_closed_pipe_is_quiet(own_files):
    r = subprocess.run(f"{sys.executable} -m viewer.cli info {own_files['ugm']} --json | true", shell=True,
                       capture_output=True, text=True)
    assert r.stderr == ""


def test_preprocessing_a_plot3d_grid_takes_q_and_scalar(tmp_path, capsys):
    """The 'pass --q QFILE' hint must be something these commands accept."""
    g = _grid_files(tmp_path)
    q = tmp_path / "solution.bin"
    (tmp_path / "gq.bin").rename(q)
    rc, err = run_main(capsys, "normalize", g, "-o", tmp_path / "g.ugn", "--quiet")
    assert_one_line_error(rc, err, "pass --q QFILE")
    assert run_main(capsys, "normalize", g, "--q", q, "-o", tmp_path / "g.ugn", "--quiet")[0] == 0
    assert run_main(capsys, "metacells", g, "--q", q, "--scalar", "energy", "-o", tmp_path / "g.ugc",
                    "--quiet")[0] == 0
    assert run_main(capsys, "generate", "subdivide", g, "--q", q, "--levels", "1", "-o", tmp_path / "g.ugm",
                    "--quiet")[0] == 0
    from viewer.io.ugc import describe as ugc_describe
    from viewer.io.ugn import describe as ugn_describe

    assert ugn_describe(tmp_path / "g.ugn")["cells"] == 5 * 4 * 3 * 2
    assert ugc_describe(tmp_path / "g.ugc")["scalar"] == "energy"


def test_a_pipe_is_refused_without_blocking(tmp_path, capsys):
    fifo = tmp_path / "p.vtk"
    os.mkfifo(fifo)
    for args in (("info", fifo), ("import", fifo, "-o", tmp_path / "o.ugm"),
                 ("normalize", fifo, "-o", tmp_path / "o.ugn")):
        assert_one_line_error(*run_main(capsys, *args), "not a regular file")
    from viewer.preprocess.normalize import normalize

    with pytest.raises(UgviewError, match="not a regular file"):
        normalize(fifo, tmp_path / "o.ugn", progress=False)


def test_info_on_a_mir_entry_is_one_error_line(tmp_path, capsys, own_files):
    p = tmp_path / "e.mir"
    data = bytearray(own_files["ugn"].read_bytes())
    data[:8] = b"UGVMIRX\0"
    p.write_bytes(bytes(data))
    rc, err = run_main(capsys, "info", p)
    assert_one_line_error(rc, err, "e.mir", ".mir file")
