"""Independent quadrature of test reflectance functions (used by the core tests only).

Product rules in a polar frame (axis ``z``, first axis ``t``): Gauss-Legendre in ``cos(theta)`` on
``[cos(theta_max), 1]`` times the uniform (trapezoid) rule in ``phi`` with ``n_phi`` points.  The rule is
symmetric under ``phi -> -phi`` and ``phi -> phi + pi`` (``n_phi`` even), so the discrete moments of a lobe
that is even in its own axes have exactly those axes as eigenvectors: recovery can be checked to round-off.
"""
from __future__ import annotations

import math

import numpy as np
import torch


def polar_rule(z, t, n_theta=64, n_phi=64, cos_min=-1.0, dtype=torch.float64):
    """Nodes ``(N, 3)`` and weights ``(N,)`` over the cap ``w . z >= cos_min`` around unit ``z``."""
    z = torch.as_tensor(z, dtype=torch.float64)
    z = z / z.norm()
    t = torch.as_tensor(t, dtype=torch.float64)
    t = t - (t @ z) * z
    t = t / t.norm()
    b = torch.linalg.cross(z, t)
    x, wx = np.polynomial.legendre.leggauss(n_theta)
    mu = 0.5 * (1 - cos_min) * torch.tensor(x) + 0.5 * (1 + cos_min)  # cos(theta)
    wmu = 0.5 * (1 - cos_min) * torch.tensor(wx)
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * (2 * math.pi / n_phi)
    s = torch.sqrt((1 - mu**2).clamp_min(0))
    w = (
        mu[:, None, None] * z
        + (s[:, None] * torch.cos(phi)[None, :])[..., None] * t
        + (s[:, None] * torch.sin(phi)[None, :])[..., None] * b
    ).reshape(-1, 3)
    q = (wmu[:, None] * torch.full((n_phi,), 2 * math.pi / n_phi, dtype=torch.float64)).reshape(-1)
    return w.to(dtype), q.to(dtype)


def moments(R, w, q):
    """``M0 ()``, ``M1 (3,)``, ``M2 (3, 3)`` of values ``R (N,)`` on the rule ``(w, q)``."""
    m0 = (q * R).sum()
    m1 = (q * R) @ w
    m2 = torch.einsum("n,ni,nj->ij", q * R, w, w)
    return m0, m1, m2


def gaussian_lobe(w, r, t, su, sv, cut=True):
    """An anisotropic lobe ``exp(-(w.t)^2/(2 su^2) - (w.b)^2/(2 sv^2))`` on the hemisphere around ``r``."""
    r = torch.as_tensor(r, dtype=w.dtype)
    t = torch.as_tensor(t, dtype=w.dtype)
    b = torch.linalg.cross(r, t)
    val = torch.exp(-((w @ t) ** 2) / (2 * su**2) - ((w @ b) ** 2) / (2 * sv**2))
    return torch.where((w @ r) > 0, val, torch.zeros_like(val)) if cut else val


def tangent_block_eigen(m0, m1, m2):
    """Truth: eigenvalues (descending) and major axis of the covariance block orthogonal to the mean."""
    mu = m1 / m0
    cov = m2 / m0 - torch.outer(mu, mu)
    r = mu / mu.norm()
    P = torch.eye(3, dtype=m2.dtype) - torch.outer(r, r)
    lam, vec = torch.linalg.eigh(P @ cov @ P)
    return lam[2], lam[1], vec[:, 2], r
