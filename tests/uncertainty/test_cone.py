"""Standard errors under a coverage cone (:mod:`roughtorch.uncertainty.cone`): LCD panel and dome captures.

Tolerances and why:

* Against central finite differences of the whole :class:`~roughtorch.cone_fit.ConeEstimator` (responses ->
  maps, float64, step 1e-6, noise-free simulated responses): 1e-3 relative.  The diffuse rows come from the
  implicit function theorem at the converged fit (exact at zero residual; the simulator's Lambertian
  responses fit the cone model to ~1e-6) and the truncation rows from the table's bilinear slopes (exact
  inside a cell).  Measured: ~1e-9 for the limited method (the ``full`` core's sigma ~1e-4, its tangent
  plane's diffuse-normal dependence, as in test_propagate.py).
* Monte Carlo (64 noise seeds, a 10x10 near-flat sample under a 50 deg LCD panel, Ward alpha 0.08-0.3, the
  limited 7 conditions, shot + read noise at a parallel-image SNR ~300 and ~100): the median over pixels valid
  in every seed of predicted / empirical standard deviation within 0.85-1.15, the tolerance of the other
  setups' Monte Carlo tests (tests/uncertainty/test_propagate.py): one pixel's empirical standard deviation
  over 64 seeds has a sampling error of ~9 %, the median over >= 30 pixels ~2 %, and the first-order
  prediction itself is off by O(1 / SNR) (the truncation table's slopes amplify the roughness noise up to
  8x, roughtorch.coverage.MAX_GAIN, so at SNR 100 its second-order terms are the largest of the package).
"""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.statistics import branchless_onb, luminance
from roughtorch.uncertainty import output_names
from roughtorch.uncertainty.cone import cone_standard_errors

from .sphere import (
    angle_rows,
    cone_monte_carlo,
    cone_sample,
    finite_difference_variances,
)


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: these are pixel rows of ~100 pixels, where a second thread competing with other
    work on a small machine costs ~30x (the results do not depend on it)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _features(est, S, D, view, mask):
    """The estimator's maps at ``(S, D)`` and ``feats(maps)``: each channel's rows as the standard errors
    define them (normals as angles along an orthonormal pair, albedos relative)."""
    base = est(S, D, view, mask)
    ns0, nd0 = base["specular_normal"][0], base["diffuse_normal"][0]
    bs, bd = branchless_onb(ns0.unbind(0)), branchless_onb(nd0.unbind(0))

    def feats(m):
        return {"sigma_u": [m["roughness"][0, 0]], "sigma_v": [m["roughness"][0, 1]],
                "specular_normal_deg": angle_rows(m["specular_normal"][0], ns0, bs),
                "specular_albedo": [luminance(m["specular_albedo"][0], 0) / luminance(base["specular_albedo"][0], 0)],
                "diffuse_normal_deg": angle_rows(m["diffuse_normal"][0], nd0, bd),
                "diffuse_albedo": [luminance(m["diffuse_albedo"][0], 0)
                                   / luminance(base["diffuse_albedo"][0], 0).clamp_min(1e-30)]}

    return base, feats


@pytest.mark.parametrize("deg, patterns, method", [(50.0, None, "limited"), (70.0, "SH_9", "full")])
def test_cone_errors_match_finite_differences(deg, patterns, method):
    from roughtorch.patterns import SH_9

    est, S, D, view, mask = cone_sample(6, deg=deg, patterns=SH_9 if patterns else None, method=method)
    g = torch.Generator().manual_seed(3)
    VS = 1e-4 * (0.5 + torch.rand(S.shape, generator=g, dtype=torch.float64))
    VD = 1e-4 * (0.5 + torch.rand(D.shape, generator=g, dtype=torch.float64))
    se = cone_standard_errors(est, S, D, view, VS, VD, rice=False)
    assert tuple(se) == output_names(method, True)
    base, feats = _features(est, S, D, view, mask)
    keys = [k for k in se if k != "tangent_deg"]
    var = finite_difference_variances(est, feats, S, D, VS, VD, view, mask, keys)
    ok = (base["mask"][0, 0] > 0) & (mask[0, 0] > 0)
    assert int(ok.sum()) >= 20
    if est.correction is not None:
        assert int(base["coverage_correction"][0, 0][ok].sum()) >= 10  # the correction's rows are exercised
    for k in keys:
        want = var[k].sqrt() * (180 / math.pi if k.endswith("_deg") else 1.0)
        got = se[k][0, 0]
        close = torch.isclose(got[ok], want[ok], rtol=1e-3, atol=1e-9)
        assert close.all(), (k, got[ok][~close], want[ok][~close])


@pytest.mark.parametrize("deg, patterns, method", [(50.0, None, "limited"), (70.0, "SH_9", "full")])
def test_correlated_responses_under_a_cone(deg, patterns, method):
    """One-light-at-a-time responses under a cone, ``y = W s`` with ``L`` independent sources: with ``W = I``
    the result is the independent path's (1e-12: the same sums in another order); with a random ``W`` every
    channel matches central finite differences of the whole ConeEstimator along each source's direction
    ``W[:, l]`` (1e-3, as for independent responses above), and the capture path's form (the responses'
    covariance entries given) is the same number."""
    from roughtorch.patterns import SH_9
    from roughtorch.uncertainty.propagate import response_covariance_operators

    est, S, D, view, mask = cone_sample(6, deg=deg, patterns=SH_9 if patterns else None, method=method)
    P = S.shape[1]
    g = torch.Generator().manual_seed(4)
    VS = 1e-4 * (0.5 + torch.rand(S.shape, generator=g, dtype=torch.float64))
    VD = 1e-4 * (0.5 + torch.rand(D.shape, generator=g, dtype=torch.float64))
    cs = torch.full_like(S[:, 0], 3e-6)
    a = cone_standard_errors(est, S, D, view, VS, VD, cs, 2 * cs)
    b = cone_standard_errors(est, S, D, view, VS, VD, cs, 2 * cs, mixing=torch.eye(P, dtype=torch.float64))
    assert all(torch.allclose(a[k], b[k], rtol=1e-12, atol=1e-15) for k in a)
    L = P + 5
    W = torch.cat([torch.eye(P, dtype=torch.float64), 0.3 * torch.rand(P, 5, generator=g, dtype=torch.float64)], 1)
    shape = (1, L) + tuple(S.shape[2:])
    VS = 1e-4 * (0.5 + torch.rand(shape, generator=g, dtype=torch.float64))
    VD = 1e-4 * (0.5 + torch.rand(shape, generator=g, dtype=torch.float64))
    se = cone_standard_errors(est, S, D, view, VS, VD, rice=False, mixing=W)
    assert tuple(se) == output_names(method, True)
    base, feats = _features(est, S, D, view, mask)
    keys = [k for k in se if k != "tangent_deg"]
    var, h = {k: 0.0 for k in keys}, 1e-6
    for which, X, V in (("s", S, VS), ("d", D, VD)):
        for l in range(L):
            for c in range(S.shape[2]):
                step = torch.zeros_like(X)
                step[0, :, c] = h * W[:, l, None, None]
                fp = feats(est(X + step, D, view, mask) if which == "s" else est(S, X + step, view, mask))
                fm = feats(est(X - step, D, view, mask) if which == "s" else est(S, X - step, view, mask))
                for k in keys:
                    for u, v in zip(fp[k], fm[k]):
                        var[k] = var[k] + ((u - v) / (2 * h)) ** 2 * V[0, l, c]
    ok = (base["mask"][0, 0] > 0) & (mask[0, 0] > 0)
    assert int(ok.sum()) >= 20
    for k in keys:
        want = var[k].sqrt() * (180 / math.pi if k.endswith("_deg") else 1.0)
        close = torch.isclose(se[k][0, 0][ok], want[ok], rtol=1e-3, atol=1e-9)
        assert close.all(), (k, se[k][0, 0][ok][~close], want[ok][~close])
    ops = response_covariance_operators(P, S.shape[2], W)
    R = lambda v: (ops["rows"] @ v.reshape(1, -1, 36)).reshape(1, -1, 6, 6)
    given = cone_standard_errors(est, S, D, view, None, None, rice=False, response_covariance=(R(VS), R(VD)))
    assert all(torch.allclose(se[k], given[k], rtol=1e-12, atol=1e-15) for k in se)


@pytest.mark.parametrize("gain, deg, patterns, method, snr_range", [
    (2e6, 50.0, None, "limited", (400, 1000)),  # LCD panel, limited 7 (truncation corrected): SNR ~600
    (6e4, 50.0, None, "limited", (80, 150)),    # the same at SNR ~100
    (2e5, 70.0, "SH_9", "full", (150, 400)),    # SH 9 under a 70 deg dome (the core's rule, cone diffuse fit)
])
def test_monte_carlo_cone(gain, deg, patterns, method, snr_range, sources=0):
    from roughtorch.patterns import SH_9

    ratios, n, snr = cone_monte_carlo(gain, deg=deg, patterns=SH_9 if patterns else None, method=method,
                                      sources=sources)
    assert n >= 30 and snr_range[0] <= snr <= snr_range[1], (n, snr)
    assert set(ratios) >= {"sigma_u", "specular_normal_deg", "specular_albedo", "diffuse_normal_deg",
                           "diffuse_albedo"}
    for k, r in ratios.items():
        assert 0.85 <= r <= 1.15, (k, r, ratios)


@pytest.mark.parametrize("gain, snr_range", [(2e6, (400, 1000)), (6e4, (80, 150))])
def test_monte_carlo_cone_olat(gain, snr_range):
    """One light at a time under the 50 deg LCD cone: 12 independent noisy images per polarization
    synthesized into the 7 limited conditions (``W = [I, B]``, the extra images' noise correlated across
    conditions), the prediction through the responses' covariance; the same tolerance as above."""
    test_monte_carlo_cone(gain, 50.0, None, "limited", snr_range, sources=5)


def test_cli_writes_uncertainty_for_a_cone_capture(tmp_path):
    """``roughtorch fit`` on a noisy simulated LCD-panel capture: uncertainty.exr with the limited method's
    channels (no tangent), finite, 0 on masked pixels, positive on valid ones; the report's medians."""
    import json

    import numpy as np

    from roughtorch.cli import main
    from roughtorch.io import read_exr

    assert main(["simulate", "--setup", "lcd_panel", "--coverage", "60", "--patterns", "limited7", "--size", "16",
                 "--alpha", "0.15", "--noise", "100000,300000,5,16", "--quadrature", "24,48",
                 "--out", str(tmp_path / "cap")]) == 0
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    names = output_names("limited", True)
    assert "tangent_deg" not in names
    im = read_exr(tmp_path / "out" / "uncertainty.exr", channels=list(names))
    assert im.channels == names and np.isfinite(im.data).all()
    mask = read_exr(tmp_path / "out" / "mask.exr").data[0] > 0.5
    assert 20 <= mask.sum() < mask.size
    assert (im.data[:, ~mask] == 0).all() and (im.data[:, mask] > 0).all()
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    unc = rep["uncertainty"]
    assert unc["written"] and unc["channels"] == list(names)
    med = unc["median_standard_errors"]
    assert set(med) == set(names) and all(v > 0 for v in med.values())
    assert med["sigma_u"] < 0.03 and med["specular_normal_deg"] < 1 and med["diffuse_normal_deg"] < 3  # 0.014, 0.24, 1.5
    assert rep["coverage_correction"]["applied"] and rep["coverage_correction"]["pixels_corrected"] > 0
    assert not any("uncertainty.exr not written" in w for w in rep["warnings"])
    from roughtorch.uncertainty.variances import CONE_NOTE

    assert CONE_NOTE in unc["notes"]


def _plane_inputs(resp):
    """``(specular, diffuse, view)`` float64 tensors of a loaded 6x6 plane capture seen along z."""
    import numpy as np

    t = lambda a: torch.from_numpy(np.nan_to_num(a)).double()[None]
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, 6, 6)
    return t(resp.specular), t(resp.diffuse), view


def _assert_written_errors(out, names, se):
    """The fit's ``uncertainty.exr`` in ``out`` equals the standard errors ``se`` on its valid pixels (1e-3
    relative: float32 tiles against float64), finite and positive there."""
    import numpy as np

    from roughtorch.io import read_exr

    unc = read_exr(out / "uncertainty.exr", channels=names).data
    valid = read_exr(out / "mask.exr", channels=["Y"]).data[0] > 0.5
    assert valid.sum() >= 20
    for i, k in enumerate(names):
        want = se[k][0, 0].numpy()
        assert np.isfinite(unc[i]).all() and (unc[i][valid] > 0).all(), k
        np.testing.assert_allclose(unc[i][valid], want[valid], rtol=1e-3, err_msg=k)


def test_olat_capture_under_a_cone(tmp_path):
    """An OLAT capture under a 50 deg cone (LEDs inside it, ``lcd_panel``, ``coverage_deg``): the LED images'
    variances accumulate into the synthesized responses' covariance entries (against the formula on the
    stored images, 1e-4: float32 accumulation), and ``roughtorch fit`` writes ``uncertainty.exr`` equal to
    :func:`cone_standard_errors` with the synthesis weights and those variances (1e-3 relative: float32
    tiles against float64)."""
    import json

    from roughtorch.cli import main
    from roughtorch.io import read_exr
    from roughtorch.io.responses import load_responses, synthesis_weights
    from roughtorch.pipeline import build_estimator
    from roughtorch.sim import Material, QuadratureRule
    from roughtorch.uncertainty import olat_covariance, uncertainty_support
    from roughtorch.uncertainty.propagate import response_covariance_operators

    from .olat_captures import READ as r
    from .olat_captures import SHOT as s
    from .olat_captures import olat_capture

    cap = olat_capture(tmp_path / "cap", 200, Material(params={"alpha_u": 0.2, "alpha_v": 0.2}), cone_deg=50.0,
                       rule=QuadratureRule(12, 24))
    assert cap.olat and cap.coverage() is not None and uncertainty_support(cap) is None
    resp = load_responses(cap)
    est = build_estimator(cap, "limited")
    cov = olat_covariance(cap, resp, est, chunk=7, of="responses")
    img = {e.rel: torch.from_numpy(read_exr(e.file).data).double() for e in cap.images}
    var = lambda y: s * y.clamp_min(0) + r * r
    vs = torch.stack([var(img[c.groups[0].entries[0].rel]) + var(img[c.groups[1].entries[0].rel])
                      for c in cap.conditions])[None]  # (1, L, C, H, W)
    vd = torch.stack([4 * var(img[c.groups[1].entries[0].rel]) for c in cap.conditions])[None]
    W = torch.from_numpy(synthesis_weights(cap, resp.patterns))
    rows = response_covariance_operators(W.shape[0], 3, W)["rows"]
    for got, v in ((cov.specular, vs), (cov.diffuse, vd)):
        want = rows @ v.reshape(1, -1, 36)
        got = torch.from_numpy(got).double().reshape(1, -1, 36)
        assert got.shape[1] == W.shape[0] * (W.shape[0] + 1) // 2
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    names = rep["uncertainty"]["channels"]
    assert rep["uncertainty"]["written"] and "tangent_deg" not in names and "diffuse_albedo" in names
    assert any("coverage cone's response-space rows" in n for n in rep["uncertainty"]["notes"])
    se = cone_standard_errors(est.double(), *_plane_inputs(resp), vs, vd, mixing=W)
    _assert_written_errors(tmp_path / "out", names, se)


def test_olat_series_capture_under_a_cone(tmp_path):
    """An OLAT capture with a polarizer series under a 50 deg cone: the series' response entries
    (:class:`SeriesCovariance` on the stored images' variances) go through the cone's response-space rows, and
    ``roughtorch fit`` writes ``uncertainty.exr`` equal to :func:`cone_standard_errors` with them (1e-3
    relative: float32 tiles against float64)."""
    import json

    from roughtorch.cli import main
    from roughtorch.io.responses import load_responses
    from roughtorch.pipeline import build_estimator
    from roughtorch.sim import Material, QuadratureRule
    from roughtorch.uncertainty import uncertainty_support

    from .olat_captures import olat_capture, stored_series_covariance

    angles = [0.0, 60.0, 120.0]
    cap = olat_capture(tmp_path / "cap", 200, Material(params={"alpha_u": 0.2, "alpha_v": 0.2}), cone_deg=50.0,
                       polarization=angles, rule=QuadratureRule(12, 24))
    assert cap.olat and cap.coverage() is not None and uncertainty_support(cap) is None
    resp = load_responses(cap)
    est = build_estimator(cap, "limited")
    rs, rd = (torch.from_numpy(a).reshape(1, -1, 6, 6) for a in stored_series_covariance(cap, resp, angles))
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    names = rep["uncertainty"]["channels"]
    assert rep["uncertainty"]["written"] and any("polarizer series" in n for n in rep["uncertainty"]["notes"])
    se = cone_standard_errors(est.double(), *_plane_inputs(resp), None, response_covariance=(rs, rd))
    _assert_written_errors(tmp_path / "out", names, se)


def test_support_of_cone_captures(tmp_path):
    """A cone capture is propagated by the fit, OLAT or not; the exported graph still says why not."""
    from types import SimpleNamespace

    from roughtorch.uncertainty import uncertainty_support

    img = [SimpleNamespace(noise=None, field="images[0]")]
    cap = SimpleNamespace(noise=object(), images=img, noise_for=lambda e: object(), coverage=lambda: ((0, 0, 1), 1.0),
                          olat=False, conditions=[])
    assert uncertainty_support(cap) is None
    assert "exported graph" in uncertainty_support(cap, graph=True)
    cap.olat = True
    assert uncertainty_support(cap) is None


def _full_frame_sphere(patterns, size: int):
    """Float32 ``(1, P, 3, size, size)`` specular and diffuse responses and views of a sphere filling the frame
    (as ``scripts/bench_estimator.py``): an isotropic lobe around the mirror direction (variance 0.02, M0 0.3)
    and full-sphere Lambertian moments (Ma et al. 2007, albedo 0.5), which the cone model does not follow."""
    from roughtorch.moments import responses_from_moments
    from roughtorch.patterns import PatternSet

    ps = PatternSet.from_specs(patterns)
    t = torch.linspace(-0.95, 0.95, size, dtype=torch.float64)
    y, x = torch.meshgrid(-t, t, indexing="ij")
    n = torch.stack([x, y, torch.sqrt((1 - x * x - y * y).clamp_min(0.02))], -1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    r = 2 * n[..., 2:3] * n - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    eye, rr = torch.eye(3, dtype=torch.float64), r[..., :, None] * r[..., None, :]
    one = torch.ones_like(x)
    spec = responses_from_moments(ps, one, math.sqrt(0.96) * r, 0.02 * (eye - rr) + 0.96 * rr)
    diff = responses_from_moments(ps, one, (2 / 3) * n, 0.25 * (eye + n[..., :, None] * n[..., None, :]))
    as_rgb = lambda a, g: (g * a.permute(2, 0, 1)[None, :, None].expand(1, -1, 3, -1, -1)).float().contiguous()
    view = torch.zeros(1, 3, size, size)
    view[:, 2] = 1.0
    return as_rgb(spec, 0.3), as_rgb(diff, 0.5), view


def test_errors_and_maps_finite_at_every_scale():
    """Responses from 1e-40 to 1e38 (their variances from the noise model with them): every standard error and
    every map of the cone estimator is finite (capture spec: no NaN or Inf in an output map).

    The float64 propagation's errors are cast to float32 last, and the cast can overflow: before, the diffuse
    errors were infinite at masked pixels near the range's top, and so was the diffuse albedo map at valid
    ones (the cone model fits these full-sphere responses with a larger albedo; this test fails at
    a75de3b)."""
    from roughtorch.cone_fit import ConeEstimator
    from roughtorch.patterns import LIMITED_7
    from roughtorch.uncertainty import image_variance, pair_variances

    S, D, view = _full_frame_sphere(LIMITED_7, 24)
    scale = torch.logspace(-40, 38, 24 * 24, dtype=torch.float64).reshape(1, 1, 1, 24, 24).float()
    S, D = S * scale, D * scale
    VS, VD, _ = pair_variances(image_variance((S + D / 2).numpy(), 1e-5, 1e-4),
                               image_variance((D / 2).numpy(), 1e-5, 1e-4))
    est = ConeEstimator(LIMITED_7, "limited", (0.0, 0.0, 1.0), math.radians(50))
    with torch.no_grad():
        se = cone_standard_errors(est, S, D, view, torch.from_numpy(VS), torch.from_numpy(VD))
        maps = est(S, D, view)
    assert 0.1 < float(maps["mask"].mean()) < 0.8  # both ends of the range are masked, the middle is not
    for k, v in list(se.items()) + [(k, m) for k, m in maps.items() if m.is_floating_point()]:
        assert bool(torch.isfinite(v).all()), (k, int((~torch.isfinite(v)).sum()))
