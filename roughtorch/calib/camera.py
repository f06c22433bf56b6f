"""Camera models of the capture format: per-pixel rays and view vectors (kornia for lens distortion).

Conventions (capture format v1; its JSON Schema ships as ``roughtorch/data/capture.schema.json``):

* Stage frame right-handed; a *view vector* is the unit vector from the surface point **toward the camera**.
* Pixel (row ``i``, column ``j``) has image coordinates ``(u, v) = (j, i)``; pixel centres are at integer
  coordinates (OpenCV).  Images are ``(B, C, H, W)``; per-pixel vectors keep the last dimension 3.
* **Pinhole** (OpenCV): ``x_cam = R x_stage + t`` with camera axes x right, y down, z forward.  A pixel's
  camera ray is ``d_cam = K^-1 [u', v', 1]^T`` where ``(u', v')`` is the pixel with the lens distortion
  removed (OpenCV order ``k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tau_x, tau_y]]]]``, inverted with
  :func:`kornia.geometry.calibration.undistort_points`).  The stage ray direction is ``R^T d_cam``
  (normalised), the camera centre ``-R^T t``, and the view vector the reversed stage ray direction.
* **Orthographic**: a constant view vector ``view``; ``up`` is the stage direction of decreasing image row
  (made orthogonal to ``view``: ``up' = normalize(up - (up . view) view)``); ``right = normalize(up x view)``
  so that ``(right, up', view)`` is right-handed.  Rays are parallel to ``-view`` and start on the plane
  through the stage origin perpendicular to ``view`` at
  ``(j - (W - 1)/2) s right - (i - (H - 1)/2) s up'``, with ``s = pixel_size`` in stage units per pixel
  (default ``2 / max(W, H)``: the longer image side spans 2 stage units, the unit-radius object fills it).
  An orthographic ray is a line: a ray tracer intersecting it with an object should accept negative ray
  parameters (the origin plane goes through the object).

All parameters are float64 buffers; every output is computed in the requested dtype from the float64
constants cast once (K^-1 and R are inverted/transposed in float64).  The per-pixel paths use only
elementwise arithmetic, ``arange``, ``stack`` and matrix products, so a module computing the views of a
fixed camera exports to ONNX (they fold into a constant of the fixed ``H, W``).

Camera poses (OpenCV rotation vectors, re-expression in the stage frame) are :mod:`roughtorch.calib.poses`;
reading OpenCV calibration files, :mod:`roughtorch.calib.opencv_calibration`.

References:
    * Z. Zhang. "A Flexible New Technique for Camera Calibration". IEEE TPAMI 22(11), 2000 (the pinhole and
      distortion model OpenCV implements).
"""
from __future__ import annotations

import abc
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from ..errors import CaptureError, ShapeError
from ..io.manifest import image_size
from .poses import ROTATION_TOL

__all__ = [
    "DISTORTION_SIZES",
    "ROUND_TRIP_TOL_PX",
    "check_inversion",
    "Camera",
    "OrthographicCamera",
    "PinholeCamera",
    "camera_axis",
    "camera_from_dict",
    "pixel_grid",
]

#: Numbers of OpenCV distortion coefficients accepted (k1 k2 p1 p2 | k3 | k4 k5 k6 | s1..s4 | tau_x tau_y).
DISTORTION_SIZES = (4, 5, 8, 12, 14)


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates ``(H, W, 2)`` with ``[..., 0] = u = j`` (column) and ``[..., 1] = v = i`` (row).

    Examples:
        >>> pixel_grid(2, 3)[0, :, :].tolist()  # (u, v) of the first row: pixel centres at integers
        [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    """
    v = torch.arange(height, dtype=dtype, device=device)
    u = torch.arange(width, dtype=dtype, device=device)
    vv = v[:, None].expand(height, width)
    uu = u[None, :].expand(height, width)
    return torch.stack([uu, vv], dim=-1)


def _normalize(x: torch.Tensor) -> torch.Tensor:
    n = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return x / n.clamp_min(torch.finfo(x.dtype).tiny)


def _to_image(x: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) -> (1, 3, H, W)."""
    return x.permute(2, 0, 1).unsqueeze(0)


class Camera(nn.Module, abc.ABC):
    """Base class: ``forward`` gives per-pixel view vectors ``(1, 3, H, W)``; ``rays`` gives origins and
    directions ``(1, 3, H, W)`` each (directions point from the camera into the scene, ``= -view``).

    Examples:
        >>> cam = OrthographicCamera(5, 4)  # a concrete camera
        >>> view = cam(dtype=torch.float64)
        >>> tuple(view.shape), view[0, :, 0, 0].tolist()
        ((1, 3, 4, 5), [0.0, 0.0, 1.0])
        >>> o, d = cam.rays()
        >>> tuple(o.shape), bool(torch.equal(d, -cam()))
        ((1, 3, 4, 5), True)
    """

    model: str = "camera"
    width: int
    height: int

    @abc.abstractmethod
    def pixel_to_ray(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rays of pixel coordinates ``uv (..., 2)``: origins and unit directions ``(..., 3)`` (stage frame)."""

    def pixel_to_view(self, uv: torch.Tensor) -> torch.Tensor:
        """Unit view vectors (toward the camera, stage frame) ``(..., 3)`` at pixel coordinates ``uv (..., 2)``."""
        return -self.pixel_to_ray(uv)[1]

    @abc.abstractmethod
    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates ``(..., 2)`` (``(u, v)``, distortion applied) of stage points ``(..., 3)``."""

    @abc.abstractmethod
    def image_axes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Stage directions ``(3,)`` float64 of image right (``+u``) and image up (``-v``), e.g. for the hue of a
        tangent preview.

        Examples:
            >>> right, up = OrthographicCamera(5, 4).image_axes()  # looking along -z, up +y
            >>> right.tolist(), up.tolist()
            ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        """

    def _grid(self, dtype, device) -> torch.Tensor:
        return pixel_grid(self.height, self.width, dtype=dtype, device=device)

    def rays(self, dtype: torch.dtype = torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-pixel ray origins and unit directions, each ``(1, 3, H, W)`` in the stage frame."""
        o, d = self.pixel_to_ray(self._grid(dtype, device))
        return _to_image(o), _to_image(d)

    def forward(self, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """Per-pixel unit view vectors ``(1, 3, H, W)`` (toward the camera, stage frame)."""
        return _to_image(self.pixel_to_view(self._grid(dtype, device)))

    @abc.abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """The capture.json ``camera`` block (inverse of :func:`camera_from_dict`)."""


def _vec3(value, what: str, *, file=None, field=None) -> torch.Tensor:
    try:
        t = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise CaptureError(f"{what} must be a list of 3 numbers, got {value!r}", file=file, field=field) from None
    if t.shape != (3,) or not torch.isfinite(t).all():
        raise CaptureError(f"{what} must be a list of 3 finite numbers, got {value!r}", file=file, field=field)
    return t


def _mat3(value, what: str, *, file=None, field=None) -> torch.Tensor:
    try:
        t = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise CaptureError(f"{what} must be a 3x3 list of numbers, got {value!r}", file=file, field=field) from None
    if t.shape != (3, 3) or not torch.isfinite(t).all():
        raise CaptureError(f"{what} must be a 3x3 list of finite numbers, got {value!r}", file=file, field=field)
    return t


class OrthographicCamera(Camera):
    """Orthographic camera with constant view vector (capture spec ``"model": "orthographic"``).

    Args:
        width, height: image size in pixels.
        view: 3-vector toward the camera (normalised here).
        up: stage direction of decreasing image row; must not be parallel to ``view``.
        pixel_size: stage units per pixel for the ray origins; default ``2 / max(width, height)``.

    Examples:
        >>> cam = OrthographicCamera(4, 4, view=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0))
        >>> o, d = cam.pixel_to_ray(torch.tensor([[1.5, 1.5]], dtype=torch.float64))  # the image centre
        >>> [round(v, 9) + 0.0 for v in d[0].tolist()]  # from the camera into the scene: minus the view vector
        [0.0, 0.0, -1.0]
    """

    model = "orthographic"

    def __init__(self, width: int, height: int, view: Sequence[float] | torch.Tensor = (0.0, 0.0, 1.0),
                 up: Sequence[float] | torch.Tensor = (0.0, 1.0, 0.0), pixel_size: float | None = None) -> None:
        super().__init__()
        self.width = image_size(width, "width", field="camera.width")
        self.height = image_size(height, "height", field="camera.height")
        v = _vec3(view, "view", field="camera.view")
        u = _vec3(up, "up", field="camera.up")
        nv, nu = torch.linalg.vector_norm(v), torch.linalg.vector_norm(u)
        if nv <= 0:
            raise CaptureError("view must be non-zero", field="camera.view")
        if nu <= 0:
            raise CaptureError("up must be non-zero", field="camera.up")
        v, u = v / nv, u / nu
        cr = torch.linalg.cross(u, v)
        if torch.linalg.vector_norm(cr) <= 1e-6:
            raise CaptureError("up must not be parallel to view", field="camera.up")
        self._pixel_size_given = pixel_size is not None
        if pixel_size is None:
            pixel_size = 2.0 / max(self.width, self.height)
        if isinstance(pixel_size, bool) or not (isinstance(pixel_size, (int, float)) and math.isfinite(pixel_size)
                                                and pixel_size > 0):
            raise CaptureError(f"pixel_size must be a positive number, got {pixel_size!r}", field="camera.pixel_size")
        self.pixel_size = float(pixel_size)
        right = cr / torch.linalg.vector_norm(cr)
        up_o = torch.linalg.cross(v, right)  # = normalize(up - (up.v) v), exactly orthonormal
        self._given_view = [float(x) for x in torch.as_tensor(view, dtype=torch.float64)]
        self._given_up = [float(x) for x in torch.as_tensor(up, dtype=torch.float64)]
        self.register_buffer("view", v)
        self.register_buffer("up", up_o)
        self.register_buffer("right", right)

    def image_axes(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.right.double(), self.up.double()

    def pixel_to_ray(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dt, dev = uv.dtype, uv.device
        s = self.pixel_size
        x = (uv[..., 0:1] - (self.width - 1) / 2.0) * s
        y = (uv[..., 1:2] - (self.height - 1) / 2.0) * s
        origin = x * self.right.to(device=dev, dtype=dt) - y * self.up.to(device=dev, dtype=dt)
        d = (-self.view).to(device=dev, dtype=dt).expand_as(origin)
        return origin, d

    def pixel_to_view(self, uv: torch.Tensor) -> torch.Tensor:
        return self.view.to(device=uv.device, dtype=uv.dtype).expand(*uv.shape[:-1], 3)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        dt, dev = points.dtype, points.device
        s = self.pixel_size
        u = (points @ self.right.to(device=dev, dtype=dt)) / s + (self.width - 1) / 2.0
        v = -(points @ self.up.to(device=dev, dtype=dt)) / s + (self.height - 1) / 2.0
        return torch.stack([u, v], dim=-1)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"model": "orthographic", "width": self.width, "height": self.height,
                             "view": list(self._given_view), "up": list(self._given_up)}
        if self._pixel_size_given:
            d["pixel_size"] = self.pixel_size
        return d

    def extra_repr(self) -> str:
        return f"width={self.width}, height={self.height}, view={self.view.tolist()}, up={self.up.tolist()}"


class PinholeCamera(Camera):
    """Pinhole camera with OpenCV intrinsics, distortion and pose (capture spec ``"model": "pinhole"``).

    Args:
        width, height: image size in pixels.
        K: ``(3, 3)`` intrinsics (positive focal lengths, last row ``[0, 0, 1]``; skew allowed).
        distortion: OpenCV coefficients (4, 5, 8, 12 or 14) or ``None``.
        R: ``(3, 3)`` rotation stage -> camera (default identity), orthonormal with det +1 to 1e-6.
        t: ``(3,)`` translation (default zero): ``x_cam = R x_stage + t``.
        undistort_iters: fixed-point steps of :func:`kornia.geometry.calibration.undistort_points` (default 5,
            kornia's and OpenCV's), followed by ``newton_iters`` Newton steps (default 3) on kornia's forward
            model :func:`~kornia.geometry.calibration.distort_points`, which converge quadratically from there
            (round trip < 1e-12 px in float64 for the lenses of ``tests/calib/test_camera.py``).

    Examples:
        >>> cam = PinholeCamera(64, 48, [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
        >>> o, d = cam.pixel_to_ray(torch.tensor([[31.5, 23.5]], dtype=torch.float64))  # the principal point
        >>> [[round(v, 9) + 0.0 for v in x[0].tolist()] for x in (o, d)]  # R = I, t = 0: at the origin, along +z
        [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """

    model = "pinhole"

    def __init__(self, width: int, height: int, K, distortion=None, R=None, t=None, undistort_iters: int = 5,
                 newton_iters: int = 3) -> None:
        super().__init__()
        self.width = image_size(width, "width", field="camera.width")
        self.height = image_size(height, "height", field="camera.height")
        Km = _mat3(K, "K", field="camera.K")
        if not (Km[0, 0] > 0 and Km[1, 1] > 0):
            raise CaptureError(f"K must have positive focal lengths K[0][0], K[1][1], got {Km[0, 0].item()}, "
                               f"{Km[1, 1].item()}", field="camera.K")
        if (Km[2] - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).abs().max() > 1e-12 or Km[1, 0] != 0:
            raise CaptureError(f"K must be upper triangular with last row [0, 0, 1], got {Km.tolist()}",
                               field="camera.K")
        Rm = torch.eye(3, dtype=torch.float64) if R is None else _mat3(R, "R", field="camera.R")
        err = (Rm @ Rm.T - torch.eye(3, dtype=torch.float64)).abs().max().item()
        det = torch.linalg.det(Rm).item()
        if err > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
            raise CaptureError(f"R must be a rotation (orthonormal to 1e-6, det +1), got max|R R^T - I| = {err:.3g}, "
                               f"det = {det:.6g}", field="camera.R")
        tv = torch.zeros(3, dtype=torch.float64) if t is None else _vec3(t, "t", field="camera.t")
        self._has_pose = R is not None or t is not None
        dist = None
        if distortion is not None:
            try:
                dist = torch.as_tensor(distortion, dtype=torch.float64)
            except (TypeError, ValueError, RuntimeError):
                raise CaptureError(f"distortion must be a list of numbers, got {distortion!r}",
                                   field="camera.distortion") from None
            if dist.dim() != 1 or dist.shape[0] not in DISTORTION_SIZES or not torch.isfinite(dist).all():
                raise CaptureError(f"distortion must be a list of 4, 5, 8, 12 or 14 finite numbers (OpenCV order "
                                   f"k1, k2, p1, p2[, k3...]), got {distortion!r}", field="camera.distortion")
        if isinstance(undistort_iters, bool) or not isinstance(undistort_iters, int) or undistort_iters < 1:
            raise ShapeError(f"undistort_iters must be a positive integer, got {undistort_iters!r}")
        if isinstance(newton_iters, bool) or not isinstance(newton_iters, int) or newton_iters < 0:
            raise ShapeError(f"newton_iters must be a non-negative integer, got {newton_iters!r}")
        self.undistort_iters = undistort_iters
        self.newton_iters = newton_iters
        self._dist_given = dist is not None
        # all-zero coefficients are the identity: skip the iteration (decided once, per fixed camera)
        self._distorted = dist is not None and bool((dist != 0).any())
        self.register_buffer("K", Km)
        self.register_buffer("K_inv", torch.linalg.inv(Km))
        self.register_buffer("R", Rm)
        self.register_buffer("t", tv)
        self.register_buffer("center", -(Rm.T @ tv))
        self.register_buffer("distortion", dist if dist is not None else torch.zeros(0, dtype=torch.float64))

    def image_axes(self) -> tuple[torch.Tensor, torch.Tensor]:
        R = self.R.double()  # rows: the camera's x (image right) and y (image down) axes in the stage frame
        return R[0], -R[1]

    # normalised (z = 1 plane) coordinates of distorted pixels -> undistorted normalised coordinates
    def _undistort_normalized(self, xy: torch.Tensor) -> torch.Tensor:
        if not self._distorted:
            return xy
        dt, dev = xy.dtype, xy.device
        eye = torch.eye(3, dtype=dt, device=dev)
        dist = self.distortion.to(device=dev, dtype=dt)
        flat = xy.reshape(-1, 2)
        # kornia (~1 s to import) is imported on use
        from kornia.geometry.calibration import distort_points, undistort_points

        x = undistort_points(flat, eye, dist, num_iters=self.undistort_iters)
        # Newton polish of distort(x) = flat (kornia's fixed point converges linearly and can stall for strong
        # lenses); Jacobian by central differences of kornia's forward model, solved in closed form (2x2)
        h = 1e-3 if dt in (torch.float32, torch.float16, torch.bfloat16) else 1e-6
        ex = torch.tensor([h, 0.0], dtype=dt, device=dev)
        ey = torch.tensor([0.0, h], dtype=dt, device=dev)
        n = flat.shape[0]
        for _ in range(self.newton_iters):
            # one batched call of the forward model per step (keeps the exported graph small)
            f = distort_points(torch.cat([x, x + ex, x - ex, x + ey, x - ey], 0), eye, dist)
            r = f[:n] - flat
            jx = (f[n:2 * n] - f[2 * n:3 * n]) / (2 * h)
            jy = (f[3 * n:4 * n] - f[4 * n:]) / (2 * h)
            a, c = jx[:, 0], jx[:, 1]
            b, d = jy[:, 0], jy[:, 1]
            det = a * d - b * c
            det = torch.where(det.abs() > torch.finfo(dt).tiny, det, torch.ones_like(det))
            step = torch.stack([(d * r[:, 0] - b * r[:, 1]) / det, (-c * r[:, 0] + a * r[:, 1]) / det], -1)
            x = x - step
        return x.reshape(xy.shape)

    def pixel_to_camera_ray(self, uv: torch.Tensor) -> torch.Tensor:
        """Camera-frame ray ``K^-1 [u', v', 1]`` (``z = 1``, not normalised) ``(..., 3)`` of pixels ``uv (..., 2)``."""
        dt, dev = uv.dtype, uv.device
        Ki = self.K_inv.to(device=dev, dtype=dt)
        ones = torch.ones_like(uv[..., :1])
        # distorted pixel -> distorted normalised coordinates (K^-1 handles skew exactly), then undistort
        xd = torch.cat([uv, ones], dim=-1) @ Ki.T
        xy = self._undistort_normalized(xd[..., :2])
        return torch.cat([xy, ones], dim=-1)

    def pixel_to_ray(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dt, dev = uv.dtype, uv.device
        d_cam = self.pixel_to_camera_ray(uv)
        d = _normalize(d_cam @ self.R.to(device=dev, dtype=dt))  # row-vector form of R^T d_cam
        o = self.center.to(device=dev, dtype=dt).expand_as(d)
        return o, d

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """OpenCV projection (``cv2.projectPoints``) of stage points ``(..., 3)`` to pixels ``(..., 2)``.

        Points behind the camera (``z_cam <= 0``) have no image; their result is meaningless (not NaN).
        """
        dt, dev = points.dtype, points.device
        xc = points @ self.R.to(device=dev, dtype=dt).T + self.t.to(device=dev, dtype=dt)
        z = xc[..., 2:3]
        tiny = torch.finfo(dt).tiny
        z = torch.where(z.abs() < tiny, torch.full_like(z, tiny), z)
        xy = xc[..., :2] / z
        if self._distorted:
            from kornia.geometry.calibration import distort_points

            eye = torch.eye(3, dtype=dt, device=dev)
            xy = distort_points(xy.reshape(-1, 2), eye, self.distortion.to(device=dev, dtype=dt)).reshape(xy.shape)
        ones = torch.ones_like(xy[..., :1])
        return (torch.cat([xy, ones], dim=-1) @ self.K.to(device=dev, dtype=dt).T)[..., :2]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"model": "pinhole", "width": self.width, "height": self.height, "K": self.K.tolist()}
        if self._dist_given:
            d["distortion"] = self.distortion.tolist()
        d["R"] = self.R.tolist()
        d["t"] = self.t.tolist()
        return d

    def extra_repr(self) -> str:
        return f"width={self.width}, height={self.height}, distortion={self.distortion.numel()} coefficients"


ROUND_TRIP_TOL_PX = 0.01
"""Largest pixel -> ray -> pixel error (px) :func:`check_inversion` accepts (a lens model that covers the
image inverts to ~1e-12 px in float64; a pixel beyond its monotonic range is off by pixels)."""


def check_inversion(camera: Camera, mask=None, step: int | None = None, *, file: str | None = None) -> None:
    """Refuse a pinhole camera whose lens distortion cannot be inverted at the image's (object) pixels.

    Outside the range where the distortion model is monotonic (for a barrel ``k1 < 0``, beyond the radius
    where ``r (1 + k1 r^2 + ...)`` peaks) a distorted pixel has no undistorted preimage; the undistortion
    then returns a ray that does not project back to its pixel, and every map there would be fitted with a
    wrong view vector.  Pixels every ``step`` (default: about 64 per side, and the last row and column),
    inside ``mask`` (bool ``(H, W)``, object pixels) when given, go pixel -> ray -> pixel in float64; an
    error above :data:`ROUND_TRIP_TOL_PX` raises :class:`~roughtorch.errors.CaptureError` naming
    ``camera.distortion``.  Other cameras, and pinholes without distortion, pass at no cost.

    Examples:
        >>> K = [[6.0, 0, 3.5], [0, 6.0, 3.5], [0, 0, 1]]  # 8x8 pixels, a wide field of view
        >>> check_inversion(PinholeCamera(8, 8, K, distortion=[0.2, 0, 0, 0]))  # pincushion: invertible
        >>> try:
        ...     check_inversion(PinholeCamera(8, 8, K, distortion=[-0.3, 0, 0, 0]))  # barrel beyond its range
        ... except CaptureError as e:
        ...     print(str(e).split(":")[0])
        camera.distortion
    """
    if not isinstance(camera, PinholeCamera) or not camera._distorted:
        return
    H, W = camera.height, camera.width
    step = int(step) if step is not None else max(1, min(H, W) // 64)
    rows = sorted(set(range(0, H, step)) | {H - 1})
    cols = sorted(set(range(0, W, step)) | {W - 1})
    v, u = torch.meshgrid(torch.tensor(rows, dtype=torch.float64), torch.tensor(cols, dtype=torch.float64),
                          indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2)
    if mask is not None:
        m = torch.as_tensor(mask)[rows][:, cols].reshape(-1).bool()
        uv = uv[m]
    if uv.shape[0] == 0:
        return
    o, d = camera.pixel_to_ray(uv)
    err = (camera.project(o + d) - uv).norm(dim=-1)
    err = torch.where(torch.isfinite(err), err, torch.full_like(err, math.inf))
    bad = err > ROUND_TRIP_TOL_PX
    if bool(bad.any()):
        worst = int(err.argmax())
        u0, v0 = (int(x) for x in uv[worst].tolist())
        raise CaptureError(
            f"the lens distortion cannot be inverted at {int(bad.sum())} of {uv.shape[0]} sampled "
            f"{'object ' if mask is not None else ''}pixels (pixel -> ray -> pixel off by up to {float(err.max()):.3g} "
            f"px, at (u, v) = ({u0}, {v0})): the coefficients do not describe the lens out to there; calibrate "
            "over the whole frame, or give a mask that leaves those pixels out", file=file, field="camera.distortion")


def camera_axis(camera: Camera) -> torch.Tensor:
    """View direction of the optical axis ``(3,)`` float64: orthographic ``view``, pinhole ``-R^T [0, 0, 1]``.

    This is the axis of the capture spec's coverage cone (``coverage_deg``).

    Examples:
        >>> camera_axis(OrthographicCamera(8, 8, view=(0.0, 0.0, 2.0))).tolist()  # toward the camera, unit
        [0.0, 0.0, 1.0]
    """
    if isinstance(camera, OrthographicCamera):
        return camera.view.clone()
    if isinstance(camera, PinholeCamera):
        return -camera.R[2].clone()
    raise ShapeError(f"camera_axis: expected an OrthographicCamera or PinholeCamera, got {type(camera).__name__}")


_KEYS = {
    "orthographic": {"model", "width", "height", "view", "up", "pixel_size"},
    "pinhole": {"model", "width", "height", "K", "distortion", "R", "t"},
}


def camera_from_dict(d: Mapping[str, Any], *, file: str | None = None) -> Camera:
    """Parse a capture.json ``camera`` block (capture spec) into a camera module.

    Orthographic: ``width``, ``height``, ``view``, ``up`` (+ documented extension ``pixel_size``).
    Pinhole: ``width``, ``height``, ``K``, optional ``distortion``, ``R``, ``t`` (defaults identity and zero,
    i.e. the camera frame is the stage frame).  Unknown fields are ignored and listed in the returned
    camera's ``ignored_fields`` (the capture spec makes only unknown fields of an image entry an error;
    callers report them as warnings, since they may be typos).

    Raises:
        CaptureError: naming ``file`` and the field (``camera.K`` ...) and what was expected.

    Examples:
        >>> block = {'model': 'orthographic', 'width': 4, 'height': 3, 'view': [0, 0, 1], 'up': [0, 1, 0]}
        >>> cam = camera_from_dict(block)
        >>> type(cam).__name__, cam.width, cam.height
        ('OrthographicCamera', 4, 3)
    """
    if not isinstance(d, Mapping):
        raise CaptureError(f"expected an object, got {type(d).__name__}", file=file, field="camera")
    model = d.get("model")
    if model not in _KEYS:
        raise CaptureError(f"model must be 'orthographic' or 'pinhole', got {model!r}", file=file, field="camera.model")
    unknown = sorted(set(d) - _KEYS[model])
    for key in ("width", "height") + (("view", "up") if model == "orthographic" else ("K",)):
        if key not in d:
            raise CaptureError(f"missing required field for a {model} camera", file=file, field=f"camera.{key}")
    try:
        if model == "orthographic":
            cam = OrthographicCamera(d["width"], d["height"], d["view"], d["up"], pixel_size=d.get("pixel_size"))
        else:
            cam = PinholeCamera(d["width"], d["height"], d["K"], distortion=d.get("distortion"), R=d.get("R"),
                                t=d.get("t"))
        cam.ignored_fields = tuple(unknown)
        return cam
    except CaptureError as err:
        if file is None:
            raise
        raise CaptureError(str(err).split(": ", 1)[1] if err.field else str(err), file=file, field=err.field) from None
