"""``ugview render``, ``ugview composite`` and ``ugview devices``.

``render INPUT`` renders any importable mesh, ``.ugm``, ``.ugn`` (MIR only) or
``.ugc`` (out-of-core ZSweep) to a PNG (8-bit RGB over the transfer
function's background; ``--alpha``: RGBA with straight alpha) or ``--format
npy`` (float32 premultiplied RGBA), streamed tile by tile. Camera: ``--camera
cam.json`` (VTK semantics), else the default framing of the mesh bounds,
then ``--azimuth``/``--elevation``. Transfer function: ``--tf tf.json``, else
the default. ``--session FILE`` reads a JSON object with optional
``camera``, ``transfer_function`` (or ``tf``) and ``size`` ([w, h]) keys;
explicit options win. ``--stats FILE`` writes the renderer's JSON profile.

``composite ENTRY --tf TF.json`` re-composites a MIR cache entry (the sorted
intersection file) with a new transfer function, without projecting or
sorting; ``--field NAME``, ``--step I`` / ``--time T`` composite another field
or time step of the entry's mesh (viewer/render/mir_fields.py). ``devices`` lists the OpenCL devices and marks the one chosen.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path
from typing import Any

from viewer.cli import finite_float, parse_bytes, parse_tile
from viewer.commands.selection import add_selection
from viewer.errors import UgviewError, install_warning_printer
from viewer.render.limits import (  # noqa: F401 - method_for_size, sweep_image_bytes: the tests import them here
    MAX_EXTENT,
    MIN_EXTENT,
    check_scale,
    method_for_size,
    sweep_image_bytes,
    to_unit_size,
)
from viewer.render.limits import extent as _extent
from viewer.render.stats import RenderStats


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``render``, ``composite`` and ``devices``."""
    p = sub.add_parser("render", help="render a mesh to an image (MIR, ZSweep or out-of-core ZSweep)",
                       description="Direct volume rendering of a tetrahedral mesh into a PNG or NPY image.")
    p.add_argument("input", metavar="INPUT", nargs="?",
                   help="importable mesh, .ugm, .ugn (MIR) or .ugc (ooc); default: the --session's input")
    from viewer.render.renderers import methods

    p.add_argument("--method", default=None, choices=methods(),
                   help="default: the --session's method, else auto")
    p.add_argument("--camera", metavar="CAM.json", help="camera JSON (VTK semantics)")
    p.add_argument("--azimuth", type=finite_float, default=0.0, metavar="A", help="degrees, as vtkCamera.Azimuth")
    p.add_argument("--elevation", type=finite_float, default=0.0, metavar="E", help="degrees, as vtkCamera.Elevation")
    p.add_argument("--tf", metavar="TF.json", help="transfer function JSON")
    p.add_argument("--size", default=None, metavar="WxH", help="image size (default 512x512)")
    p.add_argument("--tile", type=parse_tile, default=None, metavar="N",
                   help="tile edge in pixels, 1 to 1024 (ZSweep renderers)")
    p.add_argument("--alpha", action="store_true", help="PNG with straight alpha instead of the background")
    p.add_argument("--format", choices=("png", "npy"), default=None, help="default: from the output name")
    p.add_argument("--session", metavar="FILE", help="viewer session JSON (camera, transfer function, size)")
    add_selection(p)
    common_args(p)
    p.add_argument("--print-entry", action="store_true",
                   help="print only the MIR cache entry's path (what 'ugview composite' takes); needs --method mir")
    p.add_argument("--keep-fields", action="store_true",
                   help="MIR: keep what re-composites the mesh's other fields and steps in the cache entry "
                        "('composite --field/--step'; 28 more bytes a segment, about twice the projection)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("composite", help="re-composite a MIR cache entry with a new transfer function "
                                         "(or another field or step)",
                       description="Composite the sorted intersections of a cached MIR view again, "
                                   "without projecting or sorting: with a new transfer function, or "
                                   "another field or time step of its mesh (--field, --step, --time).")
    p.add_argument("entry", metavar="ENTRY", nargs="?",
                   help="a .mir cache entry (printed by 'ugview render --method mir', 'cache_entry' in --stats)")
    p.add_argument("--last", action="store_true",
                   help="the cache entry rendered last (newest in the cache folder) instead of ENTRY")
    p.add_argument("--tf", required=True, metavar="TF.json", help="the new transfer function JSON")
    p.add_argument("--alpha", action="store_true", help="PNG with straight alpha instead of the background")
    p.add_argument("--format", choices=("png", "npy"), default=None, help="default: from the output name")
    add_selection(p, "the entry's mesh, re-interpolated along its segments (default: the entry's own)")
    common_args(p)
    p.add_argument("-o", "--output", metavar="OUT.png", help="default: ENTRY's name with .png, here")
    p.set_defaults(func=cmd_composite)

    p = sub.add_parser("devices", help="list the OpenCL devices; '*' marks the one ugview uses",
                       description="OpenCL devices as platform:device; UGVIEW_CL_DEVICE picks another.")
    p.set_defaults(func=cmd_devices)


def common_args(p: argparse.ArgumentParser, cache: bool = True) -> None:
    p.add_argument("--memory", type=parse_bytes, default=64 << 20, metavar="SIZE", help="budget (64M)")
    if cache:
        p.add_argument("--cache", metavar="DIR", help="cache folder (default $XDG_CACHE_HOME/ugview)")
    p.add_argument("--stats", metavar="FILE", help="write a JSON profile")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


MAX_SIDE = 1 << 17  # pixels: the width or height an image may have (as a session's sizes)


def _budget(memory: int) -> int:
    """``--memory`` raised to the 1M minimum (with a warning) and refused beyond the RAM, as for
    the preprocessing commands."""
    from viewer.commands.preprocess import checked_memory

    return checked_memory(memory)


def unit_size(path: str, bounds: Any, camera: Any, tf: Any) -> tuple[Any, Any, Any]:
    """:func:`viewer.render.limits.to_unit_size` of the mesh at ``path`` (loaded into memory)."""
    from viewer.io import load

    return to_unit_size(load(path), bounds, camera, tf)


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` or ``"512"`` -> (w, h); whole numbers from 1 to :data:`MAX_SIDE`."""
    m = re.fullmatch(r"\s*(-?\d{1,30})\s*(?:[xX]\s*(-?\d{1,30})\s*)?", str(text))
    if not m:
        raise UgviewError(f"--size {text!r}: expected WxH, e.g. 512x512")
    w = int(m.group(1))
    h = int(m.group(2)) if m.group(2) is not None else w
    if w <= 0 or h <= 0:
        raise UgviewError(f"--size {text!r}: width and height must be positive")
    if w > MAX_SIDE or h > MAX_SIDE:
        raise UgviewError(f"--size {text!r}: width and height may be at most {MAX_SIDE:,} pixels")
    return w, h


def load_session_dict(path: str | None) -> dict[str, Any]:
    """The parsed ``--session``: its present keys checked strictly (viewer.model.session)."""
    from viewer.model.jsonfile import load_json
    from viewer.model.session import parse_render_session

    if not path:
        return {}
    return load_json(path, "session file", parse_render_session)


def camera_of_args(args: argparse.Namespace, session: dict[str, Any], bounds: Any) -> Any:
    from viewer.model import Camera

    if args.camera:
        cam = Camera.load(args.camera)
    elif "camera" in session:
        cam = session["camera"].copy()
    else:
        cam = Camera.reset_to(bounds)
    if args.azimuth:
        cam.azimuth(args.azimuth)
    if args.elevation:
        cam.elevation(args.elevation)
        cam.orthogonalize_view_up()
    return cam


def tf_of_args(args: argparse.Namespace, session: dict[str, Any], info: dict[str, Any]) -> Any:
    from viewer.model import TransferFunction

    if args.tf:
        return TransferFunction.load(args.tf)
    if "transfer_function" in session:
        return session["transfer_function"]
    return TransferFunction.default(info["scalar_range"], info["bounds"])


def resolve_args_input(args: argparse.Namespace, memory: int) -> tuple[str, dict[str, Any]]:
    """The path to render and its bounds / scalar range (importables are normalized into the cache)."""
    from viewer.render.dispatch import resolve_input

    return resolve_input(args.input, args.method, args.cache, memory, progress=not args.quiet)


def write_stats(path: str | None, stats: RenderStats) -> None:
    if not path:
        return
    from viewer.io.atomic import atomic_file

    with atomic_file(path) as f:
        f.write((json.dumps(stats.as_dict(), indent=1, default=str) + "\n").encode())


def cmd_render(args: argparse.Namespace) -> int:
    from viewer.render.mpi import world

    comm = world()  # one of several MPI ranks (mpiexec): docs/distributed.md
    if comm is not None:
        from viewer.commands.mpi_render import cmd_render_parallel

        return cmd_render_parallel(args, comm)
    from viewer.render.dispatch import render
    from viewer.render.image import open_sink

    t0 = time.perf_counter()
    install_warning_printer()
    from viewer.render.cl import prewarm
    from viewer.render.sweep import sweep_kernel

    # the OpenCL start-up and the sweep kernels' builds overlap reading the session, camera and input
    if args.method in (None, "auto", "zsweep", "ooc"):
        prewarm(lambda rt: [sweep_kernel(rt, indexed=args.method != "ooc"), sweep_kernel(rt, indexed=False)]
                [:1 if args.method in ("zsweep", "ooc") else 2])
    session = load_session_dict(args.session)
    if not args.input and session.get("input"):  # a viewer session names its input (relative: to itself)
        args.input = str(Path(args.session).resolve().parent / session["input"])
    if not args.input:
        raise UgviewError("render: give INPUT, or a --session that names its input")
    args.method = args.method or session.get("method", "auto")
    if args.print_entry and args.method != "mir":
        raise UgviewError("--print-entry prints the MIR cache entry: use it with --method mir")
    w, h = parse_size(args.size) if args.size else session.get("size", (512, 512))
    from viewer.io.atomic import check_outputs

    check_outputs([("-o", args.output), ("--stats", args.stats)],
                  [args.input, args.camera, args.tf, args.session])
    args.memory = _budget(args.memory)
    from viewer.commands.selection import mir_selection
    from viewer.render.dispatch import select_input

    ugn_pick = mir_selection(args, args.method)  # MIR projects them from the normalized file itself
    if ugn_pick is None:
        args.input = select_input(args.input, args.field, args.step, args.time, args.cache)
    path, info = resolve_args_input(args, args.memory)
    if ugn_pick is not None:
        info = dict(info, scalar_range=ugn_pick[2])
    args.method = method_for_size(args.method, info.get("kind"), w, h, args.tile, args.memory)
    cam = camera_of_args(args, session, info["bounds"])
    tf = tf_of_args(args, session, info)
    source: Any = path
    extent = _extent(info["bounds"])
    if extent is not None and not MIN_EXTENT <= extent <= MAX_EXTENT \
            and info.get("kind") not in ("ugn", "ugc"):  # (cells without indices: refused below)
        source, cam, tf = unit_size(args.input, info["bounds"], cam, tf)
    check_scale(source.bounds if not isinstance(source, (str, Path)) else info["bounds"], cam)
    stats = RenderStats()
    sink = open_sink(args.output, w, h, tf.background, fmt=args.format, alpha=args.alpha)
    try:
        if isinstance(source, (str, Path)):
            render(path, cam, tf, w, h, method=args.method, memory=args.memory, cache_dir=args.cache,
                   tile=args.tile, sink=sink, stats=stats, progress=not args.quiet, hint=info,
                   field=ugn_pick[0] if ugn_pick else None, step=ugn_pick[1] if ugn_pick else None,
                   keep_fields=args.keep_fields)
        else:  # a mesh moved to unit size (unit_size)
            from viewer.render.renderers import RenderRequest, choose

            request = RenderRequest(source, cam, tf, w, h, memory=args.memory, tile=args.tile,
                                    cache_dir=args.cache, progress=not args.quiet, keep_fields=args.keep_fields)
            renderer = choose(request, args.method)
            renderer.render(request, sink, None, stats)
            stats.method = getattr(renderer, "name", None) or stats.method
    except BaseException:
        sink.abort()
        raise
    stats.seconds_with_setup = time.perf_counter() - t0
    stats.output = str(args.output)
    write_stats(args.stats, stats)
    if args.print_entry:
        print(stats.cache_entry)
        return 0
    print_summary(args, stats, w, h)
    return 0


def print_summary(args: argparse.Namespace, stats: RenderStats, w: int, h: int) -> None:
    """One line on what was written; the MIR cache entry is what ``ugview composite`` takes."""
    if args.quiet:
        return
    line = f"wrote {stats.output}: {w}x{h}, {stats.method or '?'}, {stats.seconds:.2f} s"
    if stats.cache_hit is not None:  # whether the derived file it needed (MIR entry, metacells) was cached
        line += "; cache hit" if stats.cache_hit else "; cache miss"
    if stats.build_seconds >= 0.05:  # the render's seconds leave out building what it needed first
        what = "metacells" if stats.method == "ooc" else "normalized file"
        line += f"; {what} built first in {stats.build_seconds:.1f} s"
    if stats.cache_entry:
        line += f"; cache entry {stats.cache_entry}"
    print(line)


def last_entry(cache_dir: str | Path | None) -> Path:
    """The newest ``.mir`` entry of the cache folder (every render that uses one touches it)."""
    from viewer.render.mir_cache import cache_folder

    folder = cache_folder(cache_dir)
    entries = []
    for p in folder.glob("*.mir"):
        try:
            entries.append((p.stat().st_mtime_ns, p))
        except OSError:
            continue
    if not entries:
        raise UgviewError(f"{folder}: no MIR cache entry yet; render with --method mir first")
    return max(entries)[1]


def cmd_composite(args: argparse.Namespace) -> int:
    from viewer.model import TransferFunction
    from viewer.render.image import open_sink
    from viewer.render.mir import MirView, peak_rss_mb
    from viewer.render.mir_cache import MirEntry

    t0 = time.perf_counter()
    from viewer.io.atomic import check_outputs
    from viewer.render.mpi import world

    comm = world()  # mpiexec -n N ugview composite: docs/distributed.md
    if comm is not None or _distributed(args):
        from viewer.commands.mpi_render import cmd_composite_parallel

        return cmd_composite_parallel(args, comm)
    if args.last == bool(args.entry):
        raise UgviewError("composite: give ENTRY or --last (the entry rendered last)")
    if args.last:
        args.entry = str(last_entry(args.cache))
    out = args.output or Path(args.entry).with_suffix(".npy" if args.format == "npy" else ".png").name
    check_outputs([("-o", out), ("--stats", args.stats)], [args.entry, args.tf])
    args.memory = _budget(args.memory)
    tf = TransferFunction.load(args.tf)
    entry = MirEntry(args.entry)
    try:
        entry.check_source()
        view = MirView(entry, memory=args.memory, resident_bytes=0)
        pick = {"field": getattr(args, "field", None), "step": getattr(args, "step", None),
                "time": getattr(args, "time", None)}
        view.selection(**pick)  # a bad --field or --step: one line before any output is opened
        sink = open_sink(out, entry.width, entry.height, tf.background, fmt=args.format, alpha=args.alpha)
        cstats = RenderStats()
        view.composite(tf, sink, progress=not args.quiet, stats=cstats, **pick)
        stats = RenderStats(method="mir", seconds=time.perf_counter() - t0,
                            phases={"project": 0.0, "sort": 0.0, "composite": cstats.composite},
                            segments=entry.n_records, peak_rss_mb=peak_rss_mb(),
                            disk_bytes=Path(args.entry).stat().st_size, device=view.rt.name,
                            cache_entry=str(Path(args.entry).resolve()), cache_hit=True,
                            width=entry.width, height=entry.height, output=str(out))
    finally:
        entry.close()
    write_stats(args.stats, stats)
    print_summary(args, stats, stats.width, stats.height)
    return 0


def _distributed(args: argparse.Namespace) -> bool:
    """Whether the entry to composite is a part of a distributed MIR entry (viewer/render/mpi_mir.py)."""
    from viewer.errors import FormatError
    from viewer.render.mir_cache import MirEntry

    if args.last == bool(args.entry):
        return False
    try:
        with MirEntry(args.entry or last_entry(args.cache)) as e:
            if "part_files" not in e.meta:  # a whole entry: no need of mpi_mir (its import: ~8 ms)
                return False
            from viewer.render.mpi_mir import part_list

            return part_list(e) is not None
    except (FormatError, OSError, UgviewError):
        return False  # the plain path reports it


def cmd_devices(args: argparse.Namespace) -> int:
    from viewer.render.cl import (
        GPU_LOCAL,
        INSTALL_HINT,
        choose_device,
        default_variant,
        describe_device,
        list_devices,
        variant_from_env,
    )

    devices = list_devices()
    if not devices:
        raise UgviewError(INSTALL_HINT)
    chosen = choose_device()
    forced = variant_from_env()
    for key, dev in devices:
        mark = "*" if dev == chosen else " "
        mem = getattr(dev, "global_mem_size", 0) / (1 << 30)
        variant = forced or default_variant(dev)
        local = 1 if variant == "cpu" else GPU_LOCAL
        print(f"{mark} {key}  {describe_device(dev)}  {getattr(dev, 'max_compute_units', '?')} units, "
              f"{mem:.1f} GiB, {variant} kernels (work-groups of {local})")
    if forced:
        print(f"(UGVIEW_CL_VARIANT={forced} chooses the kernel variant for every device)")
    return 0
