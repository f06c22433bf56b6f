"""Simulator physics: responses by linearity vs direct quadrature, LED sums, polarization, OLAT, noise."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch.brdf import beckmann, ward
from roughtorch.calib.leds import geodesic_layout
from roughtorch.errors import RoughtorchError
from roughtorch.patterns import SH_9, ConeEmitter, LEDEmitter, PatternSet
from roughtorch.sim import (
    CameraNoise,
    Material,
    apply_noise,
    parse_polarization,
    plane_scene,
    polarized_image,
    simulate_capture,
    sphere_scene,
)

F64 = torch.float64


def _leds(n=60):
    lay = geodesic_layout(n)
    return LEDEmitter(lay.directions, lay.weights)


def test_lambert_sphere_moments_analytic():
    """A Lambert 'specular' model on a sphere: spec M0 = rho_s, M1 = 2/3 rho_s n, M2 = rho_s/4 (I + n n^T) (1e-6);
    the diffuse part is analytic by construction and must agree with the same formula."""
    scene = sphere_scene(12)
    res = simulate_capture(scene, Material(brdf="lambert", params={}, specular_albedo=(0.3, 0.6, 0.9)),
                           dtype=F64)
    m = scene.mask[0, 0]
    n = scene.normal[0].permute(1, 2, 0)[m]  # (Np, 3)
    rho = torch.tensor([0.3, 0.6, 0.9], dtype=F64)
    m0 = res.spec_m0[0].permute(1, 2, 0)[m]
    m1 = res.spec_m1[0].permute(1, 2, 0, 3)[m]
    m2 = res.spec_m2[0].permute(1, 2, 0, 3, 4)[m]
    torch.testing.assert_close(m0, rho.expand_as(m0), atol=1e-6, rtol=0)
    torch.testing.assert_close(m1, 2 / 3 * rho[:, None] * n[:, None], atol=1e-6, rtol=0)
    M2 = 0.25 * rho[:, None, None] * (torch.eye(3, dtype=F64) + n[:, :, None] * n[:, None, :])[:, None]
    torch.testing.assert_close(m2, M2, atol=1e-6, rtol=0)
    d0 = res.diff_m0[0].permute(1, 2, 0)[m]
    torch.testing.assert_close(d0, torch.full_like(d0, 0.5), atol=1e-12, rtol=0)


def _direct_responses(view_deg, alpha, patterns):
    """E_p(w) R(w) integrated directly over the hemisphere around n = +z by an independent rule:
    Gauss-Legendre in s with cos(theta) = s^2 (smooth at the horizon) x trapezoid in phi (600 x 720)."""
    x, w = np.polynomial.legendre.leggauss(600)
    s = torch.tensor((x + 1) / 2, dtype=F64)
    ws = torch.tensor(w / 2, dtype=F64)
    mu = s * s
    nphi = 720
    phi = (torch.arange(nphi, dtype=F64) + 0.5) * 2 * math.pi / nphi
    st = torch.sqrt(1 - mu * mu)
    wdir = torch.stack([st[:, None] * torch.cos(phi), st[:, None] * torch.sin(phi), mu[:, None].expand(-1, nphi)], -1)
    weight = (ws * 2 * s)[:, None] * (2 * math.pi / nphi)
    th = math.radians(view_deg)
    v = torch.tensor([math.sin(th), 0.0, math.cos(th)], dtype=F64)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    t = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
    R = beckmann(wdir, v, n, t, alpha, alpha) * mu[:, None]
    E = patterns(wdir)  # (S, A, P)
    return (E * (R * weight)[..., None]).sum((0, 1))


@pytest.mark.parametrize("view_deg", [0.0, 40.0])
def test_continuous_responses_equal_direct_quadrature(view_deg):
    """Responses from moments (I = c M0 + b.M1 + tr(A M2)) equal the direct integral of E_p(w) R(w) (1e-6 rel)."""
    ps = PatternSet.from_specs(SH_9)
    scene = plane_scene(1, view_angle=math.radians(view_deg))
    res = simulate_capture(scene, Material(brdf="beckmann", params={"alpha_u": 0.3, "alpha_v": 0.3},
                                           specular_albedo=(1, 1, 1)), ps, dtype=F64)
    got = res.specular[0, :, 0, 0, 0]
    want = _direct_responses(view_deg, 0.3, ps)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-9)


def test_led_responses_equal_explicit_sum():
    """On an LED stage the response is sum_i W_i E_p(l_i) R(l_i) (explicit sum, 1e-10 rel in float64)."""
    em = _leds(80)
    ps = PatternSet.from_specs(SH_9)
    scene = sphere_scene(6)
    mat = Material(brdf="ward", params={"alpha_u": 0.2, "alpha_v": 0.35}, diffuse_albedo=(0.2, 0.4, 0.6))
    res = simulate_capture(scene, mat, ps, emitter=em, dtype=F64)
    m = scene.mask[0, 0]
    n = scene.normal[0].permute(1, 2, 0)[m][:, None]
    v = scene.view[0].permute(1, 2, 0)[m][:, None]
    t = scene.tangent[0].permute(1, 2, 0)[m][:, None]
    L, W = em.directions, em.weights
    cos = (L[None] * n).sum(-1).clamp_min(0)
    Rs = ward(L[None].expand(n.shape[0], -1, -1), v, n, t, 0.2, 0.35) * cos  # (Np, N)
    E = ps(L)  # (N, P)
    want_s = (Rs * W) @ E  # (Np, P)
    want_d = (cos / math.pi * W) @ E
    got_s = res.specular[0, :, 0].permute(1, 2, 0)[m]
    got_d = res.diffuse[0, :, 1].permute(1, 2, 0)[m]
    torch.testing.assert_close(got_s, want_s, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got_d, 0.4 * want_d, rtol=1e-10, atol=1e-12)


def test_finite_led_size_converges_to_point():
    em = _leds(40)
    scene = sphere_scene(6)
    mat = Material(params={"alpha_u": 0.3, "alpha_v": 0.3})
    a = simulate_capture(scene, mat, emitter=em, dtype=F64)
    b = simulate_capture(scene, mat, emitter=em, dtype=F64, led_radius=1e-4)
    c = simulate_capture(scene, mat, emitter=em, dtype=F64, led_radius=math.radians(5))
    torch.testing.assert_close(b.specular, a.specular, rtol=1e-5, atol=1e-8)
    assert (c.specular - a.specular).abs().max() > 1e-4  # a 5 deg disk does change a 0.3 lobe's samples


def test_olat_sums_to_pattern_images():
    """sum_i E_p(l_i) image_i equals the pattern-mode image (1e-5 rel), per polarization."""
    em = _leds(50)
    ps = PatternSet.from_specs(("const", "x", "zz", "sh:2,2"))
    scene = sphere_scene(8)
    mat = Material(params={"alpha_u": 0.15, "alpha_v": 0.3}, diffuse_albedo=(0.3, 0.2, 0.1))
    pat = simulate_capture(scene, mat, ps, emitter=em)
    olat = simulate_capture(scene, mat, ps, emitter=em, olat=True)
    assert len(olat.entries) == 2 * len(em) and all("light" in e for e in olat.entries)
    imgs = {(e["light"], e["polarization"]): im.to(F64) for e, im in olat.images()}
    E = ps(em.directions)  # (N, P)
    for k, (entry, img) in enumerate(pat.images()):
        p, pol = k // 2, entry["polarization"]
        summed = sum(E[i, p] * imgs[(i, pol)] for i in range(len(em)))
        torch.testing.assert_close(img.to(F64), summed, rtol=1e-5, atol=1e-7)


def test_polarization_identities_and_malus():
    D = torch.rand(3, 4, 4, dtype=F64)
    S = torch.rand(3, 4, 4, dtype=F64)
    ext = 200.0
    par = polarized_image(D, S, "parallel", ext)
    cr = polarized_image(D, S, "cross", ext)
    torch.testing.assert_close(par, D / 2 + S)
    torch.testing.assert_close(cr, D / 2 + S / ext)
    torch.testing.assert_close(polarized_image(D, S, "cross"), D / 2)
    torch.testing.assert_close(polarized_image(D, S, "none"), D + S)
    # Malus: I(theta) = D/2 + S (cos^2 + sin^2/ext); complementary angles sum to D + S (1 + 1/ext)
    for th in (0.0, 30.0, 45.0, 90.0, 135.0):
        c2 = math.cos(math.radians(th)) ** 2
        torch.testing.assert_close(polarized_image(D, S, th, ext), D / 2 + S * (c2 + (1 - c2) / ext))
        torch.testing.assert_close(polarized_image(D, S, th, ext) + polarized_image(D, S, th + 90, ext),
                                   D + S * (1 + 1 / ext))
    torch.testing.assert_close(polarized_image(D, S, 0.0, ext), par)
    torch.testing.assert_close(polarized_image(D, S, 90.0, ext), cr)
    # specular polarization angle phi_s shifts the maximum
    torch.testing.assert_close(polarized_image(D, S, 60.0, None, math.radians(60)), D / 2 + S)


def test_angle_series_capture():
    scene = sphere_scene(6)
    res = simulate_capture(scene, patterns=("const",), polarization="angles:0,45,90,135")
    imgs = [im.to(F64) for _, im in res.images()]
    assert [e["polarization"] for e in res.entries] == [0.0, 45.0, 90.0, 135.0]
    torch.testing.assert_close(imgs[0] + imgs[2], imgs[1] + imgs[3], rtol=1e-6, atol=1e-7)
    D, S = res.diffuse[0, 0], res.specular[0, 0]
    torch.testing.assert_close(imgs[1], (D / 2 + S / 2) * scene.mask[0], rtol=1e-6, atol=1e-7)


def test_cone_emitter_capture_and_setups():
    scene = sphere_scene(8)
    cone = ConeEmitter(scene.camera.view, math.radians(50))
    res = simulate_capture(scene, patterns=("const", "x", "-x"), emitter=cone, setup="reflective_dome")
    assert res.setup == "reflective_dome"
    full = simulate_capture(scene, patterns=("const", "x", "-x"))
    assert (res.specular <= full.specular + 1e-6).all() and (res.diffuse <= full.diffuse + 1e-6).all()
    m = scene.mask[0, 0]
    # a cone smaller than the hemisphere loses diffuse light everywhere
    assert res.diff_m0[0, 0][m].max() < 0.5 * math.sin(math.radians(50)) ** 2 + 1e-6
    with pytest.raises(RoughtorchError):
        simulate_capture(scene, emitter=cone, setup="led_sphere")
    with pytest.raises(RoughtorchError):
        simulate_capture(scene, olat=True)
    with pytest.raises(RoughtorchError):
        simulate_capture(scene, setup="nowhere")


def test_parse_polarization_errors():
    assert parse_polarization("cross_parallel") == ["cross", "parallel"]
    assert parse_polarization(["cross", 45]) == ["cross", 45.0]
    for bad in ("sideways", "angles:", "angles:a,b", ["up"], []):
        with pytest.raises(RoughtorchError):
            parse_polarization(bad)


def test_model_map_regions():
    """Two models chosen per pixel: each region equals a single-model simulation of that model."""
    scene = sphere_scene(10)
    params = {"alpha_u": 0.2, "alpha_v": 0.2}
    labels = torch.zeros(10, 10, dtype=torch.long)
    labels[:, 5:] = 1
    mixed = simulate_capture(scene, Material(brdf=("ward", "beckmann"), params=params, model_map=labels), dtype=F64)
    a = simulate_capture(scene, Material(brdf="ward", params=params), dtype=F64)
    b = simulate_capture(scene, Material(brdf="beckmann", params=params), dtype=F64)
    torch.testing.assert_close(mixed.specular[..., :5], a.specular[..., :5])
    torch.testing.assert_close(mixed.specular[..., 5:], b.specular[..., 5:])
    with pytest.raises(RoughtorchError):
        simulate_capture(scene, Material(brdf=("ward", "beckmann"), params=params))


def test_noise_statistics():
    """Shot noise: mean x, variance x / gain (stored units); read noise adds (r / gain)^2; values are
    multiples of the quantisation step; saturation clips; a seed reproduces the draw."""
    x = torch.full((200_000,), 0.8, dtype=F64)
    nz = CameraNoise(gain=500.0, full_well=1e6, read_noise=0.0, bits=None, seed=3)
    y = apply_noise(x, nz)
    # 5-sigma bounds of the sample mean and variance
    var = 0.8 / 500.0
    assert abs(y.mean().item() - 0.8) < 5 * math.sqrt(var / x.numel())
    assert abs(y.var().item() / var - 1) < 5 * math.sqrt(2 / x.numel())
    nz2 = CameraNoise(gain=500.0, full_well=1e6, read_noise=20.0, bits=None, seed=3)
    var2 = var + (20.0 / 500.0) ** 2
    assert abs(apply_noise(x, nz2).var().item() / var2 - 1) < 5 * math.sqrt(2 / x.numel())
    q = CameraNoise(gain=1000.0, full_well=4000.0, read_noise=2.0, bits=8, seed=1)
    yq = apply_noise(torch.linspace(0, 6, 1000, dtype=F64), q)
    k = yq / q.step
    torch.testing.assert_close(k, torch.round(k), atol=1e-9, rtol=0)
    assert yq.max().item() <= q.saturation + 1e-12 and (yq == q.saturation).sum() > 100
    torch.testing.assert_close(apply_noise(x[:1000], nz), apply_noise(x[:1000], nz))
    assert not torch.equal(apply_noise(x[:1000], nz), apply_noise(x[:1000], CameraNoise(gain=500.0, seed=4,
                                                                                          bits=None)))
    with pytest.raises(RoughtorchError):
        CameraNoise(gain=-1.0)
    with pytest.raises(RoughtorchError):
        apply_noise(x, nz, exposure=0.0)


def test_noisy_capture_reproducible_and_unbiased():
    scene = sphere_scene(16)
    nz = CameraNoise(gain=2000.0, full_well=1e5, read_noise=1.0, bits=16, seed=7)
    res = simulate_capture(scene, patterns=("const",), noise=nz, exposure=2.0)
    a = [im for _, im in res.images()]
    b = [im for _, im in res.images()]
    assert all(torch.equal(p, q) for p, q in zip(a, b))
    clean = res.clean_image(1).to(torch.float32)  # parallel, times exposure 2
    m = scene.mask[0, 0]
    diff = (a[1] - clean)[:, m]
    bound = 5 * math.sqrt(clean[:, m].mean().item() / nz.gain / diff.numel())  # 5 sigma of the mean
    assert abs(diff.mean().item()) < bound
    assert res.entries[0]["exposure"] == 2.0
