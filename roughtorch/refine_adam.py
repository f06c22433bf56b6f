"""The previous first-order refinement optimiser, kept for comparison (``scripts/bench_refine.py`` runs both).

Adam (Kingma & Ba 2015) on the autograd gradient of the data term of :mod:`roughtorch.refine`, with the
forward model on the mirror-centred rule of :func:`roughtorch.render.mirror_quadrature` (cone emitters as a
node mask) or the LED sums; the best iterate per pixel is kept, so no pixel ends worse than its start.
Reached through :func:`roughtorch.refine.refine_pixels` with ``method="adam"``.
"""
from __future__ import annotations

import torch

from .mapping import model_parameters
from .moments import responses_from_moments
from .patterns import PatternSet
from .render import mirror_quadrature
from .statistics import branchless_onb, safe_normalize

__all__ = ["refine_adam"]


def _moments_mirror(model, n, v, t, au, av, leds, n_radial, n_azimuth, cone=None):
    """Unit-albedo moments ``M0 (N,)``, ``M1 (N, 3)``, ``M2 (N, 3, 3)`` of the lobe (times a cone emitter's
    support ``cone.support(w)`` where given)."""
    from .brdf import evaluate

    prm = model_parameters(model, au, av)
    if leds is None:
        scale = (torch.minimum(au, av).detach() * (n * v).sum(-1).detach().clamp(0.1, 1.0)).clamp(2e-3, 1.0)
        w, wt = mirror_quadrature(n[:, None, None], v[:, None, None], scale[:, None, None], n_radial, n_azimuth)
        w, wt = w[:, :, 0, 0], wt[:, :, 0, 0]  # (N, K, 3), (N, K)
    else:
        dirs, wts = leds
        w = dirs.to(n)[None].expand(n.shape[0], -1, -1)
        wt = wts.to(n)[None].expand(n.shape[0], -1)
    f = evaluate(model, w, v[:, None].expand_as(w), n[:, None].expand_as(w), t[:, None].expand_as(w),
                 **{k: p[:, None] for k, p in prm.items()})
    R = f * (w * n[:, None]).sum(-1).clamp_min(0.0) * wt
    if cone is not None:
        R = R * cone.support(w).to(R)
    return R.sum(-1), torch.einsum("nk,nki->ni", R, w), torch.einsum("nk,nki,nkj->nij", R, w, w)


def _forward_mirror(patterns: PatternSet, model, n, v, t, au, av, leds=None, n_radial=24, n_azimuth=32, cone=None):
    """The previous forward model: unit-albedo responses ``(N, P)`` by the mirror-centred rule of
    :func:`roughtorch.render.mirror_quadrature` (cone emitters as a node mask) or the LED sums."""
    m0, m1, m2 = _moments_mirror(model, n, v, t, au, av, leds, n_radial, n_azimuth, cone)
    return responses_from_moments(patterns, m0, m1, m2)


def refine_adam(patterns, model, measured, view, normal, tangent, a_u, a_v, leds, iterations, lr, n_radial,
                 n_azimuth, cone):
    """The previous optimiser: Adam on the autograd gradient, best iterate per pixel (module docstring).

    Returns the refined maps and the fields of :class:`roughtorch.refine.RefineReport` in order (the caller
    builds the report, so this module does not import :mod:`roughtorch.refine`, which imports it).

    Examples:
        >>> from roughtorch.patterns import SH_9
        >>> from roughtorch.refine import forward_responses
        >>> ps, d = PatternSet.from_specs(SH_9), torch.float64
        >>> n, t = torch.tensor([[0.0, 0.0, 1.0]], dtype=d), torch.tensor([[1.0, 0.0, 0.0]], dtype=d)
        >>> y = forward_responses(ps, "ward", n, n, t, torch.tensor([0.2], dtype=d), torch.tensor([0.1], dtype=d))
        >>> out, fields = refine_adam(ps, "ward", y, n, n, t, torch.tensor([0.3], dtype=d), torch.tensor([0.15], dtype=d),
        ...                           None, 10, 0.01, 8, 16, None)  # 10 Adam steps from (0.3, 0.15) toward (0.2, 0.1)
        >>> fields[0], fields[2] < fields[1], 0.2 < float(out["a_u"]) < 0.3, 0.1 < float(out["a_v"]) < 0.15
        (10, True, True, True)
    """
    y = measured.detach()
    n0, _ = safe_normalize(normal.detach())
    e1, e2 = branchless_onb(n0)
    t0 = tangent.detach()
    iso = model == "blinn_phong"
    x = torch.stack([torch.log(a_u.detach().clamp_min(1e-3)), torch.log(a_v.detach().clamp_min(1e-3)),
                     torch.zeros_like(a_u), torch.zeros_like(a_u), torch.zeros_like(a_u)], -1).requires_grad_(True)
    ynorm = (y * y).sum(-1).clamp_min(torch.finfo(y.dtype).tiny)

    def unpack(x):
        n, _ = safe_normalize(n0 + x[:, 2:3] * e1 + x[:, 3:4] * e2)
        c, s = torch.cos(x[:, 4:5]), torch.sin(x[:, 4:5])
        tt = c * t0 + s * torch.cross(n0, t0, dim=-1)
        tt = tt - (tt * n).sum(-1, keepdim=True) * n
        tt, _ = safe_normalize(tt)
        au = torch.exp(x[:, 0])
        av = au if iso else torch.exp(x[:, 1])
        return n, tt, au, av

    def loss_fn(x):
        n, tt, au, av = unpack(x)
        pred = _forward_mirror(patterns, model, n, view, tt, au, av, leds, n_radial, n_azimuth, cone)
        rho = (pred * y).sum(-1) / (pred * pred).sum(-1).clamp_min(torch.finfo(y.dtype).tiny)
        return ((rho[:, None] * pred - y) ** 2).sum(-1) / ynorm, rho

    opt = torch.optim.Adam([x], lr=lr)
    with torch.no_grad():
        l_init, rho_best = loss_fn(x)
    best_x = x.detach().clone()
    best_l = l_init.clone()
    for _ in range(iterations):
        opt.zero_grad()
        l, rho = loss_fn(x)
        with torch.no_grad():  # keep the best iterate per pixel (evaluated before this step)
            better = l < best_l
            best_l = torch.where(better, l, best_l)
            best_x = torch.where(better[:, None], x.detach(), best_x)
            rho_best = torch.where(better, rho, rho_best)
        l.sum().backward()
        opt.step()
    with torch.no_grad():
        l, rho = loss_fn(x)
        better = l < best_l
        best_l = torch.where(better, l, best_l)
        best_x = torch.where(better[:, None], x.detach(), best_x)
        rho_best = torch.where(better, rho, rho_best)
        n, tt, au, av = unpack(best_x)
    report = (iterations, float(l_init.median()), float(best_l.median()),
              float((best_l < l_init).to(torch.float64).mean()), l_init, best_l, float(iterations))
    out = {"a_u": torch.maximum(au, av), "a_v": torch.minimum(au, av), "normal": n,
           "tangent": torch.where((au >= av)[:, None], tt, torch.cross(n, tt, dim=-1)), "albedo": rho_best, "loss": best_l}
    return out, report
