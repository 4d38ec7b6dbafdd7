"""The renderer interface: the registry, RenderStats, the Sink protocol, and a cancelled render in the window."""

from __future__ import annotations

import json
import queue
import threading
import time

import numpy as np
import pytest

from viewer.errors import UgviewError
from viewer.model import Camera, TransferFunction
from viewer.render.renderers import (
    Renderer,
    RenderRequest,
    choose_method,
    get_renderer,
    methods,
    register,
    render_array,
)
from viewer.render.stats import RenderStats


@pytest.fixture(scope="module")
def small():
    from viewer.preprocess.generate import demo_mesh

    return demo_mesh(3000)


# ---------------------------------------------------------------- registry
def test_registry_names_what_each_renderer_reads_and_caches():
    assert set(methods()) >= {"auto", "zsweep", "ooc", "mir"}
    for name in ("zsweep", "ooc", "mir"):
        r = get_renderer(name)
        assert isinstance(r, Renderer) and r.name == name
    assert get_renderer("mir").reads >= {"ugn", "ugm", "mesh", "tetmesh"} and get_renderer("mir").caches
    assert "ugn" not in get_renderer("zsweep").reads and get_renderer("zsweep").caches == ""
    assert get_renderer("ooc").reads >= {"ugc", "ugm"}
    with pytest.raises(UgviewError, match="unknown render method 'nope'"):
        get_renderer("nope")


def test_choose_method_auto_and_refusals():
    assert choose_method("auto", "ugc", None, None, 1 << 20) == "ooc"
    assert choose_method("auto", "ugn", 10, 10, 1 << 30) == "mir"
    assert choose_method("auto", None, None, None, 1 << 30) == "ooc"      # importable, size unknown
    assert choose_method("auto", "tetmesh", 100, 40, 1 << 20) == "zsweep"
    assert choose_method("zsweep", "ugm", 10**9, 10**8, 1) == "zsweep"    # explicit wins over the budget
    with pytest.raises(UgviewError, match="holds no vertex indices.*--method zsweep"):
        choose_method("zsweep", "ugn", 1, 1, 1)
    with pytest.raises(UgviewError, match="rendered by --method ooc"):
        choose_method("mir", "ugc", 1, 1, 1)
    with pytest.raises(UgviewError, match="unknown render method"):
        choose_method("fast", "ugm", 1, 1, 1)


def test_a_registered_renderer_is_chosen_by_name_and_must_implement_the_protocol(small):
    from viewer.render import renderers

    class Flat:
        name, reads, caches = "flat-test", frozenset({"tetmesh"}), ""

        def fits(self, kind, cells, points, memory):
            return False  # never picked by auto

        def render(self, request, sink, cancel=None, stats=None):
            st = RenderStats.of(stats)
            sink.put(0, 0, np.full((request.height, request.width, 4), 0.5, np.float32))
            sink.close()
            st.method, st.width, st.height = self.name, request.width, request.height
            return st

    with pytest.raises(TypeError):
        register(object())  # type: ignore[arg-type]
    register(Flat())
    try:
        assert "flat-test" in methods()
        assert choose_method("auto", "tetmesh", 10, 10, 1 << 30) == "zsweep"
        req = RenderRequest(small, Camera.reset_to(small.bounds), TransferFunction.default(small.scalar_range),
                            5, 3)
        img, st = render_array(get_renderer(choose_method("flat-test", "tetmesh", 1, 1, 1)), req)
        assert img.shape == (3, 5, 4) and float(img.max()) == 0.5 and st.as_dict()["method"] == "flat-test"
    finally:
        renderers._REGISTRY.pop("flat-test")


def test_every_renderer_through_the_registry_gives_the_direct_functions_image(small, tmp_path):
    from viewer.render.mir import render_mir
    from viewer.render.zsweep import render_zsweep

    cam = Camera.reset_to(small.bounds).azimuth(20)
    tf = TransferFunction.default(small.scalar_range, small.bounds)
    req = RenderRequest(small, cam, tf, 40, 30, cache_dir=tmp_path)
    z, zst = render_array(get_renderer("zsweep"), req)
    assert np.array_equal(z, render_zsweep(small, cam, tf, 40, 30))
    assert zst.method == "zsweep" and zst.tiles > 0 and zst.cache_hit is None
    m, mst = render_array(get_renderer("mir"), req)
    assert np.array_equal(m, render_mir(small, cam, tf, 40, 30, cache_dir=tmp_path / "b").image)
    assert mst.cache_hit is False and mst.segments > 0
    _, again = render_array(get_renderer("mir"), req)
    assert again.cache_hit is True
    o, ost = render_array(get_renderer("ooc"), req)  # metacells built from the TetMesh into the cache
    assert ost.cache_hit is False and ost.build_seconds > 0 and list(tmp_path.glob("*.ugc"))
    assert np.abs(o - z).max() < 1e-5
    _, ost2 = render_array(get_renderer("ooc"), req)
    assert ost2.cache_hit is True and ost2.build_seconds == 0


# ------------------------------------------------------------------- stats
def test_render_stats_keys_are_the_ones_set_and_dicts_follow_along():
    st = RenderStats(method="ooc")
    st.setdefault("metacells_read", 0)
    st["metacells_read"] += 2
    st.prefetch_hits += 1
    st["new_counter"] = 7  # no field yet: kept, written to the JSON
    assert st.as_dict() == {"method": "ooc", "metacells_read": 2, "prefetch_hits": 1, "new_counter": 7}
    assert "seconds" not in st and st.seconds == 0.0 and st.get("seconds", -1) == -1
    assert json.loads(json.dumps(st.as_dict())) == st.as_dict()
    d = {}
    live = RenderStats.of(d)
    live.cache_hit = False
    live["extra_key"] = 1
    assert d == {"cache_hit": False, "extra_key": 1} and RenderStats.of(live) is live
    for name in ("cl_device", "cl_variant", "cl_local_size", "launches", "bytes_to_device", "bytes_from_device",
                 "cache_hit", "build_seconds"):
        assert hasattr(RenderStats(), name)


def test_stats_json_of_a_zsweep_render_has_the_former_keys(small, tmp_path):
    from viewer.cli import main
    from viewer.io.ugm import write_ugm

    p = tmp_path / "m.ugm"
    write_ugm(p, small)
    st = tmp_path / "st.json"
    assert main(["render", str(p), "--method", "zsweep", "--size", "32x24", "--quiet", "--stats", str(st),
                 "-o", str(tmp_path / "a.png")]) == 0
    keys = set(json.loads(st.read_text()))
    assert keys >= {"method", "device", "cells", "tile", "width", "height", "cells_projected", "setup_seconds",
                    "seconds", "cpu_seconds", "us_per_cell", "tiles", "batches", "overflow_retries",
                    "capacity_growths", "tiles_early_out", "kernel_seconds", "seconds_with_setup", "output"}
    assert not keys & {"segments", "phases", "metacells_read", "extra"}


# -------------------------------------------------------------------- sinks
def test_every_sink_is_a_sink(tmp_path):
    from viewer.app.scheduler import QueueSink, ViewState
    from viewer.app.scheduler import RenderRequest as Job
    from viewer.render.image import ArraySink, NpySink, PngSink, Sink

    cam, tf = Camera.reset_to((0, 1, 0, 1, 0, 1)), TransferFunction.default((0, 1))
    job = Job(1, ViewState.of(cam, tf, "auto", 4, 4), "full", 4, 4)
    q: queue.Queue = queue.Queue()
    sinks = [ArraySink(4, 4), PngSink(tmp_path / "a.png", 4, 4), NpySink(tmp_path / "a.npy", 4, 4),
             QueueSink(q, job, (0, 0, 0))]
    for s in sinks:
        assert isinstance(s, Sink), type(s).__name__
        s.abort()
    assert not list(tmp_path.iterdir())              # aborted file sinks leave nothing
    sinks[-1].put(0, 0, np.zeros((4, 4, 4), np.float32))
    assert q.empty()                                 # an aborted queue sink posts nothing more


@pytest.mark.parametrize("method", ["ooc", "mir"])
def test_cancelling_a_render_in_the_window_is_a_clean_cancel(method, small, tmp_path, monkeypatch):
    """The camera moves while a real renderer streams tiles to the window: the stale render stops
    with 'cancelled' (its sink aborted), never 'render failed', and the new view is rendered."""
    from viewer.app.backend import RenderBackend
    from viewer.app.scene import Scene
    from viewer.app.scheduler import FULL, Scheduler, ViewState
    from viewer.io.ugm import write_ugm

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = tmp_path / "m.ugm"
    write_ugm(path, small)
    backend = RenderBackend(Scene.from_mesh(small, path), tf_edits_use_mir=False)
    reached, gate = threading.Event(), threading.Event()

    def gated(req, sink, cancel, stats, on_progress):  # the real backend; the first full progress waits
        def progress(done, total):
            on_progress(done, total)
            if req.level == FULL and not reached.is_set():
                reached.set()
                gate.wait(20)
        return backend(req, sink, cancel, stats, progress)

    sched = Scheduler(gated, coarse_factor=4, settle=0.0)
    posted = []
    put = sched.messages.put
    monkeypatch.setattr(sched.messages, "put", lambda m, *a, **k: (posted.append(m), put(m, *a, **k)))
    cam = Camera.reset_to(small.bounds)
    tf = TransferFunction.default(small.scalar_range, small.bounds)
    try:
        a = ViewState.of(cam, tf, method, 96, 96)
        sched.set_view(a)
        t_end = time.perf_counter() + 120
        while not reached.is_set():
            assert time.perf_counter() < t_end, "the full render never reported progress"
            sched.drain()                               # as the window does: drain, then tick
            sched.tick()
            time.sleep(0.01)
        gen_a = sched.job[1].generation
        b = ViewState.of(cam.copy().azimuth(40), tf, method, 96, 96)
        sched.set_view(b)                               # the camera moved mid-render
        gate.set()
        while sched.shown_full != b:
            assert time.perf_counter() < t_end, f"scheduler: timed out ({sched.last_error})"
            sched.drain()                               # as the window does: drain, then tick
            sched.tick()
            time.sleep(0.01)
        kinds_a = [m.kind for m in posted if m.generation == gen_a]
        assert "cancelled" in kinds_a and "failed" not in kinds_a and "done" not in kinds_a
        assert not [m for m in posted if m.kind == "failed"], [m.text for m in posted if m.kind == "failed"]
        assert sched.last_error == ""
    finally:
        gate.set()
        sched.close()
        backend.close()


# ------------------------------------------------- the command line around the cache
def test_print_entry_composite_last_and_the_cache_command(small, tmp_path, capsys):
    from viewer.cli import main
    from viewer.io.ugm import write_ugm
    from viewer.render.image import read_png

    p = tmp_path / "m.ugm"
    write_ugm(p, small)
    c = str(tmp_path / "c")
    tf2 = TransferFunction.default(small.scalar_range, small.bounds).with_colormap("Viridis")
    tf2.save(tmp_path / "tf2.json")
    common = [str(p), "--method", "mir", "--size", "32x24", "--cache", c]
    assert main(["render", *common, "--print-entry", "-o", str(tmp_path / "a.png")]) == 0
    entry = capsys.readouterr().out.strip()
    assert entry.endswith(".mir") and (tmp_path / "c" / entry.split("/")[-1]).exists() and "\n" not in entry
    assert main(["render", *common, "--azimuth", "40", "-o", str(tmp_path / "b.png")]) == 0
    out = capsys.readouterr().out
    assert "cache miss" in out and entry not in out
    assert main(["render", *common, "-o", str(tmp_path / "a2.png")]) == 0  # the first view again: a hit
    assert "cache hit" in capsys.readouterr().out
    # --last is the entry used last (the hit above), not the one made last
    assert main(["composite", "--last", "--cache", c, "--tf", str(tmp_path / "tf2.json"), "--quiet",
                 "-o", str(tmp_path / "last.png")]) == 0
    assert main(["composite", entry, "--tf", str(tmp_path / "tf2.json"), "--quiet",
                 "-o", str(tmp_path / "named.png")]) == 0
    assert np.array_equal(read_png(tmp_path / "last.png"), read_png(tmp_path / "named.png"))
    for argv in (["composite", "--tf", str(tmp_path / "tf2.json"), "-o", str(tmp_path / "x.png")],
                 ["composite", entry, "--last", "--tf", str(tmp_path / "tf2.json"), "-o", str(tmp_path / "x.png")],
                 ["composite", "--last", "--cache", str(tmp_path / "empty"), "--tf", str(tmp_path / "tf2.json"),
                  "-o", str(tmp_path / "x.png")],
                 ["render", str(p), "--method", "zsweep", "--print-entry", "-o", str(tmp_path / "x.png")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("ugview: error: ") and err.count("\n") == 1
    assert not (tmp_path / "x.png").exists()

    (tmp_path / "c" / "notes.txt").write_text("not ugview's")
    assert main(["cache", "--cache", c]) == 0
    listing = capsys.readouterr().out
    assert listing.count("MIR entry") == 2 and "normalized cells" in listing and "UGVIEW_CACHE_MAX" in listing
    assert "notes.txt" not in listing
    assert main(["cache", "--cache", c, "--clear"]) == 0
    assert "removed 3 files" in capsys.readouterr().out
    assert sorted(f.name for f in (tmp_path / "c").iterdir()) == ["notes.txt"]
