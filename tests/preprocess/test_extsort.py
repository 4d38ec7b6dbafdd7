"""External merge sort: against np.sort, stability, edge cases, temporary files, passes."""

from __future__ import annotations

import numpy as np
import pytest

from viewer.preprocess import extsort
from viewer.preprocess.extsort import external_sort, pack_key, sortable_f32

REC = np.dtype([("pixel", "<u4"), ("z_front", "<f4"), ("z_back", "<f4"), ("s_front", "<f4"), ("s_back", "<f4")])


def _records(n: int, n_keys: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.zeros(n, REC)
    r["pixel"] = rng.integers(0, n_keys, n)
    r["z_front"] = rng.normal(size=n).astype(np.float32)
    r["s_back"] = np.arange(n, dtype=np.float32)  # input position, to check stability
    return r


def _chunks(a: np.ndarray, step: int) -> list[np.ndarray]:
    return [a[i:i + step] for i in range(0, len(a), step)]


def _pixel_depth_key(r: np.ndarray) -> np.ndarray:
    return pack_key(r["pixel"], sortable_f32(r["z_front"]))


def _sort(a: np.ndarray, memory: int, tmp_path, step: int = 1000, key=_pixel_depth_key) -> np.ndarray:
    parts = list(external_sort(_chunks(a, step), key, memory, tmp_path))
    assert list(tmp_path.iterdir()) == []  # temporaries always removed
    return np.concatenate(parts) if parts else np.empty(0, a.dtype)


@pytest.mark.parametrize(("n", "memory"), [(3_000, 1 << 10), (20_000, 40 << 10), (20_000, 1 << 30)])
def test_matches_numpy_sort(tmp_path, n, memory):
    a = _records(n, 300)
    out = _sort(a, memory, tmp_path)
    ref = a[np.lexsort((a["z_front"], a["pixel"]))]
    assert np.array_equal(out, ref)


def test_stable_for_equal_keys(tmp_path):
    a = _records(30_000, 7, seed=3)  # few distinct keys: long runs of equal keys across run borders
    out = _sort(a, 20 << 10, tmp_path, key=lambda r: r["pixel"])
    ref = a[np.argsort(a["pixel"], kind="stable")]
    assert np.array_equal(out["pixel"], ref["pixel"])
    assert np.array_equal(out["s_back"], ref["s_back"])  # input order kept within equal keys


def test_all_equal_keys_many_runs(tmp_path):
    a = _records(5_000, 1)
    out = _sort(a, 2 << 10, tmp_path, step=77, key=lambda r: r["pixel"])
    assert np.array_equal(out["s_back"], np.arange(5_000, dtype=np.float32))


def test_empty_and_single(tmp_path):
    assert _sort(np.empty(0, REC), 1 << 20, tmp_path).size == 0
    assert list(external_sort([], _pixel_depth_key, 1 << 20, tmp_path)) == []
    one = _records(1, 5)
    assert np.array_equal(_sort(one, 1, tmp_path), one)


def test_budget_smaller_than_one_record(tmp_path):
    a = _records(300, 50, seed=5)
    out = _sort(a, 1, tmp_path, step=17)
    assert np.array_equal(out["pixel"], np.sort(a["pixel"]))


def test_multi_pass_merge(tmp_path, monkeypatch):
    monkeypatch.setattr(extsort, "MAX_FAN_IN", 4)
    a = _records(10_000, 1000, seed=9)
    out = _sort(a, 4 << 10, tmp_path, step=333, key=lambda r: r["pixel"])  # ~100 runs, 4 per pass
    ref = a[np.argsort(a["pixel"], kind="stable")]
    assert np.array_equal(out, ref)


def test_fits_one_run_writes_no_files(tmp_path, monkeypatch):
    made = []
    real = extsort._RunStore.__init__

    def spy(self, d):
        made.append(d)
        real(self, d)

    monkeypatch.setattr(extsort._RunStore, "__init__", spy)
    a = _records(1000, 10)
    _sort(a, 1 << 24, tmp_path)
    assert made == []


def test_temporaries_removed_on_exception(tmp_path):
    a = _records(5_000, 100)

    def failing():
        yield from _chunks(a, 500)
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        list(external_sort(failing(), _pixel_depth_key, 2 << 10, tmp_path))
    assert list(tmp_path.iterdir()) == []
    gen = external_sort(_chunks(a, 500), _pixel_depth_key, 2 << 10, tmp_path)
    next(gen)  # consumer stops early
    assert len(list(tmp_path.iterdir())) == 1
    gen.close()
    assert list(tmp_path.iterdir()) == []


def test_sortable_f32_orders_like_float():
    x = np.random.default_rng(1).normal(scale=1e3, size=10_000).astype(np.float32)
    x[:4] = [np.inf, -np.inf, 0.0, -0.0]
    u = sortable_f32(x)
    assert u.dtype == np.uint32
    assert np.array_equal(x[np.argsort(u, kind="stable")], np.sort(x))


def test_pack_key_orders_hi_then_lo():
    hi = np.array([2, 1, 1, 0], np.uint32)
    lo = np.array([0, 4_000_000_000, 3, 9], np.uint32)
    assert np.argsort(pack_key(hi, lo)).tolist() == [3, 2, 1, 0]
