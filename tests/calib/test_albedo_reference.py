"""Absolute albedo from a reference patch (capture.json ``reference``, roughtorch.calib.albedo).

A simulated sphere (noiseless, continuous emitter, 9 SH conditions as cross/parallel pairs) carries a grey
patch of known diffuse albedo 0.18; every image is then scaled by an exposure the capture does not state
(0.37).  Without the reference the fitted albedos are 0.37x the truth; with it they equal the truth.
Tolerance 1e-5 relative: the noiseless fit reproduces the simulator's exact moments to float32 rounding
(measured: 2.2e-7 diffuse, 4.0e-7 specular, largest over the sphere), and the patch mean adds only its own
float32 rounding.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from roughtorch.calib.albedo import apply_albedo_scale, reference_scale
from roughtorch.cli import main
from roughtorch.errors import CaptureError
from roughtorch.io import read_exr, write_exr
from roughtorch.patterns import SH_9, ContinuousEmitter
from roughtorch.pipeline import fit_capture
from roughtorch.sim import Material, simulate_capture, sphere_scene
from roughtorch.sim.capture_writer import write_capture

SIZE = 24
PATCH = (9, 6, 15, 10)  # u0, v0, u1, v1: on the sphere, facing the camera
GREY = 0.18
EXPOSURE = 0.37  # unknown to the capture


def _albedo_map() -> torch.Tensor:
    y = torch.linspace(1, -1, SIZE, dtype=torch.float64)[:, None].expand(SIZE, SIZE)
    diffuse = torch.stack([0.45 + 0.2 * y, 0.35 + 0.0 * y, 0.3 - 0.15 * y])[None].clone()
    u0, v0, u1, v1 = PATCH
    diffuse[..., v0:v1, u0:u1] = GREY
    return diffuse


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("albedo")
    scene = sphere_scene(SIZE, min_cos_view=0.2)
    material = Material(brdf="ward", params={"alpha_u": 0.15, "alpha_v": 0.15}, diffuse_albedo=_albedo_map(),
                        specular_albedo=(0.3, 0.25, 0.2))
    sim = simulate_capture(scene, material, SH_9, "cross_parallel", ContinuousEmitter())
    cap = root / "cap"
    write_capture(sim, cap)
    manifest = json.loads((cap / "capture.json").read_text())
    for entry in manifest["images"]:  # an exposure the capture does not know about
        f = cap / entry["file"]
        im = read_exr(f)
        write_exr(f, im.data * np.float32(EXPOSURE), im.channels)
    gt = {k: v[0].numpy() for k, v in sim.ground_truth().items()}
    return root, cap, manifest, gt


def _with_reference(root: Path, cap: Path, manifest: dict, reference, name: str) -> Path:
    m = dict(manifest)
    if reference is not None:
        m["reference"] = reference
    p = root / f"{name}.json"
    p.write_text(json.dumps(m))
    (cap / f"{name}.json").write_text(json.dumps(m))
    return cap / f"{name}.json"


def test_reference_patch_gives_absolute_albedo(simulated):
    root, cap, manifest, gt = simulated
    plain = fit_capture(_with_reference(root, cap, manifest, None, "plain"))
    valid = (plain.maps["mask"][0] > 0.5) & (gt["mask"][0] > 0.5)
    assert valid.sum() > 200
    ratio = plain.maps["diffuse_albedo"][:, valid] / gt["diffuse_albedo"][:, valid]
    np.testing.assert_allclose(ratio, EXPOSURE, rtol=1e-4)  # uncalibrated: off by the unknown exposure
    assert plain.report["albedo_calibration"] is None

    ref = {"region": list(PATCH), "albedo": [GREY, GREY, GREY]}
    res = fit_capture(_with_reference(root, cap, manifest, ref, "ref"))
    assert np.array_equal(res.maps["mask"], plain.maps["mask"])
    for k in ("diffuse_albedo", "specular_albedo"):
        np.testing.assert_allclose(res.maps[k][:, valid], gt[k][:, valid], rtol=1e-5)
    for k in ("diffuse_normal", "specular_normal", "roughness", "reflection"):
        assert np.array_equal(res.maps[k], plain.maps[k])  # only the albedos change
    cal = res.report["albedo_calibration"]
    np.testing.assert_allclose(cal["scale"], 1 / EXPOSURE, rtol=1e-5)
    np.testing.assert_allclose(cal["measured_diffuse_albedo"], GREY * EXPOSURE, rtol=1e-5)
    u0, v0, u1, v1 = PATCH
    assert cal["pixels"] == int(valid[v0:v1, u0:u1].sum()) == (u1 - u0) * (v1 - v0)
    assert cal["region"] == list(PATCH) and cal["albedo"] == [GREY] * 3
    assert max(cal["patch_relative_std"]) < 1e-5
    med = res.report["statistics"]["diffuse_albedo"]["G"]["median"]  # statistics are of the calibrated maps
    assert math.isclose(med, float(np.median(gt["diffuse_albedo"][1][valid])), rel_tol=1e-5)


def test_reference_per_channel(simulated):
    """A patch whose true reflectance differs per channel: each channel is scaled on its own."""
    root, cap, manifest, gt = simulated
    u0, v0, u1, v1 = 6, 14, 10, 17  # a coloured part of the sphere: truth from the simulator's albedo map
    truth = _albedo_map()[0, :, v0:v1, u0:u1].mean(dim=(1, 2)).numpy()
    ref = {"region": [u0, v0, u1, v1], "albedo": truth.tolist()}
    res = fit_capture(_with_reference(root, cap, manifest, ref, "colour"))
    valid = (res.maps["mask"][0] > 0.5) & (gt["mask"][0] > 0.5)
    np.testing.assert_allclose(res.maps["diffuse_albedo"][:, valid], gt["diffuse_albedo"][:, valid], rtol=1e-5)


def test_reference_scale_function():
    da = np.ones((3, 4, 5), np.float32) * np.array([0.2, 0.4, 0.5], np.float32)[:, None, None]
    valid = np.ones((4, 5), bool)
    valid[0, 0] = False
    da[:, 0, 0] = 100.0  # a masked pixel does not enter the mean
    scale, sec = reference_scale(da, valid, (0, 0, 2, 2), (0.1, 0.1, 0.1))
    np.testing.assert_allclose(scale, [0.5, 0.25, 0.2], rtol=1e-6)
    assert sec["pixels"] == 3
    maps = {"diffuse_albedo": da.copy(), "specular_albedo": da.copy(), "roughness": da.copy()}
    apply_albedo_scale(maps, scale)
    np.testing.assert_allclose(maps["diffuse_albedo"][:, 1, 1], [0.1, 0.1, 0.1], rtol=1e-6)
    assert maps["diffuse_albedo"].dtype == np.float32 and np.array_equal(maps["roughness"], da)
    with pytest.raises(CaptureError, match="reference.region: no valid fitted pixel"):
        reference_scale(da, np.zeros((4, 5), bool), (0, 0, 2, 2), (0.1, 0.1, 0.1), file="c.json")
    with pytest.raises(CaptureError, match="expected positive values"):
        reference_scale(np.zeros_like(da), valid, (0, 0, 2, 2), (0.1, 0.1, 0.1))


@pytest.mark.parametrize("reference, match", [
    ({"region": [0, 0, 4], "albedo": [0.2, 0.2, 0.2]}, r"reference\.region: expected \[u0, v0, u1, v1\]"),
    ({"region": [0, 0, 4, 4.5], "albedo": [0.2, 0.2, 0.2]}, r"reference\.region\[3\]: expected a non-negative integer"),
    ({"region": [5, 0, 5, 4], "albedo": [0.2, 0.2, 0.2]}, r"reference\.region: expected u0 < u1 and v0 < v1"),
    ({"region": [0, 0, 99, 4], "albedo": [0.2, 0.2, 0.2]}, r"reference\.region: patch \[0, 0, 99, 4\] extends beyond"),
    ({"region": [0, 0, 4, 4], "albedo": [0.2, 0, 0.2]}, r"reference\.albedo\[1\]: expected a reflectance in \(0, 1\]"),
    ({"region": [0, 0, 4, 4], "albedo": [0.2, 1.5, 0.2]}, r"reference\.albedo\[1\]: expected a reflectance"),
    ({"region": [0, 0, 4, 4]}, r"reference\.albedo: missing required field"),
    ({"region": [0, 0, 4, 4], "albedo": [0.2, 0.2, 0.2], "grey": 1}, r"reference: Additional properties"),
    ("patch", r"reference: expected an object"),
])
def test_reference_bad_input_cli(simulated, reference, match, capsys):
    root, cap, manifest, _ = simulated
    p = _with_reference(root, cap, manifest, reference, "bad")
    out = root / "out_bad"
    assert main(["fit", str(p), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0]
    import re

    assert re.search(match, err[0]), err[0]
    assert not out.exists()


def test_reference_patch_outside_the_object(simulated, capsys):
    root, cap, manifest, _ = simulated
    p = _with_reference(root, cap, manifest, {"region": [0, 0, 2, 2], "albedo": [0.5, 0.5, 0.5]}, "corner")
    out = root / "out_corner"
    assert main(["fit", str(p), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reference.region: no valid fitted pixel in the reference patch [0, 0, 2, 2]" in err[0]
    assert not out.exists() and not [q for q in root.iterdir() if q.name.startswith(".out_corner")]


def test_reference_needs_polarization(tmp_path, capsys):
    from ..capture_factory import write_capture as write_factory_capture

    write_factory_capture(tmp_path / "cap", SH_9, size=10, polarization="none")
    m = json.loads((tmp_path / "cap" / "capture.json").read_text())
    m["reference"] = {"region": [3, 3, 6, 6], "albedo": [0.5, 0.5, 0.5]}
    (tmp_path / "cap" / "capture.json").write_text(json.dumps(m))
    with pytest.raises(CaptureError, match="reference: the albedo reference patch needs a diffuse albedo"):
        fit_capture(tmp_path / "cap")
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "unpolarized" in capsys.readouterr().err
