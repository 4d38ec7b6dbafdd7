"""The rendered image on the GL thread: full-resolution tiles over a coarse preview.

Two RGBA8 textures, already composited over the background by the worker
(the PNG writer's arithmetic): ``full``, one texel a pixel, sampled nearest so
the window shows exactly what ``ugview render`` writes, its alpha 255 where a
full-resolution tile has arrived and 0 elsewhere; and ``coarse``, a fraction
of the size, sampled bilinearly where the full image is missing. Uploads
happen here only, on the GL thread; tiles come from the scheduler's queue.
"""

from __future__ import annotations

import moderngl
import numpy as np

from viewer.app.shaders import load_program, uniform

QUAD = np.array([0, 0, 1, 0, 0, 1, 1, 1], dtype=np.float32)
MAX_DAMAGE_BLITS = 16   # tiles (merged into rows) a frame copies alone; more: the view is drawn whole


def _merged(rects: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """(x, y, w, h) tiles with side by side neighbours of the same rows joined, in order."""
    out: list[tuple[int, int, int, int]] = []
    for x, y, w, h in sorted(rects, key=lambda r: (r[1], r[3], r[0])):
        if out and out[-1][1] == y and out[-1][3] == h and out[-1][0] + out[-1][2] == x:
            px, py, pw, ph = out[-1]
            out[-1] = (px, py, pw + w, ph)
        else:
            out.append((x, y, w, h))
    return out


class GLImage:
    """Textures and the quad that shows a progressive render."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self.program = load_program(ctx, "image")
        self.vbo = ctx.buffer(QUAD.tobytes())
        self.vao = ctx.vertex_array(self.program, [(self.vbo, "2f", "in_corner")])
        self.size = (0, 0)
        self.full: moderngl.Texture | None = None
        self.coarse: moderngl.Texture | None = None
        self.coarse_fbo: moderngl.Framebuffer | None = None   # to blit the coarse image from
        self.fbo: moderngl.Framebuffer | None = None
        self.covered = 0   # pixels of the full image uploaded since the last clear
        self.has_coarse = False
        self.tiles = 0
        self.stale = True   # the full texture holds no tile of the current image (see clear_full)
        self.version = 0   # bumped by every change of what draw() shows (the window skips unchanged frames)
        # the full-resolution tiles put since the window last drew the view (None: more changed than tiles)
        self.damage: list[tuple[int, int, int, int]] | None = None
        self.drawn_path = ""   # how draw() last drew: blit (complete), stretch (no tile yet) or quad

    def resize(self, width: int, height: int) -> None:
        """New full-resolution textures (cleared); the coarse image is kept, it is stretched."""
        if (width, height) == self.size:
            return
        if self.full is not None:
            self.full.release()
        if self.fbo is not None:
            self.fbo.release()
        self.full = self.ctx.texture((width, height), 4)
        self.full.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.fbo = self.ctx.framebuffer(color_attachments=[self.full])
        self.size = (width, height)
        self.clear_full()
        self.version += 1
        self.damage = None

    def clear_full(self) -> None:
        """Forget the full-resolution tiles (a new camera): the coarse image shows again.

        Nothing is written now: the texture is ignored while ``stale`` and zeroed by the first tile
        after, unless that tile is the whole image (a re-composite's); a 880 x 720 clear was a
        2.5 MB upload (3-4 ms) in the very frame of a camera move or an edit.
        """
        self.stale = True
        self.tiles = 0
        self.covered = 0
        self.version += 1
        self.damage = None

    @property
    def complete(self) -> bool:
        """Every pixel of the full-resolution image has arrived (tiles do not overlap)."""
        return self.full is not None and self.covered >= self.size[0] * self.size[1]

    def put_tile(self, x0: int, y0: int, tile: np.ndarray) -> None:
        """Upload one full-resolution RGBA8 tile (row 0 = top; alpha 255 marks it covered)."""
        th, tw = tile.shape[:2]
        w, h = self.size
        tw, th = min(tw, w - x0), min(th, h - y0)
        if tw <= 0 or th <= 0:
            return
        block = np.ascontiguousarray(tile[:th, :tw], dtype=np.uint8)
        assert self.full is not None  # sized (resize) before any tile
        if self.stale and (x0, y0, tw, th) != (0, 0, w, h):
            self.full.write(bytes(w * h * 4))   # a first tile of a new image: the rest not covered
        self.stale = False
        self.full.write(block, viewport=(x0, y0, tw, th))   # the array's buffer: no bytes copy
        self.tiles += 1
        self.covered += tw * th
        self.version += 1
        if self.damage is not None:
            self.damage.append((x0, y0, tw, th))

    def set_coarse(self, image: np.ndarray) -> None:
        """Replace the coarse preview (any size; drawn stretched over the view)."""
        h, w = image.shape[:2]
        if self.coarse is None or self.coarse.size != (w, h):
            for obj in (self.coarse_fbo, self.coarse):
                if obj is not None:
                    obj.release()
            self.coarse = self.ctx.texture((w, h), 4)
            self.coarse.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.coarse.repeat_x = self.coarse.repeat_y = False
            self.coarse_fbo = self.ctx.framebuffer(color_attachments=[self.coarse])
        self.coarse.write(np.ascontiguousarray(image, dtype=np.uint8))
        self.has_coarse = True
        self.version += 1
        self.damage = None

    def draw(self, viewport: tuple[int, int, int, int], background: tuple[float, ...],
             under: moderngl.Texture | None = None, under_fbo: moderngl.Framebuffer | None = None) -> None:
        """Draw into ``viewport`` (x, y from the bottom, w, h in framebuffer pixels); ``under`` replaces
        the coarse image where full tiles are missing (the GPU preview while the camera moves;
        ``under_fbo``, a framebuffer of it, lets it be blitted)."""
        if self.full is None:
            return
        self.damage = []
        if self.complete:
            self.drawn_path = "blit"
            self._blit(viewport)
            return
        src = under_fbo if under is not None else (self.coarse_fbo if self.has_coarse else None)
        if self.stale and src is not None:
            # no full tile: the preview or coarse image alone, stretched by a linear blit (llvmpipe
            # 5.5 ms of CPU at 880 x 720 where the two-texture quad took 9.3)
            self.drawn_path = "stretch"
            self._blit(viewport, src, moderngl.LINEAR)
            return
        self.drawn_path = "quad"
        self.ctx.viewport = viewport
        self.ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST)
        self.full.use(0)
        (under or self.coarse or self.full).use(1)
        uniform(self.program, "full").value = 0
        uniform(self.program, "coarse").value = 1
        uniform(self.program, "background").value = tuple(float(c) for c in background)
        uniform(self.program, "use_coarse").value = 1.0 if (self.has_coarse or under is not None) else 0.0
        uniform(self.program, "use_full").value = 0.0 if self.stale else 1.0
        self.vao.render(moderngl.TRIANGLE_STRIP)

    def can_draw_damage(self) -> bool:
        """Only full-resolution tiles arrived since the last :meth:`draw`, which drew tiles over the
        coarse image or preview: copying those tiles alone gives the pixels a whole draw would (a
        tile's pixels are its texels; the others did not change)."""
        if self.damage is None or self.drawn_path != "quad" or self.stale:
            return False
        self.damage = _merged(self.damage)
        # each blit costs the GL thread tens of us (llvmpipe saves and restores its state): many small
        # tiles (ZSweep's 32 px ones, hundreds a frame) are one draw of the whole view instead
        return len(self.damage) <= MAX_DAMAGE_BLITS

    def draw_damage(self, viewport: tuple[int, int, int, int]) -> None:
        """Copy the tiles put since the last draw into ``viewport`` (see :meth:`can_draw_damage`): a
        frame of a streaming render costs its tiles' pixels, not the view's (llvmpipe: 9 ms)."""
        from OpenGL import GL

        x, y, _, h = viewport
        screen = self.ctx.fbo
        assert self.fbo is not None and self.damage is not None
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self.fbo.glo)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, screen.glo)
        for x0, y0, tw, th in self.damage:   # texture row 0 is the image's top: flipped, as _blit does
            GL.glBlitFramebuffer(x0, y0, x0 + tw, y0 + th, x + x0, y + h - y0, x + x0 + tw, y + h - y0 - th,
                                 GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, screen.glo)
        screen.use()
        self.damage = []
        if self.complete:
            self.drawn_path = "blit"

    def _blit(self, viewport: tuple[int, int, int, int], src: moderngl.Framebuffer | None = None,
              filter: int = moderngl.NEAREST) -> None:
        """The complete image (or ``src``, stretched) straight into the bound framebuffer: a copy, no
        shading (cheap on llvmpipe).

        Texture row 0 is the image's top row, GL's row 0 the bottom: the blit flips.
        """
        from OpenGL import GL

        x, y, w, h = viewport
        screen = self.ctx.fbo
        src = src or self.fbo
        assert src is not None
        sw, sh = src.size
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, src.glo)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, screen.glo)
        GL.glBlitFramebuffer(0, 0, sw, sh, x, y + h, x + w, y, GL.GL_COLOR_BUFFER_BIT,
                             GL.GL_LINEAR if filter == moderngl.LINEAR else GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, screen.glo)
        screen.use()  # keep moderngl's idea of the bound framebuffer right

    def release(self) -> None:
        for obj in (self.fbo, self.full, self.coarse_fbo, self.coarse, self.vao, self.vbo, self.program):
            if obj is not None:
                obj.release()
