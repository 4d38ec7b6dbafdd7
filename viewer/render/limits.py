"""What the float32 renderers can hold and resolve, checked before a render (CLI and Python API).

* :func:`method_for_size`: ``auto`` becomes ``mir`` for an image ZSweep cannot hold in the budget;
  an explicit ``zsweep``/``ooc`` for it is refused, naming the limit.
* :func:`needs_unit_size` / :func:`to_unit_size`: a mesh whose bounding-box diagonal lies outside
  [:data:`MIN_EXTENT`, :data:`MAX_EXTENT`] is moved, with its camera and transfer function, to
  unit size before any renderer sees it (the image is invariant under the change);
  :func:`check_scale` refuses what still cannot be resolved.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from viewer.errors import UgviewError
from viewer.model import Camera, TetMesh, TransferFunction


def _fmt_bytes(n: float) -> str:
    for unit, size in (("T", 1 << 40), ("G", 1 << 30), ("M", 1 << 20), ("K", 1 << 10)):
        if n >= size:
            return f"{n / size:.3g}{unit}"
    return f"{int(n)} bytes"


def sweep_image_bytes(width: int, height: int, tile: int | None) -> int:
    """What the ZSweep renderers hold for the image itself, whatever the mesh: one row band of
    tiles (16 bytes a pixel, tiles up to 128 pixels on a GPU) and the per-tile lists
    (about 160 bytes a tile of 32); each must fit a quarter of the budget."""
    band = width * (tile or 128) * 16
    tiles = -(-width // (tile or 32)) * -(-height // (tile or 32)) * 160
    return 4 * max(band, tiles)


def method_for_size(method: str, kind: str | None, width: int, height: int, tile: int | None,
                    memory: int) -> str:
    """``auto`` becomes ``mir`` for an image ZSweep cannot hold in ``memory``; an explicit
    ``zsweep`` or ``ooc`` for such an image is refused, naming the limit. MIR holds any
    image up to :data:`MAX_SIDE` a side in a row band (16 bytes a pixel of one row)."""
    need = sweep_image_bytes(width, height, tile)
    if need <= memory:
        return method
    if method == "auto" and kind != "ugc":
        return "mir"
    if method in ("zsweep", "ooc") or kind == "ugc":
        raise UgviewError(f"--size {width}x{height}: {method if method != 'auto' else 'ooc'} holds rows of "
                          f"tiles and per-tile lists that need about {_fmt_bytes(need)} for this image, "
                          f"more than --memory {_fmt_bytes(memory)}; give a larger --memory, a smaller "
                          "--size or --tile, or --method mir")
    return method


# The float32 kernels resolve meshes whose bounding-box diagonal lies in this range (measured:
# the demo mesh renders the same image from 1e-12 to 1e12 times its size, not at 1e14 or 1e-14).
MIN_EXTENT, MAX_EXTENT = 1e-11, 1e12
MAX_CAMERA_DISTANCE = 1e8  # diagonals from the mesh's centre: beyond, float32 depths cannot separate cells


def extent(bounds: Any) -> float | None:
    if bounds is None:
        return None
    b = np.asarray(bounds, np.float64)
    return float(np.linalg.norm(b[1::2] - b[0::2])) or None


def needs_unit_size(bounds: Any) -> bool:
    """The mesh's size is outside what the float32 renderers resolve as it is."""
    e = extent(bounds)
    return e is not None and not MIN_EXTENT <= e <= MAX_EXTENT


def to_unit_size(mesh: TetMesh, bounds: Any, camera: Camera,
                 tf: TransferFunction) -> tuple[TetMesh, Camera, TransferFunction]:
    """The mesh, camera and transfer function moved into coordinates where the mesh's bounding
    box is centred at 0 with a diagonal of 1, so the float32 renderers see the same numbers as
    for a mesh of unit size: points and camera positions ``(x - centre) / diagonal``, parallel
    scale and unit distance divided by the diagonal. The image is the same (perspective and
    optical depths are invariant under the change)."""
    return (unit_mesh(mesh, bounds), *unit_view(bounds, camera, tf))


def _frame(bounds: Any) -> tuple[np.ndarray, float]:
    b = np.asarray(bounds, np.float64)
    return (b[0::2] + b[1::2]) / 2, float(np.linalg.norm(b[1::2] - b[0::2]))


def unit_mesh(mesh: TetMesh, bounds: Any) -> TetMesh:
    """The mesh's part of :func:`to_unit_size`."""
    centre, size = _frame(bounds)
    return type(mesh)(points=(mesh.points.astype(np.float64) - centre) / size, cells=mesh.cells,
                      scalar=mesh.scalar, scalar_name=mesh.scalar_name)


def unit_view(bounds: Any, camera: Camera, tf: TransferFunction) -> tuple[Camera, TransferFunction]:
    """The camera's and transfer function's part of :func:`to_unit_size` (per frame, in the window)."""
    centre, size = _frame(bounds)
    cam = camera.copy()
    cam.position = ((np.asarray(camera.position, np.float64) - centre) / size).tolist()
    cam.focal_point = ((np.asarray(camera.focal_point, np.float64) - centre) / size).tolist()
    cam.parallel_scale = camera.parallel_scale / size
    t = tf.to_dict()
    t["unit_distance"] = tf.unit_distance / size
    return cam, type(tf).from_dict(t)


def check_scale(bounds: Any, camera: Any) -> None:
    """Refuse a mesh (or a camera) at a scale the float32 renderers cannot resolve, rather than
    render NaN or a blank image: the bounding-box diagonal must lie in [MIN_EXTENT, MAX_EXTENT]
    and the camera within MAX_CAMERA_DISTANCE diagonals of the mesh."""
    if bounds is None:
        return
    b = np.asarray(bounds, np.float64)
    diag = float(np.linalg.norm(b[1::2] - b[0::2]))
    if diag == 0.0:
        return
    if not MIN_EXTENT <= diag <= MAX_EXTENT:
        raise UgviewError(f"the mesh's size (bounding-box diagonal {diag:.3g}) is beyond what the float32 "
                          f"renderers resolve ({MIN_EXTENT:g} .. {MAX_EXTENT:g}); rescale the mesh's "
                          "coordinates (another unit) and render again")
    centre = (b[0::2] + b[1::2]) / 2
    far = float(np.linalg.norm(np.asarray(camera.position, np.float64) - centre)) / diag
    if far > MAX_CAMERA_DISTANCE:
        raise UgviewError(f"the camera is {far:.3g} mesh sizes away from the mesh, beyond the "
                          f"{MAX_CAMERA_DISTANCE:g} the float32 renderers resolve (a different scale of "
                          "the camera's coordinates?); move it closer")
