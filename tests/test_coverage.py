"""Truncated lobes under a cone emitter: the simulator-built correction ("half the sample
is masked"; README, "LCD panel and reflective dome captures").

* The table against an independent brute-force quadrature: Ward lobes (roughtorch.brdf.ward) integrated on
  a midpoint grid in the polar angle about the cone axis (the cone's edge is a grid boundary, so the cut
  is exact), under the cone and over the sphere; the looked-up sigma factor matches the direct ratio to
  0.5 % and the albedo factor to 1 % (the table's own held-out check: max 0.16 % and 3 %, the latter for
  narrow lobes within 2 deg of the cone's edge).
* The end-to-end target: a near-flat sample (normals within +-10 deg), Ward alpha 0.08-0.40, 50 deg cone,
  the limited 7 conditions: >= 95 % of the object valid (53 % was masked before), median roughness error
  <= 5 % against the full-sphere ground truth, the report counts the corrected pixels.
* Out-of-range lobes are still masked; the cache round trip; a damaged table is refused.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch import coverage as cov
from roughtorch.brdf import ward
from roughtorch.errors import RoughtorchError
from roughtorch.patterns import LIMITED_7, ConeEmitter, PatternSet

GAMMA = math.radians(50.0)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    """The 50 deg table, built into a fresh cache folder, then read back from the cache."""
    import os

    old = os.environ.get("ROUGHTORCH_CACHE")
    os.environ["ROUGHTORCH_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    cov._MEMO.clear()
    try:
        t = cov.get_table(GAMMA)
        cov._MEMO.clear()
        again = cov.get_table(GAMMA)  # from the cache file; stays in memory for this module's fits
    finally:
        if old is None:
            os.environ.pop("ROUGHTORCH_CACHE")
        else:
            os.environ["ROUGHTORCH_CACHE"] = old
    yield t, again
    cov._MEMO.clear()


def test_build_and_cache(table):
    t, again = table
    assert t.info["source"] == "built" and again.info["source"] == "cache"
    np.testing.assert_array_equal(t.values, again.values)
    acc = t.info["accuracy"]
    assert acc["points"] >= 0.6 * acc["of"] and acc["k_sigma_max"] < 5e-3 and acc["k_albedo_median"] < 5e-3
    ks, ka, ok = t.values[..., 0], t.values[..., 1], t.values[..., 2] > 0.5
    assert ok.mean() > 0.4 and (ks[ok] >= 1 - 1e-6).all() and (ka[ok] >= 1 - 1e-6).all()
    assert (ka[ok] <= cov.MAX_ALBEDO_FACTOR).all()


def test_damaged_table_refused(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a table")
    with pytest.raises(RoughtorchError, match="not a roughtorch coverage table"):
        cov.load_table(bad)


def _brute_moments(alpha: float, psi: float, top: float, n_theta: int = 300, n_phi: int = 90):
    """Ward moments (normal tilted by psi/2 in xz, view z) over polar angles [0, top] about z (midpoint rule)."""
    th = (torch.arange(n_theta, dtype=torch.float64) + 0.5) * top / n_theta
    ph = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * 2 * math.pi / n_phi
    T, P = torch.meshgrid(th, ph, indexing="ij")
    w = torch.stack([torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P), torch.cos(T)], -1).reshape(-1, 3)
    dw = (torch.sin(T) * (top / n_theta) * (2 * math.pi / n_phi)).reshape(-1)
    b = psi / 2
    n = torch.tensor([math.sin(b), 0.0, math.cos(b)], dtype=torch.float64)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    t = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    N = w.shape[0]
    f = ward(w, v.expand(N, 3), n.expand(N, 3), t.expand(N, 3), alpha, alpha)
    R = f * (w @ n).clamp_min(0.0) * dw
    return R.sum(), (R[:, None] * w).sum(0), (R[:, None, None] * w[:, :, None] * w[:, None, :]).sum(0)


def test_table_against_independent_quadrature(table):
    t = table[0]
    corr = cov.TruncationCorrection(GAMMA, table=t)
    for alpha, psi in ((0.13, math.radians(17.0)), (0.27, math.radians(7.0)), (0.37, math.radians(13.0))):
        c0, c1, c2 = _brute_moments(alpha, psi, GAMMA)
        s0, s1, s2 = _brute_moments(alpha, psi, math.pi)
        sc, _ = cov.measured_coordinates(c0, c1[0], c1[1], c2[0, 0], c2[1, 1])
        ss, _ = cov.measured_coordinates(s0, s1[0], s1[1], s2[0, 0], s2[1, 1])
        assert float(ss / sc) > 1.0005  # a truncated lobe: the correction is not trivially 1
        out = corr(*(x.reshape(1) for x in (c0, c1[0], c1[1], c2[0, 0], c2[1, 1])))
        assert bool(out["in_range"][0]), (alpha, psi)
        assert float(out["k_sigma"][0]) == pytest.approx(float(ss / sc), rel=5e-3), (alpha, psi)
        assert float(out["k_albedo"][0]) == pytest.approx(float(s0 / c0), rel=1e-2), (alpha, psi)


def test_out_of_range_lobe_still_masked(table):
    """A lobe whose mean lies outside the cone is out of the table: OUTSIDE_COVERAGE, not a guess."""
    from roughtorch.cone_fit import ConeEstimator
    from roughtorch.moments import responses_from_moments
    from roughtorch.validity import Reason

    est = ConeEstimator(LIMITED_7, "limited", (0.0, 0.0, 1.0), GAMMA)
    assert est.correction is not None
    r = torch.tensor([[math.sin(1.1), 0.0, math.cos(1.1)], [0.0, 0.0, 1.0]], dtype=torch.float64)  # 63 deg, 0 deg
    s2 = 0.01
    m1 = 0.97 * r
    m2 = m1[:, :, None] * m1[:, None, :] + s2 * (torch.eye(3, dtype=torch.float64) - r[:, :, None] * r[:, None, :])
    m2 = m2 + (1 - torch.diagonal(m2, dim1=1, dim2=2).sum(1))[:, None, None] * r[:, :, None] * r[:, None, :]
    ps = PatternSet.from_specs(LIMITED_7)
    y = responses_from_moments(ps, torch.ones(2, dtype=torch.float64), m1, m2)  # (2, P)
    spec = y.T.reshape(1, 7, 1, 1, 2).float()
    view = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 1, 2)
    out = est(spec, None, view)
    reason = out["reason"][0, 0, 0]
    assert int(reason[0]) & int(Reason.OUTSIDE_COVERAGE)
    assert int(reason[1]) == 0 and float(out["mask"][0, 0, 0, 1]) == 1.0


@pytest.fixture(scope="module")
def flat_sample(table):
    """Near-flat sample under a 50 deg cone and its full-sphere ground truth (32 x 32)."""
    from roughtorch.calib.camera import OrthographicCamera
    from roughtorch.sim.reflectance import Material
    from roughtorch.sim.scenes import maps_scene
    from roughtorch.sim.simulator import simulate_capture

    S = 32
    i, j = torch.meshgrid(torch.linspace(-1, 1, S, dtype=torch.float64), torch.linspace(-1, 1, S, dtype=torch.float64),
                          indexing="ij")
    k = math.tan(math.radians(10.0)) / math.sqrt(2)  # normals within 10 deg of the view
    n = torch.stack([j * k, -i * k, torch.ones_like(i)], 0)[None]
    n = n / torch.linalg.vector_norm(n, dim=1, keepdim=True)
    tan = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, S, S)
    scene = maps_scene(n, tan, OrthographicCamera(S, S))
    alpha = (0.08 + 0.32 * (j + 1) / 2)[None, None]
    mat = Material("ward", {"alpha_u": alpha, "alpha_v": alpha}, diffuse_albedo=(0.5, 0.4, 0.3),
                   specular_albedo=(0.3, 0.3, 0.3))
    res = simulate_capture(scene, mat, LIMITED_7, emitter=ConeEmitter((0, 0, 1), GAMMA))
    full = simulate_capture(scene, mat, LIMITED_7)
    return scene, res, full.ground_truth(), alpha[0, 0].numpy()


def test_flat_sample_target(flat_sample, table, tmp_path):
    from roughtorch.pipeline import fit_capture
    from roughtorch.sim.capture_writer import write_capture

    scene, res, gt, alpha = flat_sample
    write_capture(res, tmp_path / "cap", ground_truth=False)
    fit = fit_capture(tmp_path / "cap")  # the module's table is in memory (no build in the user's cache)
    assert fit.report["coverage_correction"]["table"]["source"] == "cache"
    obj = scene.mask[0, 0].numpy()
    valid = (fit.maps["mask"][0] > 0.5) & obj
    assert valid.sum() >= 0.95 * obj.sum()
    su = gt["roughness"][0, 0].numpy()
    err = np.abs(fit.maps["roughness"][0] - su) / su
    assert np.median(err[valid & (alpha <= 0.4)]) <= 0.05
    assert np.median(err[valid & (alpha >= 0.3)]) <= 0.05  # the most truncated lobes
    rep = fit.report["coverage_correction"]
    # masked only where truncation saturates the measured sigma (alpha ~ 0.4 at the most tilted normals)
    assert rep["applied"] and rep["pixels_out_of_table_range"] <= 0.02 * obj.sum()
    assert rep["pixels_corrected"] >= 0.4 * obj.sum()  # the estimator's rule masked about half of them
    assert fit.report["valid_fraction"] >= 0.95
    gsa = gt["specular_albedo"][0, 0].numpy()
    assert np.median(np.abs(fit.maps["specular_albedo"][0] / gsa - 1)[valid]) < 0.01
    assert all(np.isfinite(m).all() for m in fit.maps.values())


def test_correction_not_applicable_keeps_the_rule():
    """A 90 deg dome, a tilted cone axis or a non-limited method: no table; the core's rule masks."""
    from roughtorch.cone_fit import ConeEstimator
    from roughtorch.patterns import SH_9

    for pats, method, axis, half, why in ((LIMITED_7, "limited", (0.0, 0.0, 1.0), math.radians(90.0), "89 deg"),
                                          (LIMITED_7, "limited", (0.3, 0.0, 1.0), GAMMA, "not the stage z axis"),
                                          (SH_9, "full", (0.0, 0.0, 1.0), GAMMA, None)):
        est = ConeEstimator(pats, method, axis, half)
        assert est.correction is None and est.moment_op is None
        assert est.core.coverage_axis is not None and est.core.coverage_half_angle == pytest.approx(half)
        if why is None:
            assert est.correction_why is None
        else:
            assert why in est.correction_why
