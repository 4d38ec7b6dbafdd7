"""Reading and writing the model's JSON files (camera, transfer function, session) with one-line errors.

Reading is strict: the file must be UTF-8 JSON of at most :data:`MAX_JSON_BYTES`, without
``NaN``/``Infinity`` and nested at most :data:`MAX_DEPTH` deep; the parsers check every
value's JSON type (``"false"`` is not a boolean, ``true`` is not a number). Writing goes to
an exclusive temporary beside the target, renamed into place.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from viewer.errors import ValidationError

T = TypeVar("T")

MAX_JSON_BYTES = 64 << 20
MAX_DEPTH = 64
TMP_TAG = ".ugtmp-"  # the tag viewer.io.atomic cleans after a killed run


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def _depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` outside strings (cheap, no recursion)."""
    depth = deepest = 0
    in_str = esc = False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_DEPTH:
                    return deepest
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_json_text(raw: bytes, what: str) -> Any:
    """Strictly decode ``raw`` (UTF-8 JSON); a ValueError-free ValidationError on any problem."""
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ValidationError(f"{what} is not UTF-8 text (byte {e.start})") from None
    if ("[" in text or "{" in text) and _depth(text) > MAX_DEPTH:
        raise ValidationError(f"{what} is nested more than {MAX_DEPTH} levels deep")
    try:
        return json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise ValidationError(f"{what} is not valid JSON ({e.msg}, line {e.lineno})") from None
    except (ValueError, RecursionError) as e:
        raise ValidationError(f"{what} is not valid JSON ({str(e)[:80] or type(e).__name__})") from None


def load_json(path: str | Path, what: str, parse: Callable[[Any], T]) -> T:
    """``parse(json of path)``; every failure is a ValidationError naming the file and ``what`` it is.

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "x.json")
    >>> _ = open(p, "w").write("[1, 2]")
    >>> load_json(p, "list", len)
    2
    """
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_JSON_BYTES + 1)
    except IsADirectoryError:
        raise ValidationError(f"{path}: is a folder, not a {what}") from None
    except OSError as e:
        raise ValidationError(f"{path}: cannot read {what} ({e.strerror})") from None
    if len(raw) > MAX_JSON_BYTES:
        raise ValidationError(f"{path}: {what} is larger than {MAX_JSON_BYTES >> 20} MB; not one of ours")
    try:
        d = parse_json_text(raw, what)
    except ValidationError as e:
        raise ValidationError(f"{path}: {e}") from None
    try:
        return parse(d)
    except ValidationError as e:
        raise ValidationError(f"{path}: {e}") from None
    except RecursionError:
        raise ValidationError(f"{path}: {what} is nested too deep") from None


def save_json(path: str | Path, obj: object, what: str, indent: int = 1) -> None:
    """Write ``obj`` as JSON atomically: an exclusive temporary beside ``path`` (``O_EXCL``,
    unpredictable name), renamed over it; a failure keeps the old file."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    with contextlib.suppress(OSError, ValueError):
        mode = os.lstat(target).st_mode
        if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode) or stat.S_ISDIR(mode)):  # a device or pipe
            raise ValidationError(f"{path}: is not a regular file; name a file to write the {what} to")
    text = json.dumps(obj, indent=indent) + "\n"
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name[:120]}{TMP_TAG}{os.getpid()}.", dir=folder)
        mask = os.umask(0o022)
        os.umask(mask)
        with contextlib.suppress(OSError):
            os.fchmod(fd, 0o666 & ~mask)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, target)
    except OSError as e:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise ValidationError(f"{path}: cannot write {what} ({e.strerror or e})") from None


# ----------------------------------------------------------------- strict JSON types
def is_number(v: object) -> bool:
    """A finite JSON number (``int`` or ``float``, not a boolean)."""
    return type(v) in (int, float) and math.isfinite(v)  # type: ignore[arg-type]


def is_whole(v: object) -> bool:
    """A JSON integer (not a boolean, not 5.0)."""
    return type(v) is int


def number(v: object, what: str, *, positive: bool = False, lo: float | None = None,
           hi: float | None = None, limit: float = 3.0e38) -> float:
    """``v`` as a float, or a ValidationError: a finite number (float32 holds it: |v| <= ``limit``),
    optionally > 0 or within [lo, hi]."""
    if not is_number(v):
        raise ValidationError(f"{what} must be a number, not {_show(v)}")
    x = float(v)  # type: ignore[arg-type]
    if abs(x) > limit:
        raise ValidationError(f"{what} is {x:g}, beyond what float32 holds (|x| <= {limit:g})")
    if positive and not x > 0:
        raise ValidationError(f"{what} must be positive, not {x:g}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ValidationError(f"{what} must be in [{lo:g}, {hi:g}], not {x:g}")
    return x


def _show(v: object) -> str:
    text = json.dumps(v) if isinstance(v, (str, int, float, bool, type(None))) else type(v).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def show(v: object) -> str:
    """A short rendering of a JSON value for error messages."""
    return _show(v)
