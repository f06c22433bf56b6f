"""Noise model -> response covariance (:mod:`roughtorch.uncertainty.variances`): parsing of the noise block,
the image, HDR, pair and polarizer-series variances, the exact ``A+ Sigma A+^T`` and capture-level variances.

Tolerances and why:

* ``A+ Sigma A+^T`` (diagonal plus the dark frame's rank-one term) against a dense per-pixel product in
  float64: 1e-12 relative (pure linear algebra; measured ~1e-16).
* The simulator's noise block against the empirical variance of :func:`roughtorch.sim.apply_noise`
  (200k draws): 2 % (sampling error ~0.3 %).
* Capture-level response variances (pair, per-polarization dark frames) against the formulas on the loaded
  responses: 1e-5 relative (float32 responses).
* Polarizer-series variances by Monte Carlo: as stated in the test.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from roughtorch.errors import CaptureError
from roughtorch.estimator import Estimator
from roughtorch.io.capture import parse_manifest
from roughtorch.patterns import SH_9
from roughtorch.sim import (
    CameraNoise,
    apply_noise,
)
from roughtorch.uncertainty import (
    gradient_variance,
    image_variance,
    merged_variance,
    pair_variances,
    standard_errors,
    unknowns_covariance,
)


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


def test_response_variances_dark_and_support(tmp_path):
    from roughtorch.io.capture import load_capture
    from roughtorch.io.exr import write_exr
    from roughtorch.io.responses import load_responses
    from roughtorch.uncertainty import response_variances, uncertainty_support

    from ..capture_factory import write_capture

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


def test_windowed_response_variances_are_the_cut_of_the_whole(tmp_path):
    """``response_variances(window=...)`` (uncertainty_maps' tiles) is the window of the whole capture's
    arrays, bit for bit (every step is per pixel): pairs with per-polarization dark frames, and a polarizer
    series; the dark frames are read once for all windows (one GroupVariances)."""
    from roughtorch.io.capture import load_capture
    from roughtorch.io.exr import write_exr
    from roughtorch.io.responses import load_responses
    from roughtorch.uncertainty import response_variances
    from roughtorch.uncertainty.variances import GroupVariances

    from ..capture_factory import write_capture

    rng = np.random.default_rng(2)
    for k in ("dc", "dp"):
        write_exr(tmp_path / f"{k}.exr", (0.01 + 0.01 * rng.random((3, 9, 9))).astype(np.float32), ("R", "G", "B"))
    noise = {"noise": {"shot": 1e-3, "read": 2e-3}}
    write_capture(tmp_path / "pair", SH_9, size=9, extra={**noise, "dark": {"cross": "../dc.exr",
                                                                          "parallel": "../dp.exr"}})
    write_capture(tmp_path / "series", SH_9, size=9, polarization="series", extra=noise)
    for name in ("pair", "series"):
        cap = load_capture(tmp_path / name)
        resp = load_responses(cap)
        whole = response_variances(cap, resp)
        gv = GroupVariances(cap, 3)
        for box in ((0, 3, 0, 4), (3, 9, 4, 9), (2, 5, 1, 8)):
            part = response_variances(cap, resp, window=box, groups=gv)
            r0, r1, c0, c1 = box
            for f in ("specular", "diffuse", "specular_diffuse", "common_specular", "common_diffuse"):
                a, b = getattr(whole, f), getattr(part, f)
                assert (a is None) == (b is None), (name, f)
                if a is not None:
                    np.testing.assert_array_equal(a[..., r0:r1, c0:c1], b, err_msg=f"{name} {f} {box}")
            assert part.notes == whole.notes
        if name == "pair":
            assert len(gv._darks) == 2 and whole.common_specular is not None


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
