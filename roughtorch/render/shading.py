"""Radiance of a pixel from its maps (Ma et al. 2007 hybrid normals; Ghosh et al. 2009 §6 renderings)::

    L_c = sum_l E_lc [ rho_dc / pi * max(0, n_dc . l) + rho_sc * f_s(l, v; n_s, t, params) * max(0, n_s . l) ]

for explicit incident directions (:func:`shade`) and, for a distant environment ``L(w)``, the specular term
``rho_s int L(w) f_s(w, v) max(0, n_s . w) dw`` by a per-pixel quadrature centred on the mirror direction
(:func:`mirror_quadrature`, :func:`specular_integral`).  ``f_s`` is any specular model of
:mod:`roughtorch.brdf` (``f_r`` without the cosine); ``rho_s`` the model's scale
(:func:`~roughtorch.render.inputs.specular_scale_from_maps`).

Mirror-centred quadrature (the idea of the simulator's rule, written out here): polar coordinates
``(rho, phi)`` around ``c = 2 (n_s . v) n_s - v``; the visible hemisphere is exactly
``rho < pi/2 + atan2(n_s . d(phi), n_s . c)``; radially ``rho = s (exp(lambda x) - 1)``,
``x = 1 - (1 - u)^2`` with Gauss-Legendre ``u`` (nodes ~``s`` apart at the peak, graded to the horizon);
trapezoid in ``phi``.  ``s`` is the lobe scale from the model parameters.

References:
    * W.-C. Ma et al. "Rapid Acquisition of Specular and Diffuse Normal Maps from Polarized Spherical
      Gradient Illumination". EGSR 2007.
    * A. Ghosh et al. "Estimating Specular Roughness and Anisotropy from Second Order Spherical Gradient
      Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §6.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007 (Phong exponent <-> Beckmann roughness).
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from ..sim.quadrature import gauss_legendre01
from ..statistics import branchless_onb, safe_normalize
from .inputs import shading_inputs

__all__ = ["shade", "mirror_quadrature", "specular_integral"]


def _specular_brdf(model: str, wi, wo, n, t, params, options) -> torch.Tensor:
    """``f_s`` for directions ``wi (B, K, H, W, 3)``; params ``(B, 1, H, W)`` broadcast over K."""
    from ..brdf import evaluate

    if t is None:
        # an arbitrary tangent orthogonal to n (isotropic use), branch-free
        t, _ = branchless_onb(n)
    return evaluate(model, wi, wo[:, None], n[:, None], t[:, None], **{k: v[:, 0][:, None] for k, v in params.items()}, **options)


def shade(
    maps: Mapping[str, torch.Tensor],
    view: torch.Tensor,
    wi: torch.Tensor,
    irradiance: torch.Tensor,
    model: str = "ward",
    options: Mapping | None = None,
) -> torch.Tensor:
    """Radiance for explicit per-pixel incident directions (module docstring equation).

    Args:
        maps: ``diffuse_albedo (B, C, H, W)``, ``diffuse_normal (B, 3, H, W)`` or ``diffuse_normals
            (B, 3C, H, W)`` (Ma et al. hybrid normals), ``specular_albedo (B, C|1, H, W)``,
            ``specular_normal (B, 3, H, W)``, optional ``tangent (B, 3, H, W)``, and the model parameters
            (``brdf_<model>`` or one map per parameter, see :func:`model_params_from_maps`).
        view: ``(B|1, 3, H, W)`` unit vectors toward the camera.
        wi: ``(B, L, H, W, 3)`` unit directions toward the lights.
        irradiance: ``(B, L, C|1, H, W)`` irradiance at normal incidence.
    Returns:
        ``(B, C, H, W)`` linear radiance.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps()  # one pixel facing the camera, rho_d 0.5, no specular
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> wi = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64).reshape(1, 1, 1, 1, 3)  # one light, 36.9 deg off
        >>> img = shade(maps, n, wi, torch.ones(1, 1, 1, 1, 1, dtype=torch.float64))
        >>> [round(v, 6) for v in img.flatten().tolist()]  # rho_d / pi * cos
        [0.127324, 0.127324, 0.127324]
    """
    rho_d, rho_s, nd, ns, t, v, params = shading_inputs(maps, view, model)
    opts = dict(options or {})
    # diffuse: (B, L, C, H, W)
    cos_d = (wi[:, :, None] * nd[:, None]).sum(-1).clamp_min(0.0)
    diff = (rho_d[:, None] / math.pi) * cos_d
    if model == "lambert":
        spec = torch.zeros_like(diff)
    else:
        f = _specular_brdf(model, wi, v, ns, t, params, opts)  # (B, L, H, W)
        cos_s = (wi * ns[:, None]).sum(-1).clamp_min(0.0)
        spec = rho_s[:, None] * (f * cos_s)[:, :, None]
    return (irradiance * (diff + spec)).sum(1)


def _lobe_scale(model: str, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """A per-pixel angular lobe width ``s`` (radians) for the quadrature, ``(B, 1, H, W)``."""
    vals = list(params.values())
    if model in ("blinn_phong", "ashikhmin_shirley"):
        # exponent n <-> Beckmann alpha = sqrt(2 / (n + 2)) (Walter et al. 2007)
        alphas = [torch.sqrt(2.0 / (v.detach().clamp_min(0.0) + 2.0)) for v in vals]
    elif vals:
        alphas = [v.detach().abs() for v in vals[:2]]
    else:
        return torch.ones(())
    a = alphas[0]
    for b in alphas[1:]:
        a = torch.minimum(a, b)
    return a.clamp(0.005, 1.0)


def mirror_quadrature(
    normal: torch.Tensor, view: torch.Tensor, scale: torch.Tensor, n_radial: int = 24, n_azimuth: int = 32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes and weights over the hemisphere ``n . w > 0``, concentrated at the mirror direction.

    Args:
        normal, view: ``(B, H, W, 3)`` unit vectors; scale: ``(B, H, W)`` lobe width (radians, > 0).
    Returns:
        ``w (B, K, H, W, 3)`` directions and ``weight (B, K, H, W)`` (steradian), ``K = n_radial * n_azimuth``.

    Examples:
        >>> z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 1, 1, 3)
        >>> w, weight = mirror_quadrature(z, z, torch.full((1, 1, 1), 0.2, dtype=torch.float64))
        >>> tuple(w.shape), round(weight.sum().item() / (2 * math.pi), 9)  # the hemisphere's 2 pi
        ((1, 768, 1, 1, 3), 1.0)
    """
    dt, dev = normal.dtype, normal.device
    c = 2.0 * (normal * view).sum(-1, keepdim=True) * normal - view
    c, _ = safe_normalize(c)
    e1, e2 = branchless_onb(c)
    phi = (torch.arange(n_azimuth, dtype=torch.float64, device=dev) + 0.5) * (2 * math.pi / n_azimuth)
    cp, sp = torch.cos(phi).to(dt), torch.sin(phi).to(dt)
    d = cp[:, None, None, None, None] * e1[None] + sp[:, None, None, None, None] * e2[None]  # (A, B, H, W, 3)
    nc = (normal * c).sum(-1)
    nd = (normal[None] * d).sum(-1)  # (A, B, H, W)
    rho_h = math.pi / 2 + torch.atan2(nd, nc.expand_as(nd))
    gx, gw = gauss_legendre01(n_radial)
    u = torch.tensor(gx, dtype=torch.float64, device=dev).to(dt)
    wu = torch.tensor(gw, dtype=torch.float64, device=dev).to(dt)
    x = 1 - (1 - u) ** 2
    dxdu = 2 * (1 - u)
    s = scale.to(dt)[None, None]  # (1, 1, B, H, W)
    lam = torch.log1p(rho_h.clamp_min(0.0)[None] / s)  # (1, A, B, H, W)
    ex = torch.exp(lam * x[:, None, None, None, None])  # (R, A, B, H, W)
    rho = s * (ex - 1)
    drho = s * lam * ex * dxdu[:, None, None, None, None]
    weight = wu[:, None, None, None, None] * drho * torch.sin(rho) * (2 * math.pi / n_azimuth)
    w = torch.cos(rho)[..., None] * c[None, None] + torch.sin(rho)[..., None] * d[None]
    R, A = n_radial, n_azimuth
    B, H, W = scale.shape
    w = w.reshape(R * A, B, H, W, 3).transpose(0, 1)
    weight = weight.reshape(R * A, B, H, W).transpose(0, 1)
    return w, weight


def specular_integral(maps: Mapping[str, torch.Tensor], view: torch.Tensor, model: str, radiance_fn,
                      n_radial: int = 24, n_azimuth: int = 32, options: Mapping | None = None,
                      lobe_scale: float | torch.Tensor | None = None) -> torch.Tensor:
    """``rho_s int L(w) f_s max(0, n_s . w) dw`` ``(B, C, H, W)`` under a distant environment given as
    ``radiance_fn(w (B, K, H, W, 3)) -> (B, K, C, H, W)``, by :func:`mirror_quadrature`.

    The node placement uses ``lobe_scale`` (radians; default from the detached model parameters, so the
    nodes do not move with the parameters and the gradient is that of the fixed rule).

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps(specular_albedo=1.0)
        >>> def white(w):  # L(w) = 1 everywhere, 3 channels
        ...     return torch.ones(w.shape[0], w.shape[1], 3, *w.shape[2:4], dtype=w.dtype)
        >>> round(specular_integral(maps, maps["specular_normal"], "ward", white)[0, 0].item(), 4)  # Ward's albedo
        0.8949
    """
    rho_d, rho_s, nd, ns, t, v, params = shading_inputs(maps, view, model)
    if model == "lambert":
        return torch.zeros_like(rho_d)
    scale = _lobe_scale(model, params) if lobe_scale is None else torch.as_tensor(lobe_scale)
    scale = scale.to(rho_d)
    scale = (scale[:, 0] if scale.dim() == 4 else scale).expand(ns.shape[:3])
    w, wt = mirror_quadrature(ns, v, scale, n_radial, n_azimuth)
    f = _specular_brdf(model, w, v, ns, t, params, dict(options or {}))
    cos_s = (w * ns[:, None]).sum(-1).clamp_min(0.0)
    L = radiance_fn(w)
    return rho_s * (L * (f * cos_s * wt)[:, :, None]).sum(1)
