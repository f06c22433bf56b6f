"""Fused local-frame lobe quadrature (roughtorch.sim.lobe_kernel): agreement with roughtorch.brdf through the
generic rule (float64, 1e-12), float32 accuracy against a much denser float64 rule (1e-4 in M0 and sigma, alpha
down to 0.02), thread-count invariance, dispatch from reflectance_moments, and errors."""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.brdf import beckmann, ggx, ward
from roughtorch.errors import RoughtorchError
from roughtorch.sim import Material, simulate_capture, sphere_scene
from roughtorch.sim.lobe_kernel import fused_supported, lobe_moments
from roughtorch.sim.quadrature import DEFAULT_RULE, QuadratureRule, integrate_moments
from roughtorch.sim.reflectance import lobe_scale

from .test_quadrature import _sigma

F64 = torch.float64
MODELS = {"ward": ward, "beckmann": beckmann, "ggx": ggx}


def _pixels(n_pix: int, seed: int = 0, alpha=(0.02, 0.5)):
    """Random normals, views (n.v >= 0.1), tangents and anisotropic roughness; mirror centres and scales."""
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(n_pix, 3, dtype=F64, generator=g), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(n_pix, 3, dtype=F64, generator=g), dim=-1)
    v = torch.where((n * v).sum(-1, keepdim=True) < 0.1, torch.nn.functional.normalize(v + 2 * n, dim=-1), v)
    t = torch.nn.functional.normalize(torch.randn(n_pix, 3, dtype=F64, generator=g), dim=-1)  # not tangent: fine
    lo, hi = alpha
    p = {"alpha_u": lo + (hi - lo) * torch.rand(n_pix, dtype=F64, generator=g),
         "alpha_v": lo + (hi - lo) * torch.rand(n_pix, dtype=F64, generator=g),
         "f0": torch.rand(n_pix, dtype=F64, generator=g), "ior": 1.2 + torch.rand(n_pix, dtype=F64, generator=g)}
    cv = (n * v).sum(-1)
    r = torch.nn.functional.normalize(2 * cv[:, None] * n - v, dim=-1)
    return n, v, t, r, p, lobe_scale({"alpha_u": p["alpha_u"], "alpha_v": p["alpha_v"]}, cv)


def _generic(fn, n, v, t, r, params, scale, rule, dtype=F64, **kw):
    """The same moments through integrate_moments and the roughtorch.brdf function (the reference path)."""
    n_, v_, t_, r_ = (x.to(dtype) for x in (n, v, t, r))
    p_ = {k: x.to(dtype) for k, x in params.items()}

    def R(w, idx):
        f = fn(w, v_[idx][:, None], n_[idx][:, None], t_[idx][:, None], **{k: x[idx][:, None] for k, x in p_.items()})
        return f * (w * n_[idx][:, None]).sum(-1).clamp_min(0)

    return integrate_moments(R, r_, n_, scale.to(dtype), rule, **kw)


def _rel(a, b):
    """Largest error of each moment relative to that pixel's M0 (moments are O(M0))."""
    s = b[0].abs()
    return [((x - y).abs().reshape(x.shape[0], -1).amax(-1) / s).max().item() for x, y in zip(a, b)]


# every model with each of its Fresnel options (Ward takes f0 only)
_CASES = [("ward", None), ("ward", "f0"), ("beckmann", None), ("beckmann", "f0"), ("beckmann", "ior"),
          ("ggx", None), ("ggx", "f0"), ("ggx", "ior")]


@pytest.mark.parametrize("model,fresnel", _CASES)
@pytest.mark.parametrize("cone", [False, True], ids=["hemisphere", "cone"])
def test_agrees_with_brdf_float64(model, fresnel, cone):
    """Same rule, float64: the fused kernel equals integrate_moments with roughtorch.brdf to 1e-12 relative
    (measured <= 2e-14): the local-frame formulas are the models' formulas, node for node."""
    n, v, t, r, p, s = _pixels(12, seed=1)
    params = {"alpha_u": p["alpha_u"], "alpha_v": p["alpha_v"]}
    if fresnel:
        params[fresnel] = p[fresnel]
    kw = dict(cone_axis=v, cos_half=math.cos(1.0)) if cone else {}
    rule = QuadratureRule(16, 24)
    got = lobe_moments(model, r, n, v, t, params, s, rule, F64, **kw)
    want = _generic(MODELS[model], n, v, t, r, params, s, rule, **kw)
    assert max(_rel(got, want)) < 1e-12


@pytest.mark.parametrize("model", ["ward", "beckmann"])
def test_float32_accuracy_vs_denser_rule(model):
    """float32 fused kernel with the default rule vs the float64 reference with 4x radial and 2.7x azimuthal
    nodes: rel. error of M0 and of sigma (both axes) < 1e-4 for alpha 0.02, 0.1, 0.4 at view 0 and 45 deg and for
    the benchmark's anisotropic lobe (alpha_u, alpha_v) = (0.1, 0.3) at view 0, 45 and 70 deg."""
    cases = [(a, a, th) for a in (0.02, 0.1, 0.4) for th in (0.0, 45.0)] + [(0.1, 0.3, th) for th in (0.0, 45, 70)]
    v = torch.tensor([[math.sin(math.radians(c[2])), 0.0, math.cos(math.radians(c[2]))] for c in cases], dtype=F64)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand_as(v)
    t = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64).expand_as(v)
    params = {"alpha_u": torch.tensor([c[0] for c in cases], dtype=F64),
              "alpha_v": torch.tensor([c[1] for c in cases], dtype=F64)}
    cv = (n * v).sum(-1)
    r = 2 * cv[:, None] * n - v
    s = lobe_scale(params, cv)
    m = lobe_moments(model, r, n, v, t, params, s, DEFAULT_RULE, torch.float32)
    M = _generic(MODELS[model], n, v, t, r, params, s, DEFAULT_RULE.refined())
    e0 = ((m[0] - M[0]) / M[0]).abs()
    es = ((_sigma(*m) - _sigma(*M)) / _sigma(*M)).abs().amax(-1)
    assert e0.max() < 1e-4, e0
    assert es.max() < 1e-4, es


def test_float32_close_to_float64():
    """Per-node float32 arithmetic: M0 within 1e-5 and every moment within 1e-5 of M0 of the float64 kernel
    (measured ~3e-6 worst with a dielectric Fresnel), alpha down to 0.02, random geometry."""
    n, v, t, r, p, s = _pixels(64, seed=2, alpha=(0.02, 0.3))
    for model, extra in (("ward", {}), ("ggx", {"ior": p["ior"]}), ("beckmann", {"f0": p["f0"]})):
        params = {"alpha_u": p["alpha_u"], "alpha_v": p["alpha_v"], **extra}
        a = lobe_moments(model, r, n, v, t, params, s, DEFAULT_RULE, torch.float32)
        b = lobe_moments(model, r, n, v, t, params, s, DEFAULT_RULE, F64)
        assert max(_rel(a, b)) < 1e-5, model


def test_thread_count_invariant():
    """Blocks are independent of the worker count: 1 and 2 threads give bit-identical moments (600 pixels:
    several blocks)."""
    n, v, t, r, p, s = _pixels(600, seed=3)
    params = {"alpha_u": p["alpha_u"], "alpha_v": p["alpha_v"]}
    rule = QuadratureRule(8, 12)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a = lobe_moments("ward", r, n, v, t, params, s, rule)
        torch.set_num_threads(2)
        b = lobe_moments("ward", r, n, v, t, params, s, rule)
    finally:
        torch.set_num_threads(old)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_simulator_fused_path_equals_generic_path():
    """simulate_capture with registry names (fused kernel) equals the same models passed as callables (generic
    lobe_nodes path) to 1e-12 in float64, for a model_map mixing Ward and GGX with a Schlick f0."""
    scene = sphere_scene(10)
    mm = (torch.arange(100).reshape(10, 10) % 2).to(torch.long)
    kw = dict(params={"alpha_u": 0.05, "alpha_v": 0.2, "f0": 0.04}, model_map=mm)
    fast = simulate_capture(scene, Material(brdf=["ward", "ggx"], **kw), dtype=F64)
    slow = simulate_capture(scene, Material(brdf=[lambda *a, **k: ward(*a, **k), lambda *a, **k: ggx(*a, **k)],
                                            **kw), dtype=F64)
    scale = fast.spec_m0.abs().max()
    for name in ("spec_m0", "spec_m1", "spec_m2"):
        assert (getattr(fast, name) - getattr(slow, name)).abs().max() < 1e-12 * scale
    assert (fast.specular - slow.specular).abs().max() < 1e-12 * fast.specular.abs().max()


def test_supported_and_errors():
    a = torch.full((2,), 0.1, dtype=F64)
    assert fused_supported("ward", {"alpha_u": a, "alpha_v": a})
    assert not fused_supported("ward", {"alpha_u": a, "alpha_v": a, "ior": a})  # Ward has no ior
    assert not fused_supported("blinn_phong", {"exponent": a})
    assert not fused_supported("ggx", {"alpha_u": a.clone().requires_grad_(True), "alpha_v": a})  # autograd
    n = torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=F64)
    t = torch.tensor([[1.0, 0.0, 0.0]] * 2, dtype=F64)
    with pytest.raises(RoughtorchError):
        lobe_moments("lambert", n, n, n, t, {}, a)
    with pytest.raises(RoughtorchError):
        lobe_moments("ggx", n, n, n, t, {"alpha_u": a, "alpha_v": a, "f0": a, "ior": a + 1}, a)
