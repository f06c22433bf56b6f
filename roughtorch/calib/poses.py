"""Camera poses: rotation matrices of OpenCV rotation vectors, and world-to-camera poses re-expressed in the
stage frame (for cameras calibrated in another tool's world frame: an OpenCV board, a COLMAP model).

Convention (capture format v1, :mod:`roughtorch.calib.camera`): ``x_cam = R x + t``, ``R`` a rotation
(orthonormal with det +1 to :data:`ROTATION_TOL`).

References:
    * O. Rodrigues. "Des lois géométriques qui régissent les déplacements d'un système solide dans l'espace".
      J. Math. Pures Appl. 5, 1840 (the rotation formula); OpenCV ``cv2.Rodrigues``.
"""
from __future__ import annotations

import math

import torch

from ..errors import CalibrationError

__all__ = ["ROTATION_TOL", "pose_in_stage", "rotation_from_rodrigues"]

ROTATION_TOL = 1e-6
"""Tolerance of ``max|R R^T - I|`` and ``|det R - 1|`` for a rotation (the capture spec's contract)."""


def rotation_from_rodrigues(rvec) -> torch.Tensor:
    """Rotation matrix ``(3, 3)`` float64 of an OpenCV rotation vector (``cv2.Rodrigues``).

    ``R = I + sin(theta) [k]_x + (1 - cos(theta)) [k]_x^2`` with ``theta = |rvec|``, ``k = rvec / theta``
    (Rodrigues' formula); below ``theta = 1e-12`` the first-order ``I + [rvec]_x`` (exact to double precision).

    Examples:
        >>> R = rotation_from_rodrigues([0.0, 0.0, math.pi / 2])  # 90 deg about z
        >>> [[round(v, 9) + 0.0 for v in row] for row in R.tolist()]
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    r = torch.as_tensor(rvec, dtype=torch.float64).reshape(3)
    theta = float(torch.linalg.vector_norm(r))
    eye = torch.eye(3, dtype=torch.float64)

    def skew(v):
        z = torch.zeros((), dtype=torch.float64)
        return torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]),
                            torch.stack([-v[1], v[0], z])])

    if theta < 1e-12:
        return eye + skew(r)
    k = skew(r / theta)
    return eye + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def pose_in_stage(R, t, stage_from_world) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-express a world-to-camera pose in the stage frame.

    A calibration tool gives ``x_cam = R x_world + t`` in its own world frame (OpenCV: the calibration board
    of one view; COLMAP: the reconstruction's frame).  ``stage_from_world`` is the ``(4, 4)`` homogeneous map
    ``x_stage = M [x_world; 1]`` with ``M = [[s Q, b], [0, 0, 0, 1]]``: a rotation ``Q``, a positive uniform scale
    ``s`` (COLMAP models have arbitrary scale) and a translation ``b`` (stage units).  Then
    ``x_cam = (1/s) R Q^T (x_stage - b) + t``; scaling the camera frame by ``s`` (pixels are unchanged) gives
    the spec's rigid pose ``R' = R Q^T``, ``t' = s t - R' b``, and the camera centre moves to ``s Q c + b``.

    Returns:
        ``(R', t')`` float64 ``(3, 3)``, ``(3,)``.

    Raises:
        CalibrationError: ``M`` is not a finite similarity (last row ``0 0 0 1``, ``Q`` orthonormal to 1e-6,
            ``det > 0``).

    Examples:
        >>> M = [[2.0, 0, 0, 1.0], [0, 2.0, 0, 0], [0, 0, 2.0, 0], [0, 0, 0, 1]]  # x_stage = 2 x_world + (1, 0, 0)
        >>> R, t = pose_in_stage([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], [0.0, 0.0, 3.0], M)
        >>> R.tolist(), t.tolist()
        ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [-1.0, 0.0, 6.0])
    """
    M = torch.as_tensor(stage_from_world, dtype=torch.float64)
    if M.shape != (4, 4) or not torch.isfinite(M).all():
        raise CalibrationError(f"--stage-from-world: expected a 4x4 matrix of finite numbers, got shape "
                               f"{tuple(M.shape)}")
    if (M[3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)).abs().max() > 1e-9:
        raise CalibrationError(f"--stage-from-world: the last row must be 0 0 0 1, got {M[3].tolist()}")
    A, b = M[:3, :3], M[:3, 3]
    det = float(torch.linalg.det(A))
    if not det > 0:
        raise CalibrationError(f"--stage-from-world: the 3x3 part must have a positive determinant (a rotation "
                               f"times a positive scale; no mirroring), got det = {det:.6g}")
    s = det ** (1.0 / 3.0)
    Q = A / s
    err = float((Q @ Q.T - torch.eye(3, dtype=torch.float64)).abs().max())
    if err > ROTATION_TOL:
        raise CalibrationError(f"--stage-from-world: the 3x3 part must be a rotation times a uniform scale, got "
                               f"max|Q Q^T - I| = {err:.3g} after removing the scale {s:.6g}")
    R = torch.as_tensor(R, dtype=torch.float64).reshape(3, 3)
    t = torch.as_tensor(t, dtype=torch.float64).reshape(3)
    R2 = R @ Q.T
    return R2, s * t - R2 @ b
