"""PLOT3D "whole" binary grids (the NASA Blunt Fin and Combustion Chamber files).

Format (see ``../shared/data/README.md``): big-endian, single grid, no Fortran
record markers, no IBLANK. The XYZ file is 3 int32 dimensions then x, y and z
as float32 with i running fastest; the Q file is the same 3 dimensions, 4
float32 (Mach, alpha, Reynolds number, time) and 5 float32 fields: density,
x-, y-, z-momentum and stagnation energy. Every header claim is checked
against the file size before anything is allocated.

Every hexahedron is split into 5 tetrahedra. The split alternates with the
parity of ``i + j + k`` so that every quadrilateral face is cut along the
diagonal joining its two vertices of even global parity, the same one from
both sides: the tetrahedra conform.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from viewer.errors import FormatError, UgviewError
from viewer.model.mesh import TetMesh

GAMMA = 1.4
SCALARS = ("density", "pressure", "velocity_magnitude", "momentum_x", "momentum_y",
           "momentum_z", "energy")
_DIMS = np.dtype(">i4")
_F32 = np.dtype(">f4")
Q_HEADER_BYTES = 3 * 4 + 4 * 4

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


def read_dims(path: str | Path) -> tuple[int, int, int] | None:
    """The (idim, jdim, kdim) of a PLOT3D XYZ file, or None if ``path`` is not one.

    A file is taken for an XYZ grid when its three big-endian dimensions are
    positive and ``idim*jdim*kdim*12 + 12`` equals its size exactly.
    """
    claim = xyz_claim(path)
    if claim is None or claim[1] != claim[2]:
        return None
    return claim[0]


def _header_dims(path: str | Path) -> tuple[list[int], int] | None:
    """The three big-endian int32 at the start of ``path`` and the file size (None if unreadable)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError:
        return None
    if len(head) < 12:
        return None
    return [int(x) for x in np.frombuffer(head, dtype=_DIMS)], size


def xyz_claim(path: str | Path) -> tuple[tuple[int, int, int], int, int] | None:
    """``(dims, bytes the header claims, file size)`` when the file starts with 3 positive
    big-endian int32 (so a truncated grid can be told apart from a foreign file)."""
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


def read_xyz(path: str | Path) -> tuple[tuple[int, int, int], np.ndarray]:
    """Grid dimensions and the (n, 3) float32 points, i fastest then j then k."""
    dims = read_dims(path)
    if dims is None:
        raise FormatError(path, "not a PLOT3D whole-binary XYZ file (dimensions disagree with the file size)")
    n = dims[0] * dims[1] * dims[2]
    with open(path, "rb") as f:
        f.seek(12)
        raw = np.fromfile(f, dtype=_F32, count=3 * n)
    if raw.size != 3 * n:
        raise FormatError(path, f"truncated: expected {3 * n} coordinates, found {raw.size}")
    return dims, raw.reshape(3, n).T.astype(np.float32)


def read_q(path: str | Path, dims: tuple[int, int, int]) -> np.ndarray:
    """The (5, n) float32 Q fields; trailing bytes after them are ignored."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(Q_HEADER_BYTES)
            if len(head) < Q_HEADER_BYTES:
                raise FormatError(path, f"truncated: {size} bytes, shorter than a PLOT3D Q header")
            qdims = tuple(int(x) for x in np.frombuffer(head[:12], dtype=_DIMS))
            if qdims != tuple(dims):
                raise FormatError(path, f"Q dimensions {qdims} disagree with the grid's {tuple(dims)}")
            n = dims[0] * dims[1] * dims[2]
            need = Q_HEADER_BYTES + 5 * 4 * n
            if size < need:
                raise FormatError(path, f"truncated: the header claims {need} bytes, the file has {size}")
            raw = np.fromfile(f, dtype=_F32, count=5 * n)
    except OSError as e:
        raise FormatError(path, f"cannot read ({e.strerror})") from None
    return raw.reshape(5, n).astype(np.float32)


def derive_scalar(q: np.ndarray, name: str) -> np.ndarray:
    """One named scalar from the 5 Q fields (float64 arithmetic, float32 result)."""
    rho, mx, my, mz, energy = (q[k].astype(np.float64) for k in range(5))
    if name == "density":
        s = rho
    elif name == "energy":
        s = energy
    elif name.startswith("momentum_") and name[-1] in "xyz":
        s = {"x": mx, "y": my, "z": mz}[name[-1]]
    else:
        m2 = mx * mx + my * my + mz * mz
        with np.errstate(divide="ignore", invalid="ignore"):
            if name == "velocity_magnitude":
                s = np.sqrt(m2) / rho
            elif name == "pressure":
                if not np.any(energy):  # combq.bin carries an all-zero energy field
                    raise UgviewError("the Q file's stagnation energy is zero everywhere, so "
                                      "pressure cannot be derived; choose another scalar")
                s = (GAMMA - 1.0) * (energy - 0.5 * m2 / rho)
            else:
                raise UgviewError(f"unknown PLOT3D scalar {name!r} (choose one of {', '.join(SCALARS)})")
    return s.astype(np.float32)


def hex_tetrahedra(dims: tuple[int, int, int]) -> np.ndarray:
    """The (5*(I-1)*(J-1)*(K-1), 4) int64 tetrahedra of a structured grid, vectorized.

    Orientation follows the grid's own index handedness; :func:`read_plot3d`
    flips all of them at once if the grid is left-handed.
    """
    ni, nj, nk = dims
    if min(dims) < 2:
        return np.empty((0, 4), dtype=np.int64)
    i, j, k = np.meshgrid(np.arange(ni - 1), np.arange(nj - 1), np.arange(nk - 1), indexing="ij")
    i, j, k = (a.ravel(order="F") for a in (i, j, k))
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


def read_plot3d(xyz: str | Path, q: str | Path | None = None, scalar: str | None = None) -> TetMesh:
    """Read a PLOT3D XYZ + Q pair into an (unvalidated) :class:`TetMesh`.

    Parameters
    ----------
    xyz : the grid file.
    q : the solution file; found by name (``...xyz...`` -> ``...q...``) when None.
    scalar : one of :data:`SCALARS`; ``"density"`` when None.
    """
    name = scalar or "density"
    if name not in SCALARS:
        raise UgviewError(f"{xyz}: unknown PLOT3D scalar {name!r} (choose one of {', '.join(SCALARS)})")
    dims, points = read_xyz(xyz)
    qpath = Path(q) if q is not None else find_q_file(xyz)
    if qpath is None:
        raise UgviewError(f"{xyz}: no PLOT3D Q file found beside it (name it like the XYZ file "
                          "with 'xyz' replaced by 'q', or pass --q QFILE)")
    if qpath.is_dir():
        raise UgviewError(f"{qpath}: is a directory, not a PLOT3D Q file")
    if not qpath.is_file():
        raise UgviewError(f"{qpath}: no such file")
    fields = read_q(qpath, dims)
    cells = orient_to_majority(points, hex_tetrahedra(dims))
    meta = {"kind": "plot3d", "dims": list(dims), "q_file": str(qpath)}
    try:
        values = derive_scalar(fields, name)
    except UgviewError as e:
        raise UgviewError(f"{qpath}: {e}") from None
    return TetMesh(points, cells, values, name, meta)
