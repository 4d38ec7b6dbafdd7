"""MPI benchmark (issue 14): Blunt Fin x8 (x64 with ``--x64``) at 1024 x 1024, in-core and
out-of-core ZSweep and MIR on 1 and 2 ranks at one OpenCL thread each, and a model that predicts the
efficiency at 16, 64 and 256 ranks.

* **1 rank** is the plain ``ugview render`` (no MPI) with ``POCL_MAX_PTHREAD_COUNT=1``; **2 ranks**
  is ``mpiexec -n 2 ugview render`` (each rank gets 1 thread of the 2 cores). Time: the render's
  ``seconds`` from ``--stats`` (rank 0's wall time from the first phase of the render to the last
  tile in the sink; reading the mesh and the interpreter start-up are not in it) and the whole
  command's wall time. Efficiency = T1 / (2 T2). Load imbalance = max / mean - 1 of the ranks'
  busy seconds (render time less the time spent waiting for a chunk). Medians of ``--repeats``
  interleaved runs.
* **Per-tile costs** are measured in this process at one thread: each rank's renderer of
  viewer/render/mpi.py fed one tile at a time by a local source (no MPI), the time between
  consecutive finished tiles being the tile's cost, plus the set-up: out of core the metacell
  screen boxes every rank repeats; in core (:func:`incore_parts`) the part every rank repeats
  (eye space, the vertices' tile numbers), the part the ranks share (fronts, tile ranges, bands:
  1/N each, then an ``Allgatherv``), each tile's and each band's listing, and the one-process
  render itself (T1).
* **The model** (assumptions in the written section): a rank's set-up as the code splits it
  (:func:`incore_setup` in core: repeated + shared / N + the exchange); the chunks as the code cuts
  them (in core whole bands while there are 8 a rank, :func:`viewer.render.mpi.band_chunks`, else
  :func:`viewer.render.mpi.chunks_by_weight`) go to whichever rank is free first, heaviest first
  within the window of bands (the dispatch of rank 0); a chunk costs its tiles' measured costs (in
  core less their own listings, plus the chunk's one listing), an assumed network overhead, and
  out of core the reads of the metacells its tiles meet beyond what one process reads; x64 and
  x512 scale the costs by their cell count over x8's. Its 2-rank prediction is printed beside the
  measurement.

``python benchmarks/mpi.py [--sets x8] [--x64 | --x64-ooc] [--methods zsweep,ooc,mir] [--size 1024]
[--repeats 3] [--no-model]`` writes the "MPI (issue 14)" section of benchmarks/results.md. MIR is measured like the others (every
run without its cache entry) and modelled from its phases (:func:`mir_model`).
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("POCL_MAX_PTHREAD_COUNT", "1")  # this process measures tiles at one thread
os.environ.setdefault("POCL_CPU_MAX_CU_COUNT", "1")

import numpy as np  # noqa: E402
from common import WORK, machine, markdown_table, ugview_cmd, write_section  # noqa: E402

from viewer.render.mpi import BANDS_PER_RANK  # noqa: E402

TITLE = "MPI (issue 14)"
MEMORY = {"zsweep": "2G", "ooc": "64M", "mir": "256M"}
NET_BYTES_PER_S = 1e9  # a rank's share of the network for the MIR exchange (assumed, a cluster network)
ROUND_LATENCY = 20e-6  # s per rank and round of the MIR exchange's Alltoall(v) (assumed, grows with N)
PAPER = "83 % at 16 processors (parallel ZSweep, Farias & Silva)"
CHUNK_OVERHEAD = 0.5e-3  # s a chunk: the request's round trip and its tiles to rank 0 (assumed, a cluster network)
CELLS = {"x8": 1, "x64": 8, "x512": 64}  # cells relative to x8


def _mpiexec() -> str:
    exe = shutil.which("mpiexec", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if exe is None:
        sys.exit("mpiexec not found: pip install -e '.[mpi]'")
    return exe


def mir_cache(work: Path) -> Path:
    """The MIR runs' cache folder: the normalized meshes stay, every view's entry is removed before
    each run, so every run projects and sorts (no cache hit)."""
    d = work / "mpi-mir-cache"
    d.mkdir(parents=True, exist_ok=True)
    for p in d.glob("*.mir"):
        p.unlink()
    return d


PIN = True  # 1 rank on one core (taskset -c 0), 2 ranks one core each (mpiexec -bind-to core)


def run(ranks: int, src: Path, method: str, size: int, work: Path | None = None) -> dict:
    """One render; its --stats plus the command's wall time and CPU time (all its processes).

    With :data:`PIN` every rank has one core: a single process's helper threads (MIR's projection
    beside its sort, out of core's prefetch, in core's binning) would otherwise use the second
    core too, and T1 / (2 T2) would compare one process on two cores with two ranks on two."""
    import resource

    with tempfile.TemporaryDirectory() as d:
        stats = Path(d) / "s.json"
        cmd = ugview_cmd("render", src, "--method", method, "--size", f"{size}x{size}", "--memory",
                         MEMORY[method], "-o", Path(d) / "o.png", "--stats", stats, "--quiet")
        if method == "mir":
            cmd += ["--cache", str(mir_cache(work or WORK / "zsweep"))]
        env = dict(os.environ, POCL_MAX_PTHREAD_COUNT="1", POCL_CPU_MAX_CU_COUNT="1")
        if ranks > 1:
            cmd = [_mpiexec(), *(["-bind-to", "core"] if PIN else []), "-n", str(ranks), *cmd]
        else:
            if PIN and shutil.which("taskset"):
                cmd = ["taskset", "-c", "0", *cmd]
            for v in ("PMI_SIZE", "PMI_RANK", "OMPI_COMM_WORLD_SIZE", "PMIX_RANK"):
                env.pop(v, None)
        t = time.perf_counter()
        c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall = time.perf_counter() - t
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(map(str, cmd))}: {r.stderr[-2000:]}")
        st = json.loads(stats.read_text())
    st["wall"] = wall
    st["cpu_all"] = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    if method == "mir" and ranks == 1:  # the exact records per row, for the model's balance
        from viewer.render.mir_cache import MirEntry

        with MirEntry(st["cache_entry"]) as e:
            st["row_records"] = np.diff(e.row_offsets).tolist()
    return st


class LocalSource:
    """A rank's tile source without MPI: one tile a chunk, each finished tile timed."""

    master = None  # no dispatcher: the tiles in order

    def __init__(self, tiles: list) -> None:
        self.tiles = tiles
        self.index = {(x0, y0): k for k, (x0, y0, _, _) in enumerate(tiles)}
        self.waited, self.count = [0.0], 0
        self.times: dict[int, float] = {}
        self.last = 0.0

    def chunks(self, flush=lambda: None):
        self.last = time.perf_counter()
        for t in range(len(self.tiles)):
            yield t, t + 1

    def deliver(self, x0: int, y0: int, img) -> None:
        now = time.perf_counter()
        self.times[self.index[(x0, y0)]] = now - self.last
        self.last = now
        self.count += 1

    def poll(self) -> None:
        pass


def tile_costs(src: Path, method: str, size: int, tile: int | None = None) -> dict:
    """Per-tile seconds at one thread (``costs``), the set-up seconds, the tile size, tiles a band;
    out of core also every tile's metacells (``lists``), their bytes and the read + prepare seconds a byte."""
    from viewer.io import load
    from viewer.model import Camera, TransferFunction
    from viewer.render import mpi as M
    from viewer.render.cl import get_runtime
    from viewer.render.dispatch import input_summary
    from viewer.render.ooc import limit_allocator_slack
    from viewer.render.stats import RenderStats
    from viewer.render.sweep import default_tile, tiles_of

    limit_allocator_slack(method)  # as `ugview render` sets it (once a process; 1 MiB for zsweep and ooc)
    info = input_summary(src)
    cam = Camera.reset_to(info["bounds"])
    tf = TransferFunction.default(info["scalar_range"], info["bounds"])
    rt = get_runtime()
    tile = tile or default_tile(rt, in_core=method == "zsweep")
    tiles = list(tiles_of(size, size, tile))
    mesh = load(src) if method == "zsweep" else None
    memory = 2 << 30 if method == "zsweep" else 64 << 20
    for _ in range(2):  # the first run builds the kernels
        ls = LocalSource(tiles)
        st = RenderStats()
        t0 = time.perf_counter()
        if method == "zsweep":
            M._zsweep_rank(mesh, cam, tf, size, size, tile, memory, ls, st, None, rt)
        else:
            M._ooc_rank(src, cam, tf, size, size, tile, memory, ls, st, None, rt)
        total = time.perf_counter() - t0
    costs = [ls.times[t] for t in range(len(tiles))]
    out = {"costs": costs, "setup": max(0.0, total - sum(costs)), "tile": tile, "ntx": -(-size // tile),
           "bytes_read": int(st.get("bytes_read", 0)), "size": size, "memory": memory}
    if method == "zsweep":
        out.update(incore_parts(mesh, cam, tf, size, tile, rt))
    if method == "ooc":
        from viewer.io.ugc import MetacellFile
        from viewer.render import ooc as O

        with MetacellFile(src) as f:
            near, _, mtiles = O.metacell_screen(f.index, cam, tile, size, size)
            out["lists"] = O.metacell_tile_lists(near, mtiles, tile, size, size)
            out["weights"] = M.ooc_weights(out["lists"], f.index)
            out["cache"] = O.check_budget(f, memory, tile, 2)[0]
            out["nbytes"] = f.index["nbytes"].astype(float)
            sample = list(range(0, len(f.index), max(1, len(f.index) // 40)))
            t0 = time.perf_counter()
            for k in sample:
                O.prepare(f, k, cam, tile, size, size)
            out["s_per_byte"] = (time.perf_counter() - t0) / max(1.0, out["nbytes"][sample].sum())
    return out


def incore_parts(mesh, cam, tf, size: int, tile: int, rt) -> dict:
    """In core, the pieces of the model measured at one thread: the one-process render (``t1``:
    render_zsweep, its second run); the set-up every rank repeats (``setup_rep``: eye space, the
    cast of the cells, the vertices' tile numbers of :func:`viewer.render.mpi.bin_share`) and the
    part the ranks share (``setup_share``: fronts, tile ranges, bands and band estimates of every
    cell, :func:`viewer.render.mpi.shared_cells` on one rank, less the vertices' part; ``weights``:
    the per-tile estimates, only where the chunks are tiles within bands); the bytes a cell's share
    brings in the exchange; each tile's and each band's listing (``list_tile``, ``list_band``:
    :class:`viewer.render.mpi.ChunkLists`); the dispatcher's estimates (``weights``: cells listed a
    tile)."""
    from viewer.render import mpi as M
    from viewer.render.image import ArraySink
    from viewer.render.stats import RenderStats
    from viewer.render.sweep import eye_vertices
    from viewer.render.zsweep import render_zsweep

    for _ in range(2):
        t0 = time.perf_counter()
        render_zsweep(mesh, cam, tf, size, size, tile=tile, memory=2 << 30, sink=ArraySink(size, size),
                      stats=RenderStats(), runtime=rt)
        t1 = time.perf_counter() - t0
    ntx = nty = -(-size // tile)

    class One:
        comm = master = None

    t0 = time.perf_counter()
    ev = eye_vertices(cam, mesh.points, mesh.scalar)
    c4 = mesh.cells if mesh.cells.dtype == np.int32 else mesh.cells.astype(np.int32)
    rep = time.perf_counter() - t0
    t0 = time.perf_counter()
    M.bin_share(cam, ev, M._columns(c4[:0]), tile, size, size)  # the vertices' part alone
    vert = time.perf_counter() - t0
    t0 = time.perf_counter()
    front, ranges, bands, per_band = M.shared_cells(One(), cam, ev, c4, tile, size, size)
    share = time.perf_counter() - t0 - vert
    t0 = time.perf_counter()
    weights = M.tile_weights(ranges, ntx, nty).astype(float)
    wsec = time.perf_counter() - t0
    lists = M.ChunkLists(ranges, front, ntx, nty, bands)

    def timed(a: int, b: int) -> float:
        t = time.perf_counter()
        lists(a, b)
        return time.perf_counter() - t

    n_cells = len(c4)
    return {"t1": t1, "setup_rep": rep + vert, "setup_share": max(0.0, share), "setup_weights": wsec,
            "list_tile": [timed(t, t + 1) for t in range(ntx * nty)],
            "list_band": [timed(b * ntx, (b + 1) * ntx) for b in range(nty)],
            "exchange_bytes": float(n_cells * 20 + 4 * len(bands[0]) + 8 * nty), "weights": weights,
            "per_band": per_band.astype(float)}


def incore_setup(m: dict, ranks: int, whole: bool) -> float:
    """In core, a rank's set-up on ``ranks`` ranks: the repeated part, its share of the shared part
    (and of the per-tile estimates where the chunks are tiles within bands), and the exchange that
    brings it the other ranks' shares at :data:`NET_BYTES_PER_S`."""
    share = m["setup_share"] + (0.0 if whole else m["setup_weights"])
    return (m["setup_rep"] + share / ranks
            + (m["exchange_bytes"] * (ranks - 1) / ranks / NET_BYTES_PER_S if ranks > 1 else 0.0))


class RankCache:
    """Out of core, a rank's LRU cache of metacells (the budget's share for them): the bytes a
    chunk's tiles read that are not resident."""

    def __init__(self, m: dict) -> None:
        self.m, self.cache, self.held = m, OrderedDict(), 0.0

    def misses(self, tiles: range) -> float:
        read = 0.0
        for t in tiles:
            for k in self.m["lists"][t]:
                k = int(k)
                if k in self.cache:
                    self.cache.move_to_end(k)
                    continue
                nb = float(self.m["nbytes"][k])
                read += nb
                self.cache[k] = nb
                self.held += nb
                while self.held > self.m["cache"] and len(self.cache) > 1:
                    self.held -= self.cache.popitem(last=False)[1]
        return read


def simulate(m: dict, ranks: int, scale: float = 1.0) -> tuple[float, float]:
    """(makespan, bytes read) of rank 0's dispatch on ``ranks`` ranks, as viewer/render/mpi.py does it:
    a free rank gets the heaviest chunk by the estimated weights among those within the window of
    bands ahead of the first incomplete band (waiting when none is); a chunk costs its tiles'
    measured costs and :data:`CHUNK_OVERHEAD`; out of core each rank keeps its own LRU cache of
    metacells, and a chunk pays the read and preparation of its misses beyond what the single
    process read for the same tiles (its tiles in row-band order through one cache: already in the
    measured tile costs)."""
    from viewer.render.mpi import band_chunks, chunks_by_weight, window_bands

    costs = [c * scale for c in m["costs"]]
    ntx = m["ntx"]
    ooc = "lists" in m
    incore = "list_tile" in m
    whole = band_chunks(len(costs), ntx, ranks) if incore else None
    chunks = whole if whole is not None else chunks_by_weight(m["weights"], ntx, ranks)
    if ooc:
        one = RankCache(m)
        base = [one.misses(range(t, t + 1)) for t in range(len(costs))]
        caches = [RankCache(m) for _ in range(ranks)]
    if whole is not None:  # as _zsweep_rank: a band's estimate is its cells listed, from the exchange
        est = [float(m["per_band"][a // ntx]) + (b - a) for a, b in chunks]
    else:
        est = [float(np.sum(m["weights"][a:b])) + (b - a) for a, b in chunks]
    if incore:  # a tile's measured cost less its own listing: a chunk lists its tiles once
        kernel = [max(0.0, c - lt) for c, lt in zip(m["costs"], m["list_tile"], strict=True)]
        # scaled so that one rank's sweep is the one-process render's (a launch a tile, as they were
        # measured, costs more than a band's or one process's few launches)
        calib = max(0.0, m["t1"] - m["setup_rep"] - m["setup_share"] - sum(m["list_band"])) / max(1e-9, sum(kernel))
        kernel = [k * calib * scale for k in kernel]
    n_bands = -(-len(costs) // ntx)
    window = window_bands(m["size"], m["tile"], n_bands, m["memory"])
    last_band = [(b - 1) // ntx for _, b in chunks]
    in_band: list[list[int]] = [[] for _ in range(n_bands)]
    for c, (a, b) in enumerate(chunks):
        for band in range(a // ntx, (b - 1) // ntx + 1):
            in_band[band].append(c)
    finish: list[float | None] = [None] * len(chunks)
    setup = incore_setup(m, ranks, whole is not None) if incore else m["setup"]
    free = [(setup * scale, r) for r in range(ranks)]
    heapq.heapify(free)
    remaining = list(range(len(chunks)))
    total_read = 0.0
    while remaining:
        t, r = heapq.heappop(free)
        emitted = 0
        while emitted < n_bands and all(finish[c] is not None and finish[c] <= t for c in in_band[emitted]):
            emitted += 1
        best = -1
        for i, c in enumerate(remaining):
            if last_band[c] >= emitted + window:
                break
            if best < 0 or est[c] > est[remaining[best]]:
                best = i
        if best < 0:  # the window is full: wait for the next chunk to finish
            heapq.heappush(free, (min(f for f in finish if f is not None and f > t), r))
            continue
        c = remaining.pop(best)
        a, b = chunks[c]
        if incore:  # a whole band lists as one (measured), tiles within a band about as its costliest tile
            lists = (m["list_band"][a // ntx] if whole is not None else max(m["list_tile"][a:b])) * scale
            work = CHUNK_OVERHEAD + sum(kernel[a:b]) + lists
        else:
            work = CHUNK_OVERHEAD + sum(costs[a:b])
        if ooc:
            read = caches[r].misses(range(a, b))
            total_read += read
            work += max(0.0, read - sum(base[a:b])) * m["s_per_byte"] * scale
        finish[c] = t + work
        heapq.heappush(free, (finish[c], r))
    return max(f for f in finish if f is not None), (total_read if ooc else 0.0)


def model(m: dict, level: str, method: str) -> list[list]:
    """Rows of the model table for one measured set: predicted efficiency at 2-256 ranks."""
    rows = []
    t1 = m["t1"] if "t1" in m else m["setup"] + sum(m["costs"])  # in core: the one-process render itself
    for target_level, scale in CELLS.items():
        if scale < CELLS[level]:
            continue
        s = scale / CELLS[level]
        effs = [f"{t1 * s / (n * simulate(m, n, s)[0]):.2f}" for n in (2, 16, 64, 256)]
        reads = ([f"{simulate(m, n, s)[1] * s / 2**20:.0f}" for n in (1, 16, 256)] if method == "ooc"
                 else ["-"] * 3)
        setup = (f"{1e3 * m['setup_rep'] * s:.0f} + {1e3 * m['setup_share'] * s:.0f} / N" if "setup_rep" in m
                 else f"{1e3 * m['setup'] * s:.0f}")
        rows.append([level, target_level, method, m["tile"], len(m["costs"]), setup,
                     f"{1e3 * t1 * s / len(m['costs']):.1f}", f"{1e3 * max(m['costs']) * s:.0f}", *effs,
                     " / ".join(reads)])
    return rows


def mir_model(one: list[dict], two: list[dict], level: str, ugm: Path, work: Path, size: int) -> list[list]:
    """Rows of the model table for MIR, from the 1-rank runs' phases (median run) and the exact
    records per row of its entry.

    T(N) = cut + P / N + S m_N + (C - O) m_N + O + X m_N + rounds N L, with P, S, C the 1-rank
    project, sort and composite seconds, O rank 0's serial streaming of the image into the PNG
    (measured here), m_N the largest share of the records a rank gets from the row cuts
    (:func:`row_cuts` of the screen-box estimate against the true rows), X the exchange of all
    records at :data:`NET_BYTES_PER_S`, L = :data:`ROUND_LATENCY`, cut = the screen-box pass
    over n / N cells (measured here). x64 / x512: P scales with the cells, S, C and X with the
    records (x 2 a level: a ray crosses twice the cells), O stays."""
    from viewer.io.ugn import UgnReader
    from viewer.model import Camera
    from viewer.render.image import open_sink
    from viewer.render.mir_cache import prepare_ugn
    from viewer.render.mpi_mir import BOX_STRIDE, row_cuts, screen_rows

    med = sorted(one, key=lambda r: r["seconds"])[len(one) // 2]
    P, S, C = (float(med["phases"][k]) for k in ("project", "sort", "composite"))
    true = np.asarray(med["row_records"], np.float64)
    R = float(true.sum())
    cdir = mir_cache(work)
    ugn = prepare_ugn(ugm, cdir, 256 << 20, progress=False)
    with tempfile.TemporaryDirectory() as d:  # O: rank 0's image streaming into the PNG alone
        t0 = time.perf_counter()
        sink = open_sink(Path(d) / "o.png", size, size, (0.0, 0.0, 0.0))
        band = np.full((64, size, 4), 0.25, np.float32)
        for y in range(0, size, 64):
            sink.put(0, y, band[:min(64, size - y)])
        sink.close()
        out_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with UgnReader(ugn) as r:
        n = r.n_cells
        cam = Camera.reset_to(r.meta["bounds"])  # ugview render's default view
        est = np.zeros(size)
        for ch in r.iter_chunks(1 << 16):
            est += BOX_STRIDE * screen_rows(ch[::BOX_STRIDE], cam, size, size)
    cut = time.perf_counter() - t0
    rows = []
    rounds = max(1, int(two[0]["mpi"].get("rounds", 1)))
    for target_level, scale in CELLS.items():
        if scale < CELLS[level]:
            continue
        cs = scale / CELLS[level]
        rs = 2.0 ** (np.log2(cs) / 3)  # records: x 2 a subdivision level (x 8 cells)
        t1 = P * cs + (S + C - out_s) * rs + out_s
        effs = []
        for N in (2, 16, 64, 256):
            cuts = row_cuts(est, size, N)
            share = max(float(true[cuts[k]:cuts[k + 1]].sum()) / R for k in range(N))
            tn = (cut * cs / N + P * cs / N + (S + C - out_s) * rs * share + out_s
                  + RECORD_BYTES * R * rs * share / NET_BYTES_PER_S + rounds * rs * N * ROUND_LATENCY)
            effs.append(f"{t1 / (N * tn):.2f}")
        rows.append([level, target_level, "mir", "-", f"{n * cs / 1e6:.1f} M cells", f"{1e3 * (cut * cs):.0f}",
                     f"P {P * cs:.1f} / S {S * rs:.1f} / C {C * rs:.1f} / O {out_s:.2f} s", "-", *effs, "-"])
    return rows


RECORD_BYTES = 20


def per_rank_rows(level: str, method: str, runs: dict[int, list[dict]]) -> list[list]:
    """Rows of the per-rank table: the median 1-rank run, then each rank of the median 2-rank run."""
    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    one = sorted(runs[1], key=lambda r: r["seconds"])[len(runs[1]) // 2]
    two = sorted(runs[2], key=lambda r: r["seconds"])[len(runs[2]) // 2]
    if method == "mir":
        ph = one.get("phases", {})
        rows = [[level, method, "one process", f(one["seconds"]), f(one["seconds"]), "0.00",
                 f(one.get("cpu_seconds") or one.get("cpu_all")), f"{one.get('segments', 0):,}", f"project {f(ph.get('project'))} / sort {f(ph.get('sort'))} / "
                 f"composite {f(ph.get('composite'))}"]]
        for e in two["ranks"]:
            rows.append([level, method, str(e["rank"]), f(e["seconds"]), f(e["busy_seconds"]),
                         f(e["seconds"] - e["busy_seconds"]), f(e.get("cpu_seconds")), f"{e.get('records', 0):,}",
                         f"project {f(e.get('project_seconds'))} / sort {f(e.get('sort_seconds'))} / composite "
                         f"{f(e.get('composite_seconds'))}; {e.get('rounds', 0)} rounds: prep "
                         f"{f(e.get('round_prep_seconds'))} / peers {f(e.get('round_header_wait_seconds'))} / MPI "
                         f"{f(e.get('round_data_seconds'))} / sort-held {f(e.get('sort_held_rounds_seconds'))}"])
        return rows
    rows = [[level, method, "one process", f(one["seconds"]), f(one["seconds"]), "0.00", f(one.get("cpu_seconds")),
             str(one.get("tiles", "-")), f"kernel {f(one.get('kernel_seconds'))}"]]
    for e in two["ranks"]:
        rows.append([level, method, str(e["rank"]), f(e["seconds"]), f(e["busy_seconds"]),
                     f(e.get("wait_seconds", e["seconds"] - e["busy_seconds"])), f(e.get("cpu_seconds")),
                     str(e["tiles"]), f"set-up {f(e.get('setup_seconds'))} / list {f(e.get('list_seconds'))} / "
                     f"kernel {f(e.get('kernel_seconds'))}"
                     + (f"; CPU: set-up {f(e['setup_cpu_seconds'])} (share {f(e.get('share_cpu_seconds'))}, exchange "
                        f"{f(e.get('exchange_cpu_seconds'))}) / list {f(e.get('list_cpu_seconds'))} / system "
                        f"{f(e.get('sys_cpu_seconds'))}, {e.get('minor_faults', 0) / 1e3:.0f} K page faults"
                        if "setup_cpu_seconds" in e else "")])
    return rows


def _readable_ugc(ugc: Path) -> bool:
    from viewer.errors import UgviewError
    from viewer.io.ugc import MetacellFile

    try:
        with MetacellFile(ugc):
            return True
    except UgviewError:
        return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="x8")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--methods", default="zsweep,ooc,mir")
    ap.add_argument("--x64", action="store_true", help="measure Blunt Fin x64 too (after x8; about 25 "
                    "minutes more on 2 quiet cores, mostly MIR's and in-core ZSweep's 1-rank runs)")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--no-pin", action="store_true", help="let the processes float over the cores (the earlier "
                    "tables' way: a 1-rank run's helper threads then use the second core)")
    ap.add_argument("--note", default="", help="a sentence added under the measured table")
    ap.add_argument("--model-only", action="store_true", help="keep the saved runs of the sets, redo the model")
    ap.add_argument("--no-model", action="store_true", help="measure only: no per-tile costs for the model (its "
                    "saved rows are kept)")
    ap.add_argument("--x64-ooc", action="store_true", help="the cheap x64 check: Blunt Fin x64 out of core only, "
                    "1 repeat unless --repeats is given, no model (about 1 minute on 2 quiet cores)")
    ap.add_argument("--shared", action="store_true", help="say in the section that other work shared the machine")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    if args.x64_ooc:
        args.sets, args.methods, args.no_model = "x64", "ooc", True
        if "--repeats" not in sys.argv:
            args.repeats = 1
    global PIN
    PIN = not args.no_pin
    from zsweep import prepare

    work = WORK / "zsweep"
    work.mkdir(parents=True, exist_ok=True)
    saved = work / "mpi-rows.json"  # rows of earlier runs of other sets are kept and shown too
    rows_by_set = json.loads(saved.read_text()) if saved.exists() else {}
    levels = [x for x in args.sets.split(",") if x] + (["x64"] if args.x64 and "x64" not in args.sets else [])
    for level in levels:  # --sets '': the table of the saved rows
        measured, model_rows, rank_rows = [], [], []
        ugm, ugc = prepare(work, level)
        if not _readable_ugc(ugc):  # made by an older ugview: build it again
            ugc.unlink()
            ugm, ugc = prepare(work, level)
        for method in args.methods.split(","):
            src = ugc if method == "ooc" else ugm
            if method == "mir" and args.model_only:
                continue  # the MIR model is built on the measured runs
            if args.model_only:
                measured = rows_by_set[level]["measured"]
                args.repeats = rows_by_set[level]["repeats"]
                for m in [tile_costs(src, method, args.size)] + ([tile_costs(src, method, args.size, 32)]
                                                                 if method == "ooc" else []):
                    model_rows += model(m, level, method)
                continue
            runs: dict[int, list[dict]] = {1: [], 2: []}
            for _ in range(args.repeats):  # interleaved: both see the same load of the shared machine
                for n in (1, 2):
                    runs[n].append(run(n, src, method, args.size, work))
                    print(level, method, n, runs[n][-1]["seconds"], file=sys.stderr)
            med = {n: statistics.median(r["seconds"] for r in runs[n]) for n in runs}
            wall = {n: statistics.median(r["wall"] for r in runs[n]) for n in runs}
            two = sorted(runs[2], key=lambda r: r["seconds"])[len(runs[2]) // 2]
            imb = statistics.median(r["mpi"]["load_imbalance"] for r in runs[2])
            per_rank = [round(e["bytes_read"] / 2**20, 1) for e in two["ranks"]]
            one_read = statistics.median(r.get("bytes_read", 0) for r in runs[1]) / 2**20
            if method == "zsweep":
                one_read = src.stat().st_size / 2**20
            rss = [e["peak_rss_mb"] for e in two["ranks"]]
            cpu1 = statistics.median(r.get("cpu_seconds", 0.0) for r in runs[1])
            cpu2 = statistics.median(sum(e["cpu_seconds"] for e in r["ranks"]) for r in runs[2])
            if method == "mir":  # the whole commands' CPU (every process, start-up included)
                cpu1 = statistics.median(r["cpu_all"] for r in runs[1])
                cpu2 = statistics.median(r["cpu_all"] for r in runs[2])
            measured.append([level, method, f"{med[1]:.2f}", f"{cpu1:.2f}", f"{med[2]:.2f}",
                             f"{med[1] / (2 * med[2]):.2f}",
                             f"{wall[1] / (2 * wall[2]):.2f}", f"{cpu1 / cpu2:.2f}", f"{100 * imb:.1f} %",
                             f"{one_read:.1f}",
                             " / ".join(f"{b:.1f}" for b in per_rank), " / ".join(f"{m:.0f}" for m in rss),
                             two["mpi"].get("chunks", two["mpi"].get("rounds"))])
            rank_rows += per_rank_rows(level, method, runs)
            if args.no_model:
                continue
            if method == "mir":
                model_rows += mir_model(runs[1], runs[2], level, ugm, work, args.size)
                continue
            # ----- the model, from this set's measured tile costs (one thread, this process)
            for m in [tile_costs(src, method, args.size)] + ([tile_costs(src, method, args.size, 32)]
                                                             if method == "ooc" else []):
                model_rows += model(m, level, method)
        done = set(args.methods.split(","))  # the rows of the methods not run this time are kept
        old = rows_by_set.get(level, {})
        measured = [r for r in old.get("measured", []) if r[1] not in done] + measured
        remodelled = set() if args.no_model else done
        model_rows = [r for r in old.get("model", []) if r[2] not in remodelled] + model_rows
        rank_rows = [r for r in old.get("ranks", []) if r[1] not in done] + rank_rows
        rows_by_set[level] = {"measured": measured, "model": model_rows, "ranks": rank_rows,
                              "repeats": args.repeats}
        saved.write_text(json.dumps(rows_by_set, indent=1))
    measured = [r for v in rows_by_set.values() for r in v["measured"]]
    model_rows = [r for v in rows_by_set.values() for r in v["model"]]
    rank_rows = [r for v in rows_by_set.values() for r in v.get("ranks", [])]
    repeats = ", ".join(f"{k}: {v['repeats']}" for k, v in rows_by_set.items())
    pinning = (", **each rank on one core** (1 rank: `taskset -c 0`; 2 ranks: `mpiexec -bind-to core`), so the "
               "1-rank run's helper threads share its core" if PIN else ", not pinned to cores")
    load = f"load average {load0:.1f} at the start of this run, {os.getloadavg()[0]:.1f} at its end"
    shared = ("**shared with other agents** (2 cores), so every time is noisy" if args.shared
              else "nothing else running")
    body = f"""Machine: {machine()}; {shared} ({load}):
medians of interleaved runs ({repeats}), 1 and 2 ranks measured in the same run. 1 rank = plain
`ugview render` (no MPI), 2 ranks = `mpiexec -n 2 ugview render` (MPICH 5 from the `mpich` wheel),
both at one PoCL thread a rank (`POCL_MAX_PTHREAD_COUNT=1`){pinning}, {args.size} x {args.size}, `--memory`
{MEMORY['zsweep']} in core, {MEMORY['ooc']} out of core and {MEMORY['mir']} for MIR (each rank's budget; every MIR
run starts without its cache entry, so it projects and sorts). Efficiency = T1 / (2 T2) on the render's
`seconds` (`--stats`), and on the whole command's wall time (start-up and reading included).
CPU s (1): the 1-rank run's process CPU time, all threads: above T1 where its prefetch
threads (out of core) or binning thread (in core) used the second core, which 2 ranks cannot.
Work eff. (CPU): that CPU time over the 2 ranks' CPU time summed over their renders (what the
distribution adds in work: the repeated set-up, re-read metacells, messages, the sleeps of
waiting ranks), less sensitive to the other agents' load than the times.
For MIR the CPU columns are the whole commands' CPU time (every process, start-up included,
from `getrusage` of the children). Imbalance: max / mean - 1 of the ranks' busy seconds (MIR: less
the time its exchange waited on the other ranks and for rank 0 to take its rows). MB read: the
metacell bytes (out of core), the .ugm (in core, every rank reads it all) or the cells a rank
projects (MIR, 64 bytes a cell). The last column: chunks (ZSweep), exchange rounds (MIR).

{markdown_table(["set", "method", "T1 s", "CPU s (1)", "T2 s", "efficiency", "eff. (wall)", "work eff. (CPU)",
                 "imbalance", "MB read (1)",
                 "MB read per rank (2)", "peak RSS MB per rank", "chunks"], measured)}

{args.note}

**Where each rank's time goes** (the median 2-rank run of each row above, from `--stats`; the
1-rank run above it as "one process"; its MIR CPU is the whole command's): seconds = the render's wall time, busy = less the waits
(ZSweep: for a chunk; MIR: the exchange held up by the other ranks and waiting for rank 0 to take the rows), CPU =
the rank's process CPU time over the render (its threads and the driver's). ZSweep: set-up (eye
space, depth sort, binning, weights), listing the chunks' cells, the host waiting on the device
(kernel). MIR: project / sort / composite phases; in the rounds: grouping the records by
destination (prep), held up by the other ranks (peers: its sends not taken yet, or their last records), in the MPI calls, the exchange held up by
this rank's sort (queue ahead of the sort full). On the shared machine the waits include the
other agents' use of the cores, so compare CPU and busy first.

{markdown_table(["set", "method", "rank", "seconds", "busy s", "wait s", "CPU s", "tiles / records", "details"],
                rank_rows)}

**Model** (built on the per-tile costs measured at one thread in the same runs, `benchmarks/mpi.py`),
predicted efficiency beside the paper's parallel ZSweep ({PAPER}). Assumptions: (1) the set-up as the code splits it.
In core (`_zsweep_rank`) every rank repeats the eye space, the cast of the cells and the vertices'
tile numbers ("set-up ms", first figure: measured), does 1/N of the cells' fronts, tile ranges,
bands and band estimates (second figure: `shared_cells` measured on one rank over every cell;
plus the per-tile estimates where the chunks are tiles within bands), and receives the other
ranks' shares, (N - 1) / N of 20 bytes a cell and 4 a (cell, band) pair, at
{NET_BYTES_PER_S / 1e9:.0f} GB/s (assumed: a cluster network; on one host it is shared memory); no rank
sorts the whole mesh, each sorts its chunks' cells as it lists them. Out of core every rank repeats
the metacells' screen boxes and tile lists, the serial part. (2) The chunks as the code cuts them:
in core whole bands while there are at least {BANDS_PER_RANK} bands a rank (`band_chunks`: 32 bands
of 32 pixels at 1024 x 1024, so 2 and 3 ranks), their estimate the band's cells listed; else, and
out of core, chunks of consecutive tiles (`chunks_by_weight`: at least 8 a rank, at most 16
tiles, none heavier than 1/(8 N) of the estimated total unless a single tile is); they go to the
first free rank, the heaviest first by the dispatcher's estimate (cells listed in core, metacell
cells out of core) among those within the window of bands rank 0 may buffer (all 32 bands in core
at 2G, 8 of 16 out of core at 64M). (3) A chunk costs its tiles' measured costs plus
{1e3 * CHUNK_OVERHEAD:.1f} ms for the request's round trip and its tiles' transfer to rank 0 (an assumption
for a cluster network; 16 MB of tiles in all at 1024 x 1024); each tile's cost is measured as a
launch of its own; in core less the tile's own listing and scaled so that their sum is the
one-process render less its set-up and its bands' listings (a launch a tile costs more than one
process's 3 or a band's one), and the chunk pays its listing once (a whole band's measured;
tiles within a band about as the costliest of their single listings, each a pass over the band's
cells); rank 0's gathering and PNG encoding are assumed not to slow its own rendering. T1 in core
is the one-process `render_zsweep` at one thread, measured in the same process (the other
methods: the set-up plus the tiles' costs). (4) x64 / x512 scale each tile's cost, the set-up and out of core the bytes read by the cell count
(the subdivision keeps where the cells are; the cache is taken to hold the same share of them), the image stays 1024 x 1024 and the tiles as they are, so at 256 ranks only 4
tiles a rank are left in core (1024 tiles of 32 pixels) and 1 out of core (256 of 64 pixels);
(5) out of core, each rank has its own LRU cache of metacells as large as one process's (from
`--memory`), and a chunk pays the read and preparation (measured per byte) of its cache misses
beyond what the single process read for those tiles (already in their measured costs); (6) the shared
file system delivers each rank's reads at the single-node rate (no contention), and one rank per core or GPU (no sharing of the device between ranks).

{markdown_table(["measured", "predicted", "method", "tile", "tiles", "set-up ms", "mean tile ms",
                 "max tile ms", "E(2)", "E(16)", "E(64)", "E(256)", "MB read at 1 / 16 / 256"], model_rows)}

Where a set was also measured itself, its own row checks the extrapolation of assumption (4) from
the smaller set.

**What scales and what does not** (ZSweep): the sweep itself is image-space parallel and the
dispatch balances 2 ranks within a few per cent to about 10 %; the ranks' tiles give the single
process's image bit for bit. What limits more ranks, by the model: (a) Blunt Fin's boundary layer
makes single tiles up to 4 % (x8) and 8 % (x64) of the whole image's work, more than a rank's
share at 16 ranks (6 %), so no dispatch order balances them: smaller tiles help out of core
(`--tile 32`), larger images more (in core, at 16 ranks and more the chunks are tiles within
bands again: 32 bands are too few); (b) in core every rank repeats the eye space and the
vertices' tile numbers, receives every cell's front, tile range and bands (about 24 bytes a cell:
it computes 1/N of them), and holds the whole mesh (the "set-up ms" column: repeated + shared / N);
(c) out of core neighbouring tiles on other ranks read the same metacells again (the "MB read"
column: summed over 16 ranks several times one rank's). The paper's parallel ZSweep reached 83 %
on 16 processors; this implementation, by its model, about 0.5-0.55 at 16 ranks on this
1024 x 1024 view. Splitting the heavy tiles between ranks (by depth or by rows) is the next step. MIR's split is by cells and by rows of records, not by
tiles, so it has no heavy-tile limit: by its model it keeps 0.8-0.9 at 16 ranks and falls at 256
where 4 rows a rank are too coarse a grain for Blunt Fin's rows; measured on 2 ranks it is below
its model (see the note above the model table).

**MIR model** (rows "mir"): T(N) = cut / N + P / N + (S + C - O) m(N) + O + X m(N) + rounds N L,
from the 1-rank run's project P, sort S and composite C seconds (shown in the "mean tile ms"
column), O = rank 0 streaming the whole image into the PNG alone (measured here), m(N) = the
largest share of the records one rank owns when the row cuts of the screen-box estimate
(`screen_rows`, its cost "cut" measured here, in the "set-up ms" column) are applied to the
1-rank entry's true records per row, X = every record (20 bytes) over a rank's network at
{NET_BYTES_PER_S / 1e9:.0f} GB/s (assumed), L = {1e6 * ROUND_LATENCY:.0f} us a rank and round for the exchange's
messages (assumed; the rounds, about 8 x 20 B x records / `--memory`, do not depend on N).
x64 and x512 scale P with the cells, S, C and X with the records (x 2 a level), O stays. Not
modelled: the sort's log factor, a rank held up by another's sort (a rank's exchange runs on its
own thread, point to point, up to 2 rounds of its own on their way).

Commands: `python benchmarks/mpi.py` (x8, every method, 3 repeats), `python benchmarks/mpi.py --x64-ooc`
(x64 out of core only, 1 repeat, no model: about a minute), `python benchmarks/mpi.py --x64
--repeats 1` (x8, then x64 every method: long); each set's and method's rows are kept in
benchmarks/_work/zsweep/mpi-rows.json (`--methods mir` reruns one method; `--sets ''` writes the
section from the kept rows)."""
    print(body)
    if not args.no_write:
        write_section(TITLE, body)


if __name__ == "__main__":
    main()
