"""The transfer-function editor panel (ImGui + ImPlot).

The histogram of the field and step shown (linear or log counts; each field keeps its
own transfer function, :meth:`viewer.app.state.ViewerModel.set_field`) lies under the opacity curve;
opacity points are dragged, added by double-click and removed by right-click;
a colour bar shows the colour map, whose points are edited below it; presets
come from ``assets/colormaps.json``. Every edit is the model's ``set_tf``
action (:mod:`viewer.app.state`); the scheduler sees a new view state and,
with the camera still, re-composites the cached MIR intersections (see
:mod:`viewer.app.backend`). It knows the model and the scene, not the window.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from imgui_bundle import imgui, implot

from viewer.app import tf_edit
from viewer.app.state import ViewerModel
from viewer.errors import UgviewError
from viewer.model.transfer import TransferFunction, load_colormaps

if TYPE_CHECKING:
    from viewer.app.fields import FieldCatalog
    from viewer.app.scene import Scene

PLOT_HEIGHT = 190
BAR_HEIGHT = 14
BAR_STEPS = 64   # the colour bar's linear pieces
POINT_RADIUS = 6.0


class TFEditor:
    """State of the editor widgets; :meth:`draw` is called inside the side panel."""

    def __init__(self, model: ViewerModel, scene: Scene, fields: FieldCatalog | None = None) -> None:
        self.discrete_edit = False  # a point added or removed this frame (not a drag); the window resets it
        self.model = model
        self.scene = scene
        self.fields = fields   # the histogram follows the field and step shown
        self.log_histogram = True
        self.selected_color = 0
        self._maps = load_colormaps()   # name -> ParaView RGBPoints (k, 4), s in [0, 1]
        self.presets = list(self._maps)
        # the last preset the colour map was (what another field's fitted TF starts from)
        self.preset = "Cool to Warm" if "Cool to Warm" in self.presets else self.presets[0]
        self.preset_shown = self.preset   # the combo's label: the preset the colour map is now, or 'custom'
        self._preset_key: tuple | None = None
        self.path = "transfer_function.json"
        self.message = ""
        self.point_pixels: list[tuple[float, float]] = []  # opacity points on screen (tests drive drags)
        self.plot_rect = (0.0, 0.0, 0.0, 0.0)
        self.edits = 0
        self.hovered = False   # the pointer was over the plot in the last frame
        self._colour_cache: tuple[TransferFunction, np.ndarray, list[int]] | None = None

    @property
    def tf(self) -> TransferFunction:
        return self.model.state.tf

    def set_tf(self, tf: TransferFunction) -> None:
        if tf != self.model.state.tf:
            self.model.set_tf(tf)
            self.edits += 1

    # -------------------------------------------------------------- panel
    def draw(self) -> None:
        self._plot()
        self._colour_bar()
        imgui.text_disabled("drag points; double-click adds, right-click removes")
        _, self.log_histogram = imgui.checkbox("log histogram", self.log_histogram)
        self._presets()
        self._range_and_distance()
        if imgui.tree_node("colour points"):
            self._colour_points()
            imgui.tree_pop()
        if imgui.tree_node("save / load"):
            self._files()
            imgui.tree_pop()

    def histogram(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(counts, edges) of the field and step shown; None while it is being computed."""
        st = self.model.state
        if (st.field is None and not st.step) or self.fields is None:
            return self.scene.histogram   # the default field at step 0: the scene's own
        return self.fields.histogram(self.model.field_name or self.fields.default, self.model.step_index)

    def _histogram(self) -> tuple[np.ndarray, np.ndarray] | None:
        h = self.histogram()
        if h is None:
            return None
        counts, edges = h
        ys = np.log1p(counts) if self.log_histogram else counts.astype(np.float64)
        peak = float(ys.max()) or 1.0
        return 0.5 * (edges[1:] + edges[:-1]), ys / peak

    def _plot(self) -> None:
        tf = self.tf
        lo, hi = tf_edit.scalar_span(tf)
        flags = implot.Flags_.no_legend | implot.Flags_.no_menus | implot.Flags_.no_box_select
        if not implot.begin_plot("##transfer", imgui.ImVec2(-1, PLOT_HEIGHT), flags):
            return
        implot.setup_axes("scalar", "opacity", implot.AxisFlags_.no_menus, implot.AxisFlags_.no_menus)
        pad = (hi - lo) * 0.02
        implot.setup_axes_limits(lo - pad, hi + pad, -0.02, 1.05, imgui.Cond_.always)
        hist = self._histogram()
        if hist is not None:
            spec = implot.Spec()
            spec.fill_alpha = 0.35
            implot.plot_shaded("histogram", hist[0], hist[1], 0.0, spec)
        pts = np.asarray(tf.opacity, dtype=np.float64)
        implot.plot_line("opacity", np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]))
        self._drag_points(tf, pts)
        self.hovered = bool(implot.is_plot_hovered())
        pos, size = implot.get_plot_pos(), implot.get_plot_size()
        self.plot_rect = (pos.x, pos.y, size.x, size.y)
        implot.end_plot()

    def _colours(self, tf: TransferFunction) -> tuple[np.ndarray, list[int]]:
        """The opacity points' colours and the colour bar's 65 (packed), made once a transfer
        function (each ``tf.rgb`` call converts its whole colour map: a frame made one a point)."""
        if self._colour_cache is not None and self._colour_cache[0] is tf:
            return self._colour_cache[1], self._colour_cache[2]
        lo, hi = tf_edit.scalar_span(tf)
        pts = np.asarray(tf.opacity, dtype=np.float64)
        rgb = tf.rgb(np.concatenate([pts[:, 0], np.linspace(lo, hi, BAR_STEPS + 1)]))
        points, bar = rgb[:len(pts)], rgb[len(pts):]
        cols = [imgui.color_convert_float4_to_u32(imgui.ImVec4(float(c[0]), float(c[1]), float(c[2]), 1.0))
                for c in bar]
        self._colour_cache = (tf, points, cols)
        return points, cols

    def _drag_points(self, tf: TransferFunction, pts: np.ndarray) -> None:
        new, any_hovered, remove = tf, False, None
        self.point_pixels = []
        colours = self._colours(tf)[0]
        for i, (s, a) in enumerate(pts):
            cr, cg, cb = (float(c) for c in colours[i])
            col = imgui.ImVec4(cr, cg, cb, 1.0)
            changed, s2, a2, _, hovered, _ = implot.drag_point(i, float(s), float(a), col, POINT_RADIUS)
            px = implot.plot_to_pixels(float(s), float(a))
            self.point_pixels.append((px.x, px.y))
            any_hovered |= bool(hovered)
            if changed:
                new = tf_edit.move_opacity_point(new, i, s2, a2)
            if hovered and imgui.is_mouse_clicked(imgui.MouseButton_.right):
                remove = i
        if remove is not None:
            new = tf_edit.remove_opacity_point(new, remove)
            self.discrete_edit = True
        elif implot.is_plot_hovered() and not any_hovered and imgui.is_mouse_double_clicked(0):
            m = implot.get_plot_mouse_pos()
            new = tf_edit.add_opacity_point(new, m.x, m.y)
            self.discrete_edit = True
        self.set_tf(new)

    def _colour_bar(self) -> None:
        """The colour map under the plot, aligned with its scalar axis."""
        x, _, w, _ = self.plot_rect
        imgui.dummy(imgui.ImVec2(imgui.get_content_region_avail().x, BAR_HEIGHT))
        y = imgui.get_item_rect_min().y
        if w <= 0:
            return
        tf = self.tf
        lo, hi = tf_edit.scalar_span(tf)
        pad = (hi - lo) * 0.02
        xs = np.linspace(lo, hi, BAR_STEPS + 1)
        cols = self._colours(tf)[1]
        dl = imgui.get_window_draw_list()
        to_px = lambda s: x + (s - (lo - pad)) / ((hi + pad) - (lo - pad)) * w  # noqa: E731
        for k in range(len(xs) - 1):
            dl.add_rect_filled_multi_color(imgui.ImVec2(to_px(xs[k]), y), imgui.ImVec2(to_px(xs[k + 1]), y + BAR_HEIGHT),
                                           cols[k], cols[k + 1], cols[k + 1], cols[k])
        i = min(self.selected_color, len(tf.color) - 1)
        s = tf.color[i][0]  # the colour point being edited below
        dl.add_triangle_filled(imgui.ImVec2(to_px(s), y + BAR_HEIGHT - 5), imgui.ImVec2(to_px(s) - 5, y + BAR_HEIGHT + 4),
                               imgui.ImVec2(to_px(s) + 5, y + BAR_HEIGHT + 4), 0xFFFFFFFF)

    def preset_of(self, tf: TransferFunction) -> str:
        """The preset whose colour map ``tf`` has (its colours, at its points rescaled to the scalar
        span, as ``with_colormap`` places them), else 'custom'; the combo follows every change of
        the colour map, the combo's own or not (a session, a script, ``set_tf``, a colour point
        edited). Worked out once a colour map, without building transfer functions."""
        span = tf_edit.scalar_span(tf)
        key = (tf.color, span)
        if key != self._preset_key:
            self._preset_key = key
            c = np.asarray(tf.color, np.float64)
            lo, hi = span
            found = None
            for name in dict.fromkeys([self.preset, *self.presets]):
                pts = self._maps.get(name)
                if pts is None or pts.shape != c.shape or not np.array_equal(pts[:, 1:], c[:, 1:]):
                    continue
                x0, x1 = pts[0, 0], pts[-1, 0]
                at = lo + (pts[:, 0] - x0) / ((x1 - x0) or 1.0) * (hi - lo)
                if np.allclose(at, c[:, 0], rtol=1e-9, atol=1e-12 * max(abs(lo), abs(hi), 1e-300)):
                    found = name
                    break
            if found is not None:
                self.preset = found
            self.preset_shown = found or "custom"
        return self.preset_shown

    def _presets(self) -> None:
        imgui.set_next_item_width(200)
        if imgui.begin_combo("colour map", self.preset_of(self.tf)):
            for name in self.presets:
                if imgui.selectable(name, name == self.preset_shown)[0]:
                    self.preset = name
                    lo, hi = tf_edit.scalar_span(self.tf)
                    self.set_tf(self.tf.with_colormap(name, (lo, hi)))
                    self.selected_color = 0
            imgui.end_combo()

    def _colour_points(self) -> None:
        tf = self.tf
        n = len(tf.color)
        self.selected_color = min(self.selected_color, n - 1)
        imgui.set_next_item_width(200)
        _, self.selected_color = imgui.slider_int("colour point", self.selected_color, 0, n - 1)
        i = self.selected_color
        s, r, g, b = tf.color[i]
        changed, rgb = imgui.color_edit3("colour##point", [r, g, b])
        if changed:
            tf = tf_edit.set_color(tf, i, (float(rgb[0]), float(rgb[1]), float(rgb[2])))
        imgui.set_next_item_width(200)
        lo, hi = tf_edit.scalar_span(tf)
        changed, s2 = imgui.drag_float("at scalar", float(s), (hi - lo) / 500 or 1e-3, format="%.4g")
        if changed:
            tf = tf_edit.move_color_point(tf, i, s2)
        if imgui.button("add colour point"):
            nxt = tf.color[i + 1][0] if i + 1 < n else s
            tf = tf_edit.add_color_point(tf, 0.5 * (s + nxt) if nxt != s else s - (hi - lo) * 0.05)
        imgui.same_line()
        if imgui.button("remove") and n > 2:
            tf = tf_edit.remove_color_point(tf, i)
        self.set_tf(tf)

    def _range_and_distance(self) -> None:
        tf = self.tf
        lo, hi = tf_edit.scalar_span(tf)
        imgui.set_next_item_width(200)
        changed, v = imgui.input_float2("scalar range", [lo, hi], "%.4g",
                                        imgui.InputTextFlags_.enter_returns_true)
        if changed and v[1] > v[0]:
            tf = tf_edit.rescale(tf, v[0], v[1])
        imgui.same_line()
        if imgui.button("data"):
            dlo, dhi = self._data_range()
            if dhi > dlo:
                tf = tf_edit.rescale(tf, dlo, dhi)
        imgui.set_next_item_width(200)
        changed, d = imgui.drag_float("unit distance", tf.unit_distance, tf.unit_distance * 0.01, 1e-6, 1e6,
                                      "%.4g", imgui.SliderFlags_.logarithmic)
        if changed and d > 0:
            tf = tf_edit.set_unit_distance(tf, d)
        self.set_tf(tf)

    def _data_range(self) -> tuple[float, float]:
        """The shown field's range at the shown step (the scene's for the default field, step 0)."""
        st = self.model.state
        if (st.field is None and not st.step) or self.fields is None:
            return self.scene.scalar_range
        return self.fields.value_range(self.model.field_name or self.fields.default, self.model.step_index)

    def _files(self) -> None:
        imgui.set_next_item_width(200)
        _, self.path = imgui.input_text("TF file", self.path)
        if imgui.button("save TF"):
            try:
                self.tf.save(self.path)
                self.message = f"saved {self.path}"
            except OSError as e:
                self.message = f"cannot save: {e.strerror}"
        imgui.same_line()
        if imgui.button("load TF"):
            try:
                self.set_tf(TransferFunction.load(self.path))
                self.message = f"loaded {self.path}"
            except UgviewError as e:
                self.message = str(e)
        if self.message:
            imgui.text_wrapped(self.message)
