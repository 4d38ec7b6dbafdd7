"""Dear ImGui draw data on moderngl (a port of imgui's OpenGL 3 backend, textures included).

ImGui 1.92 hands the backend its textures (the font atlas grows on demand):
``platform_io.textures`` lists those to create, update or destroy each frame.
Texture ids given to ImGui are the GL names of moderngl textures kept here.
"""

from __future__ import annotations

import ctypes
import zlib
from dataclasses import dataclass
from functools import cached_property

import moderngl
import numpy as np
from imgui_bundle import imgui

from viewer.app.shaders import load_program, uniform

# a vertex's words (VERTEX_SIZE bytes: position, uv, colour) are hashed by two random odd multipliers
# each, a triangle by its three vertices' hashes, its command's clip rect and texture (two 64-bit hashes)
_RNG = np.random.default_rng(0x5EED)
_V1, _V2, _T1, _T2 = (_RNG.integers(1, 1 << 62, k, dtype=np.uint64) * np.uint64(2) + np.uint64(1)
                      for k in (imgui.VERTEX_SIZE // 4, imgui.VERTEX_SIZE // 4, 8, 8))


@dataclass(frozen=True)
class Triangles:
    """The triangles of one ImGui frame, in drawing order: two independent 64-bit hashes of each
    (vertices, clip rect, texture) and its box (x0, y0, x1, y1) in display pixels, clipped."""

    h1: np.ndarray
    h2: np.ndarray
    boxes: np.ndarray

    @cached_property
    def _sorted(self) -> tuple[np.ndarray, bool]:
        """The order that sorts ``h1``, and whether a hash is there twice."""
        order = np.argsort(self.h1, kind="stable")
        s = self.h1[order]
        return order, bool(len(s) > 1 and np.any(s[1:] == s[:-1]))

    def changed_box(self, before: Triangles) -> tuple[float, float, float, float] | None:
        """The box holding every triangle drawn ``before`` and not now, or now and not before: outside
        it the two frames' pixels are equal (the same triangles, in the same order, over the same
        clear). An empty box (0, 0, 0, 0) when nothing differs; None when that cannot be told (a
        triangle twice in a frame, or the common ones in another order): draw the whole panel."""
        order, twice = before._sorted
        if twice or self._sorted[1]:
            return None
        if len(order):
            at = np.minimum(np.searchsorted(before.h1, self.h1, sorter=order), len(order) - 1)
            old = order[at]
            kept = (before.h1[old] == self.h1) & (before.h2[old] == self.h2)
        else:
            old, kept = np.zeros(len(self.h1), np.int64), np.zeros(len(self.h1), bool)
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
        """Every triangle ``draw_data`` draws (:class:`Triangles`): each vertex hashed once, a triangle
        from its three vertices' hashes and its command's, all lists at once (the window's panel:
        2,100 triangles of 6 commands, about 0.5 ms)."""
        verts, tris, clips, texs, counts = [], [], [], [], []
        base = 0
        for cmds in draw_data.cmd_lists:
            n, m = cmds.vtx_buffer.size(), cmds.idx_buffer.size()
            if not n or not m:
                continue
            verts.append(np.frombuffer(ctypes.string_at(cmds.vtx_buffer.data_address(), n * imgui.VERTEX_SIZE),
                                       np.uint32).reshape(n, imgui.VERTEX_SIZE // 4))
            idx = np.frombuffer(ctypes.string_at(cmds.idx_buffer.data_address(), m * imgui.INDEX_SIZE),
                                np.uint32 if imgui.INDEX_SIZE == 4 else np.uint16)
            for c in cmds.cmd_buffer:
                k = c.elem_count - c.elem_count % 3
                if k > 0:
                    tris.append(idx[c.idx_offset:c.idx_offset + k].astype(np.intp) + (c.vtx_offset + base))
                    clips.append(tuple(c.clip_rect))
                    texs.append(c.tex_ref.get_tex_id() & 0xFFFFFFFF)
                    counts.append(k // 3)
            base += n
        if not tris:
            empty = np.zeros(0, np.uint64)
            return Triangles(empty, empty, np.zeros((0, 4), np.float32))
        vtx = np.concatenate(verts)
        a, b, d = np.concatenate(tris).reshape(-1, 3).T
        clip = np.array(clips, np.float32)
        tails = np.concatenate([clip.view(np.uint32), np.array(texs, np.uint32)[:, None]], 1).astype(np.uint64)
        cmd = np.repeat(np.arange(len(counts)), counts)
        wide = vtx.astype(np.uint64)
        with np.errstate(over="ignore"):   # wrapping arithmetic
            v1, v2, c1, c2 = wide @ _V1, wide @ _V2, tails @ _T1[3:], tails @ _T2[3:]
            h1 = _mix(v1[a] * _T1[0] + v1[b] * _T1[1] + v1[d] * _T1[2] + c1[cmd])
            h2 = _mix(v2[a] * _T2[0] + v2[b] * _T2[1] + v2[d] * _T2[2] + c2[cmd])
        xs, ys = np.ascontiguousarray(vtx[:, 0]).view(np.float32), np.ascontiguousarray(vtx[:, 1]).view(np.float32)
        box = np.empty((len(a), 4), np.float32)
        for j, (q, f) in enumerate(((xs, np.minimum), (ys, np.minimum), (xs, np.maximum), (ys, np.maximum))):
            f(f(q[a], q[b]), q[d], out=box[:, j])   # (axis-1 reductions of 3 are slow)
        lo, hi = clip[:, [0, 1, 0, 1]][cmd], clip[:, [2, 3, 2, 3]][cmd]
        return Triangles(h1, h2, np.clip(box, lo, hi))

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
