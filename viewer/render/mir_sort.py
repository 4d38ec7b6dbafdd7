"""MIR step 2 on the device: records collected and sorted in device memory (the gpu variant).

When the kernel variant is ``gpu`` and the projected records fit the device (twice, for the
sort's double buffer, within :func:`device_sort_budget`), :func:`viewer.render.mir_build.build_entry`
appends every batch to one device buffer (:class:`DeviceRecords`) instead of the host's external
merge sort, sorts it there with ``kernels/mir_sort.cl`` (a stable LSD radix sort of the 64-bit
key, passes with one digit skipped, then runs of equal keys in the canonical order of
:func:`viewer.render.mir_build.canonical_ties`), streams it back in pieces into the cache entry
(bitwise the entry the host sort writes) and hands the sorted buffer to the
:class:`~viewer.render.mir.MirView`, which composites from it without uploading the records again.

If the records outgrow the buffer (the count is an estimate), what is there is read back in
pieces and the host's external sort takes over with the rest: nothing is dropped, the entry is
the same.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from viewer.render.mir_cache import RECORD

BLOCK = 16384  # records per work-group in rs_count / rs_scatter
HEADROOM = 1.3  # buffer capacity / expected records


def device_sort_budget(runtime: Any) -> int:
    """Bytes of records the device sort may hold: the records and the sort's second buffer must fit
    a quarter of the device's memory each, and one allocation."""
    return min(int(runtime.max_alloc), int(runtime.global_mem) // 4)


def wanted(runtime: Any, expected: int) -> bool:
    """Sort on the device: the gpu variant, and the expected records (with headroom) fit."""
    return (getattr(runtime, "variant", "cpu") == "gpu" and expected > 0
            and int(expected * HEADROOM) * RECORD.itemsize <= device_sort_budget(runtime))


class DeviceRecords:
    """Records appended into one device buffer, sorted there, read back in pieces."""

    def __init__(self, runtime: Any, capacity: int) -> None:
        self.rt = runtime
        self.capacity = int(capacity)
        self.buf = runtime.buffer(self.capacity * RECORD.itemsize)
        self.n = 0
        self.passes = 0  # scatter passes run by the last sort

    @classmethod
    def for_expected(cls, runtime: Any, expected: int) -> DeviceRecords:
        return cls(runtime, max(1024, int(expected * HEADROOM)))

    def append(self, recs: np.ndarray) -> bool:
        """Add ``recs``; False (and nothing added) when they do not fit."""
        if self.n + len(recs) > self.capacity:
            return False
        if len(recs):
            self.rt.write(self.buf, np.ascontiguousarray(recs), dst_offset=self.n * RECORD.itemsize)
            self.n += len(recs)
        return True

    def read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty(max(0, min(stop, self.n) - start), RECORD)
        if len(out):
            self.rt.read(out, self.buf, src_offset=start * RECORD.itemsize)
        return out

    def pieces(self, size: int) -> Iterator[np.ndarray]:
        for s in range(0, self.n, max(1, size)):
            yield self.read(s, s + size)

    def sort(self, pixels: int) -> None:
        """Sort the records by key, stably, ties in the canonical order. ``pixels``: the image's
        pixel count (key bits above it are zero: their passes are not run)."""
        n = self.n
        if n < 2:
            return
        rt, L = self.rt, 64
        blocks = -(-n // BLOCK)
        hist = rt.buffer(4 * 256 * blocks)
        skip_buf = rt.buffer(4)
        tmp = rt.buffer(n * RECORD.itemsize)
        count = rt.kernel("mir_sort", "rs_count")
        scan = rt.kernel("mir_sort", "rs_scan")
        scatter = rt.kernel("mir_sort", "rs_scatter")
        top = 32 + max(1, int(pixels - 1).bit_length())  # key bits in use: z_front's 32, the pixel's
        src, dst = self.buf, tmp
        skip = np.zeros(1, np.uint32)
        self.passes = 0
        with rt.launch_lock:
            for shift in range(0, top, 8):
                args = (np.uint32(n), np.int32(shift), np.uint32(BLOCK))
                rt.launch(count, (blocks * L,), (L,), src, *args, hist)
                rt.launch(scan, (L,), (L,), hist, np.uint32(blocks), np.uint32(n), skip_buf)
                rt.read(skip, skip_buf)
                if skip[0]:
                    continue  # every record has the same digit here
                rt.launch(scatter, (blocks * L,), (L,), src, dst, *args, hist)
                src, dst = dst, src
                self.passes += 1
            runs = rt.buffer(4 * n)
            g = (-(-n // L) * L,)
            rt.launch(rt.kernel("mir_sort", "rs_runs"), g, (L,), src, np.uint32(n), runs)
            rt.launch(rt.kernel("mir_sort", "rs_ties"), g, (L,), src, np.uint32(n), runs)
            rt.queue.finish()
        self.buf = src
