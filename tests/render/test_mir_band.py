"""The banded MIR build (viewer/render/mir_band.py) writes the host path's entry byte for byte and
the same image, through splits of overflowing bands, and leaves too deep rows to the host path."""

from __future__ import annotations

import numpy as np
import pytest

from viewer.model import Camera, TransferFunction
from viewer.preprocess import generate as gen

pytest.importorskip("pyopencl")
from viewer.render import mir_band  # noqa: E402
from viewer.render.mir import render_mir  # noqa: E402


def _view(mesh, parallel: bool):
    cam = Camera.reset_to(mesh.bounds).azimuth(30).elevation(20).orthogonalize_view_up()
    cam.parallel_projection = parallel
    return cam, TransferFunction.default(mesh.scalar_range, mesh.bounds)


def _render(mesh, cam, tf, w, h, folder, **kw):
    st: dict = {}
    with render_mir(mesh, cam, tf, w, h, cache_dir=folder, stats=st, fields=None, **kw) as v:
        img = v.image.copy()
        recs = v.entry.read(0, v.n_records).tobytes()
        rows = v.entry.row_offsets.copy()
        again = v.composite(tf)  # from the entry it wrote
    return st, img, recs, rows, again


@pytest.mark.parametrize("parallel", [False, True], ids=["perspective", "parallel"])
def test_banded_equals_host_path(parallel, tmp_path, monkeypatch):
    mesh = gen.demo_mesh(3000)
    cam, tf = _view(mesh, parallel)
    memory = 1 << 20  # bands of 6553 records: many bands on a 96 x 80 image
    st, img, recs, rows, again = _render(mesh, cam, tf, 96, 80, tmp_path / "band", memory=memory)
    assert st["mir_sort"] == "band"
    monkeypatch.setenv("UGVIEW_MIR_BANDS", "0")
    st0, img0, recs0, rows0, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "host", memory=memory)
    assert st0["mir_sort"] == "host"
    assert st["segments"] == st0["segments"] > 20000
    assert recs == recs0  # the entry's records, byte for byte
    assert np.array_equal(rows, rows0)
    assert np.array_equal(img, img0)
    assert np.array_equal(again, img)


def test_overflowing_bands_are_split(tmp_path, monkeypatch):
    mesh = gen.demo_mesh(3000)
    cam, tf = _view(mesh, False)
    _, img, recs, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "a", memory=1 << 20)
    monkeypatch.setattr(mir_band, "FILL", 4.0)  # bands planned for four times what fits
    monkeypatch.setattr(mir_band, "TOO_DEEP", 1e9)
    st, img2, recs2, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "b", memory=1 << 20)
    assert st["mir_sort"] == "band" and st["band_splits"] > 0
    assert recs2 == recs and np.array_equal(img2, img)


def test_too_deep_rows_go_to_the_host_path(tmp_path, monkeypatch):
    mesh = gen.demo_mesh(3000)
    cam, tf = _view(mesh, False)
    monkeypatch.setattr(mir_band, "band_records", lambda memory: 64)  # fewer than a row holds
    st, img, recs, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "a", memory=1 << 20)
    assert st["mir_sort"] == "host"  # foreseen from the estimate: nothing banded was written
    monkeypatch.setenv("UGVIEW_MIR_BANDS", "0")
    _, img0, recs0, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "b", memory=1 << 20)
    assert recs == recs0 and np.array_equal(img, img0)


def test_bands_start_small_and_grow_for_a_deep_row(tmp_path, monkeypatch):
    mesh = gen.demo_mesh(3000)
    cam, tf = _view(mesh, False)
    assert mir_band.band_start(2 << 30) * mir_band.RECORD.itemsize <= mir_band.BAND_BYTES  # not 1/8 of 2G
    assert mir_band.band_start(1 << 20) == mir_band.band_records(1 << 20)  # a small budget: its eighth
    _, img0, recs0, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "a", memory=1 << 20)
    monkeypatch.setattr(mir_band, "band_start", lambda memory: 64)  # fewer than a row holds ...
    st, img, recs, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "b", memory=1 << 20)
    assert st["mir_sort"] == "band"  # ... but the budget's eighth does: banded, not the host path
    assert recs == recs0 and np.array_equal(img, img0)


def test_a_row_deeper_than_foreseen_grows_the_buffer(tmp_path, monkeypatch):
    mesh = gen.demo_mesh(3000)
    cam, tf = _view(mesh, False)
    _, img0, recs0, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "a", memory=1 << 20)
    monkeypatch.setattr(mir_band, "band_records", lambda memory: 64)
    monkeypatch.setattr(mir_band, "TOO_DEEP", 1e9)  # not foreseen: found by the overflow of one row
    st, img, recs, _, _ = _render(mesh, cam, tf, 96, 80, tmp_path / "b", memory=1 << 20)
    assert st["mir_sort"] == "band" and st["band_grown"] > 0
    assert recs == recs0 and np.array_equal(img, img0)


def test_row_estimate_spreads_areas_over_rows():
    area = np.array([6.0, -4.0, 5.0], np.float32)
    rows = np.array([[0, 2], [1, 2], [3, 2]], np.int32)  # the third cell is empty
    est = mir_band.row_estimate(area, rows, 4)
    assert np.allclose(est, [2.0, 4.0, 4.0, 0.0])


def test_streamed_composite_of_a_trusted_entry(tmp_path, monkeypatch):
    """A verified entry composites in pieces of whole rows read straight into mapped buffers (no
    CRC); the image is the full render's and the checked path's, however small the pieces."""
    from viewer.render.mir import MirView
    from viewer.render.mir_cache import _memo_get, forget_verified, touch_entry

    mesh = gen.demo_mesh(3000)
    cam, tf = _view(mesh, False)
    tf2 = tf.with_colormap("Viridis")
    with render_mir(mesh, cam, tf, 96, 80, cache_dir=tmp_path, fields=None) as v:
        path = v.path
        img = v.image.copy()
    touch_entry(path)  # as 'ugview render' does: it stays verified
    assert _memo_get(path.parent, path) is not None
    streamed = []
    band_streamed = MirView._band_streamed

    def spy(self, *a):
        img = band_streamed(self, *a)
        streamed.append(img is not None)
        return img

    monkeypatch.setattr(MirView, "_band_streamed", spy)
    outs = []
    for memory in (64 << 20, 1 << 18):  # one piece; bands of 10 rows in pieces of 1638 records
        with MirView(path, memory=memory, resident_bytes=0) as view:
            assert view._is_trusted()
            outs.append(view.composite(tf).copy())
            outs.append(view.composite(tf2).copy())
    forget_verified(path.parent, path)
    import os

    os.utime(path)  # its memo no longer matches: read and checked block by block
    with MirView(path, memory=1 << 14, resident_bytes=0) as view:
        assert not view._is_trusted()
        checked = view.composite(tf2).copy()
    assert streamed and all(streamed)
    assert np.array_equal(outs[0], img) and np.array_equal(outs[2], img)
    assert np.array_equal(outs[1], checked) and np.array_equal(outs[3], checked)
    assert not np.array_equal(checked, img)
