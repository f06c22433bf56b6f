"""Tests of roughtorch.calib.camera: capture-spec cameras, view vectors, distortion, OpenCV import.

The projection model used as reference is written here independently in numpy (OpenCV's documented
Brown-Conrady model, ``cv2.projectPoints``), so the round trip tests kornia's undistortion and our conventions.
Tolerances: float64 round trips to 1e-6 rad (the spec's contract; reached ~1e-10 with 20 fixed-point steps),
float32 to 1e-5 rad (rounding of O(1) normalised coordinates).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from roughtorch.calib.camera import (
    OrthographicCamera,
    PinholeCamera,
    camera_axis,
    camera_from_dict,
    pixel_grid,
    read_opencv_calibration,
)
from roughtorch.errors import CalibrationError, CaptureError


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _project_numpy(X, K, dist, R, t):
    """OpenCV projection (k1, k2, p1, p2, k3) written independently of the library."""
    k1, k2, p1, p2, k3 = (list(dist) + [0.0] * 5)[:5]
    xc = X @ R.T + t
    x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], -1)


K0 = np.array([[520.0, 0.0, 319.3], [0.0, 515.0, 241.7], [0.0, 0.0, 1.0]])
DIST = [-0.21, 0.08, 0.0012, -0.0009, -0.015]
R0 = _rot([0.3, -1.0, 0.2], 0.7)
T0 = np.array([0.05, -0.1, 2.5])


def _pinhole(dist=DIST, K=K0, R=R0, t=T0, w=640, h=480):
    return PinholeCamera(w, h, K.tolist(), distortion=None if dist is None else list(dist), R=R.tolist(), t=t.tolist())


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one intra-op thread is faster on a busy 2-core runner."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------------------- orthographic
def test_orthographic_views_constant_and_right_handed(dtype):
    cam = OrthographicCamera(5, 4, view=[0, -2, 1], up=[0, 1, 1])
    v = cam(dtype=dtype)
    assert v.shape == (1, 3, 4, 5) and v.dtype == dtype
    want = torch.tensor([0, -2, 1], dtype=dtype) / math.sqrt(5)
    torch.testing.assert_close(v, want.view(1, 3, 1, 1).expand_as(v))
    r, u, w = cam.right, cam.up, cam.view
    torch.testing.assert_close(torch.linalg.cross(r, u), w)  # (right, up', view) right-handed
    assert abs(float(u @ w)) < 1e-12 and abs(float(r @ w)) < 1e-12
    o, d = cam.rays(dtype=dtype)
    torch.testing.assert_close(d, -v)
    # origins lie on the plane through the origin perpendicular to view; top-left pixel is left (-right) and up
    torch.testing.assert_close((o * w.to(dtype).view(1, 3, 1, 1)).sum(1), torch.zeros(1, 4, 5, dtype=dtype),
                               atol=1e-6, rtol=0)
    s = 2 / 5
    torch.testing.assert_close(o[0, :, 0, 0], ((-2 * s) * r + (1.5 * s) * u).to(dtype))
    # one pixel to the right moves by pixel_size along right; one row down by -pixel_size along up
    torch.testing.assert_close(o[0, :, 0, 1] - o[0, :, 0, 0], (s * r).to(dtype))
    torch.testing.assert_close(o[0, :, 1, 0] - o[0, :, 0, 0], (-s * u).to(dtype))


def test_orthographic_project_roundtrip():
    cam = OrthographicCamera(7, 9, view=[1, 1, 1], up=[0, 0, 1], pixel_size=0.1)
    uv = torch.rand(10, 2, dtype=torch.float64) * 6
    o, d = cam.pixel_to_ray(uv)
    torch.testing.assert_close(cam.project(o + 0.37 * d), uv)
    assert cam.to_dict()["pixel_size"] == 0.1
    assert camera_from_dict(cam.to_dict()).pixel_size == 0.1


# ------------------------------------------------------------------------------------------------ pinhole
def test_pinhole_principal_point_is_minus_axis(dtype):
    cam = _pinhole(dist=None)
    uv = torch.tensor([[K0[0, 2], K0[1, 2]]], dtype=dtype)
    v = cam.pixel_to_view(uv)[0]
    axis = camera_axis(cam)
    torch.testing.assert_close(v, axis.to(dtype), **({"atol": 1e-6, "rtol": 0} if dtype == torch.float32 else {}))
    torch.testing.assert_close(axis, -torch.as_tensor(R0.T @ [0, 0, 1.0]))
    o, _ = cam.pixel_to_ray(uv)
    torch.testing.assert_close(o[0].double(), torch.as_tensor(-R0.T @ T0), atol=1e-5, rtol=0)


@pytest.mark.parametrize("dist", [None, DIST, DIST[:4], [0.1, -0.05, 0.002, 0.001, 0.01]])
def test_pinhole_projection_roundtrip(dist):
    """Stage points -> pixels with the independent numpy OpenCV model -> pixel_to_view = direction to camera."""
    cam = _pinhole(dist=dist)
    rng = np.random.default_rng(0)
    # points in front of the camera covering the whole image (normalised coords up to ~0.6)
    xc = np.concatenate([rng.uniform(-0.6, 0.6, (200, 2)), np.ones((200, 1))], 1) * rng.uniform(1, 3, (200, 1))
    X = (xc - T0) @ R0  # R^T (x_cam - t)
    uv = _project_numpy(X, K0, dist or [], R0, T0)
    assert (uv[:, 0] > -50).all() and (uv[:, 0] < 690).all()
    view = cam.pixel_to_view(torch.as_tensor(uv)).numpy()
    c = -R0.T @ T0
    want = c - X
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    ang = np.arctan2(np.linalg.norm(np.cross(view, want), axis=1), (view * want).sum(1))
    assert ang.max() < 1e-6, ang.max()
    # the library's forward projection agrees with the independent one
    np.testing.assert_allclose(cam.project(torch.as_tensor(X)).numpy(), uv, atol=1e-7)


def test_pinhole_undistortion_nontrivial():
    """Undistorted camera rays differ from K^-1 [u, v, 1] by many pixels, and match the numpy model exactly."""
    cam = _pinhole()
    uv = torch.tensor([[5.0, 7.0], [630.0, 470.0], [320.0, 20.0]], dtype=torch.float64)
    ray = cam.pixel_to_camera_ray(uv).numpy()
    naive = (np.c_[uv.numpy(), np.ones(3)] @ np.linalg.inv(K0).T)
    assert np.abs(ray - naive)[:, :2].max() * K0[0, 0] > 20  # distortion is not negligible here
    back = _project_numpy(ray, K0, DIST, np.eye(3), np.zeros(3))
    np.testing.assert_allclose(back, uv.numpy(), atol=1e-7)


def test_pinhole_forward_matches_pixel_to_view(dtype):
    cam = _pinhole(w=32, h=24, K=np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]))
    v = cam(dtype=dtype)
    assert v.shape == (1, 3, 24, 32) and v.dtype == dtype
    torch.testing.assert_close(v.norm(dim=1), torch.ones(1, 24, 32, dtype=dtype))
    uv = pixel_grid(24, 32, dtype=dtype)
    torch.testing.assert_close(v[0].permute(1, 2, 0), cam.pixel_to_view(uv))
    assert uv[3, 5, 0] == 5 and uv[3, 5, 1] == 3  # (u, v) = (j, i)
    o, d = cam.rays(dtype=dtype)
    torch.testing.assert_close(d, -v)


def test_pinhole_float32_accuracy():
    cam = _pinhole()
    uv = torch.rand(100, 2, dtype=torch.float64) * torch.tensor([640.0, 480.0], dtype=torch.float64)
    v64 = cam.pixel_to_view(uv)
    v32 = cam.pixel_to_view(uv.float()).double()
    ang = torch.atan2(torch.linalg.cross(v64, v32).norm(dim=-1), (v64 * v32).sum(-1))  # stable at small angles
    assert ang.max() < 1e-5


def test_pinhole_gradient_wrt_pixel():
    cam = _pinhole()
    uv = torch.tensor([[100.3, 200.7], [500.1, 50.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cam.pixel_to_view, (uv,))


def test_dict_roundtrip():
    small = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    for cam in (_pinhole(w=32, h=24, K=small), _pinhole(dist=None), OrthographicCamera(3, 2, [0, 0, 2], [0, 1, 0])):
        d = json.loads(json.dumps(cam.to_dict()))
        cam2 = camera_from_dict(d)
        assert type(cam2) is type(cam) and cam2.to_dict() == d
        torch.testing.assert_close(cam2(dtype=torch.float64), cam(dtype=torch.float64))


def test_module_buffers_follow_to():
    cam = _pinhole(w=32, h=24)
    assert cam.K.dtype == torch.float64 and "K" in dict(cam.named_buffers())
    assert cam(dtype=torch.float32).dtype == torch.float32


# -------------------------------------------------------------------------------------------------- errors
BASE_P = {"model": "pinhole", "width": 64, "height": 48, "K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]]}
BASE_O = {"model": "orthographic", "width": 64, "height": 48, "view": [0, 0, 1], "up": [0, 1, 0]}


@pytest.mark.parametrize(
    "patch,field",
    [
        ({"model": "fisheye"}, "camera.model"),
        ({"width": 0}, "camera.width"),
        ({"height": 12.5}, "camera.height"),
        ({"width": True}, "camera.width"),
        ({"K": [[50, 0, 32], [0, 50, 24]]}, "camera.K"),
        ({"K": [[-50, 0, 32], [0, 50, 24], [0, 0, 1]]}, "camera.K"),
        ({"K": [[50, 0, 32], [0, 0, 24], [0, 0, 1]]}, "camera.K"),
        ({"K": [[50, 0, 32], [0, 50, 24], [0, 0, 2]]}, "camera.K"),
        ({"K": "eye"}, "camera.K"),
        ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "camera.R"),
        ({"R": [[1, 0, 0], [0, 1.001, 0], [0, 0, 1]]}, "camera.R"),
        ({"t": [0, 0]}, "camera.t"),
        ({"t": [0, 0, float("nan")]}, "camera.t"),
        ({"distortion": [0.1, 0.2, 0.3]}, "camera.distortion"),
        ({"distortion": [0.1] * 6}, "camera.distortion"),
        ({"distortion": "none"}, "camera.distortion"),
    ],
)
def test_pinhole_errors(patch, field):
    d = dict(BASE_P, **patch)
    with pytest.raises(CaptureError) as exc:
        camera_from_dict(d, file="cap/capture.json")
    assert exc.value.field == field and exc.value.file == "cap/capture.json"
    assert str(exc.value).startswith(f"cap/capture.json: {field}: ") and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "patch,field",
    [
        ({"view": [0, 0, 0]}, "camera.view"),
        ({"up": [0, 0, 0]}, "camera.up"),
        ({"up": [0, 0, -3]}, "camera.up"),
        ({"view": [0, 1]}, "camera.view"),
        ({"pixel_size": -1}, "camera.pixel_size"),
    ],
)
def test_orthographic_errors(patch, field):
    with pytest.raises(CaptureError) as exc:
        camera_from_dict(dict(BASE_O, **patch), file="c.json")
    assert exc.value.field == field


def test_unknown_camera_fields_are_ignored_and_recorded():
    # the spec makes only unknown fields of an image entry an error; camera extras are reported
    cam = camera_from_dict(dict(BASE_P, view=[0, 0, 1], name="cam0"))
    assert cam.ignored_fields == ("name", "view")
    cam = camera_from_dict(dict(BASE_O, K=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]))
    assert cam.ignored_fields == ("K",)
    assert camera_from_dict(BASE_O).ignored_fields == ()


def test_missing_fields():
    for base, key in ((BASE_P, "K"), (BASE_O, "up"), (BASE_O, "width")):
        d = {k: v for k, v in base.items() if k != key}
        with pytest.raises(CaptureError, match=f"camera.{key}"):
            camera_from_dict(d)
    with pytest.raises(CaptureError, match="expected an object"):
        camera_from_dict([1, 2])


def test_valid_rotation_within_tolerance():
    R = _rot([0, 0, 1], 0.3)
    R[0, 0] += 5e-7
    PinholeCamera(4, 4, K0.tolist(), R=R.tolist())


# ---------------------------------------------------------------------------------------------------- ONNX
def test_onnx_export_views(tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")

    class Views(torch.nn.Module):
        def __init__(self, cam):
            super().__init__()
            self.cam = cam

        def forward(self, uv):
            return self.cam.pixel_to_view(uv)

    cam = _pinhole(w=16, h=12, K=np.array([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]]))
    m = Views(cam).eval()
    uv = pixel_grid(12, 16).reshape(-1, 2)
    path = tmp_path / "views.onnx"
    torch.onnx.export(m, (uv,), str(path), dynamo=True, dynamic_shapes=None)
    onnx.checker.check_model(onnx.load(str(path)))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    out = sess.run(None, {sess.get_inputs()[0].name: uv.numpy()})[0]
    np.testing.assert_allclose(out, m(uv).detach().numpy(), atol=1e-6)


# ------------------------------------------------------------------------------------------- OpenCV files
YAML = """%YAML:1.0
---
calibration_time: "2026-01-01 10:00:00"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.2e+02, 0., 3.193e+02, 0., 5.15e+02,
       2.417e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.21, 0.08, 1.2e-03, -9.0e-04, -0.015 ]
avg_reprojection_error: 0.21
"""


def test_read_opencv_yaml(tmp_path):
    p = tmp_path / "calib.yml"
    p.write_text(YAML)
    c = read_opencv_calibration(p)
    np.testing.assert_allclose(c["K"], K0)
    np.testing.assert_allclose(c["distortion"], DIST)
    assert c["width"] == 640 and c["height"] == 480


def test_read_opencv_json_alt_names(tmp_path):
    p = tmp_path / "calib.json"
    p.write_text(json.dumps({"opencv_storage": {"cameraMatrix": {"type_id": "opencv-matrix", "rows": 3, "cols": 3,
                                                                 "dt": "d", "data": K0.reshape(-1).tolist()},
                                                "distCoeffs": [[d] for d in DIST[:4]]}}))
    c = read_opencv_calibration(p)
    np.testing.assert_allclose(c["K"], K0)
    assert c["distortion"] == DIST[:4] and c["width"] is None
    p.write_text(json.dumps({"K": K0.tolist(), "D": DIST}))
    assert read_opencv_calibration(p)["distortion"] == DIST


@pytest.mark.parametrize(
    "text,match",
    [
        ("%YAML:1.0\nimage_width: 640\n", "no camera matrix"),
        ("%YAML:1.0\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [1, 2]\n", "rows\\*cols"),
        ('{"K": [[1,0,0],[0,1,0],[0,0,1]], "D": [1,2,3]}', "4, 5, 8, 12 or 14"),
        ('{"K": [[1,0,0],[0,1,0],[0,0,1]], ', "invalid JSON"),
        ('{"K": [1, 2, 3]}', "3x3"),
        ("just some text", "not an OpenCV"),
    ],
)
def test_read_opencv_errors(tmp_path, text, match):
    p = tmp_path / "bad.yml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        read_opencv_calibration(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        read_opencv_calibration(tmp_path / "missing.yml")


def test_strong_distortion_newton():
    """A strong barrel lens where kornia's 5 fixed-point steps alone are far off: Newton closes the round trip."""
    dist = [-0.45, 0.2, 0.002, -0.001, -0.05]
    cam = _pinhole(dist=dist)
    plain = PinholeCamera(640, 480, K0.tolist(), distortion=dist, newton_iters=0)
    xy = np.stack(np.meshgrid(np.linspace(-0.75, 0.75, 9), np.linspace(-0.55, 0.55, 7)), -1).reshape(-1, 2)
    uv = _project_numpy(np.c_[xy, np.ones(len(xy))], K0, dist, np.eye(3), np.zeros(3))
    ray = cam.pixel_to_camera_ray(torch.as_tensor(uv)).numpy()
    np.testing.assert_allclose(ray[:, :2], xy, atol=1e-10)
    fp = plain.pixel_to_camera_ray(torch.as_tensor(uv)).numpy()
    assert np.abs(fp[:, :2] - xy).max() > 1e-4  # the fixed point alone has not converged here
    with pytest.raises(Exception, match="newton_iters"):
        PinholeCamera(4, 4, K0.tolist(), newton_iters=-1)
