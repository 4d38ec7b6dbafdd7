"""Out-of-core ZSweep: oracle, agreement with in-core ZSweep, ownership, prefetch stats, errors."""

from __future__ import annotations

import os

import numpy as np
import pytest
from oracle import render_reference

from viewer.errors import FormatError, UgviewError
from viewer.model import Camera, TransferFunction
from viewer.preprocess import generate
from viewer.preprocess.metacells import build_metacells

pytest.importorskip("pyopencl")

from test_zsweep import CASES, TOL  # noqa: E402

from viewer.io.ugc import MetacellFile  # noqa: E402
from viewer.render.ooc import render_ooc  # noqa: E402
from viewer.render.zsweep import render_zsweep  # noqa: E402

STAT_KEYS = ("metacells_total", "metacells_read", "max_resident_metacells", "bytes_read", "prefetch_hits",
             "prefetch_waits_seconds")


@pytest.fixture(scope="module")
def ugc_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("ugc")


def metacells_of(mesh, folder, name, per=12):
    path = folder / f"{name}.ugc"
    if not path.exists():
        build_metacells(mesh, path, vertices_per_metacell=per, progress=False)
    return path


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_oracle(case, ugc_dir, cl_variant):
    name, mesh, cam, tf, size = case
    path = metacells_of(mesh, ugc_dir, name.split("-")[0])
    ref = render_reference(mesh, cam, tf, size, size + 3)
    st: dict = {}
    got = render_ooc(path, cam, tf, size, size + 3, tile=8, stats=st)
    assert np.abs(got - ref).max() < TOL
    assert all(k in st for k in STAT_KEYS)
    assert st["metacells_total"] == len(MetacellFile(path).index)


@pytest.mark.parametrize("prefetch", [0, 1, 3])
def test_same_image_as_in_core_and_cells_counted_once(prefetch, ugc_dir):
    mesh = generate.demo_mesh(3000)
    path = metacells_of(mesh, ugc_dir, "demo", per=60)
    assert len(MetacellFile(path).index) > 8
    cam = Camera.reset_to(mesh.bounds).azimuth(35).elevation(25)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    st_in: dict = {}
    st_out: dict = {}
    a = render_zsweep(mesh, cam, tf, 40, 30, tile=10, stats=st_in)
    b = render_ooc(path, cam, tf, 40, 30, tile=10, prefetch=prefetch, stats=st_out)
    # the same packed cells in the same sweep order: bitwise the same segments
    assert np.abs(a - b).max() < 1e-6
    # each (cell, tile) projected once although cells repeat across metacells
    assert st_out["projected_cells"] == st_in["cells_projected"]
    index_cells = int(MetacellFile(path).index["n_cells"].sum())
    assert index_cells > mesh.n_cells  # cells do repeat
    assert st_out["metacells_read"] >= st_out["metacells_total"]
    assert st_out["bytes_read"] >= MetacellFile(path).data_bytes
    if prefetch:
        assert st_out["prefetch_hits"] > 0


def test_small_budget_rereads_and_stays_correct(ugc_dir):
    mesh = generate.demo_mesh(3000)
    path = metacells_of(mesh, ugc_dir, "demo", per=60)
    cam = Camera.reset_to(mesh.bounds).azimuth(-20).elevation(10)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    big: dict = {}
    small: dict = {}
    a = render_ooc(path, cam, tf, 32, 32, tile=8, memory=8 << 20, stats=big)
    b = render_ooc(path, cam, tf, 32, 32, tile=8, memory=5 << 18, stats=small)
    assert np.abs(a - b).max() < 1e-6
    assert small["metacells_read"] > big["metacells_read"] == big["metacells_total"]
    assert small["max_resident_metacells"] < big["max_resident_metacells"]


def test_budget_below_largest_metacell_is_a_clear_error(ugc_dir):
    mesh = generate.holed_mesh(6)
    path = metacells_of(mesh, ugc_dir, "holed-big", per=10_000)
    cam = Camera.reset_to(mesh.bounds)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    with pytest.raises(UgviewError, match="vertices-per-metacell"):
        render_ooc(path, cam, tf, 16, 16, tile=8, memory=8 * 8 * 64 * 16 + 1000)


def test_corrupt_metacell_is_named(tmp_path):
    mesh = generate.holed_mesh(6)
    path = tmp_path / "h.ugc"
    build_metacells(mesh, path, vertices_per_metacell=12, progress=False)
    f = MetacellFile(path)
    k = len(f.index) // 2
    at = f._data_offset + int(f.index["offset"][k]) + 5
    f.close()
    with open(path, "r+b") as fh:
        fh.seek(at)
        byte = fh.read(1)
        fh.seek(at)
        fh.write(bytes([byte[0] ^ 0xFF]))
        fh.flush()
        os.fsync(fh.fileno())
    cam = Camera.reset_to(mesh.bounds)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    with pytest.raises(FormatError, match=f"metacell {k} "):
        render_ooc(path, cam, tf, 16, 16, tile=8)


def test_command_line_errors_and_render(tmp_path):
    """``ugview render --method ooc``: a corrupt metacell and a too-small budget are one-line errors (exit 2)."""
    import subprocess
    import sys

    mesh = generate.holed_mesh(6)
    path = tmp_path / "h.ugc"
    build_metacells(mesh, path, vertices_per_metacell=12, progress=False)
    run = lambda *a: subprocess.run([sys.executable, "-m", "viewer.cli", "render", str(path), "--method", "ooc",  # noqa: E731
                                     "--size", "24x24", "--tile", "8", "--quiet", *a], capture_output=True,
                                    text=True, timeout=120)
    ok = run("--stats", str(tmp_path / "st.json"), "-o", str(tmp_path / "ok.png"))
    assert ok.returncode == 0, ok.stderr
    import json

    st = json.loads((tmp_path / "st.json").read_text())
    assert st["method"] == "ooc" and all(k in st for k in STAT_KEYS)
    small = run("--memory", "70K", "-o", str(tmp_path / "small.png"))
    assert small.returncode == 2 and "vertices-per-metacell" in small.stderr
    errors = [ln for ln in small.stderr.splitlines() if not ln.startswith("ugview: warning:")]  # 70K -> 1M
    assert len(errors) == 1 and not (tmp_path / "small.png").exists()
    f = MetacellFile(path)
    k = 1
    at = f._data_offset + int(f.index["offset"][k]) + 3
    f.close()
    with open(path, "r+b") as fh:
        fh.seek(at)
        b = fh.read(1)
        fh.seek(at)
        fh.write(bytes([b[0] ^ 0x55]))
    bad = run("-o", str(tmp_path / "bad.png"))
    assert bad.returncode == 2 and f"metacell {k} " in bad.stderr and not (tmp_path / "bad.png").exists()


def test_deep_layers_overflow_grows_strips_and_never_drops(monkeypatch, ugc_dir):
    """Out of core the strips' lists grow in place, also in a tile's last (final) launch."""
    import viewer.render.ooc as ooc

    monkeypatch.setattr(ooc, "CAPACITY", 8)
    mesh = generate.layers(120)
    cam = Camera.reset_to(mesh.bounds).elevation(12).azimuth(8)
    tf = TransferFunction(color=[[0, 1, 0, 0], [1, 0, 0, 1]], opacity=[[0, 0.01], [1, 0.04]], unit_distance=1.0)
    st: dict = {}
    got = render_ooc(metacells_of(mesh, ugc_dir, "layers", per=400), cam, tf, 12, 12, tile=12, stats=st)
    ref = render_reference(mesh, cam, tf, 12, 12)
    assert st["capacity_growths"] > 0
    assert np.abs(got - ref).max() < TOL


def test_pooled_lists_follow_the_mean_depth_not_the_deepest_pixel(monkeypatch, ugc_dir):
    """On CPU drivers out of core a strip's pending lists are one pool: a deep stack seen small in
    a big tile needs no growth there, where per-pixel lists of the same capacity (in core) grow."""
    import viewer.render.ooc as ooc
    import viewer.render.zsweep as zs
    from viewer.render.cl import get_runtime
    from viewer.render.sweep import pooled_lists
    from viewer.render.zsweep import render_zsweep

    if not pooled_lists(get_runtime(), indexed=False):
        pytest.skip("pooled lists are for CPU drivers")
    monkeypatch.setattr(ooc, "CAPACITY", 32)
    monkeypatch.setattr(zs, "CAPACITY", 32)
    mesh = generate.layers(120)
    cam = Camera.reset_to(mesh.bounds).elevation(12).azimuth(8).dolly(0.3)  # the stack covers few pixels
    tf = TransferFunction(color=[[0, 1, 0, 0], [1, 0, 0, 1]], opacity=[[0, 0.01], [1, 0.04]], unit_distance=1.0)
    st_ooc: dict = {}
    st_in: dict = {}
    got = render_ooc(metacells_of(mesh, ugc_dir, "layers", per=400), cam, tf, 40, 40, tile=40, stats=st_ooc)
    inc = render_zsweep(mesh, cam, tf, 40, 40, tile=40, stats=st_in)
    ref = render_reference(mesh, cam, tf, 40, 40)
    covered = (ref[..., 3] > 0).mean()
    assert 0.02 < covered < 0.5
    assert st_in["capacity_growths"] > 0 and st_ooc["capacity_growths"] == 0
    assert np.abs(got - ref).max() < TOL and np.abs(inc - ref).max() < TOL


def test_int32_local_ids_give_the_same_image(monkeypatch, ugc_dir):
    """Prepared metacells hold uint16 local ids where they fit, int32 past 65,536: both agree."""
    import viewer.render.ooc as ooc

    mesh = generate.demo_mesh(3000)
    path = metacells_of(mesh, ugc_dir, "demo", per=60)
    cam = Camera.reset_to(mesh.bounds).azimuth(35).elevation(25)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    small = render_ooc(path, cam, tf, 40, 30, tile=10)
    assert ooc.index_dtype(1 << 16) == np.uint16 and ooc.index_dtype((1 << 16) + 1) == np.int32
    monkeypatch.setattr(ooc, "index_dtype", lambda n: np.dtype(np.int32))
    wide = render_ooc(path, cam, tf, 40, 30, tile=10)
    np.testing.assert_array_equal(small, wide)


@pytest.mark.parametrize("group", [0, 1, 2, 3])
def test_interleaved_strips_give_the_in_core_image(monkeypatch, ugc_dir, group):
    """On CPU drivers a tile's strips interleave in groups of GROUP rows (the kernel maps a job's rows
    to image rows): every grouping and strip count gives in-core's image bit for bit, also where the
    lists grow (a strip overflowing with one cell, its jobs re-run) and in a last band shorter than
    the tile."""
    import viewer.render.ooc as ooc
    import viewer.render.sweep as sweep
    from viewer.render.cl import get_runtime

    if sweep._serial(get_runtime()) is False:
        pytest.skip("interleaved strips are for the cpu variant")
    monkeypatch.setattr(sweep, "GROUP", group)
    mesh = generate.demo_mesh(3000)
    path = metacells_of(mesh, ugc_dir, "demo", per=60)
    cam = Camera.reset_to(mesh.bounds).azimuth(35).elevation(25)
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    ref = render_zsweep(mesh, cam, tf, 40, 30, tile=10)
    for strips in (2, 3):
        monkeypatch.setattr(sweep, "compute_units", lambda rt, s=strips: s)
        st: dict = {}
        got = render_ooc(path, cam, tf, 40, 30, tile=13, stats=st)  # 30 rows: a last band of 4
        np.testing.assert_array_equal(got, ref)
    monkeypatch.setattr(ooc, "CAPACITY", 1)  # growths: a strip parks its slot, its jobs run again
    st = {}
    got = render_ooc(path, cam, tf, 40, 30, tile=13, stats=st)
    assert st["capacity_growths"] > 0
    np.testing.assert_array_equal(got, ref)


def _small_in_the_middle(ugc_dir):
    """A demo mesh's metacells and a camera that leaves most of the image's tiles empty."""
    mesh = generate.demo_mesh(3000)
    path = metacells_of(mesh, ugc_dir, "demo", per=60)
    cam = Camera.reset_to(mesh.bounds).azimuth(35).elevation(25).dolly(0.4)  # small in the middle
    return mesh, path, cam, TransferFunction.default(mesh.scalar_range, mesh.bounds)


def test_empty_tiles_queue_no_launch(ugc_dir):
    """A tile that no cell meets is transparent without a kernel launch; the image is in-core's."""
    mesh, path, cam, tf = _small_in_the_middle(ugc_dir)
    st: dict = {}
    got = render_ooc(path, cam, tf, 60, 60, tile=10, stats=st)
    ref = render_zsweep(mesh, cam, tf, 60, 60, tile=10)
    np.testing.assert_array_equal(got, ref)
    empty = sum(1 for y in range(0, 60, 10) for x in range(0, 60, 10) if not ref[y:y + 10, x:x + 10, 3].any())
    assert empty >= 8
    assert st["launches"] < st["tiles"] // 2  # (every tile queued a launch before: >= tiles)
    assert (got[..., 3] == 0).sum() > 0


def test_empty_tiles_do_not_pile_up_behind_a_launch(monkeypatch, ugc_dir):
    """Empty tiles launch nothing, so nothing waits for the launches in flight: the tiles finished
    behind one are bounded (sweep.QUEUED_MAX), not the whole image's empty tiles (8192 x 8192 of the
    demo out of core held +160 MB of them); the image stays in-core's."""
    from viewer.render import sweep

    monkeypatch.setattr(sweep, "QUEUED_MAX", 3)
    longest = [0]
    finish = sweep.TileSweeper.finish

    def counting(self):
        finish(self)
        longest[0] = max(longest[0], len(self.queue))

    monkeypatch.setattr(sweep.TileSweeper, "finish", counting)
    mesh, path, cam, tf = _small_in_the_middle(ugc_dir)
    st: dict = {}
    got = render_ooc(path, cam, tf, 160, 160, tile=8, stats=st)
    np.testing.assert_array_equal(got, render_zsweep(mesh, cam, tf, 160, 160, tile=8))
    assert st["launches"] < st["tiles"] // 2  # mostly empty tiles
    assert 0 < longest[0] <= 3


@pytest.mark.parametrize("ids", [np.uint16, np.int32])
def test_take_merges_runs_the_same_both_ways(monkeypatch, ids):
    """take() of several runs: through the concatenated eyes or run by run then permuted
    (ooc.EYES_PER_CELL picks), the same packed cells and fronts, in front order."""
    from viewer.render import ooc

    rng = np.random.default_rng(5)

    def runs():
        out = []
        for k in range(5):
            nv = int(rng.integers(20, 60))
            eye = rng.random((nv, 4)).astype(np.float32)
            front = np.sort(rng.random(int(rng.integers(5, 40))).astype(np.float32))
            cells = rng.integers(0, nv, (len(front), 4)).astype(ids)
            out.append(ooc.Run(eye=eye, cells=cells, front=front, k=k))
        return out

    state = rng.bit_generator.state
    results = []
    for per_cell in (0, 10 ** 6):  # 0: always run by run; huge: always through the concatenation
        rng.bit_generator.state = state
        monkeypatch.setattr(ooc, "EYES_PER_CELL", per_cell)
        rs = runs()
        packed, front = ooc.take(rs, 0.6)
        results.append((packed.copy(), front.copy()))
    assert len(results[0][1]) > 10
    assert (np.diff(results[0][1]) >= 0).all()
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_array_equal(results[0][1], results[1][1])
