"""Tests of roughtorch.refine: recovers perturbed parameters from exact responses, never worsens a pixel,
agrees with the simulator's moments, LED-sum forward model, map-level wrapper, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch import mapping as M
from roughtorch.errors import ShapeError
from roughtorch.moments import responses_from_moments
from roughtorch.patterns import SH_9, PatternSet
from roughtorch.refine import forward_responses, refine, refine_pixels

PATS = PatternSet.from_specs(SH_9)


def _truth(N=6, seed=0):
    g = np.random.default_rng(seed)
    th = np.radians(g.uniform(5, 50, N))
    az = g.uniform(0, 2 * math.pi, N)
    n = torch.as_tensor(np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], -1))
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(N, 3).clone()
    raw = torch.as_tensor(g.normal(size=(N, 3)))
    t = raw - (raw * n).sum(-1, keepdim=True) * n
    t = t / t.norm(dim=-1, keepdim=True)
    au = torch.as_tensor(g.uniform(0.1, 0.3, N))
    av = au * torch.as_tensor(g.uniform(0.4, 0.9, N))
    return n, v, t, au, av


def _sim_responses(n, v, t, au, av):
    from roughtorch.sim import integrate_moments

    def fn(w, idx):
        return M.model_reflectance("ward", w, v[idx], n[idx], t[idx], au[idx], av[idx])

    r0 = 2 * (n * v).sum(-1, keepdim=True) * n - v
    m0, m1, m2 = integrate_moments(fn, r0, n, torch.minimum(au, av) * 0.8)
    return responses_from_moments(PATS, m0, m1, m2)


def test_forward_matches_simulator_quadrature():
    n, v, t, au, av = _truth(4)
    ref = _sim_responses(n, v, t, au, av)
    got = forward_responses(PATS, "ward", n, v, t, au, av, n_radial=32, n_azimuth=48)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-8)


def test_refine_improves_and_never_worsens():
    n, v, t, au, av = _truth(4)
    y = 0.7 * _sim_responses(n, v, t, au, av)
    # start 15% off in roughness and 2 degrees off in the normal
    e1 = torch.cross(n, t, dim=-1)
    n_start = n + math.radians(2.0) * e1
    n_start = n_start / n_start.norm(dim=-1, keepdim=True)
    out, rep = refine_pixels(PATS, "ward", y, v, n_start, t, au * 1.15, av * 0.87, iterations=25, lr=0.03,
                             n_radial=12, n_azimuth=16)
    assert bool((rep.final <= rep.initial).all())  # best iterate kept: never worse than the start
    assert rep.final_median < 0.05 * rep.initial_median
    assert rep.improved_fraction == 1.0
    err_before = (torch.cat([au * 1.15 / au, av * 0.87 / av]) - 1).abs().median()
    err_after = (torch.cat([out["a_u"] / au, out["a_v"] / av]) - 1).abs().median()
    assert float(err_after) < 0.5 * float(err_before)
    torch.testing.assert_close(out["albedo"], torch.full_like(au, 0.7), rtol=0.05, atol=0)
    assert set(rep.as_dict()) == {"iterations", "initial_median", "final_median", "improved_fraction"}


def test_refine_at_optimum_stays():
    n, v, t, au, av = _truth(3, seed=2)
    y = forward_responses(PATS, "ward", n, v, t, au, av, n_radial=16, n_azimuth=24)
    out, rep = refine_pixels(PATS, "ward", y, v, n, t, au, av, iterations=5, n_radial=16, n_azimuth=24)
    assert bool((rep.final <= rep.initial).all()) and float(rep.initial.max()) < 1e-12
    torch.testing.assert_close(out["a_u"], au)


def test_led_forward_and_map_wrapper():
    from roughtorch.calib.leds import geodesic_layout

    lay = geodesic_layout(142)
    leds = (lay.directions, lay.weights)
    n, v, t, au, av = _truth(4, seed=3)
    y = forward_responses(PATS, "ward", n, v, t, au, av, leds=leds)
    assert y.shape == (4, 9) and torch.isfinite(y).all()
    H, W = 2, 2
    img = lambda x: x.T.reshape(1, -1, H, W)
    maps = {"brdf_ward": img(torch.stack([au * 1.1, av], -1)), "surface_normal": img(n), "surface_tangent": img(t),
            "mapping_mask": torch.ones(1, 1, H, W, dtype=torch.float64)}
    spec = y.T.reshape(1, 9, 1, H, W)
    res, rep = refine(maps, spec, PATS, img(v), "ward", leds=leds, iterations=15, lr=0.02)
    assert res["brdf_ward"].shape == (1, 2, H, W) and res["refine_loss"].shape == (1, 1, H, W)
    assert bool((rep.final <= rep.initial).all())
    with pytest.raises(ShapeError):
        refine({}, spec, PATS, img(v), "ward")
    with pytest.raises(ShapeError):
        refine_pixels(PATS, "ward", y[:, :5], v, n, t, au, av)
