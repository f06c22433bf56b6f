"""Reference camera formulas for the camera-import tests, written independently of roughtorch (numpy only).

* :func:`opencv_project`: OpenCV's documented projection (``cv2.projectPoints``, calib3d "Detailed
  description"): ``x' = x/z``, ``y' = y/z``, ``r^2 = x'^2 + y'^2``,
  ``x'' = x' (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) + 2 p1 x'y' + p2 (r^2 + 2x'^2)
  + s1 r^2 + s2 r^4``, ``y'' = y' (...) / (...) + p1 (r^2 + 2y'^2) + 2 p2 x'y' + s3 r^2 + s4 r^4``,
  ``u = fx x'' + cx``, ``v = fy y'' + cy`` (integer pixel centres).
* :func:`colmap_project`: COLMAP's per-model ``ImgFromCam`` (``src/colmap/sensor/models.h``), in COLMAP's
  pixel convention (top-left pixel centre at (0.5, 0.5)).
* :func:`rotation_exp`: a rotation vector's matrix by the matrix exponential of its cross-product matrix
  (series), not Rodrigues' closed form.
* :func:`quat_rotate`: a point rotated by a Hamilton quaternion as ``q (0, v) q*``, not a matrix formula.
"""
from __future__ import annotations

import numpy as np


def opencv_project(X, K, dist, R, t):
    """Pixels ``(N, 2)`` of points ``X (N, 3)``; ``dist`` has 0, 4, 5, 8 or 12 OpenCV coefficients."""
    c = (list(dist) + [0.0] * 12)[:12]
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = c
    xc = np.asarray(X, float) @ np.asarray(R, float).T + np.asarray(t, float)
    x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    r4, r6 = r2 * r2, r2 * r2 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
    K = np.asarray(K, float)
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], -1)


def colmap_project(X, model, params, qvec, tvec):
    """COLMAP pixels ``(N, 2)`` (corner origin) of world points ``X (N, 3)`` for one camera model."""
    xc = quat_rotate(qvec, X) + np.asarray(tvec, float)
    u, v = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    p = list(params)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        extra = p[3:]
    else:
        fx, fy, cx, cy = p[:4]
        extra = p[4:]
    u2, v2, uv = u * u, v * v, u * v
    r2 = u2 + v2
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        du = dv = 0.0
    elif model == "SIMPLE_RADIAL":
        radial = extra[0] * r2
        du, dv = u * radial, v * radial
    elif model == "RADIAL":
        radial = extra[0] * r2 + extra[1] * r2 * r2
        du, dv = u * radial, v * radial
    elif model == "OPENCV":
        k1, k2, p1, p2 = extra
        radial = k1 * r2 + k2 * r2 * r2
        du = u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u2)
        dv = v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v2)
    elif model == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = extra
        r4, r6 = r2 * r2, r2 * r2 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        du = u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u2) - u
        dv = v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v2) - v
    else:
        raise ValueError(model)
    return np.stack([fx * (u + du) + cx, fy * (v + dv) + cy], -1)


def rotation_exp(rvec, terms: int = 40):
    """``exp([rvec]_x)`` by its Taylor series (float64; converges for any angle used here)."""
    r = np.asarray(rvec, float)
    A = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    out, term = np.eye(3), np.eye(3)
    for n in range(1, terms):
        term = term @ A / n
        out = out + term
    return out


def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_rotate(q, X):
    """Points ``X (N, 3)`` rotated by the Hamilton quaternion ``q = (w, x, y, z)`` (normalised): ``q v q*``."""
    q = np.asarray(q, float) / np.linalg.norm(q)
    qc = q * np.array([1, -1, -1, -1])
    return np.array([_qmul(_qmul(q, np.r_[0.0, x]), qc)[1:] for x in np.asarray(X, float)])


def points_in_view(R, t, n: int = 7, extent: float = 0.35, depths=(1.5, 2.0, 3.0)):
    """World points ``(N, 3)`` in front of the camera ``x_cam = R x + t``: normalised image coordinates on an
    ``n x n`` grid within ``+-extent`` at the given depths."""
    g = np.linspace(-extent, extent, n)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    cam = np.concatenate([np.c_[xy * z, np.full(len(xy), z)] for z in depths])
    return (cam - np.asarray(t, float)) @ np.asarray(R, float)  # R^T (x_cam - t), row form
