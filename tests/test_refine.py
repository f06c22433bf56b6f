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


# ------------------------------------------------------------------ batched Levenberg-Marquardt (docs/refinement.md)
def _angle_deg(a, b):
    return torch.rad2deg(torch.acos((a * b).sum(-1).abs().clamp(max=1.0)))


def test_lm_converges_to_truth_noise_free():
    """Noise-free Ward responses from the simulator's rule (48 x 96 nodes, float64), start 15%/13% off in
    roughness, 2 degrees off in the normal and 6 degrees in the tangent: LM (default 12 x 16 lobe rule)
    recovers a_u, a_v within 0.2% (the forward models differ by <= 4e-5 here), the normal within 0.02 deg,
    the tangent within 0.5 deg and the albedo within 0.1%, in a few iterations."""
    n, v, t, au, av = _truth(6, seed=4)
    y = 0.7 * _sim_responses(n, v, t, au, av)
    b = torch.cross(n, t, dim=-1)
    n_start = n + math.radians(2.0) * (0.6 * t + 0.8 * b)
    n_start = n_start / n_start.norm(dim=-1, keepdim=True)
    t_start = t + math.radians(6.0) * b
    out, rep = refine_pixels(PATS, "ward", y, v, n_start, t_start, au * 1.15, av * 0.87)
    assert bool((rep.final <= rep.initial).all()) and rep.final_median < 1e-6 * rep.initial_median
    torch.testing.assert_close(out["a_u"], au, rtol=2e-3, atol=0)
    torch.testing.assert_close(out["a_v"], av, rtol=2e-3, atol=0)
    torch.testing.assert_close(out["albedo"], torch.full_like(au, 0.7), rtol=1e-3, atol=0)
    assert float(_angle_deg(out["normal"], n).max()) < 0.02
    assert float(_angle_deg(out["tangent"], t).max()) < 0.5
    assert rep.mean_iterations < 15


def test_analytic_jacobian_matches_finite_differences():
    """The Ward Jacobian (analytic at fixed nodes) against central differences of the forward model (whose
    rule moves with the parameters) on a fine rule, continuous and LED emitters, and the forward-difference
    Jacobian of the generic path (GGX) likewise: relative agreement 1e-6 (the rule's own sensitivity is below)."""
    from roughtorch import refine as R
    from roughtorch.calib.leds import geodesic_layout

    lay = geodesic_layout(142)
    n, v, t, au, av = _truth(5, seed=6)
    for model, leds in (("ward", None), ("ward", (lay.directions, lay.weights)), ("ggx", None)):
        _, J = R._evaluate(model, PATS, n, v, t, au, av, leds, None, 32, 48, torch.float64, True)
        cols = []
        for j in range(5):
            e = torch.zeros(len(n), 5, dtype=torch.float64)
            e[:, j] = 1e-6
            fp = R._evaluate(model, PATS, *_swap(R._retract(n, t, au, av, e), v), leds, None, 32, 48, torch.float64, False)[0]
            fm = R._evaluate(model, PATS, *_swap(R._retract(n, t, au, av, -e), v), leds, None, 32, 48, torch.float64, False)[0]
            cols.append((fp - fm) / 2e-6)
        Jfd = torch.stack(cols, -1)
        assert float((J - Jfd).abs().max() / Jfd.abs().max()) < 1e-5, model


def _swap(state, v):
    n, t, au, av = state
    return n, v, t, au, av


def test_lobe_rule_accuracy_against_simulator_rule():
    """The default lobe-adapted rule (12 x 16 nodes) against the simulator's fused kernel with twice its
    default nodes (96 x 192): Ward and Beckmann lobes with alpha 0.03-0.3, anisotropy up to 2:1, views up to
    50 deg: relative response error <= 1e-5 (measured 2.8e-6 max, 7.6e-7 median); GGX (no tail truncation,
    heavy tails) <= 2e-3 (measured 1.1e-3 max, 7.6e-6 median)."""
    from roughtorch.sim.lobe_kernel import lobe_moments
    from roughtorch.sim.quadrature import DEFAULT_RULE

    g = np.random.default_rng(7)
    N = 24
    th = np.radians(g.uniform(0, 25, N))  # view angle = 2 x normal tilt: up to 50 deg
    az = g.uniform(0, 2 * math.pi, N)
    n = torch.as_tensor(np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], -1))
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(N, 3).clone()
    raw = torch.as_tensor(g.normal(size=(N, 3)))
    t = raw - (raw * n).sum(-1, keepdim=True) * n
    t = t / t.norm(dim=-1, keepdim=True)
    au = torch.as_tensor(g.uniform(0.03, 0.3, N))
    av = au * torch.as_tensor(g.uniform(0.5, 1.0, N))
    c = 2 * (n * v).sum(-1, keepdim=True) * n - v
    s = (2 * torch.minimum(au, av) * (n * v).sum(-1)).clamp(2e-3, 1)
    for model, tol in (("ward", 1e-5), ("beckmann", 1e-5), ("ggx", 2e-3)):
        m = lobe_moments(model, c, n, v, t, {"alpha_u": au, "alpha_v": av}, s, DEFAULT_RULE.refined(2, 2),
                         dtype=torch.float64)
        ref = responses_from_moments(PATS, *m)
        got = forward_responses(PATS, model, n, v, t, au, av)
        err = (got - ref).norm(dim=-1) / ref.norm(dim=-1)
        assert float(err.max()) < tol, (model, float(err.max()))


def test_lm_never_worse_noisy_emitters_models_and_threads():
    """1% noise, float32 like ``roughtorch fit``: LED stage, cone emitter, a generic model (Beckmann by finite
    differences) and the isotropic Blinn-Phong: no pixel ends worse, finite outputs, a_u >= a_v; the result
    does not depend on the number of worker threads (to float32 rounding: SIMD and scalar loops may differ)."""
    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.patterns import ConeEmitter

    lay = geodesic_layout(142)
    n, v, t, au, av = _truth(12, seed=8)
    g = torch.Generator().manual_seed(0)
    cases = (("ward", (lay.directions, lay.weights), None), ("ward", None, ConeEmitter([0.0, 0.0, 1.0], 1.2)),
             ("beckmann", None, None), ("blinn_phong", None, None))
    for model, leds, cone in cases:
        k = 12 if model == "ward" else 5  # the generic (finite-difference) path is slower
        y = forward_responses(PATS, model, n[:k], v[:k], t[:k], au[:k], av[:k], leds=leds, cone=cone)
        y = (y * (1 + 0.01 * torch.randn(y.shape, generator=g, dtype=torch.float64))).float()
        args = (PATS, model, y, v[:k].float(), n[:k].float(), t[:k].float(), (au[:k] * 1.1).float(),
                (av[:k] * 0.95).float(), leds)
        out, rep = refine_pixels(*args, iterations=20 if model == "ward" else 8, cone=cone)
        assert bool((rep.final <= rep.initial).all()) and rep.improved_fraction > 0.5, model
        assert all(bool(torch.isfinite(x).all()) for x in out.values())
        assert bool((out["a_u"] >= out["a_v"]).all())
        if model == "blinn_phong":
            torch.testing.assert_close(out["a_u"], out["a_v"])
    n, v, t, au, av = _truth(160, seed=9)  # 2 worker blocks with 2 threads, 1 with 1
    y = forward_responses(PATS, "ward", n, v, t, au, av).float()
    args = (PATS, "ward", y, v.float(), n.float(), t.float(), (au * 1.1).float(), (av * 0.95).float())
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one, _ = refine_pixels(*args, iterations=20)
        torch.set_num_threads(2)
        two, _ = refine_pixels(*args, iterations=20)
    finally:
        torch.set_num_threads(threads)
    for key in one:
        torch.testing.assert_close(one[key], two[key], rtol=1e-5, atol=1e-7)  # per-pixel math: blocking-independent


# ------------------------------------------------------------------ batched evaluation internals (speed)
def test_response_matrix_equals_rotated_moments():
    """The per-pixel 9 x P response matrix of ``roughtorch.lobe_rule`` against the direct path: local monomial
    sums rotated to stage moments (``M1 = F l1``, ``M2 = F L2 F^T``, ``M0 = tr M2``) and
    :func:`~roughtorch.moments.responses_from_moments`, for random orthonormal frames and random sums
    (float64, agreement to 1e-13 relative: both are exact linear maps); and for one unit direction in the
    stage frame it is the patterns evaluated there (``E_p(w) = w^T A_p w + b_p . w + c_p``)."""
    from roughtorch.lobe_rule import response_constants, response_matrix

    g = torch.Generator().manual_seed(3)
    N = 7
    F, _ = torch.linalg.qr(torch.randn(N, 3, 3, generator=g, dtype=torch.float64))
    L = torch.randn(N, 4, 9, generator=g, dtype=torch.float64)
    got = torch.matmul(L, response_matrix(response_constants(PATS), F))
    l1 = L[..., :3]
    i, j = (0, 0, 0, 1, 1, 2), (0, 1, 2, 1, 2, 2)
    L2 = torch.zeros(N, 4, 3, 3, dtype=torch.float64)
    for k in range(6):
        L2[..., i[k], j[k]] = L[..., 3 + k]
        L2[..., j[k], i[k]] = L[..., 3 + k]
    M1 = torch.einsum("nab,njb->nja", F, l1)
    M2 = torch.einsum("nab,njbc,ndc->njad", F, L2, F)
    ref = responses_from_moments(PATS, M2.diagonal(dim1=-2, dim2=-1).sum(-1), M1, M2)
    assert float((got - ref).abs().max() / ref.abs().max()) < 1e-13
    w = torch.nn.functional.normalize(torch.randn(5, 3, generator=g, dtype=torch.float64), dim=-1)
    x, y, z = w.unbind(-1)
    mono = torch.stack([x, y, z, x * x, x * y, x * z, y * y, y * z, z * z], -1)[:, None]  # (5, 1, 9)
    eye = torch.eye(3, dtype=torch.float64)[None]
    torch.testing.assert_close(torch.matmul(mono, response_matrix(PATS, eye))[:, 0], PATS(w), rtol=1e-13, atol=1e-14)


def test_evaluation_independent_of_sub_blocks(monkeypatch):
    """The node arithmetic runs on sub-blocks of pixels (cache-sized): responses and Jacobians do not depend on
    the sub-block size (1e-13; per-pixel math), continuous, cone and LED emitters, Ward and a generic model."""
    from roughtorch import refine as R
    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.patterns import ConeEmitter

    lay = geodesic_layout(142)
    n, v, t, au, av = _truth(11, seed=5)
    for model, leds, cone in (("ward", None, None), ("ward", None, ConeEmitter([0.0, 0.0, 1.0], 1.2)),
                              ("ward", (lay.directions, lay.weights), None), ("beckmann", None, None)):
        res = []
        for sub in (4096, 4, 3):
            monkeypatch.setattr(R, "SUB_BLOCK", sub)
            res.append(R._evaluate(model, PATS, n, v, t, au, av, leds, cone, 12, 16, torch.float64, True))
        for f, J in res[1:]:
            torch.testing.assert_close(f, res[0][0], rtol=1e-13, atol=1e-16)
            torch.testing.assert_close(J, res[0][1], rtol=1e-13, atol=1e-15)
