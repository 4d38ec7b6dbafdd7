"""The GPU preview for motion: the resampled grid ray-marched by ``shaders/preview.glsl``.

While the camera moves the window shows this image (a few milliseconds on a
GPU, whatever the mesh's size); when it rests the exact renderer's tiles
replace it. The transfer function is the same one, as a 256-entry table of
colour and extinction over the span of its control points (clamped outside,
as the renderers clamp); a change of it only re-uploads the table. On a
software rasterizer (Mesa llvmpipe) the preview is drawn at a fraction of the
view's resolution and stretched.
"""

from __future__ import annotations

import math

import moderngl
import numpy as np

from viewer.app.shaders import load_program, uniform
from viewer.model.camera import Camera
from viewer.model.transfer import TransferFunction

QUAD = np.array([0, 0, 1, 0, 0, 1, 1, 1], dtype=np.float32)
TF_ENTRIES = 256


def tf_table(tf: TransferFunction, n: int = TF_ENTRIES) -> tuple[np.ndarray, tuple[float, float]]:
    """(n, 4) float32 rgb + tau sampled uniformly over the control points' span, and that span."""
    s, _, _ = tf.breakpoints()
    lo, hi = float(s.min()), float(s.max())
    if not hi > lo:
        hi = lo + 1.0
    xs = np.linspace(lo, hi, n)
    table = np.empty((n, 4), np.float32)
    table[:, :3] = tf.rgb(xs)
    table[:, 3] = tf.tau(xs)
    return table, (lo, hi)


class GLPreview:
    """Textures of one grid and the program; :meth:`render` returns a texture of the view."""

    def __init__(self, ctx: moderngl.Context, values: np.ndarray, inside: np.ndarray,
                 bounds: tuple[float, ...], scale: int | None = None) -> None:
        self.ctx = ctx
        nz, ny, nx = values.shape
        data = np.empty((nz, ny, nx, 2), np.float32)
        data[..., 0] = values * (inside > 0)
        data[..., 1] = inside > 0
        self.volume = ctx.texture3d((nx, ny, nz), 2, data.tobytes(), dtype="f4")
        self.volume.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.volume.repeat_x = self.volume.repeat_y = self.volume.repeat_z = False
        self.table = ctx.texture((TF_ENTRIES, 1), 4, dtype="f4")
        self.table.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.table.repeat_x = self.table.repeat_y = False
        self.program = load_program(ctx, "preview")
        self.vbo = ctx.buffer(QUAD.tobytes())
        self.vao = ctx.vertex_array(self.program, [(self.vbo, "2f", "in_corner")])
        self.n = (nx, ny, nz)
        self.lo = np.asarray(bounds[0::2], np.float64)
        self.hi = np.asarray(bounds[1::2], np.float64)
        renderer = str(ctx.info.get("GL_RENDERER", "")).lower()
        self.scale = scale or (4 if ("llvmpipe" in renderer or "softpipe" in renderer) else 1)
        self.target: moderngl.Texture | None = None
        self.fbo: moderngl.Framebuffer | None = None
        self._tf: TransferFunction | None = None
        self._span = (0.0, 1.0)
        self._key: tuple | None = None   # what the target texture shows
        self.renders = 0

    def _set_tf(self, tf: TransferFunction) -> None:
        if self._tf is not None and tf == self._tf:
            return
        table, self._span = tf_table(tf)
        self.table.write(table.tobytes())
        self._tf = tf.frozen()

    def _size(self, width: int, height: int) -> tuple[int, int]:
        return max(1, width // self.scale), max(1, height // self.scale)

    def render(self, camera: Camera, tf: TransferFunction, width: int, height: int) -> moderngl.Texture:
        """The preview of this view (drawn only when camera, TF or size changed), RGBA8 over the background."""
        w, h = self._size(width, height)
        key = (camera.frozen(), tf.frozen(), w, h, width, height)
        if key == self._key and self.target is not None:
            return self.target
        if self.target is None or self.target.size != (w, h):
            for obj in (self.fbo, self.target):
                if obj is not None:
                    obj.release()
            self.target = self.ctx.texture((w, h), 4)
            self.target.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.target.repeat_x = self.target.repeat_y = False
            self.fbo = self.ctx.framebuffer(color_attachments=[self.target])
        self._set_tf(tf)
        right, up, fwd = camera.basis()
        sx, sy = camera.screen_scale(width, height)
        diag = float(np.linalg.norm(self.hi - self.lo))
        step = diag / (2.0 * max(self.n))
        p = self.program
        uniform(p, "volume").value = 0
        uniform(p, "tf_table").value = 1
        uniform(p, "grid_lo").value = tuple(map(float, self.lo))
        uniform(p, "grid_hi").value = tuple(map(float, self.hi))
        uniform(p, "grid_n").value = tuple(float(v) for v in self.n)
        uniform(p, "tf_span").value = self._span
        uniform(p, "tf_n").value = float(TF_ENTRIES)
        uniform(p, "eye").value = tuple(map(float, camera.position))
        uniform(p, "right").value = tuple(map(float, right))
        uniform(p, "up").value = tuple(map(float, up))
        uniform(p, "fwd").value = tuple(map(float, fwd))
        uniform(p, "half_extent").value = (float(sx), float(sy))
        uniform(p, "parallel").value = 1 if camera.parallel_projection else 0
        uniform(p, "step_len").value = float(step)
        uniform(p, "max_steps").value = int(math.ceil(diag / step)) + 2
        uniform(p, "background").value = tuple(float(c) for c in tf.background)
        self.volume.use(0)
        self.table.use(1)
        assert self.fbo is not None  # made with the target above
        self.fbo.use()
        self.ctx.viewport = (0, 0, w, h)
        self.ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST)
        self.vao.render(moderngl.TRIANGLE_STRIP)
        self.ctx.screen.use()
        self._key = key
        self.renders += 1
        return self.target

    def read(self) -> np.ndarray:
        """The last rendered preview as (h, w, 3) uint8, row 0 at the top (tests)."""
        assert self.target is not None and self.fbo is not None, "read() before render()"
        w, h = self.target.size
        raw = self.fbo.read(components=3, alignment=1)
        return np.frombuffer(raw, np.uint8).reshape(h, w, 3).copy()   # row 0 is the image's top

    def release(self) -> None:
        for obj in (self.fbo, self.target, self.vao, self.vbo, self.program, self.volume, self.table):
            if obj is not None:
                obj.release()
