"""Tests of roughtorch.calib.camera (capture-spec cameras, view vectors, distortion), roughtorch.calib.poses and
roughtorch.calib.opencv_calibration (OpenCV import).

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
)
from roughtorch.calib.opencv_calibration import read_opencv_calibration
from roughtorch.calib.opencv_storage import read_opencv_storage
from roughtorch.calib.poses import pose_in_stage, rotation_from_rodrigues
from roughtorch.cli import main
from roughtorch.errors import CalibrationError, CaptureError
from roughtorch.io.png import write_png16

from ..projection_reference import opencv_project, points_in_view, rotation_exp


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


# ------------------------------------------------------------- OpenCV sample output: layouts, parity, errors
# The files below follow byte for byte the layout of OpenCV's camera_calibration sample
# (samples/cpp/tutorial_code/calib3d/camera_calibration, saveCameraParams): the 2.4/3.x spelling
# (Camera_Matrix, image_Width, Extrinsic_Parameters, Image_points with dt "2f", 3-digit exponents as MSVC
# writes them) and the 4.x spelling (camera_matrix, image_width, "---" after the directive, fisheye_model).
# Parity: the imported camera reprojects stage points to the pixels of OpenCV's documented formula
# (tests/projection_reference.py) to 1e-6 px; the file holds %.16e values, so the expected error is ~1e-12 px.

W, H = 32, 24
KS = np.array([[41.5, 0.0, 15.25], [0.0, 40.75, 11.6], [0.0, 0.0, 1.0]])
RVECS = np.array([[0.31, -0.42, 0.17], [2.6, 0.4, -0.9], [-0.05, 0.02, 0.011]])
TVECS = np.array([[0.1, -0.2, 2.5], [-0.3, 0.25, 3.1], [0.02, 0.01, 1.9]])
DISTS = {
    5: [-0.21, 0.08, 0.0012, -0.0009, -0.015],
    8: [0.12, -0.05, 0.0011, -0.0007, 0.01, 0.2, -0.03, 0.008],
    12: [0.12, -0.05, 0.0011, -0.0007, 0.01, 0.2, -0.03, 0.008, 0.0013, -0.0004, -0.0009, 0.0002],
}


def _num(v, old):
    if v == 0:
        return "0."
    s = f"{v:.16e}"
    if old:  # MSVC's 3-digit exponents, as in the tutorial's out_camera_data files
        m, e = s.split("e")
        s = f"{m}e{e[0]}{int(e[1:]):03d}"
    return s


def _yaml_mat(name, rows, cols, dt, vals, old, per_line=4):
    parts = [_num(float(v), old) for v in vals]
    lines = [", ".join(parts[i:i + per_line]) for i in range(0, len(parts), per_line)]
    data = ",\n       ".join(lines)
    return (f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: {dt}\n   data: [ {data} ]\n")


def _xml_mat(name, rows, cols, dt, vals, old, per_line=4):
    parts = [_num(float(v), old) for v in vals]
    lines = [" ".join(parts[i:i + per_line]) for i in range(0, len(parts), per_line)]
    return (f'<{name} type_id="opencv-matrix">\n  <rows>{rows}</rows>\n  <cols>{cols}</cols>\n  <dt>{dt}</dt>\n'
            f"  <data>\n    " + "\n    ".join(lines) + f"</data></{name}>\n")


def _views(n):
    return np.c_[RVECS[:n], TVECS[:n]]


def _image_points(n, dist, npts=4):
    pts = []
    for i in range(n):
        R = rotation_exp(RVECS[i])
        X = points_in_view(R, TVECS[i], n=2, depths=(2.0,))
        pts.append(opencv_project(X, KS, dist, R, TVECS[i])[:npts])
    return np.array(pts, dtype=np.float32).reshape(-1)


def opencv_sample_file(fmt: str, dist, nviews: int = 3, K=KS, w=W, h=H, extra: str = "") -> str:
    """The camera_calibration sample's output file (fmt: yaml24, yaml4, xml24, xml4, json4)."""
    ext = _views(nviews).reshape(-1)
    errs = np.linspace(0.2, 0.4, nviews)
    ipts = _image_points(nviews, dist)
    old = fmt.endswith("24")
    if fmt.startswith("yaml"):
        if old:
            head = ("%YAML:1.0\ncalibration_Time: \"Sat Jan 12 10:00:00 2013\"\n"
                    f"nrOfFrames: {nviews}\nimage_Width: {w}\nimage_Height: {h}\nboard_Width: 9\nboard_Height: 6\n"
                    "square_Size: 50.\nFixAspectRatio: 1.\n"
                    "# flags:  +fix_aspectRatio +fix_principal_point +zero_tangent_dist\nflagValue: 14\n")
            names = ("Camera_Matrix", "Distortion_Coefficients", "Avg_Reprojection_Error",
                     "Per_View_Reprojection_Errors", "Extrinsic_Parameters", "Image_points")
        else:
            head = ("%YAML:1.0\n---\ncalibration_time: \"Mon 15 Dec 2026 10:00:00 AM UTC\"\n"
                    f"nr_of_frames: {nviews}\nimage_width: {w}\nimage_height: {h}\nboard_width: 9\nboard_height: 6\n"
                    "square_size: 50.\nmarker_size: 25.\nflags: 0\nfisheye_model: 0\n")
            names = ("camera_matrix", "distortion_coefficients", "avg_reprojection_error",
                     "per_view_reprojection_errors", "extrinsic_parameters", "image_points")
        return (head + extra + _yaml_mat(names[0], 3, 3, "d", K.reshape(-1), old)
                + _yaml_mat(names[1], len(dist), 1, "d", dist, old)
                + f"{names[2]}: {_num(0.31, old)}\n" + _yaml_mat(names[3], nviews, 1, "f", errs, old)
                + "# a set of 6-tuples (rotation vector + translation vector) for each view\n"
                + _yaml_mat(names[4], nviews, 6, "d", ext, old) + _yaml_mat(names[5], nviews, 4, '"2f"', ipts, old))
    if fmt.startswith("xml"):
        if old:
            head = ('<?xml version="1.0"?>\n<opencv_storage>\n<calibration_Time>"Sat Jan 12 10:00:00 2013"'
                    f"</calibration_Time>\n<nrOfFrames>{nviews}</nrOfFrames>\n<image_Width>{w}</image_Width>\n"
                    f"<image_Height>{h}</image_Height>\n<board_Width>9</board_Width>\n<board_Height>6</board_Height>\n"
                    "<square_Size>50.</square_Size>\n<FixAspectRatio>1.</FixAspectRatio>\n"
                    "<!-- flags:  +fix_aspectRatio +fix_principal_point +zero_tangent_dist -->\n"
                    "<flagValue>14</flagValue>\n")
            names = ("Camera_Matrix", "Distortion_Coefficients", "Avg_Reprojection_Error",
                     "Per_View_Reprojection_Errors", "Extrinsic_Parameters", "Image_points")
        else:
            head = ('<?xml version="1.0"?>\n<opencv_storage>\n<calibration_time>"Mon 15 Dec 2026 10:00:00 AM UTC"'
                    f"</calibration_time>\n<nr_of_frames>{nviews}</nr_of_frames>\n<image_width>{w}</image_width>\n"
                    f"<image_height>{h}</image_height>\n<board_width>9</board_width>\n<board_height>6</board_height>\n"
                    "<square_size>50.</square_size>\n<flags>0</flags>\n<fisheye_model>0</fisheye_model>\n")
            names = ("camera_matrix", "distortion_coefficients", "avg_reprojection_error",
                     "per_view_reprojection_errors", "extrinsic_parameters", "image_points")
        return (head + extra + _xml_mat(names[0], 3, 3, "d", K.reshape(-1), old)
                + _xml_mat(names[1], len(dist), 1, "d", dist, old)
                + f"<{names[2]}>{_num(0.31, old)}</{names[2]}>\n" + _xml_mat(names[3], nviews, 1, "f", errs, old)
                + "<!-- a set of 6-tuples (rotation vector + translation vector) for each view -->\n"
                + _xml_mat(names[4], nviews, 6, "d", ext, old) + _xml_mat(names[5], nviews, 4, '"2f"', ipts, old)
                + "</opencv_storage>\n")
    if fmt == "json4":
        def mat(rows, cols, dt, vals):
            return {"type_id": "opencv-matrix", "rows": rows, "cols": cols, "dt": dt,
                    "data": [float(v) for v in vals]}

        d = {"calibration_time": "Mon 15 Dec 2026 10:00:00 AM UTC", "nr_of_frames": nviews, "image_width": w,
             "image_height": h, "board_width": 9, "board_height": 6, "square_size": 50.0, "flags": 0,
             "fisheye_model": 0, "camera_matrix": mat(3, 3, "d", K.reshape(-1)),
             "distortion_coefficients": mat(len(dist), 1, "d", dist), "avg_reprojection_error": 0.31,
             "per_view_reprojection_errors": mat(nviews, 1, "f", errs),
             "extrinsic_parameters": mat(nviews, 6, "d", ext), "image_points": mat(nviews, 4, "2f", ipts)}
        return json.dumps(d, indent=4)
    raise ValueError(fmt)


def _write_capture(tmp_path, size=(W, H), camera=None):
    d = tmp_path / "cap"
    d.mkdir()
    (d / "img").mkdir()
    write_png16(d / "img" / "const.png", np.full((size[1], size[0]), 1000, np.uint16))
    cam = camera or {"model": "orthographic", "width": size[0], "height": size[1], "view": [0, 0, 1],
                     "up": [0, 1, 0]}
    (d / "capture.json").write_text(json.dumps({"format": "roughtorch.capture/1", "setup": "led_sphere",
                                                "camera": cam, "images": [{"file": "img/const.png",
                                                                           "pattern": "const",
                                                                           "polarization": "cross"}]}))
    return d


def _one_err_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _imported(cap):
    return camera_from_dict(json.loads((cap / "capture.json").read_text())["camera"])


@pytest.mark.parametrize("fmt", ["yaml24", "yaml4", "xml24", "xml4", "json4"])
@pytest.mark.parametrize("n", [5, 8, 12])
def test_opencv_sample_output_parity(tmp_path, capsys, fmt, n):
    """Every layout of the sample's output: K, distortion and the pose of view 1 reproject stage points to
    OpenCV's pixels (independent formula, rotation by matrix exponential) to 1e-6 px."""
    dist = DISTS[n]
    f = tmp_path / ("out_camera_data." + {"y": "yml", "x": "xml", "j": "json"}[fmt[0]])
    f.write_text(opencv_sample_file(fmt, dist))
    c = read_opencv_calibration(f)
    assert (c["width"], c["height"], c["views"], c["R"]) == (W, H, 3, None)
    np.testing.assert_array_equal(c["K"], KS)
    np.testing.assert_array_equal(c["distortion"], dist)
    cap = _write_capture(tmp_path)
    assert main(["calib", "camera", "--opencv", str(f), "--view", "1", "--capture", str(cap)]) == 0
    out = capsys.readouterr().out
    assert f"pose from {'Extrinsic_Parameters' if fmt.endswith('24') else 'extrinsic_parameters'} view 1" in out
    cam = _imported(cap)
    R = rotation_exp(RVECS[1])
    X = points_in_view(R, TVECS[1])
    ref = opencv_project(X, KS, dist, R, TVECS[1])
    got = cam.project(torch.as_tensor(X)).numpy()
    assert np.abs(got - ref).max() < 1e-6
    # the pose is the board's: the board origin lies at t in the camera frame
    np.testing.assert_allclose(cam.center.numpy(), -R.T @ TVECS[1], atol=1e-12)


def test_opencv_stage_from_world_parity(tmp_path, capsys):
    """--stage-from-world (a rotation, a scale of 1/50 -- board squares of 50 mm to stage units of 1 m at
    scale 20 -- and a shift): the imported camera sees stage point s Q x + b where OpenCV saw board point x."""
    f = tmp_path / "out_camera_data.yml"
    f.write_text(opencv_sample_file("yaml24", DISTS[5]))
    Q = rotation_exp([0.2, -0.7, 0.4])
    s, b = 0.02, np.array([0.3, -0.1, 0.05])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = s * Q, b
    cap = _write_capture(tmp_path)
    arg = ",".join(f"{v:.17g}" for v in M.reshape(-1))
    assert main(["calib", "camera", "--opencv", str(f), "--view", "0", "--stage-from-world", arg,
                 "--capture", str(cap)]) == 0
    assert "mapped by --stage-from-world" in capsys.readouterr().out
    cam = _imported(cap)
    R = rotation_exp(RVECS[0])
    Xw = points_in_view(R, TVECS[0])
    Xs = Xw @ (s * Q).T + b
    ref = opencv_project(Xw, KS, DISTS[5], R, TVECS[0])
    assert np.abs(cam.project(torch.as_tensor(Xs)).numpy() - ref).max() < 1e-6
    np.testing.assert_allclose(cam.center.numpy(), s * Q @ (-R.T @ TVECS[0]) + b, atol=1e-12)
    # the same matrix from a file (JSON nested list)
    (tmp_path / "M.json").write_text(json.dumps(M.tolist()))
    R2, t2 = pose_in_stage(R, TVECS[0], M)
    assert main(["calib", "camera", "--opencv", str(f), "--view", "0", "--stage-from-world",
                 str(tmp_path / "M.json"), "--capture", str(cap)]) == 0
    np.testing.assert_allclose(_imported(cap).R.numpy(), R2.numpy(), atol=1e-15)
    np.testing.assert_allclose(_imported(cap).t.numpy(), t2.numpy(), atol=1e-15)


def test_rodrigues_matches_matrix_exponential():
    for r in list(RVECS) + [[1e-14, 0, 0], [0, 0, math.pi - 1e-9], [0, 0, 0]]:
        np.testing.assert_allclose(rotation_from_rodrigues(r).numpy(), rotation_exp(r), atol=1e-14)


@pytest.mark.parametrize("dt,vals", [("d", KS.reshape(-1)), ("f", KS.reshape(-1)), ('"3d"', KS.reshape(-1)),
                                      ("i", [40, 0, 16, 0, 41, 12, 0, 0, 1]), ("w", [40, 0, 16, 0, 41, 12, 0, 0, 1])])
def test_opencv_matrix_types(tmp_path, dt, vals):
    """dt d, f, i, w and multi-channel ("3d": a 3x1 matrix of 3 channels) all give the 9 values of K."""
    rows, cols = (3, 1) if "3" in dt else (3, 3)
    p = tmp_path / "k.yml"
    p.write_text("%YAML:1.0\n---\n" + _yaml_mat("cameraMatrix", rows, cols, dt, vals, False)
                 + "imageSize: [ 32, 24 ]\n")
    c = read_opencv_calibration(p)
    np.testing.assert_array_equal(np.array(c["K"]).reshape(-1), np.asarray(vals, float))
    assert (c["width"], c["height"]) == (32, 24)


def test_opencv_multichannel_image_points(tmp_path):
    """The sample's Image_points (dt "2f": rows x cols x 2 values) parse; a wrong count names the node."""
    p = tmp_path / "out_camera_data.yml"
    p.write_text(opencv_sample_file("yaml24", DISTS[5]))
    node = read_opencv_storage(p)["Image_points"]
    assert (node["rows"], node["cols"], node["dt"], len(node["data"])) == (3, 4, "2f", 24)
    p.write_text("%YAML:1.0\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: \"2d\"\n   data: [1, 0, 0, 0, 1, 0, 0,"
                 " 0, 1]\n")
    with pytest.raises(CalibrationError, match=r"K: rows\*cols\*channels = 18"):
        read_opencv_calibration(p)


def test_opencv_name_spellings_and_pose_nodes(tmp_path):
    """Case-insensitive spellings (Camera_Matrix, CAMERAMATRIX, dist_coeffs, D, imageSize), a nested camera
    map, and a single pose from R / T or rvec / tvec nodes."""
    R = rotation_exp(RVECS[0])

    def _j(a):
        return ", ".join(repr(float(v)) for v in np.ravel(a))

    text = ("%YAML:1.0\n---\nrig:\n  CAMERAMATRIX: !!opencv-matrix\n     rows: 3\n     cols: 3\n     dt: d\n"
            f"     data: [ {_j(KS.reshape(-1))} ]\n  dist_coeffs: [ {_j(DISTS[5])} ]\n"
            f"  R: !!opencv-matrix\n     rows: 3\n     cols: 3\n     dt: d\n     data: [ {_j(R.reshape(-1))} ]\n"
            f"  T: [ {_j(TVECS[0])} ]\n  Image_Size: [ 32, 24 ]\n")
    p = tmp_path / "c.yaml"
    p.write_text(text)
    c = read_opencv_calibration(p)
    np.testing.assert_array_equal(c["K"], KS)
    np.testing.assert_array_equal(c["R"], R)
    assert c["t"] == list(TVECS[0]) and c["pose"] == "R/T" and (c["width"], c["height"]) == (32, 24)
    p.write_text(json.dumps({"K": KS.tolist(), "D": [[d] for d in DISTS[5]], "rvec": list(RVECS[2]),
                             "tvec": [[v] for v in TVECS[2]], "image_width": 32, "image_height": 24}))
    c = read_opencv_calibration(p)
    np.testing.assert_allclose(c["R"], rotation_exp(RVECS[2]), atol=1e-14)
    assert c["pose"] == "rvec/tvec"


@pytest.mark.parametrize(
    "text,match",
    [
        (opencv_sample_file("yaml4", DISTS[5]).replace("fisheye_model: 0", "fisheye_model: 1"), "fisheye"),
        ("%YAML:1.0\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
         "distortion_model: equidistant\n", "equidistant"),
        ("%YAML:1.0\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: q\n   data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n",
         "not an OpenCV matrix type"),
        ("%YAML:1.0\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: i\n   data: [1.5, 0, 0, 0, 1, 0, 0, 0, 1]\n",
         "integer type"),
        ("%YAML:1.0\nK: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\nk: [[2, 0, 0], [0, 1, 0], [0, 0, 1]]\n", "differ"),
        ("%YAML:1.0\nK: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nimage_width: 32\nimage_size: [ 30, 24 ]\n", "contradicts"),
        ("%YAML:1.0\nK: [1, 0, 0, 0, 1, 0, 0, 0, 1\n", "unterminated"),
        ("%YAML:1.0\nK: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n", "without its translation"),
        ("%YAML:1.0\nK: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nD: !!binary |\n  AAAA\n", "base64"),
        ('<?xml version="1.0"?>\n<opencv_storage>\n<K>1 0 0</opencv_storage>\n', "invalid XML"),
        ('<?xml version="1.0"?>\n<calibration><K>1</K></calibration>\n', "opencv_storage"),
        ("%YAML:1.0\ncamera_name: x\nimage_width: 640\n", "the file has: camera_name, image_width"),
    ],
)
def test_opencv_import_errors(tmp_path, text, match):
    p = tmp_path / "bad.yml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match) as err:
        read_opencv_calibration(p)
    assert "\n" not in str(err.value) and str(p) in str(err.value)


def test_opencv_view_errors(tmp_path):
    p = tmp_path / "out_camera_data.xml"
    p.write_text(opencv_sample_file("xml24", DISTS[5]))
    with pytest.raises(CalibrationError, match="no view 3 .*3 views: 0 to 2"):
        read_opencv_calibration(p, view=3)
    p2 = tmp_path / "k.json"
    p2.write_text(json.dumps({"K": KS.tolist()}))
    with pytest.raises(CalibrationError, match="no extrinsic_parameters"):
        read_opencv_calibration(p2, view=0)


def test_opencv_cli_size_and_refusals(tmp_path, capsys):
    """A size that contradicts the capture's images is refused (one line, exit 2, capture.json untouched);
    without --view the file's views are reported and the pose is left alone."""
    f = tmp_path / "out_camera_data.yml"
    f.write_text(opencv_sample_file("yaml24", DISTS[5], w=64, h=48))
    cap = _write_capture(tmp_path)
    before = (cap / "capture.json").read_bytes()
    assert main(["calib", "camera", "--opencv", str(f), "--capture", str(cap)]) == 2
    line = _one_err_line(capsys)
    assert "64x48" in line and "32x24" in line and "const.png" in line
    assert (cap / "capture.json").read_bytes() == before and not list(cap.glob(".capture.json*"))
    f.write_text(opencv_sample_file("yaml24", DISTS[5]))
    for extra, match in ((["--view", "7"], "no view 7"), (["--view", "-1"], "non-negative"),
                         (["--image", "a.png"], "--image picks an image of a --colmap model"),
                         (["--stage-from-world", "1,2,3"], "16 numbers"),
                         (["--view", "0", "--stage-from-world", ",".join(["1", "0", "0", "0", "0", "1", "0", "0", "0",
                                                                          "0", "-1", "0", "0", "0", "0", "1"])],
                          "positive determinant"),
                         (["--view", "0", "--stage-from-world", ",".join(["2", "0", "0", "0", "0", "1", "0", "0", "0",
                                                                          "0", "1", "0", "0", "0", "0", "1"])],
                          "uniform scale"),
                         (["--stage-from-world", ",".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1",
                                                           "0", "0", "0", "0", "1"])], "without --view"),
                         (["--keep-pose", "--view", "0"], "--keep-pose")):
        assert main(["calib", "camera", "--opencv", str(f), "--capture", str(cap), *extra]) == 2, extra
        assert match in _one_err_line(capsys), extra
        assert (cap / "capture.json").read_bytes() == before
    assert main(["calib", "camera", "--opencv", str(f), "--capture", str(cap)]) == 0
    out = capsys.readouterr().out
    assert "has 3 views: pass --view N" in out and "no pose" in out
    d = json.loads((cap / "capture.json").read_text())["camera"]
    assert "R" not in d and d["width"] == W and d["distortion"] == DISTS[5]


ROS_CAMERA_INFO = """image_width: 800
image_height: 600
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [538.63, 0, 457.698, 0, 539.723, 297.003, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.30678, 0.0825017, 0.0028784, -0.00015829, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [538.63, 0, 457.698, 0, 0, 539.723, 297.003, 0, 0, 0, 1, 0]
"""


def test_ros_camera_info_and_nested_xml(tmp_path):
    """ROS camera_calibration's YAML (untagged rows/cols/data maps, no %YAML header) and an XML file with a
    nested camera map whose rvecs/tvecs are <_> sequences (one pose per view)."""
    p = tmp_path / "ost.yaml"
    p.write_text(ROS_CAMERA_INFO)
    c = read_opencv_calibration(p)
    assert c["K"] == [[538.63, 0.0, 457.698], [0.0, 539.723, 297.003], [0.0, 0.0, 1.0]]
    assert c["distortion"] == [-0.30678, 0.0825017, 0.0028784, -0.00015829, 0.0]
    assert (c["width"], c["height"], c["R"]) == (800, 600, None)
    p.write_text(ROS_CAMERA_INFO.replace("plumb_bob", "equidistant"))
    with pytest.raises(CalibrationError, match="distortion_model = 'equidistant'"):
        read_opencv_calibration(p)
    x = tmp_path / "cam.xml"
    x.write_text('<?xml version="1.0"?>\n<opencv_storage>\n<cam>\n'
                 '  <K type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>f</dt>\n'
                 "    <data>500. 0. 320. 0. 500. 240. 0. 0. 1.</data></K>\n"
                 '  <D type_id="opencv-matrix"><rows>1</rows><cols>4</cols><dt>d</dt><data>0.1 0.01 0. 0.</data></D>\n'
                 "  <imageSize>640 480</imageSize>\n"
                 f"  <rvecs><_>0 0 0</_><_>{' '.join(map(str, RVECS[0]))}</_></rvecs>\n"
                 f"  <tvecs><_>1 2 3</_><_>{' '.join(map(str, TVECS[0]))}</_></tvecs>\n</cam>\n</opencv_storage>\n")
    c = read_opencv_calibration(x)
    assert (c["views"], c["R"], c["width"], c["height"]) == (2, None, 640, 480)
    c = read_opencv_calibration(x, view=1)
    np.testing.assert_allclose(c["R"], rotation_exp(RVECS[0]), atol=1e-14)
    assert c["t"] == list(TVECS[0]) and c["pose"] == "rvecs/tvecs view 1"


def test_opencv_cli_size_from_images_and_principal_point_note(tmp_path, capsys):
    """A file without a size takes the images' size; a principal point outside the image is reported."""
    cap = _write_capture(tmp_path)
    f = tmp_path / "k.json"
    K = KS.copy()
    K[0, 2] = 100.0  # calibrated at a larger resolution, perhaps
    f.write_text(json.dumps({"camera_matrix": K.tolist(), "dist_coeffs": DISTS[5]}))
    assert main(["calib", "camera", "--opencv", str(f), "--capture", str(cap)]) == 0
    out = capsys.readouterr().out
    assert "pinhole 32x24" in out and "principal point (100, 11.6) lies outside the 32x24 image" in out
    assert main(["calib", "camera", "--opencv", str(f), "--capture", str(cap), "--width", "64"]) == 2
    assert "--width/--height: the camera is for 64x? images but the capture's images are 32x24" in _one_err_line(capsys)
