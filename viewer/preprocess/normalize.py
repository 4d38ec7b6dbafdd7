"""Normalization: indexed mesh -> ``.ugn`` (paper, "Memory-insensitive rendering").

The paper sorts the cell file four times, once per vertex slot, each time
scanning the sorted cells in step with the vertex file to replace that slot's
index by the vertex's ``(x, y, z, s)``. We do the same work with two sorts of
the same size in total:

1. one record ``(vertex id, position = 4 * cell + slot)`` per cell corner
   (4t records) is sorted externally by vertex id;
2. the sorted stream is scanned in step with the vertex file
   (:class:`~viewer.preprocess.source.SortedGather`), giving
   ``(position, x, y, z, s)``;
3. those are sorted externally by position, which restores cell order, and
   every four consecutive records are one 64-byte cell.

It is the same O(t log t), bounded-memory structure (sort by vertex, synchronous
scan, sort back), with fewer passes over the data than four slot-wise sorts
plus a final sort by cell id.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from viewer.errors import FormatError
from viewer.io.ugn import UgnWriter
from viewer.model.mesh import TetMesh
from viewer.preprocess.extsort import announce, external_sort, work_folder
from viewer.preprocess.extsort import source_name as _name
from viewer.preprocess.source import MeshSource, SortedGather, open_source
from viewer.progress import maybe_bar

CORNER = np.dtype([("vertex", "<i8"), ("position", "<u8")])
VALUE = np.dtype([("position", "<u8"), ("xyzs", "<f4", (4,))])
DEFAULT_MEMORY = 64 << 20


def corner_records(src: MeshSource, chunk_cells: int) -> Iterator[np.ndarray]:
    for start, cells in src.iter_cells(chunk_cells):
        rec = np.empty(cells.size, CORNER)
        rec["vertex"] = cells.reshape(-1)
        rec["position"] = np.arange(4 * start, 4 * start + cells.size, dtype=np.uint64)
        yield rec


def _vertex_values(corners: Iterator[np.ndarray], gather: SortedGather) -> Iterator[np.ndarray]:
    """The synchronous scan: sorted corners in, (position, x, y, z, s) out."""
    for chunk in corners:
        points, scalar = gather(chunk["vertex"])
        rec = np.empty(len(chunk), VALUE)
        rec["position"] = chunk["position"]
        rec["xyzs"][:, :3] = points
        rec["xyzs"][:, 3] = scalar
        yield rec


def normalize(mesh: str | Path | TetMesh, out_path: str | Path, memory: int = DEFAULT_MEMORY,
              tmpdir: str | Path | None = None, progress: bool = True) -> int:
    """Write the normalized tetrahedron file of a mesh in about ``memory`` bytes.

    Parameters
    ----------
    mesh : ``.ugm`` path (read in chunks), any importable mesh path, or a TetMesh
    out_path : the ``.ugn`` to write (atomically)
    memory : budget in bytes for sort buffers and the vertex window
    tmpdir : folder for temporary sort runs (default: the output's folder)
    progress : show progress bars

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
        if progress:
            announce(f"building the normalized file of {_name(mesh)} ({src.n_cells:,} cells) in {out_path}")
        sort_mem = max(1 << 16, memory // 3)  # two sorts run at once; a merge peaks near 1.5x its share
        chunk = max(1024, memory // 64 // 16)
        gather = SortedGather(src.read_vertices, src.n_points, max(1024, memory // 20 // 16))
        corners = external_sort(corner_records(src, chunk), lambda r: r["vertex"], sort_mem, tmpdir,
                                progress="normalize: sort by vertex" if progress else None,
                                out_records=chunk * 4)
        values = external_sort(_vertex_values(corners, gather), lambda r: r["position"], sort_mem, tmpdir,
                               progress="normalize: restore cell order" if progress else None,
                               out_records=chunk * 4)
        with UgnWriter(out_path, src.scalar_name, src.content_hash) as w:
            n = _write_cells(values, w, src.n_cells, out_path, progress)
    return n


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
