"""Distributed ZSweep (viewer/render/mpi.py): ``mpiexec -n 2`` and ``-n 3`` give the single-process
image within 1/255 (in core and out of core, small meshes and Blunt Fin), ``--stats`` lists every
rank, and a failing or killed rank ends the job with nothing left behind.

Skipped where mpi4py or mpiexec is missing (``pip install -e '.[mpi]'``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from viewer.render import mpi as M

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BIN = Path(sys.executable).parent
MPIEXEC = shutil.which("mpiexec", path=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
TOL = 1 / 255
SIZE = "128x128"

needs_mpi = pytest.mark.skipif(MPIEXEC is None or __import__("importlib").util.find_spec("mpi4py") is None,
                               reason="mpi4py or mpiexec missing (pip install -e '.[mpi]')")


def ugview() -> list[str]:
    exe = BIN / "ugview"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "viewer.cli"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    for v in M.THREAD_VARS + ("UGVIEW_MPI",):
        env.pop(v, None)
    return env


def mpirun(n: int, args: list[str], timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([MPIEXEC, "-n", str(n), *ugview(), "render", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=_env(), **kw)


# ----------------------------------------------------------------- no MPI
def test_plain_run_does_not_import_mpi4py():
    code = ("import os, sys\n"
            "for v in ('PMI_SIZE', 'PMI_RANK', 'PMIX_RANK', 'OMPI_COMM_WORLD_SIZE', 'MPI_LOCALNRANKS'):\n"
            "    os.environ.pop(v, None)\n"
            "from viewer.render.mpi import world\n"
            "print(world(), 'mpi4py' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == ["None", "False"], out.stderr


def test_chunks_are_consecutive_and_many():
    for n_tiles, ntx, ranks in [(1024, 32, 2), (16, 4, 3), (7, 7, 2), (1, 1, 4)]:
        chunks = M.chunks_of(n_tiles, ntx, ranks)
        assert [a for a, _ in chunks] == [0] + [b for _, b in chunks[:-1]] and chunks[-1][1] == n_tiles
        assert all(b - a <= min(M.MAX_CHUNK, ntx) for a, b in chunks)
        assert len(chunks) >= min(n_tiles, M.CHUNKS_PER_RANK * ranks)


def test_threads_and_devices_per_local_rank():
    env: dict[str, str] = {}
    M.configure_env(0, 3, env)
    cores = len(os.sched_getaffinity(0))
    assert env["POCL_CPU_MAX_CU_COUNT"] == env["POCL_MAX_PTHREAD_COUNT"] == str(max(1, cores // 3))
    env = {"POCL_MAX_PTHREAD_COUNT": "7", "UGVIEW_CL_DEVICE": "0:0, 0:1"}
    M.configure_env(3, 4, env)
    assert env == {"POCL_MAX_PTHREAD_COUNT": "7", "UGVIEW_CL_DEVICE": "0:1"}


def test_mir_row_cuts_balance_the_sampled_records():
    from viewer.render.mpi_mir import cell_range, row_cuts

    hist = np.zeros(100)
    hist[40:60] = 1000  # all records in 20 rows
    cuts = row_cuts(hist, 64, 4)
    assert cuts[0] == 0 and cuts[-1] == 100 and (np.diff(cuts) >= 0).all()
    assert 40 <= cuts[1] < cuts[2] < cuts[3] <= 60  # each rank a quarter of the records
    assert [cell_range(10, r, 3) for r in range(3)] == [(0, 3), (3, 6), (6, 10)]


# ------------------------------------------------------------------ inputs
@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    import warnings

    from viewer.io import load
    from viewer.io.ugm import write_ugm
    from viewer.preprocess import generate
    from viewer.preprocess.metacells import build_metacells

    d = tmp_path_factory.mktemp("mpi")
    out = {}
    for name, mesh in (("demo", generate.demo_mesh(3000)), ("holed", generate.holed_mesh(6))):
        write_ugm(d / f"{name}.ugm", mesh)
        build_metacells(mesh, d / f"{name}.ugc", vertices_per_metacell=200, progress=False)
        out[name] = d
    xyz, q = DATA / "bluntfinxyz.bin", DATA / "bluntfinq.bin"
    if xyz.exists() and q.exists():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mesh = load(xyz, q=q)
        write_ugm(d / "bluntfin.ugm", mesh)
        build_metacells(mesh, d / "bluntfin.ugc", progress=False)
        out["bluntfin"] = d
    return out


def reference(path: Path, method: str, tile: int, size: int = 128) -> np.ndarray:
    """The single-process image, as ``ugview render`` frames it (header bounds, default TF)."""
    from viewer.io import load
    from viewer.model import Camera, TransferFunction
    from viewer.render.dispatch import input_summary
    from viewer.render.ooc import render_ooc
    from viewer.render.zsweep import render_zsweep

    info = input_summary(path)
    cam = Camera.reset_to(info["bounds"])
    tf = TransferFunction.default(info["scalar_range"], info["bounds"])
    if method == "zsweep":
        return render_zsweep(load(path), cam, tf, size, size, tile=tile)
    return render_ooc(path, cam, tf, size, size, tile=tile)


CASES = [("demo", "zsweep", 2, 16), ("demo", "ooc", 3, 16), ("holed", "zsweep", 3, 16), ("holed", "ooc", 2, 16),
         ("bluntfin", "zsweep", 3, 16), ("bluntfin", "ooc", 2, 32),
         # in core with at least 8 bands a rank: whole bands are the chunks (band_chunks)
         ("bluntfin", "zsweep", 2, 8), ("demo", "zsweep", 3, 4)]


@needs_mpi
@pytest.mark.parametrize("name,method,n,tile", CASES, ids=[f"{a}-{b}-n{c}" for a, b, c, _ in CASES])
def test_ranks_give_the_single_process_image(inputs, name, method, n, tile, tmp_path):
    if name not in inputs:
        pytest.skip(f"NASA grid not found in {DATA}")
    src = inputs[name] / f"{name}.{'ugm' if method == 'zsweep' else 'ugc'}"
    out, stats = tmp_path / "out.npy", tmp_path / "stats.json"
    r = mpirun(n, [src, "--method", method, "--size", SIZE, "--tile", tile, "-o", out, "--stats", stats,
                   "--quiet"])
    assert r.returncode == 0, r.stderr
    img = np.load(out)
    ref = reference(src, method, tile)
    assert ref[..., 3].max() > 0.2
    assert np.abs(img - ref).max() < TOL
    st = json.loads(stats.read_text())
    assert st["method"] == method and st["mpi"]["size"] == n
    ntx = -(-128 // tile)
    assert st["mpi"]["max_buffered_tiles"] <= st["mpi"]["window_bands"] * ntx  # rank 0's bound
    if method == "zsweep":  # whole bands while there are 8 a rank, else chunks of tiles within bands
        assert (st["mpi"]["chunks"] == ntx and st["mpi"]["chunk_tiles"] == ntx) == (ntx >= M.BANDS_PER_RANK * n)
        # one launch a chunk at least, every rank's counted
        assert st["launches"] == sum(e["launches"] for e in st["ranks"]) >= st["mpi"]["chunks"]
    ranks = st["ranks"]
    assert [e["rank"] for e in ranks] == list(range(n))
    for e in ranks:
        assert set(e) >= {"rank", "host", "seconds", "busy_seconds", "tiles", "cells_read", "bytes_read",
                          "peak_rss_mb"}
        assert 0 <= e["busy_seconds"] <= e["seconds"] <= st["seconds"] + 1e-6 and e["peak_rss_mb"] > 0
        assert e["bytes_read"] >= 0 and e["cells_read"] >= 0  # a rank may get only empty tiles
    assert sum(e["bytes_read"] for e in ranks) > 0 and sum(e["cells_read"] for e in ranks) > 0
    assert sum(e["tiles"] for e in ranks) == st["tiles"] == (-(-128 // tile)) ** 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npy", "stats.json"]


# ------------------------------------------------------------------ faults
def _one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("ugview: error:")]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    return lines[0]


@needs_mpi
def test_error_on_one_rank_ends_every_rank(inputs, tmp_path):
    """MPMD: rank 1 alone is given a missing input (set-up phase), then, in a second job, a memory
    budget too small for its metacells (raised inside the render, while rank 0 renders)."""
    d = inputs["demo"]
    out = tmp_path / "out.png"
    common = ["--size", SIZE, "--tile", "16", "-o", out, "--quiet"]
    for bad, said in (([d / "nowhere.ugm", "--method", "zsweep"], "rank 1 on "),
                      ([d / "demo.ugc", "--method", "ooc", "--memory", "200K"], "memory budget")):
        good = [d / ("demo.ugm" if "zsweep" in bad else "demo.ugc"), "--method", bad[2]]
        cmd = [MPIEXEC, "-n", "1", *ugview(), "render", *map(str, good + common), ":",
               "-n", "1", *ugview(), "render", *map(str, bad + common)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=_env())
        assert r.returncode == 2, (r.returncode, r.stderr)
        assert said in _one_error_line(r.stderr)
        assert list(tmp_path.iterdir()) == []


@needs_mpi
def test_bad_argument_is_one_line(inputs, tmp_path):
    r = mpirun(3, [inputs["demo"] / "demo.ugm", "--size", "0x5", "-o", tmp_path / "o.png"])
    assert r.returncode == 2 and "--size" in _one_error_line(r.stderr)
    assert list(tmp_path.iterdir()) == []


def _rank_pids(root: int) -> dict[int, int]:
    """PMI_RANK -> pid of the processes under ``root``."""
    import psutil

    out = {}
    for p in psutil.Process(root).children(recursive=True):
        try:
            if "render" not in p.cmdline():  # rank 0's watcher has its environment too
                continue
            env = Path(f"/proc/{p.pid}/environ").read_bytes().split(b"\0")
        except (OSError, psutil.Error):
            continue
        for kv in env:
            if kv.startswith(b"PMI_RANK="):
                out[int(kv[9:])] = p.pid
    return out


def _kill_rank_once(proc: subprocess.Popen, folder: Path, tag: str, victim: int, timeout: float,
                    after: float = 0.0) -> int:
    """SIGKILL rank ``victim`` of the job ``proc`` once a file named with ``tag`` shows in ``folder``
    (``after`` seconds later); the job's exit status."""
    t0 = time.monotonic()
    try:
        while not any(tag in p.name for p in folder.iterdir()):
            assert proc.poll() is None and time.monotonic() - t0 < timeout, proc.communicate()
            time.sleep(0.02)
        time.sleep(after)
        os.kill(_rank_pids(proc.pid)[victim], signal.SIGKILL)
        return proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@needs_mpi
@pytest.mark.parametrize("victim", [1, 0])
def test_killed_rank_ends_the_job_and_leaves_nothing(inputs, tmp_path, victim):
    pytest.importorskip("psutil")
    name = "bluntfin" if "bluntfin" in inputs else "demo"
    out = tmp_path / "out.png"
    proc = subprocess.Popen([MPIEXEC, "-n", "2", *ugview(), "render", str(inputs[name] / f"{name}.ugm"),
                             "--method", "zsweep", "--size", "1024x1024", "--tile", "8", "-o", str(out),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    rc = _kill_rank_once(proc, tmp_path, ".ugtmp-", victim, timeout=60)  # once the render has begun
    assert rc != 0
    deadline = time.monotonic() + 10  # the watcher removes rank 0's temporary once rank 0 is gone
    while list(tmp_path.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.iterdir()) == []


API_SCRIPT = """
import sys, numpy as np
from mpi4py import MPI
from viewer.errors import UgviewError
from viewer.model import Camera, TransferFunction
from viewer.render.mpi import render_array
comm = MPI.COMM_WORLD
view = lambda b, r: (Camera.reset_to(b), TransferFunction.default(r, b))
img = render_array(comm, sys.argv[1], view, 128, 128, method="zsweep", tile=16)
assert (img is None) == (comm.Get_rank() != 0)
if img is not None:
    np.save(sys.argv[2], img)
import viewer
rgba = viewer.render(sys.argv[1], comm=comm, size=(128, 128), method="ooc", alpha=True, cache=sys.argv[3])
rgb = viewer.render(sys.argv[1], comm=comm, size=(128, 128), method="zsweep")
assert (rgba is None) == (rgb is None) == (comm.Get_rank() != 0)
if rgba is not None:
    np.save(sys.argv[2] + ".ooc.npy", rgba)
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
mir = render_array(comm, sys.argv[1], view, 128, 128, method="mir", cache_dir=sys.argv[3])
if mir is not None:
    np.save(sys.argv[2] + ".mir.npy", mir)
try:  # rank 1 alone lacks its input: every rank raises the same error
    render_array(comm, sys.argv[1] + ".missing" if comm.Get_rank() == 1 else sys.argv[1], view, 64, 64)
except UgviewError as e:
    sys.stdout.write(f"error {comm.Get_rank()} {e}\\n")  # one write: the ranks' lines must not interleave
    sys.stdout.flush()
"""


@needs_mpi
def test_python_api_is_collective(inputs, tmp_path):
    """viewer.render.mpi.render_array and viewer.render(..., comm=MPI.COMM_WORLD) on 2 ranks."""
    script = tmp_path / "api.py"
    script.write_text(API_SCRIPT)
    src = inputs["demo"] / "demo.ugm"
    r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, str(script), str(src), str(tmp_path / "a.npy"),
                        str(tmp_path / "cache")],
                       capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 0, r.stderr
    assert np.abs(np.load(tmp_path / "a.npy") - reference(src, "zsweep", 16)).max() < TOL
    # viewer.render(..., comm=): out of core from a .ugm (rank 0 builds the metacells into the cache)
    import viewer

    one = viewer.render(src, size=(128, 128), method="ooc", alpha=True, cache=tmp_path / "cache1")
    assert np.abs(np.load(tmp_path / "a.npy.ooc.npy") - one).max() < TOL
    assert np.array_equal(np.load(tmp_path / "a.npy.mir.npy"), mir_reference(src, tmp_path / "mir1"))
    errors = sorted(ln for ln in r.stdout.splitlines() if ln.startswith("error"))
    assert [ln.split()[1] for ln in errors] == ["0", "1"] and all("rank 1 on" in ln for ln in errors)


def test_dispatch_window_and_heaviest_first():
    """Rank 0's dispatcher (no MPI needed): chunks only within the window of bands, the heaviest
    first once weights are known, bands into the sink in order whatever order tiles arrive in."""
    from viewer.render.image import ArraySink
    from viewer.render.sweep import tiles_of

    class Comm:
        def Get_size(self):  # noqa: N802 - mpi4py's name
            return 2

    tiles = list(tiles_of(64, 64, 16))  # 4 bands of 4 tiles
    sink = ArraySink(64, 64)
    band_bytes = 16 * 64 * 16
    m = M.Master(Comm(), tiles, 4, sink, memory=8 * 2 * band_bytes)  # a window of 2 bands
    assert m.window == 2 and m.chunks == [(a, a + 1) for a in range(16)]
    weights = np.zeros(16)
    weights[[2, 5]] = [10, 20]  # tile 5 (band 1) is the heaviest, then tile 2 (band 0)
    m.set_weights(weights)
    assert m.chunks == M.chunks_by_weight(weights, 4, 2)
    taken = []
    while (c := m.take()) not in (None, False):
        taken.append(c[0])
    assert taken[:2] == [5, 2] and sorted(taken) == list(range(8))  # bands 0 and 1 only
    for t in range(4, 8):  # band 1 arrives first: buffered, nothing written
        m.put(t, np.full((16, 16, 4), t, np.float32))
    assert m.emitted == 0 and sink.next_row == 0 and m.max_buffered == 4
    for t in range(4):
        m.put(t, np.full((16, 16, 4), t, np.float32))
    assert m.emitted == 2 and sink.next_row == 32
    assert m.take() is not False  # the window moved on
    assert sink.array[20, 20, 0] == 5 and sink.array[0, 0, 0] == 0


@pytest.mark.parametrize("width,height,tile", [(128, 128, 16), (100, 70, 16), (64, 64, 7)])
def test_chunk_lists_equal_the_whole_tile_lists(width, height, tile):
    """A rank's per-chunk lists (chunks straddling bands included) and the dispatcher's weights are
    what one process's tile_lists gives those tiles."""
    from viewer.model import Camera
    from viewer.preprocess.generate import demo_mesh
    from viewer.render import zsweep as Z
    from viewer.render.sweep import eye_vertices, tile_lists

    mesh = demo_mesh(3000)
    cam = Camera.reset_to(mesh.bounds).azimuth(30)
    ev, c4 = eye_vertices(cam, mesh.points, mesh.scalar), mesh.cells.astype(np.int32)
    ranges, (front, order) = Z.bin_cells(cam, ev, c4, tile, width, height), Z.sweep_order(ev, c4)
    ntx, nty = -(-width // tile), -(-height // tile)
    cells, offsets = tile_lists(ranges, order, ntx, nty)
    assert (M.tile_weights(ranges, ntx, nty) == np.diff(offsets)).all()
    assert np.array_equal(M.cell_fronts(ev, c4), front)
    # the ranks' share of the set-up: bin_cells and the fronts bit for bit (also with the eye
    # inside the mesh: vertices behind it cover the whole screen; and a parallel projection)
    for c in (cam, cam.copy().dolly(50.0), Camera.from_dict({**cam.to_dict(), "parallel_projection": True})):
        e = eye_vertices(c, mesh.points, mesh.scalar)
        want = Z.bin_cells(c, e, c4[5:], tile, width, height)
        got = M.bin_share(c, e, M._columns(c4[5:]), tile, width, height)
        assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(want, got, strict=True))
        assert np.array_equal(M.cell_fronts(e, M._columns(c4[5:])), Z.sweep_order(e, c4[5:])[0])
    for ranks in (1, 3, 7):
        # the cells' bands as the ranks share them (shared_cells): each rank's 1/N, merged
        cuts = [len(c4) * r // ranks for r in range(ranks + 1)]
        parts = [M.band_groups(tuple(x[lo:hi] for x in ranges), nty, base=lo) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]
        bands = M.merge_bands(np.concatenate([p[0] for p in parts]), np.stack([p[1] for p in parts]))
        whole = M.ChunkLists(ranges, front, ntx, nty)._bands()
        assert all(np.array_equal(x, y) for x, y in zip(bands, whole, strict=True))
        lists = M.ChunkLists(ranges, front, ntx, nty, bands)
        for a, b in M.chunks_of(ntx * nty, ntx, ranks) + [(r * ntx, min((r + 1) * ntx, ntx * nty)) for r in range(nty)]:
            cc, oo = lists(a, b)  # the chunks of tiles within bands, and whole bands (band_chunks)
            assert (cc == cells[offsets[a]:offsets[b]]).all() and (oo == offsets[a:b + 1] - offsets[a]).all()
        # the whole-band dispatch's estimate: each rank's cells listed per band, summed
        per_band = sum(M.band_weights(tuple(x[lo:hi] for x in ranges), nty) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True))
        assert (per_band == np.diff(offsets[::ntx])).all()
    whole_bands = M.band_chunks(ntx * nty, ntx, 1)
    assert whole_bands is None or whole_bands == [(r * ntx, (r + 1) * ntx) for r in range(nty)]


# -------------------------------------------------------------------- MIR
def mir_reference(path: Path, cache: Path, size: int = 128) -> np.ndarray:
    from viewer.model import Camera, TransferFunction
    from viewer.render.dispatch import input_summary
    from viewer.render.mir import render_mir

    info = input_summary(path)
    cam = Camera.reset_to(info["bounds"])
    tf = TransferFunction.default(info["scalar_range"], info["bounds"])
    return render_mir(path, cam, tf, size, size, cache_dir=cache).image


MIR_CASES = [("holed", 2), ("holed", 3), ("demo", 3), ("bluntfin", 2), ("bluntfin", 3)]


@needs_mpi
@pytest.mark.parametrize("name,n", MIR_CASES, ids=[f"{a}-mir-n{b}" for a, b in MIR_CASES])
def test_mir_ranks_give_the_single_process_image(inputs, name, n, tmp_path):
    """Distributed MIR (viewer/render/mpi_mir.py): the single process's image bit for bit (the
    sort's ties are canonical), every rank in --stats with its rows, its part entry used again by
    a second render and by a distributed and a one-process ``ugview composite``."""
    if name not in inputs:
        pytest.skip(f"NASA grid not found in {DATA}")
    src = inputs[name] / f"{name}.ugm"
    cache, out, stats = tmp_path / "cache", tmp_path / "out" / "o.npy", tmp_path / "out" / "s.json"
    out.parent.mkdir()
    args = [src, "--method", "mir", "--size", SIZE, "--cache", cache, "--stats", stats, "--quiet"]
    r = mpirun(n, [*args, "-o", out])
    assert r.returncode == 0, r.stderr
    ref = mir_reference(src, tmp_path / "ref")
    img = np.load(out)
    assert ref[..., 3].max() > 0.2
    assert np.array_equal(img, ref)
    st = json.loads(stats.read_text())
    assert st["method"] == "mir" and st["mpi"]["size"] == n and st["cache_hit"] is False
    ranks = st["ranks"]
    assert [e["rank"] for e in ranks] == list(range(n))
    cuts = st["mpi"]["row_cuts"]
    assert cuts[0] == 0 and cuts[-1] == 128 and [e["rows"] for e in ranks] == [cuts[k:k + 2] for k in range(n)]
    for e in ranks:
        assert set(e) >= {"rank", "host", "seconds", "busy_seconds", "rows", "cells_read", "bytes_read",
                          "peak_rss_mb", "records"}
        assert 0 <= e["busy_seconds"] <= e["seconds"] <= st["seconds"] + 1e-6
    assert sum(e["cells_read"] for e in ranks) == st["cells"]  # each cell projected by one rank
    assert st["segments"] == sum(e["records"] for e in ranks) > 0
    assert len(list(cache.glob("*.mir"))) == n  # one part a rank
    r = mpirun(n, [*args, "-o", out])  # again: every part is found, nothing projected
    assert r.returncode == 0, r.stderr
    assert json.loads(stats.read_text())["cache_hit"] is True and np.array_equal(np.load(out), img)
    entry = st["cache_entry"]
    for cmd in ([MPIEXEC, "-n", str(5 - n), *ugview()], ugview()):  # another N, and one process
        r = subprocess.run([*cmd, "composite", entry, "--tf", str(tmp_path / "tf.json"), "-o",
                            str(tmp_path / "c.npy"), "--quiet"], capture_output=True, text=True, timeout=120,
                           env=_env()) if _write_tf(src, tmp_path / "tf.json") else None
        assert r is not None and r.returncode == 0, r.stderr
        assert np.array_equal(np.load(tmp_path / "c.npy"), img)
    assert sorted(p.name for p in out.parent.iterdir()) == ["o.npy", "s.json"]


def _write_tf(src: Path, path: Path) -> bool:
    from viewer.model import TransferFunction
    from viewer.render.dispatch import input_summary

    info = input_summary(src)
    TransferFunction.default(info["scalar_range"], info["bounds"]).save(path)
    return True


MIR_FAULT_SCRIPT = """
import sys
from mpi4py import MPI
from viewer.errors import UgviewError
from viewer.model import Camera, TransferFunction
from viewer.render.dispatch import input_summary
from viewer.render.image import ArraySink
from viewer.render.mpi import RankFailed, hosts
from viewer.render.mpi_mir import render_mir_parallel
from viewer.render.stats import RenderStats

comm = MPI.COMM_WORLD
rank = comm.Get_rank()
path, cache, where, who, after = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])


class Boom:  # the cancel event: raises on the ``after``-th check (projection on a worker thread, writing)
    n = after

    def is_set(self):
        Boom.n -= 1
        if Boom.n < 0:
            raise UgviewError("injected failure while projecting")
        return False


class FullDisk(ArraySink):  # rank 0's sink fails after its first band
    puts = 0

    def put(self, x0, y0, tile):
        FullDisk.puts += 1
        if FullDisk.puts > 1:
            raise OSError(28, "No space left on device")
        super().put(x0, y0, tile)


info = input_summary(path)
cam, tf = Camera.reset_to(info["bounds"]), TransferFunction.default(info["scalar_range"], info["bounds"])
sink = None if rank else (FullDisk if where == "sink" else ArraySink)(128, 128)
hosts(comm)
try:
    render_mir_parallel(comm, path, cam, tf, 128, 128, memory=1 << 20, cache_dir=cache, sink=sink,
                        stats=RenderStats(), cancel=Boom() if where == "project" and rank == who else None)
except UgviewError as e:
    sys.stderr.write(f"ugview: error: {e}\\n")
    sys.exit(2)
except RankFailed:
    sys.exit(2)
"""


@needs_mpi
@pytest.mark.parametrize("where,who,after", [("project", 1, 0), ("project", 1, 40), ("project", 0, 25),
                                             ("sink", 0, 0)])
def test_mir_error_on_one_rank_ends_every_rank(inputs, tmp_path, where, who, after):
    """An error on one rank during distributed MIR: in the rounds (at once, or mid-way with 1M of
    memory: many rounds), or rank 0's sink failing mid-composite while rank 1 sends its rows:
    every rank ends with exit 2, one error line, no rank hangs."""
    name = "bluntfin" if "bluntfin" in inputs else "demo"
    script = tmp_path / "fault.py"
    script.write_text(MIR_FAULT_SCRIPT)
    r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, str(script), str(inputs[name] / f"{name}.ugm"),
                        str(tmp_path / "cache"), where, str(who), str(after)],
                       capture_output=True, text=True, timeout=180, env=_env())
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = _one_error_line(r.stderr)
    assert ("No space left" in line) if where == "sink" else ("injected failure" in line)
    assert ("rank 1 on " in line) == (who == 1)
    assert not [p for p in (tmp_path / "cache").rglob("*") if "tmp" in p.name or p.is_dir()]  # no sort runs


@needs_mpi
def test_mir_bad_input_on_one_rank_is_one_line(inputs, tmp_path):
    d = inputs["holed"]
    out = tmp_path / "out.png"
    common = ["--method", "mir", "--size", SIZE, "--cache", str(tmp_path / "cache"), "-o", str(out), "--quiet"]
    cmd = [MPIEXEC, "-n", "1", *ugview(), "render", str(d / "holed.ugm"), *common, ":",
           "-n", "1", *ugview(), "render", str(d / "missing.ugm"), *common]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 2 and "rank 1 on " in _one_error_line(r.stderr)
    assert not out.exists()


@needs_mpi
def test_auto_picks_mir_for_a_ugn_under_mpi(inputs, tmp_path):
    """A .ugn holds no vertex indices: auto renders it with MIR, distributed, with one process's image."""
    from viewer.render.mir_cache import prepare_ugn

    (tmp_path / "cache").mkdir()
    ugn = prepare_ugn(inputs["holed"] / "holed.ugm", tmp_path / "cache", 64 << 20, progress=False)
    out, stats = tmp_path / "o.npy", tmp_path / "s.json"
    r = mpirun(2, [ugn, "--size", SIZE, "--cache", tmp_path / "cache", "-o", out, "--stats", stats, "--quiet"])
    assert r.returncode == 0, r.stderr
    st = json.loads(stats.read_text())
    assert st["method"] == "mir" and len(st["ranks"]) == 2
    assert np.array_equal(np.load(out), mir_reference(ugn, tmp_path / "ref"))


def test_mir_rounds_group_stably_and_reuse_their_buffers():
    """The rounds' grouping by destination equals the stable sort by owning rank, whether the round
    is one array or pieces of several batches, its records in long runs of one destination (copied
    run by run) or scattered (one compress a destination up to PARTITION_MAX ranks, the argsort
    beyond, uint16 destinations beyond 256 ranks), with empty pixel ranges; a round of one piece
    and one destination is sent as it is; a receive buffer is used again only once no view of it is
    left (the sort may still hold the records of a round); the records taken for a round are the
    pending ones in order, as views of the batches."""
    from collections import deque

    from viewer.render.mir_cache import RECORD
    from viewer.render.mpi_mir import Rounds

    class Comm:
        def __init__(self, n):
            self.n = n

        def Get_size(self):  # noqa: N802 - mpi4py's name
            return self.n

    rng = np.random.default_rng(3)
    n, W, H = 5000, 64, 64
    for runs in (False, True):
        recs = np.zeros(n, RECORD)
        pix = np.repeat(rng.integers(0, W * H, n // 250), 250) if runs else rng.integers(0, W * H, n)
        recs["key"] = (pix.astype(np.uint64) << np.uint64(32)) | np.arange(n, dtype=np.uint64)
        recs["zb"], recs["sf"], recs["sb"] = rng.random((3, n))
        for size in (1, 2, 3, 17, 300):
            cuts = np.linspace(0, H * W, size + 1).astype(np.uint64)
            if size > 2:
                cuts[1] = cuts[2]  # rank 1 owns no pixel
            dest = np.searchsorted(cuts[1:-1], recs["key"] >> np.uint64(32), side="right")
            want = recs[np.argsort(dest, kind="stable")]
            for split in ([], [1700], [1, 2000, 2001, 4999]):
                r = Rounds(Comm(size), cuts, 1000)
                send, counts = r._group(np.split(recs, split) if split else recs)
                assert send.dtype == RECORD and (send == want).all(), (runs, size, split)
                assert (counts == np.bincount(dest, minlength=size)).all()
    r = Rounds(Comm(2), np.array([0, 8, 16], np.uint64), 100)
    one = recs[:300][recs["key"][:300] >> np.uint64(32) >= 8]  # every record to rank 1
    send, counts = r._group(one)
    assert send is one and counts.tolist() == [0, len(one)] and r.copied == 0
    a = r._receive_buffer(50, 5)
    held = a.view(RECORD).reshape(50)[:10]  # what the sort keeps of a round
    del a
    b = r._receive_buffer(60, 5)
    assert not np.shares_memory(held, b) and r.new_buffers == 2
    del held
    c = r._receive_buffer(70, 5)  # the first buffer is free again
    assert r.new_buffers == 2 and not np.shares_memory(b, c)
    pending = deque([recs[:30], recs[30:100], recs[100:400]])
    first = r._take(pending, 20)
    assert len(first) == 1 and np.shares_memory(first[0], recs) and (first[0] == recs[:20]).all()
    got = r._take(pending, 150)  # across three batches: views of each
    assert [len(p) for p in got] == [10, 70, 70] and (np.concatenate(got) == recs[20:170]).all()
    assert (np.concatenate(list(pending)) == recs[170:400]).all()
    r.release()
    assert r._pool == []


@needs_mpi
@pytest.mark.parametrize("victim", [1, 0])
def test_mir_killed_rank_ends_the_job_and_leaves_nothing(inputs, tmp_path, victim):
    """Distributed MIR: a rank killed outright while the ranks build their parts (records in the
    rounds, sort runs on disk, part entries being written) ends the job non-zero within a minute,
    and no temporary is left, in the cache (each rank's watcher) or beside the output (rank 0's)."""
    pytest.importorskip("psutil")
    from viewer.io.atomic import TMP_TAG
    from viewer.render.mir_cache import prepare_ugn

    name = "bluntfin" if "bluntfin" in inputs else "demo"
    src, cache, outdir = inputs[name] / f"{name}.ugm", tmp_path / "cache", tmp_path / "out"
    cache.mkdir()
    outdir.mkdir()
    prepare_ugn(src, cache, 64 << 20, progress=False)  # normalized before: the job's temporaries are its build's
    before = sorted(p.name for p in cache.iterdir())
    proc = subprocess.Popen([MPIEXEC, "-n", "2", *ugview(), "render", str(src), "--method", "mir", "--size",
                             "1024x1024", "--memory", "8M", "--cache", str(cache), "-o", str(outdir / "o.png"),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    rc = _kill_rank_once(proc, cache, TMP_TAG, victim, timeout=90, after=0.2)  # once the build has begun
    assert rc != 0

    def left() -> list[str]:
        return [p.name for p in [*cache.iterdir(), *outdir.iterdir()] if TMP_TAG in p.name or p.parent == outdir]

    deadline = time.monotonic() + 10  # the watchers remove the temporaries once their rank is gone
    while left() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert left() == []
    assert not [n for n in os.listdir(cache) if n not in before and not n.endswith(".mir")]


def test_mir_cell_cuts_balance_the_estimated_cost():
    """The ranks' cell ranges: whole blocks, every cell once, about equal estimated cost (records
    plus CELL_COST a cell) where the records crowd into a few blocks."""
    from viewer.render.mpi_mir import CELL_BLOCK, CELL_COST, cell_cuts

    n = 40 * CELL_BLOCK + 123
    rec = np.zeros(41)
    rec[5:9] = 1e6  # four heavy blocks
    for parts in (1, 2, 3, 7):
        cuts = cell_cuts(rec, n, CELL_BLOCK, parts)
        assert cuts[0] == 0 and cuts[-1] == n and (np.diff(cuts) >= 0).all()
        assert all(c % CELL_BLOCK == 0 for c in cuts[:-1])
        cost = [rec[a // CELL_BLOCK:-(-b // CELL_BLOCK)].sum() + CELL_COST * (b - a)
                for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        heaviest = 1e6 + CELL_COST * CELL_BLOCK  # one block: the grain
        assert max(cost) - min(cost) <= 2 * heaviest + 1e-6 or parts == 1
    two = cell_cuts(rec, n, CELL_BLOCK, 2)
    assert two[1] <= 9 * CELL_BLOCK  # not n / 2: the heavy blocks are near the start


ZS_FAULT_SCRIPT = """
import sys
from mpi4py import MPI
from viewer.errors import UgviewError
from viewer.io import load
from viewer.model import Camera, TransferFunction
from viewer.render import mpi as M
from viewer.render.dispatch import input_summary
from viewer.render.image import ArraySink
from viewer.render.stats import RenderStats

comm = MPI.COMM_WORLD
rank = comm.Get_rank()
path, where, who = sys.argv[1], sys.argv[2], int(sys.argv[3])
if rank == who and where == "setup":  # in this rank's share of the cells, before the exchange
    def cell_fronts(*a, **k):
        raise UgviewError("injected failure in the set-up")

    M.cell_fronts = cell_fronts
elif rank == who == 0:  # at its first chunk: its serving thread is answering the others by then
    def chunk_lists(self, a, b):
        raise UgviewError("injected failure while listing")

    M.ChunkLists.__call__ = chunk_lists
elif rank == who:  # once its estimates are sent: rank 0 dispatches (a worker may get no chunk at all)
    def chunk_lists_init(self, *a):
        raise UgviewError("injected failure while listing")

    M.ChunkLists.__init__ = chunk_lists_init
info = input_summary(path)
cam, tf = Camera.reset_to(info["bounds"]), TransferFunction.default(info["scalar_range"], info["bounds"])
mesh = load(path)
M.hosts(comm)
try:
    M.render_parallel(comm, "zsweep", mesh, cam, tf, 256, 256, tile=8, sink=ArraySink(256, 256) if rank == 0 else None,
                      stats=RenderStats())
except UgviewError as e:
    sys.stderr.write(f"ugview: error: {e}\\n")
    sys.exit(2)
except M.RankFailed:
    sys.exit(2)
"""


@needs_mpi
@pytest.mark.parametrize("where,who,n", [("setup", 1, 2), ("list", 1, 2), ("list", 0, 2), ("list", 2, 3)])
def test_zsweep_error_mid_render_ends_every_rank(inputs, tmp_path, where, who, n):
    """In-core ZSweep with rank 0's serving thread: an error on one rank before its share of the
    tile estimates reaches rank 0, or while the chunks go round (on a worker, or on rank 0 itself
    while its thread serves), ends every rank with exit 2 and one error line; no rank hangs."""
    script = tmp_path / "fault.py"
    script.write_text(ZS_FAULT_SCRIPT)
    r = subprocess.run([MPIEXEC, "-n", str(n), sys.executable, str(script), str(inputs["demo"] / "demo.ugm"), where,
                        str(who)], capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = _one_error_line(r.stderr)
    assert ("injected failure in the set-up" if where == "setup" else "injected failure while listing") in line
    assert (f"rank {who} on " in line) == (who != 0)
