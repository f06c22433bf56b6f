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
    """The measured frame ``(e_p, e_s)`` orthogonal to ``r`` (module docstring), ``(..., 3)`` each.

    Examples:
        >>> v = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)  # view 36.9 deg off the normal z
        >>> r = torch.tensor([[-0.6, 0.0, 0.8]], dtype=torch.float64)  # its mirror direction
        >>> ep, es = measured_frame(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), v, r)
        >>> [round(x, 6) + 0.0 for x in ep[0].tolist()], es[0].tolist(), float(dot(ep, r)) == 0.0
        ([0.8, 0.0, 0.6], [0.0, 1.0, 0.0], True)
    """
    _, s1 = plane_frame(ns, v)
    es, _ = safe_normalize(s1 - dot(s1, r, keepdim=True) * r)
    return cross(es, r), es


def covariance_entries(cov: torch.Tensor, ep: torch.Tensor, es: torch.Tensor):
    """``(e_p' C e_p, e_s' C e_p, e_s' C e_s)`` of ``cov (..., 3, 3)`` in the frame ``(e_p, e_s)``.

    Examples:
        >>> cov = torch.diag(torch.tensor([0.04, 0.01, 0.0], dtype=torch.float64))
        >>> ex, ey = torch.eye(3, dtype=torch.float64)[:2]
        >>> [float(c) for c in covariance_entries(cov, ex, ey)]
        [0.04, 0.0, 0.01]
    """
    sp = (cov @ ep[..., None])[..., 0]
    ss = (cov @ es[..., None])[..., 0]
    return (ep * sp).sum(-1), (es * sp).sum(-1), (es * ss).sum(-1)


def lobe_statistics(m0: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor, v: torch.Tensor):
    """Measured ``(r, n_s, (c_pp, c_ps, c_ss))`` from moments ``M0 (N,)``, ``M1 (N, 3)``, ``M2 (N, 3, 3)``
    exactly as the estimator computes them (``mu = M1/M0``, ``Sigma = M2/M0 - mu mu^T``, ``r = mu/|mu|``,
    ``n_s = normalize(r + v)``), covariance in :func:`measured_frame`.

    Examples:
        >>> z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)  # a lobe about z seen along z
        >>> cov = torch.diag(torch.tensor([0.04, 0.01, 0.0], dtype=torch.float64))[None]
        >>> m0, m1, m2 = torch.tensor([2.0], dtype=torch.float64), 2 * z, 2 * (z[:, :, None] * z[:, None, :] + cov)
        >>> r, ns, (cpp, cps, css) = lobe_statistics(m0, m1, m2, z)
        >>> r[0].tolist(), [round(float(c), 12) + 0.0 for c in (cpp, cps, css)]
        ([0.0, 0.0, 1.0], [0.04, 0.0, 0.01])
    """
    mu = m1 / m0[..., None]
    cov = m2 / m0[..., None, None] - mu[..., :, None] * mu[..., None, :]
    r, _ = safe_normalize(mu)
    ns, _ = safe_normalize(r + v)
    ep, es = measured_frame(ns, v, r)
    return r, ns, covariance_entries(cov, ep, es)


def lobe_statistics_rows(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """:func:`lobe_statistics` in component form for many rows at once (the table build's hot path).

    Args:
        m: ``(N, 13)`` moments ``(M0, M1 xyz, M2 row-major 3x3)``, ``M0 > 0``.
        v: ``(N, 3)`` unit view vectors.
    Returns:
        ``(N, 6)``: ``c_pp, c_ps, c_ss`` (measured frame) and ``n_s`` xyz -- the same numbers as
        :func:`lobe_statistics` (equal to rounding; ``tests/mapping/test_build.py``), computed with
        elementwise ops on ``(N,)`` columns only (no reductions over a length-3 axis, which are slow on CPU).

    Examples:
        >>> z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)  # a lobe about z seen along z
        >>> cov = torch.diag(torch.tensor([0.04, 0.01, 0.0], dtype=torch.float64))[None]
        >>> m0, m1, m2 = torch.tensor([2.0], dtype=torch.float64), 2 * z, 2 * (z[:, :, None] * z[:, None, :] + cov)
        >>> rows = lobe_statistics_rows(torch.cat([m0[:, None], m1, m2.reshape(1, 9)], 1), z)
        >>> [round(x, 12) + 0.0 for x in rows[0].tolist()]  # c_pp, c_ps, c_ss, n_s
        [0.04, 0.0, 0.01, 0.0, 0.0, 1.0]
    """
    def norm3(x, y, z):
        inv = torch.rsqrt((x * x + y * y + z * z).clamp_min(torch.finfo(x.dtype).tiny))
        return x * inv, y * inv, z * inv

    def cross3(a, b):
        return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]

    def dot3(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    c = m.unbind(-1)
    m0 = c[0]
    mu = (c[1] / m0, c[2] / m0, c[3] / m0)
    S = [[c[4 + 3 * i + j] / m0 - mu[i] * mu[j] for j in range(3)] for i in range(3)]
    vv = v.unbind(-1)
    r = norm3(*mu)
    ns = norm3(r[0] + vv[0], r[1] + vv[1], r[2] + vv[2])
    # plane frame of n_s (ONB fallback where v ~ n_s), as plane_frame
    vn = dot3(vv, ns)
    p0 = tuple(vv[i] - vn * ns[i] for i in range(3))
    ok = dot3(p0, p0) > 1e-14
    fb, _ = branchless_onb(torch.stack(ns, -1))
    fb = fb.unbind(-1)
    p = norm3(*(torch.where(ok, p0[i], torch.ones_like(p0[i])) for i in range(3)))
    p = tuple(torch.where(ok, p[i], fb[i]) for i in range(3))
    s1 = cross3(ns, p)
    s1r = dot3(s1, r)
    es = norm3(*(s1[i] - s1r * r[i] for i in range(3)))
    ep = cross3(es, r)

    def quad(a, b):
        return sum(a[i] * S[i][j] * b[j] for i in range(3) for j in range(3))

    return torch.stack([quad(ep, ep), quad(es, ep), quad(es, es), *ns], -1)
