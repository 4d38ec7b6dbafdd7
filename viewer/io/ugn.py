"""Normalized tetrahedron file ``.ugn`` (paper, "Memory-insensitive rendering").

Container kind ``'ugn'``, version 1, one array ``"cells"``: float32 of shape
``(t, 4, 4)``, i.e. per cell its 4 vertices as ``(x, y, z, s)``, 64 bytes a
cell, no indices. Meta: ``n_cells``, ``bounds`` (VTK order), ``scalar_range``,
``scalar_name``, ``source_content_hash`` (the ``.ugm`` content hash of the
mesh it was made from, or None). The MIR renderer streams it in chunks.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError
from viewer.io.container import ContainerReader, ContainerWriter

KIND = "ugn"
VERSION = 1
CELL_SHAPE = (4, 4)
CELL_BYTES = 64


class UgnReader:
    """Checked, chunked reads of a ``.ugn`` file.

    Examples
    --------
    >>> import tempfile, os, numpy as np
    >>> p = os.path.join(tempfile.mkdtemp(), "one.ugn")
    >>> with UgnWriter(p, scalar_name="s") as w:
    ...     w.append(np.arange(16, dtype=np.float32).reshape(1, 4, 4))
    >>> r = UgnReader(p)
    >>> r.n_cells, next(r.iter_chunks(10)).shape
    (1, (1, 4, 4))
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._r = ContainerReader(self.path, KIND, versions=(VERSION,))
        try:
            self._check()
        except BaseException:
            self._r.close()
            raise
        self.meta: dict[str, Any] = self._r.meta

    def _check(self) -> None:
        info = self._r._info("cells")
        if info["dtype"] != np.dtype("<f4") or tuple(info["shape"][1:]) != CELL_SHAPE:
            raise FormatError(self.path, f"array 'cells' must be float32 rows of {CELL_SHAPE}")
        if self._r.meta.get("n_cells") != info["shape"][0]:
            raise FormatError(self.path, "header cell count disagrees with the data (corrupt file)")
        self._r.check_meta({"scalar_name": "str", "source_content_hash": "str?", "bounds": "bounds",
                            "scalar_range": "range"})

    def verify(self) -> None:
        """Check every block's CRC (streamed)."""
        self._r.verify()

    @property
    def n_cells(self) -> int:
        return self._r.rows("cells")

    def read(self, start: int, stop: int) -> np.ndarray:
        """Cells ``[start, stop)`` as float32 ``(k, 4, 4)``."""
        return self._r.read_rows("cells", start, stop)

    def iter_chunks(self, chunk_cells: int = 1 << 16) -> Iterator[np.ndarray]:
        """Yield consecutive ``(k, 4, 4)`` float32 chunks of at most ``chunk_cells`` cells."""
        for i in range(0, self.n_cells, max(1, chunk_cells)):
            yield self.read(i, i + chunk_cells)

    def close(self) -> None:
        self._r.close()

    def __enter__(self) -> UgnReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class UgnWriter:
    """Stream normalized cells into a new ``.ugn`` file (atomic; bounds and range are accumulated)."""

    def __init__(self, path: str | Path, scalar_name: str = "scalar", source_content_hash: str | None = None):
        self._w = ContainerWriter(path, KIND, VERSION)
        self._scalar_name, self._hash = scalar_name, source_content_hash
        self._n = 0
        self._lo = np.full(4, np.inf)
        self._hi = np.full(4, -np.inf)

    def __enter__(self) -> UgnWriter:
        self._w.__enter__()
        self._w.begin_array("cells", np.float32, CELL_SHAPE)
        return self

    def append(self, cells: np.ndarray) -> None:
        """Append ``(k, 4, 4)`` float32 cells."""
        cells = np.ascontiguousarray(cells, dtype=np.float32).reshape(-1, *CELL_SHAPE)
        if len(cells):
            flat = cells.reshape(-1, 4)
            self._lo = np.minimum(self._lo, flat.min(axis=0))
            self._hi = np.maximum(self._hi, flat.max(axis=0))
        self._w.append(cells)
        self._n += len(cells)

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:  # never swallows the exception
        if et is None:
            self._w.end_array()
            empty = self._n == 0
            self._w.meta.update({
                "n_cells": self._n,
                "bounds": [0.0] * 6 if empty else [float(v) for k in range(3) for v in (self._lo[k], self._hi[k])],
                "scalar_range": [0.0, 0.0] if empty else [float(self._lo[3]), float(self._hi[3])],
                "scalar_name": self._scalar_name,
                "source_content_hash": self._hash,
            })
        self._w.__exit__(et, ev, tb)


def describe(path: str | Path, verify: bool = True) -> dict[str, Any]:
    """Summary for ``ugview info``: from the header, and every block checked when ``verify``."""
    with UgnReader(path) as r:
        if verify:
            r.verify()
        m = r.meta
        return {"kind": KIND, "vertices": None, "cells": r.n_cells, "bounds": m.get("bounds"),
                "scalar": m.get("scalar_name"), "scalar_range": m.get("scalar_range"),
                "boundary_faces": None, "boundary_surfaces": None}
