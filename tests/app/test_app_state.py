"""The window's state model: frozen, comparable values changed only through actions; no import circle."""

from __future__ import annotations

import subprocess
import sys

import pytest

from viewer.app.scheduler import ViewState
from viewer.app.state import OverlayState, ViewerModel, ViewerState
from viewer.model.camera import Camera
from viewer.model.transfer import TransferFunction
from viewer.model.values import FrozenError

BOUNDS = (0, 1, 0, 2, 0, 1)


def _model() -> ViewerModel:
    from viewer.app.interaction import default_camera

    tf = TransferFunction.default((0.0, 1.0), BOUNDS)
    return ViewerModel(ViewerState.of(default_camera(BOUNDS), tf, "auto"), BOUNDS)


def test_frozen_values_compare_by_value_hash_and_refuse_changes():
    cam = Camera.reset_to(BOUNDS)
    f = cam.frozen()
    assert f == cam and cam == f and hash(f) == hash(cam.copy().frozen())
    assert f.frozen() is f and not cam.is_frozen
    with pytest.raises(FrozenError):
        f.azimuth(10)                      # the VTK operations mutate: refused on a frozen camera
    with pytest.raises(FrozenError):
        f.view_angle = 20.0
    with pytest.raises(TypeError):
        f.position[0] = 3.0                # its lists are tuples
    with pytest.raises(TypeError):
        hash(cam)                          # a mutable camera does not hash
    turned = f.copy().azimuth(10)          # a mutable copy turns, the frozen one stays
    assert turned != f and not turned.is_frozen
    assert f.replace(view_angle=40.0).view_angle == 40.0 and f.view_angle == 30.0
    tf = TransferFunction().frozen()
    assert tf == TransferFunction() and tf.to_dict() == TransferFunction().to_dict()
    assert tf.replace(unit_distance=2.0) != tf and tf.replace(unit_distance=2.0).is_frozen
    with pytest.raises(FrozenError):
        tf.opacity = [[0, 0], [1, 0.5]]


def test_view_states_compare_without_json():
    cam, tf = Camera.reset_to(BOUNDS), TransferFunction()
    a, b = ViewState.of(cam, tf, "auto", 8, 8), ViewState.of(cam.copy(), tf.copy(), "auto", 8, 8)
    assert a == b and hash(a) == hash(b) and a.camera.is_frozen and a.tf.is_frozen
    assert a != ViewState.of(cam.copy().azimuth(1), tf, "auto", 8, 8)
    assert a.same_geometry(ViewState.of(cam, tf.replace(unit_distance=3.0), "auto", 8, 8))
    cam.azimuth(30)                         # the caller's camera changes later: the state does not
    assert a == b and a.camera != cam


def test_actions_replace_the_state_and_notify():
    m = _model()
    seen = []
    m.listeners.append(lambda old, new: seen.append((old, new)))
    s0 = m.state
    m.orbit(20, 0)
    m.zoom(2.0)
    assert m.version == 2 and len(seen) == 2 and seen[0][0] is s0
    assert m.state.camera.distance == pytest.approx(s0.camera.distance / 2)
    assert m.state.tf is s0.tf                               # untouched parts are the same objects
    m.set_tf(s0.tf)                                          # no change: no event
    assert m.version == 2 and m.tf_edits == 0
    m.set_tf(s0.tf.replace(unit_distance=5.0))
    assert m.tf_edits == 1
    m.set_parallel(True)
    assert m.state.camera.parallel_projection
    m.set_overlays(wireframe=True)
    assert m.state.overlays == OverlayState(bounding_box=True, wireframe=True)
    m.set_method("mir")
    m.look_along("+X")
    assert m.state.camera.basis()[2] == pytest.approx([1, 0, 0])
    m.reset_camera()
    assert m.state.camera == _model().state.camera
    with pytest.raises(ValueError):
        m.set_method("nonsense")
    with pytest.raises(FrozenError):
        m.state.camera.dolly(2.0)                            # no change behind the model's back


def test_panels_and_editor_do_not_import_the_window():
    """The circle panels -> window -> tf_editor -> window is gone: the panels know the model."""
    code = ("import sys, viewer.app.panels, viewer.app.tf_editor, viewer.app.state; "
            "print('viewer.app.window' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def _fields_model(steps: int = 5) -> ViewerModel:
    from viewer.app.interaction import default_camera

    tf = TransferFunction.default((0.0, 1.0), BOUNDS)
    return ViewerModel(ViewerState.of(default_camera(BOUNDS), tf, "auto"), BOUNDS,
                       fields=("a", "b", "c"), n_steps=steps)


def test_each_field_keeps_its_transfer_function():
    m = _fields_model()
    tf_a = m.state.tf
    tf_b = TransferFunction.default((10.0, 20.0), BOUNDS)
    m.set_field("b", tf_b)                       # the first time: the fitted preset given
    assert m.state.field == "b" and m.state.tf == tf_b and m.tf_of("a") == tf_a
    edited = tf_b.replace(unit_distance=7.0)
    m.set_tf(edited)
    m.set_field("c", TransferFunction.default((-1.0, 1.0)))
    m.set_field("b", TransferFunction.default((0.0, 99.0)))   # seen before: its own TF, edits kept
    assert m.state.tf == edited
    m.set_field("a")
    assert m.state.field is None and m.state.tf == tf_a      # the default field is spelled None
    assert {k for k, _ in m.state.tfs} == {"b", "c"}
    v = m.version
    m.set_field("a")                                         # no change, no event
    m.set_field(None)
    assert m.version == v
    with pytest.raises(ValueError):
        m.set_field("nonsense")
    with pytest.raises(FrozenError):
        dict(m.state.tfs)["b"].unit_distance = 1.0           # kept TFs are frozen too


def test_steps_and_play_are_actions():
    m = _fields_model(steps=4)
    m.set_step(3)
    assert m.state.step == 3 and m.step_index == 3
    m.set_step(0)
    assert m.state.step is None                              # step 0 equals the state opened with
    with pytest.raises(ValueError):
        m.set_step(4)
    m.set_speed(1000)
    assert m.state.speed == 30.0
    m.toggle_play()
    assert m.state.playing
    m.play(False)
    assert not m.state.playing
    single = ViewerModel(m.state, BOUNDS, fields=("a",), n_steps=1)
    single.play()
    assert not single.state.playing                          # one step: nothing to play


def test_player_advances_at_the_speed_and_drops_steps_rather_than_lag():
    from viewer.app.state import Player

    m = _fields_model(steps=10)
    m.set_speed(4.0)                                         # a step every 0.25 s
    m.play()
    p = Player(m)
    p.tick(100.0, shown=True)                                # the clock starts at step 0
    p.tick(100.2, shown=True)
    assert m.step_index == 0
    p.tick(100.26, shown=True)
    assert m.step_index == 1 and p.skipped == 0
    p.tick(100.8, shown=False)                               # step 1's image is not on screen yet:
    assert m.step_index == 1                                 # nothing more is asked for
    p.tick(101.3, shown=True)                                # it came late: steps 2..4 are dropped
    assert m.step_index == 5 and p.skipped == 3
    p.tick(102.6, shown=True)                                # wraps around
    assert m.step_index == 0
    m.set_step(7)                                            # the user moves the slider: the clock restarts there
    p.tick(103.0, shown=True)
    p.tick(103.3, shown=True)
    assert m.step_index == 8
    m.play(False)
    p.tick(110.0, shown=True)
    assert m.step_index == 8


def test_a_frozen_values_key_is_made_once_and_a_mutable_ones_follows_changes():
    """The window compares view states every frame: a frozen TF's key (its colour map's points as
    tuples) is kept; a mutable one's is made anew, so a change shows in its equality."""
    from viewer.model.transfer import TransferFunction

    tf = TransferFunction.default((0.0, 1.0))
    f = tf.frozen()
    assert f._key() is f._key() and f == tf
    tf.unit_distance = 7.0
    assert tf != f and tf._key() is not tf._key()
    assert tf.frozen() == tf and tf.frozen() != f
