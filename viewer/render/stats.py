"""What a render measured: :class:`RenderStats`, one typed record for every renderer.

Every renderer fills the fields it knows and leaves the others at their
defaults; :meth:`RenderStats.as_dict` gives the fields that were *set* (by the
constructor, an assignment or an increment), under the same names that
``ugview render --stats FILE`` has always written, so the JSON keys of a MIR
render and of a ZSweep render still differ as before.

The inner loops of the sweep and the prefetcher still count with the mapping
operations (``st["batches"] += 1``, ``st.setdefault(...)``); they set the same
attributes. A key that is no field is kept in :attr:`extra` (and written to the
JSON) rather than refused, so new counters can be tried before they get a field.

Examples
--------
>>> st = RenderStats(method="zsweep", width=4, height=2)
>>> st.batches += 3
>>> st["kernel_seconds"] = 0.5
>>> st.as_dict()
{'method': 'zsweep', 'width': 4, 'height': 2, 'batches': 3, 'kernel_seconds': 0.5}
>>> st.cache_hit is None, "cache_hit" in st
(True, False)
>>> seen = {}
>>> live = RenderStats.of(seen)  # a plain dict given by an older caller follows every change
>>> live.tiles = 6
>>> seen
{'tiles': 6}
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar


@dataclass(eq=False)
class RenderStats:
    """Counts and times of one render (or re-composite); see the module docstring for ``as_dict``."""

    # ---- every renderer
    method: str = ""                 # 'zsweep', 'ooc', 'mir', 'mir re-composite'
    device: str = ""                 # the OpenCL device's name
    width: int = 0
    height: int = 0
    memory: int = 0                  # the memory budget in bytes (MIR writes it)
    seconds: float = 0.0             # the render itself, reading and preparing its input excluded
    cpu_seconds: float = 0.0         # process CPU time over the render, all threads (ZSweep)
    # ---- ZSweep and out-of-core ZSweep
    cells: int = 0
    tile: int = 0
    tiles: int = 0
    us_per_cell: float = 0.0
    cells_projected: int = 0         # in-core: (cell, tile) pairs listed
    setup_seconds: float = 0.0       # in-core: eye space, sort and binning before the first launch
    batches: int = 0
    overflow_retries: int = 0
    capacity_growths: int = 0
    tiles_early_out: int = 0
    kernel_seconds: float = 0.0      # the host waiting on the device
    # ---- out-of-core ZSweep
    metacells_total: int = 0
    metacells_read: int = 0
    prefetch_hits: int = 0
    prefetch_waits_seconds: float = 0.0
    max_resident_metacells: int = 0
    bytes_read: int = 0
    projected_cells: int = 0         # cells of loaded metacells meeting the tile (summed over tiles)
    pool_bytes: int = 0              # unswept cells held now (0 after the render)
    max_pool_bytes: int = 0
    # ---- MIR
    phases: dict[str, float] | None = None   # {project, sort, composite} seconds
    segments: int = 0                # sorted intersection records
    peak_rss_mb: float = 0.0
    disk_bytes: int = 0              # the cache entry's size
    cache_entry: str | None = None   # the .mir file ``ugview composite`` re-composites
    composite: float = 0.0           # seconds of the last composite (MirView.composite)
    resident: bool | None = None     # the records were resident on the device
    mir_sort: str = ""               # where the records were sorted: 'device', 'host' or 'band'
    # ---- derived files and the cache (MIR entries, metacells, normalized meshes)
    cache_hit: bool | None = None    # the derived file this render needed was already there
    build_seconds: float = 0.0       # time building derived files, apart from ``seconds``
    # ---- OpenCL (filled where a renderer knows them)
    cl_device: str = ""
    cl_variant: str = ""             # 'cpu' or 'gpu': the kernel variant built
    cl_local_size: int = 0
    launches: int = 0
    bytes_to_device: int = 0
    bytes_from_device: int = 0
    # ---- MPI (viewer/render/mpi.py)
    ranks: int = 0
    cells_read: int = 0              # cells this rank read
    mpi: dict[str, Any] | None = None  # the distribution: size, chunks, ...
    # ---- the command line
    seconds_with_setup: float = 0.0  # ``ugview render``: from start to written file
    output: str | None = None        # the file written
    # ---- keys without a field yet (written to the JSON too)
    extra: dict[str, Any] = field(default_factory=dict)
    if TYPE_CHECKING:  # per instance, set with object.__setattr__ (no dataclass fields)
        _set: ClassVar[set[str]]
        _mirror: ClassVar[dict[str, Any] | None]

    def __post_init__(self) -> None:
        defaults = _defaults()
        object.__setattr__(self, "_set", {k for k, v in defaults.items() if getattr(self, k) != v})
        object.__setattr__(self, "_mirror", None)

    # --------------------------------------------------------------- writes
    def __setattr__(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)
        s = self.__dict__.get("_set")
        if s is not None and name in _FIELDS:
            s.add(name)
            if self._mirror is not None:
                self._mirror[name] = value

    @classmethod
    def of(cls, stats: RenderStats | dict | None) -> RenderStats:
        """``stats`` itself, a new record for None, or a record writing through into a plain dict."""
        if isinstance(stats, RenderStats):
            return stats
        st = cls()
        if stats is not None:
            object.__setattr__(st, "_mirror", stats)
        return st

    # ---------------------------------------------- mapping-style access
    def __getitem__(self, key: str) -> Any:
        if key in _FIELDS:
            return getattr(self, key)
        return self.extra[key]

    def __setitem__(self, key: str, value: Any) -> None:
        if key in _FIELDS:
            setattr(self, key, value)
        else:
            self.extra[key] = value
            if self._mirror is not None:
                self._mirror[key] = value

    def __contains__(self, key: object) -> bool:
        return key in self._set or key in self.extra

    def get(self, key: str, default: Any = None) -> Any:
        return self[key] if key in self else default

    def setdefault(self, key: str, default: Any = None) -> Any:
        if key not in self:
            self[key] = default
        return self[key]

    def update(self, other: Any = (), **kw: Any) -> None:
        for k, v in dict(other, **kw).items():
            self[k] = v

    def keys(self) -> list[str]:
        return list(self.as_dict())

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    # ----------------------------------------------------------------- read
    def as_dict(self) -> dict[str, Any]:
        """The fields that were set, in declaration order, then :attr:`extra` (``--stats`` JSON)."""
        out = {k: getattr(self, k) for k in _FIELDS if k in self._set}
        out.update(self.extra)
        return out

    def __repr__(self) -> str:
        return f"RenderStats({', '.join(f'{k}={v!r}' for k, v in self.as_dict().items())})"


_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RenderStats) if f.name != "extra")
_DEFAULTS: dict[str, Any] = {}


def _defaults() -> dict[str, Any]:
    if not _DEFAULTS:
        for f in dataclasses.fields(RenderStats):
            if f.name != "extra":
                _DEFAULTS[f.name] = None if f.default is dataclasses.MISSING else f.default
    return _DEFAULTS


__all__ = ["RenderStats"]
