"""``ugview cache``: what the cache folder holds, how big it is, and ``--clear`` to empty it.

The cache folder (``--cache DIR``, default ``$XDG_CACHE_HOME/ugview``, else
``~/.cache/ugview``) holds what renders derive from their inputs: MIR's sorted
intersections (``.mir``, one per mesh, camera and image size; the least
recently used are removed past ``UGVIEW_CACHE_MAX``, 8 GiB by default), the
normalized cells MIR streams (``.ugn``), the metacells out-of-core ZSweep
streams (``.ugc``), field and step selections and the window's demo mesh
(``.ugm``). Every file in it can be made again; ``--clear`` removes them all.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from viewer.errors import UgviewError

KINDS = {"mir": "MIR entry", "ugn": "normalized cells", "ugc": "metacells", "ugm": "mesh"}
BOOKKEEPING = ("verified.json",)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("cache", help="list the cache folder's files and sizes; --clear empties it",
                       description=__doc__.split("\n\n", 1)[1].replace("``", "'"),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", metavar="DIR", help="cache folder (default $XDG_CACHE_HOME/ugview)")
    p.add_argument("--clear", action="store_true", help="remove every file ugview made there")
    p.set_defaults(func=cmd_cache)


def human(n: float) -> str:
    """Bytes as text in powers of 1024.

    Examples
    --------
    >>> human(512), human(3 << 20), human(8 << 30)
    ('512 B', '3.0 MiB', '8.0 GiB')
    """
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def cache_files(folder: Path) -> list[tuple[str, int, float, Path]]:
    """(kind, bytes, mtime, path) of ugview's files in ``folder``, newest first (foreign files left out)."""
    from viewer.io.container import detect_kind

    out = []
    for p in folder.iterdir():
        try:
            if not p.is_file():
                continue
            kind = p.suffix.lstrip(".")
            if kind in KINDS and detect_kind(p) == kind:
                st = p.stat()
                out.append((kind, st.st_size, st.st_mtime, p))
        except OSError:
            continue
    return sorted(out, key=lambda e: -e[2])


def cmd_cache(args: argparse.Namespace) -> int:
    from viewer.render.mir_cache import cache_folder, cache_limit

    folder = cache_folder(args.cache)
    files = cache_files(folder)
    if args.clear:
        freed = removed = 0
        for _, size, _, p in files:
            try:
                p.unlink()
            except OSError as e:
                raise UgviewError(f"{p}: cannot remove it ({e.strerror})") from None
            freed, removed = freed + size, removed + 1
        for name in BOOKKEEPING:
            (folder / name).unlink(missing_ok=True)
        print(f"{folder}: removed {removed} file{'s' * (removed != 1)}, {human(freed)}")
        return 0
    print(f"{folder}")
    for kind, size, mtime, p in files:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(mtime))
        print(f"  {KINDS[kind]:<16} {human(size):>10}  {when}  {p.name}")
    mir = sum(s for k, s, _, _ in files if k == "mir")
    total = sum(s for _, s, _, _ in files)
    n_mir = sum(k == "mir" for k, _, _, _ in files)
    print(f"{len(files)} file{'s' * (len(files) != 1)}, {human(total)}; {n_mir} MIR "
          f"entr{'ies' if n_mir != 1 else 'y'} {human(mir)} of the {human(cache_limit())} cap "
          f"(UGVIEW_CACHE_MAX); 'ugview cache --clear' removes them all")
    return 0
