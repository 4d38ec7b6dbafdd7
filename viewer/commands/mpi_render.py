"""``ugview render`` on several MPI ranks (``mpiexec -n N ugview render ...``; docs/distributed.md).

Every rank runs the same command line. The set-up of ``cmd_render`` runs on each
rank in phases whose errors are agreed (:func:`viewer.render.mpi.phase`): one
rank's missing input or bad argument ends every rank with exit 2, and rank 0
prints the one ``ugview: error:`` line. Whatever is built into the cache (a
normalized mesh, metacells) is built by rank 0 first; the others then find it
there. Rank 0 alone opens the outputs, streams the image and writes ``--stats``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from viewer.errors import UgviewError, install_warning_printer


def cmd_render_parallel(args: argparse.Namespace, comm: Any) -> int:
    from viewer.commands import render as R
    from viewer.render import mpi as M

    t0 = time.perf_counter()
    install_warning_printer()
    rank = comm.Get_rank()
    if args.method in (None, "auto", "zsweep", "ooc"):  # as one process: OpenCL starts beside the reading
        from viewer.render.cl import prewarm
        from viewer.render.sweep import sweep_kernel

        prewarm(lambda rt: [sweep_kernel(rt, indexed=args.method != "ooc"), sweep_kernel(rt, indexed=False)]
                [:1 if args.method in ("zsweep", "ooc") else 2])
    M.hosts(comm)
    if rank != 0:
        args.quiet = True  # one progress bar, one summary and one copy of each warning: rank 0's
        import warnings

        from viewer.progress import set_quiet

        set_quiet(True)
        warnings.filterwarnings("ignore")

    def in_turn(fn: Any) -> Any:
        """``fn`` on rank 0 first (it may fill the cache), then on the others."""
        first = M.phase(comm, fn if rank == 0 else lambda: None)
        rest = M.phase(comm, fn if rank != 0 else lambda: None)
        return first if rank == 0 else rest

    def setup() -> tuple[dict, int, int]:
        session = R.load_session_dict(args.session)
        if not args.input and session.get("input"):
            args.input = str(Path(args.session).resolve().parent / session["input"])
        if not args.input:
            raise UgviewError("render: give INPUT, or a --session that names its input")
        args.method = args.method or session.get("method", "auto")
        w, h = R.parse_size(args.size) if args.size else session.get("size", (512, 512))
        from viewer.render.mir import check_size

        check_size(w, h)
        if rank == 0:
            from viewer.io.atomic import check_outputs

            check_outputs([("-o", args.output), ("--stats", args.stats)],
                          [args.input, args.camera, args.tf, args.session])
        return session, w, h

    session, w, h = M.phase(comm, setup)
    from viewer.render import dispatch

    select = getattr(dispatch, "select_input", None)  # --field / --step / --time of a .ugm
    if select is not None and any(getattr(args, k, None) is not None for k in ("field", "step", "time")):
        from viewer.io.container import detect_kind

        def refuse_ugn() -> None:
            if args.input and detect_kind(args.input) == "ugn":
                raise UgviewError(f"{args.input}: --field/--step/--time of a .ugn are not distributed yet; "
                                  "render it in one process, or give the .ugm it was made from")

        M.phase(comm, refuse_ugn)  # one error line, as for every phase
        args.input = in_turn(lambda: select(args.input, args.field, args.step, args.time, args.cache))

    path, info = in_turn(lambda: R.resolve_args_input(args, args.memory))

    def choose() -> tuple[Any, Any, str]:
        from viewer.render.renderers import choose_method

        cam = R.camera_of_args(args, session, info["bounds"])
        tf = R.tf_of_args(args, session, info)
        from viewer.render.limits import method_for_size

        method = method_for_size(args.method, info.get("kind"), w, h, args.tile, args.memory)
        chosen = choose_method(method, info["kind"], info["cells"], info["points"], args.memory)
        if args.print_entry and chosen != "mir":
            raise UgviewError("--print-entry prints the MIR cache entry: use it with --method mir")
        return cam, tf, chosen

    cam, tf, chosen = M.phase(comm, choose)
    from viewer.render.stats import RenderStats

    stats = RenderStats()
    if chosen == "ooc":
        from viewer.render.renderers import metacells_for

        source = in_turn(lambda: metacells_for(path, args.cache, args.memory, not args.quiet, stats))
        nbytes = 0
    elif chosen == "mir":
        source, nbytes = path, 0  # a .ugn, .ugm or importable: normalized into the cache by rank 0
    else:
        from viewer.io import load

        source = M.phase(comm, lambda: load(path))
        nbytes = os.path.getsize(path)

    sink = watcher = None

    def open_outputs() -> None:
        nonlocal sink, watcher
        if rank == 0:
            from viewer.render.image import open_sink

            folders: list[str | Path] = [Path(p).resolve().parent for p in (args.output, args.stats) if p]
            watcher = M.watch_temporaries(folders)
            sink = open_sink(args.output, w, h, tf.background, fmt=args.format, alpha=args.alpha)

    try:
        M.phase(comm, open_outputs)
        bar = None
        if rank == 0 and not args.quiet:
            from viewer.render.renderers import TileBar

            bar = TileBar(f"{chosen} on {comm.Get_size()} ranks: render")
        try:
            if chosen == "mir":
                from viewer.render.mpi_mir import render_mir_parallel

                render_mir_parallel(comm, source, cam, tf, w, h, memory=args.memory, cache_dir=args.cache,
                                    sink=sink, stats=stats, on_progress=bar)  # rows, for MIR
            else:
                M.render_parallel(comm, chosen, source, cam, tf, w, h, memory=args.memory, tile=args.tile,
                                  sink=sink, stats=stats, on_progress=bar, input_bytes=nbytes)
        finally:
            if bar is not None:
                bar.close()

        def close_outputs() -> None:
            if rank == 0:
                assert sink is not None  # opened on rank 0 (open_outputs)
                sink.close()
                stats.seconds_with_setup = time.perf_counter() - t0
                stats.output = str(args.output)
                R.write_stats(args.stats, stats)

        M.phase(comm, close_outputs)
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    finally:
        M.stop_watching(watcher)
    if rank == 0:
        if args.print_entry:
            print(stats.cache_entry)
        else:
            R.print_summary(args, stats, w, h)
        sys.stdout.flush()  # before MPI finalizes at exit
    return 0


def cmd_composite_parallel(args: argparse.Namespace, comm: Any) -> int:
    """``ugview composite`` of a distributed MIR entry (the parts of ``mpiexec -n N ugview render
    --method mir``), or of any entry under ``mpiexec``: rank ``r`` composites parts ``r, r + size,
    ...`` (a whole entry: an ``size``-th of its rows each), rank 0 streams the rows into the output.
    ``comm`` None: one process composites every part in turn."""
    from viewer.commands import render as R
    from viewer.model import TransferFunction
    from viewer.render import mpi as M
    from viewer.render.mir import peak_rss_mb
    from viewer.render.mir_cache import MirEntry
    from viewer.render.mpi_mir import PeerFailed, Stopped, composite_parts, part_list
    from viewer.render.stats import RenderStats

    t0 = time.perf_counter()
    install_warning_printer()
    rank = comm.Get_rank() if comm is not None else 0
    size = comm.Get_size() if comm is not None else 1
    if comm is not None:
        M.hosts(comm)
        if rank != 0:
            args.quiet = True

    def run(fn: Any) -> Any:
        return fn() if comm is None else M.phase(comm, fn)

    def setup() -> tuple[Any, ...]:
        if any(getattr(args, k, None) is not None for k in ("field", "step", "time")):
            raise UgviewError("composite --field/--step/--time: a distributed MIR entry (or a composite under "
                              "mpiexec) re-composites the field it was rendered with only; render the other "
                              "field, or composite a single-process entry in one process")
        if args.last == bool(args.entry):
            raise UgviewError("composite: give ENTRY or --last (the entry rendered last)")
        entry_path = Path(args.entry) if args.entry else R.last_entry(args.cache)
        out = args.output or entry_path.with_suffix(".npy" if args.format == "npy" else ".png").name
        if rank == 0:
            from viewer.io.atomic import check_outputs

            check_outputs([("-o", out), ("--stats", args.stats)], [str(entry_path), args.tf])
        memory = R._budget(args.memory)
        tf = TransferFunction.load(args.tf)
        with MirEntry(entry_path) as entry:
            entry.check_source()
            w, h = entry.width, entry.height
            parts = part_list(entry)
            base = {k: v for k, v in entry.key.items() if k not in ("part", "parts")}
        if parts is None:
            parts = [(entry_path, (h * k // size, h * (k + 1) // size)) for k in range(size)]
        for k in range(rank, len(parts), size):  # this rank's parts: there, sound, of this view
            if not parts[k][0].exists():
                raise UgviewError(f"{parts[k][0]}: part {k} of the distributed MIR entry {entry_path.name} "
                                  "is missing (render it again)")
            with MirEntry(parts[k][0]) as e:
                if {k2: v for k2, v in e.key.items() if k2 not in ("part", "parts")} != base:
                    raise UgviewError(f"{parts[k][0]}: is not a part of {entry_path.name} (render it again)")
        return entry_path, out, memory, tf, w, h, parts

    entry_path, out, memory, tf, w, h, parts = run(setup)
    from viewer.render.cl import get_runtime

    rt = run(get_runtime)
    sink = watcher = None

    def open_outputs() -> None:
        nonlocal sink, watcher
        if rank == 0:
            from viewer.render.image import open_sink

            if comm is not None:
                watcher = M.watch_temporaries([Path(p).resolve().parent for p in (out, args.stats) if p])
            sink = open_sink(out, w, h, tf.background, fmt=args.format, alpha=args.alpha)

    try:
        run(open_outputs)
        error: BaseException | None = None
        times: dict[str, float] = {}
        try:
            times = composite_parts(comm, parts, tf, rt, memory, sink)
        except (Stopped, PeerFailed):
            pass
        except Exception as e:  # noqa: BLE001 - agreed below
            if comm is None:
                raise
            error = e
        if comm is not None:
            M.raise_agreed(comm, M.agree(comm, error))
        stats = RenderStats(method="mir", seconds=time.perf_counter() - t0,
                            phases={"project": 0.0, "sort": 0.0, "composite": times.get("composite", 0.0)},
                            peak_rss_mb=peak_rss_mb(), device=rt.name, cache_entry=str(entry_path.resolve()),
                            cache_hit=True, width=w, height=h, output=str(out))
        if len(parts) > 1:
            stats["parts"] = len(parts)
        if comm is not None:
            stats["mpi"] = {"size": size}

        def close_outputs() -> None:
            if rank == 0:
                assert sink is not None
                sink.close()
                R.write_stats(args.stats, stats)

        run(close_outputs)
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    finally:
        M.stop_watching(watcher)
    if rank == 0:
        R.print_summary(args, stats, w, h)
        sys.stdout.flush()
    return 0
