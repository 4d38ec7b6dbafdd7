"""One entry point for the three renderers: MIR, in-core ZSweep, out-of-core ZSweep.

``method="auto"`` picks (render_api.md): **zsweep** when the indexed mesh fits
the memory budget (its points, scalars and cells, plus working room; see
:func:`mesh_bytes`), else **ooc** when a metacell file is given or can be
built, else **mir**, which always works as long as the disk holds the
intersection file. A ``.ugn`` input has no indices, so only MIR renders it.
ZSweep and out-of-core ZSweep are imported lazily.

Examples
--------
>>> choose_method("auto", "ugn", cells=10, points=10, memory=1 << 30)
'mir'
>>> choose_method("auto", "ugm", cells=1000, points=300, memory=64 << 20)
'zsweep'
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import UgviewError
from viewer.io.container import ContainerReader, detect_kind
from viewer.model import Camera, TransferFunction

METHODS = ("auto", "mir", "zsweep", "ooc")
# ZSweep's working set per cell beyond the mesh arrays: eye-space vertices, sweep order,
# tile bins and pending segments; an allowance measured loosely, not a bound.
ZSWEEP_BYTES_PER_CELL = 96
ZSWEEP_BYTES_PER_POINT = 48


def mesh_bytes(cells: int, points: int) -> int:
    """Estimated in-core footprint of ZSweep on a mesh of this size."""
    return cells * ZSWEEP_BYTES_PER_CELL + points * ZSWEEP_BYTES_PER_POINT


def _has(module: str) -> bool:
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            return False
        raise
    return True


def choose_method(method: str, kind: str | None, cells: int | None, points: int | None,
                  memory: int) -> str:
    """The renderer for ``method`` on an input of this kind and size."""
    if method not in METHODS:
        raise UgviewError(f"unknown render method {method!r} (use {', '.join(METHODS)})")
    if method != "auto":
        if kind == "ugn" and method != "mir":
            raise UgviewError(f"a .ugn file holds no vertex indices; render it with --method mir, "
                              f"or give the mesh it was made from to --method {method}")
        if kind == "ugc" and method != "ooc":
            raise UgviewError("a .ugc metacell file is rendered by --method ooc")
        return method
    if kind == "ugn":
        return "mir"
    if kind == "ugc":
        return "ooc"
    if cells is not None and points is not None and mesh_bytes(cells, points) <= memory \
            and _has("viewer.render.zsweep"):
        return "zsweep"
    if _has("viewer.render.ooc") and _has("viewer.preprocess.metacells"):
        return "ooc"
    return "mir"


def input_summary(path: str | Path) -> dict[str, Any]:
    """Kind, cell and point counts, bounds and scalar range of an input, from headers where possible."""
    p = Path(path)
    if not p.exists():
        raise UgviewError(f"{p}: no such file")
    kind = detect_kind(p)
    if kind in ("ugm", "ugn", "ugc"):
        with ContainerReader(p, kind) as r:
            m = r.meta
            return {"kind": kind, "cells": m.get("n_cells"), "points": m.get("n_points"),
                    "bounds": m.get("bounds"), "scalar_range": m.get("scalar_range")}
    if kind == "mir":
        raise UgviewError(f"{p}: is a MIR cache entry; re-composite it with 'ugview composite'")
    return {"kind": kind, "cells": None, "points": None, "bounds": None, "scalar_range": None}


def _cache_dir(cache_dir: str | Path | None) -> Path:
    from viewer.render.mir_cache import cache_folder

    return cache_folder(cache_dir)


def _metacells_for(path: Path, cache_dir: str | Path | None, memory: int, progress: bool) -> Path:
    if detect_kind(path) == "ugc":
        return path
    from viewer.preprocess.metacells import build_metacells
    from viewer.render.mir_cache import _file_hash

    d = _cache_dir(cache_dir)
    out = d / f"{_file_hash(path)[:40]}.ugc"
    if not out.exists():
        build_metacells(path, out, memory=memory, tmpdir=d, progress=progress)
    return out


def render(input_path: str | Path, camera: Camera, tf: TransferFunction, width: int, height: int, *,
           method: str = "auto", memory: int = 64 << 20, cache_dir: str | Path | None = None,
           tile: int | None = None, sink: Any = None, stats: dict | None = None, cancel: Any = None,
           on_progress: Any = None, runtime: Any = None, progress: bool = False,
           hint: dict | None = None) -> np.ndarray | None:
    """Render ``input_path`` with the chosen method; the image array, or None with a sink.

    ``stats["method"]`` says which renderer ran; ``hint`` may supply cell and point
    counts that the file's header lacks (importable meshes).
    """
    from viewer.render.mir import check_size

    check_size(width, height)
    info = input_summary(input_path)
    for k in ("cells", "points"):
        if info[k] is None and hint:
            info[k] = hint.get(k)
    chosen = choose_method(method, info["kind"], info["cells"], info["points"], memory)
    if runtime is None and chosen in ("zsweep", "ooc"):  # OpenCL start-up overlaps reading the input
        from viewer.render.cl import prewarm
        from viewer.render.sweep import sweep_kernel

        prewarm(lambda rt: [sweep_kernel(rt, indexed=chosen == "zsweep")])
    stats = stats if stats is not None else {}
    tile_bar = _TileBar(f"{chosen}: render") if progress and on_progress is None and chosen != "mir" else None
    common = {"memory": memory, "sink": sink, "stats": stats, "cancel": cancel,
              "on_progress": on_progress or tile_bar, "runtime": runtime}
    try:
        out = _render_with(chosen, input_path, camera, tf, width, height, cache_dir, tile, progress, common)
    finally:
        if tile_bar is not None:
            tile_bar.close()
    stats["method"] = chosen
    return out


class _TileBar:
    """A progress bar over the tiles of a ZSweep render (``on_progress(done, total)``); the window's
    export reads its percentages from ``ugview render``'s stderr, as for MIR."""

    def __init__(self, desc: str) -> None:
        self.desc, self.pb = desc, None

    def __call__(self, done: int, total: int) -> None:
        if self.pb is None:
            from viewer.preprocess.extsort import maybe_bar

            self.pb = maybe_bar(self.desc, total, unit="tile")
        self.pb.update(done - self.pb.n)

    def close(self) -> None:
        if self.pb is not None:
            self.pb.close()


def _render_with(chosen: str, input_path: str | Path, camera: Camera, tf: TransferFunction, width: int,
                 height: int, cache_dir: str | Path | None, tile: int | None, progress: bool,
                 common: dict) -> np.ndarray | None:
    if chosen == "mir":
        from viewer.render.mir import render_mir

        view = render_mir(input_path, camera, tf, width, height, cache_dir=cache_dir,
                          progress=progress, **common)
        image = view.image
        view.close()
        out = image if common["sink"] is None else None
    elif chosen == "zsweep":
        from viewer.io import load
        from viewer.render.zsweep import render_zsweep

        out = render_zsweep(load(input_path), camera, tf, width, height, tile=tile, **common)
    else:
        from viewer.render.ooc import render_ooc

        mc = _metacells_for(Path(input_path), cache_dir, common["memory"], progress)
        out = render_ooc(mc, camera, tf, width, height, tile=tile, **common)
    return out
