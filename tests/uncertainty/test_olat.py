"""One-light-at-a-time captures (:mod:`roughtorch.uncertainty.olat`): the synthesized responses'
covariance ``W diag(var) W^T`` propagated exactly through ``A+ W``.

Tolerances and why:

* ``(A+ W) Sigma (A+ W)^T`` entries (diagonal plus the dark frame's rank-one term) against a dense
  per-pixel product in float64: 1e-12 relative (pure linear algebra).
* The mixing path with ``W = I`` against the independent-responses path: 1e-12 relative (the same sums in
  another order).
* The capture path (LED images read back, HDR/dark variances, chunked float32 products) against the
  float64 formula on the same images: 1e-4 relative (float32 accumulation over 2 x 40 LED images).
* Monte Carlo (64 noise seeds, 10x10 sphere, 150- and 100-LED OLAT stages, synthesized-response SNR ~240 and
  ~600): median predicted / empirical standard deviation within 0.85-1.15 (as for pattern captures; the
  sampling error of the median over >= 30 pixels is ~2 %).
* Polarizer series (:class:`SeriesCovariance`): against ``J diag(var) J^T`` with the autograd Jacobian of the
  synthesis and the loader's separation, 1e-12 relative in float64 (the weights are that Jacobian's exact
  first order); the capture path against the class fed the stored images, 1e-4 (float32 accumulation);
  Monte Carlo over 64 seeds of a 100-LED stage at 4 angles, 0.85-1.15 as above.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from roughtorch.calib.leds import geodesic_layout
from roughtorch.estimator import Estimator
from roughtorch.io import read_exr
from roughtorch.io.responses import load_responses, synthesis_weights
from roughtorch.patterns import (
    LIMITED_7,
    PAPER_ISOTROPIC_7,
    SH_9,
    LEDEmitter,
    PatternSet,
)
from roughtorch.sim import (
    CameraNoise,
    Material,
    QuadratureRule,
    plane_scene,
    simulate_capture,
    sphere_scene,
)
from roughtorch.uncertainty import (
    covariance_operators,
    image_variance,
    monte_carlo_spread,
    olat_covariance,
    quadratic_forms,
    standard_errors,
    uncertainty_support,
    unknowns_covariance_entries,
)

RULE = QuadratureRule(24, 48)


def _olat_sim(n_leds, alpha, size, noise=None, plane=False):
    lay = geodesic_layout(n_leds)
    em = LEDEmitter(lay.directions, lay.weights)
    scene = plane_scene(size) if plane else sphere_scene(size)
    sim = simulate_capture(scene, Material(params={"alpha_u": alpha[0], "alpha_v": alpha[1]},
                                           tangent_angle=math.radians(30.0)),
                           emitter=em, olat=True, rule=RULE, noise=noise)
    return sim, em


def test_olat_covariance_exact_float64():
    """``(A+ W)(diag(v) + c 1 1^T)(A+ W)^T`` to 1e-12, and the standard errors' quadratic forms with it."""
    op = Estimator(SH_9).solver.operator  # (9, 9) float64
    g = torch.Generator().manual_seed(0)
    L, N = 20, 5
    W = torch.rand(9, L, generator=g, dtype=torch.float64) - 0.3
    V = torch.rand(2, L, N, generator=g, dtype=torch.float64)
    c = torch.rand(2, N, generator=g, dtype=torch.float64)
    got = unknowns_covariance_entries(op, V, c, mixing=W)  # (B, 45, N)
    i, j = torch.triu_indices(9, 9)
    G = op @ W
    dense = torch.empty(2, 9, 9, N, dtype=torch.float64)
    for b in range(2):
        for n in range(N):
            Sig = torch.diag(V[b, :, n]) + c[b, n] * torch.ones(L, L, dtype=torch.float64)
            dense[b, :, :, n] = G @ Sig @ G.T
            want = dense[b, i, j, n]
            assert torch.allclose(got[b, :, n], want, rtol=1e-12, atol=1e-12 * float(want.abs().max()))
    Gr = torch.randn(2, 3, 9, N, generator=g, dtype=torch.float64)
    q = quadratic_forms(Gr, got, 9, pairs=((0, 1), (2, 0)))
    want = torch.einsum("bjkn,bkln,bmln->bjmn", Gr, dense, Gr)
    assert torch.allclose(q[:, :3], torch.diagonal(want, dim1=1, dim2=2).permute(0, 2, 1), rtol=1e-12, atol=0)
    assert torch.allclose(q[:, 3], want[:, 0, 1], rtol=1e-12, atol=1e-14)
    assert torch.allclose(q[:, 4], want[:, 2, 0], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("patterns, method", [(SH_9, "full"), (PAPER_ISOTROPIC_7, "isotropic"),
                                              (LIMITED_7, "limited")])
def test_identity_mixing_equals_independent_responses(patterns, method):
    """The covariance-entries path (mixing, OLAT) and ``h = A+^T g`` (independent responses) agree when the
    mixing is the identity; with a common (dark) term too; limited: its per-pixel sub-solves."""
    from .sphere import sphere

    S, D, view, _ = sphere(patterns)
    VS, VD = image_variance(S + D, 1e-5, 1e-4), image_variance(D, 2e-5, 1e-4)
    cs = torch.full_like(S[:, 0], 3e-6)
    est = Estimator(patterns, method)
    eye = torch.eye(len(est.patterns), dtype=torch.float64)
    a = standard_errors(est, S, D, view, VS, VD, cs, 2 * cs)
    b = standard_errors(est, S, D, view, VS, VD, cs, 2 * cs, mixing=eye)
    assert a.keys() == b.keys()
    assert all(torch.allclose(a[k], b[k], rtol=1e-12, atol=1e-14) for k in a), \
        {k: float((a[k] - b[k]).abs().max()) for k in a}


@pytest.mark.parametrize("n_leds, alpha, gain, snr_range", [(150, (0.3, 0.3), 2e5, (150, 400)),
                                                            (100, (0.2, 0.1), 1e6, (400, 1000))])
def test_monte_carlo_olat(n_leds, alpha, gain, snr_range):
    """Noise drawn on every LED image, the responses synthesized from the noisy images (as the loader does)."""
    sim, em = _olat_sim(n_leds, alpha, 10)
    pol = [e["polarization"] for e in sim.entries]
    par = torch.stack([sim.clean_image(k) for k, p in enumerate(pol) if p == "parallel"])[None]
    cr = torch.stack([sim.clean_image(k) for k, p in enumerate(pol) if p == "cross"])[None]
    lights = [e["light"] for e in sim.entries if e["polarization"] == "parallel"]
    W = em.drive(PatternSet.from_specs(SH_9))[:, lights].double()
    mask = sim.scene.mask.double()
    noise = CameraNoise(gain=gain, full_well=1e15, read_noise=5.0, bits=None)
    pred, emp, valid = monte_carlo_spread(Estimator(SH_9), par, cr, sim.scene.view.double(), mask, noise, 64,
                                          torch.Generator().manual_seed(7), mixing=W)
    ratios = {k: float((pred[k] / e)[valid].median()) for k, e in emp.items()}
    blk = noise.capture_block()
    var = image_variance(par, blk["shot"], blk["read"]) + image_variance(cr, blk["shot"], blk["read"])
    S = torch.einsum("pl,blchw->bpchw", W, par - cr)[0, 0]
    snr = float((S / torch.einsum("pl,blchw->bpchw", W ** 2, var)[0, 0].sqrt())[:, mask[0, 0] > 0].median())
    assert int(valid.sum()) >= 30 and snr_range[0] <= snr <= snr_range[1]
    for k, r in ratios.items():
        assert 0.85 <= r <= 1.15, (k, r, ratios)


def test_olat_capture_covariance_and_fit(tmp_path):
    """The capture path (LED images read again, one dark frame) equals the formula on the stored images;
    ``roughtorch fit`` writes ``uncertainty.exr`` for an OLAT capture and the report says how."""
    from roughtorch.cli import main

    from .olat_captures import READ as r
    from .olat_captures import SHOT as s
    from .olat_captures import olat_capture

    cap = olat_capture(tmp_path / "cap", 40, Material(params={"alpha_u": 0.3, "alpha_v": 0.2},
                                                      tangent_angle=math.radians(30.0)), dark=True, rule=RULE)
    assert cap.olat and uncertainty_support(cap) is None
    resp = load_responses(cap)
    est = Estimator(cap.pattern_set)
    cov = olat_covariance(cap, resp, est, chunk=7)  # chunks that do not divide the 40 LEDs
    # the formula on the stored images: per-LED variances s y + r^2 of the stored values y
    img = {e.rel: torch.from_numpy(read_exr(e.file).data).double() for e in cap.images}
    var = lambda y: s * y.clamp_min(0) + r * r
    vs = torch.stack([var(img[c.groups[0].entries[0].rel]) + var(img[c.groups[1].entries[0].rel])
                      for c in cap.conditions])[None]  # (1, L, C, H, W): S_l = par_l - cross_l
    vd = torch.stack([4 * var(img[c.groups[1].entries[0].rel]) for c in cap.conditions])[None]
    Wt = torch.from_numpy(synthesis_weights(cap))
    ops = covariance_operators(est, 3, Wt)
    dark_v = torch.full((1, 3, 36), var(torch.tensor(0.001)).item(), dtype=torch.float64)
    want_s = ops["specular"] @ vs.reshape(1, -1, 36)  # one dark for both polarizations: S has no dark term
    want_d = ops["diffuse"] @ vd.reshape(1, -1, 36) + ops["diffuse_common"] @ (4 * dark_v)
    for got, want in ((cov.specular, want_s), (cov.diffuse, want_d)):
        got = torch.from_numpy(got).double().reshape(1, -1, 36)
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
    # the synthesis weights are what the loader applies: S_p = sum_l W_pl (par_l - cross_l - dark + dark)
    S = torch.einsum("pl,lchw->pchw", Wt, torch.stack([img[c.groups[0].entries[0].rel] - img[c.groups[1].entries[0].rel]
                                                        for c in cap.conditions]))
    assert torch.allclose(torch.from_numpy(resp.specular).double(), S, rtol=1e-4, atol=1e-5)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    unc = read_exr(tmp_path / "out" / "uncertainty.exr", channels=["sigma_u", "specular_normal_deg", "diffuse_albedo"])
    assert np.isfinite(unc.data).all() and (unc.data > 0).all()
    rep = json.loads((tmp_path / "out" / "report.json").read_text())["uncertainty"]
    assert rep["written"] and any("one-light-at-a-time" in n for n in rep["notes"])


# ----------------------------------------------------------------------------------------- polarizer series
def _series_reference(W, angles, X, groups, var, dark_var, series):
    """The luminance covariance of the separated responses by autograd of the loader's own separation
    (float64): ``J diag(var) J^T`` over every LED image and dark frame.  ``X (L, K, C, N)``: merged images;
    ``groups[k]``: the dark frame of angle ``k`` (index into ``dark_var (G, C, N)``) or None."""
    from roughtorch.estimator import channel_weights
    from roughtorch.separation import PolarizerSeriesFit, separate_max_min

    L, K, C, N = X.shape
    G = dark_var.shape[0]
    w = torch.tensor(channel_weights(C), dtype=torch.float64)
    fit = PolarizerSeriesFit(angles)
    a = W.sum(1)  # W 1

    def lum(X, e):
        z = torch.einsum("pl,lkcn->pkcn", W, X)
        z = z - torch.stack([a[:, None, None] * (e[g] if g is not None else 0 * e[0]) for g in groups], 1)
        S, D = (fit(z)["specular"], fit(z)["diffuse"]) if series == "lstsq" else separate_max_min(z)
        return torch.einsum("c,pcn->pn", w, S), torch.einsum("c,pcn->pn", w, D)

    e0 = torch.zeros(G, C, N, dtype=torch.float64)
    (JSx, JSe), (JDx, JDe) = torch.autograd.functional.jacobian(lum, (X, e0))
    i, j = torch.triu_indices(W.shape[0], W.shape[0])
    out = []
    for Jx, Je in ((JSx, JSe), (JDx, JDe)):
        cov = torch.empty(len(i), N, dtype=torch.float64)
        for n in range(N):
            jx = Jx[:, n].reshape(W.shape[0], -1)
            je = Je[:, n].reshape(W.shape[0], -1)
            full = jx @ (var.reshape(-1, 1) * jx.T) + je @ (dark_var.reshape(-1, 1) * je.T)
            cov[:, n] = full[i, j]
        out.append(cov)
    return out


@pytest.mark.parametrize("series, angles", [("lstsq", [0.0, 60.0, 120.0]), ("lstsq", [0.0, 45.0, 90.0, 135.0]),
                                            ("max_min", [0.0, 45.0, 90.0, 135.0])])
@pytest.mark.parametrize("darks", ["none", "shared", "per_angle"])
def test_series_covariance_exact_float64(series, angles, darks, monkeypatch):
    """OLAT polarizer series: :class:`SeriesCovariance` equals ``J diag(var) J^T`` with ``J`` the autograd
    Jacobian of the synthesis and the separation (the dark frames included) to 1e-12 in float64; the
    unknowns' entries are ``A+ R A+^T`` of them.  The images are exact sinusoids in the polarizer angle, so
    ``max_min``'s brightest and darkest images are those its weights predict (no ties at 45 degree steps).
    Angles closed in reverse order, LEDs in uneven chunks, pixels in chunks of 3 and 1."""
    from roughtorch.separation import PolarizerSeriesFit, separate_max_min
    from roughtorch.uncertainty import SeriesCovariance, covariance_from_responses, olat

    monkeypatch.setattr(olat, "_PIXELS", 3)  # pixel chunks of 3 and 1
    g = torch.Generator().manual_seed(5)
    L, C, N, K = 10, 3, 4, len(angles)
    W = torch.rand(9, L, generator=g, dtype=torch.float64)
    th = torch.deg2rad(torch.tensor(angles, dtype=torch.float64))[None, :, None, None]
    amp = 0.2 + torch.rand(L, 1, C, N, generator=g, dtype=torch.float64)
    pol = torch.rand(L, 1, C, N, generator=g, dtype=torch.float64)
    phi_l = math.pi * torch.rand(L, 1, 1, N, generator=g, dtype=torch.float64)
    X = amp + pol * amp * torch.cos(2 * (th - phi_l))  # (L, K, C, N), positive
    var = 1e-5 * X + 1e-7
    groups = {"none": [None] * K, "shared": [0] * K, "per_angle": list(range(K))}[darks]
    G = max([-1] + [k for k in groups if k is not None]) + 1
    dark_var = torch.rand(max(G, 1), C, N, generator=g, dtype=torch.float64) * 1e-6
    z = torch.einsum("pl,lkcn->pkcn", W, X)
    if series == "lstsq":
        sep = PolarizerSeriesFit(angles)(z)
        S, D, phi = sep["specular"], sep["diffuse"], sep["angle"]
    else:
        S, D = separate_max_min(z)
        phi = torch.deg2rad(torch.tensor(angles, dtype=torch.float64))[z.argmax(1)]
    acc = SeriesCovariance(W.numpy(), angles, series, S.numpy(), D.numpy(), phi.numpy())
    for k in reversed(range(K)):  # any order of angles, LEDs in two uneven chunks
        acc.add(k, slice(0, 3), var[:3, k].numpy())
        acc.add(k, slice(3, L), var[3:, k].numpy())
        acc.close(k, None if groups[k] is None else (f"dark{groups[k]}", dark_var[groups[k]].numpy()))
    got = [torch.from_numpy(r) for r in acc.result()]
    want = _series_reference(W, angles, X, groups, var, dark_var, series)
    for a, b in zip(got, want):
        assert a.dtype == torch.float64
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max())), float((a - b).abs().max())
    if darks == "shared":  # one frame for every angle: S does not see it (its weights sum to 0)
        no_dark = _series_reference(W, angles, X, [None] * K, var, dark_var, series)
        assert torch.allclose(want[0], no_dark[0], rtol=1e-12, atol=1e-12 * float(no_dark[0].abs().max()))
    est = Estimator(SH_9)
    unk = covariance_from_responses(est, got[0][None])[0]  # (46, N)
    op = est.solver.operator
    i, j = torch.triu_indices(9, 9)
    for n in range(N):
        Rf = torch.zeros(9, 9, dtype=torch.float64)
        Rf[i, j] = got[0][:, n]
        Rf[j, i] = got[0][:, n]
        full = op @ Rf @ op.T
        assert torch.allclose(unk[:45, n], full[i, j], rtol=1e-12, atol=1e-12 * float(full.abs().max()))
        f = op[3:6].sum(0)
        assert torch.allclose(unk[45, n], f @ Rf @ f, rtol=1e-12)


@pytest.mark.parametrize("series, alpha, gain, snr_range", [("lstsq", (0.3, 0.3), 2e5, (100, 400)),
                                                            ("lstsq", (0.2, 0.1), 1e6, (300, 1000)),
                                                            ("max_min", (0.3, 0.2), 1e6, (300, 1000))])
def test_monte_carlo_olat_series(series, alpha, gain, snr_range):
    """OLAT polarizer series by Monte Carlo: noise on every LED image at every angle, the series
    synthesized and separated per pattern (as the loader does), 64 seeds; median predicted / empirical
    standard deviation within 0.85-1.15 for every channel (the sampling error of the median over >= 30
    pixels is ~2 %; the separation's first order is the only approximation)."""
    from roughtorch.uncertainty import monte_carlo_spread_series

    angles = [0.0, 45.0, 90.0, 135.0]
    lay = geodesic_layout(100)
    em = LEDEmitter(lay.directions, lay.weights)
    sim = simulate_capture(sphere_scene(10), Material(params={"alpha_u": alpha[0], "alpha_v": alpha[1]},
                                                      tangent_angle=math.radians(30.0)),
                           emitter=em, olat=True, polarization=angles, rule=RULE)
    lights = sorted({e["light"] for e in sim.entries})
    idx = {(e["light"], e["polarization"]): k for k, e in enumerate(sim.entries)}
    images = torch.stack([torch.stack([sim.clean_image(idx[(l, a)]) for a in angles]) for l in lights]).double()
    W = em.drive(PatternSet.from_specs(SH_9))[:, lights].double()
    mask = sim.scene.mask.double()
    noise = CameraNoise(gain=gain, full_well=1e15, read_noise=5.0, bits=None)
    pred, emp, valid = monte_carlo_spread_series(Estimator(SH_9), images, angles, W, sim.scene.view.double(), mask,
                                                 noise, 64, torch.Generator().manual_seed(11), series)
    ratios = {k: float((pred[k] / e)[valid].median()) for k, e in emp.items()}
    blk = noise.capture_block()
    z = torch.einsum("pl,lkchw->pkchw", W, images)  # the constant pattern's series
    var = torch.einsum("pl,lkchw->pkchw", W ** 2, image_variance(images, blk["shot"], blk["read"]))
    amp = z[0].amax(0) - z[0].amin(0)  # its specular part
    snr = float((amp / var[0].mean(0).sqrt())[:, mask[0, 0] > 0].median())
    assert int(valid.sum()) >= 30 and snr_range[0] <= snr <= snr_range[1], (int(valid.sum()), snr)
    for k, r in ratios.items():
        assert 0.85 <= r <= 1.15, (k, r, ratios)


def test_olat_series_capture_covariance_and_fit(tmp_path):
    """The capture path of a polarizer series (LED images read again per angle, one dark frame for every
    angle) equals :class:`SeriesCovariance` on the stored images' variances; ``roughtorch fit`` writes
    ``uncertainty.exr`` and the report says how."""
    from roughtorch.cli import main

    from .olat_captures import olat_capture, stored_series_covariance

    angles = [0.0, 60.0, 120.0]
    cap = olat_capture(tmp_path / "cap", 24, Material(params={"alpha_u": 0.3, "alpha_v": 0.2}), polarization=angles,
                       dark=True)
    assert cap.olat and uncertainty_support(cap) is None
    resp = load_responses(cap)
    assert resp.series_angle.shape == resp.specular.shape
    est = Estimator(cap.pattern_set)
    cov = olat_covariance(cap, resp, est, chunk=5)
    rcov = olat_covariance(cap, resp, est, chunk=5, of="responses")
    assert cov.specular.shape == (46, 6, 6) and cov.diffuse.shape == (10, 6, 6)
    assert rcov.specular.shape == (45, 6, 6) and rcov.diffuse.shape == (45, 6, 6)
    # the formula on the stored images: variances s y + r^2 of the stored values, dark-subtracted merged values
    for got, want in zip((rcov.specular, rcov.diffuse), stored_series_covariance(cap, resp, angles, dark=True)):
        got = got.reshape(45, 36).astype(np.float64)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    unc = read_exr(tmp_path / "out" / "uncertainty.exr", channels=["sigma_u", "specular_normal_deg", "diffuse_albedo"])
    assert np.isfinite(unc.data).all() and (unc.data > 0).all()
    rep = json.loads((tmp_path / "out" / "report.json").read_text())["uncertainty"]
    assert rep["written"] and any("polarizer series" in n for n in rep["notes"])
    assert any("dark frame" in n for n in rep["notes"])
