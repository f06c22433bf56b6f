"""Per-pixel lobe-adapted quadrature of a specular lobe's moments, for :mod:`roughtorch.refine`.

Polar coordinates ``(rho, phi)`` about the mirror direction ``c`` as in :mod:`roughtorch.sim.quadrature`
(exact horizon ``rho_h(phi) = pi/2 + atan2(n.d, n.c)`` and exact cone edges as interval endpoints, radial map
``rho = lo + s (e^(lambda x) - 1)``, Gauss-Legendre in ``u``), but adapted to the lobe's shape:

* ``s1 >= s2`` and the axes ``(e1, e2)`` are the lobe's w-space widths and principal axes in the plane of
  ``c``: the half-vector slope covariance ``diag(a_u^2, a_v^2) / 2`` (Ward) mapped by the mirror map's
  Jacobian ``dw = (2 dh_p, 2 (n.v) dh_s)`` (``p`` in the plane of incidence; the grazing compression);
* the azimuth is the eccentric anomaly ``psi`` (trapezoid) of an ellipse with axis ratio
  ``(s2 / s1)^0.75``: ``(cos phi, sin phi) ~ (s1 cos psi, a2 sin psi)``, ``dphi/dpsi = s1 a2 / r_a^2`` (nodes
  concentrate where an elongated lobe is; the power 0.75 was the best measured for rough lobes);
* radially, ``s = 2 r(phi)`` with ``r(phi)`` the lobe ellipse's radius along the ray; Gaussian-tailed lobes
  (every model but GGX) end at ``8 r(phi)`` (``exp(-32)`` of the peak); where the lobe is negligible at an
  interval's end (beyond ``5 r``) ``x = u``, else ``x = 1 - (1 - u)^2`` (the ``sqrt(n.w)`` horizon endpoint).

Dot products with the nodes are two fused multiply-adds on ``m = sin^2(rho/2)``, ``p = sin(rho/2)
cos(rho/2)`` (as in :mod:`roughtorch.sim.lobe_kernel`): ``a.w = a.c + (-2 a.c) m + 2 (a.d) p``.

**Evaluation in two parts** (for speed; ``scripts/bench_refine.py`` measures it).  :func:`lobe_rule` computes everything per pixel and per azimuth
(the frame, the azimuths, the interval ends and radial maps: ``(N, A, I, 1)`` arrays) for a whole batch at
once; :meth:`LobeRule.nodes` expands a slice of pixels to its ``(n, A, K)`` node arrays, so the node arithmetic
runs on sub-blocks that stay in the cache while the per-pixel operations are dispatched once per batch
(:data:`SUB_BLOCK` pixels; on this project's 2-core Xeon one float32 multiply over 1024 x 192 nodes took 47 us,
over 256 x 192 nodes 5.6 us, and of 128 / 256 / 512 pixels per sub-block 256 refined a 4096-pixel tile fastest:
9.6 k / 10.3 k / 8.7 k pixels per CPU-second, under load).  Moments are accumulated as sums of the local-frame monomials
``(x, y, z, xx, xy, xz, yy, yz, zz)`` of ``w`` (:func:`monomial_sums`, one batched product), and mapped to the
responses of a :class:`~roughtorch.patterns.PatternSet` by the per-pixel ``9 x P`` matrix of
:func:`response_matrix` (paper eqs. 4-6: ``I_p = c_p M0 + b_p . M1 + tr(A_p M2)`` with ``M1 = F l1``,
``M2 = F L2 F^T``, ``M0 = tr M2``): the same numbers as rotating the moments and calling
:func:`roughtorch.moments.responses_from_moments`, to float64 rounding, in a few operations.

Measured accuracy of the responses: see :mod:`roughtorch.refine` (``tests/test_refine.py``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .patterns import PatternSet
from .sim.quadrature import gauss_legendre01
from .statistics import branchless_onb, dot

_cross = torch.linalg.cross  # one kernel (the component form of roughtorch.statistics.cross is ten, for ONNX)


def unit_rows(v: torch.Tensor) -> torch.Tensor:
    """``v / |v|`` over the last dimension, 0 where ``|v| <= eps`` (as :func:`roughtorch.statistics.safe_normalize`).

    Example:
        >>> unit_rows(torch.tensor([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0]]))
        tensor([[0.6000, 0.0000, 0.8000],
                [0.0000, 0.0000, 0.0000]])
    """
    n2 = (v * v).sum(-1, keepdim=True)
    e = torch.finfo(v.dtype).eps
    return v * torch.where(n2 > e * e, torch.rsqrt(n2), 0.0)

__all__ = ["DEFAULT_N_AZIMUTH", "DEFAULT_N_RADIAL", "SUB_BLOCK", "LobeRule", "lobe_rule", "monomial_sums",
           "node_linear", "response_constants", "response_matrix", "unit_rows"]

DEFAULT_N_RADIAL = 12
DEFAULT_N_AZIMUTH = 16
"""Default node counts of the lobe-adapted rule (``12 x 16 = 192`` nodes per pixel; accuracy in
:mod:`roughtorch.refine`)."""

SUB_BLOCK = 256
"""Pixels per node sub-block (node arrays ``256 x 192``: a few hundred kB each, in the L2 cache)."""

TRUNC = 8.0  # a Gaussian-tailed lobe ends at this many ellipse radii
_AZ_POWER = 0.75
_SMOOTH_END = 5.0
_KAPPA = 2.0


@dataclass
class LobeRule:
    """The per-pixel part of the rule for ``N`` pixels: frame ``F (N, 3, 3)`` (columns ``e1, e2, c``, float64),
    azimuth cos/sin ``cphi, sphi (N, A)`` (float64), and in the working ``dtype`` the radial maps per pixel,
    azimuth and interval ``(N, A, I, 1)``: ``lam`` (``lambda``), ``taulam = tau lambda`` (``tau`` 1 for the
    horizon map ``x = 1 - (1 - u)^2``, 0 for ``x = u``), ``h0 = (lo - s) / 2``, ``hs = s / 2`` and the weight
    factor ``wscale``; ``u, wu, wu1 = wu (1 - 2 u)`` the Gauss-Legendre nodes ``(R,)``.

    Examples:
        >>> from roughtorch.examples import example_lobe_rule
        >>> rule = example_lobe_rule()  # one pixel seen along its normal: mirror direction c = n = z; alpha 0.3
        >>> m, p, wt = rule.nodes(slice(None))  # untruncated: the rule covers the hemisphere about c
        >>> rule.F.shape, rule.F[0, :, 2].tolist(), rule.cphi.shape, rule.lam.shape  # (N, 3, 3), c, (N, A), (N, A, I, 1)
        (torch.Size([1, 3, 3]), [0.0, 0.0, 1.0], torch.Size([1, 16]), torch.Size([1, 16, 1, 1]))
        >>> m.shape, round(float(wt.sum()), 9), round(2 * math.pi, 9)  # (n, A, K); the weights sum to the solid angle
        (torch.Size([1, 16, 12]), 6.283185307, 6.283185307)
    """

    F: torch.Tensor
    cphi: torch.Tensor
    sphi: torch.Tensor
    lam: torch.Tensor
    tau: torch.Tensor
    taulam: torch.Tensor
    h0: torch.Tensor
    hs: torch.Tensor
    wscale: torch.Tensor
    u: torch.Tensor
    wu: torch.Tensor
    wu1: torch.Tensor

    def nodes(self, sl: slice) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``m = sin^2(rho/2)``, ``p = sin(rho/2) cos(rho/2)`` and the weights ``wt`` (``dw`` times the
        azimuth and radial rule weights) of the pixels ``sl``: ``(n, A, K)`` in the working dtype,
        ``K = I x R``.  ``rho / 2 = h0 + hs e^(lam x)``, ``x = u + tau (u - u^2)``."""
        u = self.u
        tau, lam = self.tau[sl], self.lam[sl]
        g = torch.addcmul(self.wu, tau, self.wu1)  # w_u dx/du, (n, A, I, R)
        ex = torch.addcmul(lam * u, self.taulam[sl], u - u * u).exp_()
        h = torch.addcmul(self.h0[sl], self.hs[sl], ex)
        sh = torch.sin(h)
        p = h.cos_().mul_(sh)
        wt = ex.mul_(g).mul_(p).mul_(self.wscale[sl])
        n, A = p.shape[:2]
        return sh.square_().reshape(n, A, -1), p.reshape(n, A, -1), wt.reshape(n, A, -1)


def _lobe_axes(n, v, t, au, av):
    """Mirror direction ``c``, the lobe's principal axes ``e1, e2`` in the plane of ``c`` and widths
    ``s1 >= s2`` ``(N, 1)`` (module docstring), float64."""
    cos_o = dot(n, v)
    c = unit_rows(2.0 * cos_o.clamp_min(0.0)[:, None] * n - v)
    c = torch.where((cos_o > 0)[:, None], c, n)  # invalid pixels (n.v <= 0, responses 0): a centre in the hemisphere
    pv = v - cos_o[:, None] * n
    pdir = unit_rows(torch.where(((pv * pv).sum(-1) > 1e-14)[:, None], pv, t))
    sdir = _cross(n, pdir)
    q1 = unit_rows(pdir - dot(pdir, c)[:, None] * c)
    bad = dot(q1, q1) <= 0.5
    if bool(bad.any()):  # pdir along c (normal incidence): any axis orthogonal to c
        q1 = torch.where(bad[:, None], branchless_onb(c)[0], q1)
    q2 = _cross(c, q1)
    sgn = torch.where(dot(sdir, q2) >= 0, 1.0, -1.0).to(n.dtype)
    tp, ts = dot(t, pdir), dot(t, sdir)
    au2, av2 = au * au, av * av
    co = cos_o.clamp(0.05, 1.0)
    a = 2.0 * (au2 * tp * tp + av2 * ts * ts)  # 4 x slope covariance, mapped by dw = (2 dh_p, 2 cos_o dh_s)
    d = 2.0 * co * co * (au2 * ts * ts + av2 * tp * tp)
    b = 2.0 * co * sgn * (au2 - av2) * tp * ts
    mid, half = 0.5 * (a + d), torch.sqrt((0.5 * (a - d)) ** 2 + b * b)
    l1 = mid + half
    l2 = torch.maximum(mid - half, 1e-4 * l1)
    beta = 0.5 * torch.atan2(2.0 * b, a - d)
    cb, sb = torch.cos(beta)[:, None], torch.sin(beta)[:, None]
    return c, cb * q1 + sb * q2, cb * q2 - sb * q1, torch.sqrt(l1)[:, None], torch.sqrt(l2)[:, None]


def _intervals(n, c, e1, e2, cphi, sphi, cone):
    """Radial intervals ``lo, hi (N, A, I)`` of each azimuth: ``[0, rho_h)``, or its intersection with the
    cone ``v.w >= cos(beta)`` (at most two arcs, :mod:`roughtorch.sim.quadrature`)."""
    nc = dot(n, c)[:, None]
    nd = dot(n, e1)[:, None] * cphi + dot(n, e2)[:, None] * sphi  # n.d(phi), d = cos phi e1 + sin phi e2
    rho_h = math.pi / 2 + torch.atan2(nd, nc.expand_as(nd))
    if cone is None:
        return torch.zeros_like(rho_h)[..., None], rho_h[..., None]
    ax = cone.axis.to(n)
    pa = dot(ax, c)[:, None].expand_as(nd)
    qa = dot(ax, e1)[:, None] * cphi + dot(ax, e2)[:, None] * sphi
    rr = torch.sqrt(pa * pa + qa * qa).clamp_min(torch.finfo(n.dtype).tiny)
    delta = torch.atan2(qa, pa)
    gamma = torch.acos((cone.cos_half / rr).clamp(-1.0, 1.0))
    a0 = torch.remainder(delta - gamma, 2 * math.pi)
    end = a0 + 2 * gamma
    lo = torch.stack([a0, torch.zeros_like(a0)], -1)
    hi = torch.stack([torch.maximum(torch.minimum(end, rho_h), a0),
                      torch.minimum(end - 2 * math.pi, rho_h).clamp_min(0.0)], -1)
    return lo, hi


_CONSTS: dict = {}


def _rule_constants(n_radial: int, n_azimuth: int, dtype, device):
    """``cos psi, sin psi (A,)`` (float64) and the Gauss-Legendre nodes ``u, wu, wu (1 - 2 u)`` ``(R,)`` in
    ``dtype``, built once per ``(n_radial, n_azimuth, dtype, device)`` (constants; never written to)."""
    key = (n_radial, n_azimuth, dtype, str(device))
    if key not in _CONSTS:
        psi = (torch.arange(n_azimuth, dtype=torch.float64, device=device) + 0.5) * (2 * math.pi / n_azimuth)
        gx, gw = gauss_legendre01(n_radial)
        u = torch.tensor(gx, dtype=dtype, device=device)
        wu = torch.tensor(gw, dtype=dtype, device=device)
        _CONSTS[key] = (torch.cos(psi), torch.sin(psi), u, wu, wu * (1 - 2 * u))
    return _CONSTS[key]


def lobe_rule(n, v, t, au, av, n_radial, n_azimuth, cone, dtype, truncate: bool = True) -> LobeRule:
    """The lobe-adapted rule of the module docstring for ``N`` pixels (inputs float64, ``(N, 3)`` / ``(N,)``;
    ``cone`` a :class:`~roughtorch.patterns.ConeEmitter` or ``None``); ``truncate``: end each interval at
    :data:`TRUNC` ellipse radii (Gaussian-tailed lobes only).  Node arithmetic in ``dtype``.

    Examples:
        >>> d = torch.float64
        >>> n = torch.tensor([[0.0, 0.0, 1.0]], dtype=d)  # one pixel, normal view: mirror direction c = n
        >>> a = torch.tensor([0.3], dtype=d)
        >>> rule = lobe_rule(n, n, torch.tensor([[1.0, 0.0, 0.0]], dtype=d), a, a, 12, 16, None, d, truncate=False)
        >>> m, p, wt = rule.nodes(slice(None))  # untruncated: the rule covers the hemisphere about c
        >>> round(float(wt.sum()), 9) == round(2 * math.pi, 9)  # the hemisphere's solid angle
        True
        >>> trunc = lobe_rule(n, n, torch.tensor([[1.0, 0.0, 0.0]], dtype=d), a, a, 12, 16, None, d)
        >>> float(trunc.nodes(slice(None))[2].sum()) < 2 * math.pi  # a Gaussian-tailed lobe ends at TRUNC radii
        True
    """
    dev = n.device
    c, e1, e2, s1, s2 = _lobe_axes(n, v, t, au, av)
    cpsi, spsi, u, wu, wu1 = _rule_constants(n_radial, n_azimuth, dtype, dev)
    # azimuth: eccentric anomaly of an ellipse with axis ratio (s2 / s1)^_AZ_POWER; radial scale: the lobe
    # ellipse's radius along each node azimuth
    a2 = s1 * (s2 / s1) ** _AZ_POWER
    ra = torch.sqrt((s1 * cpsi) ** 2 + (a2 * spsi) ** 2)  # (N, A)
    cphi, sphi = s1 * cpsi / ra, a2 * spsi / ra
    dphi = s1 * a2 / (ra * ra)
    r = torch.rsqrt((cphi / s1) ** 2 + (sphi / s2) ** 2)
    lo, hi = _intervals(n, c, e1, e2, cphi, sphi, cone)
    # a Gaussian-tailed lobe beyond TRUNC ellipse radii is below exp(-TRUNC^2 / 2) of its peak: intervals
    # end there; where the lobe is negligible at an interval's end, the plain map x = u is used
    s = r.clamp(2e-3, 1.0)[..., None]  # (N, A, 1): radial scale along each azimuth
    if truncate:
        cut = TRUNC * s
        trunc = (hi > _SMOOTH_END * s)[..., None]  # (N, A, I, 1)
        lo, hi = torch.minimum(lo, cut), torch.minimum(hi, cut)
    else:
        trunc = torch.zeros_like(hi, dtype=torch.bool)[..., None]
    s = _KAPPA * s[..., None]
    # x = 1 - (1 - u)^2 at a horizon end (sqrt(n.w) endpoint behaviour), x = u at a truncation
    lam = torch.log1p((hi - lo).clamp_min(0.0)[..., None] / s)  # (N, A, I, 1)
    tau = (~trunc).to(dtype)  # 1 - (1 - u)^2 = u + (u - u^2); its dx/du = 1 + (1 - 2 u)
    lam_d = lam.to(dtype)
    wscale = (((4.0 * math.pi / n_azimuth) * dphi)[..., None, None] * s * lam).to(dtype)
    return LobeRule(torch.stack([e1, e2, c], -1), cphi, sphi, lam_d, tau, tau * lam_d,
                    (0.5 * (lo[..., None] - s)).to(dtype), (0.5 * s).to(dtype), wscale, u, wu, wu1)


def node_linear(V: torch.Tensor, rule: LobeRule, offset=None, scale=None):
    """Coefficients of ``a.w = k + cm m + cp p`` on the rule's nodes for the vectors ``a = V[:, j]``
    (``V (N, J, 3)`` float64), plus ``offset (N, J)`` where given, all times ``scale (N, J)``:
    ``k, cm (N, J, 1, 1)``, ``cp (N, J, A, 1)`` in the working dtype.  Apply to a sub-block ``sl`` with
    ``torch.addcmul(k[sl], cm[sl], m[:, None]).addcmul_(cp[sl], p[:, None])`` (``(n, J, A, K)``).

    Examples:
        >>> from roughtorch.examples import example_lobe_rule
        >>> rule = example_lobe_rule()  # one pixel seen along its normal: mirror direction c = n = z; alpha 0.3
        >>> m, p, wt = rule.nodes(slice(None))  # untruncated: the rule covers the hemisphere about c
        >>> n = rule.F[:, None, :, 2]  # (N, J, 3): a = n = c
        >>> k, cm, cp = node_linear(n, rule)  # a.w = cos(theta) on the nodes
        >>> aw = k + cm * m[:, None] + cp * p[:, None]  # (N, J, A, K)
        >>> aw.shape, round(float((aw[0, 0] * wt[0]).sum()), 9), round(math.pi, 9)  # integral of cos over the hemisphere
        (torch.Size([1, 1, 16, 12]), 3.141592654, 3.141592654)
    """
    G = (V[:, :, :, None] * rule.F[:, None]).sum(2)  # (N, J, 3): a.e1, a.e2, a.c
    ac = G[..., 2]
    ad = G[..., 0, None] * rule.cphi[:, None] + G[..., 1, None] * rule.sphi[:, None]  # (N, J, A)
    k = ac if offset is None else ac + offset
    dt = rule.lam.dtype
    if scale is None:
        return k.to(dt)[..., None, None], (-2.0 * ac).to(dt)[..., None, None], (2.0 * ad).to(dt)[..., None]
    return ((k * scale).to(dt)[..., None, None], (-2.0 * ac * scale).to(dt)[..., None, None],
            (2.0 * ad * scale[..., None]).to(dt)[..., None])


def monomial_sums(Q: torch.Tensor, m: torch.Tensor, p: torch.Tensor, c2: torch.Tensor, s2: torch.Tensor):
    """Local-frame monomial sums ``(N, J, 9)`` (float64) of node values ``Q (J, N, A, K)``: one batched
    product with ``(x, y, z, xx, xy, xz, yy, yz, zz)`` of ``w = (2 p cos phi, 2 p sin phi, 1 - 2 m)``;
    ``c2, s2 = 2 cos phi, 2 sin phi`` ``(N, A, 1)`` in ``Q``'s dtype.

    Examples:
        >>> from roughtorch.examples import example_lobe_rule
        >>> rule = example_lobe_rule()  # one pixel seen along its normal: mirror direction c = n = z; alpha 0.3
        >>> m, p, wt = rule.nodes(slice(None))  # untruncated: the rule covers the hemisphere about c
        >>> S = monomial_sums(wt[None], m, p, 2 * rule.cphi[..., None], 2 * rule.sphi[..., None])  # Q = the weights
        >>> [round(float(s), 6) + 0.0 for s in S[0, 0]]  # x, y, z, xx, xy, xz, yy, yz, zz: 0, 0, pi, 2pi/3, 0, 0, 2pi/3, 0, 2pi/3
        [0.0, 0.0, 3.141593, 2.094395, 0.0, 0.0, 2.094395, 0.0, 2.094395]
    """
    J, N, A, K = Q.shape
    dt = Q.dtype
    m, p = m.to(dt), p.to(dt)
    Phi = torch.empty(9, N, A, K, dtype=dt, device=m.device)  # monomial-major: contiguous slices
    x = torch.mul(p, c2, out=Phi[0])
    y = torch.mul(p, s2, out=Phi[1])
    z = torch.mul(m, -2.0, out=Phi[2]).add_(1.0)
    for i, (a, b) in enumerate(((x, x), (x, y), (x, z), (y, y), (y, z), (z, z))):
        torch.mul(a, b, out=Phi[3 + i])
    return torch.bmm(Q.reshape(J, N, A * K).transpose(0, 1), Phi.reshape(9, N, A * K).permute(1, 2, 0)).to(torch.float64)


_IA, _IB = (0, 0, 0, 1, 1, 2), (0, 1, 2, 1, 2, 2)  # the quadratic monomials xx, xy, xz, yy, yz, zz


def response_constants(patterns: PatternSet, dtype=torch.float64, device=None):
    """The pattern-dependent parts of :func:`response_matrix` (build once per batch): ``(A + A^T)`` as
    ``(9, P)``, ``b^T (3, P)``, the weights ``(6, 1)`` (1/2 on the diagonal monomials) and ``c_p`` on the
    diagonal ones ``(6, P)``, the monomial index pairs.

    Examples:
        >>> consts = response_constants(PatternSet.from_specs(["const", "z"]))
        >>> len(consts), consts[0].shape, consts[1].T.tolist()  # (A + A^T) as (9, P); b^T (3, P)
        (6, torch.Size([9, 2]), [[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    """
    A, b, c = (x.to(dtype=dtype, device=device) for x in (patterns.A, patterns.b, patterns.c))
    half = torch.tensor([0.5, 1.0, 1.0, 0.5, 1.0, 0.5], dtype=dtype, device=device)[:, None]
    diag = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 1.0], dtype=dtype, device=device)[:, None]
    return ((A + A.transpose(1, 2)).reshape(A.shape[0], 9).T, b.T, half, diag * c,
            torch.tensor(_IA, device=device), torch.tensor(_IB, device=device))


def response_matrix(consts, F: torch.Tensor) -> torch.Tensor:
    """Per-pixel map ``(N, 9, P)`` (float64) from the monomial sums of :func:`monomial_sums` in the frame
    ``F (N, 3, 3)`` (columns ``f1, f2, f3``; the identity for the stage frame) to the responses
    ``c_p M0 + b_p . M1 + tr(A_p M2)``: ``b_p . f_a`` for ``x_a``; for ``x_a x_b``
    ``f_a^T (A_p + A_p^T) f_b`` (``a < b``), ``f_a^T A_p f_a + c_p`` (``a = b``, unit ``w``: ``M0 = tr M2``).
    ``consts``: :func:`response_constants` (or a :class:`~roughtorch.patterns.PatternSet`).

    Examples:
        >>> from roughtorch.examples import example_lobe_rule
        >>> rule = example_lobe_rule()  # one pixel seen along its normal: mirror direction c = n = z; alpha 0.3
        >>> m, p, wt = rule.nodes(slice(None))  # untruncated: the rule covers the hemisphere about c
        >>> S = monomial_sums(wt[None], m, p, 2 * rule.cphi[..., None], 2 * rule.sphi[..., None])
        >>> Rm = response_matrix(PatternSet.from_specs(["const", "z"]), torch.eye(3, dtype=torch.float64)[None])  # stage frame
        >>> Rm.shape, [round(float(x), 6) for x in S[0, 0] @ Rm[0]]  # hemisphere integrals of 1 and (1 + z) / 2
        (torch.Size([1, 9, 2]), [6.283185, 4.712389])
    """
    if isinstance(consts, PatternSet):
        consts = response_constants(consts, F.dtype, F.device)
    As, bT, half, cdiag, ia, ib = consts
    N, P = F.shape[0], bT.shape[1]
    Ft = F.transpose(1, 2).contiguous()  # (N, a, i): rows f_a
    FF = Ft.index_select(1, ia)[:, :, :, None] * Ft.index_select(1, ib)[:, :, None, :]  # (N, 6, 3, 3)
    return torch.cat([torch.mm(Ft.reshape(-1, 3), bT).view(N, 3, P),
                      torch.mm(FF.reshape(-1, 9), As).view(N, 6, P).mul_(half).add_(cdiag)], 1)
