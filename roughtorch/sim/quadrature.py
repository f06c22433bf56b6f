"""Per-pixel quadrature of reflectance moments over the sphere of incident directions.

Conventions: directions are unit 3-vectors in the stage frame pointing away from the surface; per-pixel
math keeps vectors in the last dimension ``(..., 3)``; a pixel is one leading index.

One rule per pixel, in polar coordinates ``(rho, phi)`` about a *centre* direction ``c`` (the mirror direction
for a specular lobe, the normal for a Lambertian one) in the frame ``(e1, e2, c)`` of Duff et al. 2017::

    w(rho, phi) = cos(rho) c + sin(rho) (cos(phi) e1 + sin(phi) e2),     dw = sin(rho) drho dphi.

The horizon ``n.w = 0`` and a coverage cone's edge are endpoints of each radial interval (never kinks inside
it); radially ``n_radial`` Gauss-Legendre nodes on a map graded from the lobe scale ``s`` (~alpha) toward the
horizon, azimuthally the trapezoid rule with ``n_azimuth`` nodes (spectral for the periodic integrand).
Moments are accumulated in the local frame and rotated to the stage frame in float64.  Measured accuracy
(``tests/sim/test_quadrature.py``): with the defaults ``n_radial=48, n_azimuth=96`` the relative error of
``M0`` is <= 4.2e-6 and of ``sigma`` <= 3.1e-5 for Ward and Beckmann lobes, alpha 0.02-0.4, views 0-80 deg.
The derivation, the radial map and the full accuracy table (anisotropic lobes, cones) are in
``docs/simulator-quadrature.md``.

References:
    * T. Duff, J. Burgess, P. Christensen, C. Hery, A. Kensler, M. Liani, R. Villemin. "Building an
      Orthonormal Basis, Revisited". JCGT 6(1), 2017.
    * P. J. Davis, P. Rabinowitz. *Methods of Numerical Integration*, 2nd ed. Academic Press, 1984
      (Gauss-Legendre rules).
    * L. N. Trefethen, J. A. C. Weideman. "The Exponentially Convergent Trapezoidal Rule". SIAM Review 56(3),
      2014.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from ..errors import RoughtorchError
from ..statistics import branchless_onb

__all__ = ["QuadratureRule", "DEFAULT_RULE", "gauss_legendre01", "radial_intervals", "lobe_nodes", "integrate_moments",
           "local_to_stage"]


@dataclass(frozen=True)
class QuadratureRule:
    """Node counts of the per-pixel rule (see module docstring).

    Attributes:
        n_radial: Gauss-Legendre nodes per radial interval.
        n_azimuth: trapezoid nodes in azimuth.
        chunk: pixels integrated at once (bounds memory: ``chunk * n_radial * n_azimuth`` nodes).

    Examples:
        >>> QuadratureRule(16, 32).refined()  # the denser rule of the accuracy checks
        QuadratureRule(n_radial=64, n_azimuth=85, chunk=2048)
    """

    n_radial: int = 48
    n_azimuth: int = 96
    chunk: int = 2048

    def __post_init__(self) -> None:
        for name in ("n_radial", "n_azimuth", "chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise RoughtorchError(f"QuadratureRule.{name}: expected a positive integer, got {v!r}")

    def refined(self, radial: float = 4.0, azimuth: float = 8.0 / 3.0) -> "QuadratureRule":
        """A denser rule (for accuracy checks)."""
        return QuadratureRule(int(round(self.n_radial * radial)), int(round(self.n_azimuth * azimuth)), self.chunk)


DEFAULT_RULE = QuadratureRule()


@lru_cache(maxsize=32)
def gauss_legendre01(n: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``n`` Gauss-Legendre nodes and weights on ``[0, 1]`` (exact for polynomials of degree ``2n - 1``).

    Examples:
        >>> x, w = gauss_legendre01(2)
        >>> [round(v, 12) for v in x], [round(v, 12) for v in w]
        ([0.211324865405, 0.788675134595], [0.5, 0.5])
    """
    x, w = np.polynomial.legendre.leggauss(n)
    return tuple(((x + 1) / 2).tolist()), tuple((w / 2).tolist())


def radial_intervals(centre, normal, e1, e2, cosphi, sinphi, cone_axis, cos_half):
    """Radial intervals ``lo, hi`` ``(Np, I, A)`` and directions ``d`` ``(Np, A, 3)``.

    Examples:
        >>> z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)  # centre = normal: the whole hemisphere
        >>> e1, e2 = branchless_onb(z)
        >>> phi = (torch.arange(4, dtype=torch.float64) + 0.5) * (math.pi / 2)
        >>> lo, hi, d = radial_intervals(z, z, e1, e2, torch.cos(phi), torch.sin(phi), None, None)
        >>> tuple(hi.shape), lo.max().item(), [round(v, 6) for v in hi[0, 0].tolist()]  # rho from 0 to pi/2
        ((1, 1, 4), 0.0, [1.570796, 1.570796, 1.570796, 1.570796])
    """
    d = cosphi[:, None] * e1[:, None, :] + sinphi[:, None] * e2[:, None, :]  # (Np, A, 3)
    nc = (normal * centre).sum(-1, keepdim=True)  # (Np, 1)
    nd = (normal[:, None, :] * d).sum(-1)  # (Np, A)
    rho_h = math.pi / 2 + torch.atan2(nd, nc.expand_as(nd))
    if cone_axis is None:
        return torch.zeros_like(rho_h)[:, None], rho_h[:, None], d
    p = (cone_axis * centre).sum(-1, keepdim=True).expand_as(nd)
    q = (cone_axis[:, None, :] * d).sum(-1)
    rr = torch.sqrt(p * p + q * q).clamp_min(torch.finfo(p.dtype).tiny)
    delta = torch.atan2(q, p)
    gamma = torch.acos((cos_half / rr).clamp(-1.0, 1.0))
    two_pi = 2 * math.pi
    a0 = torch.remainder(delta - gamma, two_pi)
    end = a0 + 2 * gamma
    lo1, hi1 = a0, torch.maximum(torch.minimum(end, rho_h), a0)
    lo2 = torch.zeros_like(a0)
    hi2 = torch.minimum(end - two_pi, rho_h).clamp_min(0.0)
    return torch.stack([lo1, lo2], 1), torch.stack([hi1, hi2], 1), d


def lobe_nodes(
    centre: torch.Tensor,
    normal: torch.Tensor,
    scale: torch.Tensor,
    rule: QuadratureRule = DEFAULT_RULE,
    cone_axis: torch.Tensor | None = None,
    cos_half: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nodes and weights of the per-pixel rule.

    Args:
        centre: ``(Np, 3)`` unit centre directions (``n.c > 0``).
        normal: ``(Np, 3)`` unit normals (the horizon is ``n.w = 0``).
        scale: ``(Np,)`` lobe scale ``s`` in radians (positive).
        rule: node counts.
        cone_axis: ``(Np, 3)`` cone axes, or ``None`` for the whole hemisphere.
        cos_half: cosine of the cone half-angle (with ``cone_axis``).

    Returns:
        ``w (Np, K, 3)`` directions, ``local (Np, K, 3)`` the same in the frame ``(e1, e2, c)``,
        ``weight (Np, K)`` quadrature weights (steradian; zero on empty intervals).

    Examples:
        >>> z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> w, local, weight = lobe_nodes(z, z, torch.tensor([0.3], dtype=torch.float64), QuadratureRule(16, 32))
        >>> tuple(w.shape), round(weight.sum().item() / (2 * math.pi), 12)  # 16 x 32 nodes; the hemisphere's 2 pi
        ((1, 512, 3), 1.0)
    """
    dt, dev = centre.dtype, centre.device
    e1, e2 = branchless_onb(centre)
    na = rule.n_azimuth
    phi = (torch.arange(na, dtype=torch.float64, device=dev) + 0.5) * (2 * math.pi / na)
    cosphi, sinphi = torch.cos(phi).to(dt), torch.sin(phi).to(dt)
    lo, hi, d = radial_intervals(centre, normal, e1, e2, cosphi, sinphi, cone_axis, cos_half)
    gx, gw = gauss_legendre01(rule.n_radial)
    u = torch.tensor(gx, dtype=torch.float64, device=dev).to(dt)
    wu = torch.tensor(gw, dtype=torch.float64, device=dev).to(dt)
    x = 1 - (1 - u) ** 2
    dxdu = 2 * (1 - u)
    s = scale[:, None, None, None]
    length = (hi - lo).clamp_min(0.0)[..., None]  # (Np, I, A, 1)
    lam = torch.log1p(length / s)
    ex = torch.exp(lam * x)
    rho = lo[..., None] + s * (ex - 1)  # (Np, I, A, R)
    drho = s * lam * ex * dxdu
    weight = wu * drho * torch.sin(rho) * (2 * math.pi / na)
    cr, sr = torch.cos(rho), torch.sin(rho)
    # Directions (Np, I, A, R, 3) stored component-planar (memory order (3, Np, K)): the BRDFs' dot products
    # (a * b).sum(-1) then reduce over a strided axis, ~3x faster on CPU than over a contiguous last dim of 3.
    cT, dT = centre.transpose(0, 1), d.permute(2, 0, 1)  # (3, Np), (3, Np, A)
    w = cr[None] * cT[:, :, None, None, None] + sr[None] * dT[:, :, None, :, None]  # (3, Np, I, A, R)
    local = torch.stack([sr * cosphi[None, None, :, None], sr * sinphi[None, None, :, None], cr], 0)
    npix = centre.shape[0]
    return (w.reshape(3, npix, -1).permute(1, 2, 0), local.reshape(3, npix, -1).permute(1, 2, 0),
            weight.reshape(npix, -1))


def local_to_stage(centre: torch.Tensor, m1l: torch.Tensor, m2l: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate local-frame moments ``(Np, 3)``, ``(Np, 3, 3)`` to the stage frame (in float64).

    Examples:
        >>> c = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> m1, m2 = local_to_stage(c, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64),
        ...                         torch.diag(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))[None])
        >>> [round(v, 12) + 0.0 for v in m1[0].tolist()], round(m2[0, 0, 2].item(), 12)  # local z is the centre
        ([0.6, 0.0, 0.8], 0.48)
    """
    c64 = centre.to(torch.float64)
    e1, e2 = branchless_onb(c64)
    F = torch.stack([e1, e2, c64], -1)  # columns
    m1 = (F @ m1l.to(torch.float64)[..., None])[..., 0]
    m2 = F @ m2l.to(torch.float64) @ F.transpose(-1, -2)
    return m1, 0.5 * (m2 + m2.transpose(-1, -2))


def integrate_moments(
    fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    centre: torch.Tensor,
    normal: torch.Tensor,
    scale: torch.Tensor,
    rule: QuadratureRule = DEFAULT_RULE,
    cone_axis: torch.Tensor | None = None,
    cos_half: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Moments ``M0 = int R``, ``M1 = int w R``, ``M2 = int w w^T R`` of per-pixel reflectance functions.

    Args:
        fn: ``fn(w, index)`` with ``w (n, K, 3)`` directions for the pixels ``index (n,)`` (a LongTensor into
            the ``Np`` pixels) returning ``R (n, K)``; it must be zero-safe for ``n.w`` near 0.
        centre, normal: ``(Np, 3)``; scale ``(Np,)``; rule, cone_axis ``(Np, 3)``, cos_half: see :func:`lobe_nodes`.

    Returns:
        ``M0 (Np,)``, ``M1 (Np, 3)``, ``M2 (Np, 3, 3)`` in float64 (stage frame).

    Examples:
        >>> z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> lambert = lambda w, idx: w[..., 2].clamp_min(0) / math.pi  # R = cos / pi: albedo 1
        >>> m0, m1, m2 = integrate_moments(lambert, z, z, torch.ones(1, dtype=torch.float64), QuadratureRule(16, 32))
        >>> round(m0.item(), 10), round(m1[0, 2].item(), 10), [round(m2[0, i, i].item(), 10) for i in range(3)]
        (1.0, 0.6666666667, [0.25, 0.25, 0.5])
    """
    npix = centre.shape[0]
    dev = centre.device
    m0 = torch.zeros(npix, dtype=torch.float64, device=dev)
    m1 = torch.zeros(npix, 3, dtype=torch.float64, device=dev)
    m2 = torch.zeros(npix, 3, 3, dtype=torch.float64, device=dev)
    for start in range(0, npix, rule.chunk):
        idx = torch.arange(start, min(start + rule.chunk, npix), device=dev)
        ax = None if cone_axis is None else cone_axis[idx]
        w, loc, wt = lobe_nodes(centre[idx], normal[idx], scale[idx], rule, ax, cos_half)
        r = fn(w, idx) * wt  # (n, K)
        r = torch.where(wt > 0, r, torch.zeros_like(r))
        l1 = torch.einsum("nk,nki->ni", r, loc)
        l2 = torch.einsum("nk,nki,nkj->nij", r, loc, loc)
        s1, s2 = local_to_stage(centre[idx], l1, l2)
        # M0 = tr M2 exactly (unit directions).  Summing r separately in a float32 evaluation would break
        # the identity by ~1e-7 relative, and the 9-unknown solve would put that inconsistency into the
        # small tangent-plane entries of M2 (up to 3e-3 relative in sigma for narrow lobes).
        m0[idx] = s2.diagonal(dim1=-2, dim2=-1).sum(-1)
        m1[idx] = s1
        m2[idx] = s2
    return m0, m1, m2
