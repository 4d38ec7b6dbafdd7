"""Meshes read through meshio (.vtk, .vtu, .msh and the rest), split into tetrahedra.

Cells that are not tetrahedra are split so that neighbours agree on every
shared quadrilateral face (after Dompierre et al., "How to subdivide pyramids,
prisms and hexahedra into tetrahedra", 1999): **each quadrilateral face is cut
along the diagonal through its vertex of lowest global index.** Both cells that
share a face see the same four global indices, so they cut it the same way.

- pyramid: 2 tetrahedra, the base cut by that rule;
- wedge: 3, rotated so its lowest vertex is local 0 (its two quads through it are
  cut through it); the third quad's diagonal picks one of two splits;
- hexahedron: rotated so its lowest vertex is local 0. If none of the three
  faces at the opposite corner is cut through that corner, the 5-tetrahedron
  split fits; otherwise the hexahedron is cut into two wedges through a pair
  of parallel face diagonals and each wedge into 3: 6 tetrahedra.

Templates are built once per face-diagonal configuration on the VTK reference
cell and oriented there, so a right-handed cell gives right-handed tetrahedra;
applying them is a gather per configuration (at most 512 for hexahedra).
Quadratic cells keep their corner nodes (meshio lists them first).

Where meshio fails on a valid ``.vtk`` or ``.vtu`` (quadratic wedges, ``vtkIdType``
arrays), VTK's own readers are used when the optional ``vtk`` wheel is installed
(``pip install 'ugview[vtk]'``); without it the error names what meshio does not read.
"""

from __future__ import annotations

import itertools
import re
import warnings
from collections.abc import Callable, Sequence
from functools import cache, lru_cache
from pathlib import Path

import numpy as np

from viewer.errors import FormatError, UgviewError, UgviewWarning
from viewer.model.mesh import TetMesh

# corner count of every volume cell type meshio knows that we can split
CORNERS = {"tetra": ("tetra", 4), "tetra10": ("tetra", 4),
           "hexahedron": ("hexahedron", 8), "hexahedron20": ("hexahedron", 8),
           "hexahedron24": ("hexahedron", 8), "hexahedron27": ("hexahedron", 8),
           "wedge": ("wedge", 6), "wedge12": ("wedge", 6), "wedge15": ("wedge", 6),
           "wedge18": ("wedge", 6), "pyramid": ("pyramid", 5), "pyramid13": ("pyramid", 5),
           "pyramid14": ("pyramid", 5)}
REFERENCE = {  # VTK parametric coordinates (pyramid apex centred, for a well-shaped reference)
    "tetra": [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)],
    "hexahedron": [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
    "wedge": [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (0, 1, 1)],
    "pyramid": [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, 1)],
}
QUADS = {"hexahedron": [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)],
         "wedge": [(0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)],
         "pyramid": [(0, 1, 2, 3)],
         "tetra": []}


def _orient(kind: str, tets: Sequence[tuple[int, ...]]) -> np.ndarray:
    """Local tetrahedra reordered to positive volume on the reference cell."""
    ref = np.array(REFERENCE[kind], dtype=np.float64)
    t = np.array(tets, dtype=np.int64)
    a, b, c, d = (ref[t[:, k]] for k in range(4))
    v = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
    assert (np.abs(v) > 1e-9).all(), (kind, tets)
    t[v < 0] = t[v < 0][:, [0, 2, 1, 3]]
    return t


@lru_cache(maxsize=1)
def _hex_rotations() -> list[tuple[int, ...]]:
    """The 24 rotations of the reference cube as vertex permutations (new i = old p[i])."""
    ref = np.array(REFERENCE["hexahedron"], dtype=np.float64) - 0.5
    lookup = {tuple(r): i for i, r in enumerate(ref)}
    perms = []
    for axes in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), axes] = signs
            if np.linalg.det(m) > 0:
                perms.append(tuple(lookup[tuple(m @ r)] for r in ref))
    return perms


def _wedge_symmetries() -> list[tuple[int, ...]]:
    """The 6 symmetries of the reference wedge that map a triangle vertex to local 0."""
    out = []
    for m in range(3):
        bottom = [m, (m + 1) % 3, (m + 2) % 3]
        out.append(tuple(bottom + [b + 3 for b in bottom]))
        out.append(tuple([b + 3 for b in bottom] + bottom))
    return out


def _wedge_tets(w: tuple[int, ...], diagonals: set[frozenset[int]]) -> list[tuple[int, ...]]:
    """3 tetrahedra of a wedge ``w`` (local ids) whose vertex w[0] has the lowest index."""
    if frozenset((w[1], w[5])) in diagonals:
        return [(w[0], w[1], w[2], w[5]), (w[0], w[1], w[5], w[4]), (w[0], w[4], w[5], w[3])]
    return [(w[0], w[1], w[2], w[4]), (w[0], w[4], w[2], w[5]), (w[0], w[4], w[5], w[3])]


def _diagonals(kind: str, bits: int) -> set[frozenset[int]]:
    """The cut diagonal of every quad face, from the key's bits (bit f: diagonal q1-q3)."""
    out = set()
    for f, q in enumerate(QUADS[kind]):
        out.add(frozenset((q[1], q[3]) if (bits >> f) & 1 else (q[0], q[2])))
    return out


@cache
def _template(kind: str, key: int) -> np.ndarray:
    """Local tetrahedra for one configuration ``key = lowest_vertex * 2**faces + bits``."""
    nq = len(QUADS[kind])
    low, bits = key >> nq, key & ((1 << nq) - 1)
    diag = _diagonals(kind, bits)
    if kind == "tetra":
        return np.array([[0, 1, 2, 3]])
    if kind == "pyramid":
        tets = [(0, 1, 2, 4), (0, 2, 3, 4)] if bits == 0 else [(0, 1, 3, 4), (1, 2, 3, 4)]
        return _orient(kind, tets)
    if kind == "wedge":
        p = next(s for s in _wedge_symmetries() if s[0] == low)
        return _orient(kind, _wedge_tets(p, diag))
    rotations = [p for p in _hex_rotations() if p[0] == low]
    for p in rotations:  # a rotation whose top face is cut through the corner opposite `low`
        if frozenset((p[4], p[6])) in diag:
            return _orient(kind, _wedge_tets((p[0], p[1], p[2], p[4], p[5], p[6]), diag)
                           + _wedge_tets((p[0], p[2], p[3], p[4], p[6], p[7]), diag))
    p = rotations[0]  # no face at the far corner is cut through it: the 5-tetrahedron split
    return _orient(kind, [(p[0], p[2], p[5], p[7]), (p[1], p[0], p[2], p[5]), (p[3], p[0], p[2], p[7]),
                          (p[4], p[0], p[5], p[7]), (p[6], p[2], p[5], p[7])])


def split_cells(kind: str, cells: np.ndarray) -> np.ndarray:
    """Split linear ``kind`` cells (c, corners) of global indices into (t, 4) conforming tetrahedra.

    Examples
    --------
    >>> split_cells("hexahedron", np.arange(8)[None]).shape  # 5 or 6, by the face diagonals
    (6, 4)
    >>> split_cells("wedge", np.arange(6)[None]).shape
    (3, 4)
    """
    cells = np.asarray(cells, dtype=np.int64)
    if kind == "tetra" or len(cells) == 0:
        return cells.reshape(-1, 4)
    quads = np.array(QUADS[kind])
    key = np.argmin(cells, axis=1).astype(np.int64) << len(quads)
    for f, q in enumerate(quads):
        key |= (np.argmin(cells[:, q], axis=1) & 1).astype(np.int64) << f
    keys, group = np.unique(key, return_inverse=True)
    templates = [_template(kind, int(k)) for k in keys]
    per_cell = np.array([len(t) for t in templates])[group]
    start = np.concatenate([[0], np.cumsum(per_cell)[:-1]])  # keeps the cells' order
    out = np.empty((int(per_cell.sum()), 4), dtype=np.int64)
    order = np.argsort(group, kind="stable")
    bounds = np.searchsorted(group[order], np.arange(len(keys) + 1))
    for g, t in enumerate(templates):
        members = order[bounds[g]:bounds[g + 1]]
        rows = start[members][:, None] + np.arange(len(t))[None, :]
        out[rows.ravel()] = cells[members][:, t].reshape(-1, 4)
    return out


def to_tetrahedra(mesh: object, source: str) -> tuple[np.ndarray, list[int]]:
    """All volume cells as tetrahedra, and the block numbers of the volume blocks."""
    parts, blocks, quadratic, skipped = [], [], set(), set()
    for b, block in enumerate(mesh.cells):  # type: ignore[attr-defined]
        if block.type not in CORNERS:
            skipped.add(block.type)
            continue
        kind, n = CORNERS[block.type]
        if block.data.shape[1] > n:
            quadratic.add(block.type)
        parts.append(split_cells(kind, block.data[:, :n]))
        blocks.append(b)
    if not parts:
        found = ", ".join(sorted(skipped)) or "no cells at all"
        raise UgviewError(f"{source}: no volume cells (tetra, hexahedron, wedge, pyramid) to render; "
                          f"found {found}")
    if quadratic:
        warnings.warn(f"{source}: quadratic cells ({', '.join(sorted(quadratic))}) rendered as linear: "
                      "only their corner nodes are used", UgviewWarning, stacklevel=3)
    return np.concatenate(parts), blocks


def _magnitude(values: np.ndarray, name: str, source: str) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        return values
    flat = values.reshape(values.shape[0], -1)
    if flat.shape[1] == 1:
        return flat[:, 0]
    warnings.warn(f"{source}: {name!r} has {flat.shape[1]} components; using its magnitude",
                  UgviewWarning, stacklevel=4)
    return np.linalg.norm(flat, axis=1)


def _cell_to_points(mesh: object, name: str, blocks: list[int], source: str) -> np.ndarray:
    """Average a cell-data array over the volume cells around each vertex."""
    n = len(mesh.points)  # type: ignore[attr-defined]
    total, count = np.zeros(n), np.zeros(n)
    for b in blocks:
        block = mesh.cells[b]  # type: ignore[attr-defined]
        corners = block.data[:, :CORNERS[block.type][1]]
        vals = _magnitude(mesh.cell_data[name][b], name, source)  # type: ignore[attr-defined]
        total += np.bincount(corners.ravel(), np.repeat(vals, corners.shape[1]), minlength=n)
        count += np.bincount(corners.ravel(), minlength=n)
    warnings.warn(f"{source}: {name!r} is cell data; averaged to the vertices", UgviewWarning, stacklevel=3)
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def _usable(names: object) -> list[str]:
    return [k for k in names if not str(k).startswith("gmsh:")]  # type: ignore[attr-defined]


def choose_scalar(mesh: object, scalar: str | None, blocks: list[int], source: str) -> tuple[str, np.ndarray]:
    """The scalar by name (point data, else cell data averaged), or the first point-data array."""
    point_names = _usable(mesh.point_data)  # type: ignore[attr-defined]
    cell_names = _usable(mesh.cell_data)  # type: ignore[attr-defined]
    if scalar is None:
        if point_names:
            scalar = point_names[0]
        elif cell_names:
            scalar = cell_names[0]
        else:
            raise UgviewError(f"{source}: has no point or cell data to use as the scalar")
    if scalar in mesh.point_data:  # type: ignore[attr-defined]
        return scalar, _magnitude(mesh.point_data[scalar], scalar, source)  # type: ignore[attr-defined]
    if scalar in mesh.cell_data:  # type: ignore[attr-defined]
        return scalar, _cell_to_points(mesh, scalar, blocks, source)
    have = ", ".join([f"{n} (point)" for n in point_names] + [f"{n} (cell)" for n in cell_names]) or "none"
    raise UgviewError(f"{source}: no data array named {scalar!r}; available: {have}")


HEAD_BYTES = 1 << 16
ZLIB_MAX_RATIO = 1100  # deflate cannot expand data by more than about 1032:1


def _claims(path: Path, head: str) -> list[tuple[str, int, float]]:
    """``(what, count, fewest bytes each)`` that a file's header claims, read from its first 64 KiB."""
    ext = path.suffix.lower()
    out: list[tuple[str, int, float]] = []
    if ext == ".vtk":  # legacy: ASCII numbers take >= 2 bytes, binary floats 4
        for m in re.finditer(r"^POINTS\s+(\d+)", head, re.M):
            out.append(("points", int(m.group(1)), 6.0))
        for m in re.finditer(r"^CELLS\s+(\d+)\s+(\d+)", head, re.M):
            out.append(("cell entries", int(m.group(2)), 2.0))
    elif ext == ".vtu":
        squeeze = ZLIB_MAX_RATIO if "compressor=" in head else 1
        for m in re.finditer(r'NumberOfPoints="\s*(\d+)', head):
            out.append(("points", int(m.group(1)), 6.0 / squeeze))
        for m in re.finditer(r'NumberOfCells="\s*(\d+)', head):
            out.append(("cells", int(m.group(1)), 12.0 / squeeze))
    elif ext == ".msh":  # $Nodes: 2.2 gives the count, 4.x "blocks count min max"
        nodes = re.search(r"\$Nodes\s*\n\s*(\d+)(?:\s+(\d+))?", head)
        if nodes:
            out.append(("nodes", int(nodes.group(2) or nodes.group(1)), 6.0))
    return out


def check_claims(path: Path) -> None:
    """Reject a file whose header claims more data than the file can hold, before meshio allocates it."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(HEAD_BYTES).decode("latin-1")
    except OSError as e:
        raise FormatError(path, f"cannot read ({e.strerror})") from None
    for what, count, each in _claims(path, head):
        if count * each > size:
            raise FormatError(path, f"header claims {count:,} {what}, more than its {size:,} bytes "
                              "can hold (truncated or corrupt)")


VTK_EXTRA = "pip install 'ugview[vtk]'"
VTK_SUFFIXES = (".vtk", ".vtu")
_KINDS = {"tetra": "tetrahedra", "hexahedron": "hexahedra", "wedge": "wedges", "pyramid": "pyramids"}


def _unsupported(e: BaseException) -> str | None:
    """What a meshio failure says the file uses that meshio does not read, in words, or None."""
    if not isinstance(e, KeyError) or not e.args:
        return None
    key = str(e.args[0])
    if key in CORNERS and CORNERS[key][0] != key:  # a higher-order cell meshio names but cannot hold
        kind, corners = CORNERS[key]
        order = "quadratic" if key in ("tetra10", "pyramid13", "wedge15", "hexahedron20") else "higher-order"
        return f"{order} {_KINDS[kind]} ({key})"
    if key.lower() == "vtkidtype":
        return "data arrays of type vtkIdType"
    return None


def _vtk_modules() -> tuple[object, object, object] | None:
    """VTK's legacy and XML readers and its NumPy bridge, or None without the ``vtk`` wheel."""
    try:
        from vtkmodules import vtkCommonCore, vtkIOLegacy, vtkIOXML  # noqa: F401
        from vtkmodules.util import numpy_support
    except ImportError:
        return None
    return vtkIOLegacy, vtkIOXML, numpy_support


def _read_with_vtk(path: Path) -> object | None:
    """:func:`_vtk_read`, None where VTK fails in any way (a foreign file it half reads)."""
    try:
        return _vtk_read(path)
    except Exception:  # noqa: BLE001 - VTK's Python wrapping raises anything on a broken file
        return None


def _vtk_read(path: Path) -> object | None:
    """The file through VTK's own reader, as the meshio-like object the splitter takes (None when
    VTK cannot read it either). Cell blocks keep VTK's node order, which meshio shares."""
    from types import SimpleNamespace

    from meshio._vtk_common import vtk_to_meshio_type

    mods = _vtk_modules()
    if mods is None:
        return None
    legacy, xml, ns = mods
    from vtkmodules.vtkCommonCore import vtkObject

    vtkObject.GlobalWarningDisplayOff()  # VTK prints its errors itself; we say them in one line
    try:
        if path.suffix.lower() == ".vtu":
            reader = xml.vtkXMLUnstructuredGridReader()  # type: ignore[attr-defined]
        else:
            reader = legacy.vtkUnstructuredGridReader()  # type: ignore[attr-defined]
            reader.ReadAllScalarsOn()
            reader.ReadAllVectorsOn()
            reader.ReadAllFieldsOn()
        reader.SetFileName(str(path))
        reader.Update()
        if reader.GetErrorCode():
            return None
        ug = reader.GetOutput()
    finally:
        vtkObject.GlobalWarningDisplayOn()
    if ug is None or ug.GetNumberOfPoints() == 0 or ug.GetPoints() is None:
        return None
    points = ns.vtk_to_numpy(ug.GetPoints().GetData()).astype(np.float64)  # type: ignore[attr-defined]
    try:
        type_array = ug.GetCellTypes()  # VTK >= 9.6: the array
    except TypeError:  # VTK < 9.6: GetCellTypes(vtkCellTypes) fills an object; the array is this
        type_array = ug.GetCellTypesArray()
    types = ns.vtk_to_numpy(type_array).astype(np.int64)  # type: ignore[attr-defined]
    offsets = ns.vtk_to_numpy(ug.GetCells().GetOffsetsArray()).astype(np.int64)  # type: ignore[attr-defined]
    conn = ns.vtk_to_numpy(ug.GetCells().GetConnectivityArray()).astype(np.int64)  # type: ignore[attr-defined]
    cells, groups = [], []
    for t in np.unique(types):
        idx = np.flatnonzero(types == t)
        sizes = offsets[idx + 1] - offsets[idx]
        name = vtk_to_meshio_type.get(int(t), f"VTK cell type {int(t)}")
        for size in np.unique(sizes):  # polyhedra and the like can vary; volume cells do not
            sel = idx[sizes == size]
            data = conn[offsets[sel][:, None] + np.arange(size)[None, :]]
            cells.append(SimpleNamespace(type=name, data=data))
            groups.append(sel)

    def arrays(data: object, split: bool) -> dict:
        out = {}
        for a in range(data.GetNumberOfArrays()):  # type: ignore[attr-defined]
            arr = data.GetArray(a)  # type: ignore[attr-defined]
            if arr is None or not arr.GetName():
                continue
            values = ns.vtk_to_numpy(arr)  # type: ignore[attr-defined]
            out[arr.GetName()] = [values[g] for g in groups] if split else values
        return out

    return SimpleNamespace(points=points, cells=cells, point_data=arrays(ug.GetPointData(), False),
                           cell_data=arrays(ug.GetCellData(), True))


def meshio_read(path: Path) -> object:
    """Call meshio's reader for the extension directly: ``meshio.read`` prints and exits on failure.

    Where meshio fails on a ``.vtk`` or ``.vtu`` file, VTK's own reader is tried when the
    optional ``vtk`` wheel is installed; without it, a feature meshio does not read is named
    (``quadratic wedges (wedge15) need the vtk extra: pip install 'ugview[vtk]'``).
    """
    import contextlib
    import io

    from meshio._helpers import _filetypes_from_path, reader_map

    check_claims(path)
    problems, unsupported = [], None
    for filetype in _filetypes_from_path(path):
        said = io.StringIO()  # meshio prints its warnings (rich, to stderr): re-issue them as ours
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(said):
                mesh = reader_map[filetype](str(path))
        except ModuleNotFoundError as e:  # meshio reads some formats through optional packages
            raise UgviewError(f"{path}: reading {path.suffix} files needs the Python package "
                              f"{e.name!r} (pip install {e.name})") from None
        except Exception as e:  # noqa: BLE001 - meshio raises anything from a foreign file
            unsupported = unsupported or _unsupported(e)
            text = str(e).strip().splitlines()
            reason = text[0][:160] if text else type(e).__name__
            if not text or isinstance(e, (AssertionError, IndexError, KeyError, UnicodeDecodeError)):
                reason = f"not a valid {path.suffix} file, or truncated: {reason}"
            problems.append(reason)
            continue
        said_text = " ".join(said.getvalue().split())
        if said_text:
            warnings.warn(f"{path}: meshio says: {said_text.removeprefix('Warning: ')}", UgviewWarning,
                          stacklevel=3)
        return mesh
    if path.suffix.lower() in VTK_SUFFIXES:
        if _vtk_modules() is not None:
            mesh = _read_with_vtk(path)
            if mesh is not None:
                warnings.warn(f"{path}: meshio cannot read it ({unsupported or problems[0]}); read "
                              "with VTK's reader", UgviewWarning, stacklevel=3)
                return mesh
        elif unsupported:
            raise FormatError(path, f"{unsupported} need the vtk extra: {VTK_EXTRA}")
    if unsupported:
        raise FormatError(path, f"{unsupported} cannot be read (meshio does not read them, nor "
                          "VTK's reader this file)")
    raise FormatError(path, f"cannot read as {path.suffix or 'mesh'} ({'; '.join(problems)})")


def all_fields(mesh: object, blocks: list[int], source: str, first: str) -> dict[str, np.ndarray]:
    """Every point-data array (vectors by their magnitude) and every cell-data array averaged to
    the vertices (one warning naming them), ``first`` first; a point array wins a name clash."""
    out: dict[str, np.ndarray] = {}
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", UgviewWarning)
        for name in _usable(mesh.point_data):  # type: ignore[attr-defined]
            out[str(name)] = _magnitude(mesh.point_data[name], name, source)  # type: ignore[attr-defined]
        averaged = []
        for name in _usable(mesh.cell_data):  # type: ignore[attr-defined]
            if str(name) not in out:
                try:
                    out[str(name)] = _cell_to_points(mesh, name, blocks, source)
                except (IndexError, ValueError):  # cell data of other blocks' lengths: not ours
                    continue
                averaged.append(str(name))
    for w in said:  # vector magnitudes; the per-array "averaged" warnings become one
        if "is cell data" not in str(w.message):
            warnings.warn(w.message, UgviewWarning, stacklevel=3)
    if averaged:
        warnings.warn(f"{source}: {', '.join(repr(a) for a in averaged)} "
                      f"{'is' if len(averaged) == 1 else 'are'} cell data; averaged to the vertices",
                      UgviewWarning, stacklevel=3)
    return {first: out.pop(first), **out} if first in out else out


def read_meshio(path: str | Path, scalar: str | None = None) -> TetMesh:
    """Read any meshio format with volume cells into an (unvalidated) :class:`TetMesh` holding
    every point field (cell data averaged to the vertices); ``scalar`` is the default field."""
    path = Path(path)

    def fail(problem: str) -> None:
        raise FormatError(path, problem)

    return _tetmesh_of(meshio_read(path), scalar, str(path), path.suffix.lstrip(".") or "meshio", fail)


def from_meshio(mesh: object, scalar: str | None = None, source: str = "meshio.Mesh") -> TetMesh:
    """A ``meshio.Mesh`` in memory into an (unvalidated) :class:`TetMesh`, as :func:`read_meshio`
    reads a file: volume cells split into tetrahedra, every point field kept."""

    def fail(problem: str) -> None:
        raise UgviewError(f"{source}: {problem}")

    return _tetmesh_of(mesh, scalar, source, "meshio", fail)


def _tetmesh_of(mesh: object, scalar: str | None, source: str, kind: str,
                fail: Callable[[str], None]) -> TetMesh:
    cells, blocks = to_tetrahedra(mesh, source)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UgviewWarning)  # all_fields says them once
        name, values = choose_scalar(mesh, scalar, blocks, source)
    fields = all_fields(mesh, blocks, source, name)
    fields[name] = values
    points = np.asarray(mesh.points, dtype=np.float64)  # type: ignore[attr-defined]
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        fail(f"points of shape {points.shape}, expected (n, 3)")
    if points.shape[1] == 2:
        fail("points are 2-D; volume cells need 3-D coordinates")
    return TetMesh(points, cells, values, name, {"kind": kind}, fields=fields)
