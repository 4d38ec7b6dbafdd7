"""The window's state as a model: what the window shows, changed only through actions.

:class:`ViewerState` is a frozen value (camera, transfer function, method,
overlays, field, step) whose camera and transfer function are frozen model
values (:mod:`viewer.model.values`); :class:`ViewerModel` holds the current
one and replaces it through its actions (``orbit``, ``set_tf``, ...), each a
pure function of the old state, and tells its listeners (napari's evented
models are the pattern). Nothing here knows GLFW, ImGui or the scheduler: the
panels and the window's input handlers call actions, the window reads
``model.state`` once a frame and the scheduler sees a change by comparing
two states (a few microseconds, no JSON).

Examples
--------
>>> from viewer.model.camera import Camera
>>> from viewer.model.transfer import TransferFunction
>>> m = ViewerModel(ViewerState.of(Camera.reset_to((0, 1, 0, 1, 0, 1)), TransferFunction()))
>>> before = m.state
>>> m.orbit(10, 0)
>>> m.state.camera == before.camera, m.state.tf == before.tf, m.version
(False, True, 1)
>>> m.set_method("mir"); m.state.method
'mir'

A mesh with fields and steps: each field keeps its own transfer function.

>>> m = ViewerModel(ViewerState.of(Camera.reset_to((0, 1, 0, 1, 0, 1)), TransferFunction()),
...                 fields=("p", "t"), n_steps=3)
>>> tf_p = m.state.tf
>>> m.set_field("t", TransferFunction.default((10.0, 20.0))); m.state.field, m.state.tf == tf_p
('t', False)
>>> m.set_field("p"); m.state.field, m.state.tf == tf_p      # the default field is None, its TF back
(None, True)
>>> m.set_step(2); m.state.step
2
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from viewer.model.camera import Camera
from viewer.model.session import METHODS
from viewer.model.transfer import TransferFunction

PANEL_WIDTH = 380        # the side panel, in window pixels; the volume gets the rest
DEFAULT_SPEED = 4.0      # steps a second while the time slider plays
SPEED_RANGE = (0.25, 30.0)


@dataclass(frozen=True)
class OverlayState:
    """Which overlays are drawn over the volume."""

    bounding_box: bool = True
    wireframe: bool = False

    def to_dict(self) -> dict[str, bool]:
        return {"bounding_box": self.bounding_box, "wireframe": self.wireframe}

    @classmethod
    def from_dict(cls, d: dict) -> OverlayState:
        return cls(bool(d.get("bounding_box", True)), bool(d.get("wireframe", False)))


@dataclass(frozen=True)
class ViewerState:
    """Everything the image on screen depends on, besides the window's size; immutable, comparable."""

    camera: Camera
    tf: TransferFunction
    method: str = "auto"
    overlays: OverlayState = OverlayState()
    field: str | None = None     # the scalar shown (None: the mesh's default field)
    step: int | None = None      # the time step (None: step 0, or a mesh without steps)
    # the transfer functions of the fields not shown, by name (the shown field's is ``tf``)
    tfs: tuple[tuple[str, TransferFunction], ...] = ()
    playing: bool = False        # the time slider plays
    speed: float = DEFAULT_SPEED  # steps a second while playing

    def __post_init__(self) -> None:
        # only frozen values inside: nobody can turn the state's camera behind the scheduler's back
        object.__setattr__(self, "camera", self.camera.frozen())
        object.__setattr__(self, "tf", self.tf.frozen())
        object.__setattr__(self, "tfs", tuple(sorted((str(k), v.frozen()) for k, v in self.tfs)))
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}")

    @classmethod
    def of(cls, camera: Camera, tf: TransferFunction, method: str = "auto",
           overlays: dict | OverlayState | None = None, field: str | None = None,
           step: int | None = None) -> ViewerState:
        ov = overlays if isinstance(overlays, OverlayState) else OverlayState.from_dict(overlays or {})
        return cls(camera, tf, method, ov, field, step or None)

    def replace(self, **changes: object) -> ViewerState:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


Listener = Callable[[ViewerState, ViewerState], None]


class ViewerModel:
    """The current :class:`ViewerState` and the actions that replace it.

    ``bounds`` frames the resets and axis views. Every action that changes
    the state bumps :attr:`version` and calls the listeners with (old, new);
    an action that changes nothing is a no-op.
    """

    def __init__(self, state: ViewerState, bounds: tuple[float, ...] = (0, 1, 0, 1, 0, 1),
                 fields: tuple[str, ...] = (), n_steps: int = 1) -> None:
        self._state = state
        self.bounds = tuple(bounds)
        # the mesh's fields (the default first; empty: not known, any name goes) and steps
        self.fields = tuple(fields)
        self.n_steps = max(1, int(n_steps))
        self.version = 0
        self.tf_edits = 0
        self.listeners: list[Listener] = []

    @property
    def state(self) -> ViewerState:
        return self._state

    def set_state(self, new: ViewerState) -> None:
        old = self._state
        if new == old:
            return
        if new.tf != old.tf:
            self.tf_edits += 1
        self._state = new
        self.version += 1
        for fn in list(self.listeners):
            fn(old, new)

    def _camera(self, fn: Callable[[Camera], object]) -> None:
        cam = self._state.camera.copy()   # a mutable copy; the state's camera stays as it was
        fn(cam)
        self.set_state(self._state.replace(camera=cam.frozen()))

    # ------------------------------------------------------------ camera
    def set_camera(self, camera: Camera) -> None:
        self.set_state(self._state.replace(camera=camera.frozen()))

    def orbit(self, dx: float, dy: float) -> None:
        from viewer.app.interaction import orbit

        self._camera(lambda c: orbit(c, dx, dy))

    def zoom(self, factor: float) -> None:
        from viewer.app.interaction import zoom

        self._camera(lambda c: zoom(c, factor))

    def pan(self, dx: float, dy: float, height: int) -> None:
        from viewer.app.interaction import pan

        self._camera(lambda c: pan(c, dx, dy, height))

    def reset_camera(self) -> None:
        from viewer.app.interaction import default_camera

        self.set_camera(default_camera(self.bounds))

    def look_along(self, axis: str) -> None:
        from viewer.app.interaction import axis_view

        self.set_camera(axis_view(self._state.camera, axis, self.bounds))

    def set_parallel(self, on: bool) -> None:
        self.set_camera(self._state.camera.replace(parallel_projection=bool(on)))

    # ------------------------------------------------------------ the rest
    def set_tf(self, tf: TransferFunction) -> None:
        self.set_state(self._state.replace(tf=tf.frozen()))

    def set_method(self, method: str) -> None:
        self.set_state(self._state.replace(method=method))

    def set_overlays(self, *, bounding_box: bool | None = None, wireframe: bool | None = None) -> None:
        ov = self._state.overlays
        self.set_state(self._state.replace(overlays=OverlayState(
            ov.bounding_box if bounding_box is None else bool(bounding_box),
            ov.wireframe if wireframe is None else bool(wireframe))))

    # ------------------------------------------------------------ fields and steps
    @property
    def field_name(self) -> str | None:
        """The name of the field shown (the default's name for ``state.field`` None)."""
        st = self._state
        return st.field if st.field is not None else (self.fields[0] if self.fields else None)

    @property
    def step_index(self) -> int:
        return self._state.step or 0

    def _field_key(self, field: str | None) -> str | None:
        """The state's spelling of a field: None for the default, so equal images have equal states."""
        if field is not None and self.fields and field not in self.fields:
            raise ValueError(f"no field {field!r}; the mesh has {', '.join(self.fields)}")
        return None if self.fields and field == self.fields[0] else field

    def tf_of(self, field: str | None) -> TransferFunction | None:
        """The transfer function ``field`` shows with (None: it was never shown)."""
        key = self._field_key(field)
        if key == self._state.field:
            return self._state.tf
        name = key if key is not None else (self.fields[0] if self.fields else None)
        return dict(self._state.tfs).get(name) if name is not None else None

    def set_field(self, field: str | None, tf: TransferFunction | None = None) -> None:
        """Show ``field`` (None: the default). The field shown so far keeps its transfer function;
        ``field`` gets its own back, or ``tf`` the first time (a preset fitted to its range; None
        keeps the current one)."""
        st = self._state
        key = self._field_key(field)
        if key == st.field:
            return
        kept = dict(st.tfs)
        old_name = self.field_name
        if old_name is not None:
            kept[old_name] = st.tf
        name = key if key is not None else (self.fields[0] if self.fields else None)
        new_tf = kept.pop(name, None) if name is not None else None
        new_tf = new_tf if new_tf is not None else (tf if tf is not None else st.tf)
        self.set_state(st.replace(field=key, tf=new_tf.frozen(), tfs=tuple(kept.items())))

    def set_step(self, step: int) -> None:
        """Show time step ``step`` (0 .. n_steps - 1; step 0 is ``state.step`` None)."""
        step = int(step)
        if not 0 <= step < self.n_steps:
            raise ValueError(f"no step {step}; the mesh has steps 0..{self.n_steps - 1}")
        self.set_state(self._state.replace(step=step or None))

    def play(self, on: bool = True) -> None:
        """Start (or stop) playing the steps; a mesh with one step does not play."""
        self.set_state(self._state.replace(playing=bool(on) and self.n_steps > 1))

    def toggle_play(self) -> None:
        self.play(not self._state.playing)

    def set_speed(self, steps_per_second: float) -> None:
        lo, hi = SPEED_RANGE
        self.set_state(self._state.replace(speed=float(min(max(steps_per_second, lo), hi))))


class Player:
    """Play's clock: the step due now, at ``state.speed`` steps a second from when play started.

    :meth:`tick` moves to the due step only once the current step's image is on screen
    (``shown``), so at most one render is ever waiting; a renderer slower than the speed
    makes steps be skipped (dropped frames), never a backlog (lag).
    """

    def __init__(self, model: ViewerModel) -> None:
        self.model = model
        self._origin: tuple[float, int, float] | None = None   # (time, step, speed) play started at
        self._done = 0                 # steps advanced since then
        self.skipped = 0               # steps dropped because an image came later than their time

    def tick(self, now: float, shown: bool) -> None:
        st, m = self.model.state, self.model
        if not st.playing or m.n_steps <= 1:
            self._origin = None
            return
        cur = m.step_index
        o = self._origin
        if o is None or o[2] != st.speed or cur != (o[1] + self._done) % m.n_steps:
            self._origin, self._done = (now, cur, st.speed), 0   # (re)start the clock from here
            return
        due = int((now - o[0]) * o[2])
        if not shown or due <= self._done:
            return
        self.skipped += due - self._done - 1
        self._done = due
        m.set_step((o[1] + due) % m.n_steps)


@dataclass(frozen=True)
class ScreenStatus:
    """What the view shows now, for its status line: ``showing`` is 'exact', 'previous' (the exact
    image before a transfer-function edit, until its fast re-composite replaces it), 'preview',
    'coarse' or 'nothing yet'; ``running`` the level being rendered ('' when idle; 're-composite': a
    fast full one, shown whole when done, whose progress is not posted); ``fraction`` the exact image's
    progress; ``note`` a line on what the first image waits for."""

    showing: str
    running: str = ""
    fraction: float = 0.0
    note: str = ""

    def line(self) -> str:
        if self.showing == "exact":
            return "exact image"
        text = {"coarse": "coarse image", "previous": "previous image"}.get(self.showing, self.showing)
        if self.running == "re-composite":   # a transfer-function edit's, shown whole when done
            text += ", re-compositing"
        elif self.running == "full" or 0 < self.fraction < 1:
            text += f", exact {100 * self.fraction:.0f}%"
        elif self.running:
            text += f", rendering {self.running}"
        return text
