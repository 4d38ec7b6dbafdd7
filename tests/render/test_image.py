"""Image sinks: tile-streamed PNG / NPY / array output (viewer.render.image)."""

from __future__ import annotations

import numpy as np
import pytest

from viewer.render.image import ArraySink, NpySink, PngSink, open_sink, read_png, to_rgb8


def _image(w: int, h: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.random((h, w, 1)).astype(np.float32)
    rgb = rng.random((h, w, 3)).astype(np.float32) * a  # premultiplied: rgb <= alpha
    return np.concatenate([rgb, a], axis=-1)


def _feed(sink, img: np.ndarray, band: int, tile: int) -> None:
    h, w = img.shape[:2]
    for y in range(0, h, band):
        for x in range(0, w, tile):
            sink.put(x, y, img[y:y + band, x:x + tile])
    sink.close()


def test_array_sink_assembles_tiles():
    img = _image(37, 23)
    s = ArraySink(37, 23)
    _feed(s, img, 5, 8)
    assert np.array_equal(s.array, img)


@pytest.mark.parametrize("alpha", [False, True])
def test_png_sink_matches_pillow(tmp_path, alpha):
    pil = pytest.importorskip("PIL.Image")
    img = _image(41, 19, seed=1)
    bg = (0.2, 0.4, 0.9)
    p = tmp_path / "x.png"
    _feed(PngSink(p, 41, 19, bg, alpha=alpha), img, 4, 16)
    got = np.asarray(pil.open(p))
    if alpha:
        a = img[..., 3:4]
        want = np.round(np.clip(np.concatenate([img[..., :3] / a, a], -1), 0, 1) * 255)
    else:
        want = np.round(np.clip(img[..., :3] + (1 - img[..., 3:4]) * np.array(bg), 0, 1) * 255)
    assert got.shape == (19, 41, 4 if alpha else 3)
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 1
    assert np.array_equal(read_png(p), got)


def test_png_rgb_over_background_exact():
    band = np.array([[[0.5, 0.0, 0.25, 0.5], [0, 0, 0, 0]]], np.float32)
    assert to_rgb8(band, (1.0, 1.0, 0.0)).tolist() == [[[255, 128, 64], [255, 255, 0]]]


def test_npy_sink_roundtrip(tmp_path):
    img = _image(30, 17, seed=2)
    p = tmp_path / "x.npy"
    _feed(open_sink(p, 30, 17, fmt=None), img, 6, 30)
    assert np.array_equal(np.load(p), img)


def test_out_of_order_tiles_rejected_and_abort_leaves_nothing(tmp_path):
    p = tmp_path / "x.png"
    s = PngSink(p, 8, 8)
    s.put(0, 0, np.zeros((4, 8, 4), np.float32))
    with pytest.raises(ValueError):
        s.put(0, 0, np.zeros((4, 8, 4), np.float32))  # band 0 again
    with pytest.raises(RuntimeError):
        s.close()  # only half the rows
    assert not p.exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(KeyError), NpySink(tmp_path / "y.npy", 4, 4) as s2:
        s2.put(0, 0, np.zeros((2, 4, 4), np.float32))
        raise KeyError("renderer failed")
    assert list(tmp_path.iterdir()) == []


def test_tall_thin_png_streams_band_by_band(tmp_path):
    # 8 x 20000: the sink holds one band of 64 rows, never the whole image
    w, h, band = 8, 20000, 64
    s = PngSink(tmp_path / "tall.png", w, h)
    peak = 0
    for y in range(0, h, band):
        th = min(band, h - y)
        col = np.full((th, w, 4), 0.0, np.float32)
        col[..., 0] = col[..., 3] = (np.arange(y, y + th) % 256 / 255.0)[:, None]
        s.put(0, y, col)
        peak = max(peak, 0 if s._band is None else s._band.nbytes)
    s.close()
    got = read_png(tmp_path / "tall.png")
    assert got.shape == (h, w, 3)
    assert np.array_equal(got[:, 0, 0], np.arange(h) % 256)
    assert peak <= band * w * 16


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_to_rgb8_matches_the_plain_formula(dtype) -> None:
    """to_rgb8 (channel-by-channel, in place) gives the bytes of the plain broadcast formula in the
    band's precision, and its alpha_255 form (the window's) the same RGB with alpha 255."""
    rng = np.random.default_rng(7)
    a = (rng.random((37, 53, 1)) * 1.2 - 0.1).astype(dtype)
    band = np.concatenate([(rng.random((37, 53, 3)) * 1.2).astype(dtype) * a, a], axis=-1)
    band[3] = 0.0
    for bg in ((0.0, 0.0, 0.0), (0.1, 0.25, 0.9), (1.0, 1.0, 1.0)):
        b = np.asarray(bg, np.float32).astype(np.result_type(dtype, np.float32)).reshape(1, 1, 3)
        want = ((np.clip((1.0 - band[..., 3:4]) * b + band[..., :3], 0.0, 1.0) * 255.0 + 0.5)
                .astype(np.uint8))
        got = to_rgb8(band, bg)
        assert got.shape == (37, 53, 3) and np.array_equal(got, want)
        rgba = to_rgb8(band, bg, alpha_255=True)
        assert np.array_equal(rgba[..., :3], want) and (rgba[..., 3] == 255).all()
