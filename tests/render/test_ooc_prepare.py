"""Per-read work of out-of-core ZSweep: a metacell's checksum is verified the first time a file
object reads it (not again after an eviction)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

import viewer.io.ugc as ugc
from viewer.errors import FormatError
from viewer.io.ugc import MetacellFile
from viewer.preprocess import generate
from viewer.preprocess.metacells import build_metacells


@pytest.fixture(scope="module")
def ugc_path(tmp_path_factory):
    mesh = generate.holed_mesh(6)
    path = tmp_path_factory.mktemp("prep") / "h.ugc"
    build_metacells(mesh, path, vertices_per_metacell=12, progress=False)
    return mesh, path


def test_checksum_verified_once_per_file_object(ugc_path, monkeypatch):
    _, path = ugc_path
    calls = []
    crc32 = zlib.crc32
    monkeypatch.setattr(ugc.zlib, "crc32", lambda b: calls.append(1) or crc32(b))
    with MetacellFile(path) as f:
        calls.clear()  # (opening checks the header's arrays)
        first = f.read(1, reuse=True).cells.copy()
        again = f.read(1, reuse=True).cells
        assert np.array_equal(first, again) and len(calls) == 1
        f.read(2)
        assert len(calls) == 2
    with MetacellFile(path) as f:  # a new file object verifies again
        calls.clear()
        f.read(1)
        assert len(calls) == 1


def test_a_corrupt_metacell_is_still_named_on_its_first_read(ugc_path, tmp_path):
    _, src = ugc_path
    path = tmp_path / "bad.ugc"
    path.write_bytes(src.read_bytes())
    with MetacellFile(path) as f:
        at = f._data_offset + int(f.index["offset"][3]) + 5
    data = bytearray(path.read_bytes())
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with MetacellFile(path) as f, pytest.raises(FormatError, match="metacell 3 "):
        f.read(3)


def _mapped(a: np.ndarray) -> bool:
    import mmap

    while isinstance(a, np.ndarray):
        a = a.base
    if isinstance(a, memoryview):
        a = a.obj
    return isinstance(a, mmap.mmap)


def test_mapped_copies_equal_aligned_and_unshared():
    from viewer.render.ooc import mapped_copies

    src = [np.arange(13, dtype=np.float32).reshape(13, 1), np.arange(7, dtype=np.uint16),
           np.zeros((0, 4), np.int32), np.arange(5, dtype=np.int64)]
    out = mapped_copies(*src)
    for a, b in zip(src, out, strict=True):
        assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
        assert b.ctypes.data % 16 == 0 and _mapped(b)
    out[1][0] = 99
    assert src[1][0] == 0


def test_prepared_metacells_live_in_maps_of_their_own(ugc_path):
    from viewer.model import Camera
    from viewer.render.ooc import prepare, trim_heap

    mesh, path = ugc_path
    with MetacellFile(path) as f:
        p = prepare(f, 1, Camera.reset_to(mesh.bounds), 8, 40, 30)
    assert all(_mapped(a) for a in (p.eye, p.cells, p.by_tile, p.offsets))
    # the eye vertices apart: a tile's run may keep them while the rest is evicted
    assert not np.may_share_memory(p.eye, p.cells)
    trim_heap()  # callable everywhere (a no-op without glibc)


def test_mapped_copies_fall_back_to_heap_copies_without_maps(monkeypatch):
    import mmap

    from viewer.render.ooc import mapped_copies

    def refuse(*args, **kwargs):
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(mmap, "mmap", refuse)
    src = np.arange(10, dtype=np.uint16)
    (out,) = mapped_copies(src)
    assert np.array_equal(out, src) and not np.shares_memory(out, src) and out.base is None
