"""Render-and-compare: fitted maps (estimator + mapping, with the model's specular scale) rendered by
roughtorch.render reproduce renderings of the true material, and the reconstruction loss is 0 at the truth.

Ground truth: simulated spheres (``roughtorch.sim``, continuous emitter, 9 SH, views up to 45 deg) of known
Ward / Beckmann / GGX materials (anisotropic, coloured diffuse and specular).  The "independent renderings
of the true material" are roughtorch.render applied to the *true* maps (true normal, tangent, parameters and
``rho_s``), so a mismatch measures the fit and the mapping, not the renderer; the capture images are the
simulator's own noise-free responses (its own quadrature), re-rendered from the fitted maps under the same
SH patterns.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch import mapping as M
from roughtorch import render as R
from roughtorch.estimator import Estimator
from roughtorch.loss import ReconstructionLoss, relative_error
from roughtorch.patterns import SH_9, PatternSet, real_sh
from roughtorch.sim import Material, simulate_capture, sphere_scene

RHO_S = (0.8, 0.7, 0.6)
RHO_D = (0.5, 0.4, 0.3)
ALPHA = (0.25, 0.12)
LIGHTS = R.directional_lights([[0.4, 0.3, 1.0], [-0.5, 0.2, 1.0], [0.1, -0.6, 1.0]], [[3.0, 3.0, 3.0]] * 3)
SH_ENV = torch.tensor([[1.0, 0.3, 0.5, -0.2, 0.1, 0.05, 0.2, -0.1, 0.15]] * 3, dtype=torch.float64)


def _scene(size=24):
    return sphere_scene(size, min_cos_view=math.cos(math.radians(45.0)))


def _truth_maps(scene, model):
    """The true material as renderer inputs (``brdf_<model>``: parameters then ``rho_s`` per channel)."""
    H, W = scene.mask.shape[-2:]
    ones = torch.ones(1, 1, H, W, dtype=torch.float64)
    params = torch.cat([ones * ALPHA[0], ones * ALPHA[1], torch.tensor(RHO_S, dtype=torch.float64).reshape(1, 3, 1, 1) * ones], 1)
    return {"diffuse_albedo": torch.tensor(RHO_D, dtype=torch.float64).reshape(1, 3, 1, 1) * ones,
            "diffuse_normal": scene.normal.to(torch.float64), "specular_normal": scene.normal.to(torch.float64),
            "tangent": scene.tangent.to(torch.float64), f"brdf_{model}": params}


def _fit(model):
    """Simulate, estimate (full method, float64) and map; returns the scene, simulation and mapped maps."""
    scene = _scene()
    mat = Material(model, {"alpha_u": ALPHA[0], "alpha_v": ALPHA[1]}, diffuse_albedo=RHO_D, specular_albedo=RHO_S)
    sim = simulate_capture(scene, mat, SH_9, dtype=torch.float64)
    est = Estimator(PatternSet.from_specs(SH_9), "full").double()
    maps = est(sim.specular.double(), sim.diffuse.double(), scene.view.double())
    out = M.apply_mapping(maps, scene.view.double(), model, M.get_table(model))
    return scene, sim, out


@pytest.fixture(scope="module", params=["ward", "beckmann", "ggx"])
def fitted(request):
    return (request.param, *_fit(request.param))


def _mask(scene, out):
    return ((scene.mask > 0) & (out["mapping_mask"] > 0)).to(torch.float64)


def test_fitted_scale_is_the_models_rho_s(fitted):
    """brdf_<model> carries rho_s per channel = M0 / a: within 1 % of the true 0.8/0.7/0.6 (median over the
    sphere; measured 0.37 % Ward, 0.05 % Beckmann, 0.18 % GGX), whereas for Ward specular_albedo (M0) is
    well below it (a ~ 0.9: what the renderer used before; Beckmann/GGX with Smith masking have a closer
    to 1 at these roughnesses)."""
    model, scene, _, out = fitted
    m = _mask(scene, out)[0, 0] > 0
    assert int(m.sum()) > 100
    scale = out[f"brdf_{model}"][0, 2:]
    for c in range(3):
        med = float(scale[c][m].median())
        assert abs(med / RHO_S[c] - 1) < 0.01, (model, c, med)
    if model == "ward":
        assert float((out["specular_albedo"][0, 0][m] / RHO_S[0]).median()) < 0.95


def test_render_fitted_maps_matches_true_material(fitted):
    """Directional lights and an SH environment: renders of the fitted maps (render_inputs) within 1 % and
    0.4 % of renders of the true material over the mask (README: 0.5 % and 0.2 %; measured 0.27-0.46 % lights,
    0.04-0.16 % SH: bounds at ~2x the documented figure).  The
    fallback (specular_albedo as the scale) is reported, and for Ward 10 % off (11 % when first measured)."""
    model, scene, _, out = fitted
    truth = _truth_maps(scene, model)
    fit = R.render_inputs(out, model, dtype=torch.float64)
    assert R.specular_scale_from_maps(fit, model)[1] == "model"
    view = scene.view.double()
    m = _mask(scene, out)
    for render, bound in ((lambda mp: R.render_lights(mp, view, LIGHTS, model), 0.01),
                          (lambda mp: R.render_sh(mp, view, SH_ENV, model), 0.004)):
        ref = render(truth)
        err = float(relative_error(render(fit), ref, m))
        assert err < bound, (model, err)
    old = {k: v for k, v in fit.items() if k != f"brdf_{model}"}
    old[f"brdf_{model}"] = fit[f"brdf_{model}"][:, :2]  # parameters only: falls back to specular_albedo
    assert "fallback" in R.specular_scale_from_maps(old, model)[1]
    err_old = float(relative_error(R.render_lights(old, view, LIGHTS, model), R.render_lights(truth, view, LIGHTS, model), m))
    if model == "ward":
        assert err_old > 0.05, err_old


def _pattern_sh(patterns: PatternSet) -> torch.Tensor:
    """SH coefficients ``(P, 9)`` of the (degree <= 2) patterns: Gauss-Legendre x uniform quadrature on the
    sphere, exact for polynomials of degree <= 15 (the products here have degree <= 4)."""
    x, wx = np.polynomial.legendre.leggauss(8)
    ph = (np.arange(16) + 0.5) * 2 * math.pi / 16
    ct, p = np.meshgrid(x, ph, indexing="ij")
    st = np.sqrt(1 - ct ** 2)
    w = torch.as_tensor(np.stack([st * np.cos(p), st * np.sin(p), ct], -1).reshape(-1, 3))
    wt = torch.as_tensor((wx[:, None] * np.full(16, 2 * math.pi / 16)[None]).reshape(-1))
    vals = patterns(w)  # (P, N) or (N, P)
    vals = vals if vals.shape[0] == len(patterns) else vals.T
    return (vals * wt) @ real_sh(w)


def test_rerendered_capture_images_within_1_percent(fitted):
    """The capture's own images (the simulator's noise-free specular and diffuse responses under each of the
    9 SH patterns) re-rendered from the fitted maps: within 0.5 % per image over the mask (measured <= 0.18 %;
    the library side of ``validate --capture``, :func:`roughtorch.render.render_conditions`, gives the same)."""
    model, scene, sim, out = fitted
    ps = PatternSet.from_specs(SH_9)
    coeffs = _pattern_sh(ps)
    fit = R.render_inputs(out, model, dtype=torch.float64)
    view = scene.view.double()
    m = _mask(scene, out)
    torch.testing.assert_close(R.pattern_sh_coefficients(ps), coeffs)
    spec, diff = R.render_conditions(fit, view, ps, model)
    k0 = 4  # one condition checked against render_sh with the pattern as an SH environment directly
    torch.testing.assert_close(spec[:, k0] + diff[:, k0], R.render_sh(fit, view, coeffs[k0].reshape(1, 9).expand(3, 9), model))
    for k in range(len(ps)):
        photo = (sim.specular[:, k] + sim.diffuse[:, k]).double()
        err = float(relative_error(spec[:, k] + diff[:, k], photo, m))
        assert err < 0.005, (model, ps.names[k], err)
        assert float(relative_error(spec[:, k], sim.specular[:, k].double(), m)) < 0.006


def test_reconstruction_loss_zero_at_truth_and_alpha_scan():
    """ReconstructionLoss between renders from the true parameters and the noise-free renders of the true
    material is 0 to float precision; over a 1-D scan of alpha_u (rho_s, alpha_v fixed) its minimum is at
    the true alpha."""
    model = "ward"
    scene = _scene(16)
    truth = _truth_maps(scene, model)
    view = scene.view.double()
    photo = R.render_lights(truth, view, LIGHTS, model)
    m = (scene.mask > 0).to(torch.float64)
    loss = ReconstructionLoss("l2")
    again = R.render_lights(R.render_inputs(truth, model, dtype=torch.float64), view, LIGHTS, model)
    assert float(loss(again, photo, m)) <= 1e-28
    scan = np.linspace(0.15, 0.35, 21)
    vals = []
    for a in scan:
        mp = dict(truth)
        mp[f"brdf_{model}"] = truth[f"brdf_{model}"].clone()
        mp[f"brdf_{model}"][:, 0] = a
        vals.append(float(loss(R.render_lights(mp, view, LIGHTS, model), photo, m)))
    assert abs(scan[int(np.argmin(vals))] - ALPHA[0]) < 1e-9
    assert min(vals[:10]) > 0 and min(vals[11:]) > 0


def test_fit_writes_rho_s_and_render_uses_it(tmp_path, capsys):
    """``fit --model ward`` writes rho_s.R/G/B in brdf_ward.exr (within 2 % of the truth, median over the
    confident pixels of a 16 x 16 continuous sphere) and ``render`` / ``validate`` say the model's scale was
    used; without the scale channels they say they fell back to specular_albedo."""
    import json

    from roughtorch.cli import main
    from roughtorch.io.exr import read_exr, write_exr
    from roughtorch.sim.capture_writer import write_capture as write_sim

    scene = sphere_scene(16)
    mat = Material("ward", {"alpha_u": ALPHA[0], "alpha_v": ALPHA[1]}, diffuse_albedo=RHO_D, specular_albedo=RHO_S)
    write_sim(simulate_capture(scene, mat, SH_9), tmp_path / "cap", ground_truth=False)
    out = tmp_path / "out"
    assert main(["fit", str(tmp_path / "cap"), "--out", str(out), "--quiet", "--model", "ward", "--no-previews"]) == 0
    chans = M.brdf_channels("ward", ("R", "G", "B"))
    im = read_exr(out / "brdf_ward.exr", channels=chans)
    mask = read_exr(out / "mapping_mask.exr", channels=("Y",)).data[0] > 0
    for c in range(3):
        assert abs(float(np.median(im.data[2 + c][mask])) / RHO_S[c] - 1) < 0.02
    rep = json.loads((out / "report.json").read_text())["mapping"]
    assert "rho_s.R" in rep["parameters"]
    # --refine: the scale follows the refined parameters (still within 2 %)
    out_r = tmp_path / "out_r"
    assert main(["fit", str(tmp_path / "cap"), "--out", str(out_r), "--quiet", "--model", "ward", "--refine",
                 "--refine-iterations", "4", "--no-previews"]) == 0
    im_r = read_exr(out_r / "brdf_ward.exr", channels=chans)
    for c in range(3):
        assert abs(float(np.median(im_r.data[2 + c][mask])) / RHO_S[c] - 1) < 0.02
    capsys.readouterr()
    assert main(["render", str(out), "--light", "dir:0.4,0.3,1:3", "--out", str(tmp_path / "r.exr")]) == 0
    assert "specular scale: model" in capsys.readouterr().out
    assert main(["validate", str(out), "--photo", str(tmp_path / "r.exr"), "--light", "dir:0.4,0.3,1:3",
                 "--out-dir", str(tmp_path / "val")]) == 0
    assert json.loads((tmp_path / "val" / "validate.json").read_text())["specular_scale"] == "model"
    # self-consistency: every condition of the capture re-rendered from the fitted maps (continuous, 9 SH):
    # measured: specular <= 0.26 %, diffuse ~1e-7, parallel image <= 0.15 % (README: continuous <= 0.15 %)
    assert main(["validate", str(out), "--capture", str(tmp_path / "cap"), "--out-dir", str(tmp_path / "vc")]) == 0
    vc = json.loads((tmp_path / "vc" / "validate.json").read_text())
    assert len(vc["conditions"]) == 9 and vc["pixels"] > 100 and vc["specular_scale"] == "model"
    assert vc["worst"]["parallel_rel_err"] < 0.004 and vc["worst"]["specular_rel_err"] < 0.006
    assert vc["worst"]["diffuse_rel_err"] < 1e-4
    assert main(["validate", str(out), "--out-dir", str(tmp_path / "vx")]) == 2  # neither --photo nor --capture
    write_exr(out / "brdf_ward.exr", im.data[:2], ("alpha_u", "alpha_v"))  # an older fit: parameters only
    capsys.readouterr()
    assert main(["render", str(out), "--light", "dir:0.4,0.3,1:3", "--out", str(tmp_path / "r2.exr")]) == 0
    assert "fallback" in capsys.readouterr().out


@pytest.mark.slow
def test_led_stage_rerendered_capture_within_1_percent(tmp_path, monkeypatch):
    """A 142-LED stage (geodesic layout): ``fit --model ward`` (stage-aware table built for its lights.csv)
    then ``validate --capture`` re-renders every condition from the fitted maps under the stage's own LED
    sums.  The parallel (captured) images agree within 1 % over the confident pixels (measured 0.48 %); the
    material is rough enough (alpha 0.4 / 0.35) for the layout to resolve its lobes)."""
    import json

    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.cli import main
    from roughtorch.mapping import build as MB
    from roughtorch.patterns import LEDEmitter
    from roughtorch.sim.capture_writer import write_capture as write_sim

    monkeypatch.setenv("ROUGHTORCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(MB, "_MEMO", {})
    lay = geodesic_layout(142)
    mat = Material("ward", {"alpha_u": 0.4, "alpha_v": 0.35}, diffuse_albedo=RHO_D, specular_albedo=RHO_S)
    res = simulate_capture(_scene(16), mat, SH_9, emitter=LEDEmitter(lay.directions, lay.weights))
    write_sim(res, tmp_path / "cap", ground_truth=False)
    out = tmp_path / "out"
    assert main(["fit", str(tmp_path / "cap"), "--out", str(out), "--quiet", "--model", "ward", "--no-previews"]) == 0
    rep = json.loads((out / "report.json").read_text())["mapping"]
    assert rep["emitter"] == "leds"
    assert main(["validate", str(out), "--capture", str(tmp_path / "cap"), "--out-dir", str(tmp_path / "vc")]) == 0
    vc = json.loads((tmp_path / "vc" / "validate.json").read_text())
    assert vc["emitter"] == "leds" and vc["specular_scale"] == "model" and len(vc["conditions"]) == 9
    assert vc["confident_pixels"] > 50, vc["confident_pixels"]
    assert rep["table_source"] == "built", rep["table_source"]  # the stage-aware table, not the continuous one
    print("LED stage re-render:", rep["table_source"], vc["confident_pixels"], vc["worst"])
    assert vc["worst"]["parallel_rel_err"] < 0.01, vc["worst"]


@pytest.mark.slow
def test_led_stage_fitted_maps_render_like_the_true_material(tmp_path, monkeypatch):
    """The same material on a 142-LED stage (stage-aware table, built here): renders of the fitted maps
    under directional lights and an SH environment within 0.6 % of renders of the true material over the
    confident pixels (measured 0.18-0.20 %: bound at ~3x)."""
    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.mapping import build as MB
    from roughtorch.patterns import LEDEmitter

    monkeypatch.setenv("ROUGHTORCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(MB, "_MEMO", {})
    model, alpha = "ward", {"alpha_u": 0.4, "alpha_v": 0.35}
    lay = geodesic_layout(142)
    scene = _scene(16)
    mat = Material(model, alpha, diffuse_albedo=RHO_D, specular_albedo=RHO_S)
    sim = simulate_capture(scene, mat, SH_9, emitter=LEDEmitter(lay.directions, lay.weights), dtype=torch.float64)
    est = Estimator(PatternSet.from_specs(SH_9), "full").double()
    maps = est(sim.specular.double(), sim.diffuse.double(), scene.view.double())
    table = M.get_table(model, (lay.directions, lay.weights))
    out = M.apply_mapping(maps, scene.view.double(), model, table)
    truth = _truth_maps(scene, model)
    H, W = scene.mask.shape[-2:]
    ones = torch.ones(1, 1, H, W, dtype=torch.float64)
    truth[f"brdf_{model}"] = torch.cat([ones * alpha["alpha_u"], ones * alpha["alpha_v"],
                                        torch.tensor(RHO_S, dtype=torch.float64).reshape(1, 3, 1, 1) * ones], 1)
    fit = R.render_inputs(out, model, dtype=torch.float64)
    assert R.specular_scale_from_maps(fit, model)[1] == "model"
    m = _mask(scene, out)
    assert float(m.sum()) > 50
    view = scene.view.double()
    for render in (lambda mp: R.render_lights(mp, view, LIGHTS, model),
                   lambda mp: R.render_sh(mp, view, SH_ENV, model)):
        err = float(relative_error(render(fit), render(truth), m))
        assert err < 0.006, err
