"""Importers (PLOT3D, meshio formats) and ugview's own file formats.

:func:`load` is the one entry point: it recognises ugview's own files by their
magic, PLOT3D grids by their content, everything else by its extension
(through meshio), and returns a validated :class:`~viewer.model.TetMesh`.
"""

from __future__ import annotations

from pathlib import Path

from viewer.errors import FormatError, UgviewError
from viewer.model.mesh import TetMesh

PLOT3D_SUFFIXES = (".bin", ".x", ".xyz", ".g", ".grd", ".p3d")
OWN_DERIVED = {"ugn": "normalized cell file", "ugc": "metacell file", "mir": "MIR intersection cache"}


def _check_path(path: Path) -> None:
    if not path.exists():
        raise UgviewError(f"{path}: no such file")
    if path.is_dir():
        raise UgviewError(f"{path}: is a directory, not a mesh file")
    if not path.is_file():  # a pipe would block the open below; a device has no size to check
        raise UgviewError(f"{path}: not a regular file (a pipe, device or socket); give a mesh file")
    try:  # say "permission denied", not "unknown file type", for a file we cannot read
        with open(path, "rb"):
            pass
    except OSError as e:
        raise FormatError(path, f"cannot open ({e.strerror})") from None


def _meshio_extensions() -> set[str]:
    from meshio._helpers import extension_to_filetypes

    return set(extension_to_filetypes)


def _has_meshio_extension(path: Path) -> bool:
    name = path.name.lower()
    return any(name.endswith(ext) for ext in _meshio_extensions())


def kind_of(path: str | Path) -> str:
    """``'ugm' | 'ugn' | 'ugc' | 'mir' | 'plot3d' | 'series' | 'meshio'`` for a file, or raise UgviewError."""
    from viewer.io import plot3d
    from viewer.io.container import detect_kind

    p = Path(path)
    _check_path(p)
    own = detect_kind(p)
    if own:
        return own
    if plot3d.detect_grid(p) is not None:
        return "plot3d"
    if p.suffix.lower() in (".ugm", ".ugn", ".ugc", ".mir"):
        from viewer.io.container import ContainerReader

        ContainerReader(p, p.suffix.lower()[1:]).close()  # raises the precise reason it is not one
    from viewer.io.series import is_series

    if is_series(p):
        return "series"
    if _has_meshio_extension(p):
        return "meshio"
    if plot3d.looks_like_q(p) and "xyz" not in p.name.lower():
        raise UgviewError(f"{p}: looks like a PLOT3D Q (solution) file; give the XYZ grid file "
                          "and pass this one with --q")
    claim = plot3d.xyz_claim(p)
    if claim is not None and ("xyz" in p.name.lower() or p.suffix.lower() in PLOT3D_SUFFIXES):
        (i, j, k), need, size = claim
        raise FormatError(p, f"PLOT3D grid header claims {i}x{j}x{k} points ({need:,} bytes) but the "
                          f"file has {size:,} bytes, which no PLOT3D layout (IBLANK, double precision, "
                          "Fortran records, multi-grid) explains: truncated, or not a PLOT3D grid")
    raise UgviewError(f"{p}: unknown file type {p.suffix or '(no extension)'} (not a PLOT3D grid, "
                      "not a ugview file, no meshio reader for it)")


def _reoriented(mesh: TetMesh, source: str) -> TetMesh:
    """A ``.ugm`` holds a validated mesh; one that is not (written through the API from an
    unchecked mesh) is repaired as an import would be, with the same warnings."""
    import dataclasses

    import numpy as np

    from viewer.io.validate import FLAT_TOLERANCE, repair_cells, six_volumes

    six_v, scale = six_volumes(mesh.points, mesh.cells)
    if not (six_v > FLAT_TOLERANCE * scale).all():
        cells = repair_cells(mesh.points, mesh.cells, source)
        if len(cells) == 0:
            raise UgviewError(f"{source}: no valid cells (all {mesh.n_cells:,} are flat)")
        meta = {k: v for k, v in mesh.meta.items() if k != "content_hash"}  # no longer the file's cells
        mesh = dataclasses.replace(mesh, cells=np.ascontiguousarray(cells), meta=meta)
    return mesh


def _finite_fields(mesh: TetMesh, source: str) -> TetMesh:
    """Leave out (with a warning) the in-memory fields other than the scalar that are NaN or Inf."""
    import dataclasses
    import warnings

    import numpy as np

    from viewer.errors import UgviewWarning
    from viewer.model.mesh import LazyFields

    if isinstance(mesh.fields, LazyFields):
        return mesh
    bad = [n for n, v in mesh.fields.items() if n != mesh.scalar_name and not np.isfinite(v).all()]
    if not bad:
        return mesh
    warnings.warn(f"{source}: field{'s' if len(bad) > 1 else ''} {', '.join(repr(b) for b in bad)} "
                  "NaN or Inf at some vertices; left out", UgviewWarning, stacklevel=3)
    keep = {n: v for n, v in mesh.fields.items() if n not in bad}
    return dataclasses.replace(mesh, fields=keep)


def load(path: str | Path, scalar: str | None = None, q: str | Path | list | None = None,
         step: int | None = None, time: float | None = None, series: list | None = None) -> TetMesh:
    """Read any supported mesh file into a validated :class:`TetMesh`.

    Parameters
    ----------
    path : a ``.ugm`` file, a PLOT3D XYZ grid, a ``.pvd`` or XDMF time series, or any
        meshio format with volume cells.
    scalar : the field to use as the scalar (PLOT3D: ``density``, ``pressure``, ... see
        :data:`viewer.io.plot3d.FIELDS`; meshio: a point- or cell-data name; ``.ugm``: one of
        its fields). Every other field is kept in ``mesh.fields``.
    q : the PLOT3D Q file (found by name when None), or a list of them (a time series).
    step, time : the step to give as the scalar (index, or the nearest to a time);
        default the first. Other steps are read when asked for (``mesh.step_fields``).
    series : further files of a numbered series after ``path`` (one step each).

    Raises
    ------
    UgviewError
        One line naming the file and the problem.
    """
    from viewer.io.validate import check_finite, validate

    p = Path(path)
    kind = kind_of(p)
    if q is not None and kind != "plot3d":
        raise UgviewError(f"{p}: --q gives the Q file of a PLOT3D grid, but this is a "
                          f"{'.' + kind if kind in ('ugm', *OWN_DERIVED) else p.suffix or kind} file")
    if kind == "ugm":
        from viewer.io.ugm import UgmReader

        with UgmReader(p) as r:
            if scalar is not None and scalar not in r.fields:
                if len(r.fields) == 1:
                    raise UgviewError(f"{p}: holds scalar {r.scalar_name!r} only; re-import the "
                                      f"source mesh with --scalar {scalar}")
                raise UgviewError(f"{p}: no field {scalar!r}; it has {', '.join(r.fields)}")
            if time is not None:
                step = r.nearest_step(time)
            r.select(scalar, step)
            mesh = r.read_mesh()
        check_finite(mesh, str(p))
        return _reoriented(mesh, str(p))
    if kind in OWN_DERIVED:
        raise UgviewError(f"{p}: is a {OWN_DERIVED[kind]} (.{kind}), not a mesh; use the .ugm "
                          "or the mesh it was made from")
    if kind == "plot3d":
        from viewer.io.plot3d import read_plot3d

        raw = read_plot3d(p, q=q, scalar=scalar)
    elif kind == "series" or series:
        from viewer.io.series import read_series

        raw = read_series(p, scalar=scalar, files=series)
    else:
        from viewer.io.meshio_import import read_meshio

        raw = read_meshio(p, scalar=scalar)
    if time is not None:
        step = raw.nearest_step(time)
    if step is not None and step != raw.step:
        if not 0 <= step < raw.n_steps:
            raise UgviewError(f"{p}: no step {step}; it has "
                              + (f"steps 0..{raw.n_steps - 1}" if raw.times else "one step (0)"))
        raw = raw.select(step=step)
    mesh = _finite_fields(validate(raw, str(p)), str(p))
    mesh.meta.setdefault("source", str(p))
    return mesh
