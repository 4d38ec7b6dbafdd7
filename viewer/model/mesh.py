"""The indexed tetrahedral mesh every layer shares (docs/design.md section 2)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np


def as_values(values: object, n: int | None = None) -> np.ndarray:
    """A per-vertex field as a contiguous float32 vector (length checked when ``n`` is given)."""
    out = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    if n is not None and out.shape[0] != n:
        raise ValueError(f"{out.shape[0]:,} values for {n:,} vertices")
    return out


class LazyFields(Mapping):
    """Point fields of one step, each read on first access through ``load(name)`` and kept.

    A mesh read from a file with many fields gives its renderer the one it
    asks for without reading the others.
    """

    def __init__(self, names: list[str], load: Callable[[str], np.ndarray],
                 known: Mapping[str, np.ndarray] | None = None) -> None:
        self._names = list(names)
        self._load = load
        self._cache: dict[str, np.ndarray] = dict(known or {})

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._names:
            raise KeyError(name)
        if name not in self._cache:
            self._cache[name] = as_values(self._load(name))
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def loaded(self) -> list[str]:
        """The names read so far (tests check that rendering one field reads only it)."""
        return [n for n in self._names if n in self._cache]


@dataclass
class TetMesh:
    """Linear tetrahedra with per-vertex fields, possibly over several time steps.

    Parameters
    ----------
    points : (n, 3) float32
    cells : (t, 4) int64 or int32, indices into ``points``
    scalar : (n,) float32, the field the renderers use (``fields[scalar_name]`` at ``step``)
    scalar_name : name of the scalar field (e.g. ``"density"``)
    fields : name -> (n,) float32 at step ``step``; always holds ``scalar_name``
        (a mapping, possibly :class:`LazyFields`)
    times : the time of every step (``[]`` for a single mesh, which has one step, 0)
    step : the step ``scalar`` and ``fields`` belong to
    step_fields_of : ``step -> fields of that step``, for the steps not in memory
        (None: only ``step`` exists in memory)

    Examples
    --------
    >>> import numpy as np
    >>> m = TetMesh(np.eye(4, 3, k=-1, dtype=np.float32), np.array([[0, 1, 2, 3]]),
    ...             np.arange(4, dtype=np.float32))
    >>> m.n_points, m.n_cells, list(m.fields), m.times
    (4, 1, ['scalar'], [])
    """

    points: np.ndarray
    cells: np.ndarray
    scalar: np.ndarray
    scalar_name: str = "scalar"
    meta: dict = field(default_factory=dict)
    fields: Mapping = field(default_factory=dict)
    times: list = field(default_factory=list)
    step: int = 0
    step_fields_of: Callable[[int], Mapping] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32).reshape(-1, 3)
        cells = np.asarray(self.cells)
        if cells.dtype not in (np.int32, np.int64):
            cells = cells.astype(np.int64)
        self.cells = np.ascontiguousarray(cells).reshape(-1, 4)
        self.scalar = as_values(self.scalar)
        self.times = [float(t) for t in self.times]
        if isinstance(self.fields, LazyFields):
            if self.scalar_name not in self.fields:
                raise ValueError(f"scalar {self.scalar_name!r} is not one of the fields")
        else:
            fields = {self.scalar_name: self.scalar}
            fields.update({str(k): as_values(v) for k, v in self.fields.items() if k != self.scalar_name})
            self.fields = fields

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.cells.shape[0])

    @property
    def n_steps(self) -> int:
        return max(1, len(self.times))

    @property
    def field_names(self) -> list[str]:
        """Field names, the default (``scalar_name``) first."""
        return [self.scalar_name] + [n for n in self.fields if n != self.scalar_name]

    def step_fields(self, step: int) -> Mapping:
        """The fields of ``step`` (read through ``step_fields_of`` when it is not in memory)."""
        if not 0 <= step < self.n_steps:
            raise IndexError(f"step {step} outside 0..{self.n_steps - 1}")
        if step == self.step:
            return self.fields
        if self.step_fields_of is None:
            raise IndexError(f"step {step} is not available (only step {self.step} is in memory)")
        return self.step_fields_of(step)

    def nearest_step(self, time: float) -> int:
        """The step whose time is nearest ``time`` (the first of ties; 0 for a single mesh)."""
        if not self.times:
            return 0
        return int(np.argmin(np.abs(np.asarray(self.times, dtype=np.float64) - float(time))))

    def select(self, name: str | None = None, step: int | None = None) -> TetMesh:
        """The same geometry with ``scalar`` = field ``name`` at ``step`` (defaults: the current ones)."""
        step = self.step if step is None else int(step)
        fields = self.step_fields(step)
        name = self.scalar_name if name is None else name
        if name not in fields:
            raise KeyError(name)
        return dataclasses.replace(self, scalar=fields[name], scalar_name=name, fields=fields, step=step)

    @property
    def bounds(self) -> tuple[float, float, float, float, float, float]:
        """``(xmin, xmax, ymin, ymax, zmin, zmax)``, VTK order."""
        if self.n_points == 0:
            return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        lo = self.points.min(axis=0).astype(float)
        hi = self.points.max(axis=0).astype(float)
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])

    @property
    def scalar_range(self) -> tuple[float, float]:
        if self.scalar.size == 0:
            return (0.0, 0.0)
        return (float(self.scalar.min()), float(self.scalar.max()))

    def signed_volumes(self) -> np.ndarray:
        """Six times the signed volume of every cell, float64 (positive = right-handed)."""
        p = self.points.astype(np.float64)
        a, b, c, d = (p[self.cells[:, k]] for k in range(4))
        return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
