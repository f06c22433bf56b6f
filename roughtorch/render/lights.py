"""Rendering under point and directional lights.

``E_l`` is the irradiance of light ``l`` at normal incidence: a directional light's intensity, or a point
light's intensity divided by the squared distance (inverse-square falloff); the radiance is
:func:`roughtorch.render.shading.shade`'s sum over the lights.

References:
    * M. Pharr, W. Jakob, G. Humphreys. *Physically Based Rendering*, 4th ed., §12.1 (point and distant lights).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from ..errors import RoughtorchError, ShapeError
from ..statistics import safe_normalize
from .inputs import check_image
from .shading import shade

__all__ = ["Lights", "directional_lights", "point_lights", "render_lights"]


@dataclass
class Lights:
    """A set of ``L`` lights.

    Attributes:
        kind: ``"directional"`` or ``"point"``.
        vectors: ``(L, 3)`` directions toward the lights (directional) or positions (point), stage frame.
        intensity: ``(L, C)`` or ``(L, 1)``: irradiance at normal incidence (directional) or radiant
            intensity (point; irradiance = intensity / distance^2).

    Examples:
        >>> lights = Lights("directional", torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[1.0]]))
        >>> lights.kind, tuple(lights.vectors.shape), tuple(lights.intensity.shape)
        ('directional', (1, 3), (1, 1))
    """

    kind: str
    vectors: torch.Tensor
    intensity: torch.Tensor

    def __post_init__(self) -> None:
        if self.kind not in ("directional", "point"):
            raise RoughtorchError(f"Lights.kind: expected 'directional' or 'point', got {self.kind!r}")
        v = torch.as_tensor(self.vectors)
        if v.dim() == 1:
            v = v[None]
        if v.dim() != 2 or v.shape[-1] != 3:
            raise ShapeError(f"lights: expected (L, 3) vectors, got {tuple(v.shape)}")
        i = torch.as_tensor(self.intensity)
        if i.dim() == 0:
            i = i.reshape(1, 1).expand(v.shape[0], 1)
        elif i.dim() == 1:
            i = i[:, None] if i.shape[0] == v.shape[0] else i[None].expand(v.shape[0], -1)
        if i.dim() != 2 or i.shape[0] != v.shape[0]:
            raise ShapeError(f"lights: expected intensity (L, C) or (L, 1) for {v.shape[0]} lights, got {tuple(i.shape)}")
        self.vectors, self.intensity = v, i

    def incident(self, points: torch.Tensor | None, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Directions toward the lights ``(B, L, H, W, 3)`` and irradiance ``(B, L, Ci, H, W)``.

        Args:
            points: ``(B, 3, H, W)`` surface positions (required for point lights).
            like: a ``(B, *, H, W)`` tensor giving batch size, size, dtype and device.
        """
        B, _, H, W = like.shape
        vec = self.vectors.to(like)
        inten = self.intensity.to(like)
        if self.kind == "directional":
            d, _ = safe_normalize(vec)
            wi = d[None, :, None, None, :].expand(B, -1, H, W, 3)
            E = inten[None, :, :, None, None].expand(B, -1, -1, H, W)
            return wi, E
        if points is None:
            raise ShapeError("point lights: expected surface positions points (B, 3, H, W), got None")
        if points.dim() != 4 or points.shape[1] != 3 or points.shape[2:] != (H, W):
            raise ShapeError(f"points: expected (B, 3, {H}, {W}), got {tuple(points.shape)}")
        p = points.to(like).permute(0, 2, 3, 1)[:, None]  # (B, 1, H, W, 3)
        delta = vec[None, :, None, None, :] - p
        wi, dist = safe_normalize(delta)
        tiny = torch.finfo(like.dtype).tiny
        inv_d2 = 1.0 / (dist * dist).clamp_min(tiny)  # (B, L, H, W)
        E = inten[None, :, :, None, None] * inv_d2[:, :, None]
        return wi.expand(B, -1, H, W, 3), E.expand(B, -1, -1, H, W)


def directional_lights(directions, intensity=1.0) -> Lights:
    """Directional lights: ``directions`` ``(L, 3)`` toward the lights, irradiance ``(L, C)``/``(L,)``/scalar.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps()  # one pixel facing the camera, rho_d 0.5, no specular
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> [round(v, 6) for v in render_lights(maps, n, directional_lights([[0.0, 0.0, 1.0]])).flatten().tolist()]
        [0.159155, 0.159155, 0.159155]
    """
    d = torch.as_tensor(directions, dtype=torch.float64)
    return Lights("directional", d, torch.as_tensor(intensity, dtype=torch.float64))


def point_lights(positions, intensity=1.0) -> Lights:
    """Point lights at ``positions`` ``(L, 3)`` (stage units), radiant intensity ``(L, C)``/``(L,)``/scalar.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps()  # one pixel facing the camera, rho_d 0.5, no specular
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> lights = point_lights([[0.0, 0.0, 2.0]], 4.0)  # irradiance 4 / 2^2 = 1 at the origin
        >>> img = render_lights(maps, n, lights, points=torch.zeros_like(n))
        >>> [round(v, 6) for v in img.flatten().tolist()]  # rho_d / pi
        [0.159155, 0.159155, 0.159155]
    """
    p = torch.as_tensor(positions, dtype=torch.float64)
    return Lights("point", p, torch.as_tensor(intensity, dtype=torch.float64))


def render_lights(
    maps: Mapping[str, torch.Tensor],
    view: torch.Tensor,
    lights: Lights,
    model: str = "ward",
    points: torch.Tensor | None = None,
    options: Mapping | None = None,
) -> torch.Tensor:
    """Render under directional or point lights; ``points (B, 3, H, W)`` surface positions for point lights.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps(specular_albedo=1.0)  # one pixel facing the camera, rho_d 0.5
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> img = render_lights(maps, n, directional_lights([[0.0, 0.0, 1.0]], [[1.0, 1.0, 1.0]]), "ward")
        >>> round(img[0, 0].item(), 4)  # rho_d / pi + Ward's peak 1 / (4 pi alpha^2) at normal incidence
        2.1486
    """
    like = maps["diffuse_albedo"]
    check_image(like, "diffuse_albedo")
    wi, E = lights.incident(points, like)
    return shade(maps, view, wi, E, model, options)
