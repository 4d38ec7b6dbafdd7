"""The model layer: VTK camera semantics, transfer-function JSON and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from viewer.errors import ValidationError
from viewer.model import Camera, TetMesh, TransferFunction


def test_reset_azimuth_elevation_match_vtk():
    vtk = pytest.importorskip("vtk")
    bounds = (0.0, 2.0, -1.0, 1.0, 0.0, 5.0)
    ren = vtk.vtkRenderer()
    vcam = ren.GetActiveCamera()
    ren.ResetCamera(bounds)
    vcam.Azimuth(30)
    vcam.Elevation(20)
    cam = Camera.reset_to(bounds).azimuth(30).elevation(20)
    assert np.allclose(cam.position, vcam.GetPosition())
    assert np.allclose(cam.focal_point, vcam.GetFocalPoint())
    assert np.allclose(cam.view_up, vcam.GetViewUp())
    assert cam.parallel_scale == pytest.approx(vcam.GetParallelScale())


@pytest.mark.parametrize("parallel", [False, True])
def test_projection_matches_vtk(parallel):
    vtk = pytest.importorskip("vtk")
    cam = Camera.reset_to((0, 1, 0, 2, 0, 1)).azimuth(40).elevation(-25)
    cam.parallel_projection = parallel
    vcam = vtk.vtkCamera()
    vcam.SetPosition(cam.position)
    vcam.SetFocalPoint(cam.focal_point)
    vcam.SetViewUp(cam.view_up)
    vcam.SetViewAngle(cam.view_angle)
    vcam.SetParallelProjection(parallel)
    vcam.SetParallelScale(cam.parallel_scale)
    vcam.SetClippingRange(0.1, 100)
    w, h = 320, 200
    m = vcam.GetCompositeProjectionTransformMatrix(w / h, -1, 1)
    M = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
    pts = np.random.default_rng(0).uniform(0, 1, (50, 3)) * [1, 2, 1]
    clip = np.c_[pts, np.ones(len(pts))] @ M.T
    ndc = clip[:, :2] / clip[:, 3:4]
    want_px = (ndc[:, 0] + 1) / 2 * w
    want_py = (1 - ndc[:, 1]) / 2 * h  # row 0 at the top
    got = cam.project(pts, w, h)
    assert np.allclose(got[:, 0], want_px, atol=1e-6)
    assert np.allclose(got[:, 1], want_py, atol=1e-6)


def test_rays_pass_through_projected_pixel_centres():
    cam = Camera.reset_to((0, 1, 0, 1, 0, 1)).azimuth(10)
    o, d = cam.rays(8, 6)
    right, up, fwd = cam.basis()
    eye_pts = o[2, 5] + 3.7 * d[2, 5]
    world = np.asarray(cam.position) + eye_pts @ np.stack([right, up, fwd])
    px, py, z = cam.project(world[None], 8, 6)[0]
    assert (px, py) == pytest.approx((5.5, 2.5))
    assert z == pytest.approx(3.7)


def test_camera_json_roundtrip_and_errors(tmp_path):
    cam = Camera.reset_to((0, 1, 0, 1, 0, 1)).elevation(10)
    p = tmp_path / "cam.json"
    cam.save(p)
    assert Camera.load(p) == cam
    p.write_text("{not json")
    with pytest.raises(ValidationError, match="not valid JSON"):
        Camera.load(p)
    p.write_text(json.dumps({"position": [0, 0, 1], "focal_point": [0, 0, 1]}))
    with pytest.raises(ValidationError, match="degenerate"):
        Camera.load(p)
    p.write_text(json.dumps({"view_angle": -3}))
    with pytest.raises(ValidationError, match="view_angle"):
        Camera.load(p)


def test_transfer_function_semantics():
    tf = TransferFunction(color=[[0, 0, 0, 1], [1, 1, 0, 0]],
                          opacity=[[0, 0], [0.25, 0.0], [0.5, 1.0], [1, 0.2]], unit_distance=2.0)
    assert float(tf.tau(0.5)) == pytest.approx(0.5)
    assert float(tf.tau(5.0)) == pytest.approx(0.1)  # clamped to the end value, like VTK
    s, rgb, tau = tf.breakpoints()
    assert s.tolist() == [0, 0.25, 0.5, 1]  # opacity points are breakpoints too
    assert np.allclose(rgb[2], [0.5, 0, 0.5])


@pytest.mark.parametrize("bad,match", [
    ({"color": [[1, 0, 0, 0], [0, 1, 1, 1]], "opacity": [[0, 0], [1, 1]]}, "sorted"),
    ({"color": [[0, 0, 0, 0]], "opacity": [[0, float("nan")]]}, "NaN"),
    ({"color": [[0, 0, 0, 2]], "opacity": [[0, 1]]}, r"\[0, 1\]"),
    ({"color": [[0, 0, 0, 0]], "opacity": [[0, 1]], "unit_distance": 0}, "unit_distance"),
    ({"opacity": [[0, 1]]}, "needs 'color'"),
    ({"color": [[0, 0, 0, 0]], "opacity": [[0, 1]], "colour": 1}, "unknown keys"),
])
def test_transfer_function_rejects_bad_json(bad, match):
    with pytest.raises(ValidationError, match=match):
        TransferFunction.from_dict(bad)


def test_presets_and_default():
    tf = TransferFunction.default((2.0, 4.0), (0, 1, 0, 1, 0, 1))
    assert tf.color[0][0] == 2.0 and tf.color[-1][0] == 4.0
    assert tf.unit_distance == pytest.approx(np.sqrt(3) / 10)
    for name in ("cool to warm", "viridis", "grayscale", "rainbow desaturated"):
        t = tf.with_colormap(name)
        assert t.color[0][0] == 2.0 and t.color[-1][0] == 4.0
    with pytest.raises(ValidationError, match="unknown colour map"):
        tf.with_colormap("nope")


def test_paraview_preset_import(tmp_path):
    p = tmp_path / "pv.json"
    p.write_text(json.dumps([{"Name": "Mine", "ColorSpace": "RGB", "RGBPoints": [-1, 0, 0, 0, 1, 1, 1, 1]}]))
    pts = TransferFunction.import_paraview(p)
    tf = TransferFunction.default((0, 10)).with_colormap(pts)
    assert tf.color == [[0, 0, 0, 0], [10, 1, 1, 1]]


def test_mesh_volumes_and_bounds():
    m = TetMesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), [[0, 1, 2, 3]], [0, 1, 2, 3])
    assert m.signed_volumes()[0] == pytest.approx(1.0)
    assert m.bounds == (0, 1, 0, 1, 0, 1)
    assert m.scalar_range == (0, 3)
