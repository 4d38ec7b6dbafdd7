"""Chunked access to an indexed mesh for the out-of-core passes.

A ``.ugm`` file is read in chunks straight from its container (never whole,
never memory-mapped); any other input is imported with :func:`viewer.io.load`
and served from memory (imported formats are small: their readers hold them
whole anyway). :class:`SortedGather` is the "synchronous scan" of the paper:
it fetches vertex values for a stream of *nondecreasing* vertex ids while
holding only one window of the vertex file.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from viewer.errors import FormatError
from viewer.io.container import ContainerWriter
from viewer.model.mesh import TetMesh


class MeshSource:
    """An indexed mesh as chunks: cells in order, vertices by range."""

    n_points: int
    n_cells: int
    scalar_name: str
    content_hash: str | None
    path: Path | None

    def iter_cells(self, chunk_cells: int, first: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(first cell id, (k, 4) int64 cells)`` in cell order, from cell ``first`` on."""
        raise NotImplementedError

    def read_vertices(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(k, 3)`` float32 and scalar ``(k,)`` float32 of vertices ``[start, stop)``."""
        raise NotImplementedError

    @property
    def field_names(self) -> list[str]:
        """Every field, the default (``scalar_name``) first."""
        return [self.scalar_name]

    @property
    def times(self) -> list[float]:
        """The time of every step (``[]``: one step)."""
        return []

    def read_field(self, name: str, step: int, start: int, stop: int) -> np.ndarray:
        """Values ``(k,)`` float32 of field ``name`` at ``step`` of vertices ``[start, stop)``."""
        if (name, step) != (self.scalar_name, 0):
            raise IndexError(f"no field {name!r} at step {step}")
        return self.read_vertices(start, stop)[1]

    def close(self) -> None:
        pass

    def __enter__(self) -> MeshSource:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _check_cells(self, cells: np.ndarray) -> np.ndarray:
        if len(cells) and (int(cells.min()) < 0 or int(cells.max()) >= self.n_points):
            raise FormatError(self.path, "cell indices out of range (corrupt file)")
        return cells.astype(np.int64, copy=False)


class UgmSource(MeshSource):
    """Chunked reads of a ``.ugm`` indexed mesh (through :class:`viewer.io.ugm.UgmReader`)."""

    def __init__(self, path: str | Path) -> None:
        from viewer.io.ugm import UgmReader

        self.path = Path(path)
        self._r = UgmReader(self.path)
        self.n_points, self.n_cells = self._r.n_points, self._r.n_cells
        self.scalar_name = self._r.scalar_name
        self.content_hash = self._r.meta.get("content_hash")

    def iter_cells(self, chunk_cells: int, first: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        for start in range(first, self.n_cells, max(1, chunk_cells)):
            yield start, self._check_cells(self._r.read_cells(start, start + chunk_cells))

    def read_vertices(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        points, scalar = self._r.read_points(start, stop), self._r.read_scalar(start, stop)
        if not (np.isfinite(points).all() and np.isfinite(scalar).all()):  # a .ugm holds a validated mesh
            bad = int(np.count_nonzero(~(np.isfinite(points).all(axis=1) & np.isfinite(scalar))))
            raise FormatError(self.path, f"{bad:,} vertices in {start:,}..{stop - 1:,} have NaN or Inf "
                              "coordinates or scalars (corrupt file; re-import the source mesh)")
        return points, scalar

    @property
    def field_names(self) -> list[str]:
        return self._r.fields

    @property
    def times(self) -> list[float]:
        return self._r.times

    def read_field(self, name: str, step: int, start: int, stop: int) -> np.ndarray:
        values = self._r.read_values(name, step, start, stop)
        if not np.isfinite(values).all():
            raise FormatError(self.path, f"field {name!r} at step {step} has NaN or Inf in vertices "
                              f"{start:,}..{stop - 1:,} (corrupt file; re-import the source mesh)")
        return values

    def close(self) -> None:
        self._r.close()


class MemorySource(MeshSource):
    """A :class:`TetMesh` already in memory, served as chunks."""

    def __init__(self, mesh: TetMesh, path: Path | None = None) -> None:
        self.mesh, self.path = mesh, path
        self.n_points, self.n_cells = mesh.n_points, mesh.n_cells
        self.scalar_name = mesh.scalar_name
        self.content_hash = mesh.meta.get("content_hash")

    def iter_cells(self, chunk_cells: int, first: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        for start in range(first, self.n_cells, max(1, chunk_cells)):
            yield start, self._check_cells(self.mesh.cells[start:start + chunk_cells])

    def read_vertices(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        return self.mesh.points[start:stop], self.mesh.scalar[start:stop]

    @property
    def field_names(self) -> list[str]:
        """The mesh's fields; only its current step's when that is not step 0 (its scalar is the default)."""
        return self.mesh.field_names

    @property
    def times(self) -> list[float]:
        return list(self.mesh.times) if self.mesh.step == 0 else []

    def read_field(self, name: str, step: int, start: int, stop: int) -> np.ndarray:
        if step == 0 and name == self.scalar_name:
            return self.mesh.scalar[start:stop]
        step = self.mesh.step if not self.times else step
        if getattr(self, "_last", (None, None))[0] != step:  # one step's fields held (a series' file read once)
            self._last = (step, self.mesh.step_fields(step))
        return np.asarray(self._last[1][name], dtype=np.float32).reshape(-1)[start:stop]


def open_source(mesh: str | Path | TetMesh) -> MeshSource:
    """A chunked source for a ``.ugm`` path, any importable mesh path, or a :class:`TetMesh`."""
    if isinstance(mesh, TetMesh):
        return MemorySource(mesh)
    # the importers (PLOT3D, meshio) hold their mesh in memory anyway
    from viewer.io import kind_of, load

    path = Path(mesh)
    if kind_of(path) == "ugm":  # kind_of refuses missing files, folders and pipes first
        return UgmSource(path)

    return MemorySource(load(str(path)), path)


class SortedGather:
    """Fetch vertex values for nondecreasing vertex ids, one window of the vertex file at a time.

    Parameters
    ----------
    fetch : ``fetch(start, stop) -> (points, scalar)``, e.g. :meth:`MeshSource.read_vertices`
    n : number of vertices
    window : vertices held at once
    """

    def __init__(self, fetch: Callable[[int, int], tuple[np.ndarray, ...]], n: int, window: int) -> None:
        self.fetch, self.n, self.window = fetch, n, max(1, window)
        self.w0, self.w1 = 0, 0
        self.data: tuple[np.ndarray, ...] = ()

    def __call__(self, ids: np.ndarray) -> tuple[np.ndarray, ...]:
        """Values of vertices ``ids`` (sorted ascending) as arrays of ``len(ids)`` rows."""
        if len(ids) == 0:
            return self.fetch(0, 0)
        out: list[np.ndarray] | None = None
        i = 0
        while i < len(ids):
            if not (self.w0 <= ids[i] < self.w1):
                self.w0 = int(ids[i])
                self.w1 = min(self.n, self.w0 + self.window)
                self.data = self.fetch(self.w0, self.w1)
            j = int(np.searchsorted(ids, self.w1, side="left"))
            if out is None:
                out = [np.empty((len(ids), *d.shape[1:]), d.dtype) for d in self.data]
            for o, d in zip(out, self.data, strict=True):
                o[i:j] = d[ids[i:j] - self.w0]
            i = j
        assert out is not None
        return tuple(out)


class UgmStreamWriter:
    """Write a ``.ugm`` whose arrays arrive in order points, scalar, cells, hashing as it goes."""

    def __init__(self, path: str | Path, scalar_name: str, source: str) -> None:
        self._w = ContainerWriter(path, "ugm", 1)
        self._hash = hashlib.sha256()
        self._scalar_name, self._source = scalar_name, source
        self._lo, self._hi = np.full(3, np.inf), np.full(3, -np.inf)
        self._slo, self._shi = np.inf, -np.inf
        self.counts = {"points": 0, "scalar": 0, "cells": 0}

    def __enter__(self) -> UgmStreamWriter:
        self._w.__enter__()
        return self

    def begin(self, name: str) -> None:
        dtype, tail = {"points": (np.float32, (3,)), "scalar": (np.float32, ()), "cells": (np.int64, (4,))}[name]
        self._w.begin_array(name, dtype, tail)
        self._name = name

    def append(self, rows: np.ndarray) -> None:
        dtype = np.int64 if self._name == "cells" else np.float32
        rows = np.ascontiguousarray(rows, dtype=dtype)
        self._hash.update(rows.reshape(-1).view(np.uint8).data)
        if len(rows) and self._name == "points":
            self._lo, self._hi = np.minimum(self._lo, rows.min(0)), np.maximum(self._hi, rows.max(0))
        elif len(rows) and self._name == "scalar":
            self._slo, self._shi = min(self._slo, float(rows.min())), max(self._shi, float(rows.max()))
        self._w.append(rows)
        self.counts[self._name] += len(rows)

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:  # never swallows the exception
        if et is None:
            empty = self.counts["points"] == 0
            self._w.meta.update({
                "scalar_name": self._scalar_name,
                "bounds": [0.0] * 6 if empty else [float(v) for k in range(3) for v in (self._lo[k], self._hi[k])],
                "scalar_range": [0.0, 0.0] if empty else [self._slo, self._shi],
                "n_points": self.counts["points"], "n_cells": self.counts["cells"],
                "source": self._source, "content_hash": self._hash.hexdigest()})
        self._w.__exit__(et, ev, tb)


def write_ugm(mesh: TetMesh, path: str | Path, source: str = "generated") -> str:
    """Write a whole in-memory mesh as ``.ugm`` (:func:`viewer.io.ugm.write_ugm`); returns its content hash."""
    from viewer.io.ugm import write_ugm as _write

    return _write(path, mesh, source=source)
