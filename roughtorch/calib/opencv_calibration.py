"""Cameras from OpenCV calibration files (FileStorage YAML, XML or JSON: the ``camera_calibration`` sample's
output, ROS ``camera_info``, hand-written files) as the capture format's pinhole camera block.

The FileStorage syntax is :mod:`roughtorch.calib.opencv_storage`'s; this module finds the camera's nodes by
their many spellings (:func:`read_opencv_calibration`) and the per-view poses.

References:
    * OpenCV ``camera_calibration`` sample and ``cv::FileStorage`` (docs.opencv.org); Z. Zhang. "A Flexible
      New Technique for Camera Calibration". IEEE TPAMI 22(11), 2000 (the distortion model).
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from ..errors import CalibrationError
from .camera import DISTORTION_SIZES
from .opencv_storage import (
    OpenCVMatrix,
    lookup,
    matrix_values,
    norm_name,
    read_opencv_storage,
)
from .poses import rotation_from_rodrigues

__all__ = ["read_opencv_calibration"]

_K_NAMES = ("camera_matrix", "cameraMatrix", "Camera_Matrix", "K", "intrinsic_matrix", "intrinsics", "intrinsic",
            "M", "mtx", "K_matrix")
_D_NAMES = ("distortion_coefficients", "Distortion_Coefficients", "distCoeffs", "dist_coeffs", "dist_coeff",
            "distCoef", "dist_coefs", "D", "distortion", "dist", "distortion_coeffs")
_W_NAMES = ("image_width", "image_Width", "imageWidth", "img_width", "width")
_H_NAMES = ("image_height", "image_Height", "imageHeight", "img_height", "height")
_SIZE_NAMES = ("image_size", "imageSize", "img_size", "resolution", "image_resolution")
_EXTR_NAMES = ("extrinsic_parameters", "Extrinsic_Parameters", "extrinsics")
_R_NAMES = ("R", "rotation_matrix", "rmat")
_RVEC_NAMES = ("rvec", "rvecs", "rotation_vector", "rotation_vectors")
_T_NAMES = ("T", "tvec", "tvecs", "translation", "translation_vector", "translation_vectors")
_FISHEYE_NAMES = ("fisheye_model", "fisheye")
_DMODEL_NAMES = ("distortion_model",)
#: ``distortion_model`` values (ROS camera_info, Kalibr) that are OpenCV's Brown-Conrady model
_BROWN_MODELS = {"plumbbob", "rationalpolynomial", "radtan", "radialtangential", "opencv", "brownconrady", "brown",
                 "pinhole", "none"}


def _int_node(v: Any, name: str, path: str) -> int:
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise CalibrationError(f"{path}: {name}: expected a positive integer, got {v!r}")
    return v


def _find_camera_map(data: Mapping[str, Any], path: str) -> Mapping[str, Any]:
    """The map holding the camera matrix: the top level, else the one nested map that has one."""
    if lookup(data, _K_NAMES, path)[0] is not None:
        return data
    found: list[tuple[str, Mapping[str, Any]]] = []

    def walk(m: Mapping[str, Any], prefix: str) -> None:
        for k, v in m.items():
            if isinstance(v, Mapping) and not isinstance(v, OpenCVMatrix):
                if lookup(v, _K_NAMES, path)[0] is not None:
                    found.append((prefix + str(k), v))
                else:
                    walk(v, prefix + str(k) + ".")

    walk(data, "")
    if len(found) == 1:
        return found[0][1]
    if len(found) > 1:
        raise CalibrationError(f"{path}: several cameras ({', '.join(k for k, _ in found)}); import from a file "
                               f"holding one")
    names = ", ".join(list(data)[:12]) or "none"
    raise CalibrationError(f"{path}: no camera matrix (expected a node named like one of "
                           f"{', '.join(_K_NAMES[:4] + _K_NAMES[4:7])}, any case; the file has: {names})")


# long: one pass over the OpenCV file's fields, each checked with its own error; 35-line docstring
def read_opencv_calibration(path, view: int | None = None) -> dict[str, Any]:
    """Read a camera from an OpenCV calibration file (FileStorage YAML, XML or JSON).

    Node names are matched case-insensitively and ignoring ``_``/``-`` (``Camera_Matrix`` = ``camera_matrix``
    = ``cameraMatrix``): camera matrix ``camera_matrix``/``K``/``M``/``intrinsics`` (9 values, 3x3), distortion
    ``distortion_coefficients``/``distCoeffs``/``D`` (4, 5, 8, 12 or 14 values, OpenCV order), image size
    ``image_width``/``image_height`` or ``image_size``/``imageSize`` (``[width, height]``, as cv::Size).  Every
    matrix ``dt`` (``u c w s i f d h``, multi-channel ``"2f"``) is read.  A file with no camera matrix at the
    top level may hold one nested map that has it (e.g. ``camera: {K: ...}``).

    A pose ``x_cam = R x_world + t`` comes from ``extrinsic_parameters`` (the calibration sample's rows of
    rvec | tvec, one per view; ``view`` picks the row, 0-based) or from ``R`` (3x3) / ``rvec`` and ``T``/``tvec``
    nodes (several rows need ``view`` too).  For the sample's extrinsics, "world" is the calibration board
    of that view, in the units of its square size.  Fisheye files (``fisheye_model: 1``, ``distortion_model:
    equidistant``) are refused: their 4 coefficients are not OpenCV's k1, k2, p1, p2.

    Returns:
        ``{"K": 3x3 list, "distortion": list or None, "width": int or None, "height": int or None,
        "R": 3x3 list or None, "t": list or None, "pose": str (where the pose came from) or None,
        "views": number of per-view poses in the file}``.

    Raises:
        CalibrationError: unreadable file, missing camera matrix, wrong sizes, a fisheye model, a ``view``
            that the file does not have (one line naming the file and the node).

    Examples:
        >>> import json, os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "calib.json")
        >>> with open(path, "w") as f:
        ...     json.dump({"image_width": 640, "image_height": 480,
        ...                "camera_matrix": {"type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d",
        ...                                  "data": [500.0, 0, 319.5, 0, 500.0, 239.5, 0, 0, 1]}}, f)
        >>> cal = read_opencv_calibration(path)
        >>> cal["K"][0], cal["width"], cal["height"], cal["distortion"], cal["views"]
        ([500.0, 0.0, 319.5], 640, 480, None, 0)
    """
    p = str(path)
    data = read_opencv_storage(p)
    cam = _find_camera_map(data, p)
    scopes = [cam] if cam is data else [cam, data]

    def pick(names):
        for scope in scopes:
            k, v = lookup(scope, names, p)
            if k is not None:
                return k, v
        return None, None

    fk, fv = pick(_FISHEYE_NAMES)
    if fk is not None and not (isinstance(fv, (int, float)) and not isinstance(fv, bool) and fv == 0) \
            and str(fv).lower() not in ("false", "0"):
        raise CalibrationError(f"{p}: {fk} = {fv!r}: a fisheye calibration; the capture format's pinhole camera "
                               f"takes OpenCV's standard (Brown-Conrady) distortion only")
    mk, mv = pick(_DMODEL_NAMES)
    if mk is not None and norm_name(mv) not in _BROWN_MODELS:
        raise CalibrationError(f"{p}: {mk} = {mv!r} is not OpenCV's standard model (plumb_bob, "
                               f"rational_polynomial, radtan); the capture format's pinhole camera takes only that")
    kname, kobj = pick(_K_NAMES)
    kv = matrix_values(kobj, kname, p)
    if len(kv) != 9:
        raise CalibrationError(f"{p}: {kname}: expected a 3x3 matrix, got {len(kv)} values")
    K = [kv[0:3], kv[3:6], kv[6:9]]
    dname, dobj = pick(_D_NAMES)
    dist = None
    if dobj is not None:
        dl = matrix_values(dobj, dname, p)
        if len(dl) not in DISTORTION_SIZES:
            raise CalibrationError(f"{p}: {dname}: expected 4, 5, 8, 12 or 14 coefficients, got {len(dl)}")
        dist = dl
    w = h = None
    wk, wv = pick(_W_NAMES)
    hk, hv = pick(_H_NAMES)
    if wk is not None:
        w = _int_node(wv, wk, p)
    if hk is not None:
        h = _int_node(hv, hk, p)
    sk, sv = pick(_SIZE_NAMES)
    if sk is not None:
        size = matrix_values(sv, sk, p) if not isinstance(sv, (int, float)) else [sv]
        if len(size) != 2:
            raise CalibrationError(f"{p}: {sk}: expected [width, height], got {sv!r}")
        sw, sh = (_int_node(v, sk, p) for v in size)
        if (w is not None and w != sw) or (h is not None and h != sh):
            raise CalibrationError(f"{p}: {sk} = {sw}x{sh} contradicts {wk or 'width'}/{hk or 'height'} = {w}x{h}")
        w, h = sw, sh
    R, t, source, views = _read_pose(pick, p, view)
    return {"K": K, "distortion": dist, "width": w, "height": h, "R": R, "t": t, "pose": source, "views": views}


def _read_pose(pick, p: str, view: int | None):
    """(R, t, source, number of views) from extrinsic_parameters or R/rvec + T/tvec nodes."""
    if view is not None and (isinstance(view, bool) or not isinstance(view, int) or view < 0):
        raise CalibrationError(f"--view must be a non-negative integer, got {view!r}")
    ek, ev = pick(_EXTR_NAMES)
    if ek is not None:
        vals = matrix_values(ev, ek, p)
        if not vals or len(vals) % 6:
            raise CalibrationError(f"{p}: {ek}: expected rows of 6 values (rvec | tvec), got {len(vals)} values")
        n = len(vals) // 6
        if view is None:
            return None, None, None, n
        if view >= n:
            raise CalibrationError(f"{p}: {ek}: no view {view} (the file has {n} views: 0 to {n - 1})")
        row = vals[6 * view:6 * view + 6]
        R = rotation_from_rodrigues(row[:3])
        return R.tolist(), row[3:], f"{ek} view {view}", n
    rk, rv = pick(_R_NAMES)
    qk, qv = pick(_RVEC_NAMES)
    tk, tv = pick(_T_NAMES)
    if rk is None and qk is None and tk is None:
        if view is not None:
            raise CalibrationError(f"{p}: --view {view} given but the file has no extrinsic_parameters (or "
                                   f"rvec/tvec) node")
        return None, None, None, 0
    if tk is None or (rk is None and qk is None):
        have = rk or qk or tk
        missing = "translation (T/tvec)" if tk is None else "rotation (R/rvec)"
        raise CalibrationError(f"{p}: {have} given without its {missing}")
    tvals = matrix_values(tv, tk, p)
    if not tvals or len(tvals) % 3:
        raise CalibrationError(f"{p}: {tk}: expected 3 values per pose, got {len(tvals)}")
    n = len(tvals) // 3
    if rk is not None:
        rvals = matrix_values(rv, rk, p)
        if len(rvals) != 9 * n:
            raise CalibrationError(f"{p}: {rk}: expected a 3x3 rotation per translation ({9 * n} values), got "
                                   f"{len(rvals)}")
        rots = [torch.tensor(rvals[9 * i:9 * i + 9], dtype=torch.float64).reshape(3, 3) for i in range(n)]
    else:
        rvals = matrix_values(qv, qk, p)
        if len(rvals) != 3 * n:
            raise CalibrationError(f"{p}: {qk}: expected 3 values per translation ({3 * n} values), got {len(rvals)}")
        rots = [rotation_from_rodrigues(rvals[3 * i:3 * i + 3]) for i in range(n)]
    if n > 1 and view is None:
        return None, None, None, n
    i = 0 if view is None else view
    if i >= n:
        raise CalibrationError(f"{p}: {tk}: no view {i} (the file has {n} poses: 0 to {n - 1})")
    src = f"{rk or qk}/{tk}" + (f" view {i}" if n > 1 else "")
    return rots[i].tolist(), tvals[3 * i:3 * i + 3], src, n
