"""The indexed mesh file .ugm: round trip, content hash, chunked reads, and every way a file can be bad."""

from __future__ import annotations

import hashlib
import struct
import tracemalloc

import numpy as np
import pytest

from viewer.errors import FormatError, UgviewError
from viewer.io import load
from viewer.io.container import MAGICS, PREAMBLE, TRAILER, TRAILER_MAGIC, ContainerWriter
from viewer.io.plot3d import hex_tetrahedra
from viewer.io.ugm import UgmReader, read_ugm, write_ugm
from viewer.model.mesh import TetMesh


def block_mesh(dims: tuple[int, int, int] = (6, 5, 4)) -> TetMesh:
    i, j, k = np.meshgrid(*(np.arange(d, dtype=np.float64) for d in dims), indexing="ij")
    pts = np.stack([a.ravel(order="F") for a in (i, j, k)], axis=1) * 0.25
    return TetMesh(pts, hex_tetrahedra(dims), np.cos(pts[:, 0]) * pts[:, 1], "wave")


def test_round_trip_and_meta(tmp_path):
    m = block_mesh()
    h = write_ugm(tmp_path / "m.ugm", m, source="block")
    r = read_ugm(tmp_path / "m.ugm")
    np.testing.assert_array_equal(r.points, m.points)
    np.testing.assert_array_equal(r.cells, m.cells)
    np.testing.assert_array_equal(r.scalar, m.scalar)
    assert r.scalar_name == "wave" and r.cells.dtype == np.int64
    with UgmReader(tmp_path / "m.ugm") as u:
        meta = u.meta
    assert meta["n_points"] == m.n_points and meta["n_cells"] == m.n_cells
    assert meta["bounds"] == pytest.approx(list(m.bounds))
    assert meta["scalar_range"] == pytest.approx(list(m.scalar_range))
    assert meta["source"] == "block" and meta["scalar_name"] == "wave"
    expect = hashlib.sha256(m.points.astype("<f4").tobytes() + m.scalar.astype("<f4").tobytes()
                            + m.cells.astype("<i8").tobytes()).hexdigest()
    assert h == expect == meta["content_hash"] == r.meta["content_hash"]
    other = block_mesh()
    other.scalar[0] += 1
    assert write_ugm(tmp_path / "o.ugm", other) != h


def test_chunked_reads(tmp_path):
    m = block_mesh()
    write_ugm(tmp_path / "m.ugm", m)
    with UgmReader(tmp_path / "m.ugm") as r:
        chunks = list(r.iter_cells(chunk_rows=37))
        assert len(chunks) == -(-m.n_cells // 37) and all(len(c) <= 37 for c in chunks)
        np.testing.assert_array_equal(np.concatenate(chunks), m.cells)
        np.testing.assert_array_equal(r.read_points(10, 20), m.points[10:20])
        pts, sc = zip(*r.iter_points(chunk_rows=16), strict=True)
        np.testing.assert_array_equal(np.concatenate(sc), m.scalar)
        np.testing.assert_array_equal(np.concatenate(pts), m.points)


def write_raw(path, points, scalar, cells, meta=None):
    with ContainerWriter(path, "ugm", version=1) as w:
        w.add_array("points", points)
        w.add_array("scalar", scalar)
        w.add_array("cells", cells)
        w.meta.update(meta or {"scalar_name": "s"})


def test_int32_cells_accepted(tmp_path):
    m = block_mesh((3, 3, 3))
    write_raw(tmp_path / "a.ugm", m.points, m.scalar, m.cells.astype(np.int32))
    r = load(tmp_path / "a.ugm")
    np.testing.assert_array_equal(r.cells, m.cells)


def test_shapes_must_agree(tmp_path):
    m = block_mesh((3, 3, 3))
    write_raw(tmp_path / "a.ugm", m.points, m.scalar[:-1], m.cells)
    with pytest.raises(FormatError, match="scalar values for"):
        read_ugm(tmp_path / "a.ugm")
    write_raw(tmp_path / "b.ugm", m.points, m.scalar, m.cells.astype(np.float32))
    with pytest.raises(FormatError, match="'cells'"):
        read_ugm(tmp_path / "b.ugm")
    write_raw(tmp_path / "c.ugm", m.points, m.scalar, m.cells, {"n_points": 5})
    with pytest.raises(FormatError, match="disagree"):
        read_ugm(tmp_path / "c.ugm")


def test_index_out_of_range_on_read(tmp_path):
    m = block_mesh((3, 3, 3))
    cells = m.cells.copy()
    cells[4, 2] = m.n_points
    write_raw(tmp_path / "a.ugm", m.points, m.scalar, cells)
    with pytest.raises(FormatError, match="outside"):
        load(tmp_path / "a.ugm")


def test_truncated_and_corrupt(tmp_path):
    write_ugm(tmp_path / "m.ugm", block_mesh())
    raw = (tmp_path / "m.ugm").read_bytes()
    for cut in (len(raw) // 2, len(raw) - 1, 20):
        (tmp_path / "t.ugm").write_bytes(raw[:cut])
        with pytest.raises(FormatError, match="truncated"):
            load(tmp_path / "t.ugm")
    flipped = bytearray(raw)
    flipped[PREAMBLE.size + 100] ^= 0xFF
    (tmp_path / "c.ugm").write_bytes(bytes(flipped))
    with pytest.raises(FormatError, match="checksum"):
        load(tmp_path / "c.ugm")


def test_foreign_files(tmp_path):
    (tmp_path / "r.ugm").write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(FormatError, match="not a .ugm file"):
        load(tmp_path / "r.ugm")
    (tmp_path / "png.ugm").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(300))
    with pytest.raises(FormatError, match="not a .ugm file"):
        load(tmp_path / "png.ugm")


def test_header_claiming_huge_sizes_fails_fast(tmp_path):
    """100 bytes whose trailer and directory claim 1e9 points: no big allocation."""
    path = tmp_path / "huge.ugm"
    directory = (b'{"meta":{},"arrays":{"points":{"dtype":"<f4","shape":[1000000000,3],'
                 b'"offset":16,"nbytes":12000000000,"block_bytes":1048576,"crc32":[]}}}')
    body = PREAMBLE.pack(MAGICS["ugm"], 1, 0) + directory
    import zlib
    path.write_bytes(body + TRAILER.pack(TRAILER_MAGIC, 16, len(directory), zlib.crc32(directory), 0))
    lying = tmp_path / "lying.ugm"
    lying.write_bytes(PREAMBLE.pack(MAGICS["ugm"], 1, 0) + bytes(52)
                      + TRAILER.pack(TRAILER_MAGIC, 16, 10**9, 0, 0))
    assert path.stat().st_size < 300 and lying.stat().st_size == 100
    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match="outside the file"):
            load(path)
        with pytest.raises(FormatError, match="disagree with the file length"):
            load(lying)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20


def test_derived_own_files_are_not_meshes(tmp_path):
    for kind in ("ugn", "ugc"):
        p = tmp_path / f"x.{kind}"
        with ContainerWriter(p, kind, version=1) as w:
            w.add_array("cells", np.zeros((2, 16), np.float32))
        with pytest.raises(UgviewError, match=r"use the \.ugm"):
            load(p)


def test_wrong_version(tmp_path):
    write_ugm(tmp_path / "m.ugm", block_mesh((3, 3, 3)))
    raw = bytearray((tmp_path / "m.ugm").read_bytes())
    raw[8:12] = struct.pack("<I", 7)
    (tmp_path / "v.ugm").write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="version 7"):
        load(tmp_path / "v.ugm")


def test_failure_while_writing_keeps_the_old_file(tmp_path, monkeypatch):
    good = tmp_path / "m.ugm"
    write_ugm(good, block_mesh((3, 3, 3)))
    before = good.read_bytes()
    calls = []

    def failing_append(self, rows):
        calls.append(len(rows))
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return original(self, rows)

    original = ContainerWriter.append
    monkeypatch.setattr(ContainerWriter, "append", failing_append)
    with pytest.raises(UgviewError, match="disk full"):
        write_ugm(good, block_mesh())
    assert good.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ugm"]
