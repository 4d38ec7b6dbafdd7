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


def maybe_bar(desc: str | None, total: float | None, unit: str = "it") -> tqdm:
    """A progress bar when ``desc`` is given (as :func:`bar`), else a silent one."""
    if desc:
        return bar(total, desc, unit=unit)
    return tqdm(total=total, disable=True)
