"""Tests of roughtorch.brdf: physics (reciprocity, energy, normalisation), independent formulas, edge cases.

Tolerances and why:
* Reciprocity: 1e-12 relative in float64 (the implementations are symmetric up to rounding).
* Independent formulas: 1e-10 relative in float64; the reference below is a scalar ``math``
  implementation written from the papers in angle form (theta, phi via acos/atan2), a different
  computation path from the vectorised torch code.
* Quadrature: Gauss-Legendre in a roughness-adapted polar variable around the mirror direction, with the
  horizon cut found per azimuth, so the integrand is smooth on the integration domain and the rule
  converges fast; every integral is computed at two resolutions and the difference bounds its error.
"""
from __future__ import annotations

import importlib
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from roughtorch import brdf
from roughtorch.brdf import MODELS
from roughtorch.errors import RoughtorchError, ShapeError

F64 = torch.float64

# ----------------------------------------------------------------------------------------------------
# helpers


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)


def _random_frames(n: int, gen: torch.Generator):
    """Random normals and tangents (orthogonal unit) plus wi, wo in the upper hemisphere of each normal."""
    normal = _unit(torch.randn(n, 3, dtype=F64, generator=gen))
    t = torch.randn(n, 3, dtype=F64, generator=gen)
    t = _unit(t - (t * normal).sum(-1, keepdim=True) * normal)

    def upper():
        w = _unit(torch.randn(n, 3, dtype=F64, generator=gen))
        c = (w * normal).sum(-1, keepdim=True)
        return torch.where(c < 0, w - 2 * c * normal, w)

    return upper(), upper(), normal, t


def _spherical(theta: float, phi: float) -> torch.Tensor:
    return torch.tensor(
        [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)], dtype=F64
    )


N_Z = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
T_X = torch.tensor([1.0, 0.0, 0.0], dtype=F64)

# every model with parameters that exercise it (anisotropic where it can be), F = 1
CASES = {
    "lambert": {},
    "ward": {"alpha_u": 0.15, "alpha_v": 0.4},
    "beckmann": {"alpha_u": 0.15, "alpha_v": 0.4},
    "ggx": {"alpha_u": 0.15, "alpha_v": 0.4},
    "blinn_phong": {"exponent": 30.0},
    "ashikhmin_shirley": {"n_u": 80.0, "n_v": 10.0},
}
# with Fresnel / options
VARIANTS = [
    ("lambert", {}),
    ("ward", {"alpha_u": 0.15, "alpha_v": 0.4}),
    ("ward", {"alpha_u": 0.15, "alpha_v": 0.4, "f0": 0.1}),
    ("beckmann", {"alpha_u": 0.15, "alpha_v": 0.4}),
    ("beckmann", {"alpha_u": 0.15, "alpha_v": 0.4, "f0": 0.04, "masking": "separable"}),
    ("beckmann", {"alpha_u": 0.3, "alpha_v": 0.2, "ior": 1.5}),
    ("ggx", {"alpha_u": 0.15, "alpha_v": 0.4}),
    ("ggx", {"alpha_u": 0.15, "alpha_v": 0.4, "f0": 0.04, "masking": "separable"}),
    ("ggx", {"alpha_u": 0.3, "alpha_v": 0.2, "ior": 1.5}),
    ("blinn_phong", {"exponent": 30.0}),
    ("blinn_phong", {"exponent": 30.0, "normalization": "exact"}),
    ("ashikhmin_shirley", {"n_u": 80.0, "n_v": 10.0}),
    ("ashikhmin_shirley", {"n_u": 80.0, "n_v": 10.0, "f0": 0.1}),
]
VARIANT_IDS = [f"{m}-{'-'.join(f'{k}{v}' for k, v in p.items())}" for m, p in VARIANTS]


def _params(p: dict, dtype=F64, device="cpu") -> dict:
    return {k: (torch.tensor(v, dtype=dtype, device=device) if isinstance(v, float) else v) for k, v in p.items()}


# ----------------------------------------------------------------------------------------------------
# independent scalar implementations from the papers (math only, angle form)


def _local(w, n, t):
    n, t = np.asarray(n, float), np.asarray(t, float)
    b = np.cross(n, t)
    w = np.asarray(w, float)
    return float(w @ t), float(w @ b), float(w @ n)


def _angles(w, n, t):
    x, y, z = _local(w, n, t)
    r = math.sqrt(x * x + y * y + z * z)
    return math.acos(z / r), math.atan2(y, x)


def _half(wi, wo):
    return np.asarray(wi, float) + np.asarray(wo, float)


def ref_ward(wi, wo, n, t, au, av):
    """Walter 2005, Notes on the Ward BRDF: exact halfway vector form."""
    th, ph = _angles(_half(wi, wo), n, t)
    ci, co = _local(wi, n, t)[2], _local(wo, n, t)[2]
    e = math.tan(th) ** 2 * (math.cos(ph) ** 2 / au**2 + math.sin(ph) ** 2 / av**2)
    return math.exp(-e) / (4 * math.pi * au * av * math.sqrt(ci * co))


def ref_d_beckmann(th, ph, au, av):
    """Walter 2007 Beckmann D, anisotropic (Heitz 2014)."""
    e = math.tan(th) ** 2 * (math.cos(ph) ** 2 / au**2 + math.sin(ph) ** 2 / av**2)
    return math.exp(-e) / (math.pi * au * av * math.cos(th) ** 4)


def ref_d_ggx(th, ph, au, av):
    """Walter 2007 GGX D, anisotropic (Heitz 2014)."""
    e = math.tan(th) ** 2 * (math.cos(ph) ** 2 / au**2 + math.sin(ph) ** 2 / av**2)
    return 1.0 / (math.pi * au * av * math.cos(th) ** 4 * (1 + e) ** 2)


def _alpha_proj(ph, au, av):
    return math.sqrt(math.cos(ph) ** 2 * au**2 + math.sin(ph) ** 2 * av**2)


def ref_g1_beckmann(th, ph, au, av):
    """Walter 2007: G1 = 2 / (1 + erf(a) + exp(-a^2)/(a sqrt(pi))), a = 1/(alpha tan theta)."""
    a = 1.0 / (_alpha_proj(ph, au, av) * math.tan(th))
    return 2.0 / (1.0 + math.erf(a) + math.exp(-a * a) / (a * math.sqrt(math.pi)))


def ref_g1_ggx(th, ph, au, av):
    """Walter 2007: G1 = 2 / (1 + sqrt(1 + alpha^2 tan^2 theta))."""
    return 2.0 / (1.0 + math.sqrt(1.0 + _alpha_proj(ph, au, av) ** 2 * math.tan(th) ** 2))


def ref_fresnel_dielectric(c, eta):
    """Walter 2007 eq. 22."""
    g = math.sqrt(eta * eta - 1 + c * c)
    return 0.5 * (g - c) ** 2 / (g + c) ** 2 * (1 + ((c * (g + c) - 1) / (c * (g - c) + 1)) ** 2)


def ref_microfacet(dist, wi, wo, n, t, au, av, masking="correlated", f0=None, ior=None):
    """Walter 2007 eq. 20: F G D / (4 |i.n| |o.n|)."""
    d_fn, g1_fn = {"beckmann": (ref_d_beckmann, ref_g1_beckmann), "ggx": (ref_d_ggx, ref_g1_ggx)}[dist]
    h = _half(wi, wo)
    h = h / np.linalg.norm(h)
    th, ph = _angles(h, n, t)
    thi, phi_i = _angles(wi, n, t)
    tho, phi_o = _angles(wo, n, t)
    g1i, g1o = g1_fn(thi, phi_i, au, av), g1_fn(tho, phi_o, au, av)
    if masking == "correlated":  # Heitz 2014: Lambda = 1/G1 - 1
        g = 1.0 / (1.0 + (1.0 / g1i - 1.0) + (1.0 / g1o - 1.0))
    else:
        g = g1i * g1o
    c = float(np.asarray(wi, float) @ h)
    fr = 1.0
    if f0 is not None:
        fr = f0 + (1 - f0) * (1 - c) ** 5
    if ior is not None:
        fr = ref_fresnel_dielectric(c, ior)
    return fr * d_fn(th, ph, au, av) * g / (4 * math.cos(thi) * math.cos(tho))


def ref_ashikhmin_shirley(wi, wo, n, t, nu, nv, f0=None):
    """Ashikhmin & Shirley 2000 eq. 4 with Schlick Fresnel."""
    h = _half(wi, wo)
    h = h / np.linalg.norm(h)
    th, ph = _angles(h, n, t)
    ci, co = _local(wi, n, t)[2], _local(wo, n, t)[2]
    k_h = float(np.asarray(wi, float) @ h)
    e = nu * math.cos(ph) ** 2 + nv * math.sin(ph) ** 2
    fr = 1.0 if f0 is None else f0 + (1 - f0) * (1 - k_h) ** 5
    return math.sqrt((nu + 1) * (nv + 1)) / (8 * math.pi) * math.cos(th) ** e / (k_h * max(ci, co)) * fr


def ref_blinn_phong(wi, wo, n, t, exponent):
    """(n + 8) / (8 pi) cos^n theta_h."""
    th, _ = _angles(_half(wi, wo), n, t)
    return (exponent + 8) / (8 * math.pi) * math.cos(th) ** exponent


# ----------------------------------------------------------------------------------------------------
# quadrature


def _gauss01(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    x, w = np.polynomial.legendre.leggauss(n)
    return torch.tensor(0.5 * (x + 1), dtype=F64), torch.tensor(0.5 * w, dtype=F64)


def _theta_of_x(x: torch.Tensor, a: float):
    """theta = atan(a tan(pi x / 2)) and d theta / d x: polar nodes concentrated within ~a of the axis."""
    tau = torch.tan(0.5 * math.pi * x)
    return torch.atan(a * tau), 0.5 * math.pi * a * (1 + tau * tau) / (1 + (a * tau) ** 2)


def _x_of_theta(theta: torch.Tensor, a: float) -> torch.Tensor:
    return torch.atan(torch.tan(theta) / a) * (2 / math.pi)


def _h_dirs(theta, phi):
    st = torch.sin(theta)
    return torch.stack([st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)], -1)


def _horizon_cut(wo: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Per azimuth of h, the polar angle where wi = reflect(wo, h) reaches the horizon (one sign change)."""
    def g(theta):
        h = _h_dirs(theta, phi)
        return 2 * (h @ wo) * h[..., 2] - wo[2]

    probe = torch.linspace(0, 0.5 * math.pi, 257, dtype=F64)[:, None].expand(-1, phi.numel())
    sign = g(probe) > 0
    changes = (sign[1:] != sign[:-1]).sum(0)
    if not bool((changes == 1).all()):  # the rule below assumes a single interval [0, cut]
        raise AssertionError("horizon cut is not a single interval")
    lo = torch.zeros_like(phi)
    hi = torch.full_like(phi, 0.5 * math.pi)
    for _ in range(52):
        mid = 0.5 * (lo + hi)
        up = g(mid) > 0
        lo, hi = torch.where(up, mid, lo), torch.where(up, hi, mid)
    return 0.5 * (lo + hi)


def albedo(name: str, params: dict, wo: torch.Tensor, width: float, n_theta: int, n_phi: int) -> float:
    """Directional albedo int f(wi, wo) cos(theta_i) dw_i in the halfway parametrisation.

    wi = 2 (wo.h) h - wo, dw_i = 4 (wo.h) dw_h.  Per azimuth phi of h the polar range [0, cut(phi)] (cut:
    wi on the horizon) is split in two Gauss-Legendre panels: [0, cut - d] in x with theta = atan(width
    tan(pi x / 2)) (nodes concentrated within ~width of the mirror direction), and [cut - d, cut] in theta,
    d = min(cut/2, 0.05), which resolves the masking boundary layer (G -> 0 within ~alpha of the horizon)
    that the first map compresses.  Trapezoid rule (spectral for periodic integrands) in phi.
    """
    phi = (torch.arange(n_phi, dtype=F64) + 0.5) * (2 * math.pi / n_phi)
    cut = _horizon_cut(wo, phi)  # (P,)
    d = torch.minimum(0.5 * cut, torch.full_like(cut, 0.05))
    xg, wg = _gauss01(n_theta)
    # panel A, mapped
    x_end = _x_of_theta(cut - d, width)
    x = xg[:, None] * x_end[None, :]
    th_a, dth_a = _theta_of_x(x, width)
    w_a = wg[:, None] * x_end[None, :] * dth_a
    # panel B, plain theta
    th_b = (cut - d)[None, :] + xg[:, None] * d[None, :]
    w_b = wg[:, None] * d[None, :]
    theta = torch.cat([th_a, th_b], 0)
    wts = torch.cat([w_a, w_b], 0) * (2 * math.pi / n_phi)
    h = _h_dirs(theta, phi.expand_as(theta))
    wi = 2 * (h @ wo)[..., None] * h - wo
    f = brdf.evaluate(name, wi, wo.expand_as(wi), N_Z, T_X, **_params(params))
    integrand = f * wi[..., 2] * 4 * (h @ wo) * torch.sin(theta)
    return float((integrand * wts).sum())


def converged_albedo(name, params, wo, width, n=(48, 48), tol=1e-5) -> float:
    a1 = albedo(name, params, wo, width, *n)
    a2 = albedo(name, params, wo, width, 2 * n[0], 2 * n[1])
    assert abs(a1 - a2) <= tol, f"quadrature not converged: {a1} vs {a2}"
    return a2


def _width(name: str, params: dict) -> float:
    if name in ("ward", "beckmann", "ggx"):
        return min(params["alpha_u"], params["alpha_v"])
    if name == "blinn_phong":
        return math.sqrt(2 / (params["exponent"] + 2))
    if name == "ashikhmin_shirley":
        return math.sqrt(2 / (max(params["n_u"], params["n_v"]) + 2))
    return 1.0


VIEWS_DEG = (0.0, 30.0, 60.0, 80.0)


def _view(theta_deg: float) -> torch.Tensor:
    return _spherical(math.radians(theta_deg), 0.7)


def _hemisphere_h(width: float, n_theta: int, n_phi: int, theta_max=None):
    """Nodes and weights (with sin theta) over h in [0, theta_max(phi)] x [0, 2 pi), mapped Gauss-Legendre."""
    phi = (torch.arange(n_phi, dtype=F64) + 0.5) * (2 * math.pi / n_phi)
    tmax = torch.full_like(phi, 0.5 * math.pi) if theta_max is None else theta_max(phi)
    x_end = _x_of_theta(tmax, width)
    xg, wg = _gauss01(n_theta)
    theta, dth = _theta_of_x(xg[:, None] * x_end[None, :], width)
    w = wg[:, None] * x_end[None, :] * dth * torch.sin(theta) * (2 * math.pi / n_phi)
    return _h_dirs(theta, phi.expand_as(theta)), w


# ----------------------------------------------------------------------------------------------------
# smoke, registry, module == function


def test_registry_keys_and_fields():
    assert set(MODELS) == {"lambert", "ward", "beckmann", "ggx", "blinn_phong", "ashikhmin_shirley"}
    assert MODELS["ward"].params == ("alpha_u", "alpha_v")
    assert MODELS["beckmann"].params == ("alpha_u", "alpha_v") and MODELS["beckmann"].optional == ("f0", "ior")
    assert MODELS["ggx"].optional == ("f0", "ior")
    assert MODELS["blinn_phong"].params == ("exponent",)
    assert MODELS["ashikhmin_shirley"].params == ("n_u", "n_v") and "f0" in MODELS["ashikhmin_shirley"].optional
    for name, info in MODELS.items():
        assert info.name == name
        assert callable(info.function) and issubclass(info.module, torch.nn.Module)
        for p in info.params + info.optional:
            lo, hi = info.ranges[p]
            assert lo < hi
        assert set(info.isotropic_equivalents) == set(info.params)


def test_isotropic_equivalents():
    assert MODELS["lambert"].isotropic(0.3) == {}
    iso = MODELS["blinn_phong"].isotropic(0.1)
    assert iso["exponent"].item() == pytest.approx(2 / 0.01 - 2)
    iso = MODELS["ashikhmin_shirley"].isotropic(torch.tensor([0.1, 2.0], dtype=F64))
    torch.testing.assert_close(iso["n_u"], torch.tensor([198.0, 0.0], dtype=F64))
    assert MODELS["ggx"].isotropic(0.2)["alpha_v"].item() == pytest.approx(0.2)


@pytest.mark.parametrize("name", list(CASES))
def test_module_equals_function_and_evaluate(name, device, dtype):
    gen = torch.Generator().manual_seed(1)
    wi, wo, n, t = (x.to(device, dtype) for x in _random_frames(16, gen))
    p = _params(CASES[name], dtype, device)
    info = MODELS[name]
    f = info.function(wi, wo, n, t, **p)
    assert f.shape == (16,) and f.dtype == dtype and f.device.type == device.type
    torch.testing.assert_close(info.module()(wi, wo, n, t, **p), f, rtol=0, atol=0)
    torch.testing.assert_close(brdf.evaluate(name, wi, wo, n, t, **p), f, rtol=0, atol=0)
    # float32 follows float64 to working precision
    if dtype == torch.float32:
        p64 = _params(CASES[name], F64, device)
        f64 = info.function(*(x.double() for x in (wi, wo, n, t)), **p64)
        torch.testing.assert_close(f.double(), f64, rtol=2e-4, atol=1e-6)


def test_module_options():
    gen = torch.Generator().manual_seed(2)
    wi, wo, n, t = _random_frames(8, gen)
    torch.testing.assert_close(
        brdf.GGX(masking="separable")(wi, wo, n, t, 0.2, 0.3), brdf.ggx(wi, wo, n, t, 0.2, 0.3, masking="separable")
    )
    torch.testing.assert_close(
        brdf.Beckmann("separable")(wi, wo, n, t, 0.2, 0.3, f0=0.5),
        brdf.beckmann(wi, wo, n, t, 0.2, 0.3, 0.5, masking="separable"),
    )
    torch.testing.assert_close(
        brdf.BlinnPhong("exact")(wi, wo, n, None, 5.0), brdf.blinn_phong(wi, wo, n, None, 5.0, normalization="exact")
    )


def test_broadcasting_shapes():
    gen = torch.Generator().manual_seed(3)
    wi, wo, _, _ = _random_frames(20, gen)
    wi = wi[:4].reshape(4, 1, 3)
    wo = wo[:5].reshape(1, 5, 3)
    au = torch.linspace(0.1, 0.5, 4, dtype=F64).reshape(4, 1)
    for name in ("ward", "beckmann", "ggx"):
        f = brdf.evaluate(name, wi, wo, N_Z, T_X, alpha_u=au, alpha_v=0.3)
        assert f.shape == (4, 5)
        # element (i, j) equals the unbatched evaluation
        fij = brdf.evaluate(name, wi[2, 0], wo[0, 3], N_Z, T_X, alpha_u=au[2, 0], alpha_v=0.3)
        assert fij.shape == ()
        torch.testing.assert_close(f[2, 3], fij, rtol=1e-14, atol=0)
        # parameters may add leading dims
        f3 = brdf.evaluate(name, wi, wo, N_Z, T_X, alpha_u=torch.full((2, 1, 1), 0.2, dtype=F64), alpha_v=0.3)
        assert f3.shape == (2, 4, 5)
    assert brdf.lambert(wi, wo, N_Z, None).shape == (4, 5)
    assert brdf.blinn_phong(wi, wo, N_Z, None, torch.tensor([1.0, 10.0, 100.0], dtype=F64).reshape(3, 1, 1)).shape == (3, 4, 5)
    assert brdf.ashikhmin_shirley(wi, wo, N_Z.expand(4, 5, 3), T_X, 10.0, 20.0).shape == (4, 5)


def test_errors():
    w = _spherical(0.3, 0.2)
    with pytest.raises(ShapeError):
        brdf.ward(w[:2], w, N_Z, T_X, 0.1, 0.1)
    with pytest.raises(ShapeError):
        brdf.ward(w.float(), w, N_Z, T_X, 0.1, 0.1)
    with pytest.raises(ShapeError):
        brdf.ward(w, w, N_Z, T_X, torch.tensor(0.1, dtype=torch.float32), 0.1)
    with pytest.raises(ShapeError):
        brdf.ward(w, w, N_Z, T_X, torch.tensor(1), 0.1)
    with pytest.raises(ShapeError):
        brdf.ward(w, w, N_Z, T_X, "0.1", 0.1)
    with pytest.raises(ShapeError):
        brdf.ward(w.expand(4, 3), w.expand(5, 3), N_Z, T_X, 0.1, 0.1)
    with pytest.raises(ShapeError):
        brdf.ggx(w.expand(4, 3), w, N_Z, T_X, torch.full((3,), 0.1, dtype=F64), 0.1)
    with pytest.raises(ShapeError):
        brdf.lambert(w.numpy(), w, N_Z)
    with pytest.raises(RoughtorchError):
        brdf.ggx(w, w, N_Z, T_X, 0.1, 0.1, f0=0.04, ior=1.5)
    with pytest.raises(RoughtorchError):
        brdf.beckmann(w, w, N_Z, T_X, 0.1, 0.1, masking="v-cavity")
    with pytest.raises(RoughtorchError):
        brdf.GGX(masking="nope")
    with pytest.raises(RoughtorchError):
        brdf.BlinnPhong("n+4")
    with pytest.raises(RoughtorchError):
        brdf.blinn_phong(w, w, N_Z, None, 3.0, normalization="n+4")
    with pytest.raises(RoughtorchError):
        brdf.evaluate("phong", w, w, N_Z, T_X)
    with pytest.raises(RoughtorchError):
        brdf.evaluate("ward", w, w, N_Z, T_X, alpha_u=0.1)
    with pytest.raises(RoughtorchError):
        brdf.evaluate("ward", w, w, N_Z, T_X, alpha_u=0.1, alpha_v=0.1, ior=1.5)
    assert issubclass(ShapeError, ValueError)


# ----------------------------------------------------------------------------------------------------
# independent evaluation of the published formulas


def _spot_configs(k: int = 12, seed: int = 4):
    """Random frames and directions with moderate angles (values far from underflow)."""
    gen = torch.Generator().manual_seed(seed)
    wi, wo, n, t = _random_frames(4000, gen)
    ci, co = (wi * n).sum(-1), (wo * n).sum(-1)
    h = _unit(wi + wo)
    keep = (ci > 0.15) & (co > 0.15) & ((h * n).sum(-1) > 0.97)
    idx = torch.nonzero(keep).flatten()[:k]
    assert idx.numel() == k
    return wi[idx], wo[idx], n[idx], t[idx]


REF = {
    "ward": lambda wi, wo, n, t, p: ref_ward(wi, wo, n, t, p["alpha_u"], p["alpha_v"]),
    "blinn_phong": lambda wi, wo, n, t, p: ref_blinn_phong(wi, wo, n, t, p["exponent"]),
    "ashikhmin_shirley": lambda wi, wo, n, t, p: ref_ashikhmin_shirley(wi, wo, n, t, p["n_u"], p["n_v"], p.get("f0")),
    "beckmann": lambda wi, wo, n, t, p: ref_microfacet(
        "beckmann", wi, wo, n, t, p["alpha_u"], p["alpha_v"], p.get("masking", "correlated"), p.get("f0"), p.get("ior")),
    "ggx": lambda wi, wo, n, t, p: ref_microfacet(
        "ggx", wi, wo, n, t, p["alpha_u"], p["alpha_v"], p.get("masking", "correlated"), p.get("f0"), p.get("ior")),
}


@pytest.mark.parametrize(
    "name,p",
    [
        ("ward", {"alpha_u": 0.15, "alpha_v": 0.4}),
        ("ward", {"alpha_u": 0.5, "alpha_v": 0.08}),
        ("beckmann", {"alpha_u": 0.15, "alpha_v": 0.4}),
        ("beckmann", {"alpha_u": 0.6, "alpha_v": 0.2, "masking": "separable", "f0": 0.04}),
        ("beckmann", {"alpha_u": 0.3, "alpha_v": 0.3, "ior": 1.5}),
        ("ggx", {"alpha_u": 0.15, "alpha_v": 0.4}),
        ("ggx", {"alpha_u": 0.9, "alpha_v": 0.2, "masking": "separable", "f0": 0.5}),
        ("ggx", {"alpha_u": 0.3, "alpha_v": 0.3, "ior": 2.4}),
        ("blinn_phong", {"exponent": 25.0}),
        ("ashikhmin_shirley", {"n_u": 80.0, "n_v": 10.0}),
        ("ashikhmin_shirley", {"n_u": 5.0, "n_v": 300.0, "f0": 0.1}),
    ],
)
def test_against_published_formula(name, p):
    wi, wo, n, t = _spot_configs()
    got = brdf.evaluate(name, wi, wo, n, t, **_params(p))
    want = torch.tensor([REF[name](a.numpy(), b.numpy(), c.numpy(), d.numpy(), p) for a, b, c, d in zip(wi, wo, n, t)],
                        dtype=F64)
    # spot values are meaningful (relative comparison of non-underflowed numbers, most of them O(1e-3) or more)
    assert bool((want > 1e-30).all()) and int((want > 1e-3).sum()) >= 4
    torch.testing.assert_close(got, want, rtol=1e-10, atol=0)


def test_fresnel_against_formulas():
    c = torch.linspace(0.01, 1.0, 50, dtype=F64)
    for eta in (1.33, 1.5, 2.4):
        got = brdf.dielectric(c, torch.tensor(eta, dtype=F64))
        want = torch.tensor([ref_fresnel_dielectric(float(ci), eta) for ci in c], dtype=F64)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
        # normal incidence ((eta - 1)/(eta + 1))^2, grazing -> 1
        assert got[-1].item() == pytest.approx(((eta - 1) / (eta + 1)) ** 2, rel=1e-12)
        assert brdf.dielectric(torch.tensor(1e-9, dtype=F64), torch.tensor(eta, dtype=F64)).item() > 0.9999
    # eta = 1: no interface, no reflection; eta < 1: total internal reflection beyond the critical angle
    assert brdf.dielectric(c, torch.tensor(1.0, dtype=F64)).abs().max().item() < 1e-15
    inner = brdf.dielectric(c, torch.tensor(1 / 1.5, dtype=F64))
    crit = math.sqrt(1 - (1 / 1.5) ** 2)
    assert bool((inner[c < crit] == 1).all()) and bool((inner[c > crit + 1e-3] < 1).all())
    f0 = torch.tensor(0.04, dtype=F64)
    torch.testing.assert_close(brdf.schlick(c, f0), 0.04 + 0.96 * (1 - c) ** 5, rtol=1e-14, atol=0)
    assert brdf.schlick(torch.ones((), dtype=F64), f0).item() == pytest.approx(0.04)


# ----------------------------------------------------------------------------------------------------
# reciprocity, non-negativity, edge cases


@pytest.mark.parametrize("name,p", VARIANTS, ids=VARIANT_IDS)
def test_reciprocity(name, p):
    gen = torch.Generator().manual_seed(5)
    wi, wo, n, t = _random_frames(500, gen)
    f1 = brdf.evaluate(name, wi, wo, n, t, **_params(p))
    f2 = brdf.evaluate(name, wo, wi, n, t, **_params(p))
    assert bool((f1 > 0).any())
    torch.testing.assert_close(f1, f2, rtol=1e-12, atol=0)


def _edge_directions(dtype):
    """Pairs (wi, wo) at the edges: grazing (cos 0 exact, 1e-4, 1e-7, 1e-12), below, wi = -wo, n.h = 0."""
    s = lambda th, ph: _spherical(th, ph)  # noqa: E731
    hp = 0.5 * math.pi
    pairs = [
        (s(0, 0), s(0, 0)),  # normal, normal
        (s(hp, 0), s(hp, math.pi)),  # both exactly grazing, mirror pair (h = n but cos = 0)
        (s(hp, 0), s(hp, 0.5 * math.pi)),  # both grazing, n.h = 0
        (s(hp, 0), s(hp, 0)),  # wi = wo grazing
        (s(0.3, 0.2), -s(0.3, 0.2)),  # wi = -wo
        (s(0.3, 0.2), s(2.0, 1.0)),  # wo below
        (s(2.5, 0.2), s(2.0, 1.0)),  # both below
        (s(math.pi, 0), s(0, 0)),  # wi = -n
    ]
    for c in (1e-4, 1e-7, 1e-12):
        th = math.acos(c)
        pairs += [
            (s(th, 0), s(th, math.pi)),  # grazing mirror pair
            (s(th, 0), s(th, 0.5 * math.pi)),  # grazing, h near the tangent plane
            (s(th, 0), s(0, 0)),  # one grazing
            (s(th, 0.3), s(th, 0.3)),  # retro
        ]
    wi = torch.stack([a for a, _ in pairs]).to(dtype)
    wo = torch.stack([b for _, b in pairs]).to(dtype)
    below = ((wi @ N_Z.to(dtype)) <= 0) | ((wo @ N_Z.to(dtype)) <= 0)
    return wi, wo, below


EDGE_PARAMS = {
    "lambert": [{}],
    "ward": [{"alpha_u": 0.01, "alpha_v": 0.01}, {"alpha_u": 1.0, "alpha_v": 0.01}, {"alpha_u": 1e-4, "alpha_v": 1.0}],
    "beckmann": [{"alpha_u": 0.01, "alpha_v": 0.01}, {"alpha_u": 1.0, "alpha_v": 0.01, "ior": 1.5},
                 {"alpha_u": 1e-4, "alpha_v": 1.0, "masking": "separable", "f0": 0.04}],
    "ggx": [{"alpha_u": 0.01, "alpha_v": 0.01}, {"alpha_u": 1.0, "alpha_v": 0.01, "ior": 0.7},
            {"alpha_u": 1e-4, "alpha_v": 1.0, "masking": "separable", "f0": 0.04}],
    "blinn_phong": [{"exponent": 0.0}, {"exponent": 2e4}, {"exponent": 1.0, "normalization": "exact"}],
    "ashikhmin_shirley": [{"n_u": 0.0, "n_v": 0.0}, {"n_u": 2e4, "n_v": 1.0, "f0": 0.1}, {"n_u": 1.0, "n_v": 1.0}],
}


@pytest.mark.parametrize("name", list(EDGE_PARAMS))
def test_edges_finite_nonnegative_with_finite_gradients(name, dtype):
    wi0, wo0, below = _edge_directions(dtype)
    for p in EDGE_PARAMS[name]:
        wi = wi0.clone().requires_grad_(True)
        wo = wo0.clone().requires_grad_(True)
        n = N_Z.to(dtype).expand_as(wi).clone().requires_grad_(True)
        t = T_X.to(dtype).expand_as(wi).clone().requires_grad_(True)
        tp = {k: (torch.tensor(v, dtype=dtype, requires_grad=True) if isinstance(v, float) else v) for k, v in p.items()}
        f = brdf.evaluate(name, wi, wo, n, t, **tp)
        assert bool(torch.isfinite(f).all()), (p, f)
        assert bool((f >= 0).all())
        assert bool((f[below] == 0).all())
        # log-scale loss so tiny values still pass gradients through every branch
        (f.sum() + torch.log1p(f).sum()).backward()
        for x in [wi, wo, n, t] + [v for v in tp.values() if isinstance(v, torch.Tensor)]:
            assert x.grad is None or bool(torch.isfinite(x.grad).all()), (p, x.grad)
        assert bool((wi.grad[below] == 0).all()) and bool((wo.grad[below] == 0).all())


def test_random_nonnegative_and_zero_below():
    gen = torch.Generator().manual_seed(6)
    n = 400
    wi = _unit(torch.randn(n, 3, dtype=F64, generator=gen))
    wo = _unit(torch.randn(n, 3, dtype=F64, generator=gen))
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    for name, p in VARIANTS:
        f = brdf.evaluate(name, wi, wo, N_Z, T_X, **_params(p))
        assert bool(torch.isfinite(f).all()) and bool((f >= 0).all())
        assert bool((f[below] == 0).all()) and bool((f[~below] > 0).all())


def test_tangent_frame_rotation():
    """Swapping the roughness axes equals rotating the tangent by 90 degrees; a non-orthogonal tangent works."""
    gen = torch.Generator().manual_seed(7)
    wi, wo, n, t = _random_frames(50, gen)
    b = torch.linalg.cross(n, t, dim=-1)
    for name, (pa, pb) in {"ward": ("alpha_u", "alpha_v"), "beckmann": ("alpha_u", "alpha_v"),
                           "ggx": ("alpha_u", "alpha_v"), "ashikhmin_shirley": ("n_u", "n_v")}.items():
        va, vb = (0.1, 0.45) if pa == "alpha_u" else (150.0, 8.0)
        f1 = brdf.evaluate(name, wi, wo, n, t, **{pa: va, pb: vb})
        f2 = brdf.evaluate(name, wi, wo, n, b, **{pa: vb, pb: va})
        torch.testing.assert_close(f1, f2, rtol=1e-12, atol=0)
        f3 = brdf.evaluate(name, wi, wo, n, 3.0 * t + 0.7 * n, **{pa: va, pb: vb})
        torch.testing.assert_close(f1, f3, rtol=1e-12, atol=0)


# ----------------------------------------------------------------------------------------------------
# normalisation and energy


@pytest.mark.parametrize("dist", ["beckmann", "ggx"])
@pytest.mark.parametrize("au,av", [(0.01, 0.01), (0.05, 0.3), (1.0, 0.5)])
def test_distribution_normalisation(dist, au, av):
    """int D(h) (h.n) dw_h = 1 over the hemisphere (1e-4 asked; holds to the quadrature accuracy, < 1e-6)."""
    d_fn = brdf.beckmann_d if dist == "beckmann" else brdf.ggx_d
    au_t, av_t = torch.tensor(au, dtype=F64), torch.tensor(av, dtype=F64)
    vals = []
    for n in (64, 128):
        h, w = _hemisphere_h(min(au, av), n, 2 * n)
        vals.append(float((d_fn(h[..., 0], h[..., 1], h[..., 2], au_t, av_t) * h[..., 2] * w).sum()))
    assert abs(vals[0] - vals[1]) < 1e-6
    assert vals[1] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("dist", ["beckmann", "ggx"])
@pytest.mark.parametrize("theta_deg", [0.0, 60.0, 88.0])
def test_smith_masking_identity(dist, theta_deg):
    """Exact Smith Lambda: int G1(wo) max(0, wo.h) D(h) dw_h = wo.n for every wo (Heitz 2014, eq. of the
    projected area), which fails for any approximate Lambda."""
    d_fn, lam = (brdf.beckmann_d, brdf.beckmann_lambda) if dist == "beckmann" else (brdf.ggx_d, brdf.ggx_lambda)
    au, av = torch.tensor(0.2, dtype=F64), torch.tensor(0.6, dtype=F64)
    wo = _spherical(math.radians(theta_deg), 0.4)

    def theta_max(phi):  # wo.h = 0 boundary
        c = wo[0] * torch.cos(phi) + wo[1] * torch.sin(phi)
        tm = torch.atan2(wo[2], -c)
        return torch.where(c < 0, tm, torch.full_like(phi, 0.5 * math.pi))

    g1 = 1.0 / (1.0 + lam(wo[0], wo[1], wo[2], au, av))
    vals = []
    for n in (96, 192):
        h, w = _hemisphere_h(0.2, n, n, theta_max)
        integrand = g1 * (h @ wo).clamp(min=0) * d_fn(h[..., 0], h[..., 1], h[..., 2], au, av)
        vals.append(float((integrand * w).sum()))
    # the cut theta_max(phi) has a kink in phi where wo.h = 0 reaches the horizon: algebraic convergence
    assert abs(vals[0] - vals[1]) < 2e-6
    assert vals[1] == pytest.approx(float(wo[2]), abs=4e-6)


def test_albedo_lambert_is_one():
    for v in VIEWS_DEG:
        assert converged_albedo("lambert", {}, _view(v), 1.0, n=(32, 32)) == pytest.approx(1.0, abs=1e-12)


MICROFACET_ALBEDO = [(0.01, 0.01, (48, 48)), (0.05, 0.3, (48, 96)), (1.0, 1.0, (48, 96))]


@pytest.mark.parametrize("dist", ["beckmann", "ggx"])
@pytest.mark.parametrize("au,av,res", MICROFACET_ALBEDO)
def test_albedo_microfacet_bounded(dist, au, av, res):
    """Smith microfacet with F = 1 guarantees albedo <= 1 for every view; ~1 when smooth at normal incidence.

    Also separable <= correlated pointwise (G1 G1 <= 1/(1 + L_i + L_o)), hence for the albedo.
    """
    p = {"alpha_u": au, "alpha_v": av}
    for v in (0.0, 60.0, 85.0):
        a = converged_albedo(dist, p, _view(v), min(au, av), n=res)
        assert 0.0 < a <= 1.0 + 1e-5, (v, a)
        if max(au, av) <= 0.01 and v == 0.0:
            assert a > 0.999  # measured: Beckmann 0.99999, GGX 0.99990 (heavier tail, more masking)
    sep = converged_albedo(dist, {**p, "masking": "separable"}, _view(85.0), min(au, av), n=res)
    assert sep <= a + 2e-5


@pytest.mark.parametrize("alpha", [0.02, 0.3])
def test_albedo_ward(alpha):
    """Walter 2005 Ward: ~1 - 3 alpha^2 at normal incidence (not exact), decreasing toward grazing views
    (the 1/sqrt(cos_i cos_o) form loses a factor ~cos(theta_o) against the microfacet 1/(cos_i cos_o));
    measured <= 1 for every tested view; an anisotropic lobe behaves the same."""
    p = {"alpha_u": alpha, "alpha_v": alpha}
    a0 = converged_albedo("ward", p, _view(0.0), alpha, n=(32, 4), tol=1e-9)  # phi-independent at wo = n
    assert 1 - 4 * alpha**2 < a0 < 1.0
    prev = a0
    for v in (30.0, 60.0, 85.0):
        a = converged_albedo("ward", p, _view(v), alpha, n=(48, 48))
        assert 0 < a < prev
        prev = a
    aniso = converged_albedo("ward", {"alpha_u": alpha, "alpha_v": 2 * alpha}, _view(0.0), alpha, n=(32, 48))
    assert 0 < aniso < 1.0


@pytest.mark.parametrize("exponent", [0.0, 1.0, 10.0, 2000.0])
def test_albedo_blinn_phong_normal_incidence(exponent):
    """At wo = n the albedo is (n+8)(n+2^(-n/2))/((n+2)(n+4)) for K = (n+8)/(8 pi) (<= 1.077), exactly 1 for
    the "exact" normalisation, (n+2^(-n/2))/(n+4) for "n+2"."""
    e = exponent
    wo = _view(0.0)
    w = math.sqrt(2 / (e + 2))
    r = e + 2 ** (-e / 2)
    want = {"n+8": (e + 8) * r / ((e + 2) * (e + 4)), "exact": 1.0, "n+2": r / (e + 4)}
    for norm, val in want.items():
        a = converged_albedo("blinn_phong", {"exponent": e, "normalization": norm}, wo, w, n=(48, 4), tol=1e-10)
        assert a == pytest.approx(val, rel=1e-9)
    assert want["n+8"] <= 1.0753
    # oblique views: the lobe is cut by the horizon and compressed, albedo below its normal-incidence value
    assert converged_albedo("blinn_phong", {"exponent": e}, _view(60.0), w, n=(32, 32)) <= want["n+8"] + 1e-9


@pytest.mark.parametrize("exponent", [1.0, 10.0, 1000.0])
def test_albedo_ashikhmin_shirley(exponent):
    """At wo = n, isotropic: albedo = (n - 1 + 2^((1-n)/2)) / (n + 3) (< 1, -> 1 as n grows), derived from eq. 4
    in closed form; anisotropic and oblique values measured below 1."""
    e = exponent
    w = math.sqrt(2 / (e + 2))
    a = converged_albedo("ashikhmin_shirley", {"n_u": e, "n_v": e}, _view(0.0), w, n=(48, 4), tol=1e-10)
    assert a == pytest.approx((e - 1 + 2 ** ((1 - e) / 2)) / (e + 3), rel=1e-9)
    # the max(cos_i, cos_o) kink runs through the lobe's peak: algebraic convergence, looser tolerance
    assert 0 < converged_albedo("ashikhmin_shirley", {"n_u": e, "n_v": e}, _view(60.0), w, n=(48, 32), tol=1e-4) < 1.0
    aniso = converged_albedo("ashikhmin_shirley", {"n_u": e, "n_v": 4 * e}, _view(0.0), w / 2, n=(48, 96), tol=1e-4)
    assert 0 < aniso < 1.0


# ----------------------------------------------------------------------------------------------------
# gradients


GRAD_CASES = [
    ("ward", {"alpha_u": 0.3, "alpha_v": 0.5}),
    ("ward", {"alpha_u": 0.3, "alpha_v": 0.5, "f0": 0.2}),
    ("beckmann", {"alpha_u": 0.3, "alpha_v": 0.5}),
    ("beckmann", {"alpha_u": 0.3, "alpha_v": 0.5, "ior": 1.5, "masking": "separable"}),
    ("ggx", {"alpha_u": 0.3, "alpha_v": 0.5, "f0": 0.2}),
    ("ggx", {"alpha_u": 0.3, "alpha_v": 0.5, "ior": 1.5}),
    ("blinn_phong", {"exponent": 12.0}),
    ("blinn_phong", {"exponent": 12.0, "normalization": "exact"}),
    ("ashikhmin_shirley", {"n_u": 20.0, "n_v": 5.0, "f0": 0.2}),
]


@pytest.mark.parametrize("name,p", GRAD_CASES, ids=[f"{m}-{i}" for i, (m, _) in enumerate(GRAD_CASES)])
def test_gradcheck(name, p):
    wi, wo, n, t = _spot_configs(k=3, seed=8)
    tensors = {k: torch.tensor(v, dtype=F64, requires_grad=True) for k, v in p.items() if isinstance(v, float)}
    options = {k: v for k, v in p.items() if not isinstance(v, float)}
    keys = list(tensors)

    def fn(wi, wo, n, t, *vals):
        return brdf.evaluate(name, wi, wo, n, t, **dict(zip(keys, vals)), **options)

    inputs = tuple(x.clone().requires_grad_(True) for x in (wi, wo, n, t)) + tuple(tensors.values())
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_lambert_and_fresnel():
    wi, wo, n, t = _spot_configs(k=3, seed=9)
    wi.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: brdf.lambert(x, wo, n, t), (wi,))
    c = torch.tensor([0.2, 0.6, 0.95], dtype=F64, requires_grad=True)
    eta = torch.tensor(1.4, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(brdf.dielectric, (c, eta))
    assert torch.autograd.gradcheck(brdf.schlick, (c, torch.tensor(0.3, dtype=F64, requires_grad=True)))


# ---------------------------------------------------------------------------- figures quoted in docstrings
MICROFACET_DOC = Path(__file__).resolve().parents[2] / "docs" / "microfacet.md"
_FIGURE = re.compile(r"(?:(Beckmann|GGX) alpha |alpha |n = )?(\d+(?:\.\d+)?): (1\.000 \(all\)|(?:\d\.\d+/){3}\d\.\d+)")


def _docstring_figures(module, section: str):
    """``(label, value, [albedo at 0/30/60/85 deg], [decimals])`` quoted after ``section`` in ``module``'s
    docstring (a module) or in a text (the docs page a docstring points to)."""
    doc = module if isinstance(module, str) else module.__doc__
    text = " ".join(doc.split(section, 1)[1].split("\n\n", 1)[0].split())
    label, rows = None, []
    for m in _FIGURE.finditer(text):
        label = m.group(1) or label
        vals = ["1.000"] * 4 if m.group(3).startswith("1.000 (all)") else m.group(3).split("/")
        rows.append((label, float(m.group(2)), [float(v) for v in vals], [len(v.split(".")[1]) for v in vals]))
    return rows


def _check_figures(rows, model_params, expected_rows: int, nodes: int = 48):
    assert len(rows) == expected_rows, rows  # the regex found every quoted row
    for label, value, figures, decimals in rows:
        name, params = model_params(label, value)
        for view, fig, dec in zip((0.0, 30.0, 60.0, 85.0), figures, decimals):
            # the docstring rounds to `dec` decimals: half a unit of the last digit, plus the quadrature error
            # (asked to be below 0.3 of a unit: the `nodes` and 2 x `nodes` rules must agree that well)
            tol = 0.3 * 10.0**-dec
            got = converged_albedo(name, params, _view(view), _width(name, params), n=(nodes, nodes), tol=tol)
            assert abs(got - fig) <= 0.5 * 10.0**-dec + tol, (name, params, view, got, fig)


def test_docstring_albedo_figures_ward():
    """brdf/ward.py quotes white-furnace albedos (F = 1); they are recomputed here with the quadrature above."""
    module = importlib.import_module("roughtorch.brdf.ward")  # (roughtorch.brdf.ward is also the function)
    rows = _docstring_figures(module, "views 0/30/60/85 deg:")
    _check_figures(rows, lambda _, a: ("ward", {"alpha_u": a, "alpha_v": a}), 3)


def test_docstring_albedo_figures_microfacet():
    """The microfacet albedo table moved with the derivation to docs/microfacet.md (the module points there)."""
    assert "docs/microfacet.md" in importlib.import_module("roughtorch.brdf.microfacet").__doc__
    rows = _docstring_figures(MICROFACET_DOC.read_text(encoding="utf-8"), "views 0/30/60/85 deg:")
    _check_figures(rows, lambda lab, a: (lab.lower(), {"alpha_u": a, "alpha_v": a}), 6)


def test_docstring_albedo_figures_blinn_phong_and_ashikhmin_shirley():
    blinn_phong = importlib.import_module("roughtorch.brdf.blinn_phong")
    ashikhmin_shirley = importlib.import_module("roughtorch.brdf.ashikhmin_shirley")
    _check_figures(_docstring_figures(blinn_phong, "views 0/30/60/85 deg:"),
                   lambda _, n: ("blinn_phong", {"exponent": n}), 2)
    # the max(cos_i, cos_o) of Ashikhmin-Shirley is a kink the rule resolves only algebraically: more nodes
    _check_figures(_docstring_figures(ashikhmin_shirley, "views 0/30/60/85 deg:"),
                   lambda _, n: ("ashikhmin_shirley", {"n_u": n, "n_v": n}), 2, nodes=96)
