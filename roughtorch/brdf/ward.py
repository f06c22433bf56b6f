"""Anisotropic Ward BRDF in the form of Walter 2005.

Ward 1992, "Measuring and Modeling Anisotropic Reflection" (SIGGRAPH), anisotropic elliptical Gaussian
model, as written with the exact
(unnormalised) halfway vector ``h = wi + wo`` in Walter 2005, "Notes on the Ward BRDF" (Cornell PCG
tech. report PCG-05-06)::

    f_r = F / (4 pi a_u a_v sqrt(cos_i cos_o)) * exp(-((h.t / a_u)^2 + (h.b / a_v)^2) / (h.n)^2)

        = F / (4 pi a_u a_v sqrt(cos_i cos_o)) * exp(-tan^2(theta_h) (cos^2(phi_h)/a_u^2 + sin^2(phi_h)/a_v^2))

with ``t`` the tangent (u axis), ``b = n x t``.  ``rho_s`` of the paper is 1 (scale outside).  The
normalisation makes the lobe integrate to ~1 - 3 alpha^2 at normal incidence; it is not exact, and the
``1/sqrt(cos_i cos_o)`` factor (instead of the microfacet ``1/(cos_i cos_o)``) makes the albedo fall like
~cos(theta_o) toward grazing views.  White-furnace albedo measured by quadrature (pinned by
``tests/brdf/test_brdf.py``), views 0/30/60/85 deg: alpha 0.02: 0.999/0.865/0.500/0.088; 0.1: 0.971/0.842/0.489/0.120;
0.3: 0.794/0.691/0.422/0.234.  It stays below 1 in every tested case.

Fresnel: none by default (``F = 1``, the published model); ``f0`` given -> Schlick ``F(wi.h)``.

=============  =======================  =====================================
parameter      domain                   notes
=============  =======================  =====================================
``alpha_u``    [1e-3, 1] (clamped >=    RMS slope along ``tangent``
               1e-4)
``alpha_v``    [1e-3, 1] (clamped >=    RMS slope along ``n x tangent``
               1e-4)
``f0``         [0, 1] or None           None -> F = 1
=============  =======================  =====================================

Range: ``f_r >= 0``, finite (cosines floored at ``finfo.eps``; see ``_geometry``); 0 below the horizon.

References:
    * G. J. Ward. "Measuring and Modeling Anisotropic Reflection". SIGGRAPH 1992.
    * B. Walter. "Notes on the Ward BRDF". Technical Report PCG-05-06, Cornell University, 2005.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ._geometry import as_param, broadcast_params, geometry
from .fresnel import schlick

__all__ = ["ward", "Ward", "ALPHA_MIN"]

ALPHA_MIN = 1e-4


def ward(
    wi: torch.Tensor,
    wo: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    alpha_u: torch.Tensor | float,
    alpha_v: torch.Tensor | float,
    f0: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """Anisotropic Ward BRDF (Walter 2005 form, module docstring), ``sr^-1``, no cosine factor.

    Args:
        wi, wo, normal: ``(..., 3)`` unit vectors pointing away from the surface.
        tangent: ``(..., 3)``, direction of ``alpha_u`` (orthogonalised against ``normal``).
        alpha_u, alpha_v: roughness (RMS slope) tensors broadcastable to the leading dims.
        f0: optional Schlick reflectance at normal incidence; ``None`` -> ``F = 1``.

    Returns:
        ``(...)`` BRDF values, 0 where ``n.wi <= 0`` or ``n.wo <= 0``.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])  # mirror pair: h = n
        >>> round(float(ward(wi, wo, n, t, 0.2, 0.2)), 4)  # 1 / (4 pi a_u a_v sqrt(cos_i cos_o))
        2.4868
        >>> round(1 / (4 * math.pi * 0.2 * 0.2 * 0.8), 4)
        2.4868
    """
    g = geometry(wi, wo, normal, tangent)
    au = as_param(alpha_u, "alpha_u", g.hz, lo=ALPHA_MIN)
    av = as_param(alpha_v, "alpha_v", g.hz, lo=ALPHA_MIN)
    broadcast_params(g, alpha_u=au, alpha_v=av)
    ex = ((g.hx / au) ** 2 + (g.hy / av) ** 2) / (g.hz * g.hz)
    f = torch.exp(-ex) / (4.0 * math.pi * au * av * torch.sqrt(g.cos_i * g.cos_o))
    if f0 is not None:
        f = f * schlick(g.cos_d, as_param(f0, "f0", g.hz))
    return g.mask(f)


class Ward(nn.Module):
    """Module form of :func:`ward`.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> bool(Ward()(wi, wo, n, t, 0.2, 0.3) == ward(wi, wo, n, t, 0.2, 0.3))
        True
    """

    def forward(self, wi, wo, normal, tangent, alpha_u, alpha_v, f0=None) -> torch.Tensor:  # noqa: D102
        return ward(wi, wo, normal, tangent, alpha_u, alpha_v, f0)
