"""Transfer functions with VTK's unstructured-grid integrator semantics (docs/design.md section 2).

Colour c(s) and opacity alpha(s) are piecewise linear over the scalar, clamped
to their end values outside their control points (VTK's default clamping).
The extinction per world unit is tau(s) = alpha(s) / unit_distance and the
emission is c(s) * tau(s) (Max 1995; vtkUnstructuredGridPartialPreIntegration).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from viewer.errors import ValidationError
from viewer.model.jsonfile import is_number, load_json, save_json, show
from viewer.model.values import Value

FLOAT32_MAX = 3.4e38
FLOAT32_TINY = 1.2e-38  # the smallest normal float32


def _check_points(name: str, pts: object, width: int) -> np.ndarray:
    if not isinstance(pts, (list, tuple)) or len(pts) == 0:
        raise ValidationError(f"transfer function '{name}' must be a non-empty list of points")
    try:
        arr = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValidationError(f"transfer function '{name}' points must be lists of {width} numbers") from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValidationError(f"transfer function '{name}' points must be lists of {width} numbers")
    if not np.isfinite(arr).all():
        raise ValidationError(f"transfer function '{name}' has NaN or infinite values")
    if np.any(np.diff(arr[:, 0]) <= 0):
        raise ValidationError(f"transfer function '{name}' points must be sorted by strictly increasing scalar")
    if np.any(np.abs(arr[:, 0]) > FLOAT32_MAX):
        raise ValidationError(f"transfer function '{name}' scalar beyond what float32 holds "
                              f"(|s| <= {FLOAT32_MAX:g})")
    if np.any(arr[:, 1:] < 0) or np.any(arr[:, 1:] > 1):
        raise ValidationError(f"transfer function '{name}' values must be in [0, 1]")
    return arr


def _json_points(name: str, pts: object, width: int) -> list[list[float]]:
    """JSON types only: a list of lists of ``width`` JSON numbers (no strings, no booleans)."""
    if not isinstance(pts, list) or not pts or not all(
            isinstance(p, list) and len(p) == width and all(is_number(x) for x in p) for p in pts):
        raise ValidationError(f"transfer function '{name}' must be a non-empty list of points, each "
                              f"{width} finite numbers (not NaN, infinity, a string or a boolean)")
    return pts


def load_colormaps() -> dict[str, np.ndarray]:
    """The colour-map presets shipped in ``assets/colormaps.json`` (ParaView preset format), s in [0, 1]."""
    text = resources.files("viewer.assets").joinpath("colormaps.json").read_text()
    return {p["Name"]: _paraview_points(p) for p in json.loads(text)}


def _paraview_points(preset: dict) -> np.ndarray:
    pts = np.asarray(preset.get("RGBPoints", []), dtype=np.float64)
    if pts.size == 0 or pts.size % 4:
        raise ValidationError(f"colour map '{preset.get('Name', '?')}' has no valid RGBPoints")
    return pts.reshape(-1, 4)


def _canonical(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


@dataclass(eq=False)  # value equality, frozen() and replace() from Value
class TransferFunction(Value):
    """Piecewise-linear colour and opacity over the scalar.

    Examples
    --------
    >>> tf = TransferFunction(color=[[0, 0, 0, 1], [1, 1, 0, 0]], opacity=[[0, 0], [1, 0.5]],
    ...                       unit_distance=2.0)
    >>> float(tf.tau(1.0))
    0.25
    >>> tf.breakpoints()[0].tolist()
    [0.0, 1.0]
    """

    color: list[list[float]] = field(default_factory=lambda: [[0.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    opacity: list[list[float]] = field(default_factory=lambda: [[0.0, 0.0], [1.0, 1.0]])
    unit_distance: float = 1.0
    background: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.color = _check_points("color", self.color, 4).tolist()
        self.opacity = _check_points("opacity", self.opacity, 2).tolist()
        ud = self.unit_distance
        if isinstance(ud, bool) or not isinstance(ud, (int, float)) or not math.isfinite(ud) or ud <= 0:
            raise ValidationError("transfer function 'unit_distance' must be a positive number")
        if not FLOAT32_TINY <= ud <= FLOAT32_MAX:
            raise ValidationError(f"transfer function 'unit_distance' {ud:g} is beyond what float32 holds "
                                  f"({FLOAT32_TINY:g} .. {FLOAT32_MAX:g})")
        self.unit_distance = float(self.unit_distance)
        bg = np.asarray(self.background, dtype=np.float64)
        if bg.shape != (3,) or not np.isfinite(bg).all() or np.any(bg < 0) or np.any(bg > 1):
            raise ValidationError("transfer function 'background' must be 3 numbers in [0, 1]")
        self.background = bg.tolist()

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        return {"color": [list(p) for p in self.color], "opacity": [list(p) for p in self.opacity],
                "unit_distance": self.unit_distance, "background": list(self.background)}

    @classmethod
    def from_dict(cls, d: dict) -> TransferFunction:
        if not isinstance(d, dict):
            raise ValidationError("transfer function JSON must be an object")
        unknown = set(d) - {"color", "opacity", "unit_distance", "background"}
        if unknown:
            raise ValidationError(f"transfer function JSON has unknown keys: {sorted(unknown)}")
        for key in ("color", "opacity"):
            if key not in d:
                raise ValidationError(f"transfer function JSON needs '{key}'")
        ud = d.get("unit_distance", 1.0)
        if not is_number(ud):
            raise ValidationError(f"transfer function 'unit_distance' must be a number, not {show(ud)}")
        bg = d.get("background", [0.0, 0.0, 0.0])
        if not isinstance(bg, list) or len(bg) != 3 or not all(is_number(x) for x in bg):
            raise ValidationError(f"transfer function 'background' must be 3 numbers in [0, 1], not {show(bg)}")
        return cls(color=_json_points("color", d["color"], 4), opacity=_json_points("opacity", d["opacity"], 2),
                   unit_distance=ud, background=bg)

    @classmethod
    def load(cls, path: str | Path) -> TransferFunction:
        return load_json(path, "transfer function", cls.from_dict)

    def save(self, path: str | Path) -> None:
        save_json(path, self.to_dict(), "transfer function", indent=1)

    def copy(self) -> TransferFunction:
        return TransferFunction.from_dict(self.to_dict())

    # -------------------------------------------------------------- presets
    @classmethod
    def default(cls, scalar_range: tuple[float, float], bounds: tuple[float, ...] | None = None,
                colormap: str = "Cool to Warm") -> TransferFunction:
        """Cool-to-warm over the scalar range and an opacity ramp from 0 to 1; a constant scalar
        sits in the middle of the ramp (opacity 0.5), so every mesh shows.

        The unit distance is a tenth of the bounding-box diagonal, so a ray
        through the whole mesh at full opacity sees an optical depth of about 10.
        """
        lo, hi = float(scalar_range[0]), float(scalar_range[1])
        # A constant (or nearly constant, for float32) scalar gets a range centred on it, so the
        # ramp gives it opacity 0.5 and the mesh shows (a ramp starting at the value hides it).
        scale = max(abs(lo), abs(hi))
        least = (scale if scale > 1e-30 else 1.0) * 1e-5  # float32 tells lo and hi apart
        if not hi - lo >= least:
            mid = lo / 2 + hi / 2
            lo, hi = mid - least, mid + least
        d = 1.0
        if bounds is not None:
            b = np.asarray(bounds, dtype=np.float64)
            diag = float(np.linalg.norm(b[1::2] - b[0::2]))
            d = diag / 10 if diag > 0 else 1.0
        tf = cls(opacity=[[lo, 0.0], [hi, 1.0]], unit_distance=d)
        return tf.with_colormap(colormap, (lo, hi))

    @classmethod
    def from_preset(cls, name: str, scalar_range: tuple[float, float] = (0.0, 1.0),
                    bounds: tuple[float, ...] | None = None) -> TransferFunction:
        """The default opacity ramp over ``scalar_range`` with the colours of a ParaView preset
        (``assets/colormaps.json``: :func:`load_colormaps` lists them; case and spaces ignored).

        Examples
        --------
        >>> tf = TransferFunction.from_preset("viridis", (0.0, 2.0))
        >>> [round(float(c), 3) for c in tf.color[0]]
        [0.0, 0.267, 0.005, 0.329]
        """
        return cls.default(scalar_range, bounds, colormap=name)

    def with_colormap(self, name_or_points: str | np.ndarray,
                      scalar_range: tuple[float, float] | None = None) -> TransferFunction:
        """A copy with its colour points replaced by a preset (or ParaView RGBPoints), rescaled to the range."""
        if isinstance(name_or_points, str):
            maps = {_canonical(k): v for k, v in load_colormaps().items()}
            key = _canonical(name_or_points)
            if key not in maps:
                raise ValidationError(f"unknown colour map '{name_or_points}'; presets: "
                                      + ", ".join(load_colormaps()))
            pts = maps[key].copy()
        else:
            pts = np.asarray(name_or_points, dtype=np.float64).reshape(-1, 4).copy()
        lo, hi = scalar_range if scalar_range is not None else (self.opacity[0][0], self.opacity[-1][0])
        x0, x1 = pts[0, 0], pts[-1, 0]
        pts[:, 0] = lo + (pts[:, 0] - x0) / ((x1 - x0) or 1.0) * (hi - lo)
        tf = self.copy()
        tf.color = pts.tolist()
        tf.validate()
        return tf

    @staticmethod
    def import_paraview(path: str | Path, name: str | None = None) -> np.ndarray:
        """Read a ParaView colour-map preset JSON file; returns RGBPoints (k, 4)."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValidationError(f"{path}: not a readable ParaView preset file ({e})") from None
        presets = data if isinstance(data, list) else [data]
        for p in presets:
            if isinstance(p, dict) and "RGBPoints" in p and (name is None or p.get("Name") == name):
                return _paraview_points(p)
        raise ValidationError(f"{path}: no colour map{' named ' + repr(name) if name else ''} with RGBPoints")

    # ----------------------------------------------------------- evaluation
    def rgb(self, s: np.ndarray | float) -> np.ndarray:
        c = np.asarray(self.color)
        s = np.asarray(s, dtype=np.float64)
        return np.stack([np.interp(s, c[:, 0], c[:, k]) for k in (1, 2, 3)], axis=-1)

    def alpha(self, s: np.ndarray | float) -> np.ndarray:
        o = np.asarray(self.opacity)
        return np.interp(np.asarray(s, dtype=np.float64), o[:, 0], o[:, 1])

    def tau(self, s: np.ndarray | float) -> np.ndarray:
        """Extinction per world unit, alpha(s) / unit_distance."""
        return self.alpha(s) / self.unit_distance

    def breakpoints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Union of colour and opacity control points: ``(s, rgb (k, 3), tau (k,))``, float64.

        Between consecutive breakpoints both c and tau are linear; outside them
        both are constant. This is the table the compositing kernels walk: VTK's
        integrators split only at colour points, we split at both.
        """
        # np.union1d's sorted unique values without its np.ma check (importing numpy.ma costs a
        # composite command 20-30 ms)
        s = np.concatenate((np.asarray(self.color)[:, 0], np.asarray(self.opacity)[:, 0]))
        s.sort()
        keep = np.ones(s.size, bool)
        keep[1:] = s[1:] != s[:-1]
        s = s[keep]
        return s, self.rgb(s), self.tau(s)

    def table(self) -> np.ndarray:
        """Breakpoints packed as float32 (k, 8) for OpenCL float8: s, r, g, b, tau, inv, 0, 0 with
        inv = 1 / (s - s_previous) (0 in the first row), so the kernels interpolate without a division."""
        s, rgb, tau = self.breakpoints()
        t = np.zeros((s.size, 8), dtype=np.float32)
        t[:, 0], t[:, 1:4], t[:, 4] = s, rgb, tau
        if s.size > 1:
            gap = np.diff(t[:, 0]).astype(np.float64)
            t[1:, 5] = np.where(gap > 0, 1.0 / np.where(gap > 0, gap, 1.0), 0.0)
        return t
