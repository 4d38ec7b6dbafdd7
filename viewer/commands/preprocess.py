"""``ugview normalize``, ``ugview metacells`` and ``ugview generate``: the out-of-core preprocessing."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from viewer.errors import UgviewError


def return_freed_memory() -> None:
    """Make glibc give large freed buffers back to the system at once.

    glibc raises its mmap threshold each time a big block is freed, after which
    NumPy's large temporaries come from the heap and stay resident after use;
    a fixed threshold keeps the process's RSS near its live data, which is what
    the memory budget promises. No effect where glibc is absent.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-3, 128 << 10)  # M_MMAP_THRESHOLD: fixed, so no dynamic raising
    except (OSError, AttributeError):
        pass


def _positive_int(text: str) -> int:
    try:
        value = int(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1: {text!r}")
    return value


def _memory_args(p: argparse.ArgumentParser) -> None:
    from viewer.cli import parse_bytes

    p.add_argument("--memory", type=parse_bytes, default=64 << 20, metavar="SIZE",
                   help="memory budget for sort buffers, e.g. 64M, 1G (default 64M)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or summary")


def _mesh_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("mesh", metavar="MESH", help=".ugm indexed mesh (read in chunks) or any importable mesh")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``normalize``, ``metacells`` and ``generate {demo, subdivide}``."""
    p = sub.add_parser("normalize", help="write the normalized cell file (.ugn) that MIR streams",
                       description="Replace vertex indices by vertex values (64 bytes a cell) "
                                   "by external sorts, in a memory budget.")
    _mesh_arg(p)
    p.add_argument("-o", "--output", required=True, metavar="OUT.ugn")
    _memory_args(p)
    p.set_defaults(func=cmd_normalize)

    p = sub.add_parser("metacells", help="write the metacell file (.ugc) for out-of-core ZSweep",
                       description="Partition the vertices by external sorts on x, y, z into metacells.")
    _mesh_arg(p)
    p.add_argument("-o", "--output", required=True, metavar="OUT.ugc")
    p.add_argument("--vertices-per-metacell", type=_positive_int, default=None, metavar="M",
                   help="owned vertices per metacell at most (default 4096)")
    _memory_args(p)
    p.set_defaults(func=cmd_metacells)

    p = sub.add_parser("generate", help="make meshes: the demo mesh, or a 1:8 subdivision")
    gen = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    d = gen.add_parser("demo", help="the demo mesh: a block with a tunnel and a structured scalar")
    d.add_argument("-o", "--output", required=True, metavar="OUT.ugm")
    d.add_argument("--cells", type=_positive_int, default=200_000, metavar="N", help="about N cells (200,000)")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)
    s = gen.add_parser("subdivide", help="split every cell 1:8 at edge midpoints, K times")
    _mesh_arg(s)
    s.add_argument("--levels", type=_positive_int, required=True, metavar="K")
    s.add_argument("-o", "--output", required=True, metavar="OUT.ugm|OUT.ugn")
    _memory_args(s)
    s.set_defaults(func=cmd_subdivide)


def _output(args: argparse.Namespace, *suffixes: str) -> Path:
    out = Path(args.output)
    if out.suffix.lower() not in suffixes:
        raise UgviewError(f"{out}: name the output *{' or *'.join(suffixes)}")
    if Path(args.mesh).resolve() == out.resolve() if hasattr(args, "mesh") else False:
        raise UgviewError(f"{out}: the output would overwrite the input")
    return out


def _done(args: argparse.Namespace, out: Path, what: str, t0: float) -> None:
    if not args.quiet:
        size = out.stat().st_size / (1 << 20)
        print(f"wrote {out}: {what}, {size:,.1f} MB in {time.perf_counter() - t0:.1f} s")


def cmd_normalize(args: argparse.Namespace) -> int:
    return_freed_memory()
    from viewer.errors import install_warning_printer
    from viewer.preprocess.normalize import normalize

    install_warning_printer()
    out, t0 = _output(args, ".ugn"), time.perf_counter()
    n = normalize(args.mesh, out, memory=args.memory, progress=not args.quiet)
    _done(args, out, f"{n:,} cells", t0)
    return 0


def cmd_metacells(args: argparse.Namespace) -> int:
    return_freed_memory()
    from viewer.errors import install_warning_printer
    from viewer.preprocess.metacells import build_metacells

    install_warning_printer()
    out, t0 = _output(args, ".ugc"), time.perf_counter()
    n = build_metacells(args.mesh, out, args.vertices_per_metacell, memory=args.memory, progress=not args.quiet)
    _done(args, out, f"{n:,} metacells", t0)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from viewer.io.ugm import write_ugm
    from viewer.preprocess.generate import demo_mesh

    out, t0 = _output(args, ".ugm"), time.perf_counter()
    mesh = demo_mesh(args.cells)
    write_ugm(out, mesh, source=f"ugview generate demo --cells {args.cells}")
    _done(args, out, f"{mesh.n_points:,} vertices, {mesh.n_cells:,} cells", t0)
    return 0


def cmd_subdivide(args: argparse.Namespace) -> int:
    return_freed_memory()
    from viewer.errors import install_warning_printer
    from viewer.preprocess.subdivide import subdivide

    install_warning_printer()
    out, t0 = _output(args, ".ugm", ".ugn"), time.perf_counter()
    nv, nc = subdivide(args.mesh, args.levels, out, memory=args.memory, progress=not args.quiet)
    _done(args, out, f"{nv:,} vertices, {nc:,} cells", t0)
    return 0
