"""Per-pixel moment quadrature (roughtorch.sim.quadrature): analytic Lambert moments, accuracy against a much
denser rule (Ward, Beckmann; alpha 0.02..0.4; view 0 and 45 deg), cone truncation, float32 vs float64."""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.brdf import beckmann, ward
from roughtorch.errors import RoughtorchError
from roughtorch.sim.quadrature import (
    DEFAULT_RULE,
    QuadratureRule,
    integrate_moments,
    lobe_nodes,
)
from roughtorch.sim.reflectance import lobe_scale
from roughtorch.statistics import branchless_onb

F64 = torch.float64


def _sigma(m0, m1, m2):
    """Reference sigma_u >= sigma_v (eigh, float64, tests only)."""
    mu = m1 / m0[:, None]
    cov = m2 / m0[:, None, None] - mu[:, :, None] * mu[:, None, :]
    m = mu / mu.norm(dim=-1, keepdim=True)
    P = torch.eye(3, dtype=F64) - m[:, :, None] * m[:, None, :]
    ev = torch.linalg.eigvalsh(P @ cov @ P)
    return ev[:, 1:].flip(-1).clamp_min(0).sqrt()


def _lobe_setup(model, cases, dtype=F64):
    """One pixel per (alpha, view angle deg): flat normal +z, tangent +x."""
    v = torch.tensor([[math.sin(math.radians(t)), 0.0, math.cos(math.radians(t))] for _, t in cases], dtype=dtype)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype).expand_as(v)
    t = torch.tensor([[1.0, 0.0, 0.0]], dtype=dtype).expand_as(v)
    a = torch.tensor([c[0] for c in cases], dtype=dtype)
    r = 2 * (n * v).sum(-1, keepdim=True) * n - v

    def R(w, idx):
        f = model(w, v[idx][:, None], n[idx][:, None], t[idx][:, None], a[idx][:, None], a[idx][:, None])
        return f * w[..., 2].clamp_min(0)

    scale = lobe_scale({"alpha_u": a.to(F64)}, (n * v).sum(-1).to(F64)).to(dtype)
    return R, r, n, scale


def test_frame_orthonormal():
    c = torch.nn.functional.normalize(torch.randn(200, 3, dtype=F64), dim=-1)
    c[0] = torch.tensor([0, 0, -1.0])
    c[1] = torch.tensor([0, 0, 1.0])
    e1, e2 = branchless_onb(c)
    F = torch.stack([e1, e2, c], -1)
    torch.testing.assert_close(F.transpose(-1, -2) @ F, torch.eye(3, dtype=F64).expand(200, 3, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(F), torch.ones(200, dtype=F64), atol=1e-12, rtol=0)


def test_nodes_shapes_and_solid_angle():
    """Weights of the hemisphere rule sum to 2 pi (the integral of 1 over n.w > 0), any centre."""
    n = torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=F64)
    c = torch.nn.functional.normalize(torch.tensor([[0, 0, 1.0], [0.5, 0, 1], [0.9, 0.3, 0.2]], dtype=F64), dim=-1)
    w, loc, wt = lobe_nodes(c, n, torch.full((3,), 0.3, dtype=F64))
    K = DEFAULT_RULE.n_radial * DEFAULT_RULE.n_azimuth
    assert w.shape == (3, K, 3) and loc.shape == (3, K, 3) and wt.shape == (3, K)
    assert (w[..., 2] > 0).all()
    torch.testing.assert_close(wt.sum(-1), torch.full((3,), 2 * math.pi, dtype=F64), rtol=1e-10, atol=0)


def test_lambert_moments_analytic():
    """Lambert R = max(0, n.w)/pi: M0 = 1, M1 = 2/3 n, M2 = (I + n n^T)/4 to 1e-6 (exactly polynomial:
    the rule reaches ~1e-12)."""
    n = torch.nn.functional.normalize(torch.randn(16, 3, dtype=F64), dim=-1)
    n[:, 2] = n[:, 2].abs() + 0.1
    n = torch.nn.functional.normalize(n, dim=-1)

    def R(w, idx):
        return (w * n[idx][:, None]).sum(-1).clamp_min(0) / math.pi

    m0, m1, m2 = integrate_moments(R, n, n, torch.ones(16, dtype=F64))
    torch.testing.assert_close(m0, torch.ones(16, dtype=F64), atol=1e-6, rtol=0)
    torch.testing.assert_close(m1, 2 / 3 * n, atol=1e-6, rtol=0)
    torch.testing.assert_close(m2, 0.25 * (torch.eye(3, dtype=F64) + n[:, :, None] * n[:, None, :]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("model", [ward, beckmann], ids=["ward", "beckmann"])
def test_accuracy_vs_denser_rule(model):
    """Rel. error of M0 and of sigma (both axes) of the default rule vs a rule with 4x radial and 2.7x azimuthal
    nodes: below 1e-4 (measured: < 1e-5) for alpha 0.02, 0.1, 0.4 at view 0 and 45 deg."""
    cases = [(a, t) for a in (0.02, 0.1, 0.4) for t in (0.0, 45.0)]
    R, r, n, s = _lobe_setup(model, cases)
    m0, m1, m2 = integrate_moments(R, r, n, s, DEFAULT_RULE)
    M0, M1, M2 = integrate_moments(R, r, n, s, DEFAULT_RULE.refined())
    e0 = ((m0 - M0) / M0).abs()
    es = ((_sigma(m0, m1, m2) - _sigma(M0, M1, M2)) / _sigma(M0, M1, M2)).abs().amax(-1)
    assert e0.max() < 1e-4, e0
    assert es.max() < 1e-4, es
    # sanity of the physics: sigma ~ sqrt(2) alpha at normal incidence for small alpha (small-angle limit:
    # the half-vector slopes spread alpha/sqrt(2) per axis, and reflection doubles the angle)
    assert abs(_sigma(M0, M1, M2)[0, 0].item() / (math.sqrt(2) * 0.02) - 1) < 0.01


def test_float32_close_to_float64():
    """Local-frame accumulation keeps float32 sigma within 1e-4 relative of float64 at alpha = 0.02."""
    cases = [(0.02, 0.0), (0.02, 45.0), (0.3, 30.0)]
    out = []
    for dt in (torch.float32, F64):
        R, r, n, s = _lobe_setup(ward, cases, dt)
        out.append(integrate_moments(R, r, n, s))
    s32, s64 = _sigma(*out[0]), _sigma(*out[1])
    assert ((s32 - s64) / s64).abs().max() < 1e-4
    assert ((out[0][0] - out[1][0]) / out[1][0]).abs().max() < 1e-5


def test_cone_diffuse_analytic():
    """Lambert under a cone of half-angle b about n: M0 = sin^2 b, M1 = 2/3 (1 - cos^3 b) n,
    M2_nn = (1 - cos^4 b)/2, M2_tt = sin^4 b / 4 (a cone centred on the rule's centre: exact to 1e-9)."""
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)

    def R(w, idx):
        return w[..., 2].clamp_min(0) / math.pi

    for b in (0.3, 1.0, math.pi / 2):
        m0, m1, m2 = integrate_moments(R, n, n, torch.ones(1, dtype=F64), cone_axis=n, cos_half=math.cos(b))
        assert abs(m0.item() - math.sin(b) ** 2) < 1e-9
        assert abs(m1[0, 2].item() - 2 / 3 * (1 - math.cos(b) ** 3)) < 1e-9
        assert abs(m2[0, 2, 2].item() - (1 - math.cos(b) ** 4) / 2) < 1e-9
        assert abs(m2[0, 0, 0].item() - math.sin(b) ** 4 / 4) < 1e-9


def test_cone_accuracy_vs_denser_rule():
    """Ward lobes inside a 60 deg cone (view 0 and 20 deg): rel. 1e-4 against the denser rule.  Where the cone
    edge crosses the lobe (view 30 deg: r on the edge) the azimuthal trapezoid loses its spectral rate: there
    the difference is measured 1.7e-4 in M0 and 8.6e-4 in sigma at alpha 0.1 with the defaults (stated in
    docs/simulator-quadrature.md); bounds at ~3-6x that."""
    cases = [(0.02, 0.0), (0.1, 20.0), (0.4, 20.0), (0.1, 30.0)]
    R, r, n, s = _lobe_setup(ward, cases)
    v = torch.tensor([[math.sin(math.radians(t)), 0.0, math.cos(math.radians(t))] for _, t in cases], dtype=F64)
    kw = dict(cone_axis=v, cos_half=math.cos(math.radians(60)))
    m = integrate_moments(R, r, n, s, DEFAULT_RULE, **kw)
    M = integrate_moments(R, r, n, s, DEFAULT_RULE.refined(), **kw)
    e0 = ((m[0] - M[0]) / M[0]).abs()
    es = ((_sigma(*m) - _sigma(*M)) / _sigma(*M)).abs().amax(-1)
    assert e0[:3].max() < 1e-4 and es[:3].max() < 1e-4, (e0, es)
    assert e0[3] < 1e-3 and es[3] < 3e-3, (e0, es)


def test_rule_validation():
    with pytest.raises(RoughtorchError):
        QuadratureRule(0, 4)
    with pytest.raises(RoughtorchError):
        QuadratureRule(8, 2.5)  # type: ignore[arg-type]


@pytest.mark.parametrize("model", [ward, beckmann], ids=["ward", "beckmann"])
def test_accuracy_at_grazing_views(model):
    """The default rule keeps 1e-4 in M0 and sigma for narrow isotropic lobes at oblique and grazing views
    (60, 75, 80 deg), where the reflected lobe is compressed in the plane of incidence."""
    cases = [(a, t) for a in (0.02, 0.06) for t in (60.0, 75.0, 80.0)]
    R, r, n, s = _lobe_setup(model, cases)
    m0, m1, m2 = integrate_moments(R, r, n, s, DEFAULT_RULE)
    M0, M1, M2 = integrate_moments(R, r, n, s, DEFAULT_RULE.refined())
    e0 = ((m0 - M0) / M0).abs()
    es = ((_sigma(m0, m1, m2) - _sigma(M0, M1, M2)) / _sigma(M0, M1, M2)).abs().amax(-1)
    assert e0.max() < 1e-4, e0
    assert es.max() < 1e-4, es
