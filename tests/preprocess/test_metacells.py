"""Metacells: partition and incidence invariants, external path, checksums, concurrent reads."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from viewer.errors import FormatError
from viewer.io.ugc import MetacellFile, describe
from viewer.model.mesh import TetMesh
from viewer.preprocess import generate as g
from viewer.preprocess.metacells import build_metacells
from viewer.preprocess.source import write_ugm


def _rows_sorted(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.int64)
    return a[np.lexsort(a.T[::-1])]


def check_invariants(mesh: TetMesh, f: MetacellFile, m: int) -> None:
    mcs = [f.read(k) for k in range(len(f))]
    owned = np.concatenate([mc.ids[mc.owned] for mc in mcs])
    assert np.array_equal(np.sort(owned), np.arange(mesh.n_points))  # owned vertices partition all vertices
    owner = np.empty(mesh.n_points, np.int64)
    for k, mc in enumerate(mcs):
        owner[mc.ids[mc.owned]] = k
        assert mc.n_owned <= m
        assert (np.diff(mc.ids) > 0).all()  # stored in increasing global id: the renderer sorts nothing
        assert mc.cells.dtype == (np.uint16 if len(mc.ids) <= 1 << 16 else np.int32)
        assert (np.diff(mc.cells.astype(np.int64), axis=1) > 0).all()  # each cell's row increasing
        assert np.array_equal(mc.points, mesh.points[mc.ids]) and np.array_equal(mc.scalar, mesh.scalar[mc.ids])
    seen = np.zeros(mesh.n_cells, bool)
    for k, mc in enumerate(mcs):
        # exactly the cells incident to an owned vertex, each referencing the right global vertices
        mine = (owner[mesh.cells] == k).any(axis=1)
        seen |= mine
        assert np.array_equal(_rows_sorted(mc.ids[mc.cells]), _rows_sorted(np.sort(mesh.cells[mine], axis=1)))
        row = f.index[k]
        assert (row["bbox_min"] <= mc.points.min(axis=0)).all() and (row["bbox_max"] >= mc.points.max(axis=0)).all()
        assert (row["n_vertices"], row["n_owned"], row["n_cells"]) == (len(mc.ids), mc.n_owned, len(mc.cells))
    assert seen.all()  # every cell of the mesh is in at least one metacell
    assert f.meta["n_cells"] == mesh.n_cells and f.meta["n_vertices"] == mesh.n_points


def _shuffled_demo(n_cells: int) -> TetMesh:
    m = g.demo_mesh(n_cells)
    perm = np.random.default_rng(1).permutation(m.n_points)
    return TetMesh(m.points[perm], np.argsort(perm)[m.cells], m.scalar[perm], "demo")


@pytest.mark.parametrize("m", [1, 50, 300, 100_000])
def test_invariants_small(tmp_path, m):
    mesh = g.holed_mesh()
    n = build_metacells(mesh, tmp_path / "h.ugc", vertices_per_metacell=m, progress=False)
    with MetacellFile(tmp_path / "h.ugc") as f:
        assert len(f) == n
        check_invariants(mesh, f, m)


def test_external_path_matches_in_memory(tmp_path):
    mesh = _shuffled_demo(8_000)
    write_ugm(mesh, tmp_path / "d.ugm")
    build_metacells(tmp_path / "d.ugm", tmp_path / "big.ugc", 200, memory=1 << 30, progress=False)
    build_metacells(tmp_path / "d.ugm", tmp_path / "small.ugc", 200, memory=96 << 10, progress=False)
    with MetacellFile(tmp_path / "small.ugc") as f, MetacellFile(tmp_path / "big.ugc") as h:
        check_invariants(mesh, f, 200)
        assert np.array_equal(f.index, h.index)
        assert all(np.array_equal(f.read(k).cells, h.read(k).cells) for k in range(len(f)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.ugc", "d.ugm", "small.ugc"]


def test_partition_is_spatial(tmp_path):
    mesh = g.constant_cube(1.0, n=7)  # 512 vertices on a regular lattice
    build_metacells(mesh, tmp_path / "c.ugc", 64, progress=False)
    with MetacellFile(tmp_path / "c.ugc") as f:
        assert f.meta["slabs"] == 2 and len(f) == 8
        assert (f.index["n_owned"] == 64).all()
        boxes = [(f.read(k).points[f.read(k).owned].min(0), f.read(k).points[f.read(k).owned].max(0))
                 for k in range(8)]
        # owned boxes of the 8 octants do not overlap: each is one octant of the lattice
        assert all(((hi - lo) < 0.6).all() for lo, hi in boxes)


def test_isolated_vertex_is_owned(tmp_path):
    base = g.cube_5tets()
    mesh = TetMesh(np.vstack([base.points, [[5, 5, 5]]]), base.cells, np.append(base.scalar, 9), "s")
    build_metacells(mesh, tmp_path / "i.ugc", 2, progress=False)
    with MetacellFile(tmp_path / "i.ugc") as f:
        check_invariants(mesh, f, 2)


def test_checksum_names_the_metacell(tmp_path):
    build_metacells(g.holed_mesh(), tmp_path / "h.ugc", 20, progress=False)
    with MetacellFile(tmp_path / "h.ugc") as f:
        pos = f._data_offset + int(f.index[5]["offset"]) + 3
    raw = bytearray((tmp_path / "h.ugc").read_bytes())
    raw[pos] ^= 0x55
    (tmp_path / "bad.ugc").write_bytes(bytes(raw))
    with MetacellFile(tmp_path / "bad.ugc") as f:
        f.read(4)
        with pytest.raises(FormatError, match="metacell 5 checksum mismatch"):
            f.read(5)
    (tmp_path / "short.ugc").write_bytes(bytes(raw[:-40]))
    with pytest.raises(FormatError):
        MetacellFile(tmp_path / "short.ugc")


def test_concurrent_reads(tmp_path):
    build_metacells(g.demo_mesh(5_000), tmp_path / "d.ugc", 100, progress=False)
    with MetacellFile(tmp_path / "d.ugc") as f:
        ref = [f.read(k).ids for k in range(len(f))]
        with ThreadPoolExecutor(8) as pool:
            got = list(pool.map(lambda k: f.read(k % len(f)).ids, range(4 * len(f))))
        assert all(np.array_equal(got[i], ref[i % len(f)]) for i in range(len(got)))


def test_describe(tmp_path):
    mesh = g.holed_mesh()
    build_metacells(mesh, tmp_path / "h.ugc", 40, progress=False)
    d = describe(tmp_path / "h.ugc")
    assert d["kind"] == "ugc" and d["vertices"] == mesh.n_points and d["cells"] == mesh.n_cells
    assert np.allclose(d["bounds"], mesh.bounds) and np.allclose(d["scalar_range"], mesh.scalar_range)
    assert d["metacells"] > 1 and d["index_bytes"] == 64 * d["metacells"] and d["data_bytes"] > 0
    assert d["fields"] == [mesh.scalar_name] and d["times"] == []


def test_cli_metacells(tmp_path, capsys):
    from viewer.cli import main

    write_ugm(g.holed_mesh(), tmp_path / "h.ugm")
    out = tmp_path / "h.ugc"
    assert main(["metacells", str(tmp_path / "h.ugm"), "-o", str(out), "--vertices-per-metacell", "30",
                 "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    with MetacellFile(out) as f:
        assert f.meta["vertices_per_metacell"] == 30
        check_invariants(g.holed_mesh(), f, 30)
    assert main(["metacells", str(tmp_path / "h.ugm"), "-o", str(tmp_path / "no" / "x.ugc")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_build_says_what_it_builds_where_bars_show(tmp_path, capsys, monkeypatch):
    from viewer.preprocess.generate import holed_mesh
    from viewer.preprocess.normalize import normalize

    monkeypatch.setenv("UGVIEW_PROGRESS", "1")
    build_metacells(holed_mesh(), tmp_path / "h.ugc", vertices_per_metacell=20, progress=True)
    normalize(holed_mesh(), tmp_path / "h.ugn", progress=True)
    err = capsys.readouterr().err
    assert "building the metacells of the mesh" in err and "building the normalized file" in err
    monkeypatch.delenv("UGVIEW_PROGRESS")
    build_metacells(holed_mesh(), tmp_path / "g.ugc", vertices_per_metacell=20, progress=True)
    assert "building" not in capsys.readouterr().err  # not a terminal: no bars, no line


def _series(n_cells: int = 3_000) -> TetMesh:
    """A shuffled demo mesh with three fields over three steps (every value distinct per array)."""
    m = _shuffled_demo(n_cells)
    x, y, z = m.points.T.astype(np.float32)
    steps = [{"A": m.scalar + s, "B": (x * (s + 1) - y).astype(np.float32), "C": (z * z + s).astype(np.float32)}
             for s in range(3)]
    steps[0]["A"] = m.scalar
    return TetMesh(m.points, m.cells, m.scalar, "A", fields=steps[0], times=[0.0, 0.5, 1.0],
                   step_fields_of=lambda s: steps[s])


def test_every_field_and_step_stored_once(tmp_path):
    """Geometry once, the values of every field and step beside it, each read like the default."""
    from viewer.io.ugm import UgmReader
    from viewer.io.ugm import write_ugm as write_series

    mesh = _series()
    write_series(tmp_path / "s.ugm", mesh)
    build_metacells(tmp_path / "s.ugm", tmp_path / "s.ugc", 150, memory=96 << 10, progress=False)
    with UgmReader(tmp_path / "s.ugm") as r, MetacellFile(tmp_path / "s.ugc") as f:
        assert f.fields == ["A", "B", "C"] and f.times == [0.0, 0.5, 1.0]
        for name in f.fields:
            for step in range(3):
                truth = r.read_values(name, step)
                f.select(name, step)
                assert f.value_range() == (float(truth.min()), float(truth.max()))
                for k in range(len(f)):
                    for reuse in (False, True):
                        mc = f.read(k, reuse=reuse)
                        assert np.array_equal(mc.scalar, truth[mc.ids])
        with pytest.raises(Exception, match="no field 'D'"):
            f.select("D")
        with pytest.raises(Exception, match="no step 3"):
            f.select("B", 3)


def test_a_values_checksum_names_the_metacell_field_and_step(tmp_path):
    from viewer.io.ugm import write_ugm as write_series

    write_series(tmp_path / "s.ugm", _series(1_000))
    build_metacells(tmp_path / "s.ugm", tmp_path / "s.ugc", 100, progress=False)
    with MetacellFile(tmp_path / "s.ugc") as f:
        pos = f._arrays["values.1.2"]["offset"] + 4 * int(f.index[2]["first_value"]) + 1
    raw = bytearray((tmp_path / "s.ugc").read_bytes())
    raw[pos] ^= 0x10
    (tmp_path / "bad.ugc").write_bytes(bytes(raw))
    with MetacellFile(tmp_path / "bad.ugc", field="B", step=2) as f:
        f.read(1)
        with pytest.raises(FormatError, match="metacell 2: values of field 'B' at step 2 checksum"):
            f.read(2)
        f.select("B", 1).read(2)  # the geometry and the other arrays are whole


def test_a_version_1_file_says_rebuild(tmp_path):
    from viewer.errors import UgviewError
    from viewer.io.container import ContainerWriter

    with ContainerWriter(tmp_path / "old.ugc", "ugc", 1) as w:
        w.add_array("data", np.zeros(8, np.uint8))
    with pytest.raises(UgviewError, match="version 1.*rebuild it with `ugview metacells"):
        MetacellFile(tmp_path / "old.ugc")


@pytest.mark.parametrize("field, step", [("B", 1), ("C", None), (None, 2)])
def test_field_or_step_stores_only_that(tmp_path, field, step):
    from viewer.io.ugm import UgmReader
    from viewer.io.ugm import write_ugm as write_series

    write_series(tmp_path / "s.ugm", _series(800))
    build_metacells(tmp_path / "s.ugm", tmp_path / "o.ugc", 100, progress=False, field=field, step=step)
    with UgmReader(tmp_path / "s.ugm") as r, MetacellFile(tmp_path / "o.ugc") as f:
        names = [field] if field else ["A", "B", "C"]
        steps = [step] if step is not None else [0, 1, 2]
        assert f.fields == names and f.times == ([] if step is not None else [0.0, 0.5, 1.0])
        assert f.meta["scalar_name"] == names[0]
        for name in names:
            for j, s in enumerate(steps):
                truth = r.read_values(name, s)
                f.select(name, j)
                assert all(np.array_equal((mc := f.read(i)).scalar, truth[mc.ids]) for i in range(len(f)))


@pytest.mark.parametrize("dense", [True, False])
@pytest.mark.parametrize("n_keys", [3, 40_000])  # files far over a sort's share (external sorts), and small
def test_distribution_is_the_stable_sort(tmp_path, dense, n_keys):
    from viewer.preprocess.metacells import _distributed, _Plan

    rng = np.random.default_rng(5)
    rec = np.zeros(40_000, [("position", "<u8"), ("vertex", "<i8")])
    rec["position"] = rng.permutation(40_000) if dense else rng.integers(0, n_keys, 40_000)
    rec["vertex"] = np.arange(40_000)  # the input order, to check stability
    plan = _Plan(96 << 10, tmp_path, False)
    out = np.concatenate(list(_distributed(iter(np.array_split(rec, 7)), lambda r: r["position"],
                                           40_000 if dense else n_keys, plan, "", dense=dense)))
    assert np.array_equal(out, rec[np.argsort(rec["position"], kind="stable")])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("memory", [96 << 10, 1 << 30])
def test_owners_in_memory_or_through_the_corner_sort_give_the_same_file(tmp_path, monkeypatch, memory):
    """Owners held whole (cells read once) and owners from the owner file in step with the
    vertex-sorted corners (cell order by distribution; corners packed or as records) write the
    same bytes, fields and steps beyond the default included."""
    from viewer.io.ugm import write_ugm as write_series
    from viewer.preprocess import metacells, normalize

    mesh = _series(8_000)
    write_series(tmp_path / "d.ugm", mesh)
    build_metacells(tmp_path / "d.ugm", tmp_path / "held.ugc", 200, memory=memory, progress=False)
    monkeypatch.setattr(metacells, "HOLD_OWNERS", False)
    monkeypatch.setattr(metacells, "PAGE_OWNERS", False)  # the corner sort for every cell, not the paged lookup
    build_metacells(tmp_path / "d.ugm", tmp_path / "sorted.ugc", 200, memory=memory, progress=False)
    assert (tmp_path / "held.ugc").read_bytes() == (tmp_path / "sorted.ugc").read_bytes()
    monkeypatch.setattr(normalize, "PACKED_BITS", 0)  # corners sorted as records, not packed values
    build_metacells(tmp_path / "d.ugm", tmp_path / "records.ugc", 200, memory=memory, progress=False)
    assert (tmp_path / "held.ugc").read_bytes() == (tmp_path / "records.ugc").read_bytes()
    with MetacellFile(tmp_path / "sorted.ugc") as f:
        assert f.fields == ["A", "B", "C"] and f.times == [0.0, 0.5, 1.0]
        check_invariants(mesh, f, 200)


def _with_fields(m: TetMesh) -> TetMesh:
    """``m`` with three fields over three steps, as :func:`_series`."""
    x, y, z = m.points.T.astype(np.float32)
    steps = [{"A": m.scalar + s, "B": (x * (s + 1) - y).astype(np.float32), "C": (z * z + s).astype(np.float32)}
             for s in range(3)]
    steps[0]["A"] = m.scalar
    return TetMesh(m.points, m.cells, m.scalar, "A", fields=steps[0], times=[0.0, 0.5, 1.0],
                   step_fields_of=lambda s: steps[s])


@pytest.mark.parametrize(("order", "gives_up"), [("grid", None), ("half shuffled", "mid"), ("shuffled", 0)])
def test_paged_owner_lookup_gives_the_held_file(tmp_path, monkeypatch, order, gives_up):
    """Owners looked up in pages of the owner file (cells in grid order: every cell), giving up on
    the corner sort for the rest where a chunk needs more pages than the slots (cells shuffled from
    the middle on, or from the start), and the corner sort for every cell: the same bytes as the
    owners held whole, fields and steps included."""
    from viewer.io.ugm import write_ugm as write_series
    from viewer.preprocess import metacells

    m = g.demo_mesh(40_000)  # 9,656 vertices: 38 pages of 256, 16 slots at 96 KiB
    rng = np.random.default_rng(2)
    first = {"grid": m.n_cells, "half shuffled": m.n_cells // 2, "shuffled": 0}[order]
    cells = np.concatenate([m.cells[:first], rng.permutation(m.cells[first:])])
    mesh = _with_fields(TetMesh(m.points, cells, m.scalar, "demo"))
    write_series(tmp_path / "d.ugm", mesh)
    build_metacells(tmp_path / "d.ugm", tmp_path / "held.ugc", 200, memory=96 << 10, progress=False)
    sorted_from: list[int] = []
    whole_sort = metacells._cells_sorted

    def spy(src, plan, fetch, first=0):
        sorted_from.append(first)
        yield from whole_sort(src, plan, fetch, first)

    monkeypatch.setattr(metacells, "_cells_sorted", spy)
    monkeypatch.setattr(metacells, "HOLD_OWNERS", False)
    build_metacells(tmp_path / "d.ugm", tmp_path / "paged.ugc", 200, memory=96 << 10, progress=False)
    if gives_up is None:
        assert sorted_from == []
    elif gives_up == "mid":
        assert len(sorted_from) == 1 and 0 < sorted_from[0] <= first
    else:
        assert sorted_from == [0]
    assert (tmp_path / "held.ugc").read_bytes() == (tmp_path / "paged.ugc").read_bytes()
    monkeypatch.setattr(metacells, "PAGE_OWNERS", False)
    build_metacells(tmp_path / "d.ugm", tmp_path / "sorted.ugc", 200, memory=96 << 10, progress=False)
    assert sorted_from[-1] == 0
    assert (tmp_path / "held.ugc").read_bytes() == (tmp_path / "sorted.ugc").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.ugm", "held.ugc", "paged.ugc", "sorted.ugc"]


def test_owner_pages_lookup():
    """The paged lookup equals indexing the whole owner array, the least recently used page
    replaced (each page read once while the chunks' pages fit the slots); None where a chunk
    needs more pages than the slots, or the pages read pass REREADS times the file."""
    from viewer.preprocess.metacells import _OwnerPages

    n, bits = 5_000, 8  # 20 pages, the last one short
    owner = np.random.default_rng(3).integers(0, 1 << 32, n, dtype=np.uint32)
    reads: list[tuple[int, int]] = []

    def fetch(a, b):
        reads.append((a, b))
        return (owner[a:min(b, n)],)

    pages = _OwnerPages(fetch, n, bits, 4)
    rng = np.random.default_rng(4)
    for lo in range(0, n, 256):  # a window of 3 pages sliding a page at a time: each page read once
        cells = rng.integers(max(0, lo - 512), min(n, lo + 256), (50, 4))
        assert np.array_equal(pages.lookup(cells), owner[cells])
    assert sorted(a for a, _ in reads) == list(range(0, n, 256)) and pages.loads == 20
    assert pages.lookup(np.arange(0, n, 256)[:5].reshape(-1, 1).repeat(4, 1)) is None  # 5 pages, 4 slots
    pages.REREADS = 0
    assert pages.lookup(np.zeros((1, 4), np.int64)) is None  # page 0 again: past the rereads


@pytest.mark.parametrize(("per", "masked"), [(1, 16), (8, 16), (40, 16), (8, 0)])
def test_a_bucket_read_back_is_its_stable_order_by_metacell(tmp_path, per, masked):
    """A distribution file read back in memory gives its records stably by metacell, one
    metacell a piece: as it is (one metacell a file), by masks (a few) or by the stable order."""
    from viewer.preprocess.metacells import _Buckets, _Plan

    dt = np.dtype([("mc", "<u2"), ("v", "<u4", (4,))])
    rec = np.zeros(10_000, dt)
    rec["mc"] = np.random.default_rng(1).integers(0, per, len(rec)) if per > 1 else 0
    rec["v"][:, 0] = np.arange(len(rec))  # the input order, to check stability
    files = _Buckets(tmp_path, "cells", 1, 1 << 15, _Plan(64 << 20, tmp_path, False))
    files.MASKED = masked
    for part in np.array_split(rec, 3):
        files.add(part, np.zeros(len(part), np.int64))
    files.close()
    pieces = list(files.sorted_chunks(0, dt, per))
    assert np.array_equal(np.concatenate(pieces), rec[np.argsort(rec["mc"], kind="stable")])
    assert all(len(np.unique(p["mc"])) == 1 for p in pieces) and len(pieces) == len(np.unique(rec["mc"]))
    assert list(tmp_path.iterdir()) == []
