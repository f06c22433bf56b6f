"""Shared ground truth for the mapping tests: random Ward lobes, their exact moments (the simulator's
quadrature, accurate to 1e-6 in sigma, or LED sums) reduced to maps by the estimator's own
``maps_from_moments``, or exact 9-SH responses through the Estimator (full method)."""
from __future__ import annotations

import math

import numpy as np
import torch

from roughtorch import mapping as M
from roughtorch.estimator import maps_from_moments

__all__ = ["angle_deg", "estimator_maps", "exact_maps", "random_configs"]


def random_configs(N, seed, aniso, theta_max=60.0, a_lo=0.05, a_hi=0.4):
    g = np.random.default_rng(seed)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(N, 3)
    th = np.radians(g.uniform(0.0, theta_max, N))
    az = g.uniform(0, 2 * math.pi, N)
    n = torch.as_tensor(np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], -1))
    au = np.exp(g.uniform(math.log(a_lo), math.log(a_hi), N))
    av = au * (g.uniform(0.35, 0.8, N) if aniso else np.ones(N))
    raw = torch.as_tensor(g.normal(size=(N, 3)))
    t = raw - (raw * n).sum(-1, keepdim=True) * n
    t = t / t.norm(dim=-1, keepdim=True)
    return n, v.clone(), t, torch.as_tensor(au), torch.as_tensor(av)


def exact_maps(n, v, t, au, av, leds=None, tangent="halfvector"):
    """Exact moments (continuous: quadrature; stage: LED sums) -> the estimator's maps, as a 1 x N image."""
    from roughtorch.sim import integrate_moments

    def fn(w, idx):
        return M.model_reflectance("ward", w, v[idx], n[idx], t[idx], au[idx], av[idx])

    if leds is None:
        r0 = 2 * (n * v).sum(-1, keepdim=True) * n - v
        scale = (torch.minimum(au, av) * (n * v).sum(-1).clamp(0.1, 1.0)).clamp(2e-3, 1.0)
        m0, m1, m2 = integrate_moments(fn, r0, n, scale)
    else:
        dirs, wts = leds
        w = dirs[None].expand(n.shape[0], -1, -1)
        R = M.model_reflectance("ward", w, v, n, t, au, av) * wts
        m0, m1, m2 = R.sum(-1), R @ dirs, torch.einsum("nk,ki,kj->nij", R, dirs, dirs)
    N = n.shape[0]
    img = lambda x: x.reshape(1, 1, 1, N, *x.shape[1:])
    view = v.T.reshape(1, 3, 1, N)
    # Lambertian diffuse moments are exact: M0 = 1, M1 = 2/3 n (closed form); they give the diffuse normal
    maps = maps_from_moments(img(m0), img(m1), img(m2), view, img(torch.ones_like(m0)), img(2.0 / 3.0 * n),
                             tangent=tangent)
    return maps, view


def angle_deg(a, b, axial=False):
    c = (a * b).sum(-1)
    return torch.rad2deg(torch.acos((c.abs() if axial else c).clamp(-1, 1)))



def estimator_maps(n, v, t, au, av):
    """The real path: exact 9-SH responses of Ward lobes through the Estimator (full method), so the maps
    carry the estimator's own ``lobe_axis``; no diffuse part (hence no diffuse normal)."""
    from roughtorch.estimator import Estimator
    from roughtorch.moments import responses_from_moments
    from roughtorch.patterns import SH_9, PatternSet
    from roughtorch.sim import integrate_moments

    def fn(w, idx):
        return M.model_reflectance("ward", w, v[idx], n[idx], t[idx], au[idx], av[idx])

    r0 = 2 * (n * v).sum(-1, keepdim=True) * n - v
    scale = (torch.minimum(au, av) * (n * v).sum(-1).clamp(0.1, 1.0)).clamp(2e-3, 1.0)
    m0, m1, m2 = integrate_moments(fn, r0, n, scale)
    ps = PatternSet.from_specs(SH_9)
    N = n.shape[0]
    spec = responses_from_moments(ps, m0, m1, m2).T.reshape(1, len(ps), 1, 1, N)
    view = v.T.reshape(1, 3, 1, N)
    return Estimator(ps, "full").double()(spec, None, view), view
