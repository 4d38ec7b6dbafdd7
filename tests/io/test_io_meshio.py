"""Import through meshio: round trips of every supported writer, cell splits, data choice, bad files."""

from __future__ import annotations

import re
import sys
import tracemalloc
import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest

from viewer.errors import FormatError, UgviewError, UgviewWarning
from viewer.io import load
from viewer.io.meshio_import import split_cells
from viewer.io.plot3d import hex_tetrahedra


def tet_mesh() -> meshio.Mesh:
    """A 2 x 2 x 1 block of tetrahedra with a smooth point scalar and a vector."""
    i, j, k = np.meshgrid(np.arange(3.0), np.arange(3.0), np.arange(2.0), indexing="ij")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1) * [1.0, 0.5, 2.0]
    cells = hex_tetrahedra((3, 3, 2))
    return meshio.Mesh(pts, [("tetra", cells)],
                       point_data={"T": np.sin(pts[:, 0]) + pts[:, 2], "U": pts.copy()})


WRITERS = {
    "vtk-ascii": ("x.vtk", dict(file_format="vtk", binary=False)),
    "vtk-binary": ("x.vtk", dict(file_format="vtk", binary=True)),
    "vtu-ascii": ("x.vtu", dict(file_format="vtu", binary=False)),
    "vtu-base64": ("x.vtu", dict(file_format="vtu", binary=True, compression=None)),
    "vtu-zlib": ("x.vtu", dict(file_format="vtu", binary=True, compression="zlib")),
    "msh22-binary": ("x.msh", dict(file_format="gmsh22", binary=True)),
    "msh41-binary": ("x.msh", dict(file_format="gmsh", binary=True)),
}


def quiet_write(path: Path, mesh: meshio.Mesh, **kw: object) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.write(path, mesh, **kw)


def assert_same(mesh, ref: meshio.Mesh) -> None:
    np.testing.assert_allclose(mesh.points, ref.points, rtol=1e-6)
    np.testing.assert_array_equal(mesh.cells, ref.cells_dict["tetra"])
    np.testing.assert_allclose(mesh.scalar, ref.point_data["T"], rtol=1e-6)
    assert mesh.scalar_name == "T"


@pytest.mark.parametrize("name", list(WRITERS))
def test_round_trip(tmp_path, name):
    ref = tet_mesh()
    fname, kw = WRITERS[name]
    if fname.endswith(".msh"):
        ref.point_data = {"T": ref.point_data["T"]}
    quiet_write(tmp_path / fname, ref, **kw)
    if name == "vtu-zlib":
        assert b'compressor="vtkZLibDataCompressor"' in (tmp_path / fname).read_bytes()
    assert_same(load(tmp_path / fname, scalar="T"), ref)


def test_round_trip_vtu_appended_raw(tmp_path):
    vtk = pytest.importorskip("vtk")
    ref = tet_mesh()
    quiet_write(tmp_path / "a.vtu", ref, binary=False)
    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(tmp_path / "a.vtu"))
    reader.Update()
    writer = vtk.vtkXMLUnstructuredGridWriter()
    writer.SetInputData(reader.GetOutput())
    writer.SetFileName(str(tmp_path / "raw.vtu"))
    writer.SetDataModeToAppended()
    writer.EncodeAppendedDataOff()
    writer.SetCompressorTypeToNone()
    assert writer.Write() == 1
    raw = (tmp_path / "raw.vtu").read_bytes()
    assert b'format="appended"' in raw and b'encoding="raw"' in raw
    assert_same(load(tmp_path / "raw.vtu", scalar="T"), ref)


def test_first_point_array_by_default_and_vectors_as_magnitude(tmp_path):
    ref = tet_mesh()
    ref.point_data = {"U": ref.points.copy(), "T": ref.point_data["T"]}
    quiet_write(tmp_path / "v.vtu", ref)
    with pytest.warns(UgviewWarning, match="magnitude"):
        mesh = load(tmp_path / "v.vtu")
    assert mesh.scalar_name == "U"
    np.testing.assert_allclose(mesh.scalar, np.linalg.norm(ref.points, axis=1), rtol=1e-6)


def test_unknown_scalar_lists_what_exists(tmp_path):
    quiet_write(tmp_path / "a.vtu", tet_mesh())
    with pytest.raises(UgviewError, match=r"'P'.*T \(point\), U \(point\)"):
        load(tmp_path / "a.vtu", scalar="P")


def test_no_data_rejected(tmp_path):
    ref = tet_mesh()
    ref.point_data = {}
    quiet_write(tmp_path / "a.vtu", ref)
    with pytest.raises(UgviewError, match="no point or cell data"):
        load(tmp_path / "a.vtu")


def test_cell_data_averaged_to_points(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=np.float64)
    cells = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    if np.linalg.det(pts[cells[1, 1:]] - pts[cells[1, 0]]) < 0:
        cells[1] = cells[1][[0, 2, 1, 3]]
    m = meshio.Mesh(pts, [("tetra", cells)], cell_data={"p": [np.array([1.0, 3.0])]})
    quiet_write(tmp_path / "c.vtu", m)
    with pytest.warns(UgviewWarning, match="cell data; averaged"):
        mesh = load(tmp_path / "c.vtu")
    np.testing.assert_allclose(mesh.scalar, [1, 2, 2, 2, 3])


def test_quadratic_cells_use_corners_with_a_warning(tmp_path):
    ref = tet_mesh()
    tets = ref.cells_dict["tetra"]
    p = ref.points
    edges = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]  # VTK tetra10 mid-edge order
    mids = np.concatenate([(p[tets[:, a]] + p[tets[:, b]]) / 2 for a, b in edges])
    n, t = len(p), len(tets)
    mid_ids = n + np.arange(6 * t).reshape(6, t).T
    m = meshio.Mesh(np.concatenate([p, mids]), [("tetra10", np.hstack([tets, mid_ids]))],
                    point_data={"T": np.arange(n + 6 * t, dtype=np.float64)})
    quiet_write(tmp_path / "q.vtu", m)
    with pytest.warns(UgviewWarning, match="corner nodes"):
        mesh = load(tmp_path / "q.vtu")
    np.testing.assert_array_equal(mesh.cells, tets)


def test_no_volume_cells_rejected(tmp_path):
    m = meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))], point_data={"T": np.ones(3)})
    quiet_write(tmp_path / "s.vtu", m)
    with pytest.raises(UgviewError, match="no volume cells.*triangle"):
        load(tmp_path / "s.vtu")


# ------------------------------------------------------------------ mixed cells
def unit_box(dims: tuple[int, int, int], seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid points (randomly renumbered) and its hexahedra in VTK order."""
    ni, nj, nk = dims
    i, j, k = np.meshgrid(np.arange(ni), np.arange(nj), np.arange(nk), indexing="ij")
    ids = (i + ni * (j + nj * k)).ravel(order="F")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1).astype(np.float64)
    perm = np.random.default_rng(seed).permutation(len(pts))  # new id of every old vertex
    new_pts = np.empty_like(pts)
    new_pts[perm] = pts
    hi, hj, hk = (a[:-1, :-1, :-1].ravel() for a in (i, j, k))
    base = hi + ni * (hj + nj * hk)
    off = [0, 1, 1 + ni, ni, ni * nj, 1 + ni * nj, 1 + ni + ni * nj, ni + ni * nj]
    hexes = perm[base[:, None] + np.array(off)[None, :]]
    return new_pts, hexes, ids


def volumes(pts: np.ndarray, cells: np.ndarray) -> np.ndarray:
    a, b, c, d = (pts[cells[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6


def boundary_triangles(cells: np.ndarray) -> int:
    faces = np.sort(cells[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    counts = np.unique(faces, axis=0, return_counts=True)[1]
    assert counts.max() == 2, "a face is shared by more than two cells (overlap)"
    return int((counts == 1).sum())


@pytest.mark.parametrize("seed", range(4))
def test_hexahedra_split_conforming(seed):
    pts, hexes, _ = unit_box((4, 4, 4), seed)
    tets = split_cells("hexahedron", hexes)
    v = volumes(pts, tets)
    assert (v > 0).all() and v.sum() == pytest.approx(27)
    assert boundary_triangles(tets) == 2 * 6 * 9  # only the box's outer quads, none inside


def test_distorted_hexahedron_volume():
    m = np.array([[1.0, 0.3, 0.1], [0.2, 2.0, -0.4], [0.0, 0.5, 1.5]])
    ref = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1.]])
    for perm in (np.arange(8), np.array([5, 3, 7, 0, 6, 1, 2, 4])):
        ids = perm  # global ids of local corners: changes the split, not the volume
        pts = np.empty((8, 3))
        pts[ids] = ref @ m.T
        tets = split_cells("hexahedron", ids[None])
        assert len(tets) in (5, 6)
        v = volumes(pts, tets)
        assert (v > 0).all() and v.sum() == pytest.approx(abs(np.linalg.det(m)))


@pytest.mark.parametrize("seed", range(3))
def test_mixed_hex_wedge_pyramid_conform(tmp_path, seed):
    """Hexahedra, hexahedra cut into 2 wedges and hexahedra cut into 6 pyramids, side by side.

    One layer thick, so the wedges' triangles (which fix a diagonal of their hexahedron's top
    and bottom quads) lie on the boundary and the input itself conforms.
    """
    pts, hexes, _ = unit_box((4, 3, 2), seed)
    kind = np.arange(len(hexes)) % 3
    wedges = np.concatenate([hexes[kind == 1][:, [0, 1, 2, 4, 5, 6]], hexes[kind == 1][:, [0, 2, 3, 4, 6, 7]]])
    centre_hex = hexes[kind == 2]
    centres = pts[centre_hex].mean(axis=1)
    c_ids = len(pts) + np.arange(len(centre_hex))
    outward = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    quads = [q[::-1] for q in outward]  # a VTK pyramid's base faces its apex
    pyramids = np.concatenate([np.column_stack([centre_hex[:, list(q)], c_ids]) for q in quads])
    all_pts = np.concatenate([pts, centres])
    m = meshio.Mesh(all_pts, [("hexahedron", hexes[kind == 0]), ("wedge", wedges), ("pyramid", pyramids)],
                    point_data={"T": all_pts[:, 0]})
    quiet_write(tmp_path / "mixed.vtu", m)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # right-handed input: no re-orientation, nothing dropped
        mesh = load(tmp_path / "mixed.vtu")
    v = mesh.signed_volumes() / 6
    assert (v > 0).all() and v.sum() == pytest.approx(3 * 2 * 1)
    assert boundary_triangles(mesh.cells) == 2 * 2 * (3 * 2 + 3 * 1 + 2 * 1)
    for kind_name, cells, n in (("wedge", wedges, 3), ("pyramid", pyramids, 2)):
        tets = split_cells(kind_name, cells)
        assert len(tets) == n * len(cells)


# ------------------------------------------------------------------ bad files
def test_png_named_vtu_is_a_one_line_error(tmp_path):
    bad = tmp_path / "image.vtu"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    with pytest.raises(FormatError) as e:
        load(bad)
    assert "image.vtu" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("name,text", [
    ("big.vtk", "# vtk DataFile Version 4.2\nx\nBINARY\nDATASET UNSTRUCTURED_GRID\nPOINTS 1000000000 float\n"),
    ("big.vtu", '<VTKFile type="UnstructuredGrid" compressor="vtkZLibDataCompressor"><UnstructuredGrid>'
                '<Piece NumberOfPoints="1000000000" NumberOfCells="1">'),
    ("big.msh", "$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n1000000000\n"),
])
def test_header_claims_checked_before_allocating(tmp_path, name, text):
    path = tmp_path / name
    path.write_bytes(text.encode().ljust(100, b" ")[:max(100, len(text))])
    import meshio._helpers  # noqa: F401 - imported before measuring

    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match="claims 1,000,000,000"):
            load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20


def test_unknown_extension_and_missing_file(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(UgviewError, match="unknown file type"):
        load(tmp_path / "notes.txt")
    with pytest.raises(UgviewError, match="no such file"):
        load(tmp_path / "absent.vtu")
    with pytest.raises(UgviewError, match="directory"):
        load(tmp_path)


def test_gmsh_ascii_written_by_hand(tmp_path):
    """Gmsh 2.2 ASCII with node data (meshio 5.3's own ASCII writer breaks under NumPy 2)."""
    ref = tet_mesh()
    pts, tets, t = ref.points, ref.cells_dict["tetra"], ref.point_data["T"]
    lines = ["$MeshFormat", "2.2 0 8", "$EndMeshFormat", "$Nodes", str(len(pts))]
    lines += [f"{i + 1} {x!r} {y!r} {z!r}" for i, (x, y, z) in enumerate(pts.tolist())]
    lines += ["$EndNodes", "$Elements", str(len(tets))]
    lines += [f"{e + 1} 4 2 0 1 " + " ".join(str(v + 1) for v in c) for e, c in enumerate(tets.tolist())]
    lines += ["$EndElements", "$NodeData", "1", '"T"', "1", "0.0", "3", "0", "1", str(len(pts))]
    lines += [f"{i + 1} {v!r}" for i, v in enumerate(t.tolist())]
    lines += ["$EndNodeData"]
    (tmp_path / "h.msh").write_text("\n".join(lines) + "\n")
    assert_same(load(tmp_path / "h.msh"), ref)


@pytest.mark.parametrize("kind,n", [("hexahedron", 8), ("wedge", 6), ("pyramid", 5)])
def test_split_keeps_cell_order(kind, n):
    cells = np.array([np.random.default_rng(s).permutation(50)[:n] for s in range(40)])
    one_by_one = np.concatenate([split_cells(kind, c[None]) for c in cells])
    np.testing.assert_array_equal(split_cells(kind, cells), one_by_one)


# ---------------------------------------------------------------- files meshio refuses
WEDGE15_POINTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1],
                           [.5, 0, 0], [.5, .5, 0], [0, .5, 0], [.5, 0, 1], [.5, .5, 1], [0, .5, 1],
                           [0, 0, .5], [1, 0, .5], [0, 1, .5]], dtype=np.float64)


def _nums(a) -> str:
    return " ".join(repr(float(x)) if isinstance(x, float | np.floating) else str(x) for x in np.ravel(a))


def write_wedge15_vtu(path: Path) -> Path:
    """A valid ASCII .vtu of one quadratic wedge (VTK type 26) with a point field."""
    pts = WEDGE15_POINTS
    path.write_text(f"""<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">
<UnstructuredGrid><Piece NumberOfPoints="15" NumberOfCells="1">
<PointData><DataArray type="Float64" Name="temp" format="ascii">{_nums(pts[:, 0] + 2 * pts[:, 2])}</DataArray>
</PointData>
<Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">{_nums(pts)}</DataArray></Points>
<Cells><DataArray type="Int64" Name="connectivity" format="ascii">{_nums(np.arange(15))}</DataArray>
<DataArray type="Int64" Name="offsets" format="ascii">15</DataArray>
<DataArray type="UInt8" Name="types" format="ascii">26</DataArray></Cells>
</Piece></UnstructuredGrid></VTKFile>
""")
    return path


def write_idtype_vtk(path: Path) -> Path:
    """A valid legacy .vtk (5.1) of one linear wedge whose FIELD arrays are vtkIdType."""
    pts = WEDGE15_POINTS[:6]
    path.write_text(f"""# vtk DataFile Version 5.1
vtk output
ASCII
DATASET UNSTRUCTURED_GRID
FIELD FieldData 1
gid 1 1 vtkIdType
7
POINTS 6 double
{_nums(pts)}
CELLS 2 6
OFFSETS vtktypeint64
0 6
CONNECTIVITY vtktypeint64
0 1 2 3 4 5
CELL_TYPES 1
13

POINT_DATA 6
FIELD FieldData 2
temp 1 6 double
{_nums(pts[:, 0] + 2 * pts[:, 2])}
ids 1 6 vtkIdType
0 1 2 3 4 5
""")
    return path


def _without_vtk(monkeypatch):
    for name in [m for m in sys.modules if m == "vtk" or m.startswith(("vtk.", "vtkmodules"))]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "vtk", None)
    monkeypatch.setitem(sys.modules, "vtkmodules", None)


def test_wedge15_vtu_without_vtk_names_what_is_missing(tmp_path, monkeypatch):
    _without_vtk(monkeypatch)
    p = write_wedge15_vtu(tmp_path / "w.vtu")
    with pytest.raises(FormatError, match=re.escape(
            "quadratic wedges (wedge15) need the vtk extra: pip install 'ugview[vtk]'")):
        load(p)


def test_idtype_vtk_without_vtk_names_what_is_missing(tmp_path, monkeypatch):
    _without_vtk(monkeypatch)
    p = write_idtype_vtk(tmp_path / "ids.vtk")
    with pytest.raises(FormatError, match=re.escape(
            "data arrays of type vtkIdType need the vtk extra: pip install 'ugview[vtk]'")):
        load(p)


def test_meshio_failures_fall_back_to_vtk(tmp_path):
    pytest.importorskip("vtkmodules.vtkIOXML")
    p = write_wedge15_vtu(tmp_path / "w.vtu")
    with pytest.warns(UgviewWarning) as got:
        mesh = load(p)
    said = " | ".join(str(w.message) for w in got)
    assert "read with VTK's reader" in said and "quadratic cells (wedge15)" in said
    assert mesh.n_points == 15 and mesh.n_cells == 3  # the corners' wedge, in 3 tetrahedra
    np.testing.assert_allclose(mesh.signed_volumes().sum() / 6, 0.5)
    np.testing.assert_allclose(mesh.fields["temp"], WEDGE15_POINTS[:, 0] + 2 * WEDGE15_POINTS[:, 2])
    p = write_idtype_vtk(tmp_path / "ids.vtk")
    with pytest.warns(UgviewWarning, match="vtkIdType.*read with VTK's reader"):
        mesh = load(p, scalar="temp")
    assert mesh.n_cells == 3
    np.testing.assert_allclose(mesh.scalar, WEDGE15_POINTS[:6, 0] + 2 * WEDGE15_POINTS[:6, 2])


def test_garbage_vtk_is_still_refused_with_vtk_installed(tmp_path):
    pytest.importorskip("vtkmodules.vtkIOLegacy")
    p = tmp_path / "r.vtk"
    p.write_bytes(b"# vtk DataFile Version 4.2\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 3 float\n0 0")
    with pytest.raises(FormatError, match="cannot read as .vtk"):
        load(p)
