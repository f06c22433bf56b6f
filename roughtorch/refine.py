"""Per-pixel refinement of model parameters, normal and tangent against the measured responses.

The paper's future work (§7: "the obtained roughness estimates can serve as the starting point for any
off-line numerical optimization").  Forward model per pixel (design notes, paper eqs. 4-6)::

    R(w) = f(w, v; n, t, a_u, a_v) max(0, n.w),  M_k = int R w^(k)  (or LED sums),
    I_p = rho (c_p M0 + b_p . M1 + tr(A_p M2))                                   (responses_from_moments)

The moments come from the renderer's mirror-centred quadrature (:func:`roughtorch.render.mirror_quadrature`,
the simulator's rule) or, for a stage, from the LED sums.  Unknowns per pixel: ``log a_u, log a_v``, a
2-dof normal offset ``(d1, d2)`` in the ONB of the starting normal, the tangent's rotation ``psi`` about
the normal; the albedo ``rho`` is the closed-form least-squares scale at every step (variable projection).
Data term: ``sum_p (I_p - I^_p)^2 / sum_p I^_p^2`` (luminance).  Optimiser: Adam, batched over pixels.
The best iterate of each pixel is kept, so no pixel ends worse than its start on the data term.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .errors import ShapeError
from .mapping import MAPPED_MODELS, model_parameters
from .moments import responses_from_moments
from .patterns import PatternSet
from .render import mirror_quadrature
from .statistics import branchless_onb, luminance, safe_normalize

__all__ = ["RefineReport", "refine_pixels", "refine", "forward_responses"]


@dataclass
class RefineReport:
    """Convergence report: data term at the start and the end (medians over pixels), the fraction of pixels
    improved, the number of iterations, and the per-pixel final/initial loss ``(N,)``."""

    iterations: int
    initial_median: float
    final_median: float
    improved_fraction: float
    initial: torch.Tensor
    final: torch.Tensor

    def as_dict(self) -> dict:
        return {"iterations": self.iterations, "initial_median": self.initial_median,
                "final_median": self.final_median, "improved_fraction": self.improved_fraction}


def _moments(model, n, v, t, au, av, leds, n_radial, n_azimuth, cone=None):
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


def forward_responses(patterns: PatternSet, model, n, v, t, au, av, leds=None, n_radial=24, n_azimuth=32, cone=None):
    """Unit-albedo responses ``(N, P)`` of per-pixel lobes (module docstring); ``leds`` ``(dirs, weights)``
    for a stage, ``cone`` a :class:`~roughtorch.patterns.ConeEmitter` for limited coverage."""
    m0, m1, m2 = _moments(model, n, v, t, au, av, leds, n_radial, n_azimuth, cone)
    return responses_from_moments(patterns, m0, m1, m2)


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
    n_radial: int = 24,
    n_azimuth: int = 32,
    cone=None,
) -> tuple[dict[str, torch.Tensor], RefineReport]:
    """Refine ``N`` pixels.

    Args:
        measured: ``(N, P)`` specular responses (luminance); view, normal, tangent ``(N, 3)``; a_u, a_v ``(N,)``
            start values (e.g. from :func:`roughtorch.mapping.apply_mapping`).
    Returns:
        ``({"a_u", "a_v", "normal", "tangent", "albedo", "loss"}, report)`` with the best iterate per pixel.
    """
    if model not in MAPPED_MODELS:
        raise ShapeError(f"model: expected one of {MAPPED_MODELS}, got {model!r}")
    if measured.dim() != 2 or measured.shape[1] != len(patterns):
        raise ShapeError(f"measured: expected (N, {len(patterns)}), got {tuple(measured.shape)}")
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
        pred = forward_responses(patterns, model, n, view, tt, au, av, leds, n_radial, n_azimuth, cone)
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
    report = RefineReport(iterations, float(l_init.median()), float(best_l.median()),
                          float((best_l < l_init).to(torch.float64).mean()), l_init, best_l)
    out = {"a_u": torch.maximum(au, av), "a_v": torch.minimum(au, av), "normal": n,
           "tangent": torch.where((au >= av)[:, None], tt, torch.cross(n, tt, dim=-1)), "albedo": rho_best, "loss": best_l}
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
) -> tuple[dict[str, torch.Tensor], RefineReport]:
    """Refine the output of :func:`roughtorch.mapping.apply_mapping` against specular responses ``(B, P, C, H, W)``.

    Only pixels with ``mapping_mask > 0`` (or all, without it) are refined; returns a new maps dict with
    ``brdf_<model>``, ``surface_normal``, ``surface_tangent`` updated and ``refine_loss`` ``(B, 1, H, W)``.
    """
    from .brdf import MODELS

    key = f"brdf_{model}"
    for k in (key, "surface_normal", "surface_tangent"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r}: run roughtorch.mapping.apply_mapping first")
    B, P, C, H, W = specular.shape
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
                                au[idx], av[idx], leds, iterations, lr, cone=cone)
    res = dict(maps)
    new_prm = prm.clone()
    p2 = model_parameters(model, out["a_u"], out["a_v"])
    new_prm[idx] = torch.stack([p2[k] for k in names], -1)
    nn_, tt_ = vec("surface_normal").clone(), vec("surface_tangent").clone()
    nn_[idx], tt_[idx] = out["normal"], out["tangent"]
    loss = torch.zeros_like(au)
    loss[idx] = out["loss"]
    img = lambda x, k: x.reshape(B, H, W, k).permute(0, 3, 1, 2).to(maps[key].dtype)  # noqa: E731
    res[key] = img(new_prm, len(names))
    res["surface_normal"] = img(nn_, 3)
    res["surface_tangent"] = img(tt_, 3)
    res["refine_loss"] = img(loss, 1)
    return res, report
