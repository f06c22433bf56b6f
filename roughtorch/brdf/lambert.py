"""Lambertian (ideal diffuse) BRDF.

Lambert 1760, *Photometria*; any rendering text, e.g. Pharr, Jakob & Humphreys, PBRT 4th ed. §9.2::

    f_r(wi, wo) = 1 / pi    if n.wi > 0 and n.wo > 0, else 0      [sr^-1]

Directional albedo ``int f_r cos(theta_i) dw_i = 1`` exactly for every ``wo``; scale by the diffuse albedo
``rho`` outside.  No parameters.

==============  =========================  ==========
input           domain                     range
==============  =========================  ==========
``wi, wo, n``   unit ``(..., 3)``          f in {0, 1/pi}
==============  =========================  ==========

References:
    * J. H. Lambert. *Photometria*, 1760.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ._geometry import geometry

__all__ = ["lambert", "Lambert"]


def lambert(
    wi: torch.Tensor, wo: torch.Tensor, normal: torch.Tensor, tangent: torch.Tensor | None = None
) -> torch.Tensor:
    """Lambertian BRDF ``1/pi`` above the surface, 0 below; shape = broadcast leading dims.

    ``tangent`` is accepted (and may be ``None``) for a uniform model signature; it does not change the value.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([0.0, 0.0, 1.0])
        >>> round(float(lambert(wi, wo, n, None)), 6), round(1 / math.pi, 6)
        (0.31831, 0.31831)
        >>> float(lambert(-wi, wo, n, None))  # below the horizon
        0.0
    """
    g = geometry(wi, wo, normal, tangent)
    # 0 * cos keeps the result attached to the inputs' autograd graph (gradient exactly 0).
    return g.mask(torch.full_like(g.cos_i, 1.0 / math.pi) + 0.0 * (g.cos_i + g.cos_o))


class Lambert(nn.Module):
    """Module form of :func:`lambert`.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0])
        >>> round(float(Lambert()(n, n, n, None)), 6)
        0.31831
    """

    def forward(
        self, wi: torch.Tensor, wo: torch.Tensor, normal: torch.Tensor, tangent: torch.Tensor | None = None
    ) -> torch.Tensor:
        return lambert(wi, wo, normal, tangent)
