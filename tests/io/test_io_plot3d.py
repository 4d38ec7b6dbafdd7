"""PLOT3D import: the NASA grids, the conforming 5-tetrahedron split, and bad files."""

from __future__ import annotations

import shutil
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest

from viewer.errors import FormatError, UgviewError, UgviewWarning
from viewer.io import load
from viewer.io.plot3d import find_q_file, hex_tetrahedra, read_plot3d, read_q

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BLUNTFIN = DATA / "bluntfinxyz.bin"
COMB = DATA / "combxyz.bin"
needs_data = pytest.mark.skipif(not (BLUNTFIN.exists() and COMB.exists()), reason="NASA grids missing")


def write_plot3d(folder: Path, dims: tuple[int, int, int], points: np.ndarray, q: np.ndarray,
                 stem: str = "grid") -> tuple[Path, Path]:
    """A whole-binary big-endian XYZ + Q pair."""
    xyz, qf = folder / f"{stem}xyz.bin", folder / f"{stem}q.bin"
    xyz.write_bytes(np.array(dims, ">i4").tobytes() + points.T.astype(">f4").tobytes())
    qf.write_bytes(np.array(dims, ">i4").tobytes() + np.array([0.5, 0, 1e6, 0], ">f4").tobytes()
                   + q.astype(">f4").tobytes())
    return xyz, qf


def box_grid(dims: tuple[int, int, int]) -> np.ndarray:
    i, j, k = np.meshgrid(*(np.arange(d, dtype=np.float64) for d in dims), indexing="ij")
    return np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1)


def face_counts(cells: np.ndarray) -> np.ndarray:
    faces = np.sort(cells[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    return np.unique(faces, axis=0, return_counts=True)[1]


@pytest.fixture(scope="module")
def bluntfin_raw():
    return read_plot3d(BLUNTFIN)


@pytest.fixture(scope="module")
def comb_raw():
    return read_plot3d(COMB)


@needs_data
def test_bluntfin_counts_raw_and_after_validation(bluntfin_raw):
    assert bluntfin_raw.n_points == 40_960
    assert bluntfin_raw.n_cells == 187_395 == 39 * 31 * 31 * 5
    with pytest.warns(UgviewWarning, match=r"dropped 77 zero-volume cells \(of 187,395\)"):
        mesh = load(BLUNTFIN)
    assert mesh.n_points == 40_960
    assert mesh.n_cells == 187_395 - 77
    assert mesh.meta["raw_cells"] == 187_395
    assert (mesh.signed_volumes() > 0).all()


@needs_data
def test_combustion_counts_and_reorientation(comb_raw):
    assert (comb_raw.n_points, comb_raw.n_cells) == (47_025, 215_040)
    assert int((comb_raw.signed_volumes() < 0).sum()) == 2
    with pytest.warns(UgviewWarning, match="re-oriented 2 inverted cells"):
        mesh = load(COMB)
    assert mesh.n_cells == 215_040
    assert (mesh.signed_volumes() > 0).all()


@needs_data
def test_density_ranges_match_the_data_readme(bluntfin_raw, comb_raw):
    assert bluntfin_raw.scalar_name == "density"
    np.testing.assert_allclose(bluntfin_raw.scalar_range, (0.1926, 4.9775), rtol=1e-4)
    np.testing.assert_allclose(comb_raw.scalar_range, (0.19781, 0.71042), rtol=1e-4)


@needs_data
@pytest.mark.parametrize("xyz", [BLUNTFIN, COMB], ids=["bluntfin", "comb"])
def test_derived_scalars(xyz):
    q = read_q(find_q_file(xyz), read_plot3d(xyz).meta["dims"])
    rho, m = q[0].astype(np.float64), q[1:4].astype(np.float64)
    speed = read_plot3d(xyz, scalar="velocity_magnitude").scalar
    assert (speed >= 0).all() and speed.max() > 0
    np.testing.assert_allclose(speed, np.linalg.norm(m, axis=0) / rho, rtol=1e-5)
    if not q[4].any():  # the Combustion Chamber's Q file has an all-zero energy field
        with pytest.raises(UgviewError, match="energy is zero"):
            read_plot3d(xyz, scalar="pressure")
    else:
        pressure = read_plot3d(xyz, scalar="pressure").scalar
        assert (pressure > 0).all()
        expect_p = 0.4 * (q[4] - 0.5 * (m * m).sum(axis=0) / rho)
        np.testing.assert_allclose(pressure, expect_p, rtol=1e-4)
    for k, axis in enumerate("xyz"):
        np.testing.assert_array_equal(read_plot3d(xyz, scalar=f"momentum_{axis}").scalar, q[1 + k])
    np.testing.assert_array_equal(read_plot3d(xyz, scalar="energy").scalar, q[4])


def test_five_tet_split_conforms_and_fills_the_box():
    dims = (4, 5, 3)
    cells = hex_tetrahedra(dims)
    pts = box_grid(dims)
    assert len(cells) == 5 * 3 * 4 * 2
    counts = face_counts(cells)
    assert counts.max() == 2  # no face is used by three cells
    quads = 2 * (3 * 4 + 3 * 2 + 4 * 2)  # boundary quads of the 3 x 4 x 2 block
    assert int((counts == 1).sum()) == 2 * quads  # each cut into 2 triangles, no cracks inside
    a, b, c, d = (pts[cells[:, k]] for k in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6
    assert (vol > 0).all()
    assert vol.sum() == pytest.approx(3 * 4 * 2)


@needs_data
def test_bluntfin_interior_faces_shared_by_two(bluntfin_raw):
    counts = face_counts(bluntfin_raw.cells)
    assert counts.max() == 2
    assert int((counts == 1).sum()) == 2 * 2 * (39 * 31 + 39 * 31 + 31 * 31)


def test_q_file_found_by_name(tmp_path):
    for stem, qname in (("bluntfinxyz.bin", "bluntfinq.bin"), ("combxyz.bin", "combq.bin")):
        (tmp_path / stem).write_bytes(b"")
        assert find_q_file(tmp_path / stem) is None
        (tmp_path / qname).write_bytes(b"")
        assert find_q_file(tmp_path / stem) == tmp_path / qname


def small_pair(tmp_path: Path, trailing: bytes = b"") -> tuple[Path, Path, np.ndarray]:
    dims = (3, 3, 2)
    pts = box_grid(dims) * [1.0, 2.0, 0.5]
    n = len(pts)
    q = np.stack([np.linspace(1, 2, n), np.ones(n), np.zeros(n), np.zeros(n), np.full(n, 10.0)])
    xyz, qf = write_plot3d(tmp_path, dims, pts, q)
    qf.write_bytes(qf.read_bytes() + trailing)
    return xyz, qf, q


def test_small_grid_through_load_and_trailing_bytes_ignored(tmp_path):
    xyz, qf, q = small_pair(tmp_path, trailing=b"\x01" * 484)
    mesh = load(xyz)
    assert mesh.n_cells == 5 * 2 * 2 * 1
    np.testing.assert_allclose(mesh.scalar, q[0], rtol=1e-6)
    assert mesh.bounds == pytest.approx((0, 2, 0, 4, 0, 0.5))
    other = tmp_path / "elsewhere.q"
    shutil.copy(qf, other)
    qf.unlink()
    with pytest.raises(UgviewError, match="--q"):
        load(xyz)
    assert load(xyz, q=other).n_cells == 20


def test_truncated_q_file_rejected(tmp_path):
    xyz, qf, _ = small_pair(tmp_path)
    qf.write_bytes(qf.read_bytes()[:-4])
    with pytest.raises(FormatError, match="truncated"):
        load(xyz)


def test_q_dims_disagree_with_grid(tmp_path):
    xyz, qf, _ = small_pair(tmp_path)
    raw = bytearray(qf.read_bytes())
    raw[0:4] = np.array([4], ">i4").tobytes()
    qf.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="disagree"):
        load(xyz)


def test_truncated_xyz_rejected(tmp_path):
    xyz, _, _ = small_pair(tmp_path)
    xyz.write_bytes(xyz.read_bytes()[:-12])
    with pytest.raises(FormatError, match="truncated"):
        load(xyz)


def test_unknown_scalar_lists_choices(tmp_path):
    xyz, _, _ = small_pair(tmp_path)
    with pytest.raises(UgviewError, match="velocity_magnitude"):
        load(xyz, scalar="vorticity")


def test_huge_header_claims_fail_without_allocating(tmp_path):
    xyz, qf, _ = small_pair(tmp_path)
    big = tmp_path / "hugexyz.bin"  # 100 bytes claiming a 1000^3 grid (12 GB)
    big.write_bytes(np.array([1000, 1000, 1000], ">i4").tobytes() + bytes(88))
    qbig = tmp_path / "hugeq.bin"  # a Q file whose dims match a grid but whose fields are missing
    qbig.write_bytes(qf.read_bytes()[:100])
    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match="claims"):
            load(big)
        with pytest.raises(FormatError, match="truncated"):
            load(xyz, q=qbig)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20


def test_q_file_given_as_grid_gets_a_hint(tmp_path):
    _, qf, _ = small_pair(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(UgviewError, match="Q"):
            load(qf)


# ---------------------------------------------------------------- every layout VTK auto-detects
def _record(payload: bytes, bo: str, records: bool) -> bytes:
    if not records:
        return payload
    mark = np.array([len(payload)], f"{bo}i4").tobytes()
    return mark + payload + mark


def write_layout(folder: Path, blocks: list[tuple[tuple[int, ...], np.ndarray, np.ndarray]], *,
                 bo: str = ">", records: bool = False, multigrid: bool = False, precision: int = 4,
                 iblank: list[np.ndarray] | None = None, stem: str = "g",
                 props: tuple[float, float, float, float] = (0.5, 0.1, 1e6, 2.0)) -> tuple[Path, Path]:
    """A PLOT3D grid + Q pair, ``blocks`` = [(dims, (n, 3) points, (5, n) q)], in any layout."""
    real, ints = f"{bo}f{precision}", f"{bo}i4"
    head = b""
    if multigrid:
        head += _record(np.array([len(blocks)], ints).tobytes(), bo, records)
    head += _record(np.array([b[0] for b in blocks], ints).tobytes(), bo, records)
    xyz, q = head, head
    for k, (_, pts, qv) in enumerate(blocks):
        payload = pts.T.astype(real).tobytes()
        if iblank is not None:
            payload += iblank[k].astype(ints).tobytes()
        xyz += _record(payload, bo, records)
        q += _record(np.array(props, real).tobytes(), bo, records)
        q += _record(qv.astype(real).tobytes(), bo, records)
    xf, qf = folder / f"{stem}xyz.bin", folder / f"{stem}q.bin"
    xf.write_bytes(xyz)
    qf.write_bytes(q)
    return xf, qf


def random_block(dims: tuple[int, int, int], seed: int, shift: float = 0.0):
    rng = np.random.default_rng(seed)
    n = int(np.prod(dims))
    pts = box_grid(dims) + rng.random((n, 3)) * 0.2 + [shift, 0, 0]
    q = np.vstack([1 + rng.random(n), rng.random((3, n)) - 0.5, 3 + rng.random(n)])
    return dims, pts, q


LAYOUTS = [dict(bo=bo, records=rec, multigrid=mg, precision=pr)
           for bo in (">", "<") for rec in (False, True) for mg in (False, True) for pr in (4, 8)]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda d: "{bo}{records}{multigrid}{precision}".format(**d)
                         .replace(">", "big-").replace("<", "little-").replace("True", "R").replace("False", "-"))
def test_every_layout_is_detected_and_read(tmp_path, layout):
    blocks = [random_block((3, 4, 2), 1)] + ([random_block((2, 3, 3), 2, shift=5.0)] if layout["multigrid"] else [])
    xyz, qf = write_layout(tmp_path, blocks, **layout)
    from viewer.io.plot3d import detect_grid

    found = detect_grid(xyz)
    assert (found.byteorder, found.records, found.multigrid, found.precision, found.iblank) == \
        (layout["bo"], layout["records"], layout["multigrid"], layout["precision"], False)
    mesh = read_plot3d(xyz)
    want_pts = np.concatenate([b[1] for b in blocks])
    np.testing.assert_allclose(mesh.points, want_pts, rtol=1e-6)
    np.testing.assert_allclose(mesh.fields["density"], np.concatenate([b[2][0] for b in blocks]), rtol=1e-6)
    np.testing.assert_allclose(mesh.fields["stagnation_energy"], np.concatenate([b[2][4] for b in blocks]),
                               rtol=1e-6)
    assert mesh.n_cells == sum(5 * (d[0] - 1) * (d[1] - 1) * (d[2] - 1) for d, _, _ in blocks)
    if layout["multigrid"]:  # blocks share no vertex: every cell lies in one block
        first = 3 * 4 * 2
        assert ((mesh.cells < first).all(axis=1) | (mesh.cells >= first).all(axis=1)).all()
    assert load(xyz).n_cells == mesh.n_cells


@pytest.mark.parametrize("records", [False, True])
def test_iblank_zero_blanks_and_minus_one_is_visible(tmp_path, records):
    dims = (3, 3, 3)
    _, pts, q = random_block(dims, 3)
    n = len(pts)
    ib = np.ones(n, np.int32)
    ib[0] = 0          # a corner: only the cells around it go
    ib[13] = -1        # the centre, an overset fringe point: visible
    xyz, _ = write_layout(tmp_path, [(dims, pts, q)], iblank=[ib], records=records, bo="<")
    all_cells = hex_tetrahedra(dims)
    touching = int(np.isin(all_cells, [0]).any(axis=1).sum())
    with pytest.warns(UgviewWarning, match=rf"dropped {touching:,} cells with a blanked vertex \(IBLANK 0\) "
                                           rf"\(of {len(all_cells)}\)"):
        mesh = read_plot3d(xyz)
    assert mesh.n_cells == len(all_cells) - touching
    assert not (mesh.cells == 0).any()
    assert (mesh.cells == 13).any()
    ib[:] = -1  # every point a fringe point: nothing is dropped
    xyz, _ = write_layout(tmp_path, [(dims, pts, q)], iblank=[ib], records=records, bo="<")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_plot3d(xyz).n_cells == len(all_cells)


def test_oxygen_post_sized_grid_with_iblank_imports(tmp_path):
    """NASA's Oxygen Post: 38x76x38, whole binary, big-endian, IBLANK (1,755,916 bytes)."""
    dims = (38, 76, 38)
    pts = box_grid(dims)
    n = len(pts)
    q = np.vstack([np.full(n, 1.0), np.full((3, n), 0.1), np.full(n, 2.5)])
    xyz, _ = write_layout(tmp_path, [(dims, pts, q)], iblank=[np.ones(n, np.int32)], stem="post")
    assert xyz.stat().st_size == 1_755_916
    mesh = load(xyz)
    assert mesh.n_points == n and mesh.n_cells == 5 * 37 * 75 * 37
    assert {"density", "pressure", "mach_number", "entropy"} <= set(mesh.fields)


def test_2d_grid_is_refused(tmp_path):
    dims = (4, 3)
    n = 12
    pts2 = np.random.default_rng(0).random((n, 2))
    xyz = tmp_path / "flatxyz.bin"
    xyz.write_bytes(np.array(dims, ">i4").tobytes() + pts2.T.astype(">f4").tobytes())
    with pytest.raises(UgviewError, match="2-D PLOT3D grid.*need 3-D grids"):
        load(xyz)


def test_fortran_record_marks_must_agree(tmp_path):
    xyz, _ = write_layout(tmp_path, [random_block((3, 3, 2), 4)], records=True)
    raw = bytearray(xyz.read_bytes())
    raw[20:24] = np.array([7], ">i4").tobytes()  # the first block's leading byte count
    xyz.write_bytes(bytes(raw))
    from viewer.io.plot3d import detect_grid

    assert detect_grid(xyz) is None


def test_q_time_series_of_one_grid(tmp_path):
    dims, pts, q = random_block((3, 3, 2), 5)
    xyz, q0 = write_layout(tmp_path, [(dims, pts, q)], props=(0.5, 0, 1e6, 0.0), stem="s")
    later = tmp_path / "later.q"
    later.write_bytes(write_layout(tmp_path, [(dims, pts, q * 2)], props=(0.5, 0, 1e6, 0.25),
                                   stem="t")[1].read_bytes())
    mesh = read_plot3d(xyz, q=[q0, later])
    assert mesh.times == [0.0, 0.25]
    np.testing.assert_allclose(mesh.step_fields(1)["density"], 2 * q[0], rtol=1e-6)
    np.testing.assert_allclose(mesh.select("momentum_x", 1).scalar, 2 * q[1], rtol=1e-6)


# VTK's names (vtkMultiBlockPLOT3DReader::AddFunction numbers) -> ours.
VTK_FUNCTIONS = {100: "density", 110: "pressure", 111: "pressure_coefficient", 112: "mach_number",
                 113: "sound_speed", 120: "temperature", 130: "enthalpy", 144: "kinetic_energy",
                 153: "velocity_magnitude", 163: "stagnation_energy", 170: "entropy", 184: "swirl",
                 200: "velocity", 201: "vorticity", 202: "momentum", 210: "pressure_gradient",
                 211: "vorticity_magnitude", 212: "strain_rate"}


@pytest.mark.parametrize("layout", [dict(bo=">", records=False, multigrid=False, precision=4),
                                    dict(bo="<", records=True, multigrid=True, precision=8)],
                         ids=["plain", "fortran-multigrid-double"])
def test_fields_equal_vtk_reader(tmp_path, layout):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    blocks = [random_block((4, 3, 3), 6)] + ([random_block((3, 3, 4), 7, 6.0)] if layout["multigrid"] else [])
    xyz, qf = write_layout(tmp_path, blocks, **layout)
    mesh = read_plot3d(xyz)
    r = vtk.vtkMultiBlockPLOT3DReader()
    r.SetXYZFileName(str(xyz))
    r.SetQFileName(str(qf))
    r.AutoDetectFormatOn()
    for number in VTK_FUNCTIONS:
        r.AddFunction(number)
    r.Update()
    out = r.GetOutput()
    assert out.GetNumberOfBlocks() == len(blocks)
    checked = 0
    for name in VTK_FUNCTIONS.values():
        parts = []
        for b in range(out.GetNumberOfBlocks()):
            pd = out.GetBlock(b).GetPointData()
            arrays = {pd.GetArrayName(a): pd.GetArray(a) for a in range(pd.GetNumberOfArrays())}
            vtk_name = next(k for k in arrays if k.lower().replace(" ", "") == name.replace("_", "")
                            or (name == "mach_number" and k == "MachNumber"))
            parts.append(vtk_to_numpy(arrays[vtk_name]).astype(np.float64))
        want = np.concatenate(parts)
        cols = [(name, want)] if want.ndim == 1 else [(f"{name}_{ax}", want[:, c]) for c, ax in enumerate("xyz")]
        for field_name, expect in cols:
            got = mesh.fields[field_name].astype(np.float64)
            scale = max(np.abs(expect).max(), 1e-30)
            assert np.abs(got - expect).max() <= 1e-5 * scale, field_name
            checked += 1
    assert checked == 28  # 13 scalars and 5 vectors
