"""The indexed mesh file ``.ugm`` (DESIGN.md section 3), a container of kind ``ugm``, version 1.

Arrays, in this order:

- ``points``  float32 (n, 3)
- ``scalar``  float32 (n,)
- ``cells``   int64 (t, 4) (int32 accepted on read)

Meta: ``scalar_name``, ``bounds`` [xmin, xmax, ymin, ymax, zmin, zmax],
``scalar_range`` [min, max], ``n_points``, ``n_cells``, ``source`` and
``content_hash``: the SHA-256 of the three arrays' stored bytes, in the
order above, computed while they are written. Later stages (normalization,
metacells) copy it so a derived file names the mesh it came from.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from viewer.errors import FormatError
from viewer.io.container import ContainerReader, ContainerWriter
from viewer.model.mesh import TetMesh

VERSION = 1
CHUNK_ROWS = 1 << 18


def _append_hashed(w: ContainerWriter, h: hashlib._Hash, name: str, arr: np.ndarray) -> None:
    w.begin_array(name, arr.dtype, arr.shape[1:])
    for i in range(0, arr.shape[0], CHUNK_ROWS):
        rows = np.ascontiguousarray(arr[i:i + CHUNK_ROWS])
        h.update(memoryview(rows.reshape(-1).view(np.uint8)))
        w.append(rows)
    w.end_array()


def write_ugm(path: str | Path, mesh: TetMesh, source: str = "") -> str:
    """Write ``mesh`` to ``path`` atomically; returns its content hash.

    Examples
    --------
    >>> import tempfile, os, numpy as np
    >>> p = os.path.join(tempfile.mkdtemp(), "one.ugm")
    >>> m = TetMesh(np.eye(4, 3, k=-1), [[0, 1, 2, 3]], [0, 1, 2, 3], "s")
    >>> h = write_ugm(p, m)
    >>> read_ugm(p).meta["content_hash"] == h
    True
    """
    h = hashlib.sha256()
    points = mesh.points.astype("<f4", copy=False)
    scalar = mesh.scalar.astype("<f4", copy=False)
    cells = mesh.cells.astype("<i8", copy=False)
    with ContainerWriter(path, "ugm", VERSION) as w:
        for name, arr in (("points", points), ("scalar", scalar), ("cells", cells)):
            _append_hashed(w, h, name, arr)
        w.meta.update({"scalar_name": mesh.scalar_name, "bounds": list(mesh.bounds),
                       "scalar_range": list(mesh.scalar_range), "n_points": mesh.n_points,
                       "n_cells": mesh.n_cells, "source": str(source), "content_hash": h.hexdigest()})
    return h.hexdigest()


class UgmReader:
    """Checked, chunked access to a ``.ugm`` file for out-of-core consumers.

    Opening checks the container (magic, version, sizes, directory CRC) and
    that the arrays have the shapes and dtypes above and agree with each other
    and with the meta. Block CRCs are checked as rows are read.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._r = ContainerReader(self.path, "ugm", versions=(VERSION,))
        try:
            self._check()
        except BaseException:
            self._r.close()
            raise

    def _fail(self, problem: str) -> FormatError:
        return FormatError(self.path, problem)

    def _check(self) -> None:
        arrays = self._r.arrays
        for name in ("points", "scalar", "cells"):
            if name not in arrays:
                raise self._fail(f"has no {name!r} array (corrupt or not a mesh)")
        want = {"points": ([np.dtype("<f4")], 2, 3), "scalar": ([np.dtype("<f4")], 1, None),
                "cells": ([np.dtype("<i8"), np.dtype("<i4")], 2, 4)}
        for name, (dtypes, ndim, tail) in want.items():
            a = arrays[name]
            if a["dtype"] not in dtypes or len(a["shape"]) != ndim or (tail and a["shape"][1] != tail):
                raise self._fail(f"array {name!r} is {a['dtype']} {a['shape']}, expected "
                                 f"{dtypes[0]} with {ndim} dimensions")
        n, t = self.n_points, self.n_cells
        if arrays["scalar"]["shape"][0] != n:
            raise self._fail(f"{arrays['scalar']['shape'][0]} scalar values for {n} points")
        meta = self._r.meta
        self._r.check_meta({"n_points": "int", "n_cells": "int", "scalar_name": "str", "source": "str",
                            "content_hash": "str", "bounds": "bounds", "scalar_range": "range"})
        if meta.get("n_points", n) != n or meta.get("n_cells", t) != t:
            raise self._fail("point or cell counts in the header disagree with the arrays")

    # ---------------------------------------------------------------- sizes
    @property
    def meta(self) -> dict:
        return self._r.meta

    @property
    def n_points(self) -> int:
        return self._r.rows("points")

    @property
    def n_cells(self) -> int:
        return self._r.rows("cells")

    @property
    def scalar_name(self) -> str:
        return str(self.meta.get("scalar_name", "scalar"))

    # ---------------------------------------------------------------- reads
    def read_points(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        return self._r.read_rows("points", start, self.n_points if stop is None else stop)

    def read_scalar(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        return self._r.read_rows("scalar", start, self.n_points if stop is None else stop)

    def read_cells(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        cells = self._r.read_rows("cells", start, self.n_cells if stop is None else stop)
        return cells.astype(np.int64, copy=False)

    def iter_cells(self, chunk_rows: int = CHUNK_ROWS) -> Iterator[np.ndarray]:
        """Cells in chunks of ``chunk_rows`` rows, int64."""
        for i in range(0, self.n_cells, max(1, chunk_rows)):
            yield self.read_cells(i, i + chunk_rows)

    def iter_points(self, chunk_rows: int = CHUNK_ROWS) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``(points, scalar)`` chunks of ``chunk_rows`` vertices."""
        for i in range(0, self.n_points, max(1, chunk_rows)):
            yield self.read_points(i, i + chunk_rows), self.read_scalar(i, i + chunk_rows)

    def read_mesh(self) -> TetMesh:
        """The whole mesh, with indices checked against the point count."""
        cells = self.read_cells()
        if cells.size and (int(cells.min()) < 0 or int(cells.max()) >= self.n_points):
            raise self._fail(f"cell indices {int(cells.min())}..{int(cells.max())} outside "
                             f"0..{self.n_points - 1} (corrupt file)")
        meta = {"kind": "ugm", "content_hash": self.meta.get("content_hash", ""),
                "source": self.meta.get("source", "")}
        return TetMesh(self.read_points(), cells, self.read_scalar(), self.scalar_name, meta)

    def verify(self) -> None:
        """Check every block's CRC (``ugview info`` does, so it answers "is this file whole?")."""
        self._r.verify()

    def close(self) -> None:
        self._r.close()

    def __enter__(self) -> UgmReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_ugm(path: str | Path) -> TetMesh:
    """Read a whole ``.ugm`` file (checked) into a :class:`TetMesh`."""
    with UgmReader(path) as r:
        return r.read_mesh()
