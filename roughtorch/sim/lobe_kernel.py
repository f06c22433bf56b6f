"""Fused per-pixel moment quadrature of the Ward, Beckmann and GGX lobes, evaluated in the rule's local frame.

This is the fast path of :func:`~roughtorch.sim.reflectance.reflectance_moments` for the registry models
``ward``, ``beckmann`` and ``ggx`` under the continuous and cone emitters.  It integrates the same rule as
:func:`~roughtorch.sim.quadrature.integrate_moments` (same nodes and weights, :mod:`.quadrature`) and the same
BRDF formulas as :mod:`roughtorch.brdf` (agreement to 1e-12 in float64 is tested in
``tests/sim/test_lobe_kernel.py``), but never forms node direction vectors: every per-pixel dot product with a
node is two fused multiply-adds in the half-angle quantities ``p = sin(rho/2) cos(rho/2)``, ``m = sin^2(rho/2)``
with float64 per-pixel coefficients, so float32 node arithmetic never cancels O(1) terms at the lobe peak; the
radial sums of ``1, p, m, p m, m^2`` give every local moment by one float64 azimuthal sum.  On the CPU, pixel
blocks run on ``torch.get_num_threads()`` Python threads with node arrays below ATen's intra-op grain size
(results do not depend on the thread count).  Node values are floored at ``e^cut``,
``cut = 0.7 log(finfo(dtype).tiny)``, far below the working precision, to stay off the denormal paths.
The working precision ``dtype`` (float32 by default) applies to the per-node arithmetic only.  The derivation
(local-frame geometry, the radial map in one exponential, the moment sums, parallelism, underflow) is in
``docs/simulator-quadrature.md``.

References:
    * B. Walter. "Notes on the Ward BRDF". Technical Report PCG-05-06, Cornell University, 2005.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
    * E. Heitz. "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs". JCGT 3(2), 2014.
    * T. Duff, J. Burgess, P. Christensen, C. Hery, A. Kensler, M. Liani, R. Villemin. "Building an
      Orthonormal Basis, Revisited". JCGT 6(1), 2017.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor

import torch

from ..brdf.fresnel import dielectric, schlick
from ..brdf.microfacet import ALPHA_MIN, beckmann_lambda, ggx_d, ggx_lambda
from ..errors import RoughtorchError
from ..statistics import branchless_onb
from ..statistics import dot as _dot
from .quadrature import (
    DEFAULT_RULE,
    QuadratureRule,
    gauss_legendre01,
    local_to_stage,
    radial_intervals,
)

__all__ = ["FUSED_MODELS", "fused_supported", "lobe_moments"]

FUSED_MODELS = ("ward", "beckmann", "ggx")
_PARAMS = frozenset({"alpha_u", "alpha_v", "f0", "ior"})
_GRAIN = 32768  # at::internal::GRAIN_SIZE: smaller elementwise ops run on the calling thread
_CUT = 0.7  # Ward / Beckmann exponents are floored at 0.7 log(finfo.tiny) (module docstring)
_BLOCK_PIXELS = 256  # pixels per worker task (float64 per-pixel prep stays below the grain size too)


def fused_supported(model: object, params: Mapping[str, torch.Tensor]) -> bool:
    """Whether :func:`lobe_moments` evaluates ``model`` with these parameters (no autograd through it).

    Examples:
        >>> a = torch.tensor([0.2])
        >>> fused_supported("ward", {"alpha_u": a, "alpha_v": a}), fused_supported("blinn_phong", {"exponent": a})
        (True, False)
    """
    if not (isinstance(model, str) and model in FUSED_MODELS and {"alpha_u", "alpha_v"} <= set(params)
            and set(params) <= _PARAMS and not (model == "ward" and "ior" in params)):
        return False
    return not (torch.is_grad_enabled() and any(p.requires_grad for p in params.values()))


def _lin(k: torch.Tensor, cm: torch.Tensor, cp: torch.Tensor, m: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``k + cm m + cp p`` (node arrays ``m, p``; per-pixel ``k, cm``, per-azimuth ``cp``)."""
    return torch.addcmul(k, cm, m).addcmul_(cp, p)


class _Block:
    """Per-pixel float64 coefficients of one block of pixels, cast to the working dtype and shaped to broadcast
    against the node arrays ``(P, I, A, R)``."""

    def __init__(self, model, c, n, v, t, params, scale, cosphi, sinphi, cone_axis, cos_half, dtype):
        f64 = torch.float64
        fi = torch.finfo(dtype)
        t = t - _dot(t, n)[:, None] * n
        t = t * torch.rsqrt(_dot(t, t).clamp_min(torch.finfo(f64).tiny))[:, None]
        b = torch.linalg.cross(n, t, dim=-1)
        e1, e2 = branchless_onb(c)
        lo, hi, _ = radial_intervals(c, n, e1, e2, cosphi, sinphi, cone_axis, cos_half)  # (B, I, A)
        lam = torch.log1p((hi - lo).clamp_min(0.0) / scale[:, None, None])
        au = params["alpha_u"].clamp_min(ALPHA_MIN)
        av = params["alpha_v"].clamp_min(ALPHA_MIN)
        cos_o64 = _dot(n, v)
        valid = (cos_o64 > 0).to(f64)
        cos_o = cos_o64.clamp_min(float(fi.eps))
        self.model, self.dtype, self.eps, self.tiny = model, dtype, float(fi.eps), float(fi.tiny)
        self.log_cut = _CUT * math.log(fi.tiny)

        def pix(x: torch.Tensor) -> torch.Tensor:  # (B,) -> (B, 1, 1, 1)
            return x.to(dtype)[:, None, None, None]

        def coef(a: torch.Tensor, k: torch.Tensor | None = None, f: torch.Tensor | float = 1.0):
            """``(k, cm, cp)`` of ``f a.w`` (``k`` replaces the constant ``a.c``, e.g. by ``s.a``)."""
            ac = _dot(a, c)
            ad = _dot(a, e1)[:, None] * cosphi + _dot(a, e2)[:, None] * sinphi  # (B, A)
            f = torch.as_tensor(f, dtype=f64)
            fb = f[:, None] if f.dim() else f
            return (pix((ac if k is None else k) * f), pix(-2.0 * ac * f),
                    (2.0 * ad * fb).to(dtype)[:, None, :, None])

        # radial map (docs/simulator-quadrature.md): y = lam x + log g, rho/2 = h0 + hs e^y, g = w_u dx/du
        self.lam = lam.to(dtype)[..., None]
        self.h0 = ((lo - scale[:, None, None]) * 0.5).to(dtype)[..., None]
        self.scale = scale
        # azimuthal trapezoid weight, s lam from drho, 2 from sin(rho) = 2 p, and the per-pixel model constant
        if model == "ward":
            k = valid / (4.0 * math.pi * au * av * torch.sqrt(cos_o))
        else:
            k = valid / (4.0 * cos_o)
        self.cw = ((2 * math.pi / cosphi.shape[0]) * 2.0 * scale[:, None, None] * lam * k[:, None, None]).to(
            dtype)[..., None]
        self.n = coef(n)
        if model == "ward":  # s.t / alpha_u, s.b / alpha_v
            self.su = coef(t, _dot(t, c) + _dot(t, v), 1.0 / au)
            self.sv = coef(b, _dot(b, c) + _dot(b, v), 1.0 / av)
        else:
            self.su = coef(t, _dot(t, c) + _dot(t, v))
            self.sv = coef(b, _dot(b, c) + _dot(b, v))
            self.t, self.b = coef(t), coef(b)
            lam_fn = beckmann_lambda if model == "beckmann" else ggx_lambda
            self.lam_o1 = pix(1.0 + lam_fn(_dot(v, t), _dot(v, b), cos_o, au, av))
        self.cos_o = pix(cos_o)
        self.au, self.av = pix(au), pix(av)
        self.fresnel = None
        if model != "ward" or "f0" in params or "ior" in params:
            self.v = coef(v)
        if "f0" in params or "ior" in params:
            self.fresnel = (schlick, pix(params["f0"])) if "f0" in params else (dielectric, pix(params["ior"]))

    def rows(self, sl: slice) -> "_Block":
        """The same coefficients for the pixels ``sl`` of the block."""
        out = _Block.__new__(_Block)
        for key, val in vars(self).items():
            if isinstance(val, torch.Tensor):
                val = val[sl]
            elif isinstance(val, tuple):
                val = tuple(x[sl] if isinstance(x, torch.Tensor) else x for x in val)
            out.__dict__[key] = val
        return out


def _node_sums(bk: _Block, x: torch.Tensor, log_g: torch.Tensor, hs: torch.Tensor) -> torch.Tensor:
    """Radial sums ``(P, 5, A)`` (float64) of ``q x (1, p, m, p m, m^2)`` for the block rows ``bk``; radial
    nodes ``x (R,)``, ``log_g (R,)`` and ``hs = s / (2 g)`` ``(P, 1, 1, R)`` (docs/simulator-quadrature.md)."""
    y = torch.addcmul(log_g, bk.lam, x)  # (P, I, A, R): lam x + log g
    ey = torch.exp(y)
    h = torch.addcmul(bk.h0, hs, ey)  # rho / 2
    sh = torch.sin(h)
    p = h.cos_().mul_(sh)
    m = sh.square_()
    wn = _lin(*bk.n, m, p)  # n.w
    wv = None if bk.model == "ward" and bk.fresnel is None else _lin(*bk.v, m, p)  # w.v
    if bk.model == "ward":
        sv = _lin(*bk.sv, m, p)
        e = _lin(*bk.su, m, p).square_().addcmul_(sv, sv)  # (s.t / au)^2 + (s.b / av)^2
        e.div_((wn + bk.cos_o).square_())  # / (s.n)^2
        # exp(-E) e^y, floored at e^cut (module docstring): smaller values would take exp's underflow path and
        # make denormals in the products below (each ~20-50x slower per element)
        q = torch.sub(y, e).clamp_min_(bk.log_cut).exp_()
        q.mul_(wn.clamp_min_(0.0).sqrt_())  # f cos_i = exp(-E) sqrt(cos_i) / (4 pi au av sqrt(cos_o))
    else:
        q = _microfacet(bk, m, p, wn, wv).mul_(ey)
    if bk.fresnel is not None:
        fn, arg = bk.fresnel
        cos_d = wv.mul_(0.5).add_(0.5).clamp_min_(0.0).sqrt_().clamp_(bk.eps, 1.0)  # |w + v| / 2
        q.mul_(fn(cos_d, arg))
    q.mul_(p).mul_(bk.cw)  # x weight
    qp, qm = q * p, q * m
    dims = (1, 3)
    return torch.stack([q.sum(dims), qp.sum(dims), qm.sum(dims), qp.mul_(m).sum(dims), qm.mul_(m).sum(dims)],
                       1).to(torch.float64)


def _beckmann_d(hx, hy, hz, au, av, cut: float) -> torch.Tensor:
    """:func:`roughtorch.brdf.microfacet.beckmann_d` with its log floored at ``cut`` (module docstring)."""
    ex = (hx / au).square_().addcmul_(hy / av, hy / av).div_(hz * hz)
    return torch.exp(torch.log(hz).mul_(-4.0).sub_(ex).clamp_min_(cut)).div_(math.pi * au * av)


def _beckmann_lambda(x, y, z, au, av, cut: float) -> torch.Tensor:
    """:func:`roughtorch.brdf.microfacet.beckmann_lambda` with ``a`` capped at ``sqrt(-cut)`` instead of 40:
    ``Lambda`` is below ``e^cut`` there (float32: ``a = 7.8``, ``Lambda < 1e-29``), and larger ``a`` would take
    the underflow paths of ``exp`` and ``erfc``."""
    s2 = (au * x).square_().addcmul_(av * y, av * y)
    a = torch.rsqrt(s2.clamp_min_(torch.finfo(z.dtype).tiny)).mul_(z).clamp_max_(min(40.0, math.sqrt(-cut)))
    return (torch.exp(-a * a) / (a * math.sqrt(math.pi))).sub_(torch.special.erfc(a)).mul_(0.5)


def _microfacet(bk: _Block, m: torch.Tensor, p: torch.Tensor, wn: torch.Tensor, wv: torch.Tensor) -> torch.Tensor:
    """``f_r cos_i`` of the Cook-Torrance model with correlated Smith G2 (:mod:`roughtorch.brdf.microfacet`)."""
    eps = bk.eps
    cos_i = wn.clamp_min(eps)
    inv = torch.rsqrt((2.0 * wv).add_(2.0).clamp_min_(bk.tiny))  # 1 / |w + v|
    hx, hy = _lin(*bk.su, m, p).mul_(inv), _lin(*bk.sv, m, p).mul_(inv)
    hz = (cos_i + bk.cos_o).mul_(inv).clamp_min_(eps)
    x_i, y_i = _lin(*bk.t, m, p), _lin(*bk.b, m, p)
    if bk.model == "beckmann":
        d = _beckmann_d(hx, hy, hz, bk.au, bk.av, bk.log_cut)
        li = _beckmann_lambda(x_i, y_i, cos_i, bk.au, bk.av, bk.log_cut)
    else:
        d = ggx_d(hx, hy, hz, bk.au, bk.av)
        li = ggx_lambda(x_i, y_i, cos_i, bk.au, bk.av)
    return d.div_(li.add_(bk.lam_o1)).div_(cos_i).mul_(wn.clamp_min(0.0))


def _radial_nodes(nr: int, dtype: torch.dtype, dev) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Radial nodes ``x = 1 - (1 - u)^2`` (``dtype``) of ``nr`` Gauss-Legendre ``u`` on [0, 1], the float64
    weights ``g = w_u dx/du`` and ``log g`` (``dtype``)."""
    gx, gw = gauss_legendre01(nr)
    u = torch.tensor(gx, dtype=torch.float64, device=dev)
    x = (1 - (1 - u) ** 2).to(dtype)
    g = torch.tensor(gw, dtype=torch.float64, device=dev) * 2 * (1 - u)  # w_u dx/du
    return x, g, g.log().to(dtype)


def _local_moments(S: torch.Tensor, trig: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local-frame ``(M0 (B,), M1 (B, 3), M2 (B, 3, 3))`` from the node sums ``S (B, 5, A)`` of
    ``q x (1, p, m, p m, m^2)`` per azimuth and ``trig (A, 5) = (cos, sin, cos^2, cos sin, sin^2)``."""
    S0, Sp, Sm, Spm, Smm = S.unbind(1)
    Spp = Sm - Smm  # p^2 = m (1 - m)
    l0 = S0.sum(-1)
    a_s = (2.0 * Sp) @ trig[:, :2]  # sin(rho) (cos, sin)
    a_ss = (4.0 * Spp) @ trig[:, 2:]  # sin^2(rho) (cos^2, cos sin, sin^2)
    a_sc = (2.0 * Sp - 4.0 * Spm) @ trig[:, :2]  # sin(rho) cos(rho) (cos, sin)
    lz = l0 - 2.0 * Sm.sum(-1)
    lzz = l0 - 4.0 * Sm.sum(-1) + 4.0 * Smm.sum(-1)
    l1 = torch.stack([a_s[:, 0], a_s[:, 1], lz], -1)
    l2 = torch.stack([
        torch.stack([a_ss[:, 0], a_ss[:, 1], a_sc[:, 0]], -1),
        torch.stack([a_ss[:, 1], a_ss[:, 2], a_sc[:, 1]], -1),
        torch.stack([a_sc[:, 0], a_sc[:, 1], lzz], -1),
    ], -2)
    return l0, l1, l2


def _block_rows(nodes: int, chunk: int, dev: torch.device) -> tuple[int, int]:
    """``(sub, block)``: pixel rows per node array and per worker block for ``nodes`` nodes per pixel."""
    if dev.type == "cpu":
        sub = max(1, (_GRAIN - 1) // nodes)  # rows per node array: below the intra-op grain size
        return sub, min(chunk, max(sub, _BLOCK_PIXELS // sub * sub))
    return chunk, chunk  # accelerators: few large kernels, one host thread


def _run_blocks(run, npix: int, block: int, dev: torch.device):
    """``run(start) -> (rows, M0, M1, M2)`` over the blocks (a thread pool on the CPU), gathered into
    ``M0 (Np,)``, ``M1 (Np, 3)``, ``M2 (Np, 3, 3)`` float64."""
    starts = range(0, npix, block)
    workers = torch.get_num_threads() if dev.type == "cpu" else 1
    if workers > 1 and len(starts) > 1:
        with ThreadPoolExecutor(min(workers, len(starts))) as ex:
            results = list(ex.map(run, starts))
    else:
        results = [run(s) for s in starts]
    f64 = torch.float64
    m0 = torch.zeros(npix, dtype=f64, device=dev)
    m1 = torch.zeros(npix, 3, dtype=f64, device=dev)
    m2 = torch.zeros(npix, 3, 3, dtype=f64, device=dev)
    for rows, l0, s1, s2 in results:
        m0[rows], m1[rows], m2[rows] = l0, s1, s2
    return m0, m1, m2


def lobe_moments(
    model: str,
    centre: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    tangent: torch.Tensor,
    params: Mapping[str, torch.Tensor],
    scale: torch.Tensor,
    rule: QuadratureRule = DEFAULT_RULE,
    dtype: torch.dtype = torch.float32,
    cone_axis: torch.Tensor | None = None,
    cos_half: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Moments ``M0, M1, M2`` of ``R(w) = f_r(w, v) max(0, n.w)`` for a fused model (module docstring).

    Args:
        model: ``"ward"``, ``"beckmann"`` or ``"ggx"`` (registry names; microfacet with correlated Smith G2).
        centre: ``(Np, 3)`` rule centres (the mirror directions); normal, view, tangent: ``(Np, 3)`` unit
            vectors (the tangent is orthogonalised against the normal).
        params: ``alpha_u``, ``alpha_v`` ``(Np,)`` and optionally ``f0`` or (microfacet) ``ior`` ``(Np,)``.
        scale: ``(Np,)`` radial lobe scale of the rule (radians).
        rule, cone_axis ``(Np, 3)``, cos_half: as :func:`~roughtorch.sim.quadrature.integrate_moments`.
        dtype: working precision of the node arithmetic (per-pixel coefficients and sums are float64).

    Returns:
        ``M0 (Np,)``, ``M1 (Np, 3)``, ``M2 (Np, 3, 3)`` in float64 (stage frame).

    Raises:
        RoughtorchError: a model or parameter set that is not fused, or both ``f0`` and ``ior``.

    Examples:
        >>> z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)  # normal = view = mirror direction
        >>> x = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
        >>> a = torch.tensor([0.2], dtype=torch.float64)
        >>> m0, m1, m2 = lobe_moments("ward", z, z, z, x, {"alpha_u": a, "alpha_v": a}, 2 * a,
        ...                           QuadratureRule(16, 32), torch.float64)
        >>> round(m0.item(), 3), tuple(m2.shape)  # the Ward albedo of sim.reflectance_moments at normal incidence
        (0.895, (1, 3, 3))
    """
    if not fused_supported(model, params):
        raise RoughtorchError(f"lobe_moments: model {model!r} with parameters {sorted(params)} is not fused; "
                              f"expected one of {FUSED_MODELS} with alpha_u, alpha_v and optional f0/ior")
    if "f0" in params and "ior" in params:
        raise RoughtorchError("fresnel: give f0 (Schlick) or ior (dielectric), not both")
    f64 = torch.float64
    dev = centre.device
    npix = centre.shape[0]
    na, nr = rule.n_azimuth, rule.n_radial
    phi = (torch.arange(na, dtype=f64, device=dev) + 0.5) * (2 * math.pi / na)
    cosphi, sinphi = torch.cos(phi), torch.sin(phi)
    trig = torch.stack([cosphi, sinphi, cosphi * cosphi, cosphi * sinphi, sinphi * sinphi], -1)  # (A, 5)
    x, g, log_g = _radial_nodes(nr, dtype, dev)
    n_int = 1 if cone_axis is None else 2
    nodes = n_int * na * nr
    sub, block = _block_rows(nodes, rule.chunk, dev)
    p64 = {k: v.to(f64) for k, v in params.items()}
    c64, n64, v64, t64, s64 = (a.to(f64) for a in (centre, normal, view, tangent, scale))
    ax64 = None if cone_axis is None else cone_axis.to(f64)

    def run(start: int):
        rows = slice(start, min(start + block, npix))
        bk = _Block(model, c64[rows], n64[rows], v64[rows], t64[rows], {k: v[rows] for k, v in p64.items()},
                    s64[rows], cosphi, sinphi, None if ax64 is None else ax64[rows], cos_half, dtype)
        hs_all = (s64[rows, None] * 0.5 / g).to(dtype)[:, None, None, :]  # (B, 1, 1, R)
        sums = []
        for s0 in range(0, rows.stop - rows.start, sub):
            sl = slice(s0, min(s0 + sub, rows.stop - rows.start))
            part = bk.rows(sl)
            sums.append(_node_sums(part, x, log_g, hs_all[sl]))
        l0, l1, l2 = _local_moments(torch.cat(sums, 0), trig)
        s1, s2 = local_to_stage(c64[rows], l1, l2)
        return rows, l0, s1, s2

    return _run_blocks(run, npix, block, dev)
