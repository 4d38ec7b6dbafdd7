"""Time series: ParaView ``.pvd`` collections, XDMF with time, numbered file sets.

Each becomes one :class:`~viewer.model.mesh.TetMesh` whose geometry is the
first step's and whose other steps are read one at a time, when asked for
(``mesh.step_fields(s)``), so ``ugview import`` writes any number of steps in
the memory of one. Every step must have the first step's vertex count and
every field of the first step (extra fields are ignored).

- ``.pvd``: ``<DataSet timestep=... file=...>`` entries in file order, read with
  the meshio path (:mod:`viewer.io.meshio_import`, VTK fallback included); a
  collection of several parts per step is refused.
- XDMF (``.xdmf``, ``.xmf``) with a ``CollectionType="Temporal"`` grid: through
  ``meshio.xdmf.TimeSeriesReader`` (one shared mesh, data per step).
- numbered file sets (``ugview import 'step_*.vtu' --series``, or
  :func:`expand_pattern`): the files a glob pattern matches, in the order of
  the last number in their names, which is also their time.
"""

from __future__ import annotations

import glob
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from viewer.errors import FormatError, UgviewError, UgviewWarning
from viewer.model.mesh import TetMesh

T = TypeVar("T")

SERIES_SUFFIXES = (".pvd",)
XDMF_SUFFIXES = (".xdmf", ".xmf")
HEAD_BYTES = 1 << 16
MAX_PVD_BYTES = 64 << 20


def is_series(path: Path) -> bool:
    """True for a ``.pvd`` or an XDMF file whose head declares a temporal collection."""
    suffix = path.suffix.lower()
    if suffix in SERIES_SUFFIXES:
        return True
    if suffix in XDMF_SUFFIXES:
        try:
            with open(path, "rb") as f:
                head = f.read(HEAD_BYTES).decode("latin-1")
        except OSError:
            return False
        return re.search(r'CollectionType\s*=\s*"Temporal"', head) is not None
    return False


def _number(name: str) -> float | None:
    found = re.findall(r"\d+(?:\.\d+)?", Path(name).stem)
    return float(found[-1]) if found else None


def expand_pattern(pattern: str) -> list[Path]:
    """The files a glob pattern matches, ordered by the last number in their names."""
    files = [Path(f) for f in glob.glob(pattern) if Path(f).is_file()]
    if not files:
        raise UgviewError(f"{pattern}: no file matches this pattern")
    return sorted(files, key=lambda p: (_number(p.name) is None, _number(p.name) or 0.0, p.name))


def _times_of(files: list[Path]) -> list[float]:
    nums = [_number(f.name) for f in files]
    if None in nums or len(set(nums)) != len(nums):
        return [float(k) for k in range(len(files))]
    return [float(n) for n in nums]  # type: ignore[arg-type]


# ---------------------------------------------------------------- one file a step
def _step_reader(files: list[Path], first: TetMesh, source: str) -> Callable[[int], Mapping]:
    """Fields of step ``s`` read from ``files[s]`` (its geometry checked against the first's)."""
    from viewer.io.meshio_import import CORNERS, all_fields, meshio_read

    names = list(first.fields)

    def read(step: int) -> dict[str, np.ndarray]:
        path = files[step]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UgviewWarning)  # the first step said them
            mesh = meshio_read(path)
            n = len(mesh.points)  # type: ignore[attr-defined]
            if n != first.n_points:
                raise UgviewError(f"{path}: step {step} of {source} has {n:,} vertices, the first "
                                  f"has {first.n_points:,}; the steps of a series share their geometry")
            blocks = [b for b, blk in enumerate(mesh.cells) if blk.type in CORNERS]  # type: ignore[attr-defined]
            got = all_fields(mesh, blocks, str(path), names[0])
        missing = [m for m in names if m not in got]
        if missing:
            raise UgviewError(f"{path}: step {step} of {source} has no field {missing[0]!r}, "
                              "which the first step has")
        return {m: got[m] for m in names}

    return read


def read_file_series(files: list[Path], scalar: str | None = None, times: list[float] | None = None,
                     source: str | None = None) -> TetMesh:
    """A series of mesh files (one step each); geometry and fields of the first read now."""
    from viewer.io.meshio_import import read_meshio

    if not files:
        raise UgviewError(f"{source}: the series has no files")
    for f in files:
        if not f.is_file():
            raise UgviewError(f"{f}: no such file (listed in {source or 'the series'})")
    source = source or str(files[0])
    first = read_meshio(files[0], scalar=scalar)
    times = times if times is not None else _times_of(files)
    if len(times) != len(files):
        raise UgviewError(f"{source}: {len(times)} times for {len(files)} files")
    if len(set(times)) != len(times):
        raise UgviewError(f"{source}: two steps have the same time")
    first.meta.update({"kind": "series", "files": [str(f) for f in files]})
    if len(files) == 1:
        return first
    first.times = list(times)
    first.step_fields_of = _step_reader(files, first, source)
    return first


# ---------------------------------------------------------------- .pvd
def read_pvd(path: Path, scalar: str | None = None) -> TetMesh:
    """A ParaView collection: its ``DataSet`` entries by ``timestep``."""
    try:
        size = path.stat().st_size
        if size > MAX_PVD_BYTES:
            raise FormatError(path, f"{size:,} bytes: too big for a .pvd collection")
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise FormatError(path, f"not a valid .pvd file ({e})") from None
    except OSError as e:
        raise FormatError(path, f"cannot read ({e.strerror})") from None
    if root.tag != "VTKFile" or root.get("type") != "Collection":
        raise FormatError(path, "not a ParaView collection (no <VTKFile type=\"Collection\">)")
    entries = root.findall("./Collection/DataSet")
    if not entries:
        raise FormatError(path, "the collection lists no DataSet")
    steps: dict[float, Path] = {}
    for k, entry in enumerate(entries):
        name = entry.get("file")
        if not name:
            raise FormatError(path, f"DataSet {k} has no file attribute")
        try:
            t = float(entry.get("timestep", k))
        except ValueError:
            raise FormatError(path, f"DataSet {k} has timestep {entry.get('timestep')!r}, not a number") from None
        if t in steps:
            raise UgviewError(f"{path}: several parts at timestep {t:g}; multi-part collections are "
                              "not supported (merge the parts into one file per step)")
        steps[t] = (path.parent / name)
    order = sorted(steps)
    return read_file_series([steps[t] for t in order], scalar, times=order, source=str(path))


# ---------------------------------------------------------------- XDMF
def read_xdmf_series(path: Path, scalar: str | None = None) -> TetMesh:
    """An XDMF temporal collection through ``meshio.xdmf.TimeSeriesReader``."""
    import contextlib
    import io
    from types import SimpleNamespace

    import meshio

    from viewer.io.meshio_import import CORNERS, all_fields, choose_scalar, to_tetrahedra

    def quiet(fn: Callable[..., T], *a: object) -> T:
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                return fn(*a)
        except ModuleNotFoundError as e:
            raise UgviewError(f"{path}: reading this XDMF file needs the Python package {e.name!r} "
                              f"(pip install {e.name})") from None
        except UgviewError:
            raise
        except Exception as e:  # noqa: BLE001 - meshio raises anything from a foreign file
            text = str(e).strip().splitlines()
            raise FormatError(path, f"cannot read as an XDMF time series ({text[0][:160] if text else type(e).__name__})") from None

    reader = quiet(meshio.xdmf.TimeSeriesReader, str(path))
    points, cells = quiet(reader.read_points_cells)
    n_steps = int(reader.num_steps)
    if n_steps == 0:
        raise FormatError(path, "the time series has no steps")

    def as_mesh(step: int) -> tuple[float, Any]:
        t, pd, cd = quiet(reader.read_data, step)
        return float(t), SimpleNamespace(points=points, cells=cells, point_data=pd, cell_data=cd)

    t0, mesh0 = as_mesh(0)
    source = str(path)
    tets, blocks = to_tetrahedra(mesh0, source)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UgviewWarning)
        name, values = choose_scalar(mesh0, scalar, blocks, source)
    fields = all_fields(mesh0, blocks, source, name)
    fields[name] = values
    names = list(fields)
    times = [t0] + [_xdmf_time(reader, s, path) for s in range(1, n_steps)]
    if len(set(times)) != len(times):
        raise FormatError(path, "two steps have the same time")
    order = sorted(range(n_steps), key=lambda s: times[s])
    vol_blocks = [b for b, blk in enumerate(cells) if blk.type in CORNERS]

    def step_fields_of(step: int) -> dict[str, np.ndarray]:
        _, mesh = as_mesh(order[step])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UgviewWarning)
            got = all_fields(mesh, vol_blocks, source, names[0])
        missing = [m for m in names if m not in got]
        if missing:
            raise UgviewError(f"{path}: step {step} has no field {missing[0]!r}, which the first has")
        return {m: got[m] for m in names}

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise FormatError(path, f"points of shape {pts.shape}, expected (n, 3)")
    first = fields if order[0] == 0 else step_fields_of(0)
    return TetMesh(pts, tets, first[name], name, {"kind": "xdmf"}, fields=first,
                   times=[times[s] for s in order] if n_steps > 1 else [],
                   step_fields_of=step_fields_of if n_steps > 1 else None)


def _xdmf_time(reader: Any, step: int, path: Path) -> float:  # a meshio TimeSeriesReader
    """A step's ``<Time Value=...>`` from the collection, without reading its data."""
    for c in list(reader.collection[step]):
        if c.tag == "Time":
            try:
                return float(c.attrib["Value"])
            except (KeyError, ValueError):
                break
    raise FormatError(path, f"step {step} has no <Time Value=...> number")


def read_series(path: str | Path, scalar: str | None = None, files: list | None = None) -> TetMesh:
    """Any time series: ``path`` a ``.pvd`` or XDMF file, or the first of ``files`` (a file set)."""
    path = Path(path)
    if files:
        listed = [Path(f) for f in files]
        return read_file_series(listed if listed[0] == path else [path, *listed], scalar)
    if path.suffix.lower() in SERIES_SUFFIXES:
        return read_pvd(path, scalar)
    return read_xdmf_series(path, scalar)
