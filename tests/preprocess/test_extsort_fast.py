"""The external sort's fast stable order and its pipeline stage helper."""

import threading

import numpy as np
import pytest

from viewer.preprocess.extsort import background, external_sort, stable_argsort


@pytest.mark.parametrize("dtype, high", [(np.uint64, 1 << 40), (np.int64, 1000), (np.uint32, 7),
                                         (np.uint64, 1 << 63), (np.int64, -5)])
def test_stable_argsort_is_the_stable_argsort(dtype, high):
    rng = np.random.default_rng(1)
    keys = (rng.integers(0, high, 5000, dtype=np.uint64) if high > 0
            else rng.integers(high, 5, 5000)).astype(dtype)  # ties; a key too wide; negative keys
    assert np.array_equal(stable_argsort(keys), np.argsort(keys, kind="stable"))


def test_background_raises_the_producers_error_and_stops_it():
    def bad():
        yield 1
        raise ValueError("boom")

    out = []
    with pytest.raises(ValueError, match="boom"):
        for x in background(bad()):
            out.append(x)
    assert out == [1]
    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    gen = background(endless())
    assert next(gen) == 0
    gen.close()  # the consumer stops early: the producer is closed and joined
    assert closed.is_set()


def test_sort_through_background_stages_is_stable(tmp_path):
    rec = np.zeros(20000, dtype=[("k", "<u8"), ("i", "<u4")])
    rec["k"] = np.random.default_rng(0).integers(0, 300, len(rec))
    rec["i"] = np.arange(len(rec))
    chunks = background(iter(np.array_split(rec, 17)))
    out = np.concatenate(list(external_sort(chunks, lambda r: r["k"], 64 << 10, tmp_path)))
    assert np.array_equal(out, rec[np.argsort(rec["k"], kind="stable")])


@pytest.mark.parametrize("n, memory", [(1000, 1 << 20), (50_000, 64 << 10), (200_000, 16 << 10)])
def test_plain_values_sort_as_they_are(tmp_path, n, memory):
    """key=None: integers sorted in place, one run in memory, several runs, and several merge
    passes (a run of 2048 values, fan-in 2 at 16 KiB); runs removed afterwards."""
    rng = np.random.default_rng(3)
    values = rng.integers(0, 1 << 50, n, dtype=np.uint64)
    values[::7] = values[0]  # ties
    chunks = np.array_split(values, 13)
    out = list(external_sort(iter(chunks), None, memory, tmp_path, out_records=3000))
    assert np.array_equal(np.concatenate(out), np.sort(values))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(TypeError, match="plain integers"):
        list(external_sort([np.zeros(3, [("a", "<u4")])], None, memory, tmp_path))
