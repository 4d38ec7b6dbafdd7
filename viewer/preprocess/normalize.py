"""Normalization: indexed mesh -> ``.ugn`` (paper, "Memory-insensitive rendering").

The paper sorts the cell file four times, once per vertex slot, each time
scanning the sorted cells in step with the vertex file to replace that slot's
index by the vertex's ``(x, y, z, s)``. We do the same work with two sorts of
the same size in total:

1. one record ``(vertex id, position = 4 * cell + slot)`` per cell corner
   (4t records) is sorted externally by vertex id (packed into one uint64
   ``vertex << b | position`` where both fit, :func:`corners_by_vertex`);
2. the sorted stream is scanned in step with the vertex file
   (:class:`~viewer.preprocess.source.SortedGather`), giving
   ``(position, x, y, z, s)``;
3. those are sorted externally by position, which restores cell order, and
   every four consecutive records are one 64-byte cell.

It is the same O(t log t), bounded-memory structure (sort by vertex, synchronous
scan, sort back), with fewer passes over the data than four slot-wise sorts
plus a final sort by cell id. The merge by vertex and the scan run on a worker
thread beside the runs by position and the writes: two cores.

Every other field and step of the mesh is stored beside the cells, the geometry
once (``.ugn`` version 2, :mod:`viewer.io.ugn`): 16 bytes a cell per field and
step, one array at a time, so memory holds one field of one step whatever their
number. Where a field of every vertex fits a quarter of the budget its values are
gathered straight through the cells (one scan of the cells per field and step);
otherwise the vertex-sorted corners of step 1, kept in a temporary file, are
scanned in step with the field, and the values sorted back to cell order.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from viewer.errors import FormatError, UgviewError
from viewer.io.ugn import UgnWriter
from viewer.model.mesh import TetMesh
from viewer.preprocess.extsort import (
    announce,
    background,
    external_sort,
    private_folder,
    work_folder,
)
from viewer.preprocess.extsort import source_name as _name
from viewer.preprocess.source import MeshSource, SortedGather, open_source
from viewer.progress import maybe_bar

CORNER = np.dtype([("vertex", "<i8"), ("position", "<u8")])
VALUE = np.dtype([("position", "<u8"), ("xyzs", "<f4", (4,))])
ONE_VALUE = np.dtype([("position", "<u8"), ("v", "<f4")])
DEFAULT_MEMORY = 64 << 20


def corner_records(src: MeshSource, chunk_cells: int) -> Iterator[np.ndarray]:
    for start, cells in src.iter_cells(chunk_cells):
        rec = np.empty(cells.size, CORNER)
        rec["vertex"] = cells.reshape(-1)
        rec["position"] = np.arange(4 * start, 4 * start + cells.size, dtype=np.uint64)
        yield rec


PACKED_BITS = 64  # corners sorted as packed uint64 where vertex and position bits fit this (tests: 0)


def corners_by_vertex(src: MeshSource, chunk_cells: int, memory: int, tmpdir: Path, progress: str | None = None,
                      out_records: int | None = None,
                      counted: Callable[[Iterator[np.ndarray]], Iterator[np.ndarray]] | None = None
                      ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Every cell corner as ``(vertex ids int64, positions = 4 * cell + slot uint64)``, sorted by
    vertex, stably (ties by position), in an external sort of ``memory``: where both fit 64 bits,
    as one packed uint64 ``vertex << b | position`` sorted as plain values (8 bytes a corner
    instead of a 16-byte record, no argsort or gather). The cells are read on a worker thread;
    ``counted`` wraps their stream (a progress bar)."""
    t, n = src.n_cells, src.n_points
    pb, vb = max(1, (4 * t - 1).bit_length()), max(1, (n - 1).bit_length())
    wrap = counted or (lambda it: it)
    if pb + vb > PACKED_BITS:
        sort = external_sort(background(wrap(corner_records(src, chunk_cells))), lambda r: r["vertex"], memory,
                             tmpdir, progress=progress, out_records=out_records)
        for c in sort:
            yield c["vertex"], c["position"]
        return
    shift, mask = np.uint64(pb), np.uint64((1 << pb) - 1)

    def packed() -> Iterator[np.ndarray]:
        for start, cells in src.iter_cells(chunk_cells):
            v = cells.reshape(-1).astype(np.uint64)
            np.left_shift(v, shift, out=v)
            v |= np.arange(4 * start, 4 * start + v.size, dtype=np.uint64)
            yield v

    for p in external_sort(background(wrap(packed())), None, memory, tmpdir, progress=progress,
                           out_records=out_records):
        yield (p >> shift).astype(np.int64), p & mask


def _vertex_values(corners: Iterator[tuple[np.ndarray, np.ndarray]], gather: SortedGather) -> Iterator[np.ndarray]:
    """The synchronous scan: sorted corners in, (position, x, y, z, s) out."""
    for vertex, position in corners:
        points, scalar = gather(vertex)
        rec = np.empty(len(vertex), VALUE)
        rec["position"] = position
        rec["xyzs"][:, :3] = points
        rec["xyzs"][:, 3] = scalar
        yield rec


def normalize(mesh: str | Path | TetMesh, out_path: str | Path, memory: int = DEFAULT_MEMORY,
              tmpdir: str | Path | None = None, progress: bool = True, field: str | None = None,
              step: int | None = None) -> int:
    """Write the normalized tetrahedron file of a mesh in about ``memory`` bytes.

    Parameters
    ----------
    mesh : ``.ugm`` path (read in chunks), any importable mesh path, or a TetMesh
    out_path : the ``.ugn`` to write (atomically)
    memory : budget in bytes for sort buffers and the vertex window
    tmpdir : folder for temporary sort runs (default: the output's folder)
    progress : show progress bars
    field, step : store only this field and/or this step (default: every field of every
        step, the mesh's default field at step 0 in ``cells``)

    Returns
    -------
    int
        Number of cells written.

    Examples
    --------
    >>> import tempfile, os
    >>> from viewer.preprocess.generate import cube_5tets
    >>> from viewer.io.ugn import UgnReader
    >>> p = os.path.join(tempfile.mkdtemp(), "cube.ugn")
    >>> normalize(cube_5tets(), p, progress=False)
    5
    >>> UgnReader(p).read(0, 1).shape
    (1, 4, 4)
    """
    out_path = Path(out_path)
    tmpdir = work_folder(out_path, tmpdir)
    with open_source(mesh) as src:
        names, steps, times, content_hash = _plan(src, field, step, mesh)
        plan = [(name, s) for s in steps for name in names]
        if progress:
            more = f", {len(names)} fields x {len(steps)} steps" if len(plan) > 1 else ""
            announce(f"building the normalized file of {_name(mesh)} ({src.n_cells:,} cells{more}) in {out_path}")
        sort_mem = max(1 << 16, memory // 3)  # two sorts run at once; a merge peaks near 1.5x its share
        chunk = max(1024, memory // 64 // 16)
        window = max(1024, memory // 20 // 16)
        first = plan[0]

        def fetch(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
            if first == (src.scalar_name, 0):
                return src.read_vertices(a, b)
            return src.read_vertices(a, b)[0], src.read_field(first[0], first[1], a, b)
        direct = 16 * src.n_points <= memory  # one field of every vertex in a quarter of the budget
        with private_folder(tmpdir, "norm") as work, \
                UgnWriter(out_path, names[0], content_hash, fields=names, times=times) as w:
            keep = work / "corners.bin" if len(plan) > 1 and not direct else None
            gather = SortedGather(fetch, src.n_points, window)
            corners = corners_by_vertex(src, chunk, sort_mem, tmpdir, "normalize: sort by vertex" if progress
                                        else None, out_records=chunk)  # (three queued: 4.7 MB of values)
            if keep is not None:
                corners = _kept(corners, keep)
            # the merge by vertex and the scan on a worker thread, the runs by position and the
            # writes on this one: two cores
            values = external_sort(background(_vertex_values(corners, gather)), lambda r: r["position"], sort_mem,
                                   tmpdir,
                                   progress="normalize: restore cell order" if progress else None,
                                   out_records=chunk * 4)
            n = _write_cells(values, w, src.n_cells, out_path, progress)
            with maybe_bar("normalize: fields and steps" if progress and len(plan) > 1 else None,
                           len(plan) - 1, unit="array") as pb:
                for name, s in plan[1:]:
                    w.begin_values(names.index(name), steps.index(s))
                    if keep is None:
                        _direct_values(src, name, s, w, chunk)
                    else:
                        _sorted_values(src, name, s, w, keep, chunk, window, sort_mem, tmpdir, out_path)
                    pb.update(1)
    return n


def _plan(src: MeshSource, field: str | None, step: int | None, mesh: object
          ) -> tuple[list[str], list[int], list[float], str | None]:
    """Fields, steps and times to store, and the source content hash to record."""
    import hashlib

    from viewer.io.selection import selection_error

    names, times = src.field_names, src.times
    n_steps = max(1, len(times))
    where = Path(mesh) if isinstance(mesh, (str, Path)) else "the mesh"
    err = selection_error(where, names, n_steps, bool(times), field, step)
    if err is not None:
        raise err
    if step is not None and not isinstance(step, int):
        raise UgviewError(f"step {step!r} is not a whole number")
    steps = list(range(n_steps)) if step is None else [int(step)]
    fields = names if field is None else [field]
    base = src.content_hash
    if base is None or (field is None and step is None):
        return fields, steps, (times if step is None else []), base
    if len(fields) == 1 and len(steps) == 1:  # as UgmReader names one field at one step
        h = f"{base}|field={fields[0]}|step={steps[0]}"
    else:
        h = f"{base}|fields={','.join(fields)}|steps={','.join(map(str, steps))}"
    return fields, steps, (times if step is None else []), hashlib.sha256(h.encode()).hexdigest()


def _kept(corners: Iterator[tuple[np.ndarray, np.ndarray]], path: Path) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Pass the vertex-sorted corners on, writing them to ``path`` for the other fields and steps."""
    with open(path, "wb") as f:
        for vertex, position in corners:
            rec = np.empty(len(vertex), CORNER)
            rec["vertex"], rec["position"] = vertex, position
            rec.tofile(f)
            yield vertex, position


def _read_kept(path: Path, chunk_records: int) -> Iterator[np.ndarray]:
    with open(path, "rb") as f:
        while True:
            rec = np.fromfile(f, CORNER, count=chunk_records)
            if not len(rec):
                return
            yield rec


def _direct_values(src: MeshSource, name: str, step: int, w: UgnWriter, chunk: int) -> None:
    """One field at one step gathered through the cells (the field of every vertex in memory)."""
    v = src.read_field(name, step, 0, src.n_points)
    for _, cells in src.iter_cells(chunk):
        w.append_values(v[cells])


def _sorted_values(src: MeshSource, name: str, step: int, w: UgnWriter, kept: Path, chunk: int, window: int,
                   sort_mem: int, tmpdir: Path, path: Path) -> None:
    """One field at one step by the kept vertex-sorted corners, a window of the field at a time."""
    gather = SortedGather(lambda a, b: (src.read_field(name, step, a, b),), src.n_points, window)

    def scan() -> Iterator[np.ndarray]:
        for rec in _read_kept(kept, chunk * 4):
            out = np.empty(len(rec), ONE_VALUE)
            out["position"] = rec["position"]
            out["v"] = gather(rec["vertex"])[0]
            yield out

    carry = np.empty(0, np.float32)
    written = 0
    for part in external_sort(scan(), lambda r: r["position"], sort_mem, tmpdir, out_records=chunk * 4):
        v = np.concatenate([carry, part["v"]]) if len(carry) else part["v"]
        whole = len(v) // 4 * 4
        if len(part) and part["position"][0] != 4 * written + len(carry):
            raise FormatError(path, "internal error: normalized values out of order")
        w.append_values(v[:whole].reshape(-1, 4))
        carry = v[whole:]
        written += whole // 4
    if len(carry) or written != src.n_cells:
        raise FormatError(path, f"internal error: {written} of {src.n_cells} cells' values normalized")


def _write_cells(values: Iterator[np.ndarray], w: UgnWriter, n_cells: int, path: Path, progress: bool) -> int:
    """Group every 4 consecutive position-sorted records into one cell; check nothing is lost."""
    carry = np.empty((0, 4), np.float32)
    written = 0
    with maybe_bar("normalize: write" if progress else None, n_cells, unit="cell") as pb:
        for chunk in values:
            xyzs = np.concatenate([carry, chunk["xyzs"]]) if len(carry) else chunk["xyzs"]
            whole = len(xyzs) // 4 * 4
            first = 4 * written
            if len(chunk) and (chunk["position"][0] != first + len(carry) or
                               chunk["position"][-1] != first + len(xyzs) - 1):
                raise FormatError(path, "internal error: normalized cells out of order")
            w.append(xyzs[:whole].reshape(-1, 4, 4))
            carry = xyzs[whole:]
            written += whole // 4
            pb.update(whole // 4)
    if len(carry) or written != n_cells:
        raise FormatError(path, f"internal error: {written} of {n_cells} cells normalized")
    return written
