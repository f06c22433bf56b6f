"""Anisotropic Ashikhmin-Shirley specular BRDF.

Ashikhmin & Shirley 2000, "An Anisotropic Phong BRDF Model" (JGT 5(2)), eq. 4 (specular term)::

    f_r = sqrt((n_u + 1)(n_v + 1)) / (8 pi)
          * (n.h)^((n_u (h.t)^2 + n_v (h.b)^2) / (1 - (n.h)^2)) / ((h.k) max(n.wi, n.wo)) * F(h.k)

with ``k = wi`` (``h.wi = h.wo``), ``t`` the tangent (u axis), ``b = n x t``, and Schlick Fresnel
``F = F0 + (1 - F0)(1 - h.k)^5`` (as in the paper).  The exponent is evaluated as
``(n_u h_t^2 + n_v h_b^2) / (h_t^2 + h_b^2)`` (``= n_u cos^2 phi_h + n_v sin^2 phi_h``, no cancellation
near ``h = n``).  Only the specular term (eq. 4) is implemented; the paper's coupled diffuse term is not.

Fresnel default ``f0 = None`` -> ``F = 1`` (a perfect reflector, so the lobe alone is measured; the
paper's Fig. 2 setting is ``f0 = 0.1``).  The normalisation gives albedo ~ 1 at normal incidence for
large exponents; the model is not exactly energy conserving.  At ``wo = n``, isotropic, the albedo is
``(n - 1 + 2^((1-n)/2)) / (n + 3)`` in closed form (tested); measured (pinned by ``tests/brdf/test_brdf.py``),
views 0/30/60/85 deg:
n = 10: 0.696/0.688/0.613/0.520; n = 100: 0.961/0.934/0.846/0.583.
Isotropic equivalent of a Beckmann ``alpha``: ``n_u = n_v = 2/alpha^2 - 2`` (Blinn-Phong relation).

=============  =======================  ==========================================
parameter      domain                   notes
=============  =======================  ==========================================
``n_u``        [0, 2e4] (clamped >= 0)  exponent along ``tangent``
``n_v``        [0, 2e4] (clamped >= 0)  exponent along ``n x tangent``
``f0``         [0, 1] or None           Schlick; None -> F = 1
=============  =======================  ==========================================

Range: ``f_r >= 0``, finite (cosines floored at ``finfo.eps``); 0 below the horizon.

References:
    * M. Ashikhmin, P. Shirley. "An Anisotropic Phong BRDF Model". Journal of Graphics Tools 5(2), 2000.
    * C. Schlick. "An Inexpensive BRDF Model for Physically-based Rendering". Computer Graphics Forum 13(3),
      1994.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ._geometry import as_param, broadcast_params, geometry
from .fresnel import schlick

__all__ = ["ashikhmin_shirley", "AshikhminShirley"]


def ashikhmin_shirley(
    wi: torch.Tensor,
    wo: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    n_u: torch.Tensor | float,
    n_v: torch.Tensor | float,
    f0: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """Ashikhmin-Shirley 2000 anisotropic specular BRDF (eq. 4, module docstring), ``sr^-1``.

    Args:
        wi, wo, normal: ``(..., 3)`` unit vectors pointing away from the surface.
        tangent: ``(..., 3)``, direction of ``n_u``.
        n_u, n_v: Phong-like exponents, broadcastable to the leading dims.
        f0: Schlick reflectance at normal incidence, or ``None`` (``F = 1``).

    Returns:
        ``(...)`` BRDF values, 0 below the horizon.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])  # h = n, h.k = 0.8
        >>> round(float(ashikhmin_shirley(wi, wo, n, t, 100.0, 100.0)), 4), round(101 / (8 * math.pi * 0.8 * 0.8), 4)
        (6.2792, 6.2792)
    """
    g = geometry(wi, wo, normal, tangent)
    nu = as_param(n_u, "n_u", g.hz, lo=0.0)
    nv = as_param(n_v, "n_v", g.hz, lo=0.0)
    broadcast_params(g, n_u=nu, n_v=nv)
    hx2, hy2 = g.hx * g.hx, g.hy * g.hy
    e = (nu * hx2 + nv * hy2) / (hx2 + hy2).clamp(min=g.tiny)
    lobe = torch.exp(e * torch.log(g.hz.clamp(max=1.0)))
    norm = torch.sqrt((nu + 1.0) * (nv + 1.0)) / (8.0 * math.pi)
    f = norm * lobe / (g.cos_d * torch.maximum(g.cos_i, g.cos_o))
    if f0 is not None:
        f = f * schlick(g.cos_d, as_param(f0, "f0", g.hz))
    return g.mask(f)


class AshikhminShirley(nn.Module):
    """Module form of :func:`ashikhmin_shirley`.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> bool(AshikhminShirley()(wi, wo, n, t, 10.0, 100.0) == ashikhmin_shirley(wi, wo, n, t, 10.0, 100.0))
        True
    """

    def forward(self, wi, wo, normal, tangent, n_u, n_v, f0=None) -> torch.Tensor:  # noqa: D102
        return ashikhmin_shirley(wi, wo, normal, tangent, n_u, n_v, f0)
