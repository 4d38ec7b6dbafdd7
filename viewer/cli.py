"""The ``ugview`` command: parses arguments and calls the layers.

Each group of sub-commands lives in ``viewer/commands/<group>.py`` and exposes
``register(subparsers)``; every sub-parser sets ``func(args) -> int``. A
:class:`~viewer.errors.UgviewError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

from viewer.errors import UgviewError

COMMAND_MODULES = ("mesh", "preprocess", "render", "view")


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
    value = float(m[2]) * 10 ** int(m[3] or 0) * _UNITS[m[4]]
    if m[1] or value < 1:
        raise argparse.ArgumentTypeError(f"must be positive: {text!r} (use e.g. 64M, 1G)")
    if value > 1 << 60:
        raise argparse.ArgumentTypeError(f"not a usable size: {text!r}")
    return int(value)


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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if hasattr(args, "quiet"):
        from viewer.progress import set_quiet
        set_quiet(bool(args.quiet))
    try:
        return int(args.func(args) or 0)
    except UgviewError as e:
        print(f"ugview: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ugview: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
