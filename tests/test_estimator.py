import math

import pytest
import torch

from roughtorch.errors import ChoiceError, PatternSetError, ShapeError
from roughtorch.estimator import Estimator, Reason, estimate, maps_from_moments
from roughtorch.moments import responses_from_moments
from roughtorch.patterns import (
    GRADIENT_9,
    LIMITED_7,
    PAPER_ISOTROPIC_7,
    SH_9,
    ConeEmitter,
    PatternSet,
)

from .lobes import gaussian_lobe, moments, polar_rule, tangent_block_eigen

F64 = torch.float64
Z = torch.tensor([0.0, 0.0, 1.0], dtype=F64)


def _unit(v):
    v = torch.as_tensor(v, dtype=F64)
    return v / v.norm()


def reflect(n, v):
    return 2 * (n @ v) * n - v


def lobe_pixel(ps, n, v, tangent, su, sv, n_rule=96, emitter=None):
    """Responses (P,) of a Gaussian lobe around the mirror direction of (n, v), and its discrete moments.

    The rule is centred on the mirror direction and symmetric in the lobe's axes, so the discrete
    moments' covariance has exactly the lobe's axes.
    """
    r = reflect(n, v)
    t = tangent - (tangent @ r) * r
    t = t / t.norm()
    w, q = polar_rule(r, t, n_theta=n_rule, n_phi=n_rule, cos_min=0.0)
    R = gaussian_lobe(w, r, t, su, sv, cut=False)
    if emitter is not None:
        R = R * emitter.support(w)
    m = moments(R, w, q)
    I = (ps(w) * (q * R)[:, None]).sum(0)
    return I, m, r, t


def stack_pixels(values):
    """list of (P,) -> (1, P, 1, 1, N) responses"""
    return torch.stack(values, -1).reshape(1, len(values[0]), 1, 1, len(values))


ANISO_CASES = [
    # normal, tangent, sigma_u, sigma_v
    ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 0.3, 0.1),
    ([0.2, 0.1, 1.0], [1.0, 1.0, 0.0], 0.2, 0.05),
    ([-0.3, 0.2, 1.0], [0.3, -1.0, 0.0], 0.15, 0.12),
    ([0.1, -0.25, 1.0], [1.0, 0.2, 0.1], 0.08, 0.02),
    ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 0.1, 0.1),  # isotropic
]


@pytest.mark.parametrize("names", [SH_9, GRADIENT_9, ("const", "x", "y", "z", "-x", "-y", "-z", "xx", "yy", "xy", "sh:2,1", "sh:2,-1")])
def test_full_method_exact_on_anisotropic_lobes(names):
    ps = PatternSet.from_specs(names)
    v = Z
    Is, truth = [], []
    for n, t, su, sv in ANISO_CASES:
        I, m, r, tt = lobe_pixel(ps, _unit(n), v, _unit(t), su, sv)
        Is.append(I)
        truth.append((m, r, tt))
    view = v.reshape(1, 3, 1, 1).expand(1, 3, 1, len(Is))
    out = Estimator(ps, "full", tangent="projection")(stack_pixels(Is), None, view)
    assert Estimator(ps, "auto").method == "full"
    for k, (m, r, tt) in enumerate(truth):
        l1, l2, axis, rr = tangent_block_eigen(*m)
        su, sv = out["roughness"][0, :, 0, k]
        torch.testing.assert_close(su, l1.sqrt(), rtol=1e-9, atol=0)
        torch.testing.assert_close(sv, l2.sqrt(), rtol=1e-9, atol=0)
        torch.testing.assert_close(out["reflection"][0, :, 0, k], rr, rtol=0, atol=1e-12)
        ns = (rr + v) / (rr + v).norm()
        torch.testing.assert_close(out["specular_normal"][0, :, 0, k], ns, rtol=0, atol=1e-12)
        assert out["mask"][0, 0, 0, k] == 1 and out["reason"][0, 0, 0, k] == 0
        if ANISO_CASES[k][2] != ANISO_CASES[k][3]:
            # the lobe's own major axis, projected on the surface, up to sign
            proj = tt - (tt @ ns) * ns
            proj = proj / proj.norm()
            assert abs(abs(float(out["tangent"][0, :, 0, k] @ proj)) - 1) < 1e-10
            torch.testing.assert_close(axis.abs(), tt.abs(), rtol=0, atol=1e-9)
    assert torch.isfinite(torch.cat([t.double().flatten() for t in out.values()])).all()


def test_full_method_per_pixel_views_and_float32(device, dtype):
    # a pinhole-like, per-pixel view; responses in float32 follow the dtype
    ps = PatternSet.from_specs(SH_9)
    Is, truth, views = [], [], []
    for k, (n, t, su, sv) in enumerate(ANISO_CASES[:4]):
        v = _unit([0.05 * k, -0.04 * k, 1.0])
        I, m, r, tt = lobe_pixel(ps, _unit(n), v, _unit(t), su, sv, n_rule=64)
        Is.append(I)
        truth.append(tangent_block_eigen(*m))
        views.append(v)
    view = torch.stack(views, -1).reshape(1, 3, 1, 4)
    spec = stack_pixels(Is).expand(2, -1, 3, -1, -1)  # batch 2, three channels
    out = Estimator(ps).to(device)(spec.to(device, dtype), None, view.to(device, dtype))
    assert out["roughness"].shape == (2, 2, 1, 4) and out["roughness"].dtype == dtype
    # float32: responses carry ~1e-7 relative error; sigma = sqrt of a difference of O(1) terms
    rtol = 1e-9 if dtype == F64 else 2e-3
    for k, (l1, l2, _, rr) in enumerate(truth):
        for b in range(2):
            got = out["roughness"][b, :, 0, k].cpu().double()
            torch.testing.assert_close(got, torch.stack([l1.sqrt(), l2.sqrt()]), rtol=rtol, atol=0)
            torch.testing.assert_close(out["reflection"][b, :, 0, k].cpu().double(), rr, rtol=0, atol=1e-9 if dtype == F64 else 1e-5)


def test_isotropic_method_paper_seven_exact_on_isotropic_lobes():
    ps = PatternSet.from_specs(PAPER_ISOTROPIC_7)
    est = Estimator(ps, "isotropic")
    assert est.iso_mode == "axis" and torch.allclose(est.iso_axis.abs(), torch.tensor([0.0, 1, 0], dtype=F64))
    Is, truth = [], []
    for n, s in [([0, 0, 1], 0.1), ([0.3, 0.1, 1], 0.2), ([-0.2, -0.3, 1], 0.05), ([0.1, 0.4, 1], 0.3)]:
        I, m, r, _ = lobe_pixel(ps, _unit(n), Z, torch.tensor([1.0, 0, 0], dtype=F64), s, s)
        Is.append(I)
        truth.append(tangent_block_eigen(*m))
    out = est(stack_pixels(Is), None, Z.reshape(1, 3, 1, 1).expand(1, 3, 1, len(Is)))
    for k, (l1, l2, _, rr) in enumerate(truth):
        torch.testing.assert_close(out["roughness"][0, 0, 0, k], l1.sqrt(), rtol=1e-9, atol=0)
        torch.testing.assert_close(out["roughness"][0, 1, 0, k], l1.sqrt(), rtol=1e-9, atol=0)
        torch.testing.assert_close(out["reflection"][0, :, 0, k], rr, rtol=0, atol=1e-12)
    assert (out["mask"] == 1).all()


def test_isotropic_generalised_axis_and_mean_mode():
    # a set leaving M2_xy, M2_xz unknown is read along d orthogonal to x
    names = ("const", "x", "y", "z", "yy", "zz", "yz")
    est = Estimator(PatternSet.from_specs(names), "auto")
    assert est.method == "isotropic" and torch.allclose(est.iso_axis.abs(), torch.tensor([1.0, 0, 0], dtype=F64))
    I, m, _, _ = lobe_pixel(est.patterns, _unit([0.2, 0.1, 1]), Z, torch.tensor([1.0, 0, 0], dtype=F64), 0.15, 0.15)
    out = est(stack_pixels([I]), None, Z.reshape(1, 3, 1, 1))
    torch.testing.assert_close(out["roughness"][0, 0, 0, 0], tangent_block_eigen(*m)[0].sqrt(), rtol=1e-9, atol=0)
    # a full set in isotropic mode reports the mean of the two eigenvalues
    ps = PatternSet.from_specs(SH_9)
    I, m, _, _ = lobe_pixel(ps, _unit([0.1, 0.1, 1]), Z, torch.tensor([1.0, 0, 0], dtype=F64), 0.2, 0.1)
    est = Estimator(ps, "isotropic")
    assert est.iso_mode == "mean"
    out = est(stack_pixels([I]), None, Z.reshape(1, 3, 1, 1))
    l1, l2, _, _ = tangent_block_eigen(*m)
    torch.testing.assert_close(out["roughness"][0, 0, 0, 0], ((l1 + l2) / 2).sqrt(), rtol=1e-9, atol=0)


def test_isotropic_refusals():
    with pytest.raises(PatternSetError, match="isotropic"):
        Estimator(PatternSet.from_specs(("const", "x", "y", "z", "zz")), "isotropic")
    with pytest.raises(PatternSetError, match="M1_z"):
        Estimator(PatternSet.from_specs(("const", "x", "y", "xx", "yy", "zz")), "isotropic")
    with pytest.raises(PatternSetError, match="M2_xy"):
        Estimator(PatternSet.from_specs(PAPER_ISOTROPIC_7), "full")
    with pytest.raises(PatternSetError, match="M2_xx"):
        Estimator(PatternSet.from_specs(("const", "x", "-x", "y", "-y", "yy")), "limited")
    with pytest.raises(ChoiceError, match="method"):  # an option string, not a pattern-set problem
        Estimator(PatternSet.from_specs(SH_9), "bogus")


@pytest.mark.parametrize("gradients", ["select", "lstsq"])
def test_limited_method_exact_for_lobes_inside_the_cone(gradients):
    # eq. 9 on a discrete rule: sigma^2 = ((M2_xx/M0 - mu_x^2) + (M2_yy/M0 - mu_y^2)) / 2, exact when the
    # lobe fits in the cone (a Gaussian truncated at the cap of the rule)
    ps = PatternSet.from_specs(LIMITED_7)
    cone = ConeEmitter(Z, math.radians(50))
    est = Estimator(ps, "limited", gradients=gradients, coverage=(Z, cone.half_angle))
    Is, truth = [], []
    for n, s in [([0, 0, 1], 0.1), ([0.05, 0.03, 1], 0.08), ([-0.04, 0.06, 1], 0.12)]:
        I, m, r, _ = lobe_pixel(ps, _unit(n), Z, torch.tensor([1.0, 0, 0], dtype=F64), s, s, emitter=cone)
        Is.append(I)
        truth.append(m)
    out = est(stack_pixels(Is), None, Z.reshape(1, 3, 1, 1).expand(1, 3, 1, 3))
    for k, (m0, m1, m2) in enumerate(truth):
        mu = m1 / m0
        want = (0.5 * (m2[0, 0] / m0 - mu[0] ** 2 + m2[1, 1] / m0 - mu[1] ** 2)).sqrt()
        torch.testing.assert_close(out["roughness"][0, 0, 0, k], want, rtol=1e-9, atol=0)
        # the reflection vector's z comes from sqrt(M2_zz/M0): exact up to the lobe's variance along z
        assert float(out["reflection"][0, :, 0, k] @ (mu / mu.norm())) > math.cos(math.radians(0.2))
    assert (out["mask"] == 1).all()


def test_limited_select_uses_forward_or_reverse_gradient():
    # responses inconsistent between forward and reverse x gradients: selection follows the side of r
    ps = PatternSet.from_specs(LIMITED_7)
    sel = Estimator(ps, "limited", gradients="select")
    lsq = Estimator(ps, "limited", gradients="lstsq")
    m0 = torch.tensor(1.0, dtype=F64)
    m1 = torch.tensor([0.2, 0.0, 0.95], dtype=F64)
    m2 = torch.diag(torch.tensor([0.06, 0.01, 0.93], dtype=F64))
    I = responses_from_moments(ps, m0, m1, m2)
    I_bad = I.clone()
    I_bad[2] += 0.01  # corrupt the reverse x gradient
    view = Z.reshape(1, 3, 1, 1)
    a = sel(stack_pixels([I_bad]), None, view)["roughness"][0, 0, 0, 0]
    b = lsq(stack_pixels([I_bad]), None, view)["roughness"][0, 0, 0, 0]
    exact = sel(stack_pixels([I]), None, view)["roughness"][0, 0, 0, 0]
    torch.testing.assert_close(a, exact)  # r points to +x: the forward gradient is used
    assert abs(float(b - exact)) > 1e-4


def test_limited_flags_lobes_leaving_the_cone():
    ps = PatternSet.from_specs(LIMITED_7)
    cone = ConeEmitter(Z, math.radians(20))
    est = Estimator(ps, "limited", coverage=(Z, cone.half_angle))
    I, _, _, _ = lobe_pixel(ps, _unit([0.15, 0, 1]), Z, torch.tensor([1.0, 0, 0], dtype=F64), 0.2, 0.2, emitter=cone)
    out = est(stack_pixels([I]), None, Z.reshape(1, 3, 1, 1))
    assert out["mask"][0, 0, 0, 0] == 0 and int(out["reason"][0, 0, 0, 0]) & Reason.OUTSIDE_COVERAGE


def lambert_responses(ps, rho, n):
    n = _unit(n)
    return responses_from_moments(
        ps, torch.tensor(rho, dtype=F64), 2.0 / 3.0 * rho * n, rho / 4 * (torch.eye(3, dtype=F64) + torch.outer(n, n))
    )


def test_diffuse_albedo_and_normals_exact():
    ps = PatternSet.from_specs(SH_9)
    normals = [[0, 0, 1], [0.3, -0.2, 1], [-0.5, 0.1, 0.8]]
    rhos = [(0.2, 0.5, 0.8), (0.9, 0.1, 0.3), (0.4, 0.4, 0.4)]
    diff = torch.stack(
        [torch.stack([lambert_responses(ps, c, n) for c in rho], -1) for n, rho in zip(normals, rhos)], -1
    ).reshape(1, 9, 3, 1, 3)
    spec_I = [lobe_pixel(ps, _unit(n), Z, torch.tensor([1.0, 0, 0], dtype=F64), 0.2, 0.1, n_rule=32)[0] for n in normals]
    spec = stack_pixels(spec_I).expand(1, 9, 3, 1, 3)
    out = Estimator(ps)(spec, diff, Z.reshape(1, 3, 1, 1).expand(1, 3, 1, 3))
    for k, (n, rho) in enumerate(zip(normals, rhos)):
        torch.testing.assert_close(out["diffuse_albedo"][0, :, 0, k], torch.tensor(rho, dtype=F64))
        torch.testing.assert_close(out["diffuse_normal"][0, :, 0, k], _unit(n))
        torch.testing.assert_close(out["diffuse_normals"][0, :, 0, k].reshape(3, 3), _unit(n).expand(3, 3))


def test_validity_reasons_and_no_nan():
    ps = PatternSet.from_specs(SH_9)
    good, _, _, _ = lobe_pixel(ps, _unit([0.1, 0, 1]), Z, torch.tensor([1.0, 0, 0], dtype=F64), 0.2, 0.1, n_rule=32)
    grazing, _, _, _ = lobe_pixel(ps, _unit([1.0, 0, 0.01]), Z, torch.tensor([0.0, 1, 0], dtype=F64), 0.05, 0.05, n_rule=32)
    nan = good.clone()
    nan[3] = float("nan")
    inf = good.clone()
    inf[0] = float("inf")
    pixels = [good, torch.zeros(9, dtype=F64), -good, good * 1e-9, nan, inf, grazing, good]
    spec = stack_pixels(pixels)
    mask = torch.ones(1, 1, 1, len(pixels))
    mask[..., -1] = 0
    out = Estimator(ps)(spec, None, Z.reshape(1, 3, 1, 1).expand(1, 3, 1, len(pixels)), mask)
    reason = out["reason"][0, 0, 0].tolist()
    assert reason[0] == 0
    assert reason[1] & Reason.NONPOSITIVE_M0
    assert reason[2] & Reason.NONPOSITIVE_M0
    assert reason[3] & Reason.NO_SIGNAL
    assert reason[4] & Reason.INVALID_INPUT and reason[5] & Reason.INVALID_INPUT
    assert reason[6] & Reason.BELOW_HORIZON
    assert reason[7] == Reason.OUTSIDE_MASK
    assert out["mask"][0, 0, 0].tolist() == [1, 0, 0, 0, 0, 0, 0, 0]
    for k, t in out.items():
        assert torch.isfinite(t.double()).all(), k


def test_negative_variance_is_flagged():
    ps = PatternSet.from_specs(SH_9)
    m2 = torch.diag(torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    m2[0, 0] = -0.01
    m2[2, 2] = 1.01
    I = responses_from_moments(ps, torch.tensor(1.0, dtype=F64), torch.tensor([0, 0, 1.0], dtype=F64), m2)
    out = Estimator(ps)(stack_pixels([I]), None, Z.reshape(1, 3, 1, 1))
    assert int(out["reason"][0, 0, 0, 0]) & Reason.NEGATIVE_VARIANCE
    assert out["roughness"][0, 1, 0, 0] == 0  # sqrt of a negative variance is reported as 0, masked


def test_shape_errors():
    est = Estimator(PatternSet.from_specs(SH_9))
    x = torch.rand(1, 9, 1, 2, 2)
    with pytest.raises(ShapeError):
        est(x[:, :8], None, torch.rand(1, 3, 2, 2))
    with pytest.raises(ShapeError):
        est(x, None, None)
    with pytest.raises(ShapeError):
        est(x, None, torch.rand(1, 3, 2, 3))
    with pytest.raises(ShapeError):
        est(x, x[:, :, :, :1], torch.rand(1, 3, 2, 2))


def test_module_equals_function():
    ps = PatternSet.from_specs(GRADIENT_9)
    I = [lobe_pixel(ps, _unit([0.1 * k, 0.05, 1]), Z, torch.tensor([1.0, 0, 0], dtype=F64), 0.2, 0.1, n_rule=32)[0] for k in range(3)]
    spec = stack_pixels(I)
    view = Z.reshape(1, 3, 1, 1).expand(1, 3, 1, 3)
    a = Estimator(ps)(spec, spec * 0.5, view)
    b = estimate(spec, ps, view, diffuse=spec * 0.5)
    for k in a:
        torch.testing.assert_close(a[k], b[k])


def test_maps_from_moments_match_estimator():
    ps = PatternSet.from_specs(SH_9)
    I, m, _, _ = lobe_pixel(ps, _unit([0.2, -0.1, 1]), Z, _unit([1.0, 0.5, 0]), 0.25, 0.08, n_rule=32)
    view = Z.reshape(1, 3, 1, 1)
    est = Estimator(ps)(stack_pixels([I]), None, view)
    m0, m1, m2 = (t.reshape((1, 1, 1, 1) + t.shape) for t in m)
    gt = maps_from_moments(m0, m1, m2, view)
    for k in ("roughness", "reflection", "specular_normal", "tangent", "specular_albedo", "mask"):
        torch.testing.assert_close(est[k], gt[k], rtol=1e-9, atol=1e-12)


def test_gradcheck_whole_chain_including_isotropic_pixels():
    ps = PatternSet.from_specs(SH_9)
    est = Estimator(ps)
    # exactly isotropic lobe at normal view (Sigma block = s I exactly), an anisotropic one, and Lambert
    iso = responses_from_moments(ps, torch.tensor(1.0, dtype=F64), torch.tensor([0, 0, 0.95], dtype=F64),
                                 torch.diag(torch.tensor([0.02, 0.02, 0.96], dtype=F64)))
    m2 = torch.tensor([[0.05, 0.01, 0.0], [0.01, 0.02, 0.0], [0.0, 0.0, 0.93]], dtype=F64)
    aniso = responses_from_moments(ps, torch.tensor(1.0, dtype=F64), torch.tensor([0.05, 0.0, 0.94], dtype=F64), m2)
    spec = stack_pixels([iso, aniso]).clone().requires_grad_(True)
    diff = stack_pixels([lambert_responses(ps, 0.5, [0, 0, 1]), lambert_responses(ps, 0.3, [0.2, 0, 1])]).clone().requires_grad_(True)
    view = Z.reshape(1, 3, 1, 1).expand(1, 3, 1, 2)

    def f(s, d):
        o = est(s, d, view)
        return (o["roughness"], o["reflection"], o["specular_normal"], o["specular_albedo"],
                o["diffuse_albedo"], o["diffuse_normal"], o["tangent"][..., 1:])

    assert torch.autograd.gradcheck(f, (spec, diff))
    o = est(spec, diff, view)
    sum(t.sum() for t in (o["roughness"], o["tangent"], o["reflection"])).backward()
    assert torch.isfinite(spec.grad).all()


def test_halfvector_tangent_undoes_foreshortening():
    # a lobe that is Gaussian in the half vector's surface coordinates (a microfacet-like lobe) seen at
    # 40 degrees: its w-space image is foreshortened along the plane of incidence, which turns the w-space
    # axis; the pull-back through the mirror reflection recovers the surface tangent to first order
    ps = PatternSet.from_specs(SH_9)
    n = Z
    th = math.radians(40)
    v = torch.tensor([math.sin(th), 0.0, math.cos(th)], dtype=F64)
    tan = _unit([1.0, 1.0, 0.0])
    bit = torch.linalg.cross(n, tan)
    r = reflect(n, v)
    w, q = polar_rule(r, [0.0, 1.0, 0.0], n_theta=160, n_phi=160, cos_min=0.9)
    h = (w + v) / (w + v).norm(dim=-1, keepdim=True)
    hx, hy = (h @ tan) / (h @ n), (h @ bit) / (h @ n)
    R = torch.exp(-0.5 * (hx / 0.03) ** 2 - 0.5 * (hy / 0.01) ** 2) / (4 * (w * h).sum(-1).abs())
    I = (ps(w) * (q * R)[:, None]).sum(0)
    view = v.reshape(1, 3, 1, 1)
    err = {}
    for mode in ("halfvector", "projection"):
        t = Estimator(ps, tangent=mode)(stack_pixels([I]), None, view)["tangent"][0, :, 0, 0]
        err[mode] = math.degrees(math.acos(min(1.0, abs(float(t @ tan)))))
    assert err["halfvector"] < 0.1, err
    assert err["projection"] > 5 * err["halfvector"], err
    with pytest.raises(ChoiceError, match="tangent"):
        Estimator(ps, tangent="bogus")


def test_float64_constants_survive_dtype_round_trips():
    # .float() then .double() must not leave a float32-rounded operator behind (e3nn-style constants)
    ps = PatternSet.from_specs(SH_9)
    est = Estimator(ps)
    op = est.solver.operator.clone()
    est.float().double()
    assert est.solver.operator.dtype == F64 and torch.equal(est.solver.operator, op)
    I, m, _, _ = lobe_pixel(ps, _unit([0.2, -0.1, 1]), Z, _unit([1.0, 0.5, 0]), 0.25, 0.08, n_rule=32)
    out = est.half()(stack_pixels([I]), None, Z.reshape(1, 3, 1, 1))
    torch.testing.assert_close(out["roughness"][0, 0, 0, 0], tangent_block_eigen(*m)[0].sqrt(), rtol=1e-9, atol=0)


def test_tangent_plane_follows_diffuse_normal_when_available():
    # a rough anisotropic lobe whose mean leans off the surface normal: with a Lambertian diffuse part the
    # tangent is made orthogonal to the (unbiased) diffuse normal; its azimuth is unchanged
    ps = PatternSet.from_specs(SH_9)
    n = _unit([0.15, 0.05, 1.0])
    lean = _unit([0.17, 0.05, 1.0])  # the specular normal the lobe's mean implies
    I, _, _, _ = lobe_pixel(ps, lean, Z, _unit([1.0, 0.3, 0.0]), 0.3, 0.1, n_rule=48)
    diff = stack_pixels([lambert_responses(ps, 0.5, n)])
    view = Z.reshape(1, 3, 1, 1)
    auto = Estimator(ps)(stack_pixels([I]), diff, view)
    spec = Estimator(ps, tangent_plane="specular")(stack_pixels([I]), diff, view)
    ta, ts = auto["tangent"][0, :, 0, 0], spec["tangent"][0, :, 0, 0]
    assert abs(float(ta @ n)) < 1e-12 and abs(float(ts @ n)) > 1e-3
    proj = ts - (ts @ n) * n
    assert abs(abs(float(ta @ (proj / proj.norm()))) - 1) < 1e-12
    # without diffuse responses the specular normal is used
    none = Estimator(ps)(stack_pixels([I]), None, view)["tangent"][0, :, 0, 0]
    torch.testing.assert_close(none, ts)
    with pytest.raises(ChoiceError, match="tangent_plane"):
        Estimator(ps, tangent_plane="bogus")


def test_maps_from_moments_match_estimator_with_diffuse():
    ps = PatternSet.from_specs(SH_9)
    I, m, _, _ = lobe_pixel(ps, _unit([0.2, -0.1, 1]), Z, _unit([1.0, 0.5, 0]), 0.3, 0.1, n_rule=32)
    n = _unit([0.18, -0.1, 1])
    rho = 0.4
    dm = (torch.tensor(rho, dtype=F64), 2 / 3 * rho * n, rho / 4 * (torch.eye(3, dtype=F64) + torch.outer(n, n)))
    view = Z.reshape(1, 3, 1, 1)
    est = Estimator(ps)(stack_pixels([I]), stack_pixels([responses_from_moments(ps, *dm)]), view)
    m0, m1, m2 = (t.reshape((1, 1, 1, 1) + t.shape) for t in m)
    gt = maps_from_moments(m0, m1, m2, view, dm[0].reshape(1, 1, 1, 1), dm[1].reshape(1, 1, 1, 1, 3))
    for k in ("roughness", "tangent", "diffuse_normal", "mask"):
        torch.testing.assert_close(est[k], gt[k], rtol=1e-9, atol=1e-12)
    assert abs(float(gt["tangent"][0, :, 0, 0] @ n)) < 1e-12
