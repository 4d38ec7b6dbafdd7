"""The side panel: view controls, transfer-function editor, render stats, export, session.

It sits left of the volume (the image gets the rest of the window), so no
panel covers the rendered view.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from imgui_bundle import imgui

from viewer.app.interaction import AXIS_VIEWS
from viewer.app.state import PANEL_WIDTH, ScreenStatus, ViewerModel
from viewer.app.tf_editor import TFEditor
from viewer.errors import UgviewError
from viewer.model.session import METHODS, Session

if TYPE_CHECKING:
    from viewer.app.export import Exporter
    from viewer.app.scene import Scene


class PanelHost(Protocol):
    """What the panels read from the window (:class:`viewer.app.window.ViewerApp` is one); they
    change what is shown only through ``model``'s actions, never the window's attributes."""

    model: ViewerModel
    scene: Scene
    session: Session
    status: str
    last_stats: dict
    exporter: Exporter

    @property
    def frame_times(self) -> Sequence[float]: ...

    @property
    def has_context(self) -> bool: ...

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
        self.tf_editor = TFEditor(app.model, app.scene)
        self.session_path = "session.json"
        w, h = app.session.export_size
        self.export_size = [w, h]
        self.export_path = "ugview.png"
        self.session_message = ""
        self.device = ""
        self.open_sections: set[str] = set()  # headers to open on the next frame (scripts, snapshots)

    def draw(self) -> None:
        _, wh = imgui.get_io().display_size
        imgui.set_next_window_pos(imgui.ImVec2(0, 0))
        imgui.set_next_window_size(imgui.ImVec2(self.width, wh))
        flags = (imgui.WindowFlags_.no_move | imgui.WindowFlags_.no_resize | imgui.WindowFlags_.no_collapse
                 | imgui.WindowFlags_.no_title_bar | imgui.WindowFlags_.no_saved_settings)
        imgui.begin("ugview", None, flags)
        self._title()
        self._screen_status(self.app.screen_status())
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
        imgui.text_disabled(f"{s.n_cells:,} cells, {s.n_points:,} vertices, scalar {s.scalar_name}")
        imgui.text_disabled("press ? for the keys; Esc or Q quits")
        if self.app.status:
            imgui.text_colored(imgui.ImVec4(1, 0.5, 0.4, 1), self.app.status)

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

    def _screen_status(self, status: ScreenStatus) -> None:
        """At the top of the panel, so it is in view at any window height: which image is on
        screen, the exact image's progress, and what the first image waits for."""
        imgui.text(f"on screen: {status.line()}")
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
        self.app.exporter.start(self.app.to_session(), self.export_path, (w, h))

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
