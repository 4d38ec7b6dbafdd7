"""The side panel: fields and time steps, view controls, transfer-function editor, render stats,
export, session.

It sits left of the volume (the image gets the rest of the window), so no
panel covers the rendered view.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from imgui_bundle import imgui

from viewer.app.interaction import AXIS_VIEWS
from viewer.app.state import PANEL_WIDTH, SPEED_RANGE, Player, ScreenStatus, ViewerModel
from viewer.app.tf_editor import TFEditor
from viewer.errors import UgviewError
from viewer.model.session import METHODS, Session
from viewer.model.transfer import TransferFunction

if TYPE_CHECKING:
    from viewer.app.export import Exporter
    from viewer.app.fields import FieldCatalog
    from viewer.app.scene import Scene


class PanelHost(Protocol):
    """What the panels read from the window (:class:`viewer.app.window.ViewerApp` is one); they
    change what is shown only through ``model``'s actions, never the window's attributes."""

    model: ViewerModel
    scene: Scene
    fields: FieldCatalog
    session: Session
    status: str
    last_stats: dict
    exporter: Exporter

    @property
    def frame_times(self) -> Sequence[float]: ...

    @property
    def has_context(self) -> bool: ...

    @property
    def full_done(self) -> bool: ...

    @property
    def preview_shows_state(self) -> bool: ...

    def to_session(self) -> Session: ...

    def screen_status(self) -> ScreenStatus: ...

    def apply_session(self, s: Session) -> None: ...

STAT_LABELS = (  # renderer stats keys worth showing (zsweep, ooc, mir), with their labels
    ("max_resident_metacells", "metacells resident (max)"), ("metacells_read", "metacells read"),
    ("metacells_total", "metacells in file"), ("bytes_read", "bytes read"), ("segments", "MIR segments"),
    ("disk_bytes", "MIR cache bytes"), ("tiles", "tiles"),
)


def resident_bytes() -> int:
    """This process's resident memory (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _mb(n: float) -> str:
    return f"{n / (1 << 20):.1f} MB"


class Panels:
    """Draws the side panel every frame."""

    def __init__(self, app: PanelHost) -> None:
        self.app = app
        self.width = PANEL_WIDTH
        self.tf_editor = TFEditor(app.model, app.scene, app.fields)
        self.player = Player(app.model)   # play's clock: advances the step once its image is shown
        self.field_rows: dict[str, tuple[float, float]] = {}   # the field list's rows on screen
        self.session_path = "session.json"
        w, h = app.session.export_size
        self.export_size = [w, h]
        self.export_path = "ugview.png"
        self.session_message = ""
        self.device = ""
        self.open_sections: set[str] = set()  # headers to open on the next frame (scripts, snapshots)
        self._fit_first_field()

    def _fit_first_field(self) -> None:
        """Opened on another field (``view --field``) with the default field's own default TF (no
        ``--tf``, no session's): that field starts from its fitted preset, as when it is chosen."""
        app, st = self.app, self.app.model.state
        if st.field is None or st.field not in app.fields.names:
            return
        if st.tf == TransferFunction.default(app.scene.scalar_range, app.scene.bounds):
            app.model.set_tf(app.fields.fitted_tf(st.field, st.tf, app.scene.bounds, self.tf_editor.preset))

    @staticmethod
    def background(under: tuple[float, float, float]) -> tuple[float, float, float]:
        """The panel's colour (the style's window background, over ``under`` if translucent): what the
        window clears to, the panel itself drawing no background."""
        c = imgui.get_style().color_(imgui.Col_.window_bg)
        a = min(max(float(c.w), 0.0), 1.0)
        return tuple(float(v) * a + u * (1.0 - a) for v, u in zip((c.x, c.y, c.z), under, strict=True))  # type: ignore[return-value]

    def draw(self) -> None:
        _, wh = imgui.get_io().display_size
        imgui.set_next_window_pos(imgui.ImVec2(0, 0))
        imgui.set_next_window_size(imgui.ImVec2(self.width, wh))
        # no background quad: the window's clear paints the panel's colour (panel_background), which
        # costs llvmpipe next to nothing, where a blended quad of the panel took 3 ms of CPU a frame
        flags = (imgui.WindowFlags_.no_move | imgui.WindowFlags_.no_resize | imgui.WindowFlags_.no_collapse
                 | imgui.WindowFlags_.no_title_bar | imgui.WindowFlags_.no_saved_settings
                 | imgui.WindowFlags_.no_background)
        imgui.begin("ugview", None, flags)
        self.player.tick(time.perf_counter(), shown=self.app.full_done)
        self._title()
        self._status_at = imgui.get_cursor_pos()   # the status line's place (draw_status writes it)
        imgui.dummy(imgui.ImVec2(1, imgui.get_text_line_height()))
        self._screen_status(self.app.screen_status())
        if self.app.fields.several and imgui.collapsing_header("Field and time", imgui.TreeNodeFlags_.default_open):
            self._fields()
        if imgui.collapsing_header("View", imgui.TreeNodeFlags_.default_open):
            self._view()
        if imgui.collapsing_header("Transfer function", imgui.TreeNodeFlags_.default_open):
            self.tf_editor.draw()
        if imgui.collapsing_header("Render stats", imgui.TreeNodeFlags_.default_open):
            self._stats()
        if self._header("Export screenshot"):
            self._export()
        if self._header("Session"):
            self._session()
        imgui.end()

    def _header(self, label: str) -> bool:
        if label in self.open_sections:
            imgui.set_next_item_open(True)
            self.open_sections.discard(label)
        return imgui.collapsing_header(label)

    def _title(self) -> None:
        s = self.app.scene
        imgui.text(f"{Path(s.path).name}")
        imgui.text_disabled(f"{s.n_cells:,} cells, {s.n_points:,} vertices, "
                            f"scalar {self.app.model.field_name or s.scalar_name}")
        imgui.text_disabled("press ? for the keys; Esc or Q quits")
        if self.app.status:
            imgui.text_colored(imgui.ImVec4(1, 0.5, 0.4, 1), self.app.status)

    # ------------------------------------------------------------ fields and steps
    def _fields(self) -> None:
        """The field list (each field keeps its own transfer function) and, for a time series,
        the step slider with play / pause and speed."""
        model, cat = self.app.model, self.app.fields
        shown = model.field_name
        if len(cat.names) > 1:
            rows = min(len(cat.names), 5)
            if imgui.begin_list_box("field", imgui.ImVec2(-80, rows * imgui.get_text_line_height_with_spacing() + 4)):
                for name in cat.names:
                    if imgui.selectable(name, name == shown)[0] and name != shown:
                        self.select_field(name)
                    lo, hi = imgui.get_item_rect_min(), imgui.get_item_rect_max()
                    self.field_rows[name] = ((lo.x + hi.x) / 2, (lo.y + hi.y) / 2)   # tests click here
                imgui.end_list_box()
        else:
            imgui.text(f"field: {shown}")
        if cat.n_steps <= 1:
            self._preview_note()
            return
        st = model.state
        imgui.set_next_item_width(-80)
        t = cat.times[model.step_index] if model.step_index < len(cat.times) else 0.0
        changed, k = imgui.slider_int("step", model.step_index, 0, cat.n_steps - 1, f"%d  (t = {t:.4g})")
        if changed:
            model.set_step(min(max(int(k), 0), cat.n_steps - 1))
        if imgui.button("pause" if st.playing else "play", imgui.ImVec2(60, 0)):
            model.toggle_play()
        imgui.same_line()
        imgui.set_next_item_width(120)
        changed, v = imgui.drag_float("steps/s", st.speed, 0.05, SPEED_RANGE[0], SPEED_RANGE[1], "%.2f",
                                      imgui.SliderFlags_.logarithmic)
        if changed:
            model.set_speed(v)
        if st.playing and self.player.skipped:
            imgui.same_line()
            imgui.text_disabled(f"{self.player.skipped} dropped")
        self._preview_note()

    def _preview_note(self) -> None:
        """The GPU preview resamples the default field at step 0 only: say so where it does not show."""
        if getattr(self.app, "preview", None) is not None and not self.app.preview_shows_state:
            imgui.text_disabled("GPU preview: default field, step 0 only")

    def select_field(self, name: str) -> None:
        """Show field ``name``: with its own transfer function if it was shown before, else the
        editor's colour map over the field's range."""
        model = self.app.model
        fitted = None
        if model.tf_of(name) is None:
            fitted = self.app.fields.fitted_tf(name, model.state.tf, self.app.scene.bounds, self.tf_editor.preset)
        model.set_field(name, fitted)

    # ------------------------------------------------------------ view
    def _view(self) -> None:
        model = self.app.model
        st = model.state
        for k, name in enumerate(AXIS_VIEWS):
            if k:
                imgui.same_line()
            if imgui.button(name):
                model.look_along(name)
        imgui.same_line()
        if imgui.button("Reset (R)"):
            model.reset_camera()
        imgui.set_next_item_width(140)
        idx = METHODS.index(st.method) if st.method in METHODS else 0
        changed, idx = imgui.combo("method", idx, list(METHODS))
        if changed:
            model.set_method(METHODS[idx])
        imgui.same_line()
        changed, par = imgui.checkbox("parallel", st.camera.parallel_projection)
        if changed:
            model.set_parallel(par)
        ov = st.overlays
        changed, box = imgui.checkbox("bounding box", ov.bounding_box)
        if changed:
            model.set_overlays(bounding_box=box)
        imgui.same_line()
        changed, wire = imgui.checkbox("boundary wireframe", ov.wireframe)
        if changed:
            model.set_overlays(wireframe=wire)
        if not self.app.has_context and (ov.bounding_box or ov.wireframe):
            imgui.text_disabled("(overlays without depth: boundary not loaded yet)" if self.app.scene.in_core
                                else "(overlays without depth: the mesh is not in memory)")

    # ------------------------------------------------------------ stats
    def _stats(self) -> None:
        app = self.app
        st = app.last_stats
        # the device comes from the renderers' stats: the OpenCL runtime is created on the
        # (lower-priority) render worker, never on the GL thread
        self.device = st.get("device", self.device)
        imgui.text(f"method: {st.get('method', app.model.state.method)}")
        imgui.text_wrapped(f"device: {self.device or '(first render pending)'}")
        secs = float(st.get("seconds", 0.0))
        level = st.get("level", "")
        imgui.text(f"last frame: {secs:.3f} s ({level})")
        if secs > 0:
            imgui.text(f"cells/s: {app.scene.n_cells / secs:,.0f}")
        imgui.text(f"resident memory: {_mb(resident_bytes())}")
        for key, label in STAT_LABELS:
            if key in st:
                v = st[key]
                imgui.text(f"{label}: {_mb(v) if 'bytes' in key else f'{v:,}'}")
        if "bytes_read" in st and secs > 0:
            imgui.text(f"disk: {st['bytes_read'] / secs / (1 << 20):.1f} MB/s")
        ft = list(app.frame_times)[-120:]
        if ft:
            imgui.text(f"UI frame: {1000 * sum(ft) / len(ft):.1f} ms avg, {1000 * max(ft):.1f} ms max")

    def draw_status(self, status: ScreenStatus) -> None:
        """The status line (which image is on screen, the exact image's progress), at the top of the
        panel, in the line :meth:`draw` kept for it: the window calls this once it has decided what the
        view shows this frame, after the widgets (whose edits change it) and before ImGui's render."""
        at = getattr(self, "_status_at", None)
        if at is None:
            return
        imgui.begin("ugview")   # the panel's window again: what is drawn now is appended to it
        imgui.set_cursor_pos(at)
        imgui.text(f"on screen: {status.line()}")
        imgui.end()

    def _screen_status(self, status: ScreenStatus) -> None:
        """Under the status line (:meth:`draw_status`), at the top of the panel so it is in view at any
        window height: the progress of an exact image rendered tile by tile, and what the first image
        waits for."""
        if status.showing != "exact" and (status.running == "full" or 0 < status.fraction < 1):
            imgui.progress_bar(status.fraction, imgui.ImVec2(-1, 0), f"exact {100 * status.fraction:.0f}%")
        if status.note:
            imgui.push_style_color(imgui.Col_.text, imgui.ImVec4(1, 0.85, 0.4, 1))
            imgui.text_wrapped(status.note)
            imgui.pop_style_color()

    def draw_keys(self, keys: Sequence[tuple[str, str]], view_rect: tuple[int, int, int, int]) -> bool:
        """The list of keys and mouse gestures over the view (the '?' key); False once closed."""
        x, y, w, h = view_rect
        imgui.set_next_window_pos(imgui.ImVec2(x + w / 2, y + h / 2), imgui.Cond_.always, imgui.ImVec2(0.5, 0.5))
        imgui.set_next_window_bg_alpha(0.85)
        flags = (imgui.WindowFlags_.always_auto_resize | imgui.WindowFlags_.no_saved_settings
                 | imgui.WindowFlags_.no_collapse | imgui.WindowFlags_.no_move)
        opened, still = imgui.begin("Keys (? or Esc closes)", True, flags)
        if opened:
            for key, what in keys:
                imgui.text(key)
                imgui.same_line(200)
                imgui.text_disabled(what)
        imgui.end()
        return bool(still)

    # ------------------------------------------------------------ export
    def _export(self) -> None:
        ex = self.app.exporter
        imgui.set_next_item_width(160)
        _, self.export_size = imgui.input_int2("size", self.export_size)
        imgui.set_next_item_width(200)
        _, self.export_path = imgui.input_text("file", self.export_path)
        if ex.running:
            if ex.fraction > 0:
                imgui.progress_bar(ex.fraction, imgui.ImVec2(-1, 0))
            else:  # the renderer reports no percentage: an indeterminate bar and the time so far
                imgui.progress_bar(-1.0 * imgui.get_time(), imgui.ImVec2(-1, 0), f"{ex.elapsed:.0f} s")
            if imgui.button("cancel export"):
                ex.cancel()
        elif imgui.button("export"):
            self.start_export()
        if ex.message:
            imgui.text_wrapped(ex.message)

    def start_export(self) -> None:
        w, h = (max(1, int(v)) for v in self.export_size)
        self.app.session.export_size = (w, h)
        st = self.app.model.state   # the field and step shown (the session holds neither)
        self.app.exporter.start(self.app.to_session(), self.export_path, (w, h), st.field, st.step)

    # ------------------------------------------------------------ session
    def _session(self) -> None:
        imgui.set_next_item_width(200)
        _, self.session_path = imgui.input_text("session file", self.session_path)
        if imgui.button("save session"):
            try:
                self.app.to_session().save(self.session_path)
                self.session_message = f"saved {self.session_path}"
            except UgviewError as e:
                self.session_message = str(e)
        imgui.same_line()
        if imgui.button("load session"):
            try:
                self.app.apply_session(Session.load(self.session_path))
                self.session_message = f"loaded {self.session_path}"
            except UgviewError as e:
                self.session_message = str(e)
        if self.session_message:
            imgui.text_wrapped(self.session_message)
