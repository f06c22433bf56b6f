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
from roughtorch.io.capture import load_capture
from roughtorch.io.exr import write_exr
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
from roughtorch.sim.capture_writer import write_capture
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

    s, r = 1e-5, 3e-4
    sim, _ = _olat_sim(40, (0.3, 0.2), 6, noise=CameraNoise(gain=1e5, read_noise=5.0, bits=None), plane=True)
    path = write_capture(sim, tmp_path / "cap", ground_truth=False)
    m = json.loads(path.read_text())
    m["noise"] = {"shot": s, "read": r}
    write_exr(tmp_path / "cap" / "dark.exr", np.full((3, 6, 6), 0.001, np.float32), ("R", "G", "B"))
    m["dark"] = "dark.exr"
    path.write_text(json.dumps(m))
    cap = load_capture(tmp_path / "cap")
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


def test_olat_series_refused(tmp_path):
    """A polarizer series of OLAT images is separated after the synthesis (not linear in the images): the
    capture gets no uncertainty.exr and the reason names it."""
    lay = geodesic_layout(10)
    sim = simulate_capture(sphere_scene(2), emitter=LEDEmitter(lay.directions, lay.weights), olat=True,
                           polarization=[0.0, 60.0, 120.0], noise=CameraNoise(), rule=QuadratureRule(8, 16))
    cap = load_capture(write_capture(sim, tmp_path, ground_truth=False))
    why = uncertainty_support(cap)
    assert cap.olat and "polarizer series" in why and "uncertainty.exr not written" in why
    with pytest.raises(ValueError, match="polarizer series"):
        olat_covariance(cap, load_responses(cap), Estimator(cap.pattern_set))
