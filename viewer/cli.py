"""The ``ugview`` command: parses arguments and calls the layers.

Each group of sub-commands lives in ``viewer/commands/<group>.py`` and exposes
``register(subparsers)``; every sub-parser sets ``func(args) -> int``. A
:class:`~viewer.errors.UgviewError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import os
import signal
import sys


def _quit_at_once(signum: int, frame: object) -> None:
    """SIGINT / SIGTERM before any work has started: nothing to clean, leave at once, quietly."""
    try:
        os.write(2, b"ugview: interrupted\n")
    except OSError:
        pass
    os._exit(130)


if os.path.basename(sys.argv[0]).startswith("ugview"):  # the console script: quiet before any other import
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, _quit_at_once)

import argparse  # noqa: E402 - after the handlers above, which must come first
import contextlib  # noqa: E402
import importlib  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
from typing import Any  # noqa: E402

from viewer.errors import UgviewError, UgviewWarning  # noqa: E402

COMMAND_MODULES = ("mesh", "preprocess", "render", "view", "cache", "animate")


_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_bytes(text: str) -> int:
    """``64M`` -> 67108864: a number with an optional K, M, G or T (powers of 1024), B or iB ignored.

    Examples
    --------
    >>> parse_bytes("64M"), parse_bytes("1.5k"), parse_bytes("2GiB")
    (67108864, 1536, 2147483648)
    """
    t = text.strip().upper()
    m = re.fullmatch(r"(-?)(\d+(?:\.\d*)?|\.\d+)(?:E(\d+))?\s*([KMGT]?)(?:I?B)?", t)
    if m is None:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (use e.g. 64M, 1G)")
    from decimal import Decimal

    if len(m[3] or "") > 4:  # 1e99999: no size has that many digits
        raise argparse.ArgumentTypeError(f"not a usable size: {text!r}")
    value = Decimal(m[2]) * Decimal(10) ** int(m[3] or 0) * _UNITS[m[4]]
    if m[1] or value < 1:
        raise argparse.ArgumentTypeError(f"must be positive: {text!r} (use e.g. 64M, 1G)")
    if value > 1 << 60:
        raise argparse.ArgumentTypeError(f"not a usable size: {text!r} (at most 1024P)")
    return int(value)


def finite_float(text: str) -> float:
    """An argparse type: a finite number (``inf``, ``nan`` and ``1e999`` are refused).

    Examples
    --------
    >>> finite_float("30"), finite_float("-1.5e2")
    (30.0, -150.0)
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number: {text!r}")
    return value


MAX_TILE = 1024  # pixels a side: a tile's pending lists are allocated per pixel, on the device


def parse_tile(text: str) -> int:
    """An argparse type for ``--tile``: a whole number of pixels from 1 to :data:`MAX_TILE`."""
    try:
        value = int(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 1 <= value <= MAX_TILE:
        raise argparse.ArgumentTypeError(f"must be from 1 to {MAX_TILE} pixels: {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ugview",
        description="Direct volume rendering of large unstructured tetrahedral grids, in bounded memory.")
    parser.add_argument("--version", action="version", version=f"ugview {__import__('viewer').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"viewer.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"viewer.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def _interrupted() -> int:
    import gc

    gc.collect()  # generators left suspended by the interrupt (sorts) run their cleanup now
    print("ugview: interrupted", file=sys.stderr)
    return 130


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _signals(handler: Any) -> None:
    """SIGINT and SIGTERM both go to ``handler`` (main thread only; a no-op elsewhere)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, handler)


def _warnings_as_lines() -> None:
    """Every warning a user sees is one ``ugview: warning: ...`` line (NumPy's RuntimeWarnings too)."""
    import warnings

    from viewer.errors import install_warning_printer

    install_warning_printer(all_categories=True)  # Python's filters stay: ResourceWarning etc. hidden
    warnings.simplefilter("always", UgviewWarning)


PREPROCESS_COMMANDS = ("normalize", "metacells", "generate")
RENDER_COMMANDS = ("render", "composite", "animate", "view")


def _process_settings(args: argparse.Namespace) -> None:
    """The process-wide settings a command runs with, made here only (the library, called from
    Python, leaves the process as it finds it): the quiet flag of the progress bars; glibc's
    allocator (a fixed mmap threshold, so freed buffers go back to the system and the RSS stays
    near the memory budget: 1 MiB and one heap for the external sorts of preprocessing, 1 MiB and two heaps
    for rendering, 64 MiB for ``--method mir``, see ``viewer.render.ooc.limit_allocator_slack``); and for
    the window a 1 ms GIL switch interval (render workers run Python between kernel launches; with the
    default 5 ms a frame could wait several intervals for the GIL)."""
    from viewer.progress import set_quiet

    set_quiet(bool(getattr(args, "quiet", False)))
    command = getattr(args, "command", None)
    if command in PREPROCESS_COMMANDS:
        from viewer.commands.preprocess import return_freed_memory

        return_freed_memory()
    elif command in RENDER_COMMANDS:
        from viewer.render.ooc import limit_allocator_slack

        limit_allocator_slack(getattr(args, "method", None))  # per method: see its docstring
    if command == "view":
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))


def main(argv: list[str] | None = None) -> int:
    """Run one ``ugview`` command; the exit status (0, 2 for a user error, 130 when interrupted).

    A SIGINT or SIGTERM while the command's modules load leaves at once with
    ``ugview: interrupted``; once the command runs, both raise ``KeyboardInterrupt`` so
    every temporary is removed and the old outputs are kept.
    """
    in_process = argv is not None  # tests and scripts: leave their signal handlers alone
    if not in_process:
        _signals(_quit_at_once)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        return _interrupted()
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if not in_process:
        _signals(_raise_interrupt)
    try:
        _warnings_as_lines()
        _process_settings(args)
        return int(args.func(args) or 0)
    except UgviewError as e:
        print(f"ugview: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted()
    except RecursionError:  # a deeply nested input that a parser below did not catch
        print("ugview: error: an input is nested too deeply to read", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
