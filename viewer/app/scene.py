"""What the window shows: the input file, the mesh when it fits in memory, and its summary.

A mesh whose arrays exceed the memory budget is never loaded whole: its
bounds, scalar range and histogram come from the file's header and a chunked
pass, and the renderers read it out of core. The generated demo mesh is
written once to the cache folder, so the offline renderer (screenshots,
``ugview render --session``) reads the same file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from viewer.model.mesh import TetMesh

HIST_BINS = 128


def cache_dir() -> Path:
    """``$UGVIEW_CACHE``, else ``$XDG_CACHE_HOME/ugview``, else ``~/.cache/ugview``."""
    env = os.environ.get("UGVIEW_CACHE")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ugview"
    base.mkdir(parents=True, exist_ok=True)
    return base


def fits_in_core(n_points: int, n_cells: int, memory: int) -> bool:
    """The dispatcher's rule (``--method auto`` picks in-core ZSweep exactly then)."""
    from viewer.render.dispatch import mesh_bytes

    return mesh_bytes(n_cells, n_points) <= memory


@dataclass
class Scene:
    """The input and its summary; ``mesh`` is None when it is rendered out of core."""

    path: Path
    bounds: tuple[float, ...]
    scalar_range: tuple[float, float]
    n_points: int
    n_cells: int
    scalar_name: str = "scalar"
    mesh: TetMesh | None = None
    histogram: tuple[np.ndarray, np.ndarray] | None = None   # (counts, edges)
    boundary: np.ndarray | None = None                       # (f, 3) faces, when the mesh is in memory
    info: dict = field(default_factory=dict)
    kind: str = "ugm"                                        # ugm (or an imported mesh), ugc or ugn
    preview: tuple[np.ndarray, np.ndarray, tuple] | None = None  # (values, inside, bounds): the GPU preview
    boundary_edges: np.ndarray | None = None                 # (e, 2) unique edges of ``boundary`` (the wireframe)

    @classmethod
    def from_mesh(cls, mesh: TetMesh, path: Path) -> Scene:
        return cls(path=Path(path), bounds=tuple(mesh.bounds), scalar_range=mesh.scalar_range,
                   n_points=mesh.n_points, n_cells=mesh.n_cells, scalar_name=mesh.scalar_name, mesh=mesh)

    @property
    def in_core(self) -> bool:
        return self.mesh is not None

    def compute_context(self) -> None:
        """Preview grid, histogram and boundary faces (slow on big meshes: call off the UI thread)."""
        self.preview = preview_grid(self)
        self.histogram = scalar_histogram(self)
        if self.mesh is not None:
            from viewer.model.topology import boundary_faces

            self.boundary = boundary_faces(self.mesh.cells)
            # here, not on the GL thread: np.unique over Blunt Fin's boundary edges took a 45 ms frame
            from viewer.app.overlays import face_edges

            self.boundary_edges = face_edges(self.boundary) if len(self.boundary) else None


def preview_grid(scene: Scene) -> tuple[np.ndarray, np.ndarray, tuple] | None:
    """The regular grid the GPU preview ray-marches: stored in a ``.ugc``, resampled from a mesh
    (in memory, or streamed from a ``.ugm``); a ``.ugn`` (MIR's face records) has none."""
    from viewer.preprocess import resample

    if scene.kind == "ugc":
        from viewer.io.ugc import read_preview

        got = read_preview(scene.path)
        return None if got is None else (got[0], got[1], tuple(got[2]))
    if scene.kind == "ugn":
        return None
    g = resample.resample_mesh(scene.mesh) if scene.mesh is not None else resample.resample_ugm(scene.path)
    return g.values, g.inside, g.bounds


def scalar_histogram(scene: Scene, bins: int = HIST_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Counts of the vertex scalar over the scalar range, streamed from the file when out of core."""
    lo, hi = scene.scalar_range
    edges = np.linspace(lo, hi if hi > lo else lo + 1, bins + 1)
    if scene.mesh is not None:
        return np.histogram(scene.mesh.scalar, edges)[0].astype(np.float64), edges
    if scene.kind in ("ugc", "ugn"):   # no vertex array to stream: the preview grid's values, if any
        if scene.preview is None:
            return np.zeros(bins), edges
        values, inside, _ = scene.preview
        return np.histogram(values[inside > 0], edges)[0].astype(np.float64), edges
    from viewer.io.ugm import UgmReader

    counts = np.zeros(bins)
    with UgmReader(scene.path) as r:
        for _, s in r.iter_points():
            counts += np.histogram(s, edges)[0]
    return counts, edges


def open_scene(input_path: str | None, memory: int = 64 << 20, demo_cells: int = 200_000) -> Scene:
    """Open ``input_path`` (any mesh the importers read), or the demo mesh when None."""
    if input_path is None:
        return _demo_scene(demo_cells)
    p = Path(input_path)
    from viewer.io import kind_of, load

    kind = kind_of(p)
    if kind == "ugc":   # metacells: rendered out of core, the mesh is never loaded
        from viewer.io.ugc import MetacellFile

        with MetacellFile(p) as f:
            m = f.meta
        return Scene(path=p, bounds=tuple(m["bounds"]), scalar_range=tuple(m["scalar_range"]),
                     n_points=int(m["n_vertices"]), n_cells=int(m["n_cells"]),
                     scalar_name=m.get("scalar_name", "scalar"), kind="ugc")
    if kind == "ugn":   # MIR's normalized faces: rendered with MIR
        from viewer.io.ugn import UgnReader

        with UgnReader(p) as r:
            m = r.meta
        return Scene(path=p, bounds=tuple(m["bounds"]), scalar_range=tuple(m["scalar_range"]),
                     n_points=int(m.get("n_points", 0) or 0), n_cells=int(r.n_cells),
                     scalar_name=m.get("scalar_name", "scalar"), kind="ugn")
    if kind == "ugm":
        from viewer.io.ugm import UgmReader

        with UgmReader(p) as ugm:
            meta, n_points, n_cells, name = ugm.meta, ugm.n_points, ugm.n_cells, ugm.scalar_name
        if not fits_in_core(n_points, n_cells, memory):
            return Scene(path=p, bounds=tuple(meta["bounds"]), scalar_range=tuple(meta["scalar_range"]),
                         n_points=n_points, n_cells=n_cells, scalar_name=name)
    mesh = load(p)
    return Scene.from_mesh(mesh, p)


def _demo_scene(cells: int) -> Scene:
    from viewer.io.ugm import UgmReader, write_ugm
    from viewer.preprocess.generate import demo_mesh

    path = cache_dir() / f"demo-{cells}.ugm"
    if path.exists():
        try:
            with UgmReader(path) as r:
                return Scene.from_mesh(r.read_mesh(), path)
        except Exception:  # a stale or damaged cache file: make it again
            path.unlink(missing_ok=True)
    mesh = demo_mesh(cells)
    write_ugm(path, mesh, source=f"ugview generate demo --cells {cells}")
    return Scene.from_mesh(mesh, path)
