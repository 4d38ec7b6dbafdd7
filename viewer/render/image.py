"""Image sinks: renderers deliver premultiplied RGBA tiles, sinks store them.

A renderer calls ``sink.put(x0, y0, tile)`` with ``tile`` of shape
``(th, tw, 4)``, float32, premultiplied RGBA over transparent black, in
*row-band order*: all tiles of band 0 from left to right, then band 1, and so
on; bands have equal height except the last. Then it calls ``sink.close()``.
A sink buffers at most one band, so a 16384 x 16384 image never lives in
memory whole (only :class:`ArraySink` keeps everything, by design).

File sinks write through :func:`viewer.io.atomic.atomic_file`: the file
appears only when ``close()`` succeeds; ``abort()`` (or leaving the ``with``
block by an exception, e.g. :class:`viewer.render.Cancelled`) removes the
partial file.

Saving (docs/design.md section 2): PNG RGB is ``rgb + (1 - alpha) * background`` in
8 bits; PNG RGBA stores straight alpha (``rgb / alpha``); ``.npy`` stores the
float32 premultiplied RGBA as it is.

Examples
--------
>>> import numpy as np
>>> s = ArraySink(4, 2)
>>> s.put(0, 0, np.ones((2, 3, 4), np.float32)); s.put(3, 0, np.zeros((2, 1, 4), np.float32))
>>> s.close()
>>> s.array[:, :, 3].tolist()
[[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 0.0]]
"""

from __future__ import annotations

import contextlib
import struct
import zlib
from pathlib import Path
from typing import Any, BinaryIO, Protocol, runtime_checkable

import numpy as np

from viewer.errors import UgviewError
from viewer.io.atomic import atomic_file, disk_error

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
IDAT_BYTES = 1 << 18  # compressed bytes gathered per IDAT chunk


@runtime_checkable
class Sink(Protocol):
    """What every renderer writes into: tiles in row-band order, then ``close``; ``abort`` on failure.

    ``abort`` is called when the render stops early (an error, or :class:`viewer.render.Cancelled`)
    and must leave nothing half-made behind; it may be called after ``close`` or twice.
    """

    def put(self, x0: int, y0: int, tile: np.ndarray) -> None: ...

    def close(self) -> None: ...

    def abort(self) -> None: ...


class BandSink:
    """Base of the image sinks: checks row-band order and assembles one band before :meth:`write_band`.

    Subclasses implement ``write_band(y0, band)`` with ``band`` (bh, w, 4) float32.
    """

    def __init__(self, width: int, height: int) -> None:
        if width <= 0 or height <= 0:
            raise UgviewError(f"image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.next_row = 0          # first row not yet written
        self._band: np.ndarray | None = None
        self._band_y = 0
        self._filled = 0           # columns of the current band delivered
        self.closed = False

    def put(self, x0: int, y0: int, tile: np.ndarray) -> None:
        """Deliver one tile (row-band order, see the module docstring)."""
        tile = np.asarray(tile, dtype=np.float32)
        th, tw = tile.shape[:2]
        if tile.ndim != 3 or tile.shape[2] != 4:
            raise ValueError(f"tile must be (th, tw, 4), got {tile.shape}")
        if not (0 <= x0 and x0 + tw <= self.width and y0 + th <= self.height):
            raise ValueError(f"tile at ({x0}, {y0}) size {tw}x{th} outside a {self.width}x{self.height} image")
        if self._band is None:
            if y0 != self.next_row:
                raise ValueError(f"tiles out of row-band order: band at row {y0}, expected {self.next_row}")
            self._band = np.zeros((th, self.width, 4), np.float32)
            self._band_y, self._filled = y0, 0
        elif y0 != self._band_y or th != self._band.shape[0]:
            raise ValueError(f"tile at row {y0} (height {th}) before band {self._band_y} was complete")
        self._band[:, x0:x0 + tw] = tile
        self._filled += tw
        if self._filled >= self.width:
            band, self._band = self._band, None
            self.write_band(self._band_y, band)
            self.next_row = self._band_y + th

    def write_band(self, y0: int, band: np.ndarray) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Finish the image; every row must have been delivered."""
        if self.closed:
            return
        if self.next_row != self.height or self._band is not None:
            self.abort()
            raise RuntimeError(f"image closed after {self.next_row} of {self.height} rows")
        self.closed = True
        self.finish()

    def finish(self) -> None:
        pass

    def abort(self) -> None:
        """Discard the output (nothing half-written is left)."""
        self.closed = True

    def __enter__(self) -> BandSink:
        return self

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:
        if et is None:
            self.close()
        else:
            self.abort()


class ArraySink(BandSink):
    """Keeps the whole image: ``.array`` is (h, w, 4) float32 premultiplied RGBA."""

    def __init__(self, width: int, height: int) -> None:
        super().__init__(width, height)
        self.array = np.zeros((self.height, self.width, 4), np.float32)

    def write_band(self, y0: int, band: np.ndarray) -> None:
        self.array[y0:y0 + band.shape[0]] = band


class _FileSink(BandSink):
    """A sink streaming into one file written atomically."""

    def __init__(self, path: str | Path, width: int, height: int) -> None:
        super().__init__(width, height)
        self.path = Path(path)
        self._stack = contextlib.ExitStack()
        self._f: BinaryIO = self._stack.enter_context(atomic_file(self.path))  # exclusive temporary

    def _write(self, b: bytes | memoryview) -> None:
        try:
            self._f.write(b)
        except OSError as e:
            self.abort()
            raise disk_error(self.path, e) from None

    def finish(self) -> None:
        self._stack.close()  # closes the file and renames it into place

    def abort(self) -> None:
        if not self._stack:
            return
        self.closed = True
        with contextlib.suppress(Exception):
            self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)
        self._stack = None  # type: ignore[assignment]


def to_rgb8(band: np.ndarray, background: Any, alpha_255: bool = False) -> np.ndarray:
    """Premultiplied RGBA -> 8-bit RGB composited over ``background`` (3 numbers in [0, 1]):
    ``(1 - a) * bg + c``, clipped, ``* 255 + 0.5``, truncated, in the band's float precision (at
    least float32). ``alpha_255``: RGBA with alpha 255 instead (what the window shows, the same RGB).

    ``(1 - a) * bg`` is written channel by channel from one (h, w) plane: numpy's broadcast of an
    (h, w, 1) plane against the colours runs inner loops of 3 or 4 elements, which took most of the
    time (the window's 880 x 180 band: 2.7-7.8 ms, this way 0.8 ms); the rest runs on all channels
    at once (the alpha channel's result is overwritten)."""
    dt = np.result_type(band.dtype, np.float32)
    bg = np.asarray(background, np.float32).reshape(-1)[:3].astype(dt)
    one_minus_a = np.subtract(dt.type(1.0), band[..., 3], dtype=dt)
    n = 4 if alpha_255 else 3
    out = np.empty(band.shape[:-1] + (n,), dt)
    for k in range(3):
        np.multiply(one_minus_a, bg[k], out=out[..., k])
    if alpha_255:
        out[..., 3] = 0.0
        out += band
    else:
        out += band[..., :3]
    np.clip(out, 0.0, 1.0, out=out)
    out *= dt.type(255.0)
    out += dt.type(0.5)
    px = out.astype(np.uint8)
    if alpha_255:
        px[..., 3] = 255
    return px


def to_rgba8(band: np.ndarray) -> np.ndarray:
    """Premultiplied RGBA -> 8-bit RGBA with straight (un-premultiplied) alpha."""
    a = band[..., 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        rgb = np.where(a > 0, band[..., :3] / np.where(a > 0, a, 1.0), 0.0)
    out = np.concatenate([rgb, a], axis=-1)
    return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


class PngSink(_FileSink):
    """8-bit PNG streamed by rows through zlib: RGB over ``background``, or RGBA (straight alpha)."""

    def __init__(self, path: str | Path, width: int, height: int, background: Any = (0, 0, 0),
                 alpha: bool = False, level: int = 6) -> None:
        super().__init__(path, width, height)
        self.background, self.alpha = background, alpha
        self._z = zlib.compressobj(level)
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._write(PNG_SIGNATURE)
        color_type = 6 if alpha else 2
        self._chunk(b"IHDR", struct.pack(">IIBBBBB", self.width, self.height, 8, color_type, 0, 0, 0))

    def _chunk(self, kind: bytes, data: bytes) -> None:
        crc = zlib.crc32(data, zlib.crc32(kind))
        self._write(struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc))

    def _idat(self, data: bytes, force: bool = False) -> None:
        if data:
            self._pending.append(data)
            self._pending_bytes += len(data)
        if self._pending_bytes >= IDAT_BYTES or (force and self._pending_bytes):
            self._chunk(b"IDAT", b"".join(self._pending))
            self._pending, self._pending_bytes = [], 0

    def write_band(self, y0: int, band: np.ndarray) -> None:
        px = to_rgba8(band) if self.alpha else to_rgb8(band, self.background)
        rows = np.zeros((px.shape[0], 1 + px.shape[1] * px.shape[2]), np.uint8)  # filter byte 0 = None
        rows[:, 1:] = px.reshape(px.shape[0], -1)
        self._idat(self._z.compress(rows.tobytes()))

    def finish(self) -> None:
        self._idat(self._z.flush(), force=True)
        self._chunk(b"IEND", b"")
        super().finish()


class NpySink(_FileSink):
    """``.npy`` of shape (h, w, 4) float32 premultiplied RGBA, streamed by rows."""

    def __init__(self, path: str | Path, width: int, height: int) -> None:
        super().__init__(path, width, height)
        header = {"descr": "<f4", "fortran_order": False, "shape": (self.height, self.width, 4)}
        import io

        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, header)
        self._write(buf.getvalue())

    def write_band(self, y0: int, band: np.ndarray) -> None:
        self._write(np.ascontiguousarray(band, dtype="<f4").tobytes())


def open_sink(path: str | Path, width: int, height: int, background: Any = (0, 0, 0),
              fmt: str | None = None, alpha: bool = False) -> BandSink:
    """A file sink chosen by ``fmt`` ('png' | 'npy') or, if None, by the file suffix (default png)."""
    fmt = (fmt or Path(path).suffix.lstrip(".") or "png").lower()
    if fmt == "png":
        return PngSink(path, width, height, background, alpha=alpha)
    if fmt == "npy":
        return NpySink(path, width, height)
    raise UgviewError(f"{path}: unknown image format {fmt!r} (use png or npy)")


def read_png(path: str | Path) -> np.ndarray:
    """Decode an 8-bit RGB/RGBA non-interlaced PNG written by :class:`PngSink` (tests, tools): (h, w, c) uint8."""
    data = Path(path).read_bytes()
    if data[:8] != PNG_SIGNATURE:
        raise UgviewError(f"{path}: not a PNG file")
    pos, idat, w = 8, [], 0
    h = c = 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        if zlib.crc32(body, zlib.crc32(kind)) != struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0]:
            raise UgviewError(f"{path}: PNG chunk {kind!r} has a bad CRC")
        if kind == b"IHDR":
            w, h, depth, ctype = struct.unpack(">IIBB", body[:10])
            if depth != 8 or ctype not in (2, 6):
                raise UgviewError(f"{path}: only 8-bit RGB/RGBA PNGs are supported")
            c = 3 if ctype == 2 else 4
        elif kind == b"IDAT":
            idat.append(body)
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + w * c)
    if np.any(raw[:, 0] != 0):
        raise UgviewError(f"{path}: PNG filters other than None are not supported")
    return raw[:, 1:].reshape(h, w, c).copy()
