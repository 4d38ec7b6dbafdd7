"""Reading the model's JSON files (camera, transfer function, session) with one-line errors."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from viewer.errors import ValidationError

T = TypeVar("T")


def load_json(path: str | Path, what: str, parse: Callable[[object], T]) -> T:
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
        text = Path(path).read_text()
    except OSError as e:
        raise ValidationError(f"{path}: cannot read {what} ({e.strerror})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValidationError(f"{path}: {what} is not valid JSON ({e.msg}, line {e.lineno})") from None
    try:
        return parse(d)
    except ValidationError as e:
        raise ValidationError(f"{path}: {e}") from None
