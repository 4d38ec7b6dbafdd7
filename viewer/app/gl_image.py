"""The rendered image on the GL thread: full-resolution tiles over a coarse preview.

Three textures: ``full`` (premultiplied RGBA float32, one texel a pixel, so
the window shows exactly the renderer's values), ``coarse`` (the same at a
fraction of the size, sampled bilinearly while the full image is missing) and
``coverage`` (1 where a full tile has arrived). Uploads happen here only, on
the GL thread; tiles come from the scheduler's queue.
"""

from __future__ import annotations

import moderngl
import numpy as np

from viewer.app.shaders import load_program

QUAD = np.array([0, 0, 1, 0, 0, 1, 1, 1], dtype=np.float32)


class GLImage:
    """Textures and the quad that shows a progressive render."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self.program = load_program(ctx, "image")
        self.vbo = ctx.buffer(QUAD.tobytes())
        self.vao = ctx.vertex_array(self.program, [(self.vbo, "2f", "in_corner")])
        self.size = (0, 0)
        self.full = self.coverage = self.coarse = None
        self.has_coarse = False
        self.tiles = 0

    def resize(self, width: int, height: int) -> None:
        """New full-resolution textures (cleared); the coarse image is kept, it is stretched."""
        if (width, height) == self.size:
            return
        for t in (self.full, self.coverage):
            if t is not None:
                t.release()
        self.full = self.ctx.texture((width, height), 4, dtype="f4")
        self.full.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.coverage = self.ctx.texture((width, height), 1, dtype="f1")
        self.coverage.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.size = (width, height)
        self.clear_full()

    def clear_full(self) -> None:
        """Forget the full-resolution tiles (a new camera): the coarse image shows again."""
        w, h = self.size
        if w and h:
            self.coverage.write(bytes(w * h))
        self.tiles = 0

    def put_tile(self, x0: int, y0: int, tile: np.ndarray) -> None:
        """Upload one full-resolution tile (row 0 = top) and mark it covered."""
        th, tw = tile.shape[:2]
        w, h = self.size
        tw, th = min(tw, w - x0), min(th, h - y0)
        if tw <= 0 or th <= 0:
            return
        block = np.ascontiguousarray(tile[:th, :tw], dtype=np.float32)
        self.full.write(block.tobytes(), viewport=(x0, y0, tw, th))
        self.coverage.write(b"\xff" * (tw * th), viewport=(x0, y0, tw, th))
        self.tiles += 1

    def set_coarse(self, image: np.ndarray) -> None:
        """Replace the coarse preview (any size; drawn stretched over the view)."""
        h, w = image.shape[:2]
        if self.coarse is None or self.coarse.size != (w, h):
            if self.coarse is not None:
                self.coarse.release()
            self.coarse = self.ctx.texture((w, h), 4, dtype="f4")
            self.coarse.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.coarse.repeat_x = self.coarse.repeat_y = False
        self.coarse.write(np.ascontiguousarray(image, dtype=np.float32).tobytes())
        self.has_coarse = True

    def draw(self, viewport: tuple[int, int, int, int], background: tuple[float, float, float]) -> None:
        """Draw into ``viewport`` (x, y from the bottom, w, h in framebuffer pixels)."""
        if self.full is None:
            return
        self.ctx.viewport = viewport
        self.ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST)
        self.full.use(0)
        (self.coarse or self.full).use(1)
        self.coverage.use(2)
        self.program["full"].value = 0
        self.program["coarse"].value = 1
        self.program["coverage"].value = 2
        self.program["background"].value = tuple(float(c) for c in background)
        self.program["use_coarse"].value = 1.0 if self.has_coarse else 0.0
        self.vao.render(moderngl.TRIANGLE_STRIP)

    def release(self) -> None:
        for obj in (self.full, self.coverage, self.coarse, self.vao, self.vbo, self.program):
            if obj is not None:
                obj.release()
