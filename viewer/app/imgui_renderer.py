"""Dear ImGui draw data on moderngl (a port of imgui's OpenGL 3 backend, textures included).

ImGui 1.92 hands the backend its textures (the font atlas grows on demand):
``platform_io.textures`` lists those to create, update or destroy each frame.
Texture ids given to ImGui are the GL names of moderngl textures kept here.
"""

from __future__ import annotations

import ctypes
import zlib

import moderngl
import numpy as np
from imgui_bundle import imgui

from viewer.app.shaders import load_program, uniform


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

    def render(self, draw_data: imgui.ImDrawData) -> None:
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
                self._draw_list(cmds, fh)
        finally:
            ctx.scissor = None

    def _draw_list(self, cmds: imgui.ImDrawList, fb_height: int) -> None:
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
            self.ctx.scissor = (int(x0), int(fb_height - y1), int(x1 - x0), int(y1 - y0))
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
