"""Progress bars for long work (tqdm on stderr), silenced by ``--quiet``."""

from __future__ import annotations

import os
import sys
from typing import Any

from tqdm import tqdm

_quiet = False


def set_quiet(quiet: bool) -> None:
    global _quiet
    _quiet = quiet


def bar(total: float | None, desc: str, unit: str = "it", **kw: Any) -> tqdm:
    """A progress bar; disabled when quiet, or when stderr is not a terminal and UGVIEW_PROGRESS is unset."""
    disable = _quiet or (not sys.stderr.isatty() and not os.environ.get("UGVIEW_PROGRESS"))
    return tqdm(total=total, desc=desc, unit=unit, disable=disable, leave=False,
                dynamic_ncols=True, file=sys.stderr, **kw)


class SilentBar:
    """What :func:`maybe_bar` gives without a description: counts, shows nothing, and makes no tqdm
    (a disabled tqdm still takes its lock, whose first use imports multiprocessing: 10-20 ms of a
    short command such as ``ugview composite``)."""

    def __init__(self, total: float | None = None) -> None:
        self.total, self.n = total, 0.0

    def __enter__(self) -> SilentBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        pass

    def update(self, n: float = 1) -> None:
        self.n += n

    def close(self) -> None:
        pass


def maybe_bar(desc: str | None, total: float | None, unit: str = "it") -> tqdm | SilentBar:
    """A progress bar when ``desc`` is given (as :func:`bar`), else a silent one."""
    if desc:
        return bar(total, desc, unit=unit)
    return SilentBar(total)
