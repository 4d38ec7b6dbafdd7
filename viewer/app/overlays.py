"""Context overlays: the bounding box and the boundary-surface wireframe, depth-tested.

The volume image has no depth of its own for GL, so the front depth of the
rendered volume is rebuilt here: the boundary faces of the mesh are drawn
into the depth buffer only (no colour) with the same camera; the depth where
a ray first enters the mesh is exactly the front depth of the volume. Lines
are then drawn with the depth test, so edges behind the front surface are
hidden. Without boundary faces (a mesh that is not in memory) the lines are
drawn without depth test.
"""

from __future__ import annotations

import moderngl
import numpy as np

from viewer.app.shaders import load_program, uniform
from viewer.model.camera import Camera

BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                      [0, 4], [1, 5], [2, 6], [3, 7]])


def box_corners(bounds: tuple[float, ...]) -> np.ndarray:
    """The 8 corners (x fastest) of ``(xmin, xmax, ymin, ymax, zmin, zmax)``."""
    b = np.asarray(bounds, float)
    return np.array([[b[i], b[2 + j], b[4 + k]] for k in (0, 1) for j in (0, 1) for i in (0, 1)])


def face_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (e, 2) of triangles (f, 3)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def view_projection(camera: Camera, width: int, height: int, bounds: tuple[float, ...]) -> np.ndarray:
    """World -> GL clip matrix (4, 4), matching :meth:`Camera.project` on screen.

    Camera eye space has z along the view direction; GL looks down -z, hence the sign.
    Near and far planes bracket the bounding box.
    """
    right, up, fwd = camera.basis()
    eye = np.asarray(camera.position, float)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, up, -fwd
    view[:3, 3] = -view[:3, :3] @ eye
    depth = (box_corners(bounds) - eye) @ fwd
    far = max(float(depth.max()) * 1.05, 1e-6)
    near = max(float(depth.min()) * 0.95, far * 1e-4)
    sx, sy = camera.screen_scale(width, height)
    proj = np.zeros((4, 4))
    if camera.parallel_projection:
        proj[0, 0], proj[1, 1] = 1 / sx, 1 / sy
        proj[2, 2], proj[2, 3], proj[3, 3] = -2 / (far - near), -(far + near) / (far - near), 1
    else:
        proj[0, 0], proj[1, 1] = 1 / sx, 1 / sy
        proj[2, 2], proj[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
        proj[3, 2] = -1
    return proj @ view


class Overlays:
    """GL buffers for the box, the wireframe and the depth pre-pass of one mesh."""

    def __init__(self, ctx: moderngl.Context, bounds: tuple[float, ...],
                 points: np.ndarray | None = None, faces: np.ndarray | None = None,
                 edges: np.ndarray | None = None) -> None:
        self.ctx = ctx
        self.bounds = tuple(float(b) for b in bounds)
        self.program = load_program(ctx, "overlay")
        corners = box_corners(self.bounds).astype("f4")
        self._box = self._lines(corners, BOX_EDGES)
        self._wire = self._surface = None
        if points is not None and faces is not None and len(faces):
            pts = np.ascontiguousarray(points, dtype="f4")
            self._wire = self._lines(pts, face_edges(faces) if edges is None else edges)
            self._surface = self._triangles(pts, faces)

    @property
    def has_depth(self) -> bool:
        return self._surface is not None

    def _lines(self, pts: np.ndarray, edges: np.ndarray) -> tuple:
        vbo = self.ctx.buffer(pts.tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(edges, dtype="u4").tobytes())
        return vbo, ibo, self.ctx.vertex_array(self.program, [(vbo, "3f", "in_position")],
                                               index_buffer=ibo, index_element_size=4)

    def _triangles(self, pts: np.ndarray, faces: np.ndarray) -> tuple:
        return self._lines(pts, faces)

    def draw(self, camera: Camera, viewport: tuple[int, int, int, int], *, box: bool = True,
             wireframe: bool = False) -> None:
        """Draw the chosen overlays over the image in ``viewport`` (framebuffer pixels)."""
        if not (box or (wireframe and self._wire)):
            return
        ctx = self.ctx
        ctx.viewport = viewport
        ctx.scissor = viewport
        mvp = view_projection(camera, viewport[2], viewport[3], self.bounds)
        uniform(self.program, "mvp").write(mvp.T.astype("f4").tobytes())
        try:
            if self._surface is not None:
                self._depth_prepass(viewport)
                ctx.enable(moderngl.DEPTH_TEST)
            else:
                ctx.disable(moderngl.DEPTH_TEST)
            ctx.enable(moderngl.BLEND)
            ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
            if wireframe and self._wire is not None:
                self._draw_lines(self._wire, (0.85, 0.85, 0.85, 0.35), bias=2e-4)
            if box:
                self._draw_lines(self._box, (1.0, 0.85, 0.3, 0.9), bias=2e-4)
        finally:
            ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND | moderngl.CULL_FACE)
            ctx.scissor = None

    def _depth_prepass(self, viewport: tuple[int, int, int, int]) -> None:
        """Boundary faces into the depth buffer only (the frame cleared depth to 1 before the image).

        Blending (ZERO, ONE) keeps the colour: moderngl's per-framebuffer colour mask
        does not survive its own state caching reliably, a blend function does.
        """
        ctx = self.ctx
        ctx.enable(moderngl.DEPTH_TEST | moderngl.BLEND | moderngl.CULL_FACE)
        ctx.front_face = "ccw"   # boundary faces are outward oriented: the front faces are where rays enter
        ctx.cull_face = "back"
        ctx.depth_func = "<"
        ctx.blend_func = moderngl.ZERO, moderngl.ONE
        uniform(self.program, "depth_bias").value = 0.0
        uniform(self.program, "color").value = (0.0, 0.0, 0.0, 0.0)
        # push the surface back by its depth slope: lines lying on it (silhouettes seen at a grazing
        # angle) then pass the test along their whole length instead of dashing
        ctx.polygon_offset = (2.0, 4.0)
        assert self._surface is not None  # drawn only when there is one (draw)
        self._surface[2].render(moderngl.TRIANGLES)
        ctx.polygon_offset = (0.0, 0.0)
        ctx.disable(moderngl.CULL_FACE)

    def _draw_lines(self, buffers: tuple, color: tuple[float, ...], bias: float) -> None:
        self.ctx.depth_func = "<="
        uniform(self.program, "depth_bias").value = bias
        uniform(self.program, "color").value = color
        buffers[2].render(moderngl.LINES)

    def release(self) -> None:
        for group in (self._box, self._wire, self._surface):
            for obj in group or ():
                obj.release()
        self.program.release()


