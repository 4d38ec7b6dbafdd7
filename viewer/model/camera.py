"""A camera with VTK's semantics, so one JSON gives the same view in VTK and here.

Conventions (docs/design.md section 2): perspective with a *vertical* view angle in
degrees, or parallel projection with ``parallel_scale`` = half the view height
in world units; pixel (i, j) is sampled through its centre (i + 0.5, j + 0.5);
row 0 is the top row of the image.

Depth along a ray is the *eye-space depth* z = dot(p - eye, forward). Every
renderer orders segments by it and ZSweep's sweep plane is z = const; the
world length of a segment is ``(z_back - z_front) * |d|`` with ``d`` the ray
direction scaled so that ``dot(d, forward) == 1`` (see :meth:`Camera.rays`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from viewer.errors import ValidationError
from viewer.model.jsonfile import is_number, load_json, number, save_json, show
from viewer.model.values import Value

# the largest camera number accepted: what float32 holds (the renderers normalize to the mesh's bounds)
MAX_COORDINATE = 3.4e38


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not math.isfinite(n) or n == 0.0:
        raise ValidationError("camera: degenerate vector (zero length or not finite)")
    return v / n


def _rotate(v: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    """Rodrigues rotation of ``v`` about unit ``axis`` (right-handed, like vtkTransform.RotateWXYZ)."""
    a = math.radians(degrees)
    k = _unit(axis)
    return v * math.cos(a) + np.cross(k, v) * math.sin(a) + k * np.dot(k, v) * (1 - math.cos(a))


@dataclass(eq=False)  # value equality, frozen() and replace() from Value
class Camera(Value):
    """VTK-style camera.

    Examples
    --------
    >>> cam = Camera.reset_to((0, 1, 0, 1, 0, 1))
    >>> [round(x, 3) for x in cam.focal_point]
    [0.5, 0.5, 0.5]
    >>> cam.azimuth(90).view_up
    [0.0, 1.0, 0.0]
    """

    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    focal_point: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    view_up: list[float] = field(default_factory=lambda: [0.0, 1.0, 0.0])
    view_angle: float = 30.0
    parallel_projection: bool = False
    parallel_scale: float = 1.0

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        return {k: (list(map(float, v)) if isinstance(v, (list, tuple, np.ndarray)) else v)
                for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        if not isinstance(d, dict):
            raise ValidationError("camera JSON must be an object")
        known = {"position", "focal_point", "view_up", "view_angle",
                 "parallel_projection", "parallel_scale"}
        unknown = set(d) - known
        if unknown:
            raise ValidationError(f"camera JSON has unknown keys: {sorted(unknown)}")
        kw: dict = {}
        for key in ("position", "focal_point", "view_up"):
            if key in d:
                v = d[key]
                if not isinstance(v, list) or len(v) != 3 or not all(is_number(x) for x in v):
                    raise ValidationError(f"camera '{key}' must be 3 finite numbers, not {show(v)}")
                kw[key] = [number(x, f"camera '{key}'", limit=MAX_COORDINATE) for x in v]
        for key in ("view_angle", "parallel_scale"):
            if key in d:
                kw[key] = number(d[key], f"camera '{key}'", positive=True, limit=MAX_COORDINATE)
        if "view_angle" in kw and not kw["view_angle"] < 180:
            raise ValidationError("camera 'view_angle' must be below 180 degrees")
        if "parallel_projection" in d:
            v = d["parallel_projection"]
            if type(v) is not bool:
                raise ValidationError(f"camera 'parallel_projection' must be true or false, not {show(v)}")
            kw["parallel_projection"] = v
        cam = cls(**kw)
        cam.basis()  # raises on a degenerate camera
        return cam

    @classmethod
    def load(cls, path: str | Path) -> Camera:
        return load_json(path, "camera file", cls.from_dict)

    def save(self, path: str | Path) -> None:
        save_json(path, self.to_dict(), "camera file", indent=2)

    def copy(self) -> Camera:
        return Camera.from_dict(self.to_dict())

    # ------------------------------------------------------------- VTK ops
    @classmethod
    def reset_to(cls, bounds: tuple[float, ...] | list[float], view_angle: float = 30.0) -> Camera:
        """Frame ``bounds`` as ``vtkRenderer.ResetCamera()`` does, looking down -z."""
        cam = cls(view_angle=view_angle)
        return cam.reset(bounds)

    def reset(self, bounds: tuple[float, ...] | list[float]) -> Camera:
        """vtkRenderer::ResetCamera(bounds): keep the view direction, frame the bounding sphere."""
        b = np.asarray(bounds, dtype=np.float64)
        center = np.array([(b[0] + b[1]) / 2, (b[2] + b[3]) / 2, (b[4] + b[5]) / 2])
        w = np.array([b[1] - b[0], b[3] - b[2], b[5] - b[4]])
        radius = float(np.sqrt((w * w).sum()) * 0.5)
        if radius == 0.0:
            radius = 1.0
        vpn = _unit(np.asarray(self.position, float) - np.asarray(self.focal_point, float))
        distance = radius / math.sin(math.radians(self.view_angle) * 0.5)
        up = np.asarray(self.view_up, float)
        if abs(float(np.dot(_unit(up), vpn))) > 0.999:  # VTK swaps to a perpendicular up
            self.view_up = [-up[1], up[2], up[0]]
        self.focal_point = center.tolist()
        self.position = (center + distance * vpn).tolist()
        self.parallel_scale = radius
        return self

    def azimuth(self, degrees: float) -> Camera:
        """Rotate the position about the view-up vector through the focal point (vtkCamera::Azimuth)."""
        fp = np.asarray(self.focal_point, float)
        p = np.asarray(self.position, float) - fp
        self.position = (fp + _rotate(p, np.asarray(self.view_up, float), degrees)).tolist()
        return self

    def elevation(self, degrees: float) -> Camera:
        """Rotate the position about the camera's -right axis through the focal point (vtkCamera::Elevation).

        Like VTK the view-up vector is left as it was; call :meth:`orthogonalize_view_up`
        to make it perpendicular again (the renderers orthogonalize internally).
        """
        right, _, _ = self.basis()
        fp = np.asarray(self.focal_point, float)
        p = np.asarray(self.position, float) - fp
        self.position = (fp + _rotate(p, -right, degrees)).tolist()
        return self

    def roll(self, degrees: float) -> Camera:
        _, _, fwd = self.basis()
        self.view_up = _rotate(np.asarray(self.view_up, float), fwd, -degrees).tolist()
        return self

    def orthogonalize_view_up(self) -> Camera:
        _, up, _ = self.basis()
        self.view_up = up.tolist()
        return self

    def dolly(self, factor: float) -> Camera:
        """Move the position towards the focal point by ``factor`` (> 1 = closer), vtkCamera::Dolly.

        In parallel projection it scales ``parallel_scale`` instead, like vtkCamera::Zoom.
        """
        if factor <= 0:
            raise ValidationError("dolly factor must be positive")
        if self.parallel_projection:
            self.parallel_scale /= factor
            return self
        fp = np.asarray(self.focal_point, float)
        p = np.asarray(self.position, float)
        self.position = (fp + (p - fp) / factor).tolist()
        return self

    def pan(self, dx: float, dy: float) -> Camera:
        """Move position and focal point by (dx, dy) world units along right and up."""
        right, up, _ = self.basis()
        shift = right * dx + up * dy
        self.position = (np.asarray(self.position, float) + shift).tolist()
        self.focal_point = (np.asarray(self.focal_point, float) + shift).tolist()
        return self

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(np.asarray(self.position, float) - np.asarray(self.focal_point, float)))

    # ------------------------------------------------------- projection math
    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(right, up, forward)`` orthonormal, float64; forward points from eye to focal point."""
        fwd = _unit(np.asarray(self.focal_point, float) - np.asarray(self.position, float))
        right = _unit(np.cross(fwd, np.asarray(self.view_up, float)))
        up = np.cross(right, fwd)
        return right, up, fwd

    def screen_scale(self, width: int, height: int) -> tuple[float, float]:
        """Half extent of the image plane: at depth 1 (perspective) or in world units (parallel)."""
        half_h = self.parallel_scale if self.parallel_projection else math.tan(math.radians(self.view_angle) / 2)
        return half_h * width / height, half_h

    def to_eye(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) -> eye coordinates (x right, y up, z depth along forward), float64."""
        right, up, fwd = self.basis()
        rel = np.asarray(points, dtype=np.float64) - np.asarray(self.position, float)
        return rel @ np.stack([right, up, fwd], axis=1)

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """World points -> (px, py, z): continuous pixel coordinates (pixel i covers [i, i+1)) and eye depth."""
        e = self.to_eye(points)
        sx, sy = self.screen_scale(width, height)
        if self.parallel_projection:
            nx, ny = e[:, 0] / sx, e[:, 1] / sy
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                nx, ny = e[:, 0] / (e[:, 2] * sx), e[:, 1] / (e[:, 2] * sy)
        return np.stack([(nx + 1) * 0.5 * width, (1 - ny) * 0.5 * height, e[:, 2]], axis=1)

    def rays(self, width: int, height: int, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Origins and directions (h, w, 3) in eye coordinates, float64, for pixel centres.

        Directions are scaled so their z (forward) component is 1; a point on the
        ray is ``o + z * d`` with ``z`` the eye depth. For perspective the origin is
        the eye (0, 0, 0); for parallel it lies in the plane z = 0 through the eye.
        """
        sx, sy = self.screen_scale(width, height)
        j0, j1 = (0, height) if rows is None else (rows.start or 0, rows.stop or height)
        nx = (2 * (np.arange(width) + 0.5) / width - 1) * sx
        ny = (1 - 2 * (np.arange(j0, j1) + 0.5) / height) * sy
        X, Y = np.meshgrid(nx, ny)
        o = np.zeros(X.shape + (3,))
        d = np.zeros(X.shape + (3,))
        d[..., 2] = 1.0
        if self.parallel_projection:
            o[..., 0], o[..., 1] = X, Y
        else:
            d[..., 0], d[..., 1] = X, Y
        return o, d
