"""Out-of-core metacell reads by tile order and eviction policy (issue 12, part 1).

Usage: ``python benchmarks/ooc_reads.py FILE.ugc [--size 1024] [--memory 64M] [--render]
[--order serpentine|rows] [--evict belady|lru] [--npy OUT.npy]``.

Without ``--render`` it only simulates, from the metacell index and the default camera, the
reads of the need sequence for row order with LRU, row order with Belady and serpentine order
with Belady (estimated prepared sizes, read-ahead left out: :func:`viewer.render.ooc.simulated_reads`
and an LRU twin). With ``--render`` it renders once through the API (default camera and transfer
function, as ``ugview render`` without options) and prints the render's stats and peak RSS as one
JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from viewer.io.ugc import MetacellFile  # noqa: E402
from viewer.model import Camera, TransferFunction  # noqa: E402
from viewer.render import ooc  # noqa: E402
from viewer.render.sweep import tiles_of  # noqa: E402


def lru_reads(seq: list[int], size: np.ndarray, budget: int) -> int:
    cache: OrderedDict[int, int] = OrderedDict()
    used = reads = 0
    for k in seq:
        if k in cache:
            cache.move_to_end(k)
            continue
        reads += 1
        while cache and used + size[k] > budget:
            used -= cache.popitem(last=False)[1]
        cache[k] = int(size[k])
        used += int(size[k])
    return reads


def simulate(path: str, size: int, memory: int, tile: int = 64, prefetch: int = 2) -> dict:
    with MetacellFile(path) as f:
        cam = Camera.reset_to(f.meta["bounds"])
        budget, _ = ooc.check_budget(f, memory, tile, prefetch)
        near, _, mtiles = ooc.metacell_screen(f.index, cam, tile, size, size)
        lists = ooc.metacell_tile_lists(near, mtiles, tile, size, size)
        est = np.array([ooc.estimate_bytes(f.index, k) for k in range(len(f.index))], np.int64)
        n_tiles = len(list(tiles_of(size, size, tile)))
        ntx = -(-size // tile)
        rows = ooc.tile_sequence(lists, list(range(n_tiles)))
        snake = ooc.tile_sequence(lists, ooc.serpentine(ntx, n_tiles // ntx))
        band = tile * size * 16
        return {"metacells_total": len(f.index), "cache_budget_mb": budget / 2**20,
                "distinct_needed": len(set(rows)), "sequence": len(rows),
                "rows_lru": lru_reads(rows, est, budget), "rows_belady": ooc.simulated_reads(rows, est, budget),
                "serpentine_belady": ooc.simulated_reads(snake, est, budget - band)}


def render(path: str, size: int, memory: int, order: str, evict: str, npy: str | None) -> dict:
    with MetacellFile(path) as f:
        meta = f.meta
    cam = Camera.reset_to(meta["bounds"])
    tf = TransferFunction.default(meta["scalar_range"], meta["bounds"])
    st: dict = {}
    t = time.perf_counter()
    img = ooc.render_ooc(path, cam, tf, size, size, memory=memory, stats=st, order=order, evict=evict)
    out = {k: v for k, v in st.items() if isinstance(v, (int, float, str))}
    out["wall"] = time.perf_counter() - t
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if npy:
        np.save(npy, img)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ugc")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--memory", default="64M")
    ap.add_argument("--render", action="store_true")
    ap.add_argument("--order", default="serpentine", choices=("serpentine", "rows"))
    ap.add_argument("--evict", default="belady", choices=("belady", "lru"))
    ap.add_argument("--npy")
    a = ap.parse_args()
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    mem = int(float(a.memory[:-1]) * units[a.memory[-1].upper()]) if a.memory[-1].isalpha() else int(a.memory)
    if a.render:
        print(json.dumps(render(a.ugc, a.size, mem, a.order, a.evict, a.npy)))
    else:
        print(json.dumps(simulate(a.ugc, a.size, mem)))


if __name__ == "__main__":
    main()
