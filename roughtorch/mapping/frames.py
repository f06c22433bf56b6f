"""Local frames and lobe statistics shared by the table build, the inversion and the image mapping.

Local frame of a configuration: normal ``n``, view ``v``; the plane frame ``p = normalize(v - (v.n) n)``,
``s = n x p`` (a branchless ONB of ``n`` where ``v ~ n``).  The *measured frame* is computable from the
estimator's maps alone: ``p'``, ``s'`` the plane frame of the specular normal ``n_s``, ``e_s = normalize(s' -
(s'.r) r)``, ``e_p = e_s x r`` (orthogonal to the reflection vector ``r``).

References:
    Ghosh et al. 2009, §4-5 (moments of the reflectance lobe: ``mu = M1/M0``, ``Sigma = M2/M0 - mu mu^T``).
"""
from __future__ import annotations

import torch

from ..statistics import branchless_onb, cross, dot, safe_normalize

__all__ = ["covariance_entries", "lobe_statistics", "measured_frame", "plane_frame"]


def plane_frame(n: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``p = normalize(v - (v.n) n)`` (ONB fallback where ``v ~ n``) and ``s = n x p``; ``(..., 3)`` each.

    Example:
        >>> import torch
        >>> p, s = plane_frame(torch.tensor([0.0, 0.0, 1.0]), torch.tensor([0.6, 0.0, 0.8]))
        >>> p.tolist(), s.tolist()
        ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    """
    p0 = v - dot(v, n, keepdim=True) * n
    ok = (p0 * p0).sum(-1, keepdim=True) > 1e-14
    p, _ = safe_normalize(torch.where(ok, p0, torch.ones_like(p0)))
    fb, _ = branchless_onb(n)
    p = torch.where(ok, p, fb)
    return p, cross(n, p)


def measured_frame(ns: torch.Tensor, v: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The measured frame ``(e_p, e_s)`` orthogonal to ``r`` (module docstring), ``(..., 3)`` each."""
    _, s1 = plane_frame(ns, v)
    es, _ = safe_normalize(s1 - dot(s1, r, keepdim=True) * r)
    return cross(es, r), es


def covariance_entries(cov: torch.Tensor, ep: torch.Tensor, es: torch.Tensor):
    """``(e_p' C e_p, e_s' C e_p, e_s' C e_s)`` of ``cov (..., 3, 3)`` in the frame ``(e_p, e_s)``."""
    sp = (cov @ ep[..., None])[..., 0]
    ss = (cov @ es[..., None])[..., 0]
    return (ep * sp).sum(-1), (es * sp).sum(-1), (es * ss).sum(-1)


def lobe_statistics(m0: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor, v: torch.Tensor):
    """Measured ``(r, n_s, (c_pp, c_ps, c_ss))`` from moments ``M0 (N,)``, ``M1 (N, 3)``, ``M2 (N, 3, 3)``
    exactly as the estimator computes them (``mu = M1/M0``, ``Sigma = M2/M0 - mu mu^T``, ``r = mu/|mu|``,
    ``n_s = normalize(r + v)``), covariance in :func:`measured_frame`."""
    mu = m1 / m0[..., None]
    cov = m2 / m0[..., None, None] - mu[..., :, None] * mu[..., None, :]
    r, _ = safe_normalize(mu)
    ns, _ = safe_normalize(r + v)
    ep, es = measured_frame(ns, v, r)
    return r, ns, covariance_entries(cov, ep, es)
