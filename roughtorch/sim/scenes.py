"""Scene geometry for the simulator: per-pixel normals, tangents, view vectors and the object mask.

Conventions: stage frame right-handed, directions point away from the surface (toward the camera for the
view vector ``v``); images are ``(1, C, H, W)``; the camera is a :mod:`roughtorch.calib.camera` module
(orthographic or pinhole), whose ``rays()`` give the per-pixel rays and ``forward()`` the view vectors.

* :func:`sphere_scene`: the unit sphere at the stage origin, intersected with the camera rays (the
  orthographic default makes the sphere fill the image).  Tangents follow the lines of latitude about the
  stage axis ``tangent_axis`` (default ``+y``: ``t = normalize(axis x n)``), then are rotated by the tangent
  angle about the normal.
* :func:`plane_scene`: the plane through the origin with normal ``normal`` (default ``+z``), tangent
  ``tangent`` projected into the plane.
* :func:`maps_scene`: arbitrary per-pixel normal and tangent maps (re-orthonormalised).

Pixels whose ``n . v`` is below ``min_cos_view`` are masked out (grazing views make every model singular).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..calib.camera import Camera, OrthographicCamera
from ..errors import RoughtorchError, ShapeError

__all__ = ["Scene", "sphere_scene", "plane_scene", "maps_scene", "rotate_tangent"]


@dataclass
class Scene:
    """Per-pixel geometry, float64.

    Attributes:
        normal: ``(1, 3, H, W)`` unit normals (zero outside the mask).
        tangent: ``(1, 3, H, W)`` unit tangents orthogonal to the normal (zero outside the mask).
        view: ``(1, 3, H, W)`` unit view vectors (toward the camera).
        mask: ``(1, 1, H, W)`` bool, the object.
        camera: the camera module (its ``to_dict()`` is the capture's camera block).
        kind: ``"sphere"``, ``"plane"`` or ``"maps"``.

    Examples:
        >>> s = plane_scene(4)
        >>> (s.height, s.width), s.kind, s.with_tangent_angle(math.pi / 2).tangent[0, :, 0, 0].round().tolist()
        ((4, 4), 'plane', [0.0, 1.0, 0.0])
    """

    normal: torch.Tensor
    tangent: torch.Tensor
    view: torch.Tensor
    mask: torch.Tensor
    camera: Camera
    kind: str = "maps"

    @property
    def height(self) -> int:
        return int(self.normal.shape[-2])

    @property
    def width(self) -> int:
        return int(self.normal.shape[-1])

    def with_tangent_angle(self, angle: float | torch.Tensor) -> "Scene":
        """A copy with tangents rotated by ``angle`` (radians, scalar or ``(H, W)``/``(1, 1, H, W)``) about n."""
        t = rotate_tangent(self.normal, self.tangent, angle) * self.mask
        return Scene(self.normal, t, self.view, self.mask, self.camera, self.kind)


def _normalize(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=dim, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)


def rotate_tangent(normal: torch.Tensor, tangent: torch.Tensor, angle: float | torch.Tensor) -> torch.Tensor:
    """``cos(a) t + sin(a) (n x t)`` for ``(1, 3, H, W)`` normals and tangents; ``angle`` in radians.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1)
        >>> t = torch.tensor([1.0, 0.0, 0.0]).reshape(1, 3, 1, 1)
        >>> [round(v, 6) + 0.0 for v in rotate_tangent(n, t, math.pi / 2).flatten().tolist()]  # x -> y about z
        [0.0, 1.0, 0.0]
    """
    a = torch.as_tensor(angle, dtype=normal.dtype, device=normal.device)
    if a.dim() == 2:
        a = a[None, None]
    if a.dim() not in (0, 4):
        raise ShapeError(f"tangent angle: expected a scalar, (H, W) or (1, 1, H, W), got {tuple(a.shape)}")
    b = torch.linalg.cross(normal, tangent, dim=1)
    return torch.cos(a) * tangent + torch.sin(a) * b


def _default_camera(size: int, view_angle: float) -> OrthographicCamera:
    view = (math.sin(view_angle), 0.0, math.cos(view_angle))
    return OrthographicCamera(size, size, view=view, up=(0.0, 1.0, 0.0))


def _finish(normal, tangent, view, mask, camera, kind, min_cos_view) -> Scene:
    cos_v = (normal * view).sum(1, keepdim=True)
    t = tangent - (tangent * normal).sum(1, keepdim=True) * normal
    tn = torch.linalg.vector_norm(t, dim=1, keepdim=True)
    mask = mask & (cos_v >= min_cos_view) & (tn > 1e-6)
    m = mask.to(normal.dtype)
    return Scene(normal * m, _normalize(t) * m, view, mask, camera, kind)


def _check_min_cos(min_cos_view: float) -> None:
    if not (0.0 < min_cos_view < 1.0):
        raise RoughtorchError(f"min_cos_view: expected a number in (0, 1), got {min_cos_view!r}")


def sphere_scene(
    size: int = 256,
    camera: Camera | None = None,
    view_angle: float = 0.0,
    radius: float = 1.0,
    tangent_axis: Sequence[float] = (0.0, 1.0, 0.0),
    min_cos_view: float = 0.05,
) -> Scene:
    """A sphere of ``radius`` at the stage origin seen by ``camera``.

    Args:
        size: image size when ``camera`` is None (orthographic ``size x size``, view
            ``(sin a, 0, cos a)`` with ``a = view_angle`` radians, up ``+y``, the unit sphere fills the image).
        camera: any capture-spec camera; rays that miss the sphere are masked.
        radius: sphere radius in stage units.
        tangent_axis: axis of the latitude lines that the tangents follow (stage frame).
        min_cos_view: pixels with ``n . v`` below this are masked.

    Returns:
        :class:`Scene` (float64).

    Examples:
        >>> s = sphere_scene(8)  # orthographic 8x8, the unit sphere fills the image
        >>> int(s.mask.sum()), [round(v, 4) for v in s.normal[0, :, 4, 4].tolist()]  # pixel centre (4.5, 3.5)
        (52, [0.125, -0.125, 0.9843])
    """
    _check_min_cos(min_cos_view)
    if camera is None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise RoughtorchError(f"sphere size: expected a positive integer, got {size!r}")
        camera = _default_camera(size, view_angle)
    if not (radius > 0 and math.isfinite(radius)):
        raise RoughtorchError(f"sphere radius: expected a positive number, got {radius!r}")
    o, d = camera.rays(torch.float64)
    view = camera(torch.float64)
    od = (o * d).sum(1, keepdim=True)
    disc = od * od - (o * o).sum(1, keepdim=True) + radius * radius
    hit = disc > 0
    tpar = -od - torch.sqrt(disc.clamp_min(0.0))
    p = o + tpar * d
    normal = _normalize(p) * hit
    axis = torch.as_tensor(tangent_axis, dtype=torch.float64).reshape(1, 3, 1, 1)
    tangent = torch.linalg.cross(axis.expand_as(normal), normal, dim=1)
    return _finish(normal, tangent, view, hit, camera, "sphere", min_cos_view)


def plane_scene(
    size: int = 256,
    camera: Camera | None = None,
    view_angle: float = 0.0,
    normal: Sequence[float] = (0.0, 0.0, 1.0),
    tangent: Sequence[float] = (1.0, 0.0, 0.0),
    min_cos_view: float = 0.05,
) -> Scene:
    """A flat surface filling the image: constant ``normal`` and ``tangent`` (projected into the plane).

    Examples:
        >>> s = plane_scene(4, view_angle=math.radians(30.0))
        >>> bool(s.mask.all()), [round(v, 4) for v in s.view[0, :, 0, 0].tolist()]  # view (sin 30, 0, cos 30)
        (True, [0.5, 0.0, 0.866])
    """
    _check_min_cos(min_cos_view)
    if camera is None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise RoughtorchError(f"plane size: expected a positive integer, got {size!r}")
        camera = _default_camera(size, view_angle)
    view = camera(torch.float64)
    n = _normalize(torch.as_tensor(normal, dtype=torch.float64).reshape(1, 3, 1, 1), 1).expand_as(view).clone()
    t = torch.as_tensor(tangent, dtype=torch.float64).reshape(1, 3, 1, 1).expand_as(view).clone()
    mask = torch.ones_like(view[:, :1], dtype=torch.bool)
    return _finish(n, t, view, mask, camera, "plane", min_cos_view)


def maps_scene(
    normal: torch.Tensor,
    tangent: torch.Tensor,
    camera: Camera,
    mask: torch.Tensor | None = None,
    min_cos_view: float = 0.05,
) -> Scene:
    """A scene from per-pixel maps ``normal``, ``tangent`` ``(1, 3, H, W)`` and optional ``mask (1, 1, H, W)``.

    Examples:
        >>> from roughtorch.calib.camera import OrthographicCamera
        >>> normal, tangent = torch.zeros(1, 3, 2, 2), torch.zeros(1, 3, 2, 2)
        >>> normal[:, 2], tangent[:, 0] = 1.0, 1.0
        >>> s = maps_scene(normal, tangent, OrthographicCamera(2, 2))
        >>> int(s.mask.sum()), s.kind, s.normal.dtype
        (4, 'maps', torch.float64)
    """
    _check_min_cos(min_cos_view)
    for name, x in (("normal", normal), ("tangent", tangent)):
        if not isinstance(x, torch.Tensor) or x.dim() != 4 or x.shape[:2] != (1, 3):
            raise ShapeError(f"{name} map: expected (1, 3, H, W), got {getattr(x, 'shape', type(x))}")
    H, W = normal.shape[-2:]
    if tangent.shape[-2:] != (H, W) or (camera.height, camera.width) != (H, W):
        raise ShapeError(f"normal/tangent maps and camera must have the same size, got {tuple(normal.shape)}, "
                         f"{tuple(tangent.shape)} and camera {camera.height}x{camera.width}")
    n64 = normal.to(torch.float64)
    nn_ = torch.linalg.vector_norm(n64, dim=1, keepdim=True)
    m = nn_ > 1e-6
    if mask is not None:
        if mask.shape != (1, 1, H, W):
            raise ShapeError(f"mask: expected (1, 1, {H}, {W}), got {tuple(mask.shape)}")
        m = m & mask.to(torch.bool)
    view = camera(torch.float64)
    return _finish(_normalize(n64) * m, tangent.to(torch.float64), view, m, camera, "maps", min_cos_view)
