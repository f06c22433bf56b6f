"""Capture-level uncertainty (:mod:`roughtorch.uncertainty.maps`): ``roughtorch fit`` writes
``uncertainty.exr``, the report's medians, the mapping's noise flag."""
from __future__ import annotations

import json

import numpy as np
import pytest

from roughtorch.io import read_exr
from roughtorch.uncertainty import (
    UNCERTAINTY_CHANNELS,
)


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


def test_monte_carlo_spread_per_draw_predictions():
    """``per_draw=True`` hands out every draw's prediction, ``(seeds, H, W)``, whose RMS is the default summary
    (the same draws: the generator is seeded alike)."""
    import torch

    from roughtorch.sim import CameraNoise
    from roughtorch.uncertainty import monte_carlo_spread
    from roughtorch.uncertainty.examples import example_lobe

    est, spec, view = example_lobe()
    par, cross = spec.float() + 0.1, torch.full((1, 9, 3, 2, 2), 0.1)
    args = (est, par, cross, view.float(), torch.ones(1, 1, 2, 2), CameraNoise(bits=None), 5)
    rms, emp, valid = monte_carlo_spread(*args, torch.Generator().manual_seed(3))
    draws, emp2, valid2 = monte_carlo_spread(*args, torch.Generator().manual_seed(3), per_draw=True)
    assert sorted(draws) == sorted(rms) and torch.equal(valid, valid2)
    for k in rms:
        assert draws[k].shape == (5, 2, 2) and torch.equal(emp[k], emp2[k])
        torch.testing.assert_close(draws[k].pow(2).mean(0).sqrt(), rms[k], rtol=0, atol=0)


def test_uncertainty_maps_tiles_on_workers_match_one_tile(tmp_path):
    """The tiles run on the worker pool (two threads) in any order; each pixel's errors are those of one
    whole-image tile on one thread, to float32 round-off (the workers' ops run single-threaded, the
    one-tile reductions need not)."""
    import torch

    from roughtorch.cli import main
    from roughtorch.io.capture import load_capture
    from roughtorch.io.responses import load_responses
    from roughtorch.pipeline import build_estimator
    from roughtorch.uncertainty import uncertainty_maps

    assert main(["simulate", "--size", "13", "--alpha", "0.25,0.15", "--noise", "100000,300000,5,16",
                 "--out", str(tmp_path / "cap")]) == 0
    cap = load_capture(tmp_path / "cap")
    resp = load_responses(cap)
    est = build_estimator(cap, "full")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        ref, names, notes = uncertainty_maps(cap, resp, est, tile=64)
        torch.set_num_threads(2)
        got, names2, notes2 = uncertainty_maps(cap, resp, est, tile=5)  # 9 tiles of 5², 5x3, 3x5, 3²
    finally:
        torch.set_num_threads(threads)
    assert names2 == names and notes2 == notes and got.shape == ref.shape == (len(names), 13, 13)
    inside = resp.mask if resp.mask is not None else np.ones((13, 13), bool)
    assert (ref[:, inside] > 0).any() and np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-12)


def test_fit_tiles_compute_the_errors_with_the_maps(tmp_path):
    """``fit`` computes the standard errors in the maps' own tiles (one chain, ``estimate_with_errors``): the
    same ``uncertainty`` map as :func:`uncertainty_maps` after the fit on the valid pixels, 0 outside the mask;
    with ``--tile 5`` too.  2e-4 relative: float32 round-off of the unknowns (the estimator's fused operator
    against the standard errors' own), amplified by the tangent's division by the eigenvalue split (4e-5 at
    most on the 512² bench sphere)."""
    from roughtorch.cli import main
    from roughtorch.io.capture import load_capture
    from roughtorch.io.responses import load_responses
    from roughtorch.pipeline import build_estimator, fit_capture
    from roughtorch.uncertainty import TileVariances, uncertainty_maps

    assert main(["simulate", "--size", "13", "--alpha", "0.3,0.15", "--noise", "100000,300000,5,16",
                 "--out", str(tmp_path / "cap")]) == 0
    cap = load_capture(tmp_path / "cap")
    est = build_estimator(cap, "full")
    assert TileVariances.supports(cap, est)
    ref, names, notes = uncertainty_maps(cap, load_responses(cap), est)
    for tile in (256, 5):
        res = fit_capture(cap, tile=tile, quiet=True)
        unc = res.maps["uncertainty"]
        valid = (res.maps["mask"][0] > 0.5) & (res.maps["reason"][0] == 0)
        assert unc.shape == ref.shape and valid.sum() >= 30
        assert res.report["uncertainty"]["channels"] == list(names) and res.report["uncertainty"]["notes"] == notes
        np.testing.assert_allclose(unc[:, valid], ref[:, valid], rtol=2e-4, atol=1e-9)
        assert (unc[:, res.maps["mask"][0] < 0.5] == 0).all() and np.isfinite(unc).all()
        assert res.report["uncertainty"]["computed_with_maps"] is True
    # the maps kept in spill files (large captures): the same uncertainty.exr as in memory
    from roughtorch.pipeline import fit

    fit(tmp_path / "cap", tmp_path / "mem", spill=False, quiet=True)
    fit(tmp_path / "cap", tmp_path / "spill", spill=True, quiet=True)
    a = read_exr(tmp_path / "mem" / "uncertainty.exr", channels=list(names)).data
    b = read_exr(tmp_path / "spill" / "uncertainty.exr", channels=list(names)).data
    assert np.array_equal(a, b) and (a > 0).any()
