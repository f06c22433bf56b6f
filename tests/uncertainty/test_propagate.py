"""Standard errors (:mod:`roughtorch.uncertainty.propagate`): finite differences and Monte Carlo.

Tolerances and why:

* Standard errors of every method against central finite differences of the whole :class:`Estimator`
  (responses -> maps, float64, step 1e-6): 1e-4 relative (the finite-difference truncation error).
* Monte Carlo (64 noise seeds, 16x16 sphere, Ward alpha 0.1 / 0.2 / 0.4 and an anisotropic lobe, continuous
  9 SH and a 150-LED stage, shot + read noise at a parallel-image SNR ~300 and ~1000): the median over valid
  pixels of predicted / empirical standard deviation within 0.85-1.15.  The sampling error of
  one pixel's empirical standard deviation over 64 seeds is ~9 %, its median over >= 30 pixels ~2 %.
"""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.estimator import Estimator
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9, LEDEmitter
from roughtorch.statistics import branchless_onb, luminance
from roughtorch.uncertainty import (
    UNCERTAINTY_CHANNELS,
    StandardErrors,
    image_variance,
    output_names,
    pair_variances,
    standard_errors,
)

from .sphere import angle_rows, finite_difference_variances, monte_carlo, sphere


@pytest.mark.parametrize("patterns, method, tangent", [(SH_9, "full", "halfvector"), (SH_9, "full", "projection"),
                                                       (PAPER_ISOTROPIC_7, "isotropic", "halfvector"),
                                                       (LIMITED_7, "limited", "halfvector")])
def test_standard_errors_match_finite_differences(patterns, method, tangent):
    """Every channel against central differences of the whole Estimator (responses -> maps), float64.

    The tangent is taken on the specular plane (``tangent_plane="specular"``), whose rotation about the
    specular normal ``tangent_deg`` is; on the diffuse plane (the default) it differs by ~1e-3 relative.
    """
    S, D, view, mask = sphere(patterns, view_angle=20.0)
    est = Estimator(patterns, method, tangent_plane="specular", tangent=tangent)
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
             "specular_normal_deg": angle_rows(m["specular_normal"][0], ns0, bs),
             "specular_albedo": [luminance(m["specular_albedo"][0], 0) / luminance(base["specular_albedo"][0], 0)],
             "diffuse_normal_deg": angle_rows(m["diffuse_normal"][0], nd0, bd),
             "diffuse_albedo": [luminance(m["diffuse_albedo"][0], 0)
                                / luminance(base["diffuse_albedo"][0], 0).clamp_min(1e-30)]}
        if "diffuse_normal_deg" not in se:
            f = {k: v for k, v in f.items() if not k.startswith("diffuse")}
        if method == "full":
            f["tangent_deg"] = [((m["tangent"][0] - base["tangent"][0])
                                 * torch.linalg.cross(ns0, base["tangent"][0], dim=0)).sum(0)]
        return f

    var = finite_difference_variances(est, feats, S, D, VS, VD, view, mask, se)
    ok = (base["mask"][0, 0] > 0) & (mask[0, 0] > 0)
    assert int(ok.sum()) >= 20
    for k in se:
        want = var[k].sqrt() * (180 / math.pi if k.endswith("_deg") else 1.0)
        got = se[k][0, 0]
        sel = ok if k != "tangent_deg" else ok & (got < 50)
        assert torch.allclose(got[sel], want[sel], rtol=1e-4, atol=1e-9), k


def test_module_equals_function_and_float32():
    S, D, view, mask = sphere(SH_9)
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


# ----------------------------------------------------------------------------------------- one chain
@pytest.mark.parametrize("patterns, method, tangent, inference", [
    (SH_9, "full", "halfvector", True), (SH_9, "full", "projection", False),
    (PAPER_ISOTROPIC_7, "isotropic", "halfvector", True), (LIMITED_7, "limited", "halfvector", True)])
def test_estimate_with_errors_equals_estimator_and_standard_errors(patterns, method, tangent, inference):
    """The one-chain form gives the estimator's maps exactly and the separate standard errors to float64
    round-off (the same formulas at the estimator's own unknowns and statistics, whose operator rows are cast
    once more), over blocks of 7 pixels on the workers and in one block, with diffuse and dark-frame terms;
    the separate standard errors in blocks of 7 equal those of one block."""
    from roughtorch.uncertainty import estimate_with_errors

    S, D, view, mask = sphere(patterns, view_angle=20.0)
    est = Estimator(patterns, method, tangent=tangent)
    g = torch.Generator().manual_seed(3)
    VS = 1e-4 * (0.5 + torch.rand(S.shape, generator=g, dtype=torch.float64))
    VD = 1e-4 * (0.5 + torch.rand(D.shape, generator=g, dtype=torch.float64))
    CS, CD = 1e-5 * torch.ones(1, 3, 8, 8, dtype=torch.float64), 4e-5 * torch.ones(1, 3, 8, 8, dtype=torch.float64)
    ref = standard_errors(est, S, D, view, VS, VD, CS, CD)
    base = est(S, D, view, mask)
    ok = (base["reason"][0, 0] == 0) & (mask[0, 0] > 0)
    assert int(ok.sum()) >= 20
    for blocks in (7, 0):  # 10 blocks of at most 7 pixels; one block
        est.block_pixels = blocks
        with torch.inference_mode(inference):
            maps, se = estimate_with_errors(est, S, D, view, VS, VD, CS, CD, mask)
            same = est(S, D, view, mask)  # the estimator's own blocks of the same length
            apart = standard_errors(est, S, D, view, VS, VD, CS, CD)  # its blocks on the workers too
        assert sorted(maps) == sorted(base) and all(torch.equal(maps[k], same[k]) for k in base), blocks
        assert tuple(se) == tuple(ref)
        for k in se:
            assert se[k].shape == (1, 1, 8, 8) and torch.isfinite(se[k]).all()
            assert torch.allclose(se[k][0, 0][ok], ref[k][0, 0][ok], rtol=1e-9, atol=1e-15), (k, blocks)
            # every pixel (projection: forward AD on two workers at once had failed or given wrong tangents)
            assert torch.allclose(apart[k], ref[k], rtol=1e-9, atol=1e-12), (k, blocks)


def test_estimate_with_errors_mixed_sources_and_given_covariance():
    """Correlated responses: with ``mixing`` and with the unknowns' covariance entries given, as
    :func:`standard_errors` (float64 round-off)."""
    from roughtorch.uncertainty import covariance_operators, estimate_with_errors

    S, D, view, mask = sphere(SH_9)
    est = Estimator(SH_9)
    g = torch.Generator().manual_seed(4)
    W = torch.eye(9, dtype=torch.float64) + 0.2 * torch.rand(9, 9, generator=g, dtype=torch.float64)
    VS = 1e-4 * (0.5 + torch.rand(S.shape, generator=g, dtype=torch.float64))
    ok = (est(S, None, view, mask)["reason"][0, 0] == 0) & (mask[0, 0] > 0)
    ref = standard_errors(est, S, None, view, VS, mixing=W)
    _, se = estimate_with_errors(est, S, None, view, VS, mixing=W)
    ops = covariance_operators(est, 3, W, diffuse=False)
    cov = torch.einsum("el,bln->ben", ops["specular"], VS.reshape(1, 27, 64)).reshape(1, -1, 8, 8)
    ref_c = standard_errors(est, S, None, view, None, covariance=(cov, None))
    _, se_c = estimate_with_errors(est, S, None, view, None, covariance=(cov, None))
    for k in ref:
        assert torch.allclose(se[k][0, 0][ok], ref[k][0, 0][ok], rtol=1e-9, atol=1e-15), k
        assert torch.allclose(se_c[k][0, 0][ok], ref_c[k][0, 0][ok], rtol=1e-9, atol=1e-15), k
        assert torch.allclose(ref_c[k][0, 0][ok], ref[k][0, 0][ok], rtol=1e-9, atol=1e-15), k
