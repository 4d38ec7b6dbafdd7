"""Bad input and bad luck: full disks, interruptions, corrupt and foreign files, bad arguments.

The standard: a clear one-line error (exit status 2), never a traceback for a
user mistake, never a half-written output where a good one was, no temporaries
left behind. Most tests run the CLI in-process (``viewer.cli.main``); those that
interrupt or need a real full file system run ``ugview`` as a child.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from viewer.cli import main
from viewer.io import container as container_mod
from viewer.io.ugm import write_ugm
from viewer.preprocess import extsort, metacells, subdivide
from viewer.preprocess.generate import demo_mesh

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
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
    "subdivide2": ("generate", "subdivide", "m.ugm", "--levels", "2", "-o", "good.ugn", "--memory", "4M",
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
    budgets = {"subdivide2": [0, 2_000_000, 12_000_000], "import": [0, 20_000, 300_000],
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
    """Ctrl-C: exit 130, one line, old output intact, temporaries gone at once. SIGKILL: old
    output intact; the next run removes the killed run's temporaries and succeeds."""
    write_ugm(tmp_path / "big.ugm", demo_mesh(400_000), source="test")
    for name, args in INTERRUPTIBLE.items():
        out = tmp_path / args[-1]
        out.write_bytes(b"old good output")
        rc, err = _interrupt_part_way(tmp_path, args, signal.SIGINT)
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


def test_import_onto_its_own_input_keeps_a_valid_file(work, capsys, monkeypatch):
    """Import reads the whole input before it writes, and writes atomically: same path is safe."""
    monkeypatch.chdir(work)
    assert run_main(capsys, "import", "m.ugm", "-o", "m.ugm", "--quiet")[0] == 0
    assert run_main(capsys, "info", "m.ugm")[0] == 0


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
    real_open = open

    def failing_open(file, mode="r", *a, **k):
        if "w" in mode and ".ugtmp-" in str(file):
            raise PermissionError(errno.EACCES, "Permission denied", str(file))
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr("builtins.open", failing_open)
    for args in (("import", work / "m.ugm", "-o", work / "x.ugm"),
                 ("normalize", work / "m.ugm", "-o", work / "x.ugn")):
        rc, err = run_main(capsys, *args)
        assert_one_line_error(rc, err, "permission denied")
    monkeypatch.undo()
    assert temporaries(work) == []
