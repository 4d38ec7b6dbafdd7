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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from viewer.model.camera import Camera
from viewer.model.session import METHODS
from viewer.model.transfer import TransferFunction

PANEL_WIDTH = 380        # the side panel, in window pixels; the volume gets the rest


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
    field: str | None = None     # the scalar shown (None: the mesh's one scalar)
    step: int | None = None      # the time step (None: a mesh without steps)

    def __post_init__(self) -> None:
        # only frozen values inside: nobody can turn the state's camera behind the scheduler's back
        object.__setattr__(self, "camera", self.camera.frozen())
        object.__setattr__(self, "tf", self.tf.frozen())
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}")

    @classmethod
    def of(cls, camera: Camera, tf: TransferFunction, method: str = "auto",
           overlays: dict | OverlayState | None = None) -> ViewerState:
        ov = overlays if isinstance(overlays, OverlayState) else OverlayState.from_dict(overlays or {})
        return cls(camera, tf, method, ov)

    def replace(self, **changes: object) -> ViewerState:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


Listener = Callable[[ViewerState, ViewerState], None]


class ViewerModel:
    """The current :class:`ViewerState` and the actions that replace it.

    ``bounds`` frames the resets and axis views. Every action that changes
    the state bumps :attr:`version` and calls the listeners with (old, new);
    an action that changes nothing is a no-op.
    """

    def __init__(self, state: ViewerState, bounds: tuple[float, ...] = (0, 1, 0, 1, 0, 1)) -> None:
        self._state = state
        self.bounds = tuple(bounds)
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

    def set_field(self, field: str | None, step: int | None = None) -> None:
        self.set_state(self._state.replace(field=field, step=step))


@dataclass(frozen=True)
class ScreenStatus:
    """What the view shows now, for its status line: ``showing`` is 'exact', 'preview', 'coarse' or
    'nothing yet'; ``running`` the level being rendered ('' when idle); ``fraction`` the exact image's
    progress; ``note`` a line on what the first image waits for."""

    showing: str
    running: str = ""
    fraction: float = 0.0
    note: str = ""

    def line(self) -> str:
        if self.showing == "exact":
            return "exact image"
        text = self.showing if self.showing != "coarse" else "coarse image"
        if self.running == "full" or 0 < self.fraction < 1:
            text += f", exact {100 * self.fraction:.0f}%"
        elif self.running:
            text += f", rendering {self.running}"
        return text
