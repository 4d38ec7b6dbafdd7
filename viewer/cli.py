"""The ``ugview`` command: parses arguments and calls the layers.

Each group of sub-commands lives in ``viewer/commands/<group>.py`` and exposes
``register(subparsers)``; every sub-parser sets ``func(args) -> int``. A
:class:`~viewer.errors.UgviewError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from viewer.errors import UgviewError

COMMAND_MODULES = ("mesh", "preprocess", "render", "view")


def parse_bytes(text: str) -> int:
    """``64M`` -> 67108864; accepts K, M, G (powers of 1024) or plain bytes."""
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(t[-1:], 1)
    try:
        value = float(t[:-1] if t[-1:] in "KMG" else t) * mult
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (use e.g. 64M, 1G)") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive: {text!r}")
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
