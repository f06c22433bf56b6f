"""Tests of roughtorch.calib.colmap and ``roughtorch calib camera --colmap``.

Models are written here in COLMAP's exact layouts: the text files as COLMAP writes them (header comments,
two lines per image, an empty POINTS2D line for an image without points) and the binary files with
``struct`` following ``scripts/python/read_write_model.py`` (``<Q`` counts, ``<iiQQ`` + float64 params per
camera; ``<idddddddi``, NUL-terminated name, ``<Q`` point count and ``<ddq`` points per image).
Parity: the imported camera reprojects stage points to the pixels of COLMAP's own per-model projection
(tests/projection_reference.py, quaternion applied as q v q*) shifted by -0.5 px (COLMAP's pixel centres are
at half-integers, the spec's at integers), to 1e-6 px (values are written with 17 significant digits, so
the expected error is ~1e-12 px).
"""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from roughtorch.calib.camera import camera_from_dict
from roughtorch.calib.colmap import (
    COLMAP_MODELS,
    colmap_camera,
    read_colmap_model,
    rotation_from_quaternion,
)
from roughtorch.cli import main
from roughtorch.errors import CalibrationError
from roughtorch.io.png import write_png16

from ..projection_reference import (
    colmap_project,
    points_in_view,
    quat_rotate,
    rotation_exp,
)

W, H = 32, 24
MODELS = {
    "SIMPLE_PINHOLE": [40.5, 16.25, 12.125],
    "PINHOLE": [40.5, 41.25, 16.25, 12.125],
    "SIMPLE_RADIAL": [40.5, 16.25, 12.125, -0.0918],
    "RADIAL": [40.5, 16.25, 12.125, -0.0918, 0.0213],
    "OPENCV": [40.5, 41.25, 16.25, 12.125, -0.21, 0.08, 0.0012, -0.0009],
    "FULL_OPENCV": [40.5, 41.25, 16.25, 12.125, 0.12, -0.05, 0.0011, -0.0007, 0.01, 0.2, -0.03, 0.008],
}
_IDS = {name: mid for mid, (name, _) in COLMAP_MODELS.items()}


def _quat(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[np.cos(angle / 2), np.sin(angle / 2) * a]


Q1 = _quat([0.3, -1.0, 0.2], 2.4)   # a large rotation (qw < 0.4)
T1 = np.array([0.2, -0.15, 2.7])


def _model(tmp_path, fmt, target_model, target_params, size=(W, H), q=Q1, t=T1, name="rig/cam1/img_001.png",
           extra_cameras=()):
    """A model with a fisheye camera (id 3), the target camera (id 7) and more; images 12 (target), 5 (no 2-D
    points), 40 (fisheye)."""
    cams = [(3, "OPENCV_FISHEYE", 64, 48, [30.0, 30.0, 32.0, 24.0, 0.1, 0.01, 0.0, 0.0]),
            (7, target_model, size[0], size[1], list(target_params)), *extra_cameras]
    imgs = [(12, list(q), list(t), 7, name, [(3.5, 4.25, 17), (10.0, 11.0, -1)]),
            (5, list(_quat([0, 1, 0], 0.3)), [0.0, 0.0, 2.0], 7, "rig/cam2/img_001.png", []),
            (40, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 3, "fish.png", [(1.0, 2.0, 5)])]
    d = tmp_path / f"sparse_{fmt}"
    d.mkdir()
    if fmt == "txt":
        lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 f"# Number of cameras: {len(cams)}"]
        lines += [" ".join([str(c[0]), c[1], str(c[2]), str(c[3])] + [repr(float(p)) for p in c[4]]) for c in cams]
        (d / "cameras.txt").write_text("\n".join(lines) + "\n")
        lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {len(imgs)}, mean observations per image: 1"]
        for iid, qq, tt, cid, nm, pts in imgs:
            lines.append(" ".join([str(iid)] + [repr(float(v)) for v in qq + tt] + [str(cid), nm]))
            lines.append(" ".join(f"{x!r} {y!r} {p}" for x, y, p in pts))
        (d / "images.txt").write_text("\n".join(lines) + "\n")
    else:
        with open(d / "cameras.bin", "wb") as fh:
            fh.write(struct.pack("<Q", len(cams)))
            for cid, model, w, h, params in cams:
                fh.write(struct.pack("<iiQQ", cid, _IDS.get(model, 99), w, h))
                fh.write(struct.pack("<" + "d" * len(params), *params))
        with open(d / "images.bin", "wb") as fh:
            fh.write(struct.pack("<Q", len(imgs)))
            for iid, qq, tt, cid, nm, pts in imgs:
                fh.write(struct.pack("<idddddddi", iid, *qq, *tt, cid))
                fh.write(nm.encode("utf-8") + b"\x00")
                fh.write(struct.pack("<Q", len(pts)))
                for x, y, p in pts:
                    fh.write(struct.pack("<ddq", x, y, p))
    (d / "points3D.txt" if fmt == "txt" else d / "points3D.bin").write_bytes(b"" if fmt == "txt" else b"\0" * 8)
    return d


def _capture(tmp_path, size=(W, H)):
    d = tmp_path / "cap"
    d.mkdir()
    write_png16(d / "const.png", np.full((size[1], size[0]), 500, np.uint16))
    (d / "capture.json").write_text(json.dumps({
        "format": "roughtorch.capture/1", "setup": "led_sphere",
        "camera": {"model": "orthographic", "width": size[0], "height": size[1], "view": [0, 0, 1], "up": [0, 1, 0]},
        "images": [{"file": "const.png", "pattern": "const", "polarization": "cross"}]}))
    return d


def _one_err_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _imported(cap):
    return camera_from_dict(json.loads((cap / "capture.json").read_text())["camera"])


def test_quaternion_rotation_matches_hamilton_product():
    X = np.random.default_rng(0).normal(size=(20, 3))
    for q in (Q1, _quat([1, 2, 3], 0.1), -Q1, [1.0, 0, 0, 0]):
        R = rotation_from_quaternion(q).numpy()
        np.testing.assert_allclose(X @ R.T, quat_rotate(q, X), atol=1e-14)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)


@pytest.mark.parametrize("fmt", ["txt", "bin"])
@pytest.mark.parametrize("model", list(MODELS))
def test_colmap_parity(tmp_path, capsys, fmt, model):
    params = MODELS[model]
    sparse = _model(tmp_path, fmt, model, params)
    cap = _capture(tmp_path)
    assert main(["calib", "camera", "--colmap", str(sparse), "--image", "rig/cam1/img_001.png",
                 "--capture", str(cap)]) == 0
    out = capsys.readouterr().out
    assert f"COLMAP {model} camera 7" in out and "pose from COLMAP image 12" in out
    cam = _imported(cap)
    R = rotation_from_quaternion(Q1).numpy()
    X = points_in_view(R, T1)
    ref = colmap_project(X, model, params, Q1, T1) - 0.5
    got = cam.project(torch.as_tensor(X)).numpy()
    assert np.abs(got - ref).max() < 1e-6
    # a point on the optical axis lands on COLMAP's principal point, moved by -0.5 px
    c = cam.center.numpy() + 2.0 * -cam.R.numpy()[2] * -1.0  # 2 units along the camera's +z (forward)
    cx, cy = (params[1], params[2]) if model.startswith(("SIMPLE", "RADIAL")) else (params[2], params[3])
    np.testing.assert_allclose(cam.project(torch.as_tensor(c[None])).numpy()[0], [cx - 0.5, cy - 0.5], atol=1e-12)
    block = json.loads((cap / "capture.json").read_text())["camera"]
    n_dist = {"SIMPLE_PINHOLE": None, "PINHOLE": None, "SIMPLE_RADIAL": 4, "RADIAL": 4, "OPENCV": 4,
              "FULL_OPENCV": 8}[model]
    assert (len(block["distortion"]) if "distortion" in block else None) == n_dist
    assert (block["width"], block["height"]) == (W, H)


def test_colmap_stage_from_world(tmp_path, capsys):
    """A similarity from COLMAP's arbitrary frame and scale to the stage: same pixels for x_stage = s Q x + b."""
    sparse = _model(tmp_path, "bin", "OPENCV", MODELS["OPENCV"])
    cap = _capture(tmp_path)
    Q = rotation_exp([-0.4, 0.9, 0.25])
    s, b = 3.7, np.array([-0.2, 0.4, 1.1])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = s * Q, b
    assert main(["calib", "camera", "--colmap", str(sparse), "--image", "img_001.png", "--capture", str(cap),
                 "--stage-from-world", " ".join(f"{v:.17g}" for v in M.reshape(-1))]) == 2
    assert "ambiguous" in _one_err_line(capsys)  # two images named img_001.png in different folders
    assert main(["calib", "camera", "--colmap", str(sparse), "--image", "rig/cam1/img_001.png", "--capture",
                 str(cap), "--stage-from-world", " ".join(f"{v:.17g}" for v in M.reshape(-1))]) == 0
    capsys.readouterr()
    cam = _imported(cap)
    R = rotation_from_quaternion(Q1).numpy()
    Xw = points_in_view(R, T1)
    ref = colmap_project(Xw, "OPENCV", MODELS["OPENCV"], Q1, T1) - 0.5
    assert np.abs(cam.project(torch.as_tensor(Xw @ (s * Q).T + b)).numpy() - ref).max() < 1e-6
    np.testing.assert_allclose(cam.center.numpy(), s * Q @ (-R.T @ T1) + b, atol=1e-12)


def test_colmap_name_matching_and_formats(tmp_path):
    sparse = _model(tmp_path, "txt", "PINHOLE", MODELS["PINHOLE"], name="scan/IMG_0007.JPG")
    for name in ("scan/IMG_0007.JPG", "IMG_0007.JPG", "IMG_0007"):
        c = colmap_camera(sparse, name)
        assert (c["image_id"], c["camera_id"], c["name"], c["format"]) == (12, 7, "scan/IMG_0007.JPG", "txt")
    cams, images, fmt = read_colmap_model(sparse)
    assert sorted(cams) == [3, 7] and [im.image_id for im in images] == [12, 5, 40] and fmt == "txt"
    assert images[1].name == "rig/cam2/img_001.png"  # read past an empty POINTS2D line
    # binary preferred when both are present (as COLMAP does)
    b = _model(tmp_path, "bin", "RADIAL", MODELS["RADIAL"])
    for f in ("cameras.txt", "images.txt"):
        (b / f).write_text((sparse / f).read_text())
    assert colmap_camera(b, "rig/cam1/img_001.png")["model"] == "RADIAL"


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_colmap_cli_refusals(tmp_path, capsys, fmt):
    """Unsupported models by name, unknown image, size mismatch, missing --image: one line, exit 2, nothing
    written."""
    sparse = _model(tmp_path, fmt, "OPENCV", MODELS["OPENCV"], size=(64, 48))
    cap = _capture(tmp_path)
    before = (cap / "capture.json").read_bytes()
    cases = [(["--image", "fish.png"], "COLMAP model OPENCV_FISHEYE is not supported"),
             (["--image", "nope.png"], "no image named 'nope.png' among its 3 images"),
             (["--image", "rig/cam1/img_001.png"], "64x48 images but the capture's images are 32x24"),
             ([], "--colmap needs --image"),
             (["--image", "fish.png", "--view", "1"], "--view picks a view of an --opencv file")]
    for extra, match in cases:
        assert main(["calib", "camera", "--colmap", str(sparse), "--capture", str(cap), *extra]) == 2, extra
        line = _one_err_line(capsys)
        assert match in line, (extra, line)
        assert (cap / "capture.json").read_bytes() == before and not list(cap.glob(".capture.json*"))


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_colmap_unknown_model_name(tmp_path, fmt):
    """A model name (text) or id (binary) that COLMAP does not define is refused by name/id."""
    extra = [(9, "WEIRD_CAMERA", W, H, [1.0, 2.0, 3.0])]
    sparse = _model(tmp_path, fmt, "PINHOLE", MODELS["PINHOLE"], extra_cameras=extra)
    if fmt == "txt":
        text = (sparse / "images.txt").read_text().replace(" 3 fish.png", " 9 fish.png")
        (sparse / "images.txt").write_text(text)
        with pytest.raises(CalibrationError, match="COLMAP model WEIRD_CAMERA is not supported"):
            colmap_camera(sparse, "fish.png")
    else:
        with pytest.raises(CalibrationError, match="unknown COLMAP model id 99"):
            colmap_camera(sparse, "rig/cam1/img_001.png")


def test_colmap_malformed(tmp_path):
    sparse = _model(tmp_path, "bin", "OPENCV", MODELS["OPENCV"])
    data = (sparse / "images.bin").read_bytes()
    (sparse / "images.bin").write_bytes(data[:300])
    with pytest.raises(CalibrationError, match="images.bin: truncated"):
        colmap_camera(sparse, "rig/cam1/img_001.png")
    (sparse / "images.bin").write_bytes(struct.pack("<Q", 10**12))
    with pytest.raises(CalibrationError, match="claims 1000000000000 images"):
        colmap_camera(sparse, "x")
    (sparse / "images.bin").unlink()
    with pytest.raises(CalibrationError, match="images.bin: missing"):
        colmap_camera(sparse, "x")
    t = _model(tmp_path, "txt", "OPENCV", MODELS["OPENCV"], q=[2.0, 0.0, 0.0, 0.0])
    with pytest.raises(CalibrationError, match="not a unit quaternion"):
        colmap_camera(t, "rig/cam1/img_001.png")
    (t / "cameras.txt").write_text("1 PINHOLE 32 24 40 40 16\n")
    with pytest.raises(CalibrationError, match="line 1: a PINHOLE camera has 4 parameters, got 3"):
        colmap_camera(t, "x")
    (t / "cameras.txt").write_text("1 PINHOLE 32 24 40 forty 16 12\n")
    with pytest.raises(CalibrationError, match="line 1: PARAMS: expected numbers"):
        colmap_camera(t, "x")
    top = tmp_path / "sparse"
    (top / "0").mkdir(parents=True)
    (top / "0" / "cameras.bin").write_bytes(b"")
    with pytest.raises(CalibrationError, match="subfolders 0"):
        colmap_camera(top, "x")
    with pytest.raises(CalibrationError, match="not a folder"):
        colmap_camera(tmp_path / "nothing", "x")
