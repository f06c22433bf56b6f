"""Rendering under distant environments: spherical harmonics up to l = 2 and equirectangular maps.

* **SH up to l = 2** (coefficients ``(C, 9)`` of the orthonormal real SH of :func:`roughtorch.patterns.real_sh`).
  Diffuse: ``E(n) = sum_lm A_l L_lm Y_lm(n)`` with ``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_2 = pi / 4`` (exact for
  a band-limited environment).  Specular: the mirror-centred quadrature of :mod:`roughtorch.render.shading`.
* **Equirectangular maps** ``(C, He, We)`` (row 0 = ``+z`` pole, longitude from ``+x`` toward ``+y``): a
  stratified grid of directions (texel centres of an ``n_theta x 2 n_theta`` grid with exact solid-angle
  weights) for the diffuse term; the specular term uses the same mirror-centred quadrature, the environment
  being sampled bilinearly (``grid_sample``) at its nodes.

References:
    * R. Ramamoorthi, P. Hanrahan. "An Efficient Representation for Irradiance Environment Maps".
      SIGGRAPH 2001.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from ..errors import ShapeError
from ..patterns import real_sh
from .inputs import check_image, diffuse_normals
from .shading import specular_integral

__all__ = ["RH_BAND_FACTORS", "sh_irradiance", "render_sh", "sh_diffuse", "equirect_directions", "render_equirect"]


RH_BAND_FACTORS = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0)
"""Ramamoorthi-Hanrahan clamped-cosine SH band factors ``A_l``, l = 0, 1, 2."""


def sh_irradiance(sh: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """Ramamoorthi-Hanrahan irradiance ``E(n) = sum A_l L_lm Y_lm(n)``; sh ``(C, 9)``, normal ``(..., 3)`` -> ``(..., C)``.

    Examples:
        >>> f64 = torch.float64
        >>> sh = torch.zeros(3, 9, dtype=f64)
        >>> sh[:, 0] = 1 / 0.28209479177387814  # L(w) = 1 everywhere (Y_00 = 1 / sqrt(4 pi))
        >>> [round(v, 6) for v in sh_irradiance(sh, torch.tensor([0.0, 0.0, 1.0], dtype=f64)).tolist()]  # pi
        [3.141593, 3.141593, 3.141593]
    """
    A = torch.tensor([RH_BAND_FACTORS[0]] + [RH_BAND_FACTORS[1]] * 3 + [RH_BAND_FACTORS[2]] * 5, dtype=torch.float64)
    return real_sh(normal, 2) @ (sh * A.to(sh)).transpose(0, 1)


def _check_sh(sh: torch.Tensor, C: int, like: torch.Tensor) -> torch.Tensor:
    sh = torch.as_tensor(sh).to(like)
    if sh.dim() == 1:
        sh = sh[None]
    if sh.dim() != 2 or sh.shape[1] > 9 or sh.shape[1] not in (1, 4, 9) or sh.shape[0] not in (1, C):
        raise ShapeError(f"sh: expected (C or 1, 1|4|9) SH coefficients up to l = 2, got {tuple(sh.shape)}")
    return torch.nn.functional.pad(sh, (0, 9 - sh.shape[1]))


def render_sh(maps: Mapping[str, torch.Tensor], view: torch.Tensor, sh: torch.Tensor, model: str = "ward",
              n_radial: int = 24, n_azimuth: int = 32, options: Mapping | None = None,
              lobe_scale: float | torch.Tensor | None = None) -> torch.Tensor:
    """Render under a distant SH environment ``L(w) = sum_lm sh[c, lm] Y_lm(w)`` (l <= 2), ``(B, C, H, W)``.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps()  # one pixel facing the camera, rho_d 0.5, no specular
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> sh = torch.zeros(3, 9, dtype=torch.float64)
        >>> sh[:, 0] = 1 / 0.28209479177387814  # L(w) = 1 everywhere (Y_00 = 1 / sqrt(4 pi))
        >>> round(render_sh(maps, n, sh)[0, 0].item(), 6)  # diffuse only: rho_d
        0.5
        >>> maps["specular_albedo"] = torch.ones_like(maps["specular_albedo"])
        >>> round(render_sh(maps, n, sh)[0, 0].item(), 4)  # plus Ward's directional albedo (alpha 0.2)
        1.3949
    """
    diffuse, coeff = sh_diffuse(maps, sh)

    def radiance(w: torch.Tensor) -> torch.Tensor:
        return (real_sh(w, 2) @ coeff.transpose(0, 1)).permute(0, 1, 4, 2, 3)  # (B, K, C, H, W)

    return diffuse + specular_integral(maps, view, model, radiance, n_radial, n_azimuth, options, lobe_scale)


def _per_channel(E: torch.Tensor) -> torch.Tensor:
    """Irradiance ``(B, Cn, H, W, C)`` of the environment's ``C`` channels at ``Cn`` diffuse normals (one, or
    one per channel) -> ``(B, C, H, W)``: channel ``c`` seen by its own normal."""
    E = E[:, 0] if E.shape[1] == 1 else torch.diagonal(E, dim1=1, dim2=4)
    return E.permute(0, 3, 1, 2)


def sh_diffuse(maps: Mapping[str, torch.Tensor], sh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The diffuse term of :func:`render_sh` ``(B, C, H, W)`` (Ramamoorthi-Hanrahan) and the ``(C, 9)``
    coefficients (``sh`` padded to l = 2 and broadcast to the ``C`` channels).

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> diffuse, coeff = sh_diffuse(example_maps(), torch.tensor([[1 / 0.28209479177387814]]))  # L(w) = 1
        >>> round(diffuse[0, 0].item(), 6), tuple(coeff.shape)  # rho_d
        (0.5, (3, 9))
    """
    rho_d = maps["diffuse_albedo"]
    check_image(rho_d, "diffuse_albedo")
    C = rho_d.shape[1]
    coeff = _check_sh(sh, C, rho_d)
    nd = diffuse_normals(maps, C)  # (B, C|1, H, W, 3)
    coeff = coeff.expand(C, 9)
    E = sh_irradiance(coeff, nd)  # (B, Cn, H, W, C)
    return rho_d / math.pi * _per_channel(E), coeff


def equirect_directions(n_theta: int, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Texel-centre directions of an ``n_theta x 2 n_theta`` equirect grid, exact solid angles, and uv.

    Row ``i`` spans polar angle ``[i, i+1] pi / n_theta`` from ``+z``; column ``j`` longitude
    ``[j, j+1] pi / n_theta`` from ``+x`` toward ``+y``.  Returns ``w (N, 3)``, ``dw (N,)`` (sum = 4 pi),
    ``uv (N, 2)`` in ``grid_sample`` coordinates of the map ([-1, 1], x = longitude, y = polar angle).

    Examples:
        >>> w, dw, uv = equirect_directions(8)  # 8 x 16 texels
        >>> tuple(w.shape), round(dw.sum().item() / (4 * math.pi), 12), tuple(uv.shape)
        ((128, 3), 1.0, (128, 2))
    """
    nt, nphi = n_theta, 2 * n_theta
    i = torch.arange(nt, dtype=torch.float64)
    j = torch.arange(nphi, dtype=torch.float64)
    t0, t1 = i * math.pi / nt, (i + 1) * math.pi / nt
    th = 0.5 * (t0 + t1)
    ph = (j + 0.5) * 2 * math.pi / nphi
    dw_row = (torch.cos(t0) - torch.cos(t1)) * (2 * math.pi / nphi)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    w = torch.stack([torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P), torch.cos(T)], -1).reshape(-1, 3)
    dw = dw_row[:, None].expand(nt, nphi).reshape(-1)
    uv = torch.stack([P / math.pi - 1.0, T / (math.pi / 2) - 1.0], -1).reshape(-1, 2)
    return w.to(dtype=dtype, device=device), dw.to(dtype=dtype, device=device), uv.to(dtype=dtype, device=device)


def _sample_equirect(env: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of ``env (C, He, We)`` at directions ``w (..., 3)`` -> ``(..., C)`` (wraps in longitude)."""
    C, He, We = env.shape
    x, y, z = w.unbind(-1)
    phi = torch.remainder(torch.atan2(y, x), 2 * math.pi)
    theta = torch.acos(z.clamp(-1.0, 1.0))
    # pad one column on each side for wrap-around, then align texel centres
    padded = torch.cat([env[:, :, -1:], env, env[:, :, :1]], dim=2)
    gx = ((phi / (2 * math.pi)) * We + 1.0) / (We + 2) * 2 - 1
    gy = (theta / math.pi) * 2 - 1
    grid = torch.stack([gx, gy], -1).reshape(1, -1, 1, 2)
    out = torch.nn.functional.grid_sample(padded[None], grid.to(env), mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, :, 0].transpose(0, 1).reshape(*w.shape[:-1], C)


def render_equirect(maps: Mapping[str, torch.Tensor], view: torch.Tensor, env: torch.Tensor, model: str = "ward",
                    n_theta: int = 32, n_radial: int = 24, n_azimuth: int = 32, options: Mapping | None = None,
                    lobe_scale: float | torch.Tensor | None = None) -> torch.Tensor:
    """Render under an equirectangular environment ``env (C|1, He, We)`` (module docstring), ``(B, C, H, W)``.

    Diffuse: stratified ``n_theta x 2 n_theta`` grid (texel centres, exact solid angles).  Specular: the
    mirror-centred quadrature with the map sampled bilinearly at its nodes.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps()  # one pixel facing the camera, rho_d 0.5, no specular
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> round(render_equirect(maps, n, torch.ones(3, 8, 16, dtype=torch.float64))[0, 0].item(), 3)  # rho_d (coarse env)
        0.501
    """
    rho_d = maps["diffuse_albedo"]
    check_image(rho_d, "diffuse_albedo")
    if not isinstance(env, torch.Tensor) or env.dim() != 3:
        raise ShapeError(f"env: expected an equirectangular map (C, He, We), got {getattr(env, 'shape', type(env))}")
    B, C, H, W = rho_d.shape
    env = env.to(rho_d)
    if env.shape[0] not in (1, C):
        raise ShapeError(f"env: expected 1 or {C} channels, got {env.shape[0]}")
    env = env.expand(C, -1, -1)
    dirs, dw, _ = equirect_directions(n_theta, rho_d.dtype, rho_d.device)
    Lg = _sample_equirect(env, dirs)  # (N, C)
    nd = diffuse_normals(maps, C)  # (B, Cn, H, W, 3)
    cos = (nd[..., None, :] * dirs).sum(-1).clamp_min(0.0)  # (B, Cn, H, W, N)
    E = torch.einsum("bchwn,n,nk->bchwk", cos, dw, Lg)  # (B, Cn, H, W, C)
    diffuse = rho_d / math.pi * _per_channel(E)

    def radiance(w: torch.Tensor) -> torch.Tensor:
        return _sample_equirect(env, w).permute(0, 1, 4, 2, 3)

    return diffuse + specular_integral(maps, view, model, radiance, n_radial, n_azimuth, options, lobe_scale)
