"""Dear ImGui draw data on moderngl (a port of imgui's OpenGL 3 backend, textures included).

ImGui 1.92 hands the backend its textures (the font atlas grows on demand):
``platform_io.textures`` lists those to create, update or destroy each frame.
Texture ids given to ImGui are the GL names of moderngl textures kept here.
"""

from __future__ import annotations

import ctypes
import zlib
from dataclasses import dataclass

import moderngl
import numpy as np
from imgui_bundle import imgui

from viewer.app.shaders import load_program, uniform

# a triangle's words: 3 vertices of VERTEX_SIZE bytes, then its command's clip rect and texture
_WORDS = 3 * imgui.VERTEX_SIZE // 4 + 5
_RNG = np.random.default_rng(0x5EED)
_A1, _A2 = (_RNG.integers(1, 1 << 63, _WORDS, dtype=np.uint64) * np.uint64(2) + np.uint64(1) for _ in range(2))


@dataclass(frozen=True)
class Triangles:
    """The triangles of one ImGui frame, in drawing order: two independent 64-bit hashes of each
    (vertices, clip rect, texture) and its box (x0, y0, x1, y1) in display pixels, clipped."""

    h1: np.ndarray
    h2: np.ndarray
    boxes: np.ndarray

    def changed_box(self, before: Triangles) -> tuple[float, float, float, float] | None:
        """The box holding every triangle drawn ``before`` and not now, or now and not before: outside
        it the two frames' pixels are equal (the same triangles, in the same order, over the same
        clear). An empty box (0, 0, 0, 0) when nothing differs; None when that cannot be told (a
        triangle twice in a frame, or the common ones in another order): draw the whole panel."""
        if len(np.unique(self.h1)) != len(self.h1) or len(np.unique(before.h1)) != len(before.h1):
            return None
        order = np.argsort(before.h1)
        at = np.minimum(np.searchsorted(before.h1, self.h1, sorter=order), max(len(order) - 1, 0))
        old = order[at] if len(order) else np.zeros(len(self.h1), np.int64)
        kept = (before.h1[old] == self.h1) & (before.h2[old] == self.h2) if len(order) else np.zeros(len(self.h1), bool)
        if np.any(np.diff(old[kept]) <= 0):
            return None   # the triangles both frames draw, in another order: blending may differ
        gone = np.ones(len(before.h1), bool)
        gone[old[kept]] = False
        boxes = np.concatenate([self.boxes[~kept], before.boxes[gone]])
        if not len(boxes):
            return (0.0, 0.0, 0.0, 0.0)
        return (float(boxes[:, 0].min()), float(boxes[:, 1].min()), float(boxes[:, 2].max()), float(boxes[:, 3].max()))


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer, on an array (wrapping uint64 arithmetic)."""
    h = h ^ (h >> np.uint64(30))
    h = h * np.uint64(0xBF58476D1CE4E5B9)
    h = h ^ (h >> np.uint64(27))
    h = h * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


class ImGuiRenderer:
    """Draws ``imgui.get_draw_data()`` into the current framebuffer of ``ctx``."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self.io = imgui.get_io()
        self.program = load_program(ctx, "imgui")
        self.vbo = ctx.buffer(reserve=1 << 16, dynamic=True)
        self.ibo = ctx.buffer(reserve=1 << 16, dynamic=True)
        self.vao = ctx.vertex_array(self.program, [(self.vbo, "2f 2f 4f1", "Position", "UV", "Color")],
                                    index_buffer=self.ibo, index_element_size=imgui.INDEX_SIZE)
        self.textures: dict[int, moderngl.Texture] = {}
        self.io.backend_flags |= imgui.BackendFlags_.renderer_has_textures
        pio = imgui.get_platform_io()
        pio.renderer_texture_max_width = pio.renderer_texture_max_height = ctx.info["GL_MAX_TEXTURE_SIZE"]

    # ------------------------------------------------------------ textures
    def _update_textures(self) -> None:
        for tex in imgui.get_platform_io().textures:
            if tex.status == imgui.ImTextureStatus.want_create:
                self._create(tex)
            elif tex.status == imgui.ImTextureStatus.want_updates:
                self._update(tex)
            elif tex.status == imgui.ImTextureStatus.want_destroy:
                self._destroy(tex)

    def _create(self, tex: imgui.ImTextureData) -> None:
        pixels = np.asarray(tex.get_pixels_array()).reshape(tex.height, tex.width, 4)
        t = self.ctx.texture((tex.width, tex.height), 4, np.ascontiguousarray(pixels).tobytes())
        t.filter = (moderngl.LINEAR, moderngl.LINEAR)
        t.repeat_x = t.repeat_y = False
        self.textures[t.glo] = t
        tex.set_tex_id(t.glo)
        tex.status = imgui.ImTextureStatus.ok

    def _update(self, tex: imgui.ImTextureData) -> None:
        t = self.textures[tex.tex_id]
        pixels = np.asarray(tex.get_pixels_array()).reshape(tex.height, tex.width, 4)
        for r in tex.updates:
            block = np.ascontiguousarray(pixels[r.y:r.y + r.h, r.x:r.x + r.w])
            t.write(block.tobytes(), viewport=(r.x, r.y, r.w, r.h))
        tex.status = imgui.ImTextureStatus.ok

    def _destroy(self, tex: imgui.ImTextureData) -> None:
        t = self.textures.pop(tex.tex_id, None)
        if t is not None:
            t.release()
        tex.set_tex_id(0)
        tex.status = imgui.ImTextureStatus.destroyed

    # -------------------------------------------------------------- drawing
    def frame_key(self, draw_data: imgui.ImDrawData) -> tuple | None:
        """What ``draw_data`` would draw, as a value (vertex and index bytes by CRC, every command's
        range, clip and texture): equal keys draw equal pixels. None while a texture waits for an
        upload (the frame must be drawn). About 50 us for the window's panel (3,000 vertices)."""
        if any(t.status != imgui.ImTextureStatus.ok for t in imgui.get_platform_io().textures):
            return None
        key: list = [tuple(self.io.display_size), tuple(self.io.display_framebuffer_scale)]
        for cmds in draw_data.cmd_lists:
            vsize = cmds.vtx_buffer.size() * imgui.VERTEX_SIZE
            isize = cmds.idx_buffer.size() * imgui.INDEX_SIZE
            key.append((zlib.crc32(ctypes.string_at(cmds.vtx_buffer.data_address(), vsize)) if vsize else 0,
                        zlib.crc32(ctypes.string_at(cmds.idx_buffer.data_address(), isize)) if isize else 0,
                        vsize, isize))
            key.extend((c.elem_count, c.idx_offset, c.vtx_offset, tuple(c.clip_rect), c.tex_ref.get_tex_id())
                       for c in cmds.cmd_buffer)
        return tuple(key)

    @staticmethod
    def triangles(draw_data: imgui.ImDrawData) -> Triangles:
        """Every triangle ``draw_data`` draws (:class:`Triangles`); about 0.3 ms for the window's panel."""
        words, boxes = [], []
        for cmds in draw_data.cmd_lists:
            n, m = cmds.vtx_buffer.size(), cmds.idx_buffer.size()
            if not n or not m:
                continue
            vtx = np.frombuffer(ctypes.string_at(cmds.vtx_buffer.data_address(), n * imgui.VERTEX_SIZE),
                                np.uint32).reshape(n, imgui.VERTEX_SIZE // 4)
            idx = np.frombuffer(ctypes.string_at(cmds.idx_buffer.data_address(), m * imgui.INDEX_SIZE),
                                np.uint32 if imgui.INDEX_SIZE == 4 else np.uint16)
            for c in cmds.cmd_buffer:
                k = c.elem_count - c.elem_count % 3
                if k <= 0:
                    continue
                tri = idx[c.idx_offset:c.idx_offset + k].astype(np.int64).reshape(-1, 3) + c.vtx_offset
                tv = vtx[tri]                                   # (t, 3, words of a vertex)
                clip = np.asarray(tuple(c.clip_rect), np.float32)
                tail = np.array([*clip.view(np.uint32), c.tex_ref.get_tex_id() & 0xFFFFFFFF], np.uint32)
                words.append(np.concatenate([tv.reshape(len(tri), -1), np.broadcast_to(tail, (len(tri), 5))], 1))
                xy = tv[:, :, :2].view(np.float32)               # positions
                box = np.stack([xy[..., 0].min(1), xy[..., 1].min(1), xy[..., 0].max(1), xy[..., 1].max(1)], 1)
                lo, hi = np.array([clip[0], clip[1]] * 2, np.float32), np.array([clip[2], clip[3]] * 2, np.float32)
                boxes.append(np.clip(box, lo, hi))
        if not words:
            empty = np.zeros(0, np.uint64)
            return Triangles(empty, empty, np.zeros((0, 4), np.float32))
        w = np.concatenate(words).astype(np.uint64)
        with np.errstate(over="ignore"):
            return Triangles(_mix(w @ _A1), _mix(w @ _A2), np.concatenate(boxes))

    @staticmethod
    def max_x(draw_data: imgui.ImDrawData) -> float:
        """The right-most vertex ImGui draws (display pixels): what it covers, clip rects aside."""
        right = 0.0
        for cmds in draw_data.cmd_lists:
            n = cmds.vtx_buffer.size()
            if n:
                raw = ctypes.string_at(cmds.vtx_buffer.data_address(), n * imgui.VERTEX_SIZE)
                xy = np.frombuffer(raw, np.float32).reshape(n, imgui.VERTEX_SIZE // 4)[:, 0]
                right = max(right, float(xy.max()))
        return right

    def render(self, draw_data: imgui.ImDrawData, rect: tuple[int, int, int, int] | None = None) -> None:
        """Draw it all, or only inside ``rect`` (x, y from the bottom, w, h in framebuffer pixels)."""
        self._update_textures()
        dw, dh = self.io.display_size
        sx, sy = self.io.display_framebuffer_scale
        fw, fh = int(dw * sx), int(dh * sy)
        if fw <= 0 or fh <= 0:
            return
        draw_data.scale_clip_rects(self.io.display_framebuffer_scale)
        ctx = self.ctx
        ctx.viewport = (0, 0, fw, fh)
        ctx.enable_only(moderngl.BLEND)
        # moderngl's stub types blend_func as a pair; it also takes separate (rgb, alpha) factors
        ctx.blend_func = (moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA,  # type: ignore[assignment]
                          moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA)
        uniform(self.program, "projection").write(_ortho(dw, dh).tobytes())
        uniform(self.program, "Texture").value = 0
        try:
            for cmds in draw_data.cmd_lists:
                self._draw_list(cmds, fh, rect)
        finally:
            ctx.scissor = None

    def _draw_list(self, cmds: imgui.ImDrawList, fb_height: int, rect: tuple[int, int, int, int] | None = None) -> None:
        vsize = cmds.vtx_buffer.size() * imgui.VERTEX_SIZE
        isize = cmds.idx_buffer.size() * imgui.INDEX_SIZE
        self._fill(self.vbo, cmds.vtx_buffer.data_address(), vsize)
        self._fill(self.ibo, cmds.idx_buffer.data_address(), isize)
        for c in cmds.cmd_buffer:
            tex = self.textures.get(c.tex_ref.get_tex_id())
            if tex is None:
                continue
            tex.use(0)
            x0, y0, x1, y1 = c.clip_rect
            if x1 <= x0 or y1 <= y0:
                continue
            sx0, sy0 = int(x0), int(fb_height - y1)
            sx1, sy1 = sx0 + int(x1 - x0), sy0 + int(y1 - y0)
            if rect is not None:
                rx, ry, rw, rh = rect
                sx0, sy0, sx1, sy1 = max(sx0, rx), max(sy0, ry), min(sx1, rx + rw), min(sy1, ry + rh)
                if sx1 <= sx0 or sy1 <= sy0:
                    continue
            self.ctx.scissor = (sx0, sy0, sx1 - sx0, sy1 - sy0)
            self.vao.render(moderngl.TRIANGLES, vertices=c.elem_count, first=c.idx_offset)

    @staticmethod
    def _fill(buf: moderngl.Buffer, address: int, size: int) -> None:
        if size > buf.size:
            buf.orphan(max(size, buf.size * 2))
        if size:
            buf.write(ctypes.string_at(address, size))

    def release(self) -> None:
        for tex in imgui.get_platform_io().textures:
            if tex.status != imgui.ImTextureStatus.destroyed and tex.tex_id in self.textures:
                self._destroy(tex)
        for t in self.textures.values():
            t.release()
        self.textures.clear()
        self.io.backend_flags &= ~imgui.BackendFlags_.renderer_has_textures
        for obj in (self.vao, self.vbo, self.ibo, self.program):
            obj.release()


def _ortho(width: float, height: float) -> np.ndarray:
    """Display pixels (y down) -> clip space, column-major for GLSL."""
    return np.array([[2 / width, 0, 0, 0], [0, -2 / height, 0, 0], [0, 0, -1, 0], [-1, 1, 0, 1]],
                    dtype=np.float32)
