"""One interface for the three renderers, and the one registry that picks them.

Shaped after VTK's ``vtkUnstructuredGridVolumeMapper`` family: one abstract
mapper, concrete ray-casting / ZSweep / projected-tetrahedra subclasses chosen
by what the data allows. Here a :class:`Renderer` says

- ``name``: what ``--method`` calls it;
- ``reads``: the input kinds it takes (:data:`KINDS`: ``ugm``, ``ugn``,
  ``ugc``, ``mesh`` for an importable file, ``tetmesh`` for a
  :class:`~viewer.model.TetMesh` in memory);
- ``caches``: what it keeps between renders ('' for nothing). MIR keeps the
  sorted intersections of a view (a ``.mir`` cache entry), which
  :meth:`MirRenderer.render_view` returns as a view that re-composites with
  any transfer function without projecting or sorting;
- ``fits(kind, cells, points, memory)``: whether ``--method auto`` may pick it;
- ``render(request, sink, cancel) -> RenderStats``: tiles into ``sink``
  (a :class:`~viewer.render.image.Sink`), which it closes, or aborts on any
  exception (:class:`~viewer.render.Cancelled` included).

A :class:`RenderRequest` is one render's whole input. The command line
(:mod:`viewer.render.dispatch`), the window (``viewer/app/backend.py``) and the
Python API (:func:`viewer.render`) all go through :func:`get_renderer` and
:func:`choose_method`; a new renderer (MPI, say) is one :func:`register` call.

``--method auto`` picks, in the order of :data:`AUTO_ORDER`, the first renderer
that reads the input and fits: **zsweep** when the indexed mesh fits the
memory budget (:func:`mesh_bytes`), else **ooc** (a metacell file is built into
the cache when none is given), else **mir**, which works whenever the disk
holds the intersection file. A ``.ugn`` holds no vertex indices: only MIR
reads it; a ``.ugc`` only out-of-core ZSweep.

Examples
--------
>>> choose_method("auto", "ugn", cells=10, points=10, memory=1 << 30)
'mir'
>>> choose_method("auto", "ugm", cells=1000, points=300, memory=64 << 20)
'zsweep'
>>> choose_method("auto", "ugm", cells=10**7, points=2 * 10**6, memory=64 << 20)
'ooc'
>>> sorted(get_renderer(n).caches != "" for n in ("mir", "ooc", "zsweep"))
[False, False, True]
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from threading import Event
from typing import Any, Protocol, runtime_checkable

from viewer.errors import UgviewError
from viewer.model import Camera, TetMesh, TransferFunction
from viewer.render.image import ArraySink, Sink
from viewer.render.stats import RenderStats

KINDS = ("ugm", "ugn", "ugc", "mesh", "tetmesh")
AUTO_ORDER = ("zsweep", "ooc", "mir")
# ZSweep's working set per cell beyond the mesh arrays: eye-space vertices, sweep order,
# tile bins and pending segments; an allowance measured loosely, not a bound.
ZSWEEP_BYTES_PER_CELL = 96
ZSWEEP_BYTES_PER_POINT = 48

Progress = Callable[[int, int], None]


def mesh_bytes(cells: int, points: int) -> int:
    """Estimated in-core footprint of ZSweep on a mesh of this size."""
    return cells * ZSWEEP_BYTES_PER_CELL + points * ZSWEEP_BYTES_PER_POINT


# ---------------------------------------------------------------- requests
@dataclass(frozen=True)
class RenderRequest:
    """One render: the input, the view and the resources it may use.

    ``input`` is a path (``.ugm``, ``.ugn``, ``.ugc`` or an importable mesh) or a
    :class:`TetMesh`. ``tile`` None: the renderer's default. ``cache_dir`` None:
    the user's cache folder. ``progress``: progress bars on a terminal;
    ``on_progress(done, total)`` is called instead where given. ``runtime``: an
    OpenCL runtime (default: the process's).
    """

    input: str | Path | TetMesh
    camera: Camera
    tf: TransferFunction
    width: int
    height: int
    memory: int = 64 << 20
    tile: int | None = None
    cache_dir: str | Path | None = None
    progress: bool = False
    on_progress: Progress | None = None
    runtime: Any = None
    field: str | None = None  # MIR: the field and step of a .ugn (or of a .ugm's normalized file)
    step: int | None = None
    # MIR: keep, per segment, what re-interpolates the mesh's other fields and steps (28 bytes a
    # segment beside the 20-byte record: about 2x the projection and sort), so that
    # ``composite --field/--step`` needs no new projection. Off for a plain render.
    keep_fields: bool = False

    @property
    def kind(self) -> str:
        """The input's kind, one of :data:`KINDS`."""
        return source_kind(self.input)

    def with_(self, **changes: Any) -> RenderRequest:
        return replace(self, **changes)


def source_kind(source: str | Path | TetMesh) -> str:
    """``tetmesh`` for a mesh in memory, else the file's kind (``mesh``: an importable file)."""
    if isinstance(source, TetMesh):
        return "tetmesh"
    from viewer.io.container import detect_kind

    kind = detect_kind(source)
    if kind == "mir":
        raise UgviewError(f"{source}: is a MIR cache entry; re-composite it with 'ugview composite'")
    return kind or "mesh"


# ---------------------------------------------------------------- protocol
@runtime_checkable
class Renderer(Protocol):
    """What the CLI, the window and the API know of a renderer (see the module docstring)."""

    name: str
    reads: frozenset[str]
    caches: str

    def fits(self, kind: str, cells: int | None, points: int | None, memory: int) -> bool: ...

    def render(self, request: RenderRequest, sink: Sink, cancel: Event | None = None,
               stats: RenderStats | dict | None = None) -> RenderStats: ...


class Recompositable(Protocol):
    """A renderer's cached view (MIR's sorted intersections): composite it again with a new TF."""

    @property
    def n_records(self) -> int: ...

    def composite(self, tf: TransferFunction, sink: Sink | None = None, *, cancel: Any = None,
                  on_progress: Progress | None = None, progress: bool = False,
                  stats: RenderStats | dict | None = None) -> Any: ...

    def close(self) -> None: ...


def _has(module: str) -> bool:
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            return False
        raise
    return True


class TileBar:
    """A progress bar over the tiles of a ZSweep render (``on_progress(done, total)``); the window's
    export reads its percentages from ``ugview render``'s stderr, as for MIR."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.pb: Any = None

    def __call__(self, done: int, total: int) -> None:
        if self.pb is None:
            from viewer.progress import maybe_bar

            self.pb = maybe_bar(self.desc, total, unit="tile")
        self.pb.update(done - self.pb.n)

    def close(self) -> None:
        if self.pb is not None:
            self.pb.close()


def _mesh_of(source: str | Path | TetMesh) -> TetMesh:
    if isinstance(source, TetMesh):
        return source
    from viewer.io import load

    return load(source)


def _tile_render(name: str, request: RenderRequest, sink: Sink, stats: RenderStats | dict | None,
                 sweep: Callable[[RenderStats, Any], None]) -> RenderStats:
    """Run a ZSweep renderer's ``sweep(stats, on_progress)`` with a tile progress bar where the
    request shows progress and gives no callback of its own; the sink is aborted on any failure."""
    st = RenderStats.of(stats)
    bar = TileBar(f"{name}: render") if request.progress and request.on_progress is None else None
    try:
        sweep(st, request.on_progress or bar)
    except BaseException:
        sink.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    return st


# --------------------------------------------------------------- renderers
class ZSweepRenderer:
    """In-core ZSweep (:func:`viewer.render.zsweep.render_zsweep`): the whole indexed mesh in memory."""

    name = "zsweep"
    reads = frozenset({"ugm", "mesh", "tetmesh"})
    caches = ""

    def fits(self, kind: str, cells: int | None, points: int | None, memory: int) -> bool:
        return cells is not None and points is not None and mesh_bytes(cells, points) <= memory \
            and _has("viewer.render.zsweep")

    def render(self, request: RenderRequest, sink: Sink, cancel: Event | None = None,
               stats: RenderStats | dict | None = None) -> RenderStats:
        from viewer.render.zsweep import render_zsweep

        def sweep(st: RenderStats, on_progress: Any) -> None:
            render_zsweep(_mesh_of(request.input), request.camera, request.tf, request.width, request.height,
                          tile=request.tile, memory=request.memory, sink=sink, stats=st, cancel=cancel,
                          on_progress=on_progress, runtime=request.runtime)

        return _tile_render("zsweep", request, sink, stats, sweep)


class OocRenderer:
    """Out-of-core ZSweep (:func:`viewer.render.ooc.render_ooc`) over a ``.ugc`` metacell file,
    built into the cache folder from any other mesh once (``stats.cache_hit``, ``build_seconds``)."""

    name = "ooc"
    reads = frozenset({"ugc", "ugm", "mesh", "tetmesh"})
    caches = ""

    def fits(self, kind: str, cells: int | None, points: int | None, memory: int) -> bool:
        return _has("viewer.render.ooc") and _has("viewer.preprocess.metacells")

    def render(self, request: RenderRequest, sink: Sink, cancel: Event | None = None,
               stats: RenderStats | dict | None = None) -> RenderStats:
        from viewer.render.ooc import render_ooc

        def sweep(st: RenderStats, on_progress: Any) -> None:
            mc = metacells_for(request.input, request.cache_dir, request.memory, request.progress, st)
            render_ooc(mc, request.camera, request.tf, request.width, request.height, tile=request.tile,
                       memory=request.memory, sink=sink, stats=st, cancel=cancel, on_progress=on_progress,
                       runtime=request.runtime, field=request.field, step=request.step)

        return _tile_render("ooc", request, sink, stats, sweep)


class MirRenderer:
    """MIR (:func:`viewer.render.mir.render_mir`): project, sort, composite; works in any memory.

    Caches the sorted intersections of each (mesh, camera, size) in the cache folder;
    :meth:`render_view` keeps the view open to re-composite with other transfer functions.
    """

    name = "mir"
    reads = frozenset({"ugn", "ugm", "mesh", "tetmesh"})
    caches = "sorted ray-cell intersections per mesh, camera and size (.mir), re-composited with any TF"

    def fits(self, kind: str, cells: int | None, points: int | None, memory: int) -> bool:
        return True

    def render_view(self, request: RenderRequest, sink: Sink | None, cancel: Event | None = None,
                    stats: RenderStats | dict | None = None) -> Recompositable:
        """Render, and return the open view (``.image``: the array when ``sink`` is None); close it."""
        from viewer.render.mir import render_mir
        from viewer.render.mir_cache import touch_entry

        view = render_mir(request.input, request.camera, request.tf, request.width, request.height,
                          memory=request.memory, cache_dir=request.cache_dir, sink=sink, stats=stats,
                          cancel=cancel, on_progress=request.on_progress, runtime=request.runtime,
                          progress=request.progress, field=request.field, step=request.step,
                          fields="auto" if request.keep_fields else "select")
        touch_entry(view.path)  # used now: the newest entry ('composite --last'), pruned last; still verified
        return view

    def render(self, request: RenderRequest, sink: Sink, cancel: Event | None = None,
               stats: RenderStats | dict | None = None) -> RenderStats:
        st = RenderStats.of(stats)
        self.render_view(request, sink, cancel, st).close()
        return st


# ---------------------------------------------------------------- registry
_REGISTRY: dict[str, Renderer] = {}


def register(renderer: Renderer) -> Renderer:
    """Add (or replace) a renderer under its ``name``; ``--method NAME`` then picks it."""
    if not isinstance(renderer, Renderer):
        raise TypeError(f"{renderer!r} does not implement the Renderer protocol")
    _REGISTRY[renderer.name] = renderer
    return renderer


for _r in (ZSweepRenderer(), OocRenderer(), MirRenderer()):
    register(_r)


def methods() -> tuple[str, ...]:
    """What ``--method`` accepts: 'auto' and every registered renderer."""
    return ("auto", *_REGISTRY)


def get_renderer(name: str) -> Renderer:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UgviewError(f"unknown render method {name!r} (use {', '.join(methods())})") from None


# what to say when an explicit method does not read a kind that only one renderer reads
_ONLY_BY = {
    "ugn": "a .ugn file holds no vertex indices; render it with --method mir, "
           "or give the mesh it was made from to --method {method}",
    "ugc": "a .ugc metacell file is rendered by --method ooc",
}


def choose_method(method: str, kind: str | None, cells: int | None, points: int | None,
                  memory: int) -> str:
    """The renderer's name for ``method`` ('auto' or a name) on an input of this kind and size.

    ``kind`` None means an importable mesh file; ``cells`` / ``points`` None: not known.
    """
    kind = kind or "mesh"
    if method != "auto":
        r = get_renderer(method)
        if kind not in r.reads:
            raise UgviewError(_ONLY_BY.get(kind, "--method {method} does not read a {kind} input")
                              .format(method=method, kind=kind))
        return method
    for name in AUTO_ORDER + tuple(n for n in _REGISTRY if n not in AUTO_ORDER):
        candidate = _REGISTRY.get(name)
        if candidate is not None and kind in candidate.reads and candidate.fits(kind, cells, points, memory):
            return name
    raise UgviewError(f"no renderer reads a {kind} input")


def choose(request: RenderRequest, method: str = "auto", cells: int | None = None,
           points: int | None = None) -> Renderer:
    """The renderer for ``request``; sizes from the input's header (or the mesh) where not given."""
    if isinstance(request.input, TetMesh):
        cells, points = request.input.n_cells, request.input.n_points
    elif cells is None or points is None:
        from viewer.render.dispatch import input_summary

        info = input_summary(request.input)
        cells = info["cells"] if cells is None else cells
        points = info["points"] if points is None else points
    return get_renderer(choose_method(method, request.kind, cells, points, request.memory))


def render_array(renderer: Renderer, request: RenderRequest, cancel: Event | None = None,
                 stats: RenderStats | dict | None = None) -> tuple[Any, RenderStats]:
    """Render into memory: the (h, w, 4) float32 premultiplied RGBA array and the stats."""
    sink = ArraySink(request.width, request.height)
    st = renderer.render(request, sink, cancel, stats)
    return sink.array, st


# ------------------------------------------------------------------ inputs
def metacells_for(source: str | Path | TetMesh, cache_dir: str | Path | None, memory: int,
                  progress: bool, stats: RenderStats | None = None) -> Path:
    """The ``.ugc`` to render: ``source`` itself, or its metacells built once into the cache folder
    (named by the source's content, :func:`viewer.render.mir_cache.derived_lookup`)."""
    from viewer.render.mir_cache import cache_folder, derived_lookup

    if not isinstance(source, TetMesh):
        from viewer.io.container import detect_kind

        if detect_kind(source) == "ugc":
            return Path(source)
    from viewer.preprocess.metacells import build_metacells

    d = cache_folder(cache_dir)
    t0 = time.perf_counter()
    out, hit = derived_lookup(source, "ugc", d,
                              lambda src, dst: build_metacells(src, dst, memory=memory, tmpdir=d, progress=progress))
    if stats is not None:
        stats.cache_hit = hit
        if not hit:
            stats.build_seconds += time.perf_counter() - t0
    return out


__all__ = ["AUTO_ORDER", "KINDS", "MirRenderer", "OocRenderer", "Recompositable", "RenderRequest", "Renderer",
           "ZSweepRenderer", "choose", "choose_method", "get_renderer", "mesh_bytes", "methods", "metacells_for",
           "register", "render_array", "source_kind"]
