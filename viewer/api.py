"""The Python API: render a mesh to a NumPy image, or open the window on it, from a script or notebook.

``viewer.render(mesh, ...)`` returns the image ``ugview render`` writes for the
same arguments, through the same renderers (:mod:`viewer.render.renderers`):
the (height, width, 3) uint8 RGB over the transfer function's background, or
with ``alpha=True`` the (height, width, 4) float32 premultiplied RGBA that
``--format npy`` writes. See ``docs/api.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import UgviewError
from viewer.model import Camera, TetMesh, TransferFunction

MeshLike = Any  # a path, a TetMesh, a meshio.Mesh or a pyvista.UnstructuredGrid


def _memory(memory: int | str) -> int:
    if isinstance(memory, (int, np.integer)) and not isinstance(memory, bool):
        if memory <= 0:
            raise UgviewError(f"memory must be positive, got {memory}")
        return int(memory)
    import argparse

    from viewer.cli import parse_bytes

    try:
        return parse_bytes(str(memory))
    except argparse.ArgumentTypeError as e:
        raise UgviewError(f"memory: {e}") from None


def _size(size: Any) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise UgviewError(f"size must be (width, height), got {size!r}") from None
    if w <= 0 or h <= 0:
        raise UgviewError(f"size must be positive, got {w}x{h}")
    return w, h


def _check_comm(comm: Any) -> int:
    """The communicator's size (1 for None); above 1 it must be mpi4py's (docs/distributed.md)."""
    if comm is None:
        return 1
    get_size = getattr(comm, "Get_size", None) or getattr(comm, "size", None)
    n = get_size() if callable(get_size) else get_size
    if n is not None and int(n) > 1:
        if type(comm).__module__.split(".")[0] != "mpi4py":
            raise UgviewError(f"comm must be an mpi4py communicator, got {type(comm).__name__}")
        return int(n)
    return 1


def as_tetmesh(mesh: MeshLike, field: str | None = None, step: int | None = None) -> TetMesh:
    """``mesh`` as a validated :class:`TetMesh`: a path is loaded, a ``meshio.Mesh`` or a PyVista
    grid converted; ``field`` / ``step`` select the scalar (a clear error if the mesh lacks it)."""
    if isinstance(mesh, (str, Path)):
        from viewer.io import load

        return load(mesh, scalar=field, step=step)
    if isinstance(mesh, TetMesh):
        return _select(mesh, field, step, "the mesh")
    mesh = _from_pyvista(mesh)
    if hasattr(mesh, "points") and hasattr(mesh, "cells") and hasattr(mesh, "point_data"):
        from viewer.io.meshio_import import from_meshio
        from viewer.io.validate import validate

        tm = validate(from_meshio(mesh, scalar=field), "meshio.Mesh")
        return _select(tm, None, step, "meshio.Mesh")
    raise UgviewError(f"cannot render a {type(mesh).__name__}: give a path, a TetMesh, a meshio.Mesh "
                      "or a pyvista.UnstructuredGrid")


def _from_pyvista(mesh: Any) -> Any:
    if not type(mesh).__module__.startswith("pyvista"):
        return mesh
    import pyvista

    to_meshio: Any = getattr(pyvista, "to_meshio", None)
    if to_meshio is None:  # older layouts
        from pyvista.core.utilities import fileio

        to_meshio = fileio.to_meshio
    return to_meshio(pyvista.wrap(mesh))


def _select(mesh: TetMesh, field: str | None, step: int | None, what: str) -> TetMesh:
    if (field is None or field == mesh.scalar_name) and (step is None or step == mesh.step):
        return mesh
    if field is not None and field not in mesh.field_names:
        raise UgviewError(f"{what}: no field {field!r}; it has {', '.join(mesh.field_names)}")
    if step is not None and not 0 <= step < mesh.n_steps:
        raise UgviewError(f"{what}: no step {step}; it has "
                          + (f"steps 0..{mesh.n_steps - 1}" if mesh.n_steps > 1 else "one step (0)"))
    try:
        return mesh.select(field, step)
    except (KeyError, ValueError) as e:
        raise UgviewError(f"{what}: {e}") from None


def as_camera(camera: Camera | dict | None, bounds: Any) -> Camera:
    """A camera from a :class:`Camera`, its JSON dict, or None (the default framing of ``bounds``)."""
    if camera is None:
        return Camera.reset_to(bounds)
    if isinstance(camera, Camera):
        return camera.copy()
    if isinstance(camera, dict):
        return Camera.from_dict(camera)
    if isinstance(camera, (str, Path)):
        return Camera.load(camera)
    raise UgviewError(f"camera must be a Camera, a dict or a JSON file, got {type(camera).__name__}")


def as_tf(tf: TransferFunction | dict | str | None, scalar_range: Any, bounds: Any) -> TransferFunction:
    """A transfer function from a :class:`TransferFunction`, its JSON dict, a preset name
    (``"Viridis"``: the default ramp in its colours) or None (the default)."""
    if tf is None:
        return TransferFunction.default(scalar_range, bounds)
    if isinstance(tf, TransferFunction):
        return tf
    if isinstance(tf, dict):
        return TransferFunction.from_dict(tf)
    if isinstance(tf, Path) or (isinstance(tf, str) and tf.endswith(".json")):
        return TransferFunction.load(tf)
    if isinstance(tf, str):
        return TransferFunction.from_preset(tf, scalar_range, bounds)
    raise UgviewError(f"tf must be a TransferFunction, a dict or a preset name, got {type(tf).__name__}")


def render(mesh: MeshLike, *, camera: Camera | dict | None = None, tf: TransferFunction | dict | str | None = None,
           size: tuple[int, int] = (512, 512), method: str = "auto", memory: int | str = "256M",
           field: str | None = None, step: int | None = None, cache: str | Path | None = None,
           comm: Any = None, alpha: bool = False, progress: bool = False) -> np.ndarray | None:
    """Render ``mesh`` as ``ugview render`` does; the image as a NumPy array.

    Parameters
    ----------
    mesh : a path (any mesh ugview imports, ``.ugm``, ``.ugn``, ``.ugc``), a :class:`TetMesh`,
        a ``meshio.Mesh`` or a ``pyvista.UnstructuredGrid``
    camera, tf : model objects or their JSON dicts (``tf`` also a preset name); None: the
        command line's defaults (the framing of the bounds, the default transfer function)
    size : (width, height) in pixels
    method : 'auto', 'zsweep', 'ooc' or 'mir' (or any registered renderer)
    memory : the budget, bytes or text like "256M"
    field, step : the point field and time step to render (default: the mesh's own)
    cache : the cache folder (default ``$XDG_CACHE_HOME/ugview``)
    comm : an mpi4py communicator; with several ranks the call is collective: rank 0 gets the
        image, the others None (zsweep and ooc, docs/distributed.md)
    alpha : return float32 premultiplied RGBA (h, w, 4) instead of uint8 RGB (h, w, 3)

    Returns
    -------
    numpy.ndarray
        (h, w, 3) uint8 RGB composited over ``tf.background``, equal to the PNG of
        ``ugview render``; with ``alpha`` the (h, w, 4) float32 of ``--format npy``; None on
        the ranks other than 0 of a ``comm`` of several ranks (hence the type ``ndarray | None``).
    """
    from viewer.render.dispatch import render as dispatch_render
    from viewer.render.dispatch import resolve_input
    from viewer.render.image import to_rgb8
    from viewer.render.renderers import RenderRequest, choose_method, get_renderer, render_array
    from viewer.render.stats import RenderStats

    w, h = _size(size)
    mem = _memory(memory)
    if _check_comm(comm) > 1:  # collective: the image on rank 0, None on the others
        from viewer.render.mpi import render_array as render_on_ranks

        is_path = isinstance(mesh, (str, Path))
        made: list = []

        def view_of(bounds: Any, scalar_range: Any) -> tuple[Camera, TransferFunction]:
            made.append((as_camera(camera, bounds), as_tf(tf, scalar_range, bounds)))
            return made[-1]

        ranked = render_on_ranks(comm, mesh if is_path else as_tetmesh(mesh, field, step), view_of, w, h,
                                 method=method, memory=mem, cache_dir=cache, progress=progress,
                                 field=field if is_path else None, step=step if is_path else None)
        return ranked if ranked is None or alpha else to_rgb8(ranked, made[-1][1].background)
    from viewer.render.limits import check_scale, method_for_size, needs_unit_size, to_unit_size

    m: TetMesh | None = None  # set: render this mesh in memory (given, or moved to unit size)
    img: np.ndarray | None = None
    if isinstance(mesh, (str, Path)):
        # a file: exactly the command line's path (--field / --step, headers, cache, renderer input)
        from viewer.render.dispatch import select_input

        selected = select_input(mesh, field, step, None, cache)
        path, info = resolve_input(selected, method, cache, mem, progress)
        cam = as_camera(camera, info["bounds"])
        t = as_tf(tf, info["scalar_range"], info["bounds"])
        method = method_for_size(method, info.get("kind"), w, h, None, mem)
        if needs_unit_size(info["bounds"]) and info.get("kind") not in ("ugn", "ugc"):
            m, cam, t = to_unit_size(load(selected), info["bounds"], cam, t)  # as ugview render does
        else:
            check_scale(info["bounds"], cam)
            out = dispatch_render(path, cam, t, w, h, method=method, memory=mem, cache_dir=cache,
                                  progress=progress, hint=info)
            assert out is not None  # no sink given: the array
            img = out
    else:
        m = as_tetmesh(mesh, field, step)
        cam = as_camera(camera, m.bounds)
        t = as_tf(tf, m.scalar_range, m.bounds)
        method = method_for_size(method, "tetmesh", w, h, None, mem)
        if needs_unit_size(m.bounds):
            m, cam, t = to_unit_size(m, m.bounds, cam, t)
    if m is not None:
        check_scale(m.bounds, cam)
        chosen = choose_method(method, "tetmesh", m.n_cells, m.n_points, mem)
        req = RenderRequest(m, cam, t, w, h, memory=mem, cache_dir=cache, progress=progress)
        img, _ = render_array(get_renderer(chosen), req, stats=RenderStats())
    assert img is not None
    if alpha:
        return img
    return to_rgb8(img, t.background)


def load(path: str | Path, scalar: str | None = None, q: str | None = None, step: int | None = None) -> TetMesh:
    """Read any supported mesh file (PLOT3D, meshio formats, ``.ugm``) into a validated :class:`TetMesh`."""
    from viewer.io import load as _load

    return _load(path, scalar=scalar, q=q, step=step)


def view(mesh: MeshLike | None = None, *, camera: Camera | dict | None = None,
         tf: TransferFunction | dict | str | None = None, method: str = "auto", memory: int | str = "256M",
         size: tuple[int, int] = (880, 720)) -> None:
    """Open the interactive window on ``mesh`` (None: the demo mesh) and return when it is closed.

    Needs a display and the GUI dependencies (moderngl, glfw, imgui-bundle); they are
    imported only here, so ``import viewer`` never needs them.
    """
    from viewer.app.scene import Scene, cache_dir, open_scene
    from viewer.app.window import ViewerApp
    from viewer.model.session import Session

    mem = _memory(memory)
    if mesh is None or isinstance(mesh, (str, Path)):
        scene = open_scene(None if mesh is None else str(mesh), memory=mem)
    else:
        import hashlib

        from viewer.io.ugm import write_ugm

        m = as_tetmesh(mesh)
        digest = hashlib.sha256()
        for a in (m.points, m.cells, m.scalar):
            digest.update(np.ascontiguousarray(a).tobytes())
        path = cache_dir() / f"api-{digest.hexdigest()[:24]}.ugm"  # the renderers read the scene's file
        if not path.exists():
            write_ugm(path, m, source="viewer.view")
        scene = Scene.from_mesh(m, path)
    from viewer.app.interaction import default_camera

    cam = default_camera(scene.bounds) if camera is None else as_camera(camera, scene.bounds)
    session = Session(input=str(scene.path), camera=cam, size=_size(size),
                      tf=as_tf(tf, scene.scalar_range, scene.bounds), method=method, memory=mem)
    app = ViewerApp(scene, session, visible=True)
    try:
        app.run()
    finally:
        app.close()


__all__ = ["as_camera", "as_tetmesh", "as_tf", "load", "render", "view"]
