"""The render commands' allocator setting follows the method: 1 MiB mmap threshold (the bound
out of core needs) except for --method mir (64 MiB: fewer fresh mmaps, less system time)."""

from __future__ import annotations

import argparse
import ctypes

import pytest

import viewer.cli as cli
import viewer.render.ooc as ooc


class FakeLibc:
    def __init__(self) -> None:
        self.calls: list[tuple[int, int]] = []

    def mallopt(self, param: int, value: int) -> int:
        self.calls.append((param, value))
        return 1


@pytest.mark.parametrize("method, threshold", [("mir", ooc.MIR_MMAP_THRESHOLD), ("ooc", 1 << 20),
                                               ("zsweep", 1 << 20), ("auto", 1 << 20), (None, 1 << 20)])
def test_threshold_per_method(monkeypatch, method, threshold):
    import viewer.progress as progress

    monkeypatch.setattr(progress, "_quiet", progress._quiet)  # restored after the test
    fake = FakeLibc()
    monkeypatch.setattr(ctypes, "CDLL", lambda name: fake)
    monkeypatch.setattr(ooc, "_ALLOCATOR_SET", None)
    cli._process_settings(argparse.Namespace(command="render", method=method, quiet=True))
    assert (ooc._M_MMAP_THRESHOLD, threshold) in fake.calls
    assert (ooc._M_ARENA_MAX, 2) in fake.calls
    # once per process: a second call changes nothing
    fake.calls.clear()
    assert ooc.limit_allocator_slack("mir") is True and fake.calls == []
