"""Per-pixel refinement of model parameters, normal and tangent against the measured responses.

The paper's future work (§7: the estimates as the starting point of an off-line optimisation).  Per pixel the
unknowns are ``log a_u, log a_v``, two normal tilts and the tangent's rotation (the albedo is the closed-form
least-squares scale); the data term is ``sum_p (I_p - rho I^_p)^2 / sum_p I_p^2`` on the luminance responses
of the forward model ``I_p = rho (c_p M0 + b_p . M1 + tr(A_p M2))`` (paper eqs. 4-6), its moments from the
lobe-adapted quadrature of :mod:`roughtorch.lobe_rule` (continuous and cone emitters) or the LED sums.
``method="lm"`` (default): batched Levenberg-Marquardt, steps kept only when they lower the pixel's data term
(no pixel ends worse than its start); ``method="adam"``: the previous optimiser (:mod:`roughtorch.refine_adam`).
Per-pixel quantities float64, node arithmetic in the dtype of ``measured``; not exported to ONNX.

The optimiser's details, the Ward Jacobian, the measured accuracy of the responses (``tests/test_refine.py``)
and the speed (``scripts/bench_refine.py``) are in ``docs/refinement.md``.

References:
    Ghosh et al. 2009 (EGSR), §7 and eqs. 4-6; Marquardt 1963 (SIAM J. Appl. Math.); Walter 2005, Notes on
    the Ward BRDF (PCG-05-06).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ._checks import validate_choice
from .errors import ShapeError
from .lobe_rule import (
    DEFAULT_N_AZIMUTH,
    DEFAULT_N_RADIAL,
    SUB_BLOCK,
    LobeRule,
    lobe_rule,
    monomial_sums,
    node_linear,
    response_constants,
    response_matrix,
    unit_rows,
)
from .mapping import MAPPED_MODELS, model_parameters
from .patterns import PatternSet
from .statistics import branchless_onb, cross, dot, luminance, safe_normalize
from .threads import map_in_workers

__all__ = ["DEFAULT_N_AZIMUTH", "DEFAULT_N_RADIAL", "RefineReport", "forward_responses", "refine", "refine_pixels"]

ALPHA_RANGE = (1e-3, 1.0)
_HEAVY_TAILS = frozenset({"ggx"})  # lobes with algebraic tails: no truncation
_GAIN_TOL = 1e-4  # a pixel stops when the Gauss-Newton model predicts less relative gain
_MAX_REJECTS = 3  # ... or after this many rejected steps in a row
_LM_BLOCK = 16384  # the most pixels per LM worker task: the per-iteration dispatch (a few ms, also while only
# a few slow pixels are left) is shared by more pixels; memory per task ~2 kB per pixel plus one node sub-block
_FD_STEP = 1e-6


@dataclass
class RefineReport:
    """Convergence report: data term at the start and the end (medians over pixels), the fraction of pixels
    improved, the number of iterations, and the per-pixel final/initial loss ``(N,)``.  ``mean_iterations``:
    optimiser iterations actually run per pixel (LM stops converged pixels early).

    Examples:
        >>> rep = RefineReport(60, 1e-3, 1e-6, 1.0, torch.tensor([1e-3]), torch.tensor([1e-6]), mean_iterations=6.0)
        >>> rep.as_dict()
        {'iterations': 60, 'initial_median': 0.001, 'final_median': 1e-06, 'improved_fraction': 1.0}
    """

    iterations: int
    initial_median: float
    final_median: float
    improved_fraction: float
    initial: torch.Tensor
    final: torch.Tensor
    mean_iterations: float = 0.0

    def as_dict(self) -> dict:
        return {"iterations": self.iterations, "initial_median": self.initial_median,
                "final_median": self.final_median, "improved_fraction": self.improved_fraction}


# ------------------------------------------------------------------------------------------ forward model

def _ward_nodes(wn, X, Y, wt, cos_o, au, av, vt, vb, jac: bool) -> torch.Tensor:
    """Ward node values and their parameter derivatives (``docs/refinement.md``).

    ``wn = n.w``, ``X = s.t / a_u``, ``Y = s.b / a_v`` and the weights ``wt`` are node arrays ``(N, A, K)``
    (consumed); ``cos_o, au, av, vt = v.t, vb = v.b`` per pixel, broadcasting.  Returns ``(J, N, A, K)``:
    ``J = 1`` (value) or 6 (value and the node-dependent parts of the 5 derivatives times the value; the
    per-pixel parts are added on the responses), written into one buffer (no stacking copies) whose rows are
    contiguous (in-place arithmetic on a strided row is ~10x slower on CPU).
    """
    shape = torch.broadcast_shapes(wn.shape, X.shape, Y.shape)
    Q = torch.empty((6 if jac else 1,) + tuple(shape), dtype=wn.dtype, device=wn.device)
    iz = torch.add(wn, cos_o).clamp_min_(1e-6).reciprocal_()  # 1 / s.n (s.n > 0 on a valid pixel's nodes)
    xs, ys = X * iz, Y * iz
    xs2 = torch.mul(xs, xs, out=Q[1]) if jac else xs * xs
    ys2 = torch.mul(ys, ys, out=Q[2]) if jac else ys * ys
    E = xs2 + ys2
    q = torch.clamp_max(E, 40.0, out=Q[0]).neg_().exp_().mul_(wn.clamp_min(0.0).sqrt_()).mul_(wt)
    if not jac:
        return Q
    iw = wn.clamp_min_(1e-12).reciprocal_().mul_(0.5)  # 1 / (2 n.w)
    # tilts: 2 (X/Z) (1/a + E a) + (w.t) / (2 n.w), w.t = a_u X - v.t (per-pixel parts added on the responses)
    torch.mul(E, 2.0 * au, out=Q[3]).add_(2.0 / au).mul_(xs).add_(X.mul_(au).sub_(vt).mul_(iw)).mul_(q)
    torch.mul(E, 2.0 * av, out=Q[4]).add_(2.0 / av).mul_(ys).add_(Y.mul_(av).sub_(vb).mul_(iw)).mul_(q)
    torch.mul(xs, ys, out=Q[5]).mul_(2.0 * (au / av - av / au)).mul_(q)
    xs2.mul_(2.0).mul_(q)
    ys2.mul_(2.0).mul_(q)
    return Q


def _retract(n, t, au, av, delta):
    """Apply a step ``delta (N, 5)`` of the local chart (log a_u, log a_v, tilt to t, tilt to b, rotation about
    n): roughness scaled by ``exp``, ``(n, t)`` rotated by ``exp([w]x)``, ``w = d_t b - d_b t + d_r n``."""
    b = torch.linalg.cross(n, t)
    w = delta[:, 2:3] * b - delta[:, 3:4] * t + delta[:, 4:5] * n
    th = torch.sqrt((w * w).sum(-1, keepdim=True))
    k = w / th.clamp_min(1e-300)
    ct, st = torch.cos(th), torch.sin(th)

    def rot(x):
        return x * ct + torch.linalg.cross(k, x) * st + k * dot(k, x, keepdim=True) * (1.0 - ct)

    n2 = unit_rows(rot(n))
    t2 = rot(t)
    t2 = unit_rows(t2 - dot(t2, n2, keepdim=True) * n2)
    lo, hi = ALPHA_RANGE
    return n2, t2, (au * torch.exp(delta[:, 0])).clamp(lo, hi), (av * torch.exp(delta[:, 1])).clamp(lo, hi)


def _led_monomials(dirs: torch.Tensor) -> torch.Tensor:
    """Stage-frame monomials ``(L, 9)`` (x, y, z, xx, xy, xz, yy, yz, zz) of the LED directions ``(L, 3)``."""
    x, y, z = dirs.unbind(-1)
    return torch.stack([x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], -1)


def _sub_blocks(N: int):
    """Slices of :data:`~roughtorch.lobe_rule.SUB_BLOCK` pixels covering ``N``."""
    return [slice(s, min(N, s + SUB_BLOCK)) for s in range(0, N, SUB_BLOCK)]


def _ward_sums(n, v, t, au, av, cos_o, leds, rule: LobeRule | None, dtype, jac):
    """Monomial sums ``(N, J, 9)`` (float64, :func:`roughtorch.lobe_rule.monomial_sums`; the stage frame for
    LEDs) of the Ward node values of :func:`_ward_nodes`, node sub-block by sub-block."""
    b = torch.linalg.cross(n, t)
    vt, vb = dot(v, t), dot(v, b)
    px = lambda z: z.to(dtype)[:, None, None]  # noqa: E731
    pix = (px(cos_o.clamp_min(1e-6)), px(au), px(av), px(vt), px(vb))
    N = n.shape[0]
    out = torch.empty(N, 6 if jac else 1, 9, dtype=torch.float64, device=n.device)
    if rule is None:
        dirs, wts = leds[0].to(n), leds[1].to(dtype)
        D = torch.stack([n, t, b], 1) @ dirs.T  # (N, 3, L): n.w, t.w, b.w
        Phi = _led_monomials(dirs)
        for sl in _sub_blocks(N):
            wn = D[sl, None, 0].to(dtype)
            X = ((D[sl, 1] + vt[sl, None]) / au[sl, None]).to(dtype)[:, None]
            Y = ((D[sl, 2] + vb[sl, None]) / av[sl, None]).to(dtype)[:, None]
            Q = _ward_nodes(wn, X, Y, wts, *(z[sl] for z in pix), jac)
            out[sl] = Q[:, :, 0].to(torch.float64).transpose(0, 1) @ Phi
        return out
    one, zero = torch.ones_like(vt), torch.zeros_like(vt)
    k, cm, cp = node_linear(torch.stack([n, t, b], 1), rule, torch.stack([zero, vt, vb], 1),  # n.w, X = s.t / a_u,
                            torch.stack([one, 1.0 / au, 1.0 / av], 1))  # Y = s.b / a_v
    c2, s2 = (2.0 * rule.cphi).to(dtype)[..., None], (2.0 * rule.sphi).to(dtype)[..., None]
    for sl in _sub_blocks(N):
        m, p, wt = rule.nodes(sl)
        wn, X, Y = torch.addcmul(k[sl], cm[sl], m[:, None]).addcmul_(cp[sl], p[:, None]).unbind(1)
        Q = _ward_nodes(wn, X, Y, wt, *(z[sl] for z in pix), jac)
        out[sl] = monomial_sums(Q, m, p, c2[sl], s2[sl])
    return out


def _generic_sums(model, n, v, t, au, av, leds, rule: LobeRule | None, jac):
    """Monomial sums ``(N, J, 9)`` of ``f_r max(0, n.w)`` by :func:`roughtorch.brdf.evaluate` on the nodes
    (float64), and with ``jac`` their forward differences for the 5 chart parameters (step :data:`_FD_STEP`)."""
    from .brdf import evaluate

    f64 = torch.float64
    N = n.shape[0]
    states = [(n, t, au, av)]
    for j in range(5 if jac else 0):
        e = torch.zeros(N, 5, dtype=f64, device=n.device)
        e[:, j] = _FD_STEP
        states.append(_retract(n, t, au, av, e))
    prms = [model_parameters(model, a, bb) for _, _, a, bb in states]
    out = torch.empty(N, len(states), 9, dtype=f64, device=n.device)
    if rule is not None:
        c2, s2 = 2.0 * rule.cphi[..., None], 2.0 * rule.sphi[..., None]
    for sl in _sub_blocks(N):
        if rule is None:
            w, wt = leds[0].to(n)[None, None], leds[1].to(n)[None, None]  # (1, 1, L, 3), (1, 1, L)
        else:
            F = rule.F[sl]
            m, p, wt = rule.nodes(sl)
            d = rule.cphi[sl, :, None] * F[:, None, :, 0] + rule.sphi[sl, :, None] * F[:, None, :, 1]  # (n, A, 3)
            w = (1.0 - 2.0 * m.to(f64))[..., None] * F[:, None, None, :, 2] + (2.0 * p.to(f64))[..., None] * d[:, :, None]
            wt = wt.to(f64)
        shp = torch.broadcast_shapes(w.shape, (sl.stop - sl.start, 1, 1, 3))
        we = w.expand(shp)
        vals = []
        for (nn, tt, _, _), prm in zip(states, prms):
            f = evaluate(model, we, v[sl, None, None].expand(shp), nn[sl, None, None].expand(shp),
                         tt[sl, None, None].expand(shp), **{k: x[sl, None, None] for k, x in prm.items()})
            vals.append(f * (we * nn[sl, None, None]).sum(-1).clamp_min(0.0) * wt)
        Q = torch.stack(vals)  # (J, n, A, K)
        if jac:
            Q = torch.cat([Q[:1], (Q[1:] - Q[:1]) / _FD_STEP])
        out[sl] = Q[:, :, 0].transpose(0, 1) @ _led_monomials(leds[0].to(n)) if rule is None else monomial_sums(Q, m, p, c2[sl], s2[sl])
    return out


def _evaluate(model, patterns, n, v, t, au, av, leds, cone, n_radial, n_azimuth, dtype, jac, consts=None):
    """Unit-albedo responses ``f (N, P)`` and, with ``jac``, ``df/dtheta (N, P, 5)`` (float64): the rule's
    per-pixel part for all ``N`` pixels, its nodes in sub-blocks (:mod:`roughtorch.lobe_rule`); ``consts``:
    :func:`roughtorch.lobe_rule.response_constants` of ``patterns`` (built here when not given)."""
    f64 = torch.float64
    N, P = n.shape[0], len(patterns)
    if N == 0:
        z = torch.zeros(0, P, dtype=f64, device=n.device)
        return z, (torch.zeros(0, P, 5, dtype=f64, device=n.device) if jac else None)
    cos_o = dot(n, v)
    valid = (cos_o > 0).to(f64)
    rule = None if leds is not None else lobe_rule(n, v, t, au, av, n_radial, n_azimuth, cone, dtype,
                                                   truncate=model not in _HEAVY_TAILS)
    if model == "ward":
        L = _ward_sums(n, v, t, au, av, cos_o, leds, rule, dtype, jac)
    else:
        L = _generic_sums(model, n, v, t, au, av, leds, rule, jac)
    consts = response_constants(patterns, f64, n.device) if consts is None else consts
    T = response_matrix(consts, torch.eye(3, dtype=f64, device=n.device)[None] if rule is None else rule.F)
    f = torch.matmul(L, T)  # (N, J, P)
    if model == "ward":
        co = cos_o.clamp_min(1e-6)
        if jac:  # per-pixel parts of d log q: -1 (1 / a_u a_v), -(v.t) / (2 n.v), -(v.b) / (2 n.v)
            b = torch.linalg.cross(n, t)
            gc = torch.stack([-torch.ones_like(co), -torch.ones_like(co), -0.5 * dot(v, t) / co,
                              -0.5 * dot(v, b) / co, torch.zeros_like(co)], -1)  # (N, 5)
            f[:, 1:].addcmul_(gc[..., None], f[:, :1])
        k = valid / (4.0 * math.pi * au * av * torch.sqrt(co))
    else:
        k = valid
    f = f * k[:, None, None]
    return f[:, 0], (f[:, 1:].transpose(1, 2) if jac else None)


def _parallel(fn, n_items: int, block: int, device: torch.device):
    """``fn(slice)`` over blocks of ``block`` items on single-threaded torch workers
    (:func:`roughtorch.threads.map_in_workers`; torch releases the GIL inside kernels).  One fork/join per
    elementwise op on these small per-pixel arrays costs more than the arithmetic, and far more on a loaded
    machine (measured on 2 shared cores: a 4096-pixel retraction 9.6 ms median single-threaded, 143 ms with 2
    intra-op threads).  Results do not depend on the thread count."""
    slices = [slice(s, min(n_items, s + block)) for s in range(0, n_items, block)]
    return map_in_workers(fn, slices, None if device.type == "cpu" else 1)


def _projected(f, Jf, y, ynorm):
    """Variable projection of the albedo: ``rho = f.y / f.f``, data term ``|rho f - y|^2 / |y|^2`` and the
    residual and its Jacobian ``(N, P)``, ``(N, P, 5)`` (scaled by ``1 / |y|``)."""
    tiny = torch.finfo(torch.float64).tiny
    ff = (f * f).sum(-1).clamp_min(tiny)
    rho = (f * y).sum(-1) / ff
    r = rho[:, None] * f - y
    loss = (r * r).sum(-1) / ynorm
    if Jf is None:
        return rho, loss, None, None
    drho = (Jf * (y - 2.0 * rho[:, None] * f)[..., None]).sum(1) / ff[:, None]  # (J^T y - 2 rho J^T f) / f.f
    Jr = rho[:, None, None] * Jf + f[..., None] * drho[:, None, :]
    s = torch.rsqrt(ynorm)
    return rho, loss, r * s[:, None], Jr * s[:, None, None]



def forward_responses(patterns: PatternSet, model, n, v, t, au, av, leds=None, n_radial=DEFAULT_N_RADIAL,
                      n_azimuth=DEFAULT_N_AZIMUTH, cone=None):
    """Unit-albedo responses ``(N, P)`` of per-pixel lobes (module docstring): the lobe-adapted rule with
    ``n_radial x n_azimuth`` nodes (``cone`` a :class:`~roughtorch.patterns.ConeEmitter` for limited
    coverage), or for a stage ``leds = (dirs (L, 3), weights (L,))`` the LED sums.  Float64 per pixel; the
    node arithmetic follows ``n``'s dtype.  Returns float64.

    Examples:
        >>> from roughtorch.patterns import SH_9
        >>> ps = PatternSet.from_specs(SH_9)
        >>> d = torch.float64
        >>> n = torch.tensor([[0.0, 0.0, 1.0]], dtype=d)  # one pixel seen along its normal
        >>> t = torch.tensor([[1.0, 0.0, 0.0]], dtype=d)
        >>> measured = forward_responses(ps, "ward", n, n, t, torch.tensor([0.2], dtype=d), torch.tensor([0.1], dtype=d))
        >>> measured.shape, measured.dtype
        (torch.Size([1, 9]), torch.float64)
        >>> round(float(measured[0, 0]), 3)  # sh:0,0 (constant) response of a unit-albedo Ward lobe
        0.932
        >>> bool(measured[0, 1] == measured[0, 3])  # sh:1,-1 and sh:1,1 alike: the lobe is centred on z
        True
    """
    f64 = torch.float64
    n64, _ = safe_normalize(n.detach().to(f64))
    v64, t64 = v.detach().to(f64), t.detach().to(f64)
    t64, _ = safe_normalize(t64 - dot(t64, n64, keepdim=True) * n64)
    lo, hi = ALPHA_RANGE
    f, _ = _evaluate(model, patterns, n64, v64, t64, au.detach().to(f64).clamp(lo, hi), av.detach().to(f64).clamp(lo, hi),
                     leds, cone, n_radial, n_azimuth, n.dtype, False)
    return f


# ------------------------------------------------------------------------------------------ optimiser
def _lm_step(Ja, ra, lam):
    """The damped Gauss-Newton step ``(n, 5)`` of each active pixel (capped at 0.5) and its predicted gain
    ``(n,)`` from the residual Jacobians ``Ja (n, P, 5)``, residuals ``ra (n, P)`` and damping ``lam (n,)``."""
    Jt = Ja.transpose(1, 2)
    A = torch.matmul(Jt, Ja)  # J^T J (n, 5, 5)
    g = torch.matmul(Jt, ra[..., None])[..., 0]  # J^T r
    dg = A.diagonal(dim1=-2, dim2=-1)
    D = dg + 1e-9 * dg.amax(-1, keepdim=True) + 1e-30
    delta, info = torch.linalg.solve_ex(torch.diag_embed(lam[:, None] * D).add_(A), -g)
    delta = torch.where((info == 0)[:, None] & torch.isfinite(delta).all(-1, keepdim=True), delta, 0.0)
    delta = delta * (0.5 / delta.abs().amax(-1, keepdim=True).clamp_min(0.5))  # at most 0.5 (log a, radians)
    pred = -(g * delta).sum(-1) - 0.5 * (A * delta[:, :, None] * delta[:, None, :]).sum((1, 2))  # GN model gain
    return delta, pred


def _refine_lm(patterns, model, y, v, n, t, au, av, leds, cone, iterations, n_radial, n_azimuth, dtype):
    """Batched Levenberg-Marquardt (``docs/refinement.md``); all inputs float64.  Returns the final state, albedo,
    initial and final data terms and the iterations run per pixel.

    The optimiser state is kept for the active pixels only (compacted when pixels finish; a finished pixel's
    best iterate is written out then).  A pixel finishes before its trial evaluation when the Gauss-Newton
    model of the step it would try promises less than :data:`_GAIN_TOL` of its data term (with mild damping,
    ``lambda <= 1``), after :data:`_MAX_REJECTS` rejected steps in a row, at a zero data term, or at
    ``iterations``."""
    f64 = torch.float64
    N = y.shape[0]
    ynorm = (y * y).sum(-1).clamp_min(torch.finfo(f64).tiny)
    consts = response_constants(patterns, f64, y.device)
    f, Jf = _evaluate(model, patterns, n, v, t, au, av, leds, cone, n_radial, n_azimuth, dtype, True, consts)
    rho, loss, r, Jr = _projected(f, Jf, y, ynorm)
    l_init = loss.clone()
    out = [n.clone(), t.clone(), au.clone(), av.clone(), rho, loss.clone(), torch.zeros(N, dtype=torch.long,
                                                                                        device=y.device)]
    # active-pixel state: index, n, t, a_u, a_v, rho, loss, iterations, y, |y|^2, v, lambda, rejects, r, Jr
    S = [torch.arange(N, device=y.device), n, t, au, av, rho, loss, out[6].clone(), y, ynorm, v,
         torch.full((N,), 1e-3, dtype=f64, device=y.device), torch.zeros(N, dtype=torch.long, device=y.device), r, Jr]
    for it in range(iterations + 1):
        idx, n, t, au, av, rho, loss, used, ya, yn, va, lam, rej, ra, Ja = S
        if idx.numel() == 0:
            break
        delta, pred = _lm_step(Ja, ra, lam)
        # finished: the mildly damped Gauss-Newton step promises almost nothing, steps keep failing, or the last
        done = ((pred <= _GAIN_TOL * loss) & (lam <= 1.0)) | (rej >= _MAX_REJECTS) | (loss <= 1e-28)
        if it == iterations:
            done = torch.ones_like(done)
        if bool(done.any()):
            di = idx[done]
            for o, x in zip(out, (n, t, au, av, rho, loss, used)):
                o[di] = x[done]
            keep = torch.nonzero(~done)[:, 0]
            S = [x.index_select(0, keep) for x in S]
            delta, pred = delta.index_select(0, keep), pred.index_select(0, keep)
            idx, n, t, au, av, rho, loss, used, ya, yn, va, lam, rej, ra, Ja = S
            if idx.numel() == 0:
                break
        n2, t2, au2, av2 = _retract(n, t, au, av, delta)
        f2, J2 = _evaluate(model, patterns, n2, va, t2, au2, av2, leds, cone, n_radial, n_azimuth, dtype, True, consts)
        rho2, loss2, r2, Jr2 = _projected(f2, J2, ya, yn)
        ok = torch.isfinite(loss2) & (loss2 < loss)
        o1, o2 = ok[:, None], ok[:, None, None]
        S = [idx, torch.where(o1, n2, n), torch.where(o1, t2, t), torch.where(ok, au2, au), torch.where(ok, av2, av),
             torch.where(ok, rho2, rho), torch.where(ok, loss2, loss), used + 1, ya, yn, va,
             torch.where(ok, (lam / 3.0).clamp_min(1e-12), lam * 5.0), torch.where(ok, 0, rej + 1),
             torch.where(o1, r2, ra), torch.where(o2, Jr2, Ja)]
    n, t, au, av, rho, loss, used = out
    return n, t, au, av, rho, l_init, loss, used


def _check_inputs(patterns: PatternSet, model, measured, view, normal, tangent, a_u, a_v) -> None:
    """Typed errors (:class:`~roughtorch.errors.ShapeError`, a ``ValueError``) for :func:`refine_pixels`'s
    arguments."""
    validate_choice(model, MAPPED_MODELS, "model")
    if measured.dim() != 2 or measured.shape[1] != len(patterns):
        raise ShapeError(f"measured: expected (N, {len(patterns)}), got {tuple(measured.shape)}")
    N = measured.shape[0]
    for name, x, shp in (("view", view, (N, 3)), ("normal", normal, (N, 3)), ("tangent", tangent, (N, 3)),
                         ("a_u", a_u, (N,)), ("a_v", a_v, (N,))):
        if tuple(x.shape) != shp:
            raise ShapeError(f"{name}: expected {shp}, got {tuple(x.shape)}")


def _start_state(model, measured, view, normal, tangent, a_u, a_v):
    """Float64 start: responses ``y`` (NaN -> 0), unit view and normal, the tangent made orthonormal to the
    normal (any where it is parallel), roughness clamped to :data:`ALPHA_RANGE` (NaN -> 0.1)."""
    f64 = torch.float64
    y = torch.nan_to_num(measured.detach().to(f64))
    v64, _ = safe_normalize(view.detach().to(f64))
    n0, _ = safe_normalize(normal.detach().to(f64))
    t0 = tangent.detach().to(f64)
    t0, tl = safe_normalize(t0 - dot(t0, n0, keepdim=True) * n0)
    t0 = torch.where((tl > 1e-6)[:, None], t0, branchless_onb(n0)[0])  # a tangent parallel to n: any
    lo, hi = ALPHA_RANGE
    au0 = torch.nan_to_num(a_u.detach().to(f64), nan=0.1).clamp(lo, hi)
    av0 = torch.nan_to_num(a_v.detach().to(f64), nan=0.1).clamp(lo, hi)
    return y, v64, n0, t0, au0, au0 if model == "blinn_phong" else av0


# long: argument handling for two optimisers and the report; 28-line docstring with an Example
def refine_pixels(
    patterns: PatternSet,
    model: str,
    measured: torch.Tensor,
    view: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    a_u: torch.Tensor,
    a_v: torch.Tensor,
    leds: tuple[torch.Tensor, torch.Tensor] | None = None,
    iterations: int = 60,
    lr: float = 0.01,
    n_radial: int | None = None,
    n_azimuth: int | None = None,
    cone=None,
    method: str = "lm",
) -> tuple[dict[str, torch.Tensor], RefineReport]:
    """Refine ``N`` pixels.

    Args:
        measured: ``(N, P)`` specular responses (luminance); view, normal, tangent ``(N, 3)``; a_u, a_v ``(N,)``
            start values (e.g. from :func:`roughtorch.mapping.apply_mapping`).
        iterations: the most optimiser iterations per pixel (LM: one forward model and Jacobian each).
        lr: Adam's step (``method="adam"`` only).
        n_radial, n_azimuth: rule nodes (default :data:`DEFAULT_N_RADIAL` x :data:`DEFAULT_N_AZIMUTH` for LM,
            24 x 32 mirror-centred nodes for Adam).
        method: ``"lm"`` (batched Levenberg-Marquardt, ``docs/refinement.md``) or ``"adam"`` (the previous
            first-order optimiser, :mod:`roughtorch.refine_adam`).
    Returns:
        ``({"a_u", "a_v", "normal", "tangent", "albedo", "loss"}, report)`` with the best iterate per pixel
        (``a_u >= a_v``; the tangent is the ``a_u`` direction).

    Examples:
        >>> from roughtorch.examples import example_ward_responses
        >>> ps, measured, n, t = example_ward_responses()  # SH_9 responses of Ward (0.2, 0.1) seen along its normal
        >>> d = torch.float64
        >>> out, rep = refine_pixels(ps, "ward", measured, n, n, t, torch.tensor([0.3], dtype=d), torch.tensor([0.15], dtype=d))
        >>> round(float(out["a_u"]), 6), round(float(out["a_v"]), 6), round(float(out["albedo"]), 6)  # the truth back
        (0.2, 0.1, 1.0)
        >>> rep.final_median < 1e-20 < rep.initial_median, rep.improved_fraction
        (True, 1.0)
    """
    _check_inputs(patterns, model, measured, view, normal, tangent, a_u, a_v)
    if method == "adam":
        from .refine_adam import refine_adam

        out, fields = refine_adam(patterns, model, measured, view, normal, tangent, a_u, a_v, leds, iterations, lr,
                                  24 if n_radial is None else n_radial, 32 if n_azimuth is None else n_azimuth, cone)
        return out, RefineReport(*fields)
    if method != "lm":
        raise ShapeError(f"method: expected 'lm' or 'adam', got {method!r}")
    f64, N = torch.float64, measured.shape[0]
    nr = DEFAULT_N_RADIAL if n_radial is None else int(n_radial)
    na = DEFAULT_N_AZIMUTH if n_azimuth is None else int(n_azimuth)
    y, v64, n0, t0, au0, av0 = _start_state(model, measured, view, normal, tangent, a_u, a_v)
    dtype = measured.dtype if measured.dtype in (torch.float32, torch.float64) else f64

    def run(sl):
        return _refine_lm(patterns, model, y[sl], v64[sl], n0[sl], t0[sl], au0[sl], av0[sl], leds, cone,
                          int(iterations), nr, na, dtype)

    threads = max(1, torch.get_num_threads())
    parts = _parallel(run, N, max(64, min(_LM_BLOCK, -(-N // threads))), y.device)
    if parts:
        n, t, au, av, rho, l_init, loss, used = (torch.cat(z) for z in zip(*parts))
    else:
        n, t, au, av, rho, l_init, loss, used = n0, t0, au0, av0, au0 * 0, au0 * 0, au0 * 0, au0.long()
    if model == "blinn_phong":
        av = au
    report = RefineReport(int(iterations), float(l_init.median()) if N else float("nan"),
                          float(loss.median()) if N else float("nan"),
                          float((loss < l_init).to(f64).mean()) if N else 0.0, l_init, loss,
                          float(used.to(f64).mean()) if N else 0.0)
    dt = measured.dtype if measured.is_floating_point() else f64
    out = {"a_u": torch.maximum(au, av).to(dt), "a_v": torch.minimum(au, av).to(dt), "normal": n.to(dt),
           "tangent": torch.where((au >= av)[:, None], t, cross(n, t)).to(dt), "albedo": rho.to(dt),
           "loss": loss.to(dt)}
    return out, report


def refine(
    maps: dict[str, torch.Tensor],
    specular: torch.Tensor,
    patterns: PatternSet,
    view: torch.Tensor,
    model: str,
    leds: tuple[torch.Tensor, torch.Tensor] | None = None,
    iterations: int = 60,
    lr: float = 0.01,
    cone=None,
    method: str = "lm",
) -> tuple[dict[str, torch.Tensor], RefineReport]:
    """Refine the output of :func:`roughtorch.mapping.apply_mapping` against specular responses ``(B, P, C, H, W)``.

    Only pixels with ``mapping_mask > 0`` (or all, without it) are refined; returns a new maps dict with
    ``brdf_<model>``, ``surface_normal``, ``surface_tangent`` updated and ``refine_loss`` ``(B, 1, H, W)``.
    ``method``: as :func:`refine_pixels`.

    Examples:
        >>> from roughtorch.examples import example_ward_responses
        >>> ps, measured, n, t = example_ward_responses()  # SH_9 responses of Ward (0.2, 0.1) seen along its normal
        >>> d = torch.float64
        >>> maps = {"brdf_ward": torch.tensor([0.3, 0.15], dtype=d).reshape(1, 2, 1, 1),  # a mapping's start
        ...         "surface_normal": n.reshape(1, 3, 1, 1), "surface_tangent": t.reshape(1, 3, 1, 1)}
        >>> spec = measured.reshape(1, 9, 1, 1, 1).expand(1, 9, 3, 1, 1)  # (B, P, C, H, W), grey
        >>> res, rep = refine(maps, spec, ps, n.reshape(1, 3, 1, 1), "ward")
        >>> [round(v, 6) for v in res["brdf_ward"].flatten().tolist()], sorted(res)
        ([0.2, 0.1], ['brdf_ward', 'refine_loss', 'surface_normal', 'surface_tangent'])
    """
    from .brdf import MODELS

    key = f"brdf_{model}"
    for k in (key, "surface_normal", "surface_tangent"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r}: run roughtorch.mapping.apply_mapping first")
    if specular.dim() != 5:
        raise ShapeError(f"specular: expected (B, P, C, H, W), got {tuple(specular.shape)}")
    B, P, _, H, W = specular.shape
    if P != len(patterns):
        raise ShapeError(f"specular: expected {len(patterns)} responses, got {P}")
    lum = luminance(specular, 2).permute(0, 2, 3, 1).reshape(-1, P)
    v = view.to(lum).expand(B, 3, H, W).permute(0, 2, 3, 1).reshape(-1, 3)
    vec = lambda k: maps[k].to(lum).permute(0, 2, 3, 1).reshape(-1, 3)  # noqa: E731
    prm = maps[key].to(lum).permute(0, 2, 3, 1).reshape(-1, maps[key].shape[1])
    names = MODELS[model].params
    if model in ("ward", "beckmann", "ggx"):
        au, av = prm[:, 0], prm[:, 1]
    elif model == "blinn_phong":
        au = av = torch.sqrt(2.0 / (prm[:, 0].clamp_min(0.0) + 2.0))
    else:
        au, av = (torch.sqrt(2.0 / (prm[:, i].clamp_min(0.0) + 2.0)) for i in range(2))
    sel = (maps["mapping_mask"].reshape(-1) > 0) if "mapping_mask" in maps else torch.ones_like(au, dtype=torch.bool)
    idx = torch.nonzero(sel)[:, 0]
    out, report = refine_pixels(patterns, model, lum[idx], v[idx], vec("surface_normal")[idx], vec("surface_tangent")[idx],
                                au[idx], av[idx], leds, iterations, lr, cone=cone, method=method)
    res = dict(maps)
    new_prm = prm.clone()
    p2 = model_parameters(model, out["a_u"], out["a_v"])
    new_prm[idx] = torch.stack([p2[k] for k in names], -1).to(new_prm)
    nn_, tt_ = vec("surface_normal").clone(), vec("surface_tangent").clone()
    nn_[idx], tt_[idx] = out["normal"].to(nn_), out["tangent"].to(tt_)
    loss = torch.zeros_like(au)
    loss[idx] = out["loss"].to(loss)
    img = lambda x, k: x.reshape(B, H, W, k).permute(0, 3, 1, 2).to(maps[key].dtype)  # noqa: E731
    res[key] = img(new_prm, len(names))
    res["surface_normal"] = img(nn_, 3)
    res["surface_tangent"] = img(tt_, 3)
    res["refine_loss"] = img(loss, 1)
    return res, report

