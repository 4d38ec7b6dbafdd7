"""Viewer sessions: JSON round trip, validation, relative inputs, atomic save; render --session."""

from __future__ import annotations

import json

import numpy as np
import pytest

from viewer.errors import ValidationError
from viewer.model.camera import Camera
from viewer.model.session import Session
from viewer.model.transfer import TransferFunction


def _session(**kw: object) -> Session:
    cam = Camera.reset_to((0, 1, 0, 2, 0, 3)).azimuth(30)
    tf = TransferFunction(color=[[0, 0, 0, 1], [1, 1, 0.5, 0]], opacity=[[0, 0], [0.4, 0.7], [1, 0.2]],
                          unit_distance=0.25, background=[0.1, 0.2, 0.3])
    d = dict(input="/data/mesh.ugm", camera=cam, tf=tf, method="zsweep", size=(320, 200), export_size=(4096, 2048))
    d.update(kw)
    return Session(**d)


def test_round_trip_keeps_every_field(tmp_path):
    s = _session()
    p = tmp_path / "s.json"
    s.save(p)
    t = Session.load(p)
    assert t.to_dict() == s.to_dict()
    assert t.camera.position == pytest.approx(s.camera.position)
    assert t.tf.opacity == [[0, 0], [0.4, 0.7], [1, 0.2]]
    assert (t.method, t.size, t.export_size) == ("zsweep", (320, 200), (4096, 2048))


def test_relative_input_is_relative_to_the_session_file(tmp_path):
    (tmp_path / "sub").mkdir()
    d = _session(input="../mesh.ugm").to_dict()
    p = tmp_path / "sub" / "s.json"
    p.write_text(json.dumps(d))
    assert Session.load(p).input == str(tmp_path / "mesh.ugm")


@pytest.mark.parametrize("patch, message", [
    ({"method": "raytrace"}, "method"),
    ({"size": [0, 10]}, "size"),
    ({"size": [10.5, 10]}, "size"),
    ({"extra": 1}, "unknown keys"),
    ({"ugview_session": 7}, "not a ugview session"),
    ({"camera": {"view_angle": -3}}, "view_angle"),
    ({"transfer_function": {"color": [[0, 2, 0, 0]], "opacity": [[0, 1]]}}, "[0, 1]"),
    ({"input": 5}, "input"),
])
def test_invalid_sessions_say_what_is_wrong(tmp_path, patch, message):
    d = _session().to_dict()
    d.update(patch)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ValidationError, match=str(p)) as e:
        Session.load(p)
    assert message in str(e.value)


def test_not_json_and_missing_file(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{nope")
    with pytest.raises(ValidationError, match="not valid JSON"):
        Session.load(p)
    with pytest.raises(ValidationError, match="cannot read"):
        Session.load(tmp_path / "missing.json")


def test_failed_save_leaves_no_temporary(tmp_path):
    target = tmp_path / "s.json"
    target.mkdir()  # a folder where the file should go: the rename fails
    (target / "keep").write_text("x")
    with pytest.raises(ValidationError, match="cannot write"):
        _session().save(target)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.json"]
    assert (target / "keep").read_text() == "x"


def test_render_session_reproduces_the_view(tmp_path, monkeypatch):
    """``ugview render --session`` takes input, method, camera, TF and size from the session."""
    from viewer.cli import main
    from viewer.io.ugm import write_ugm
    from viewer.preprocess.generate import holed_mesh
    from viewer.render.image import read_png

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    mesh = holed_mesh(4)
    write_ugm(tmp_path / "m.ugm", mesh)
    cam = Camera.reset_to(mesh.bounds).azimuth(40).elevation(20).orthogonalize_view_up()
    tf = TransferFunction.default(mesh.scalar_range, mesh.bounds)
    s = Session(input="m.ugm", camera=cam, tf=tf, method="zsweep", size=(40, 30))
    s.save(tmp_path / "s.json")
    assert main(["render", "--session", str(tmp_path / "s.json"), "--quiet", "-o", str(tmp_path / "a.png")]) == 0
    cam.save(tmp_path / "cam.json")
    tf.save(tmp_path / "tf.json")
    # relative input resolved against the session's folder, not the working directory
    monkeypatch.chdir(tmp_path)
    assert main(["render", "m.ugm", "--method", "zsweep", "--camera", "cam.json", "--tf", "tf.json",
                 "--size", "40x30", "--quiet", "-o", "b.png"]) == 0
    a, b = read_png(tmp_path / "a.png"), read_png(tmp_path / "b.png")
    assert a.shape == (30, 40, 3)
    assert np.array_equal(a, b)
    assert (a.astype(int).sum(axis=2) > 0).mean() > 0.2  # the mesh is in the picture
