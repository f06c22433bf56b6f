"""Normalised (modified) Blinn-Phong BRDF.

Blinn 1977, "Models of Light Reflection for Computer Synthesized Pictures"; energy normalisation of the
half-vector lobe as in Akenine-Moeller, Haines & Hoffman, *Real-Time Rendering* 3rd ed. §7.6, and
Giesen 2009, "Derivation of Phong and Blinn-Phong BRDF normalization factors"::

    f_r(wi, wo) = K(n) (h.n)^n,      h = (wi + wo) / |wi + wo|,  n = exponent

``normalization`` selects ``K(n)``:

* ``"n+8"`` (default): ``K = (n + 8) / (8 pi)``.  Chosen because the contract asks for albedo ~ 1 at
  normal incidence: its albedo at ``wo = n`` is ``(n + 8)(n + 2^(-n/2)) / ((n + 2)(n + 4))``, exactly 1 at
  ``n = 0`` (Lambert) and ``n -> inf``, at most 1.0752 (at n ~ 8.8) in between.  The other common choice
  ``(n + 2)/(8 pi)`` (``"n+2"``; microfacet ``D = (n+2)/(2 pi) cos^n`` with the implicit ``G = cos_i cos_o``)
  gives only ``(n + 2^(-n/2))/(n + 4)`` (0.25 at n = 0, 0.72 at n = 10).
* ``"exact"``: ``K = (n + 2)(n + 4) / (8 pi (n + 2^(-n/2)))``, albedo exactly 1 at normal incidence
  (Giesen 2009; the closed form above inverted).

Measured albedo (K = (n+8)/(8 pi); pinned by ``tests/brdf/test_brdf.py``), views 0/30/60/85 deg:
n = 10: 1.075/0.865/0.430/0.145;
n = 100: 1.018/0.769/0.270/0.025 (the lobe is cut by the horizon and narrows toward grazing views).
No Fresnel term (scale outside).  Isotropic only; a Beckmann roughness ``alpha`` corresponds to
``n = 2/alpha^2 - 2`` (Walter 2007).

=============  ======================  ===========================================
parameter      domain                  notes
=============  ======================  ===========================================
``exponent``   [0, 2e4] (clamped >= 0)  sharper for larger n; alpha = 0.01 <-> n ~ 2e4
=============  ======================  ===========================================

Range: ``0 <= f_r <= K(n)``; 0 below the horizon.

References:
    * J. F. Blinn. "Models of Light Reflection for Computer Synthesized Pictures". SIGGRAPH 1977.
    * F. Giesen. "Derivation of Phong and Blinn-Phong BRDF normalization factors", 2009.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .._checks import validate_choice
from ._geometry import as_param, broadcast_params, geometry

__all__ = ["blinn_phong", "BlinnPhong", "NORMALIZATIONS"]

NORMALIZATIONS = ("n+8", "n+2", "exact")


def _k(n: torch.Tensor, normalization: str) -> torch.Tensor:
    validate_choice(normalization, NORMALIZATIONS, "normalization")
    if normalization == "n+8":
        return (n + 8.0) / (8.0 * math.pi)
    if normalization == "n+2":
        return (n + 2.0) / (8.0 * math.pi)
    return (n + 2.0) * (n + 4.0) / (8.0 * math.pi * (n + torch.exp2(-0.5 * n)))  # "exact"


def blinn_phong(
    wi: torch.Tensor,
    wo: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor | None,
    exponent: torch.Tensor | float,
    *,
    normalization: str = "n+8",
) -> torch.Tensor:
    """Normalised Blinn-Phong BRDF ``K(n) (h.n)^n`` (module docstring), ``sr^-1``, no cosine factor.

    Args:
        wi, wo, normal: ``(..., 3)`` unit vectors pointing away from the surface.
        tangent: accepted for the uniform signature (may be ``None``); the model is isotropic.
        exponent: Blinn-Phong exponent ``n >= 0``, broadcastable to the leading dims.
        normalization: ``"n+8"`` (default), ``"n+2"`` or ``"exact"``.

    Raises:
        RoughtorchError: unknown ``normalization``.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])  # h = n: f = K(n)
        >>> round(float(blinn_phong(wi, wo, n, None, 100.0)), 4), round(108 / (8 * math.pi), 4)
        (4.2972, 4.2972)
    """
    validate_choice(normalization, NORMALIZATIONS, "normalization")
    g = geometry(wi, wo, normal, tangent)
    n = as_param(exponent, "exponent", g.hz, lo=0.0)
    broadcast_params(g, exponent=n)
    f = _k(n, normalization) * torch.exp(n * torch.log(g.hz.clamp(max=1.0)))
    return g.mask(f)


class BlinnPhong(nn.Module):
    """Module form of :func:`blinn_phong`; ``normalization`` is fixed at construction.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> f = blinn_phong(wi, wo, n, None, 50.0, normalization='exact')
        >>> bool(BlinnPhong('exact')(wi, wo, n, None, 50.0) == f)
        True
    """

    def __init__(self, normalization: str = "n+8") -> None:
        super().__init__()
        validate_choice(normalization, NORMALIZATIONS, "normalization")
        self.normalization = normalization

    def forward(self, wi, wo, normal, tangent, exponent) -> torch.Tensor:  # noqa: D102
        return blinn_phong(wi, wo, normal, tangent, exponent, normalization=self.normalization)
