"""PLOT3D grids and solutions, laid out as VTK's ``vtkMultiBlockPLOT3DReader`` auto-detects them.

Layouts (all detected from the file itself, as VTK's ``AutoDetectFormat`` does):

- **byte order** big or little endian; **precision** float32 or float64;
- **plain binary** (C-style) or **Fortran unformatted records** (every record
  framed by its byte count, a 4-byte integer, before and after);
- **single grid** (``idim jdim kdim``) or **multi-grid** (``nblocks``, then the
  dimensions of every block); every block's ``x``, ``y``, ``z`` arrays, i
  running fastest, then, **with IBLANK**, one int32 per point.

The grid's layout is the one among these whose header predicts the file's
size exactly (with records, whose byte counts also agree); the Q file is read
with the grid's byte order and record framing, its precision found the same
way (trailing bytes after the fields are ignored: ``bluntfinq.bin`` has 484).
A Q file holds, per block, 4 reals (free-stream Mach, angle of attack,
Reynolds number, time) and 5 fields: density, x-, y-, z-momentum, stagnation
energy. 2-D grids are refused.

IBLANK follows VTK: 0 blanks a point, any other value (1, the -1 of overset
fringe points, a donor block number) is visible. A cell with a blanked vertex
is dropped (counted in one warning).

Every hexahedron is split into 5 tetrahedra. The split alternates with the
parity of ``i + j + k`` so that every quadrilateral face is cut along the
diagonal joining its two vertices of even global parity, the same one from
both sides: the tetrahedra conform. Blocks are merged into one mesh without
sharing vertices (a block boundary is two coincident faces).

Fields (:data:`FIELDS`): the 5 Q variables and the functions VTK's reader
computes, with VTK's formulas and defaults (gamma = 1.4, R = 1, free-stream
density and speed of sound 1; a zero density or speed is taken as 1 where VTK
does). Gradients (vorticity, swirl, pressure gradient, strain rate) use VTK's
curvilinear metrics: central differences in (i, j, k), one-sided on the block
faces. Vector functions become ``_x``, ``_y``, ``_z`` components.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError, UgviewError, UgviewWarning
from viewer.model.mesh import TetMesh

GAMMA = 1.4
R_GAS = 1.0
RHO_INF = 1.0
C_INF = 1.0
Q_FIELDS = ("density", "momentum_x", "momentum_y", "momentum_z", "stagnation_energy")
DERIVED = ("pressure", "pressure_coefficient", "mach_number", "sound_speed", "temperature",
           "enthalpy", "internal_energy", "kinetic_energy", "velocity_magnitude", "entropy",
           "swirl", "vorticity_magnitude",
           "velocity_x", "velocity_y", "velocity_z", "vorticity_x", "vorticity_y", "vorticity_z",
           "pressure_gradient_x", "pressure_gradient_y", "pressure_gradient_z",
           "strain_rate_x", "strain_rate_y", "strain_rate_z")
FIELDS = Q_FIELDS + DERIVED
ALIASES = {"energy": "stagnation_energy", "mach": "mach_number"}
SCALARS = FIELDS  # the names ``--scalar`` accepts (plus :data:`ALIASES`)
# Fields that need the stagnation energy (meaningless where a Q file carries zeros there).
NEEDS_ENERGY = {"pressure", "pressure_coefficient", "mach_number", "sound_speed", "temperature",
                "enthalpy", "internal_energy", "entropy", "pressure_gradient_x",
                "pressure_gradient_y", "pressure_gradient_z"}
Q_HEADER_BYTES = 3 * 4 + 4 * 4  # a single-grid, plain, float32 Q file's header
MAX_BLOCKS = 1 << 20

# Local hex corners as (di, dj, dk) bits: corner c = di + 2*dj + 4*dk.
# Split A (hex parity even): the central tetrahedron joins the four corners of
# even local parity, and each odd corner is cut off with its three neighbours.
_SPLIT_A = np.array([[0, 3, 5, 6],   # central: (000) (110) (101) (011)
                     [1, 0, 3, 5],   # corner (100)
                     [2, 0, 6, 3],   # corner (010)
                     [4, 0, 5, 6],   # corner (001)
                     [7, 3, 6, 5]])  # corner (111)


def _right_handed(local: np.ndarray) -> np.ndarray:
    """Reorder each template tetrahedron so it has positive volume on the unit cube."""
    ref = np.array([[c & 1, (c >> 1) & 1, c >> 2] for c in range(8)], dtype=np.float64)
    a, b, c, d = (ref[local[:, m]] for m in range(4))
    neg = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    out = local.copy()
    out[neg] = out[neg][:, [0, 2, 1, 3]]
    return out


# Split B (hex parity odd) is split A mirrored in i: corner c -> c ^ 1, which
# makes the diagonals join the corners of odd local parity (= even global parity).
_SPLIT_A = _right_handed(_SPLIT_A)
_SPLIT_B = _right_handed(_SPLIT_A ^ 1)


# ---------------------------------------------------------------- layout detection
@dataclass(frozen=True)
class Layout:
    """How a PLOT3D file is laid out (what VTK's reader calls its format settings)."""

    byteorder: str            # ">" or "<"
    records: bool             # Fortran unformatted record markers
    multigrid: bool
    precision: int            # 4 or 8 bytes a real
    iblank: bool
    blocks: tuple[tuple[int, ...], ...]  # dimensions of every block
    data_offset: int          # first byte after the header (the first block's data or marker)

    @property
    def ndim(self) -> int:
        return len(self.blocks[0])

    def describe(self) -> str:
        return (f"{'big' if self.byteorder == '>' else 'little'}-endian, "
                f"{'Fortran records' if self.records else 'plain binary'}, "
                f"{'multi-grid (' + str(len(self.blocks)) + ' blocks)' if self.multigrid else 'single grid'}, "
                f"{'double' if self.precision == 8 else 'single'} precision"
                f"{', IBLANK' if self.iblank else ''}")


class _File:
    """Bounded reads of a file's header (never past its size)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.size = os.path.getsize(path)
        self.f = open(path, "rb")  # noqa: SIM115 - closed by the caller through close()

    def ints(self, offset: int, count: int, bo: str) -> np.ndarray | None:
        if count <= 0 or offset < 0 or offset + 4 * count > self.size:
            return None
        self.f.seek(offset)
        return np.frombuffer(self.f.read(4 * count), dtype=f"{bo}i4").astype(np.int64)

    def close(self) -> None:
        self.f.close()


def _header(fh: _File, bo: str, records: bool, multigrid: bool, ndim: int
            ) -> tuple[tuple[tuple[int, ...], ...], int] | None:
    """``(block dims, data offset)`` if the file's start parses as this header, else None."""
    pos = 0
    if multigrid:
        if records:
            m = fh.ints(0, 3, bo)
            if m is None or m[0] != 4 or m[2] != 4:
                return None
            nb, pos = int(m[1]), 12
        else:
            m = fh.ints(0, 1, bo)
            if m is None:
                return None
            nb, pos = int(m[0]), 4
        if not 0 < nb <= MAX_BLOCKS or nb * ndim * 4 > fh.size:
            return None
    else:
        nb = 1
    length = nb * ndim * 4
    if records:
        m = fh.ints(pos, 1, bo)
        if m is None or m[0] != length:
            return None
        pos += 4
    dims = fh.ints(pos, nb * ndim, bo)
    if dims is None or dims.min() <= 0:
        return None
    pos += length
    if records:
        m = fh.ints(pos, 1, bo)
        if m is None or m[0] != length:
            return None
        pos += 4
    return tuple(tuple(int(x) for x in d) for d in dims.reshape(nb, ndim)), pos


def _grid_layouts(path: str | Path, ndim: int) -> list[Layout]:
    """Every layout of ``ndim``-D grids whose header predicts the file's size exactly."""
    try:
        fh = _File(path)
    except OSError:
        return []
    found = []
    try:
        for bo in (">", "<"):
            for records in (False, True):
                for multigrid in (False, True):
                    head = _header(fh, bo, records, multigrid, ndim)
                    if head is None:
                        continue
                    blocks, pos = head
                    counts = [int(np.prod(d)) for d in blocks]
                    for precision in (4, 8):
                        for iblank in (False, True):
                            recs = [n * (ndim * precision + (4 if iblank else 0)) for n in counts]
                            total = pos + sum(recs) + (8 * len(recs) if records else 0)
                            if total != fh.size:
                                continue
                            if records:  # the first block's byte count must agree too
                                m = fh.ints(pos, 1, bo)
                                if m is None or m[0] != recs[0]:
                                    continue
                            found.append(Layout(bo, records, multigrid, precision, iblank, blocks, pos))
    finally:
        fh.close()
    return found


def detect_grid(path: str | Path) -> Layout | None:
    """The layout of a PLOT3D XYZ file (2-D grids included, so they can be refused), or None."""
    for ndim in (3, 2):
        found = _grid_layouts(path, ndim)
        if found:
            return found[0]
    return None


def read_dims(path: str | Path) -> tuple[int, ...] | None:
    """The dimensions of a PLOT3D grid's first block, or None if ``path`` is not a grid."""
    layout = detect_grid(path)
    return None if layout is None else layout.blocks[0]


def _header_dims(path: str | Path) -> tuple[list[int], int] | None:
    """The three int32 at the start of ``path`` (big-endian, else little) and the file size."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError:
        return None
    if len(head) < 12:
        return None
    for bo in (">", "<"):
        dims = [int(x) for x in np.frombuffer(head, dtype=f"{bo}i4")]
        if min(dims) > 0 and max(dims) < 1 << 24:
            return dims, size
    return [int(x) for x in np.frombuffer(head, dtype=">i4")], size


def xyz_claim(path: str | Path) -> tuple[tuple[int, int, int], int, int] | None:
    """``(dims, bytes a plain single-precision grid of them takes, file size)`` when the file
    starts with 3 positive int32 (so a truncated grid can be told apart from a foreign file)."""
    header = _header_dims(path)
    if header is None or min(header[0]) <= 0:
        return None
    dims, size = header
    return tuple(dims), dims[0] * dims[1] * dims[2] * 12 + 12, size  # type: ignore[return-value]


def looks_like_q(path: str | Path) -> bool:
    """True when ``path`` has a PLOT3D Q header that its size can hold (used to give a hint)."""
    header = _header_dims(path)
    if header is None:
        return False
    dims, size = header
    return min(dims) > 0 and Q_HEADER_BYTES + 20 * dims[0] * dims[1] * dims[2] <= size


def find_q_file(xyz: str | Path) -> Path | None:
    """The Q file that goes with an XYZ file by name: ``bluntfinxyz.bin`` -> ``bluntfinq.bin``."""
    xyz = Path(xyz)
    name = xyz.name
    pos = name.lower().rfind("xyz")
    if pos < 0:
        return None
    q = xyz.with_name(name[:pos] + name[pos:pos + 3].replace("xyz", "q").replace("XYZ", "Q")
                      + name[pos + 3:])
    return q if q.is_file() else None


# ---------------------------------------------------------------- reading
def _refuse_2d(path: str | Path, layout: Layout) -> None:
    if layout.ndim != 3:
        dims = " ".join("x".join(map(str, b)) for b in layout.blocks[:3])
        raise UgviewError(f"{path}: is a 2-D PLOT3D grid ({dims}); ugview renders volumes, "
                          "which need 3-D grids (idim jdim kdim)")


def read_grid(path: str | Path, layout: Layout | None = None
              ) -> tuple[Layout, list[np.ndarray], list[np.ndarray | None]]:
    """The layout, every block's (n, 3) float64 points (i fastest) and its IBLANK (or None)."""
    layout = layout or detect_grid(path)
    if layout is None:
        raise FormatError(path, "not a PLOT3D grid (no layout's header agrees with the file size)")
    _refuse_2d(path, layout)
    real = np.dtype(f"{layout.byteorder}f{layout.precision}")
    blank = np.dtype(f"{layout.byteorder}i4")
    points, iblanks = [], []
    try:
        with open(path, "rb") as f:
            f.seek(layout.data_offset)
            for dims in layout.blocks:
                n = int(np.prod(dims))
                if layout.records:
                    f.seek(4, os.SEEK_CUR)
                xyz = np.fromfile(f, dtype=real, count=3 * n)
                ib = np.fromfile(f, dtype=blank, count=n) if layout.iblank else None
                if xyz.size != 3 * n or (ib is not None and ib.size != n):
                    raise FormatError(path, f"truncated: expected {3 * n} coordinates")
                if layout.records:
                    f.seek(4, os.SEEK_CUR)
                points.append(xyz.reshape(3, n).T.astype(np.float64))
                iblanks.append(None if ib is None else ib.astype(np.int32))
    except OSError as e:
        raise FormatError(path, f"cannot read ({e.strerror})") from None
    return layout, points, iblanks


def read_xyz(path: str | Path) -> tuple[tuple[int, int, int], np.ndarray]:
    """A single-block grid's dimensions and (n, 3) float32 points, i fastest then j then k."""
    layout, points, _ = read_grid(path)
    return layout.blocks[0], points[0].astype(np.float32)  # type: ignore[return-value]


def _q_layout(fh: _File, grid: Layout, precision: int) -> tuple[int, bool] | None:
    """``(bytes the Q data needs, whether the Fortran byte counts agree)`` for a precision."""
    head = _header(fh, grid.byteorder, grid.records, grid.multigrid, 3)
    if head is None:
        return None
    blocks, pos = head
    if blocks != grid.blocks:
        return None
    need = pos
    for dims in blocks:
        n = int(np.prod(dims))
        need += 4 * precision + 5 * n * precision + (16 if grid.records else 0)
    if grid.records:
        m = fh.ints(pos, 1, grid.byteorder)
        if m is None or m[0] != 4 * precision:
            return None
    return need, True


def read_q_blocks(path: str | Path, grid: Layout, with_fields: bool = True
                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Every block's 4 reals (Mach, alpha, Re, time) and (5, n) float64 fields
    (no fields, and only the first block's reals, when ``with_fields`` is False)."""
    try:
        fh = _File(path)
    except OSError as e:
        raise FormatError(path, f"cannot read ({e.strerror})") from None
    try:
        head = _header(fh, grid.byteorder, grid.records, grid.multigrid, 3)
        if head is None:
            got = xyz_claim(path)
            if fh.size < Q_HEADER_BYTES:
                raise FormatError(path, f"truncated: {fh.size} bytes, shorter than a PLOT3D Q header")
            raise FormatError(path, "Q dimensions " + (str(got[0]) if got else "(unreadable)")
                              + f" disagree with the grid's ({grid.describe()}, "
                              + ", ".join(str(b) for b in grid.blocks[:4]) + ")")
        blocks, _ = head
        if blocks != grid.blocks:
            shown = blocks[0] if len(blocks) == 1 else blocks
            want = grid.blocks[0] if len(grid.blocks) == 1 else grid.blocks
            raise FormatError(path, f"Q dimensions {shown} disagree with the grid's {want}")
        options = []
        order = (grid.precision, 12 - grid.precision)
        for precision in order:
            fit = _q_layout(fh, grid, precision)
            if fit is not None:
                options.append((precision, fit[0]))
        exact = [o for o in options if o[1] == fh.size]
        fits = [o for o in options if o[1] <= fh.size]
        if not (exact or fits):
            need = min((o[1] for o in options), default=None)
            if need is None:
                raise FormatError(path, "truncated or not a Q file of this grid (record byte counts "
                                  "disagree)")
            raise FormatError(path, f"truncated: the header claims {need} bytes, the file has {fh.size}")
        precision = (exact or fits)[0][0]
    finally:
        fh.close()
    real = np.dtype(f"{grid.byteorder}f{precision}")
    props, fields = [], []
    with open(path, "rb") as f:
        f.seek(head[1])
        for dims in grid.blocks:
            n = int(np.prod(dims))
            if grid.records:
                f.seek(4, os.SEEK_CUR)
            props.append(np.fromfile(f, dtype=real, count=4).astype(np.float64))
            if not with_fields:
                break
            if grid.records:
                f.seek(8, os.SEEK_CUR)
            q = np.fromfile(f, dtype=real, count=5 * n)
            if q.size != 5 * n:
                raise FormatError(path, f"truncated: expected {5 * n} Q values")
            if grid.records:
                f.seek(4, os.SEEK_CUR)
            fields.append(q.reshape(5, n).astype(np.float64))
    return props, fields


def read_q(path: str | Path, dims: Sequence[int] | Layout) -> np.ndarray:
    """The (5, n) float32 Q fields of a single-block, plain, big-endian float32 grid (or of a
    given :class:`Layout`: all blocks concatenated)."""
    if not isinstance(dims, Layout):
        dims = Layout(">", False, False, 4, False, (tuple(int(d) for d in dims),), 12)
    _, fields = read_q_blocks(path, dims)
    return np.concatenate(fields, axis=1).astype(np.float32)


# ---------------------------------------------------------------- derived functions
def _need(metrics: np.ndarray | None) -> np.ndarray:
    assert metrics is not None, "the metrics are computed when a derivative field is asked for"
    return metrics


def _d_dxyz(f: np.ndarray, metrics: np.ndarray) -> np.ndarray:
    """(3, n) gradient of a (n,) function in x, y, z from its (i, j, k) differences."""
    return np.einsum("cdn,dn->cn", metrics, f)


def _index_differences(a: np.ndarray, dims: tuple[int, ...]) -> np.ndarray:
    """(3, n) differences of a (n,) function along i, j, k as VTK takes them: central inside,
    one-sided on the faces, (1 for the coordinate, 0 otherwise) along an axis of one point."""
    ni, nj, nk = dims
    grid = a.reshape(nk, nj, ni)
    out = []
    for axis in (2, 1, 0):
        if grid.shape[axis] == 1:
            out.append(np.zeros(grid.size))
        else:
            # one axis: one array (numpy's stubs type the result as a tuple of arrays)
            out.append(np.asarray(np.gradient(grid, axis=axis, edge_order=1)).reshape(-1))
    return np.stack(out)


def _metrics(points: np.ndarray, dims: tuple[int, ...]) -> np.ndarray:
    """(3 [x,y,z], 3 [xi,eta,zeta], n) inverse metrics d(xi, eta, zeta)/d(x, y, z), VTK's way."""
    d = np.stack([_index_differences(points[:, c], dims) for c in range(3)])  # (xyz, ijk, n)
    for axis in range(3):  # an axis of one point: VTK takes d(x_axis)/d(index) = 1
        if dims[axis] == 1:
            d[axis, axis] = 1.0
    (xxi, xeta, xzeta), (yxi, yeta, yzeta), (zxi, zeta, zzeta) = d
    aj = (xxi * yeta * zzeta + yxi * zeta * xzeta + zxi * xeta * yzeta
          - zxi * yeta * xzeta - yxi * xeta * zzeta - xxi * zeta * yzeta)
    with np.errstate(divide="ignore"):
        aj = np.where(aj != 0.0, 1.0 / np.where(aj != 0.0, aj, 1.0), 0.0)
    xix, xiy, xiz = aj * (yeta * zzeta - zeta * yzeta), -aj * (xeta * zzeta - zeta * xzeta), \
        aj * (xeta * yzeta - yeta * xzeta)
    etax, etay, etaz = -aj * (yxi * zzeta - zxi * yzeta), aj * (xxi * zzeta - zxi * xzeta), \
        -aj * (xxi * yzeta - yxi * xzeta)
    zetax, zetay, zetaz = aj * (yxi * zeta - zxi * yeta), -aj * (xxi * zeta - zxi * xeta), \
        aj * (xxi * yeta - yxi * xeta)
    return np.array([[xix, etax, zetax], [xiy, etay, zetay], [xiz, etaz, zetaz]])


def derive_block(q: np.ndarray, props: np.ndarray, points: np.ndarray, dims: tuple[int, ...],
                 names: Sequence[str]) -> dict[str, np.ndarray]:
    """The named fields (float64) of one block from its (5, n) Q variables, VTK's formulas."""
    rho, mx, my, mz, e = q
    d = np.where(rho != 0.0, rho, 1.0)
    rr = 1.0 / d
    u, v, w = mx * rr, my * rr, mz * rr
    v2 = u * u + v * v + w * w
    p = (GAMMA - 1.0) * (e - 0.5 * d * v2)
    out: dict[str, np.ndarray] = {}
    want = set(names)
    metrics: np.ndarray | None = None
    if want & {"swirl", "vorticity_magnitude", "vorticity_x", "vorticity_y", "vorticity_z",
               "pressure_gradient_x", "pressure_gradient_y", "pressure_gradient_z",
               "strain_rate_x", "strain_rate_y", "strain_rate_z"}:
        metrics = _metrics(points, dims)
    vort = None
    for name in names:
        if name in Q_FIELDS:
            s = q[Q_FIELDS.index(name)]
        elif name == "pressure":
            s = p
        elif name == "pressure_coefficient":
            s = (p - RHO_INF * C_INF * RHO_INF * C_INF / GAMMA) / (0.5 * props[0] * props[0])
        elif name in ("sound_speed", "mach_number"):
            c = np.sqrt(np.abs(GAMMA * p * rr))
            if name == "sound_speed":
                s = c
            else:
                with np.errstate(divide="ignore", invalid="ignore"):
                    s = np.sqrt(v2) / c
        elif name == "temperature":
            s = p * rr / R_GAS
        elif name == "enthalpy":
            s = GAMMA * (e * rr - 0.5 * v2)
        elif name == "internal_energy":
            s = e * rr - 0.5 * v2
        elif name == "kinetic_energy":
            s = 0.5 * v2
        elif name == "velocity_magnitude":
            s = np.sqrt(v2)
        elif name == "entropy":
            cv = R_GAS / (GAMMA - 1.0)
            p_inf = RHO_INF * C_INF * RHO_INF * C_INF / GAMMA
            with np.errstate(divide="ignore", invalid="ignore"):
                s = cv * np.log((p / p_inf) / np.power(d / RHO_INF, GAMMA))
        elif name.startswith("velocity_"):
            s = {"x": u, "y": v, "z": w}[name[-1]]
        elif name.startswith("strain_rate_"):
            axis = "xyz".index(name[-1])
            s = _d_dxyz(_index_differences((u, v, w)[axis], dims), _need(metrics))[axis]
        elif name.startswith("pressure_gradient_"):
            s = _d_dxyz(_index_differences(p, dims), _need(metrics))["xyz".index(name[-1])]
        elif name in ("swirl", "vorticity_magnitude") or name.startswith("vorticity_"):
            if vort is None:
                gu, gv, gw = (_d_dxyz(_index_differences(c, dims), _need(metrics)) for c in (u, v, w))
                vort = np.stack([gw[1] - gv[2], gu[2] - gw[0], gv[0] - gu[1]])
            if name == "vorticity_magnitude":
                s = np.sqrt((vort * vort).sum(axis=0))
            elif name == "swirl":
                s = (vort[0] * mx + vort[1] * my + vort[2] * mz) / np.where(v2 != 0.0, v2, 1.0)
            else:
                s = vort["xyz".index(name[-1])]
        else:
            raise UgviewError(f"unknown PLOT3D field {name!r} (choose one of {', '.join(FIELDS)})")
        out[name] = np.asarray(s, dtype=np.float64)
    assert not want - set(out)
    return out


def derive_scalar(q: np.ndarray, name: str) -> np.ndarray:
    """One named point-wise function of the 5 Q fields (float64 arithmetic, float32 result)."""
    name = ALIASES.get(name, name)
    if name in NEEDS_ENERGY and not np.any(q[4]):
        raise UgviewError("the Q file's stagnation energy is zero everywhere, so "
                          f"{name} cannot be derived; choose another scalar")
    n = q.shape[1]
    return derive_block(q.astype(np.float64), np.array([1.0, 0, 0, 0]), np.zeros((n, 3)), (n, 1, 1),
                        [name])[name].astype(np.float32)


# ---------------------------------------------------------------- the mesh
def hex_tetrahedra(dims: tuple[int, int, int]) -> np.ndarray:
    """The (5*(I-1)*(J-1)*(K-1), 4) int64 tetrahedra of a structured grid, vectorized.

    Orientation follows the grid's own index handedness; :func:`read_plot3d`
    flips all of them at once if the grid is left-handed.
    """
    ni, nj, nk = dims
    if min(dims) < 2:
        return np.empty((0, 4), dtype=np.int64)
    grid = np.meshgrid(np.arange(ni - 1), np.arange(nj - 1), np.arange(nk - 1), indexing="ij")
    i, j, k = (a.ravel(order="F") for a in grid)
    base = i + ni * (j + nj * k)
    offsets = np.array([(c & 1) + ni * ((c >> 1) & 1) + ni * nj * (c >> 2) for c in range(8)])
    corners = base[:, None] + offsets[None, :]          # (h, 8) global ids of the local corners
    odd = ((i + j + k) & 1).astype(bool)
    local = np.where(odd[:, None, None], _SPLIT_B[None], _SPLIT_A[None])  # (h, 5, 4)
    tets = np.take_along_axis(corners, local.reshape(len(base), 20), axis=1)
    return tets.reshape(-1, 4).astype(np.int64)


def orient_to_majority(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Flip every cell if most have negative volume (a left-handed grid), so that
    validation only reports the cells that are really inverted."""
    p = points.astype(np.float64)
    a, b, c, d = (p[cells[:, m]] for m in range(4))
    v = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
    if np.count_nonzero(v < 0) > np.count_nonzero(v > 0):
        cells = cells[:, [0, 2, 1, 3]]
    return np.ascontiguousarray(cells)


def _resolve_q(xyz: Path, q: str | Path | None) -> Path:
    qpath = Path(q) if q is not None else find_q_file(xyz)
    if qpath is None:
        raise UgviewError(f"{xyz}: no PLOT3D Q file found beside it (name it like the XYZ file "
                          "with 'xyz' replaced by 'q', or pass --q QFILE)")
    if qpath.is_dir():
        raise UgviewError(f"{qpath}: is a directory, not a PLOT3D Q file")
    if not qpath.is_file():
        raise UgviewError(f"{qpath}: no such file")
    return qpath


class _Solution:
    """The fields of one grid from any of its Q files (one Q file = one time step)."""

    def __init__(self, xyz: Path, layout: Layout, points: list[np.ndarray],
                 blanked: np.ndarray | None, scalar: str) -> None:
        self.xyz, self.layout, self.points, self.blanked, self.scalar = xyz, layout, points, blanked, scalar
        self.names: list[str] | None = None  # fixed by the first Q file read
        self.shown: dict[str, str] = {}  # a field asked for by an alias keeps that name

    def read(self, qpath: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """``(fields as float32, the first block's 4 reals)`` of one Q file."""
        props, qs = read_q_blocks(qpath, self.layout)
        if self.names is None:
            self.names = self._choose_names(qpath, qs)
        parts: dict[str, list[np.ndarray]] = {n: [] for n in self.names}
        for q, pr, pts, dims in zip(qs, props, self.points, self.layout.blocks, strict=True):
            for name, s in derive_block(q, pr, pts, dims, self.names).items():
                parts[name].append(s)
        fields = {}
        for name, blocks in parts.items():
            s = np.concatenate(blocks)
            if self.blanked is not None:  # blanked points belong to no cell: never NaN there
                s[self.blanked & ~np.isfinite(s)] = 0.0
            bad = int(np.count_nonzero(~np.isfinite(s)))
            if bad and name != self.scalar:
                warnings.warn(f"{qpath}: field {name!r} is NaN or Inf at {bad:,} points; left out",
                              UgviewWarning, stacklevel=4)
                continue
            fields[self.shown.get(name, name)] = s.astype(np.float32)
        return fields, props[0]

    def _choose_names(self, qpath: Path, qs: list[np.ndarray]) -> list[str]:
        names = list(FIELDS)
        if not any(np.any(q[4]) for q in qs):  # combq.bin carries an all-zero energy field
            if self.scalar in NEEDS_ENERGY:
                raise UgviewError(f"{qpath}: the Q file's stagnation energy is zero everywhere, so "
                                  f"{self.scalar} cannot be derived; choose another scalar")
            warnings.warn(f"{qpath}: the stagnation energy is zero everywhere; "
                          f"{', '.join(n for n in names if n in NEEDS_ENERGY)} are left out",
                          UgviewWarning, stacklevel=5)
            names = [n for n in names if n not in NEEDS_ENERGY]
        names.remove(self.scalar)
        return [self.scalar] + names


def read_plot3d(xyz: str | Path, q: str | Path | Sequence[str | Path] | None = None,
                scalar: str | None = None) -> TetMesh:
    """Read a PLOT3D grid and its Q file(s) into an (unvalidated) :class:`TetMesh`.

    Parameters
    ----------
    xyz : the grid file (any layout in the module docstring).
    q : the solution file; found by name (``...xyz...`` -> ``...q...``) when None. A list
        of Q files of the grid is a time series (one step each, times from their
        headers, read one at a time).
    scalar : the default field, one of :data:`FIELDS` (or ``energy``); ``"density"`` when None.
        Every other field is kept too (``mesh.fields``).
    """
    xyz = Path(xyz)
    name = ALIASES.get(scalar, scalar) if scalar else "density"
    if name not in FIELDS:
        raise UgviewError(f"{xyz}: unknown PLOT3D scalar {scalar!r} (choose one of {', '.join(FIELDS)})")
    layout, points, iblanks = read_grid(xyz)
    qpaths = [_resolve_q(xyz, q)] if q is None or isinstance(q, (str, Path)) else [_resolve_q(xyz, p) for p in q]
    if not qpaths:
        raise UgviewError(f"{xyz}: no Q files given")
    parts, offset, blanked, dropped, raw = [], 0, [], 0, 0
    for pts, ib, dims in zip(points, iblanks, layout.blocks, strict=True):
        cells = orient_to_majority(pts, hex_tetrahedra(dims))  # type: ignore[arg-type]
        raw += len(cells)
        if ib is not None:
            hidden = ib == 0
            keep = ~hidden[cells].any(axis=1)
            dropped += int(len(cells) - keep.sum())
            cells = cells[keep]
            blanked.append(hidden)
        parts.append(cells + offset)
        offset += len(pts)
    if dropped:
        warnings.warn(f"{xyz}: dropped {dropped:,} cells with a blanked vertex (IBLANK 0) "
                      f"(of {raw:,})", UgviewWarning, stacklevel=2)
    cells = np.concatenate(parts) if parts else np.empty((0, 4), np.int64)
    all_points = np.concatenate(points)
    solution = _Solution(xyz, layout, points, np.concatenate(blanked) if blanked else None, name)
    if scalar in ALIASES:  # ``--scalar energy`` gives a field named "energy", as it always did
        solution.shown[name] = scalar
    try:
        fields, props = solution.read(qpaths[0])
    except UgviewError as e:
        raise e if str(e).startswith(str(qpaths[0])) else UgviewError(f"{qpaths[0]}: {e}") from None
    meta: dict[str, Any] = {"kind": "plot3d", "layout": layout.describe(), "blocks": [list(b) for b in layout.blocks],
            "q_file": str(qpaths[0])}
    if len(layout.blocks) == 1:
        meta["dims"] = list(layout.blocks[0])
    times: list[float] = []
    step_fields_of = None
    if len(qpaths) > 1:
        times = [float(props[3])] + [float(_q_time(p, layout)) for p in qpaths[1:]]
        if len(set(times)) != len(times):  # the headers do not tell the steps apart: number them
            times = [float(k) for k in range(len(qpaths))]
        meta["q_files"] = [str(p) for p in qpaths]

        def step_fields_of(step: int) -> dict[str, np.ndarray]:
            got, _ = solution.read(qpaths[step])
            missing = [n for n in fields if n not in got]
            if missing:
                raise UgviewError(f"{qpaths[step]}: field {missing[0]!r} is NaN or Inf here, "
                                  "but not in the first Q file")
            return {n: got[n] for n in fields}
    name = solution.shown.get(name, name)
    return TetMesh(all_points, cells, fields[name], name, meta, fields=fields, times=times,
                   step_fields_of=step_fields_of)


def _q_time(path: Path, layout: Layout) -> float:
    props, _ = read_q_blocks(path, layout, with_fields=False)
    return float(props[0][3])
