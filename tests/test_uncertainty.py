"""Per-pixel uncertainty (``docs/uncertainty.md``): noise model parsing, exact operator covariance, gradients, Monte Carlo.

Tolerances and why:

* ``A+ Sigma A+^T`` (diagonal plus the dark frame's rank-one term) against a dense per-pixel product in
  float64: 1e-12 relative (pure linear algebra; measured ~1e-16).
* Closed-form gradients of the ``full`` statistics against forward-mode autodiff of
  :func:`roughtorch.estimator.full_statistics`: 1e-9 relative (measured ~1e-13; the estimator's eigen-split
  regularisation eps_d = 1e-9 changes the eigenvalues' gradients by ~eps_d^2 / split^2).
* Standard errors of every method against central finite differences of the whole :class:`Estimator`
  (responses -> maps, float64, step 1e-6): 1e-4 relative (the finite-difference truncation error).
* Monte Carlo (64 noise seeds, 16x16 sphere, Ward alpha 0.1 / 0.2 / 0.4 and an anisotropic lobe, continuous
  9 SH and a 150-LED stage, shot + read noise at a parallel-image SNR ~300 and ~1000): the median over valid
  pixels of predicted / empirical standard deviation within 0.85-1.15.  The sampling error of
  one pixel's empirical standard deviation over 64 seeds is ~9 %, its median over >= 30 pixels ~2 %.
* The simulator's noise block against the empirical variance of :func:`roughtorch.sim.apply_noise`
  (200k draws): 2 % (sampling error ~0.3 %).
* Capture-level response variances (pair, per-polarization dark frames) against the formulas on the loaded
  responses: 1e-5 relative (float32 responses).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from roughtorch.errors import CaptureError
from roughtorch.estimator import Estimator, full_statistics
from roughtorch.io import read_exr
from roughtorch.io.capture import parse_manifest
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9, LEDEmitter
from roughtorch.sim import (
    CameraNoise,
    Material,
    QuadratureRule,
    apply_noise,
    simulate_capture,
    sphere_scene,
)
from roughtorch.statistics import branchless_onb, cross, luminance
from roughtorch.uncertainty import (
    UNCERTAINTY_CHANNELS,
    StandardErrors,
    autodiff_jacobian,
    full_gradients,
    gradient_variance,
    image_variance,
    isotropic_gradients,
    limited_gradients,
    merged_variance,
    monte_carlo_spread,
    output_names,
    pair_variances,
    standard_errors,
    unknowns_covariance,
)

RULE = QuadratureRule(24, 48)


# ----------------------------------------------------------------------------------------- manifest
def _manifest(**extra):
    m = {"format": "roughtorch.capture/1", "setup": "continuous",
         "camera": {"model": "orthographic", "width": 4, "height": 4, "view": [0, 0, 1], "up": [0, 1, 0]},
         "images": [{"file": "a.exr", "pattern": "const", "polarization": "none"}]}
    m.update(extra)
    return m


def test_noise_block_parsed_and_overridden():
    cap = parse_manifest(_manifest(noise={"shot": 1e-3, "read": 2e-3}), check_files=False)
    assert (cap.noise.shot, cap.noise.read) == (1e-3, 2e-3)
    m = _manifest(noise={"shot": 1e-3, "read": 2e-3})
    m["images"][0]["noise"] = {"shot": 4e-3, "read": 0.0}
    cap = parse_manifest(m, check_files=False)
    assert cap.noise_for(cap.images[0]).shot == 4e-3
    assert parse_manifest(_manifest(), check_files=False).noise is None
    assert cap.noise.variance(np.array([-1.0, 2.0])).tolist() == pytest.approx([4e-6, 2e-3 + 4e-6])


@pytest.mark.parametrize("noise, field", [
    ({"shot": -1.0, "read": 0.0}, "noise.shot"),
    ({"shot": 1e-3}, "noise.read"),
    ({"shot": 1e-3, "read": 1e-3, "gain": 2}, "noise"),
    ({"shot": 0.0, "read": 0.0}, "noise"),
    ("1e-3", "noise"),
])
def test_noise_block_refused(noise, field):
    with pytest.raises(CaptureError) as e:
        parse_manifest(_manifest(noise=noise), check_files=False)
    msg = str(e.value)
    assert "\n" not in msg and f"capture.json: {field}:" in msg


def test_image_noise_refused():
    m = _manifest()
    m["images"][0]["noise"] = {"shot": "x", "read": 0}
    with pytest.raises(CaptureError, match=r"images\[0\]\.noise\.shot"):
        parse_manifest(m, check_files=False)


def test_simulator_noise_block_matches_draws():
    noise = CameraNoise(gain=5000.0, full_well=20000.0, read_noise=4.0, bits=9)  # quantisation ~4 % of the variance
    blk = noise.capture_block()
    x = torch.full((200_000,), 0.3, dtype=torch.float64)
    y = apply_noise(x, noise, 2.0, torch.Generator().manual_seed(3))  # stored = exposure * x on average
    assert float(y.var()) == pytest.approx(blk["shot"] * 0.6 + blk["read"] ** 2, rel=0.02)
    assert image_variance(0.3, blk["shot"], blk["read"], 2.0) == pytest.approx(float((y / 2).var()), rel=0.02)


# ----------------------------------------------------------------------------------------- linear steps
def test_merged_variance_hdr_and_saturation():
    # two exposures 1 and 4 of x = 0.2: Var = (s*0.2 + r^2 + s*0.8 + r^2) / 5^2
    s, r = 1e-3, 1e-2
    v = merged_variance(np.array([0.2]), [1.0, 4.0], [s, s], [r, r])
    assert v[0] == pytest.approx((s * 1.0 + 2 * r * r) / 25)
    # the long exposure saturates at 1 (integer format): only the short one counts
    v = merged_variance(np.array([0.3]), [1.0, 4.0], [s, s], [r, r], saturation=[1.0, 1.0])
    assert v[0] == pytest.approx(s * 0.3 + r * r)
    # Monte Carlo of load.py's merge: sum_k w_k y_k / e_k / sum_k w_k with w_k = e_k
    g = np.random.default_rng(0)
    y = [e * 0.2 + np.sqrt(s * e * 0.2 + r * r) * g.standard_normal(400_000) for e in (1.0, 4.0)]
    merged = (y[0] + y[1]) / 5.0
    assert merged.var() == pytest.approx(merged_variance(np.array([0.2]), [1.0, 4.0], [s, s], [r, r])[0], rel=0.02)


def test_pair_variances():
    vs, vd, c = pair_variances(np.array(2.0), np.array(3.0))
    assert (vs, vd, c) == (5.0, 12.0, -6.0)


def test_unknowns_covariance_exact_dense():
    """A+ Sigma A+^T to 1e-12 in float64 against a dense per-pixel computation (diagonal + dark term)."""
    op = Estimator(SH_9).solver.operator  # (9, 9) float64
    g = torch.Generator().manual_seed(0)
    V = torch.rand(2, 9, 5, generator=g, dtype=torch.float64)
    c = torch.rand(2, 5, generator=g, dtype=torch.float64)
    got = unknowns_covariance(op, V, c)
    for b in range(2):
        for n in range(5):
            Sig = torch.diag(V[b, :, n]) + c[b, n] * torch.ones(9, 9, dtype=torch.float64)
            want = op @ Sig @ op.T
            assert torch.allclose(got[b, :, :, n], want, rtol=1e-12, atol=1e-12 * float(want.abs().max()))
    # the fast path of standard_errors (h = A+^T g) equals g^T Cov g
    G = torch.randn(2, 3, 9, 5, generator=g, dtype=torch.float64)
    fast = gradient_variance(G, op, V, c)
    dense = torch.einsum("bjkn,bkln,bjln->bjn", G, got, G)
    assert torch.allclose(fast, dense, rtol=1e-12, atol=0)


# ----------------------------------------------------------------------------------------- gradients
def _lobe_unknowns(view_angle_deg: float, n: int = 40) -> tuple[torch.Tensor, tuple]:
    """Luminance unknowns of anisotropic lobes around the mirror directions of random normals (float64)."""
    g = torch.Generator().manual_seed(1)
    a = math.radians(view_angle_deg)
    v = torch.tensor([math.sin(a), 0.0, math.cos(a)], dtype=torch.float64).expand(n, 3)
    nrm = torch.nn.functional.normalize(v + 0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    r = 2 * (nrm * v).sum(-1, keepdim=True) * nrm - v
    e1 = torch.nn.functional.normalize(torch.linalg.cross(r, torch.randn(n, 3, generator=g, dtype=torch.float64)), dim=-1)
    e2 = torch.linalg.cross(r, e1)
    su = 0.05 + 0.2 * torch.rand(n, generator=g, dtype=torch.float64)
    sv = su * (0.3 + 0.6 * torch.rand(n, generator=g, dtype=torch.float64))
    k = 0.9
    outer = lambda p, q: p[:, :, None] * q[:, None, :]
    m2 = (su**2)[:, None, None] * outer(e1, e1) + (sv**2)[:, None, None] * outer(e2, e2) + k * k * outer(r, r)
    m2 = m2 / m2.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None]
    x = torch.stack([k * r[:, 0], k * r[:, 1], k * r[:, 2], m2[:, 0, 0], m2[:, 1, 1], m2[:, 2, 2], m2[:, 0, 1],
                     m2[:, 0, 2], m2[:, 1, 2]], 0)[None]
    return x, tuple(c[None] for c in v.unbind(-1))


@pytest.mark.parametrize("view_angle", [0.0, 35.0])
def test_closed_form_gradients_match_autodiff(view_angle):
    x, v = _lobe_unknowns(view_angle)
    G, val = full_gradients(x, v)

    def fn(xx):
        st = full_statistics(xx, v)
        return torch.stack([st["sigma_u"] ** 2, st["variance_minor"], *st["specular_normal"], *st["tangent"]], 1)

    J = autodiff_jacobian(fn, x)
    st = full_statistics(x, v)
    scale = J.abs().amax()
    assert torch.allclose(G[:, 0], J[:, 0], atol=1e-9 * scale)
    assert torch.allclose(G[:, 1], J[:, 1], atol=1e-9 * scale)
    for i, t in enumerate(branchless_onb(st["specular_normal"])):
        want = sum(J[:, 2 + k] * t[k][:, None] for k in range(3))
        assert torch.allclose(G[:, 3 + i], want, atol=1e-9 * scale)
    m = cross(st["specular_normal"], st["tangent"])  # rotation of the tangent about the normal
    want = sum(J[:, 5 + k] * m[k][:, None] for k in range(3))
    assert torch.allclose(G[:, 2] / val["split"][:, None], want, atol=1e-9 * scale)
    # the off-diagonal row: rotation of the w-space axis about r times lam1 - lam2
    Ja = autodiff_jacobian(lambda xx: torch.stack(full_statistics(xx, v)["axis"], 1), x)
    u2 = cross(st["reflection"], st["axis"])
    want = sum(Ja[:, k] * u2[k][:, None] for k in range(3)) * (st["sigma_u"] ** 2 - st["variance_minor"])[:, None]
    assert torch.allclose(G[:, 5], want, atol=1e-8 * scale)


@pytest.mark.parametrize("method, option", [("isotropic", None), ("isotropic", (0.0, 1.0, 0.0)),
                                            ("isotropic", (0.6, 0.0, 0.8)), ("limited", True),
                                            ("limited", False)])
@pytest.mark.parametrize("view_angle", [0.0, 35.0])
def test_single_variance_gradients_match_autodiff(method, option, view_angle):
    """isotropic (no axis, the paper's y axis, an oblique axis) and limited (with / without M1_z) closed forms
    against forward-mode autodiff of the estimator's statistics, float64: 1e-9 relative (measured ~1e-15)."""
    from roughtorch.estimator import isotropic_statistics, limited_statistics

    x, v = _lobe_unknowns(view_angle)
    if method == "isotropic":
        axis = None if option is None else torch.tensor(option, dtype=torch.float64)
        G, val = isotropic_gradients(x, v, axis)
        stats = lambda xx: isotropic_statistics(xx, v, axis)
    else:
        G, val = limited_gradients(x, v, option)
        stats = lambda xx: limited_statistics(xx, v, has_mz=option)
    J = autodiff_jacobian(lambda xx: torch.stack([stats(xx)["variance_minor"] if method == "isotropic"
                                                  else stats(xx)["sigma_u"] ** 2, *stats(xx)["specular_normal"]], 1), x)
    st = stats(x)
    assert torch.allclose(val["var"], st["sigma_u"] ** 2, rtol=1e-12)
    scale = J.abs().amax()
    assert torch.allclose(G[:, 0], J[:, 0], atol=1e-9 * scale)
    for i, t in enumerate(branchless_onb(st["specular_normal"])):
        assert torch.allclose(G[:, 1 + i], sum(J[:, 1 + k] * t[k][:, None] for k in range(3)), atol=1e-9 * scale)


def _sphere(patterns, alpha=(0.25, 0.15), size=8, emitter=None, view_angle=0.0, tangent=20.0):
    sim = simulate_capture(sphere_scene(size, view_angle=math.radians(view_angle)),
                           Material(params={"alpha_u": alpha[0], "alpha_v": alpha[1]},
                                    tangent_angle=math.radians(tangent)),
                           patterns, emitter=emitter, rule=RULE)
    m = sim.scene.mask.double()
    return sim.specular.double() * m[:, None], sim.diffuse.double() * m[:, None], sim.scene.view.double(), m


def _angle_rows(n, n0, basis):
    return [((n - n0) * torch.stack(t, 0)).sum(0) for t in basis]


@pytest.mark.parametrize("patterns, method, tangent", [(SH_9, "full", "halfvector"), (SH_9, "full", "projection"),
                                                       (PAPER_ISOTROPIC_7, "isotropic", "halfvector"),
                                                       (LIMITED_7, "limited", "halfvector")])
def test_standard_errors_match_finite_differences(patterns, method, tangent):
    """Every channel against central differences of the whole Estimator (responses -> maps), float64.

    The tangent is taken on the specular plane (``tangent_plane="specular"``), whose rotation about the
    specular normal ``tangent_deg`` is; on the diffuse plane (the default) it differs by ~1e-3 relative.
    """
    S, D, view, mask = _sphere(patterns, view_angle=20.0)
    est = Estimator(patterns, method, tangent_plane="specular", tangent=tangent)
    P, C = S.shape[1:3]
    g = torch.Generator().manual_seed(2)
    VS = 1e-4 * (0.5 + torch.rand(S.shape, generator=g, dtype=torch.float64))
    VD = 1e-4 * (0.5 + torch.rand(D.shape, generator=g, dtype=torch.float64))
    se = standard_errors(est, S, D, view, VS, VD, rice=False)  # the plain first order
    assert tuple(se) == output_names(method, est.diffuse_solver is not None)  # LIMITED_7: no diffuse normal
    base = est(S, D, view, mask)
    ns0, nd0 = base["specular_normal"][0], base["diffuse_normal"][0]
    bs, bd = branchless_onb(ns0.unbind(0)), branchless_onb(nd0.unbind(0))

    def feats(m):
        f = {"sigma_u": [m["roughness"][0, 0]], "sigma_v": [m["roughness"][0, 1]],
             "specular_normal_deg": _angle_rows(m["specular_normal"][0], ns0, bs),
             "specular_albedo": [luminance(m["specular_albedo"][0], 0) / luminance(base["specular_albedo"][0], 0)],
             "diffuse_normal_deg": _angle_rows(m["diffuse_normal"][0], nd0, bd),
             "diffuse_albedo": [luminance(m["diffuse_albedo"][0], 0)
                                / luminance(base["diffuse_albedo"][0], 0).clamp_min(1e-30)]}
        if "diffuse_normal_deg" not in se:
            f = {k: v for k, v in f.items() if not k.startswith("diffuse")}
        if method == "full":
            f["tangent_deg"] = [((m["tangent"][0] - base["tangent"][0])
                                 * torch.linalg.cross(ns0, base["tangent"][0], dim=0)).sum(0)]
        return f

    h = 1e-6
    var = {k: 0.0 for k in se}
    for which, X, V in (("s", S, VS), ("d", D, VD)):
        for p in range(P):
            for c in range(C):
                Xp, Xm = X.clone(), X.clone()
                Xp[0, p, c] += h
                Xm[0, p, c] -= h
                args_p = (Xp, D) if which == "s" else (S, Xp)
                args_m = (Xm, D) if which == "s" else (S, Xm)
                fp, fm = feats(est(*args_p, view, mask)), feats(est(*args_m, view, mask))
                for k in se:
                    for a, b in zip(fp[k], fm[k]):
                        var[k] = var[k] + ((a - b) / (2 * h)) ** 2 * V[0, p, c]
    ok = (base["mask"][0, 0] > 0) & (mask[0, 0] > 0)
    assert int(ok.sum()) >= 20
    for k in se:
        want = var[k].sqrt() * (180 / math.pi if k.endswith("_deg") else 1.0)
        got = se[k][0, 0]
        sel = ok if k != "tangent_deg" else ok & (got < 50)
        assert torch.allclose(got[sel], want[sel], rtol=1e-4, atol=1e-9), k


def test_module_equals_function_and_float32():
    S, D, view, mask = _sphere(SH_9)
    est = Estimator(SH_9)
    VS, VD, _ = pair_variances(image_variance(S + D / 2, 1e-5, 1e-4), image_variance(D / 2, 1e-5, 1e-4))
    se = standard_errors(est, S, D, view, VS, VD)
    mod = StandardErrors(est)
    out = mod(S, D, view, VS, VD)
    assert mod.names == UNCERTAINTY_CHANNELS
    assert torch.equal(out, torch.cat([se[k] for k in mod.names], 1))
    out32 = mod(S.float(), D.float(), view.float(), VS.float(), VD.float())
    ok = est(S, D, view, mask)["mask"][0, 0] > 0
    for i, k in enumerate(mod.names):
        if k != "tangent_deg":
            assert torch.allclose(out32[0, i][ok].double(), out[0, i][ok], rtol=2e-3), k
    assert torch.isfinite(out).all() and torch.isfinite(out32).all()
    no_diffuse = standard_errors(est, S, None, view, VS)
    assert tuple(no_diffuse) == output_names("full", False)


# ----------------------------------------------------------------------------------------- Monte Carlo
def monte_carlo(patterns, alpha, gain, *, seeds=64, size=16, emitter=None, read_noise=5.0, tangent=0.0):
    """Predicted / empirical standard deviation per channel (median over pixels valid in every seed)."""
    S0, D0, view, mask = _sphere(patterns, alpha, size, emitter, tangent=tangent)
    par0, cr0 = D0 / 2 + S0, D0 / 2
    noise = CameraNoise(gain=gain, full_well=1e15, read_noise=read_noise, bits=None)
    blk = noise.capture_block()
    pred, emp, valid = monte_carlo_spread(Estimator(patterns), par0, cr0, view, mask, noise, seeds,
                                          torch.Generator().manual_seed(7))
    ratios = {k: float((pred[k] / e)[valid].median()) for k, e in emp.items()}
    snr = float((par0 / torch.sqrt(image_variance(par0, blk["shot"], blk["read"])))[:, :, :, mask[0, 0] > 0].median())
    return ratios, int(valid.sum()), snr


@pytest.mark.parametrize("alpha, gain", [((0.1, 0.1), 2e6), ((0.2, 0.2), 2e5), ((0.4, 0.4), 2e5),
                                         ((0.3, 0.1), 2e5), ((0.3, 0.3), 2.5e4)])
def test_monte_carlo_continuous_sh9(alpha, gain):
    """SNR ~1000, ~300 and ~100 (the last needs the split's Rice correction: first order gives ~1.13)."""
    ratios, n, snr = monte_carlo(SH_9, alpha, gain, tangent=30.0)
    assert n >= 30 and 90 <= snr <= 1500
    for k, r in ratios.items():
        assert 0.85 <= r <= 1.15, (k, r, ratios)


def test_monte_carlo_led_stage():
    from roughtorch.calib.leds import geodesic_layout

    lay = geodesic_layout(150)
    ratios, n, snr = monte_carlo(SH_9, (0.3, 0.3), 2e5, emitter=LEDEmitter(lay.directions, lay.weights))
    assert n >= 30 and 250 <= snr <= 1500
    for k, r in ratios.items():
        assert 0.85 <= r <= 1.15, (k, r, ratios)


# ----------------------------------------------------------------------------------------- end to end
def test_cli_writes_uncertainty(tmp_path, capsys):
    from roughtorch.cli import main

    assert main(["simulate", "--size", "12", "--alpha", "0.3", "--noise", "100000,300000,5,16",
                 "--out", str(tmp_path / "cap")]) == 0
    block = json.loads((tmp_path / "cap" / "capture.json").read_text())["noise"]
    assert block["shot"] == pytest.approx(1e-5)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    im = read_exr(tmp_path / "out" / "uncertainty.exr", channels=list(UNCERTAINTY_CHANNELS))
    assert im.channels == UNCERTAINTY_CHANNELS and np.isfinite(im.data).all()
    mask = read_exr(tmp_path / "out" / "mask.exr").data[0] > 0.5
    assert (im.data[:, ~mask] == 0).all() and (im.data[:, mask] > 0).all()
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    med = rep["uncertainty"]["median_standard_errors"]
    assert rep["uncertainty"]["written"] and set(med) == set(UNCERTAINTY_CHANNELS)
    assert 0 < med["sigma_u"] < 0.05 and 0 < med["specular_normal_deg"] < 5
    assert (tmp_path / "out" / "previews" / "uncertainty.png").is_file()
    # without a noise block: no uncertainty.exr, and the report says why
    cap = json.loads((tmp_path / "cap" / "capture.json").read_text())
    del cap["noise"]
    (tmp_path / "cap" / "capture.json").write_text(json.dumps(cap))
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out2"), "--quiet"]) == 0
    assert not (tmp_path / "out2" / "uncertainty.exr").exists()
    rep = json.loads((tmp_path / "out2" / "report.json").read_text())
    assert rep["uncertainty"]["written"] is False and "no noise model" in rep["uncertainty"]["why"]
    assert any("no noise model" in w for w in rep["warnings"])
    # a bad noise block: exit 2, one line naming the field, nothing written
    cap["noise"] = {"shot": -1.0, "read": 0.0}
    (tmp_path / "cap" / "capture.json").write_text(json.dumps(cap))
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out3"), "--quiet"]) == 2
    assert "noise.shot" in capsys.readouterr().err and not (tmp_path / "out3").exists()


def test_mapping_confidence_considers_noise(tmp_path):
    """``fit --model``: a pixel whose roughness standard error exceeds NOISY_ROUGHNESS_FRACTION of its roughness
    carries the NOISY flag and is not confident; the report states the fraction."""
    from roughtorch.cli import main
    from roughtorch.mapping import MappingReason
    from roughtorch.uncertainty import NOISY_ROUGHNESS_FRACTION

    assert main(["simulate", "--size", "12", "--alpha", "0.3", "--noise", "3000,300000,5,16",
                 "--out", str(tmp_path / "cap")]) == 0
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet", "--model", "ward"]) == 0
    out = tmp_path / "out"
    se = read_exr(out / "uncertainty.exr", channels=["sigma_u", "sigma_v"]).data
    rough = read_exr(out / "roughness.exr", channels=["sigma_u", "sigma_v"]).data
    reason = read_exr(out / "mapping_mask.exr").data[0]
    noisy = ((se > NOISY_ROUGHNESS_FRACTION * rough).any(0)) & (read_exr(out / "mask.exr").data[0] > 0.5)
    assert noisy.sum() >= 10  # this capture is noisy enough to flag most pixels
    assert (reason[noisy] == 0).all()
    rep = json.loads((out / "report.json").read_text())["mapping"]
    assert rep["noisy_roughness_fraction"] == NOISY_ROUGHNESS_FRACTION
    key = next(k for k in rep["flags"] if "standard error" in k)
    assert rep["flags"][key] == int(noisy.sum()) and int(MappingReason.NOISY) == 32


def test_response_variances_dark_and_support(tmp_path):
    from roughtorch.io.capture import load_capture
    from roughtorch.io.exr import write_exr
    from roughtorch.io.responses import load_responses
    from roughtorch.uncertainty import response_variances, uncertainty_support

    from .capture_factory import write_capture

    s, r = 1e-3, 2e-3
    for k, v in (("dc", 0.01), ("dp", 0.02)):
        write_exr(tmp_path / f"{k}.exr", np.full((3, 6, 6), v, np.float32), ("R", "G", "B"))
    write_capture(tmp_path, SH_9, size=6, extra={"noise": {"shot": s, "read": r},
                                                  "dark": {"cross": "dc.exr", "parallel": "dp.exr"}})
    cap = load_capture(tmp_path)
    assert uncertainty_support(cap) is None
    resp = load_responses(cap)
    rv = response_variances(cap, resp)
    S, D = np.nan_to_num(resp.specular), np.nan_to_num(resp.diffuse)
    var = lambda x: s * np.maximum(x, 0) + r * r
    v_par, v_cross = var(S + D / 2 + 0.02), var(D / 2 + 0.01)
    assert np.allclose(rv.specular, v_par + v_cross, rtol=1e-5)
    assert np.allclose(rv.diffuse, 4 * v_cross, rtol=1e-5)
    assert np.allclose(rv.specular_diffuse, -2 * v_cross, rtol=1e-5)
    assert np.allclose(rv.common_specular, var(0.02) + var(0.01), rtol=1e-5)  # -d_par + d_cross in S
    assert np.allclose(rv.common_diffuse, 4 * var(0.01), rtol=1e-5)
    # one dark frame for both polarizations cancels in S = par - cross
    m = json.loads((tmp_path / "capture.json").read_text())
    m["dark"] = "dc.exr"
    (tmp_path / "capture.json").write_text(json.dumps(m))
    cap = load_capture(tmp_path)
    rv = response_variances(cap, load_responses(cap))
    assert np.all(rv.common_specular == 0) and np.allclose(rv.common_diffuse, 4 * var(0.01), rtol=1e-5)
    # the common term raises every standard error it reaches
    est = Estimator(SH_9)
    t = lambda a: torch.from_numpy(np.nan_to_num(a))[None].double()
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, 6, 6)
    resp = load_responses(cap)
    base = standard_errors(est, t(resp.specular), t(resp.diffuse), view, t(rv.specular), t(rv.diffuse))
    more = standard_errors(est, t(resp.specular), t(resp.diffuse), view, t(rv.specular), t(rv.diffuse),
                           None, t(rv.common_diffuse))
    assert (more["diffuse_albedo"] > base["diffuse_albedo"]).any()
    assert (more["diffuse_albedo"] >= base["diffuse_albedo"] * (1 - 1e-9)).all()
    # a polarizer series is propagated through its fit (series_variances; checked by Monte Carlo below)
    write_capture(tmp_path / "series", SH_9, size=4, polarization="series", extra={"noise": {"shot": s, "read": r}})
    cap = load_capture(tmp_path / "series")
    assert uncertainty_support(cap) is None
    for method in ("lstsq", "max_min"):
        resp = load_responses(cap, series=method)
        rv = response_variances(cap, resp, method)
        assert resp.series_angle.shape == resp.specular.shape
        assert np.isfinite(rv.specular).all() and (rv.diffuse > 0).all() and (rv.specular > 0).all()
    # not propagated: a capture without a model
    write_capture(tmp_path / "plain", SH_9, size=4)
    assert "no noise model" in uncertainty_support(load_capture(tmp_path / "plain"))


@pytest.mark.slow
@pytest.mark.parametrize("patterns, method", [(SH_9, "full"), (PAPER_ISOTROPIC_7, "isotropic"),
                                              (LIMITED_7, "limited")])
def test_onnx_export_matches_eager(tmp_path, patterns, method):
    """Every method's standard errors export to ONNX (dynamic H, W) and onnxruntime matches eager (float32):
    1e-3 relative + 1e-6 absolute (float32 kernels of the two runtimes differ by a few ulp per op; the
    chain has ~200 ops, measured max ~1e-5 relative)."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    from roughtorch.uncertainty import (
        SpecularErrorsGraph,
        StandardErrorsGraph,
        export_standard_errors,
    )

    path = export_standard_errors(tmp_path / "se.onnx", patterns, method)
    S, D, view, _ = (t.float() for t in _sphere(patterns, size=7, view_angle=20.0))
    VS, VD, _ = pair_variances(image_variance(S + D / 2, 1e-5, 1e-4), image_variance(D / 2, 1e-5, 1e-4))
    est = Estimator(patterns, method)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    v = view.expand(1, 3, 7, 7).contiguous().numpy()
    if est.diffuse_solver is not None:
        feed = {"specular": S.numpy(), "diffuse": D.numpy(), "view": v, "var_specular": VS.numpy(),
                "var_diffuse": VD.numpy()}
        want = StandardErrorsGraph(est)(S, D, view, VS, VD).numpy()
    else:
        feed = {"specular": S.numpy(), "view": v, "var_specular": VS.numpy()}
        want = SpecularErrorsGraph(est)(S, view, VS).numpy()
    got = sess.run(None, feed)[0]
    assert got.shape == (1, len(output_names(method, est.diffuse_solver is not None)), 7, 7)
    assert np.isfinite(got).all()
    assert np.allclose(got, want, rtol=1e-3, atol=1e-6), float(np.abs(got - want).max())


def test_rice_factors_exact_and_monte_carlo():
    """The split's Rice factors: against the exact Bessel forms (torch.special; 1e-4: the table's linear
    interpolation, measured ~1e-5) and 400k Gaussian draws (sampling error of a variance ~0.2 %: 1 %
    tolerance); the limits 2 - pi / 2 at 0 and 1 at large x."""
    from roughtorch.uncertainty.split import rice_factors

    x = torch.linspace(0.0, 8.0, 161, dtype=torch.float64)
    z = x * x / 4
    i0, i1 = torch.special.i0e(z), torch.special.i1e(z)
    mu = math.sqrt(math.pi / 2) * ((1 + 2 * z) * i0 + 2 * z * i1)
    rho, kappa = rice_factors(x)
    assert torch.allclose(rho, 2 + x * x - mu * mu, atol=1e-4)
    assert torch.allclose(kappa, math.sqrt(math.pi / 8) * x * (i0 + i1), atol=1e-4)
    assert float(rho[0]) == pytest.approx(2 - math.pi / 2, abs=1e-6)
    assert float(rice_factors(torch.tensor(100.0))[0]) == pytest.approx(1.0, abs=1e-4)
    edge = torch.stack(rice_factors(torch.tensor([float("nan"), float("inf"), -1.0])))
    assert torch.isfinite(edge).all() and (edge >= 0).all() and (edge <= 1).all()
    g = torch.Generator().manual_seed(3)
    for xv in (0.0, 1.0, 3.0, 10.0):
        e = torch.randn(2, 400_000, generator=g, dtype=torch.float64)
        d = torch.hypot(xv + e[0], e[1])
        r, k = rice_factors(torch.tensor(xv, dtype=torch.float64))
        assert float(d.var()) == pytest.approx(float(r), rel=0.01)
        assert float(((xv + e[0]) / d).mean()) == pytest.approx(float(k), abs=0.01)  # Stein: E cos(phi)


@pytest.mark.parametrize("angles, method", [((0.0, 45.0, 90.0, 135.0), "lstsq"), ((0.0, 60.0, 120.0), "lstsq"),
                                            ((10.0, 40.0, 95.0, 150.0, 170.0), "lstsq"),
                                            ((0.0, 45.0, 90.0, 135.0), "max_min"),
                                            ((10.0, 40.0, 95.0, 150.0, 170.0), "max_min")])
def test_series_variances_monte_carlo(angles, method):
    """Var(S), Var(D), Cov(S, D) of a polarizer-series separation against 20k noisy series per pixel (8 pixels
    of random amplitude and angle, shot + read noise at SNR ~150): 6 % (sampling error of a variance ~1 %,
    first-order error ~1 % at this SNR).  ``max_min`` with the angle within 0.1 rad of the first polarizer
    angle: where two images tie for the brightest or darkest (e.g. 3 equally spaced angles) max/min are order
    statistics, not first order (series_variances' docstring)."""
    from roughtorch.separation import PolarizerSeriesFit, separate_max_min
    from roughtorch.uncertainty import series_variances

    g = torch.Generator().manual_seed(5)
    n, draws, shot, read = 8, 20000, 2e-5, 1e-3
    S = 0.3 + 0.5 * torch.rand(n, generator=g, dtype=torch.float64)
    D = 0.2 + 0.6 * torch.rand(n, generator=g, dtype=torch.float64)
    th = torch.deg2rad(torch.tensor(angles, dtype=torch.float64))
    phi = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * (0.2 if method == "max_min" else 3.0)
    phi = phi + (th[0] if method == "max_min" else 0.0)
    x = (S + D) / 2 + S / 2 * torch.cos(2 * (th[:, None] - phi[None]))  # (K, n)
    noisy = x + torch.randn(draws, *x.shape, generator=g, dtype=torch.float64) * torch.sqrt(shot * x + read**2)
    if method == "lstsq":
        out = PolarizerSeriesFit(angles)(noisy)
        Sn, Dn = out["specular"], out["diffuse"]
    else:
        Sn, Dn = separate_max_min(noisy)
    var_of = lambda k, xk: shot * np.maximum(xk, 0) + read**2
    vs, vd, csd = series_variances(angles, S.numpy(), D.numpy(), phi.numpy(), var_of, method)
    cov = ((Sn - Sn.mean(0)) * (Dn - Dn.mean(0))).mean(0).numpy()
    assert np.allclose(vs, Sn.var(0).numpy(), rtol=0.06)
    assert np.allclose(vd, Dn.var(0).numpy(), rtol=0.06)
    assert np.allclose(csd, cov, rtol=0.06, atol=0.06 * np.sqrt(vs * vd))
