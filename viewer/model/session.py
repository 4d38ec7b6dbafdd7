"""A viewer session: what is shown and how (input, camera, transfer function, method, sizes).

Plain data and JSON, NumPy only, like the rest of the model. The same file
reopens the window (``ugview view --session FILE``) and reproduces the view
offline (``ugview render --session FILE -o out.png``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from viewer.errors import ValidationError
from viewer.model.camera import Camera
from viewer.model.jsonfile import is_whole, load_json, save_json, show
from viewer.model.transfer import TransferFunction

METHODS = ("auto", "mir", "zsweep", "ooc")
VERSION = 1
KEYS = {"ugview_session", "input", "camera", "transfer_function", "method", "size",
        "export_size", "memory", "overlays"}


def _size(name: str, v: object) -> tuple[int, int]:
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(is_whole(x) and 0 < x <= 1 << 17 for x in v)):
        raise ValidationError(f"session '{name}' must be [width, height], whole numbers from 1 to "
                              f"{1 << 17}, not {show(v)}")
    return int(v[0]), int(v[1])


def parse_render_session(d: object) -> dict:
    """The session object ``ugview render --session`` reads, every present key checked strictly:
    ``input`` (a path string), ``camera``, ``transfer_function`` (or ``tf``), ``method``, ``size``.

    Returns a dict with the parsed values (:class:`Camera`, :class:`TransferFunction`,
    ``(w, h)``) under the keys present; other keys of a viewer session are checked when
    ``ugview_session`` is there (the whole file must then be a valid session).
    """
    if not isinstance(d, dict):
        raise ValidationError("session file must hold a JSON object")
    if "ugview_session" in d:
        s = Session.from_dict(d)
        out: dict = {"camera": s.camera, "transfer_function": s.tf, "method": s.method, "size": s.size}
        if s.input is not None:
            out["input"] = s.input
        return out
    unknown = set(d) - KEYS - {"tf"}
    if unknown:
        raise ValidationError(f"session JSON has unknown keys: {sorted(unknown)}")
    out = {}
    if d.get("input") is not None:
        if not isinstance(d["input"], str) or not d["input"]:
            raise ValidationError(f"session 'input' must be a path string, not {show(d['input'])}")
        out["input"] = d["input"]
    if "camera" in d:
        out["camera"] = Camera.from_dict(d["camera"])
    tf = d.get("transfer_function", d.get("tf"))
    if tf is not None:
        out["transfer_function"] = TransferFunction.from_dict(tf)
    if "method" in d:
        if not isinstance(d["method"], str) or d["method"] not in METHODS:
            raise ValidationError(f"session 'method' must be one of {', '.join(METHODS)}, not "
                                  f"{show(d['method'])}")
        out["method"] = d["method"]
    if "size" in d:
        out["size"] = _size("size", d["size"])
    return out


@dataclass
class Session:
    """Everything needed to show the same view again.

    Examples
    --------
    >>> s = Session(input="demo.ugm", camera=Camera.reset_to((0, 1, 0, 1, 0, 1)),
    ...             tf=TransferFunction(), method="zsweep", size=(640, 480))
    >>> Session.from_dict(s.to_dict()).size
    (640, 480)
    """

    input: str | None = None
    camera: Camera = field(default_factory=Camera)
    tf: TransferFunction = field(default_factory=TransferFunction)
    method: str = "auto"
    size: tuple[int, int] = (800, 600)
    export_size: tuple[int, int] = (1920, 1080)
    memory: int = 64 << 20
    overlays: dict[str, bool] = field(default_factory=lambda: {"bounding_box": True, "wireframe": False})

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValidationError(f"session 'method' must be one of {', '.join(METHODS)}")
        self.size = _size("size", list(self.size))
        self.export_size = _size("export_size", list(self.export_size))
        if not isinstance(self.memory, int) or self.memory <= 0:
            raise ValidationError("session 'memory' must be a positive number of bytes")

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        return {"ugview_session": VERSION, "input": self.input, "camera": self.camera.to_dict(),
                "transfer_function": self.tf.to_dict(), "method": self.method,
                "size": list(self.size), "export_size": list(self.export_size),
                "memory": self.memory, "overlays": dict(self.overlays)}

    @classmethod
    def from_dict(cls, d: object) -> Session:
        if not isinstance(d, dict):
            raise ValidationError("session JSON must be an object")
        unknown = set(d) - KEYS
        if unknown:
            raise ValidationError(f"session JSON has unknown keys: {sorted(unknown)}")
        if d.get("ugview_session") != VERSION:
            raise ValidationError(f"not a ugview session (needs \"ugview_session\": {VERSION})")
        for key in ("camera", "transfer_function"):
            if key not in d:
                raise ValidationError(f"session JSON needs '{key}'")
        inp = d.get("input")
        if inp is not None and not isinstance(inp, str):
            raise ValidationError("session 'input' must be a path string or null")
        overlays = d.get("overlays", {"bounding_box": True, "wireframe": False})
        if not isinstance(overlays, dict) or not all(isinstance(v, bool) for v in overlays.values()):
            raise ValidationError("session 'overlays' must map names to true/false")
        method = d.get("method", "auto")
        if not isinstance(method, str) or method not in METHODS:
            raise ValidationError(f"session 'method' must be one of {', '.join(METHODS)}, not {show(method)}")
        memory = d.get("memory", 64 << 20)
        if not is_whole(memory) or memory <= 0:
            raise ValidationError(f"session 'memory' must be a positive whole number of bytes, not {show(memory)}")
        return cls(input=inp, camera=Camera.from_dict(d["camera"]),
                   tf=TransferFunction.from_dict(d["transfer_function"]),
                   method=method, size=_size("size", d.get("size", [800, 600])),
                   export_size=_size("export_size", d.get("export_size", [1920, 1080])),
                   memory=memory, overlays=dict(overlays))

    @classmethod
    def load(cls, path: str | Path) -> Session:
        """Read a session file; a relative ``input`` is taken relative to the session's folder."""
        s = load_json(path, "session", cls.from_dict)
        if s.input is not None and not os.path.isabs(s.input):
            s.input = os.path.normpath(Path(path).resolve().parent / s.input)
        return s

    def save(self, path: str | Path) -> None:
        """Write atomically (temporary beside the target, renamed), so a failure keeps the old file."""
        save_json(path, self.to_dict(), "session", indent=1)
