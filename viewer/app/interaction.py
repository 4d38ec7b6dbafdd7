"""Mouse and keyboard -> camera moves (no GL, no UI: testable on its own).

Left-drag orbits about the focal point (azimuth / elevation, like VTK's
trackball camera style), right-drag and the wheel zoom (dolly), middle-drag
or shift + left-drag pans in the view plane; ``R`` resets to the mesh's
bounds; the six axis views look along +-x, +-y, +-z.
"""

from __future__ import annotations

import math

import numpy as np

from viewer.model.camera import Camera

ORBIT_DEG_PER_PIXEL = 0.4
ZOOM_PER_PIXEL = 1.01
ZOOM_PER_WHEEL_STEP = 1.1
AXIS_VIEWS = {  # name: (direction of projection, view up)
    "+X": ((1, 0, 0), (0, 0, 1)), "-X": ((-1, 0, 0), (0, 0, 1)),
    "+Y": ((0, 1, 0), (0, 0, 1)), "-Y": ((0, -1, 0), (0, 0, 1)),
    "+Z": ((0, 0, 1), (0, 1, 0)), "-Z": ((0, 0, -1), (0, 1, 0)),
}
KEYS_HELP = (  # what the window answers to: the window's '?' list, `ugview view --help` and the README
    ("left-drag", "orbit"),
    ("right-drag or wheel", "zoom"),
    ("middle- or shift+left-drag", "pan"),
    ("R", "reset the camera"),
    ("?", "show or hide this list"),
    ("Esc or Q", "quit"),
)
DEFAULT_AZIMUTH = 35.0
DEFAULT_ELEVATION = 25.0


def default_camera(bounds: tuple[float, ...]) -> Camera:
    """The opening view: framed like VTK's ResetCamera, then turned so depth shows."""
    cam = Camera.reset_to(bounds)
    cam.azimuth(DEFAULT_AZIMUTH).elevation(DEFAULT_ELEVATION).orthogonalize_view_up()
    return cam


def axis_view(camera: Camera, name: str, bounds: tuple[float, ...]) -> Camera:
    """Look along an axis (``"+X"`` looks towards +x), framed to ``bounds``; keeps the projection."""
    direction, up = AXIS_VIEWS[name]
    cam = camera.copy()
    fp = np.asarray(cam.focal_point, float)
    cam.position = (fp - np.asarray(direction, float) * max(cam.distance, 1e-6)).tolist()
    cam.view_up = [float(u) for u in up]
    return cam.reset(bounds)


def orbit(camera: Camera, dx: float, dy: float) -> Camera:
    """Drag by (dx, dy) pixels: the scene turns with the mouse."""
    camera.azimuth(-dx * ORBIT_DEG_PER_PIXEL)
    camera.elevation(dy * ORBIT_DEG_PER_PIXEL)
    return camera.orthogonalize_view_up()


def zoom(camera: Camera, factor: float) -> Camera:
    """factor > 1 moves closer (perspective) or narrows the parallel scale."""
    return camera.dolly(factor)


def pan(camera: Camera, dx: float, dy: float, height: int) -> Camera:
    """Drag by (dx, dy) pixels: the point under the mouse stays under it (at focal depth)."""
    if camera.parallel_projection:
        world_per_pixel = 2 * camera.parallel_scale / max(height, 1)
    else:
        world_per_pixel = 2 * camera.distance * math.tan(math.radians(camera.view_angle) / 2) / max(height, 1)
    return camera.pan(-dx * world_per_pixel, dy * world_per_pixel)


class CameraController:
    """Turns a drag (button held, cursor moving) into camera moves; the window feeds it events."""

    def __init__(self) -> None:
        self.mode: str | None = None
        self.last = (0.0, 0.0)

    def press(self, mode: str, x: float, y: float) -> None:
        """Start a drag: ``mode`` is 'orbit', 'zoom' or 'pan'."""
        self.mode, self.last = mode, (x, y)

    def release(self) -> None:
        self.mode = None

    def move(self, camera: Camera, x: float, y: float, height: int) -> bool:
        """Apply the drag since the last event; True when the camera changed."""
        if self.mode is None:
            return False
        dx, dy = x - self.last[0], y - self.last[1]
        self.last = (x, y)
        if dx == 0 and dy == 0:
            return False
        if self.mode == "orbit":
            orbit(camera, dx, dy)
        elif self.mode == "zoom":
            zoom(camera, ZOOM_PER_PIXEL ** (-dy))
        else:
            pan(camera, dx, dy, height)
        return True
