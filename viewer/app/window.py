"""The interactive window: GLFW + moderngl, Dear ImGui panels, progressive volume image.

What is shown is :class:`viewer.app.state.ViewerState`, changed through the
model's actions; while the camera moves the GPU preview
(:mod:`viewer.app.preview`) is on screen, at rest the exact renderer's tiles.

Everything here runs on the GL (main) thread and never waits for a kernel or
a disk read: renders run in :mod:`viewer.app.scheduler`'s worker, the
histogram and boundary faces in a preparation thread, screenshots in a
separate ``ugview render`` process (:mod:`viewer.app.export`). One call of
:meth:`ViewerApp.step` is one frame: events, results of the workers, UI,
drawing; tests drive it frame by frame with synthetic events.
"""

from __future__ import annotations

import queue
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import glfw
import moderngl
import numpy as np
from imgui_bundle import imgui, implot

from viewer.app.backend import RenderBackend
from viewer.app.export import Exporter
from viewer.app.fields import FieldCatalog
from viewer.app.gl_image import GLImage
from viewer.app.imgui_renderer import ImGuiRenderer, Triangles
from viewer.app.interaction import KEYS_HELP, CameraController
from viewer.app.overlays import Overlays
from viewer.app.panels import Panels
from viewer.app.preview import GLPreview
from viewer.app.scene import Scene
from viewer.app.scheduler import (
    COARSE,
    COARSE_FIRST_S,
    FULL,
    Message,
    Scheduler,
    ViewState,
    lower_thread_priority,
)
from viewer.app.state import PANEL_WIDTH, ScreenStatus, ViewerModel, ViewerState
from viewer.errors import UgviewError
from viewer.model.camera import Camera
from viewer.model.session import Session
from viewer.model.transfer import TransferFunction

if TYPE_CHECKING:
    import ctypes

    from viewer.render.cl import Runtime

    GLFWWindow = ctypes._Pointer[glfw._GLFWwindow]  # what glfw.create_window returns

__all__ = ["PANEL_WIDTH", "ViewerApp"]
UI_BACKGROUND = (0.11, 0.11, 0.12)
# a transfer-function edit with the camera still whose re-composite is expected within this (the
# last one's time; a slower one gets a coarse re-composite first, scheduler.COARSE_FIRST_S): the
# previous exact image stays on screen until the new one replaces it, with no GPU preview in between.
# The preview is for motion: on llvmpipe its frame costs 10-15 ms of the CPU the composite needs, and
# beside a composite on both cores it took 40-65 ms of wall (x8's colour-map changes, whose
# re-composite of 0.16-0.23 s was over the 0.15 s this was before)
HOLD_RECOMPOSITE_S = COARSE_FIRST_S
HOLD_S = 0.5   # the longest the previous image stays for an edit; then the preview shows it
FONT_SIZE = 15.0


class ViewerApp:
    """One window on one scene.

    Parameters
    ----------
    scene : what to show (see :func:`viewer.app.scene.open_scene`)
    session : camera, transfer function, method, sizes to start from
    visible : False opens a hidden window (tests, snapshots)
    backend : the render callable (default :class:`RenderBackend` on ``scene``)
    """

    def __init__(self, scene: Scene, session: Session, *, visible: bool = True,
                 backend: RenderBackend | None = None, coarse_factor: int = 4, settle: float = 0.12) -> None:
        _no_tqdm_monitor()
        # `ugview view` runs with a 1 ms GIL switch interval (viewer.cli._process_settings): frames
        # went over 33 ms at the default 5 ms while an out-of-core render streamed
        self.scene = scene
        self.session = session
        # what is shown, changed only through the model's actions (panels, input handlers, scripts)
        self.fields = FieldCatalog.of_scene(scene)   # its fields and steps (the side panel's list and slider)
        field = getattr(session, "field", None)
        self.model = ViewerModel(ViewerState.of(session.camera, session.tf, session.method, session.overlays,
                                                None if field == self.fields.default else field,
                                                getattr(session, "step", None)),
                                 scene.bounds, fields=tuple(self.fields.names), n_steps=self.fields.n_steps)
        self.window = _open_window(session.size, visible, f"ugview - {Path(scene.path).name}")
        self._window_size = tuple(glfw.get_window_size(self.window))   # then kept by GLFW's callbacks
        self._fb_size = tuple(glfw.get_framebuffer_size(self.window))
        self.ctx = moderngl.create_context()
        _ = self.ctx.error  # context creation may leave a benign error flag; start clean
        self._init_imgui()
        self.image = GLImage(self.ctx)
        self.overlays = Overlays(self.ctx, scene.bounds)
        # TF edits re-composite MIR views; MIR does not read metacells, so a .ugc re-renders instead
        self.backend = backend or RenderBackend(scene, memory=session.memory,
                                                tf_edits_use_mir=getattr(scene, "kind", "ugm") != "ugc")
        if hasattr(self.backend, "keep_fields"):
            self.backend.keep_fields = len(self.fields.names) > 1 or self.fields.n_steps > 1
        _prewarm_kernels(self.backend, session.method)
        self.scheduler = Scheduler(self.backend, coarse_factor=coarse_factor, settle=settle)
        self.scheduler.messages = _WakingQueue()   # a worker's message wakes run()'s wait at once
        self.exporter = Exporter()
        self.controller = CameraController()
        self.cursor = (-1.0, -1.0)  # last cursor position seen (window pixels); events carry none
        self.frame_times: deque[float] = deque(maxlen=100_000)
        self.phases = FramePhases()   # where each frame's time went (wall and this thread's CPU)
        self.frame_drawn = False   # the last step drew and swapped (else nothing on screen changed)
        self.read_s = 0.0   # seconds the last step's capture read back (not the frame's: benchmarks subtract it)
        self._drawn_key: tuple | None = None   # what the window shows: its frame's inputs (see _draw_ui_frame)
        self._last_shot: np.ndarray | None = None   # the capture of the frame on screen, if it was captured
        self.drawn_part = "all"   # what the last drawn frame drew: all, panel, view, panel+view, tiles or panel+tiles
        self.drawn_panel_rect: tuple[int, int, int, int] | None = None   # of the panel, what it drew (None: all)
        self._drawn_tris: Triangles | None = None   # what ImGui drew in the frame on screen (its triangles)
        self._preserved = _swap_keeps_back_buffer(self.ctx, self.window, Panels.background(UI_BACKGROUND))
        self.full_state: ViewState | None = None   # the view (camera, TF, size) the full texture shows
        self.status = ""
        self.preview: GLPreview | None = None     # the GPU preview (once the grid is loaded)
        self.showing_preview = False
        self.holding_previous = False   # the previous exact image stays until a fast re-composite replaces it
        self.coarse_state: ViewState | None = None  # the view the coarse CPU image shows
        self.show_help = False
        self.opened_at = time.perf_counter()
        self.first_image_s: float | None = None   # seconds from opening to the first image
        self.last_stats: dict = {}
        self.gl_errors: list[str] = []
        self._prep_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ugview-prep",
                                             initializer=lower_thread_priority)
        self._prep: Future | None = self._prep_pool.submit(scene.compute_context)
        self.panels = Panels(self)
        self.model.listeners.append(self._on_state_change)
        self._install_callbacks()
        self.closed = False

    # ------------------------------------------------------------ set-up
    def _init_imgui(self) -> None:
        imgui.create_context()
        implot.create_context()
        io = imgui.get_io()
        io.set_ini_filename(None)  # no imgui.ini dropped into the user's folder
        font = _ui_font()
        if font:
            io.fonts.add_font_from_file_ttf(font, FONT_SIZE)
        imgui.style_colors_dark()
        style = imgui.get_style()
        style.window_rounding = 0.0
        style.frame_rounding = 3.0
        self.ui = ImGuiRenderer(self.ctx)

    def _install_callbacks(self) -> None:
        w = self.window
        # sizes come from GLFW's callbacks, not a query each use: under Xvfb every query is a round
        # trip to the X server (27 a frame took 10 ms of a loaded frame)
        self._window_size = tuple(glfw.get_window_size(w))
        self._fb_size = tuple(glfw.get_framebuffer_size(w))
        glfw.set_window_size_callback(w, self.on_window_size)
        glfw.set_framebuffer_size_callback(w, self.on_framebuffer_size)
        glfw.set_mouse_button_callback(w, self.on_mouse_button)
        glfw.set_cursor_pos_callback(w, self.on_cursor_pos)
        glfw.set_scroll_callback(w, self.on_scroll)
        glfw.set_key_callback(w, self.on_key)
        glfw.set_char_callback(w, self.on_char)
        glfw.set_window_refresh_callback(w, self.on_refresh)

    def on_refresh(self, window: object) -> None:
        """The window system lost the window's pixels (exposed, restored): the next frame draws."""
        self._drawn_key = None

    # ------------------------------------------------------------ geometry
    def on_window_size(self, window: object, width: int, height: int) -> None:
        self._window_size = (width, height)

    def on_framebuffer_size(self, window: object, width: int, height: int) -> None:
        self._fb_size = (width, height)

    @property
    def fb_scale(self) -> float:
        ww, _ = self._window_size
        fw, _ = self._fb_size
        return fw / ww if ww else 1.0

    @property
    def view_rect(self) -> tuple[int, int, int, int]:
        """The volume's region in window pixels: (x, y from the top, width, height)."""
        ww, wh = self._window_size
        return PANEL_WIDTH, 0, max(1, ww - PANEL_WIDTH), max(1, wh)

    @property
    def render_size(self) -> tuple[int, int]:
        """The full-resolution image size, in framebuffer pixels (one texel a pixel)."""
        fw, fh = self._fb_size
        x0 = int(round(PANEL_WIDTH * self.fb_scale))
        return max(1, fw - x0), max(1, fh)

    def gl_viewport(self) -> tuple[int, int, int, int]:
        fw, fh = self._fb_size
        w, h = self.render_size
        return fw - w, 0, w, h

    def in_view(self, x: float, y: float) -> bool:
        vx, vy, vw, vh = self.view_rect
        return vx <= x < vx + vw and vy <= y < vy + vh

    # ------------------------------------------------------------ state (read-only views of the model)
    @property
    def state(self) -> ViewerState:
        return self.model.state

    @property
    def camera(self) -> Camera:
        """The current camera, frozen: change it with ``model.set_camera`` / ``orbit`` / ``zoom``."""
        return self.model.state.camera

    @property
    def tf(self) -> TransferFunction:
        return self.model.state.tf

    @property
    def method(self) -> str:
        return self.model.state.method

    def view_state(self) -> ViewState:
        w, h = self.render_size
        st = self.model.state
        return ViewState.of(st.camera, st.tf, st.method, w, h, st.field, st.step)

    # ------------------------------------------------------------ events
    def on_mouse_button(self, window: object, button: int, action: int, mods: int) -> None:
        io = imgui.get_io()
        io.add_mouse_button_event(button, action == glfw.PRESS)
        if action == glfw.RELEASE:
            self.controller.release()
            return
        x, y = self.cursor
        if io.want_capture_mouse or not self.in_view(x, y):
            return
        if button == glfw.MOUSE_BUTTON_LEFT:
            self.controller.press("pan" if mods & glfw.MOD_SHIFT else "orbit", x, y)
        elif button == glfw.MOUSE_BUTTON_RIGHT:
            self.controller.press("zoom", x, y)
        elif button == glfw.MOUSE_BUTTON_MIDDLE:
            self.controller.press("pan", x, y)

    def on_cursor_pos(self, window: object, x: float, y: float) -> None:
        imgui.get_io().add_mouse_pos_event(x, y)
        self.cursor = (x, y)
        if self.controller.mode is not None:
            cam = self.camera.copy()
            if self.controller.move(cam, x, y, self.view_rect[3]):
                self.model.set_camera(cam)

    def on_scroll(self, window: object, dx: float, dy: float) -> None:
        io = imgui.get_io()
        io.add_mouse_wheel_event(dx, dy)
        x, y = self.cursor
        if dy and not io.want_capture_mouse and self.in_view(x, y):
            self.model.zoom(1.1 ** dy)

    def on_key(self, window: object, key: int, scancode: int, action: int, mods: int) -> None:
        io = imgui.get_io()
        ik = _KEYS.get(key)
        if ik is not None:
            io.add_key_event(ik, action != glfw.RELEASE)
        if action == glfw.PRESS and not io.want_capture_keyboard:
            if key == glfw.KEY_R:
                self.reset_camera()
            elif key == glfw.KEY_ESCAPE and self.show_help:
                self.show_help = False
            elif key in (glfw.KEY_ESCAPE, glfw.KEY_Q):
                glfw.set_window_should_close(self.window, True)

    def on_char(self, window: object, codepoint: int) -> None:
        io = imgui.get_io()
        io.add_input_character(codepoint)
        if chr(codepoint) == "?" and not io.want_capture_keyboard:
            self.show_help = not self.show_help

    def _on_state_change(self, old: ViewerState, new: ViewerState) -> None:
        if new.camera != old.camera or new.method != old.method:
            self.scheduler.prepare_levels = ()   # MIR views ahead again only near an edit

    # ------------------------------------------------------------ actions
    def reset_camera(self) -> None:
        self.model.reset_camera()

    def look_along(self, axis: str) -> None:
        self.model.look_along(axis)

    def to_session(self) -> Session:
        """The current view as a session (what ``ugview render --session`` reproduces)."""
        s, st = self.session, self.model.state
        return Session(input=str(Path(self.scene.path).resolve()), camera=st.camera.copy(), tf=st.tf.copy(),
                       method=st.method, size=self.render_size, export_size=s.export_size,
                       memory=s.memory, overlays=st.overlays.to_dict())

    def apply_session(self, s: Session) -> None:
        if s.input is not None and Path(s.input).resolve() != Path(self.scene.path).resolve():
            raise UgviewError(f"session shows {s.input}, this window shows {self.scene.path}; "
                              "open it with 'ugview view --session'")
        self.model.set_state(ViewerState.of(s.camera, s.tf, s.method, s.overlays))
        self.session.export_size = s.export_size

    # ------------------------------------------------------------ frames
    def step(self, capture: bool = False) -> np.ndarray | None:
        """One frame. With ``capture`` returns the framebuffer (h, w, 3) uint8, row 0 at the top."""
        t0 = time.perf_counter()
        ph = self.phases
        ph.start()
        glfw.poll_events()
        ph.mark("events")
        self._poll_prep()
        self._apply(self.scheduler.drain())
        ph.mark("results")
        self.exporter.poll()
        self.image.resize(*self.render_size)
        self.scheduler.set_view(self.view_state())
        if self.preview is not None:   # the preview is of the default field at step 0 only
            self.scheduler.coarse_motion = not self.preview_shows_state
        if self.panels.tf_editor.hovered and not self.scheduler.prepare_levels:
            # the pointer is on the TF editor: an edit is near, have its MIR views ready (built
            # ahead only then: at every camera rest they would delay the next camera move)
            self.scheduler.prepare_levels = (COARSE, FULL)
        self.scheduler.tick()
        ph.mark("schedule")
        self._draw_ui_frame(capture)
        t_read = 0.0
        shot = None
        if capture and not self.frame_drawn:
            assert self._last_shot is not None   # a capture is drawn unless the last drawn frame's is kept
            t_read = time.perf_counter()
            shot = self._last_shot.copy()   # what the window still shows
            t_read = time.perf_counter() - t_read
            ph.skip()
        elif capture:
            self.ctx.finish()   # the frame's own rasterization (llvmpipe) stays in its time
            ph.mark("finish")
            t_read = time.perf_counter()
            shot = self.read_screen()
            self._last_shot = shot.copy()
            t_read = time.perf_counter() - t_read
            ph.skip()
        err = self.ctx.error
        if err != "GL_NO_ERROR" and len(self.gl_errors) < 100:
            self.gl_errors.append(err)
        if self.frame_drawn:
            glfw.swap_buffers(self.window)  # llvmpipe rasterizes here: part of the frame's cost
            ph.mark("swap")
        self.frame_times.append(time.perf_counter() - t0 - t_read)   # a capture's read-back left out
        self.read_s = t_read
        ph.end()
        return shot

    def _draw_ui_frame(self, capture: bool = False) -> None:
        """ImGui's frame (the panels' logic, always) and the drawing, unless nothing on screen would
        change (:attr:`frame_drawn` says which): then the window keeps the last frame it showed."""
        io = imgui.get_io()
        ww, wh = self._window_size
        io.display_size = imgui.ImVec2(ww, wh)
        s = self.fb_scale
        io.display_framebuffer_scale = imgui.ImVec2(s, s)
        now = time.perf_counter()
        io.delta_time = max(now - getattr(self, "_t_last", now - 1 / 60), 1e-4)
        self._t_last = now
        imgui.new_frame()
        self.panels.tf_editor.discrete_edit = False
        self.panels.draw()
        self.phases.mark("panels")
        # a widget being dragged (an opacity point, a slider): coarse images follow, the full one
        # waits for the mouse-up (a full composite cannot be interrupted half-way); a point added or
        # removed this frame (a double-click's second press) is one edit: its full image at once
        self.scheduler.hold_full = imgui.is_any_item_active() and imgui.is_mouse_down(0) \
            and not self.panels.tf_editor.discrete_edit
        # an edit made by a widget in this frame (a TF point released, a preset picked) starts its
        # render now, not a frame later; a job that ended since the frame's drain (the coarse
        # re-composite of a TF drag's last move, at its mouse-up) is drained first, else the
        # worker looked busy until the next frame (x8: the exact image submitted 38 ms after the
        # mouse-up, behind a frame that drew the GPU preview)
        sched = self.scheduler
        job = sched.job
        if job is not None and job[0].done() and sched.busy and sched.has_messages \
                and (job[1].level != FULL or job[1].state != self.view_state()):
            self._apply(sched.drain())
        self.scheduler.set_view(self.view_state())
        self.scheduler.tick()
        # what the view shows this frame, decided once the frame's edits and jobs are in, and the
        # status line written from it (into the line the panel kept for it at its top): written with
        # the panel, it said what the last frame showed (an edit picked in a widget: 'exact image' over
        # the previous image or the preview, until the next frame)
        vs = self.view_state()
        self.holding_previous = self._holds_previous(vs)
        if self.preview is not None and self.preview_shows_state and self.full_state is not None \
                and self.full_state != vs and not self.holding_previous:
            self.image.clear_full()   # the full image shows another view: the preview of this one instead
            self.full_state = None
        # the camera moved (or the TF changed) since the coarse image: the GPU preview shows this
        # view now, until the exact tiles replace it
        self.showing_preview = self.preview is not None and self.preview_shows_state and not self.image.complete \
            and self.coarse_state != vs and not self._coarse_follows_tf_drag(vs)
        self.panels.draw_status(self.screen_status())
        if self.show_help:
            self.show_help = self.panels.draw_keys(KEYS_HELP, self.view_rect)
        imgui.render()
        self.phases.mark("imgui")
        fw, fh = self._fb_size
        vp = self.gl_viewport()
        st = self.model.state
        under = None
        if self.showing_preview:
            assert self.preview is not None
            under = self.preview.render(st.camera, st.tf, vp[2], vp[3])
            self.ctx.screen.use()
            self.ctx.viewport = (0, 0, fw, fh)
        self.phases.mark("preview")
        draw_data = imgui.get_draw_data()
        ui_key = self.ui.frame_key(draw_data)
        in_panel = ui_key is not None and self.ui.max_x(draw_data) <= PANEL_WIDTH
        view_key = (self._fb_size, vp, self.image.version, tuple(st.tf.background),
                    None if under is None else (under.glo, self.preview._key if self.preview is not None else None),
                    id(self.overlays), self.overlays.has_depth, st.overlays.bounding_box, st.overlays.wireframe,
                    st.camera if (st.overlays.bounding_box or st.overlays.wireframe) else None)
        key = None if ui_key is None else (ui_key, view_key, in_panel)
        last = self._drawn_key
        if key is not None and key == last and not (capture and self._last_shot is None):
            # nothing on screen would change: no drawing, no swap (on llvmpipe a frame of the whole
            # window costs 10-15 ms of CPU, which a re-composite running beside it needs)
            self.frame_drawn = False
            return
        # where the swap keeps the back buffer (llvmpipe: a copy), only the part that changed is
        # drawn: the panel (an edit's widgets, the status line), the view (an image arriving) or
        # both apart, when ImGui draws nothing outside the panel now and did not the frame before;
        # of the panel only the box around the triangles ImGui draws now and did not before, or
        # the other way round (llvmpipe: the whole panel 4-5 ms of CPU, the status line 0.25 ms)
        part = "all"
        panel_rect: tuple[int, int, int, int] | None = None   # the panel's part drawn (None: all of it)
        tris = None
        if self._preserved and key is not None and last is not None and in_panel and last[2] \
                and view_key[:2] == last[1][:2]:
            ui_same, view_same = ui_key == last[0], view_key == last[1]
            if not ui_same:
                tris = self.ui.triangles(draw_data)
                box = tris.changed_box(self._drawn_tris) if self._drawn_tris is not None else None
                if box is not None:
                    panel_rect = self._panel_rect(box, vp[0])
            part = "panel" if view_same else "view" if ui_same else "panel+view"
            # only tiles of a streaming render arrived (no overlay over them): those tiles alone
            if not view_same and view_key[3:] == last[1][3:] and not st.overlays.bounding_box \
                    and not st.overlays.wireframe and self.image.can_draw_damage():
                part = "tiles" if ui_same else "panel+tiles"
        if part not in ("view", "tiles") and self._preserved:
            self._drawn_tris = tris if tris is not None else self.ui.triangles(draw_data)
        self._drawn_key = key
        self.drawn_panel_rect = panel_rect
        self._last_shot = None
        self.frame_drawn = True
        self.drawn_part = part
        self.ctx.screen.use()
        self.ctx.viewport = (0, 0, fw, fh)
        overlays = st.overlays.bounding_box or st.overlays.wireframe
        # the panel's colour (it draws no background of its own; the image covers the rest); depth
        # only for the overlays' pre-pass
        r, g, b = self.panels.background(UI_BACKGROUND)
        panel = part in ("panel", "panel+tiles", "panel+view")
        if part == "all":
            self.ctx.clear(r, g, b, depth=1.0) if overlays else self.ctx.clear(r, g, b)
        elif panel and panel_rect is None:
            self.ctx.clear(r, g, b, viewport=(0, 0, vp[0], fh))
        elif panel and panel_rect is not None and panel_rect[2] > 0 and panel_rect[3] > 0:
            self.ctx.clear(r, g, b, viewport=panel_rect)
        if part in ("view", "panel+view") and overlays:
            self.ctx.clear(r, g, b, depth=1.0, viewport=vp)
        if part in ("tiles", "panel+tiles"):
            self.image.draw_damage(vp)
        elif part != "panel":
            self.image.draw(vp, tuple(st.tf.background), under=under,
                            under_fbo=self.preview.fbo if under is not None and self.preview is not None else None)
            self.overlays.draw(st.camera, vp, box=st.overlays.bounding_box, wireframe=st.overlays.wireframe)
            self.ctx.screen.use()
            self.ctx.viewport = (0, 0, fw, fh)
        if part == "all" or (panel and panel_rect is None):
            self.ui.render(draw_data)
        elif panel and panel_rect is not None and panel_rect[2] > 0 and panel_rect[3] > 0:
            self.ui.render(draw_data, panel_rect)
        self.phases.mark("draw")

    def _panel_rect(self, box: tuple[float, float, float, float], panel_w: int) -> tuple[int, int, int, int]:
        """A box of ImGui's display pixels (x0, y0, x1, y1 from the top) as the framebuffer rectangle
        (x, y from the bottom, w, h) that covers it with a pixel to spare, within the panel; (0, 0, 0, 0)
        for an empty box."""
        import math

        x0, y0, x1, y1 = box
        if x1 <= x0 or y1 <= y0:
            return (0, 0, 0, 0)
        s, fh = self.fb_scale, self._fb_size[1]
        gx0, gx1 = max(0, math.floor(x0 * s) - 1), min(panel_w, math.ceil(x1 * s) + 1)
        gy0, gy1 = max(0, math.floor(fh - y1 * s) - 1), min(fh, math.ceil(fh - y0 * s) + 1)
        return (gx0, gy0, max(0, gx1 - gx0), max(0, gy1 - gy0))

    def _holds_previous(self, vs: ViewState) -> bool:
        """The transfer function changed with the camera still and the last re-composite took at
        most :data:`HOLD_RECOMPOSITE_S`: the exact image of the previous one stays on screen (for
        at most :data:`HOLD_S`) until the new exact one replaces it, without a preview between."""
        sched, full = self.scheduler, self.full_state
        if full is None or full == vs or not vs.same_geometry(full) or not self.image.complete:
            return False
        # none yet: expected fast (the MIR views built ahead made their records resident), as the
        # scheduler expects it (no coarse one first); a slow one shows the preview after HOLD_S
        fast = sched.recomposite_s is None or sched.recomposite_s <= HOLD_RECOMPOSITE_S
        # a widget held (a drag): only where coarse re-composites follow it (they replace the image)
        follows = not sched.hold_full or sched._recomposites(vs, COARSE)
        return fast and follows and time.perf_counter() - sched.changed_at < HOLD_S and sched._recomposites(vs, FULL)

    def _coarse_follows_tf_drag(self, vs: ViewState) -> bool:
        """A transfer-function widget is dragged with the camera still and coarse re-composites of
        this camera follow it (exact, a sixteenth of the pixels, tens of ms): the coarse image stays
        on screen until the next one, without a GPU preview drawn every move (on llvmpipe each one
        costs the frame about 12 ms of CPU, beside the composites). So too after the mouse-up while
        the coarse re-composite of this very view runs (the drag's last move): it is on screen in
        milliseconds, and the exact one starts once it is in."""
        sched = self.scheduler
        job = sched.job
        coming = job is not None and job[1].level == COARSE and job[1].state == vs and sched.busy \
            and not job[2].is_set()
        return ((sched.hold_full or coming) and self.coarse_state is not None
                and vs.same_geometry(self.coarse_state) and sched._recomposites(vs, COARSE))

    def read_screen(self) -> np.ndarray:
        from OpenGL import GL

        # not ctx.screen.read(): moderngl selects GL_COLOR_ATTACHMENT0, invalid on the default framebuffer
        fw, fh = self._fb_size
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glReadBuffer(GL.GL_BACK)
        # BGRA, the window's own layout on Mesa: a copy (0.4 ms at 1260 x 720) where RGB took 2.3 ms
        raw = GL.glReadPixels(0, 0, fw, fh, GL.GL_BGRA, GL.GL_UNSIGNED_BYTE)
        return np.frombuffer(raw, np.uint8).reshape(fh, fw, 4)[::-1, :, 2::-1].copy()

    def view_pixels(self, screen: np.ndarray) -> np.ndarray:
        """The volume's region of a :meth:`read_screen` capture."""
        x0, _, w, h = self.gl_viewport()
        return screen[screen.shape[0] - h:, x0:x0 + w]

    def _apply(self, messages: list[Message]) -> None:
        for m in messages:
            if m.kind == "tile":
                assert m.data is not None  # tiles and images carry their pixels
                self._start_full_if_new()
                self.image.put_tile(m.x0, m.y0, m.data)
            elif m.kind == "image" and m.level == COARSE:
                assert m.data is not None
                self._show_coarse(m.data)
            elif m.kind == "image" and m.level == FULL:
                assert m.data is not None
                self._start_full_if_new()
                self.image.put_tile(0, 0, m.data)
            elif m.kind == "done" and m.level in (COARSE, FULL):
                if self.first_image_s is None:
                    self.first_image_s = time.perf_counter() - self.opened_at
                self.last_stats = dict(m.stats, seconds=m.stats.get("seconds", m.seconds), level=m.level)
            elif m.kind == "failed":
                self.status = f"render failed: {m.text}"

    def _job_state(self) -> ViewState:
        return self.scheduler.job[1].state if self.scheduler.job else self.view_state()

    def _start_full_if_new(self) -> None:
        st = self._job_state()
        if st != self.full_state:   # another camera or TF: old full tiles would be wrong here
            self.image.clear_full()
            self.full_state = st

    def _show_coarse(self, img: np.ndarray) -> None:
        self.image.set_coarse(img)
        self.coarse_state = self._job_state()
        if self._job_state() != self.full_state:
            # a coarse image of a newer view (camera or TF edit): it shows, not the stale full one
            self.image.clear_full()
            self.full_state = None

    def _poll_prep(self) -> None:
        if self._prep is None or not self._prep.done():
            return
        fut, self._prep = self._prep, None
        if fut.exception() is not None:
            self.status = f"histogram / boundary failed: {fut.exception()}"
            return
        grid = getattr(self.scene, "preview", None)
        if grid is not None and self.preview is None:
            try:
                self.preview = GLPreview(self.ctx, *grid)
                self.scheduler.coarse_motion = False   # the preview follows the camera, not CPU renders
                # drawn once now, off screen: llvmpipe compiles its shader at the first draw (0.1-0.4 s
                # on a shared machine), which would otherwise be the first camera move's frame
                _, _, vw, vh = self.gl_viewport()
                st = self.model.state
                self.preview.render(st.camera, st.tf, vw, vh)
                self.ctx.finish()
                self.ctx.screen.use()
            except Exception as e:  # noqa: BLE001 - no 3D textures: coarse CPU images follow instead
                self.status = f"GPU preview unavailable: {e}"
        if self.scene.boundary is not None and self.scene.mesh is not None:
            self.overlays.release()
            self.overlays = Overlays(self.ctx, self.scene.bounds, self.scene.mesh.points, self.scene.boundary,
                                     getattr(self.scene, "boundary_edges", None))

    def screen_status(self) -> ScreenStatus:
        """Which image is on screen and what the worker is doing (the view's status line)."""
        sched = self.scheduler
        full = self.full_done
        job = sched.job
        running = job[1].level if sched.busy and job else ""
        if running == FULL and job is not None and not job[1].progressive:
            running = "re-composite"   # a fast one, shown whole: no tiles, no progress to show
        done, total = sched.progress
        fraction = 1.0 if full else (done / total if total and running == FULL else 0.0)
        if full:
            showing = "exact"
        elif self.holding_previous:
            showing = "previous"
        elif self.showing_preview:
            showing = "preview"
        elif self.image.has_coarse:
            showing = "coarse"
        else:
            showing = "nothing yet"
        note = ""
        if self.first_image_s is None and not sched.last_error:
            note = f"first image: {self._first_wait()}, {time.perf_counter() - self.opened_at:.0f} s"
        return ScreenStatus(showing=showing, running=running, fraction=fraction, note=note)

    def _first_wait(self) -> str:
        """What the first image waits for (the status line says it, so a long first wait is explained)."""
        be = self.backend
        try:
            method = be.resolve(self.model.state.method) if hasattr(be, "resolve") else ""
        except Exception:  # noqa: BLE001 - the render reports it
            method = ""
        if method == "ooc" and getattr(be, "_metacell_path", "") is None and getattr(self.scene, "kind", "") != "ugc":
            return "building the metacells for out-of-core rendering (once a mesh, kept in the cache)"
        return "starting OpenCL and building its kernels (once a session)"

    @property
    def preview_shows_state(self) -> bool:
        """The GPU preview's grid holds what is shown: the default field at step 0 (another field
        or step shows coarse and exact images only)."""
        st = self.model.state
        return st.field is None and not st.step

    @property
    def has_context(self) -> bool:
        """The boundary faces are loaded: overlays are depth-tested against the mesh."""
        return self.overlays.has_depth

    @property
    def full_done(self) -> bool:
        """The full-resolution image of the current view is on screen."""
        return self.scheduler.shown_full == self.view_state() and not self.scheduler.has_messages

    def run_until(self, condition, timeout: float = 60.0, capture: bool = False):  # noqa: ANN001, ANN201
        """Step frames until ``condition()`` holds (tests, snapshots); returns the last capture."""
        t_end = time.perf_counter() + timeout
        shot = None
        while time.perf_counter() < t_end and not glfw.window_should_close(self.window):
            shot = self.step(capture=capture)
            if self.scheduler.last_error:
                raise RuntimeError(f"viewer: render failed: {self.scheduler.last_error}")
            if condition():
                return self.step(capture=capture) if capture else shot
            time.sleep(0.002)
        raise TimeoutError("viewer: condition not reached in time")

    def run(self) -> None:
        """The event loop, until the window is closed.

        It never spins: between frames it waits for input or a worker's message (which posts an
        empty GLFW event), at most 10 ms while a render runs or a view waits to settle, else 0.5 s;
        on a few cores a spinning UI thread takes the CPU the renderer needs.
        """
        while not glfw.window_should_close(self.window):
            self.step()
            self.wait()

    def idle_wait(self) -> float:
        """How long :meth:`run` may sleep before the next frame, unless an event or a worker's
        message (which posts an empty GLFW event) wakes it first.

        While a render runs the UI thread draws nothing new until its tiles or progress arrive
        (messages, which wake it), so it sleeps and leaves the cores to the render: a frame under
        llvmpipe costs 10-15 ms of CPU (llvmpipe was about a third of the process's CPU during
        transfer-function edits, perf). A view waiting to settle wakes when it is due
        (``Scheduler.wake_at``).
        """
        sched = self.scheduler
        if sched.has_messages:
            return 0.0
        if self.exporter.running or self.model.state.playing:
            return 0.01
        if sched.wake_at is not None:
            return min(0.1, max(0.0, sched.wake_at - time.perf_counter()))
        if self.holding_previous:   # then the preview shows the edit, if its re-composite runs late
            return max(0.0, sched.changed_at + HOLD_S - time.perf_counter())
        if self._prep is not None or (sched.shown_full != sched.target and not sched.busy):
            return 0.1
        return 1.0 if sched.busy else 0.5   # a job always ends with a message (done, failed, cancelled)

    def wait(self) -> None:
        """Sleep until an event, a worker's message or :meth:`idle_wait` (one turn of :meth:`run`)."""
        timeout = self.idle_wait()
        if timeout > 0:
            glfw.wait_events_timeout(timeout)

    def close(self) -> None:
        """Stop the workers (joined), free GL objects, close the window."""
        if self.closed:
            return
        self.closed = True
        self.exporter.cancel()
        self.scheduler.close()
        self._prep_pool.shutdown(wait=True, cancel_futures=True)
        self.backend.close() if hasattr(self.backend, "close") else None
        self.image.release()
        if self.preview is not None:
            self.preview.release()
        self.overlays.release()
        self.ui.release()
        implot.destroy_context()
        imgui.destroy_context()
        glfw.destroy_window(self.window)
        glfw.terminate()


class FramePhases:
    """Where a frame's time goes: wall and GL-thread CPU seconds of each named part of :meth:`ViewerApp.step`.

    ``frames`` holds one dict a frame, ``{part: (wall, cpu)}`` plus ``"total"`` (the read-back of a
    capture left out, as in ``frame_times``). Wall minus CPU is time the GL thread did not run:
    waiting for the GIL behind a worker, for the OS (other processes) or in a blocking call
    (llvmpipe's rasterizer threads at ``finish`` or ``swap``). Two clock reads a part: cheap.
    """

    def __init__(self, maxlen: int = 100_000) -> None:
        self.frames: deque[dict[str, tuple[float, float]]] = deque(maxlen=maxlen)
        self._cur: dict[str, tuple[float, float]] = {}
        self._t0 = self._c0 = self._t = self._c = 0.0
        self._skipped = (0.0, 0.0)

    def start(self) -> None:
        self._t0 = self._t = time.perf_counter()
        self._c0 = self._c = time.thread_time()
        self._cur = {}
        self._skipped = (0.0, 0.0)

    def mark(self, part: str) -> None:
        t, c = time.perf_counter(), time.thread_time()
        w0, c0 = self._cur.get(part, (0.0, 0.0))
        self._cur[part] = (w0 + t - self._t, c0 + c - self._c)
        self._t, self._c = t, c

    def skip(self) -> None:
        """What ran since the last mark is not the frame's (a capture's read-back)."""
        t, c = time.perf_counter(), time.thread_time()
        self._skipped = (self._skipped[0] + t - self._t, self._skipped[1] + c - self._c)
        self._t, self._c = t, c

    def end(self) -> None:
        t, c = time.perf_counter(), time.thread_time()
        self._cur["total"] = (t - self._t0 - self._skipped[0], c - self._c0 - self._skipped[1])
        self.frames.append(self._cur)


class _WakingQueue(queue.Queue):
    """The scheduler's message queue: each message also wakes the GL thread's event wait."""

    def put(self, item, block: bool = True, timeout: float | None = None) -> None:  # noqa: ANN001
        super().put(item, block, timeout)
        try:
            glfw.post_empty_event()   # thread-safe in GLFW
        except Exception:  # noqa: BLE001 - GLFW already terminated (window closed): nothing to wake
            pass


def _swap_keeps_back_buffer(ctx: moderngl.Context, window: GLFWWindow, color: tuple[float, ...]) -> bool:
    """Whether a swap leaves the back buffer as it was drawn (a copy swap, as Mesa's software
    rasterizers do): two frames of two shades of ``color`` one level apart (not seen as a flash),
    then the back buffer read back holds the last one. A flip (two or three buffers) shows an older
    frame or nothing there: every frame is then drawn whole. UGVIEW_FULL_FRAMES=1 forces that."""
    import os

    from OpenGL import GL

    if os.environ.get("UGVIEW_FULL_FRAMES") == "1":
        return False
    levels = [min(254, int(round(float(c) * 255))) for c in color[:3]]
    shades = [tuple(v / 255 for v in levels), tuple((v + 1) / 255 for v in levels)]
    try:
        ctx.screen.use()
        for r, g, b in shades:
            ctx.clear(r, g, b)
            glfw.swap_buffers(window)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glReadBuffer(GL.GL_BACK)
        got = np.frombuffer(GL.glReadPixels(0, 0, 1, 1, GL.GL_RGB, GL.GL_UNSIGNED_BYTE), np.uint8)
    except Exception:  # noqa: BLE001 - no read-back: assume nothing
        return False
    return [int(v) for v in got[:3]] == [v + 1 for v in levels]


def _no_tqdm_monitor() -> None:
    """Renderers' (disabled) progress bars would start tqdm's monitor thread, which outlives the window."""
    try:
        import tqdm

        tqdm.tqdm.monitor_interval = 0
    except ImportError:
        pass


def _open_window(size: tuple[int, int], visible: bool, title: str = "ugview") -> GLFWWindow:
    if not glfw.init():
        raise UgviewError("cannot open a window: no display (set DISPLAY, or run under xvfb-run)")
    glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
    glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
    glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
    glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
    glfw.window_hint(glfw.VISIBLE, bool(visible))
    glfw.window_hint(glfw.DEPTH_BITS, 24)
    w, h = size
    window = glfw.create_window(int(w) + PANEL_WIDTH, int(h), title, None, None)
    if not window:
        glfw.terminate()
        raise UgviewError("cannot open an OpenGL 3.3 window (no GL driver? try Mesa llvmpipe)")
    glfw.make_context_current(window)
    glfw.swap_interval(1 if visible else 0)
    return window


def _ui_font() -> str | None:
    from importlib import resources

    try:
        p = resources.files("imgui_bundle").joinpath("assets/fonts/DroidSans.ttf")
        return str(p) if p.is_file() else None
    except (ModuleNotFoundError, FileNotFoundError):
        return None


_KEYS = {
    glfw.KEY_TAB: imgui.Key.tab, glfw.KEY_LEFT: imgui.Key.left_arrow, glfw.KEY_RIGHT: imgui.Key.right_arrow,
    glfw.KEY_UP: imgui.Key.up_arrow, glfw.KEY_DOWN: imgui.Key.down_arrow, glfw.KEY_HOME: imgui.Key.home,
    glfw.KEY_END: imgui.Key.end, glfw.KEY_DELETE: imgui.Key.delete, glfw.KEY_BACKSPACE: imgui.Key.backspace,
    glfw.KEY_ENTER: imgui.Key.enter, glfw.KEY_KP_ENTER: imgui.Key.keypad_enter,
    glfw.KEY_ESCAPE: imgui.Key.escape, glfw.KEY_A: imgui.Key.a, glfw.KEY_C: imgui.Key.c,
    glfw.KEY_V: imgui.Key.v, glfw.KEY_X: imgui.Key.x, glfw.KEY_Z: imgui.Key.z,
    glfw.KEY_LEFT_CONTROL: imgui.Key.mod_ctrl, glfw.KEY_RIGHT_CONTROL: imgui.Key.mod_ctrl,
    glfw.KEY_LEFT_SHIFT: imgui.Key.mod_shift, glfw.KEY_RIGHT_SHIFT: imgui.Key.mod_shift,
}


def _prewarm_kernels(backend: object, method: str) -> None:
    """Build the OpenCL kernels the first images need on a background thread, as the window opens.

    The first coarse image otherwise waits for PoCL to compile them (seconds on a cold
    kernel cache); the window says so meanwhile (:meth:`ViewerApp.screen_status`).
    """
    resolve = getattr(backend, "resolve", None)
    if resolve is None:
        return
    try:
        chosen = resolve(method)
    except Exception:  # noqa: BLE001 - the first render reports it
        return
    if chosen == "reference":
        return
    from viewer.render.cl import prewarm
    from viewer.render.sweep import sweep_kernel

    def kernels(rt: Runtime) -> list:
        first = [] if chosen == "mir" else [sweep_kernel(rt, indexed=chosen == "zsweep")]
        # transfer-function edits re-composite with MIR: its kernels next
        return first + [("mir_project", "mir_count", None), ("mir_composite", "mir_composite", None)]

    # PoCL's threads keep the default priority: niced like the render worker, a loaded machine's
    # other processes starved them (the window's first image took over a minute); the GL thread
    # sleeps while a render runs instead (ViewerApp.wait)
    prewarm(kernels)
