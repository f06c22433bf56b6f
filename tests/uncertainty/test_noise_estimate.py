"""roughtorch.uncertainty.noise_estimate: the noise model from repeated frames (photon transfer curve).

Frames are drawn from the spec's model ``Var(x) = shot * x + read**2`` with known terms; the estimate must
recover them within its statistical precision: with ``n`` pixels per bin the robust (MAD) variance of a bin
has a relative standard error of about ``sqrt(2 / (0.37 n))`` (the MAD's 37 % efficiency), and the line
through 32 bins averages that down; the tolerances below are 3-4 times the resulting spread of each test.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from roughtorch.cli import main
from roughtorch.io import read_image, write_exr
from roughtorch.patterns import SH_9
from roughtorch.pipeline import fit
from roughtorch.uncertainty.noise_estimate import fit_noise_model, photon_transfer

from ..capture_factory import write_capture


def _frames(rng, x, shot, read):
    sd = np.sqrt(shot * x + read ** 2)
    return x + rng.standard_normal(x.shape) * sd, x + rng.standard_normal(x.shape) * sd


@pytest.mark.parametrize("shot,read", [(2e-4, 3e-3), (1e-5, 1e-3), (5e-4, 0.0)])
def test_recovers_the_model(shot, read):
    """Shot-dominated, read-dominated and read-free; 0.5 % of the pixels dead in one frame (ignored by the
    robust variance).  262k pixels: ~8200 per bin, ~3 % per bin."""
    rng = np.random.default_rng(7)
    x = np.tile(np.geomspace(1e-3, 0.9, 512), (512, 1))
    a, b = _frames(rng, x, shot, read)
    dead = rng.random(x.shape) < 0.005
    a[dead] = 0.0
    s, r, res = fit_noise_model(*photon_transfer([(a, b, np.ones(x.shape, bool))]))
    assert s == pytest.approx(shot, rel=0.05, abs=2e-7)
    assert r == pytest.approx(read, rel=0.05, abs=3e-4)
    assert res < 0.1  # the binned curve lies on the fitted line


def test_terms_stay_non_negative():
    m = np.linspace(0.1, 1.0, 8)
    s, r, _ = fit_noise_model(m, 1e-3 * m - 1e-5, np.full(8, 100))  # a negative intercept is refitted as 0
    assert r == 0.0 and s > 0
    s, r, _ = fit_noise_model(m, np.full(8, 4e-6) - 1e-7 * m, np.full(8, 100))  # a falling curve: read only
    assert s == 0.0 and r == pytest.approx(2e-3, rel=0.05)
    with pytest.raises(ValueError, match="at least 2 bins"):
        fit_noise_model(m[:1], m[:1], np.ones(1))


def _repeated_capture(root, shot, read, seed=0):
    """The factory's SH capture with every image stored twice, each with its own noise draw (an ambient
    offset keeps the background positive)."""
    write_capture(root, SH_9, size=48, anisotropic=True)
    m = json.loads((root / "capture.json").read_text())
    rng = np.random.default_rng(seed)
    images = []
    for e in m["images"]:
        x = read_image(root / e["file"]).data.astype(np.float64) + 0.02
        for k, frame in enumerate(_frames(rng, x, shot, read)):
            name = e["file"].replace(".exr", f"_r{k}.exr")
            write_exr(root / name, frame.astype(np.float32), ("R", "G", "B"))
            images.append({**e, "file": name})
    m["images"] = images
    (root / "capture.json").write_text(json.dumps(m))


def test_fit_estimates_and_uses_the_model(tmp_path):
    """A capture without ``noise`` and with repeated frames: ``estimate_noise`` writes uncertainty.exr from
    the estimate, which is within a few per cent of the true model (4 pairs x 3 channels x 48²: ~860 pixels
    per bin), and whose standard errors are those of the true model within the same precision."""
    shot, read = 2e-4, 4e-3
    _repeated_capture(tmp_path / "cap", shot, read)
    res = fit(tmp_path / "cap", tmp_path / "out", estimate_noise=True)
    unc = res.report["uncertainty"]
    assert unc["written"] and unc["noise_source"] == "estimated from repeated frames"
    est = unc["noise_estimate"]
    assert est["shot"] == pytest.approx(shot, rel=0.15) and est["read"] == pytest.approx(read, rel=0.15)
    assert len(est["pairs"]) == 4 and est["pixels"] > 20000
    assert (tmp_path / "out" / "uncertainty.exr").is_file()
    m = json.loads((tmp_path / "cap" / "capture.json").read_text())  # the same capture with the true model
    m["noise"] = {"shot": shot, "read": read}
    (tmp_path / "cap" / "capture.json").write_text(json.dumps(m))
    given = fit(tmp_path / "cap", tmp_path / "given", estimate_noise=True)
    assert given.report["uncertainty"]["noise_source"] == "capture.json"  # a given model is kept, the estimate reported
    names = res.channels["uncertainty"]
    a = read_image(tmp_path / "out" / "uncertainty.exr", channels=names).data
    b = read_image(tmp_path / "given" / "uncertainty.exr", channels=names).data
    valid = (b > 0) & np.isfinite(b)
    assert np.median(a[valid] / b[valid]) == pytest.approx(1.0, rel=0.03)  # measured 0.995-1.007 per channel


def test_no_repeated_frames_is_one_line(tmp_path, capsys):
    write_capture(tmp_path / "cap", SH_9, size=16)
    rc = main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet", "--estimate-noise"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "images" in err[0] and "repeated frames" in err[0]
    assert not (tmp_path / "out").exists()
