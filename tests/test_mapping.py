"""Tests of roughtorch.mapping: exact-moment round trips through the estimator's statistics, stage tables,
persistence, flags and bad input.

Ground truth comes from the simulator's quadrature (``roughtorch.sim.integrate_moments``, accurate to
1e-6 in sigma) of random Ward lobes in the stage frame, reduced to maps by the estimator's own
``maps_from_moments``; the mapping must undo the view dependence to the issue's tolerances.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch import mapping as M
from roughtorch.errors import RoughtorchError, ShapeError
from roughtorch.estimator import maps_from_moments


def _random_configs(N, seed, aniso, theta_max=60.0, a_lo=0.05, a_hi=0.4):
    g = np.random.default_rng(seed)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(N, 3)
    th = np.radians(g.uniform(0.0, theta_max, N))
    az = g.uniform(0, 2 * math.pi, N)
    n = torch.as_tensor(np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], -1))
    au = np.exp(g.uniform(math.log(a_lo), math.log(a_hi), N))
    av = au * (g.uniform(0.35, 0.8, N) if aniso else np.ones(N))
    raw = torch.as_tensor(g.normal(size=(N, 3)))
    t = raw - (raw * n).sum(-1, keepdim=True) * n
    t = t / t.norm(dim=-1, keepdim=True)
    return n, v.clone(), t, torch.as_tensor(au), torch.as_tensor(av)


def _maps(n, v, t, au, av, leds=None, tangent="halfvector"):
    """Exact moments (continuous: quadrature; stage: LED sums) -> the estimator's maps, as a 1 x N image."""
    from roughtorch.sim import integrate_moments

    def fn(w, idx):
        return M._reflectance("ward", w, v[idx], n[idx], t[idx], au[idx], av[idx])

    if leds is None:
        r0 = 2 * (n * v).sum(-1, keepdim=True) * n - v
        scale = (torch.minimum(au, av) * (n * v).sum(-1).clamp(0.1, 1.0)).clamp(2e-3, 1.0)
        m0, m1, m2 = integrate_moments(fn, r0, n, scale)
    else:
        dirs, wts = leds
        w = dirs[None].expand(n.shape[0], -1, -1)
        R = M._reflectance("ward", w, v, n, t, au, av) * wts
        m0, m1, m2 = R.sum(-1), R @ dirs, torch.einsum("nk,ki,kj->nij", R, dirs, dirs)
    N = n.shape[0]
    img = lambda x: x.reshape(1, 1, 1, N, *x.shape[1:])  # noqa: E731
    view = v.T.reshape(1, 3, 1, N)
    # Lambertian diffuse moments are exact: M0 = 1, M1 = 2/3 n (design notes); they give the diffuse normal
    maps = maps_from_moments(img(m0), img(m1), img(m2), view, img(torch.ones_like(m0)), img(2.0 / 3.0 * n),
                             tangent=tangent)
    return maps, view


def _angle(a, b, axial=False):
    c = (a * b).sum(-1)
    return torch.rad2deg(torch.acos((c.abs() if axial else c).clamp(-1, 1)))


@pytest.fixture(scope="module")
def ward_table():
    return M.get_table("ward")


@pytest.mark.parametrize("aniso", [False, True], ids=["isotropic", "anisotropic"])
def test_continuous_ward_acceptance(ward_table, aniso):
    n, v, t, au, av = _random_configs(60, 3 + aniso, aniso)
    maps, view = _maps(n, v, t, au, av)
    out = M.apply_mapping(maps, view, "ward", ward_table)
    a = out["brdf_ward"][0, :, 0].T  # (N, 2)
    rel = torch.cat([(a[:, 0] / au - 1).abs(), (a[:, 1] / av - 1).abs()])
    assert float(rel.median()) < 0.03 and float(torch.quantile(rel, 0.95)) < 0.10
    sn = out["surface_normal"][0, :, 0].T
    en = _angle(sn, n)
    assert float(en.median()) < 0.5
    # the uncorrected specular normal is measurably worse (this is what the correction is for)
    e_raw = _angle(maps["specular_normal"][0, :, 0].T, n)
    assert float(e_raw.max()) > float(en.max())
    if aniso:
        et = _angle(out["surface_tangent"][0, :, 0].T, t, axial=True)
        assert float(et.median()) < 1.0
    assert float(out["mapping_mask"].mean()) > 0.95
    for k in ("brdf_ward", "surface_normal", "surface_tangent", "mapping_residual", "lobe_albedo"):
        assert torch.isfinite(out[k]).all()


@pytest.mark.parametrize("convention", ["projection", "lobe_axis", "no_diffuse"])
def test_tangent_conventions(ward_table, convention):
    """The estimator's tangent as the projected w-space axis, an explicit lobe axis, or the half-vector
    pull-back without a diffuse normal to break its ambiguity (then isotropic lobes still map exactly)."""
    aniso = convention != "no_diffuse"
    n, v, t, au, av = _random_configs(40, 30, aniso)
    kw = {}
    if convention == "projection":
        maps, view = _maps(n, v, t, au, av, tangent="projection")
        kw["tangent_convention"] = "projection"
    else:
        maps, view = _maps(n, v, t, au, av)
        if convention == "lobe_axis":
            ref = _maps(n, v, t, au, av, tangent="projection")[0]
            r, tp, ns = (ref[k][0, :, 0].T for k in ("reflection", "tangent", "specular_normal"))
            a = tp - (tp * r).sum(-1, keepdim=True) / (ns * r).sum(-1, keepdim=True) * ns
            maps["lobe_axis"] = a.T.reshape(1, 3, 1, -1)
        else:
            del maps["diffuse_normal"]
    out = M.apply_mapping(maps, view, "ward", ward_table, **kw)
    a = out["brdf_ward"][0, :, 0].T
    rel = torch.cat([(a[:, 0] / au - 1).abs(), (a[:, 1] / av - 1).abs()])
    assert float(rel.median()) < 0.03 and float(torch.quantile(rel, 0.95)) < 0.10
    assert float(_angle(out["surface_normal"][0, :, 0].T, n).median()) < 0.5
    with pytest.raises(RoughtorchError):
        M.apply_mapping(maps, view, "ward", ward_table, tangent_convention="sideways")


def test_raw_sigma_is_not_a_scale_factor(ward_table):
    """The issue's measurement: sigma / (sqrt(2) alpha) varies with view angle (why a table is needed)."""
    n, v, t, au, av = _random_configs(40, 7, False)
    maps, _ = _maps(n, v, t, au, av)
    ratio = maps["roughness"][0, 1, 0] / (math.sqrt(2) * au)
    assert float(ratio.max() - ratio.min()) > 0.1


def test_tiny_table_build_save_load(tmp_path):
    g = M.TableGrid(n_alpha=4, n_q=3, n_phi=3, n_theta=4, alpha_min=0.05, alpha_max=0.4)
    from roughtorch.sim import QuadratureRule

    tab = M.build_table("ward", grid=g, accuracy_points=20, rule=QuadratureRule(16, 24))
    assert tab.values.shape == (4, 3, 3, 4, 7) and np.isfinite(tab.values).all()
    assert set(tab.accuracy) >= {"alpha_rel_err_median", "normal_err_deg_median", "tangent_err_deg_median"}
    p = M.save_table(tab, tmp_path / "t.npz")
    back = M.load_table(p)
    np.testing.assert_array_equal(back.values, tab.values)
    assert back.model == "ward" and back.version == M.TABLE_VERSION and back.key() == tab.key()
    iso = M.build_table("blinn_phong", grid=g, accuracy_points=10, rule=QuadratureRule(16, 24))
    assert iso.isotropic and iso.values.shape == (4, 1, 1, 4, 7)
    assert iso.accuracy["alpha_rel_err_median"] < 0.05


def test_version_refused(tmp_path):
    g = M.TableGrid(n_alpha=2, n_q=2, n_phi=2, n_theta=2)
    from roughtorch.sim import QuadratureRule

    tab = M.build_table("ward", grid=g, accuracy_points=0, rule=QuadratureRule(8, 8))
    tab.version = 999
    p = M.save_table(tab, tmp_path / "old.npz")
    with pytest.raises(RoughtorchError):
        M.load_table(p)
    (tmp_path / "junk.npz").write_bytes(b"not a table")
    with pytest.raises(RoughtorchError):
        M.load_table(tmp_path / "junk.npz")


def test_shipped_tables_exist_small_and_accurate():
    for model in M.MAPPED_MODELS:
        p = M.shipped_table_path(model)
        assert p.is_file() and p.stat().st_size < 2_000_000
        acc = M.load_table(p).accuracy
        assert acc["alpha_rel_err_median"] < 0.03, (model, acc)


def test_model_parameters():
    a = torch.tensor([0.1])
    assert M.model_parameters("ward", a, a / 2)["alpha_v"].item() == pytest.approx(0.05)
    assert M.model_parameters("blinn_phong", a, a)["exponent"].item() == pytest.approx(198.0)
    assert M.model_parameters("ashikhmin_shirley", a, a / 2)["n_v"].item() == pytest.approx(798.0)
    with pytest.raises(RoughtorchError):
        M.model_parameters("phong", a, a)


def test_led_stage_table_flags_and_bias():
    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.sim import QuadratureRule

    lay = geodesic_layout(142)
    leds = (lay.directions, lay.weights)
    g = M.TableGrid(n_alpha=6, n_q=3, n_phi=3, n_theta=5, alpha_min=0.04, alpha_max=0.5, theta_max_deg=60)
    tab = M.build_table("ward", leds=leds, grid=g, n_rot=6, accuracy_points=0, rule=QuadratureRule(8, 8))
    assert tab.emitter == "leds" and tab.sigma_floor > 0.1 and len(tab.layout) == 16
    n, v, t, au, av = _random_configs(80, 11, False, theta_max=50.0, a_lo=0.05, a_hi=0.4)
    maps, view = _maps(n, v, t, au, av, leds=leds)
    out = M.apply_mapping(maps, view, "ward", tab)
    flag = (out["mapping_reason"][0, 0, 0] & int(M.MappingReason.UNRESOLVED_BY_LAYOUT)) > 0
    sv = maps["roughness"][0, 1, 0]
    assert bool(flag[sv < tab.sigma_floor].all())  # below the layout's resolution: always flagged
    ok = ~flag & (out["mapping_mask"][0, 0, 0] > 0)
    assert int(ok.sum()) >= 10
    a = out["brdf_ward"][0, :, 0].T
    bias = (a[ok, 1] / av[ok] - 1).median().abs()
    assert float(bias) < 0.03


def test_errors(ward_table):
    n, v, t, au, av = _random_configs(4, 0, False)
    maps, view = _maps(n, v, t, au, av)
    with pytest.raises(RoughtorchError):
        M.apply_mapping(maps, view, "phong")
    with pytest.raises(RoughtorchError):
        M.apply_mapping(maps, view, "ggx", ward_table)
    with pytest.raises(ShapeError):
        M.apply_mapping(maps, view[:, :2], "ward", ward_table)
    bad = dict(maps)
    del bad["tangent"]
    with pytest.raises(ShapeError):
        M.apply_mapping(bad, view, "ward", ward_table)


def test_module_equals_function_and_masked_input(ward_table):
    n, v, t, au, av = _random_configs(6, 5, True)
    maps, view = _maps(n, v, t, au, av)
    maps["mask"] = maps["mask"].clone()
    maps["mask"][..., 0] = 0
    a = M.Mapping("ward", ward_table)(maps, view)
    b = M.apply_mapping(maps, view, "ward", ward_table)
    torch.testing.assert_close(a["brdf_ward"], b["brdf_ward"])
    assert int(a["mapping_reason"][0, 0, 0, 0]) & int(M.MappingReason.INPUT_MASKED)
    assert float(a["mapping_mask"][0, 0, 0, 0]) == 0.0
    # float32 maps give float32 outputs close to float64
    m32 = {k: (x.float() if torch.is_floating_point(x) else x) for k, x in maps.items()}
    c = M.apply_mapping(m32, view.float(), "ward", ward_table)
    assert c["brdf_ward"].dtype == torch.float32
    torch.testing.assert_close(c["brdf_ward"].double(), b["brdf_ward"], rtol=2e-3, atol=1e-4)


def test_cli_lut(tmp_path, monkeypatch, capsys):
    import json

    from roughtorch.cli import main

    out = tmp_path / "bp.npz"
    monkeypatch.setenv("ROUGHTORCH_CACHE", str(tmp_path / "cache"))
    assert main(["lut", "--model", "blinn_phong", "--grid", "quick", "--accuracy-points", "5", "--out", str(out), "--cache"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["model"] == "blinn_phong" and len(rep["files"]) == 2 and "alpha_rel_err_median" in rep["accuracy"]
    assert M.load_table(out).isotropic
    assert (tmp_path / "cache" / "lut" / f"blinn_phong-continuous-v{M.TABLE_VERSION}.npz").is_file()
    assert main(["lut", "--model", "ward"]) == 2  # neither --out nor --cache


def test_add_model_maps_fit_integration(ward_table):
    from types import SimpleNamespace

    from roughtorch.calib.camera import OrthographicCamera

    n, v, t, au, av = _random_configs(12, 21, True)
    maps, view = _maps(n, v, t, au, av)
    np_maps = {k: maps[k][0].float().numpy() for k in ("reflection", "specular_normal", "roughness", "tangent", "mask")}
    channels = {"roughness": ("sigma_u", "sigma_v")}
    cap = SimpleNamespace(camera=OrthographicCamera(12, 1), lights=None, coverage_deg=None)
    rep = M.add_model_maps(np_maps, channels, cap, "ward", rows_per_chunk=1)
    assert np_maps["brdf_ward"].shape == (2, 1, 12) and channels["brdf_ward"] == ("alpha_u", "alpha_v")
    assert channels["surface_normal"] == ("X", "Y", "Z") and rep["refinement"] == "off"
    assert rep["confident_pixels"] >= 11 and rep["emitter"] == "continuous"
    rel = np.abs(np_maps["brdf_ward"][:, 0].T / torch.stack([au, av], -1).numpy() - 1)
    assert float(np.median(rel)) < 0.03


def estimator_maps(n, v, t, au, av):
    """The real path: exact 9-SH responses of Ward lobes through the Estimator (full method), so the maps
    carry the estimator's own ``lobe_axis``; no diffuse part (hence no diffuse normal)."""
    from roughtorch.estimator import Estimator
    from roughtorch.moments import responses_from_moments
    from roughtorch.patterns import SH_9, PatternSet
    from roughtorch.sim import integrate_moments

    def fn(w, idx):
        return M._reflectance("ward", w, v[idx], n[idx], t[idx], au[idx], av[idx])

    r0 = 2 * (n * v).sum(-1, keepdim=True) * n - v
    scale = (torch.minimum(au, av) * (n * v).sum(-1).clamp(0.1, 1.0)).clamp(2e-3, 1.0)
    m0, m1, m2 = integrate_moments(fn, r0, n, scale)
    ps = PatternSet.from_specs(SH_9)
    N = n.shape[0]
    spec = responses_from_moments(ps, m0, m1, m2).T.reshape(1, len(ps), 1, 1, N)
    view = v.T.reshape(1, 3, 1, N)
    return Estimator(ps, "full").double()(spec, None, view), view


def test_lobe_axis_oblique_anisotropic_without_diffuse_normal(ward_table):
    """With the estimator's lobe_axis the half-vector tangent's ambiguity does not arise: random anisotropic
    lobes at oblique views (35-60 deg), no diffuse normal, alpha within ~1 % at the 95th percentile.  The
    same maps without lobe_axis (the pull-back's first root) are measurably worse there."""
    n, v, t, au, av = _random_configs(80, 41, True, theta_max=60.0)
    cos_min = math.cos(math.radians(35.0))
    keep = (n * v).sum(-1) < cos_min
    n, v, t, au, av = n[keep], v[keep], t[keep], au[keep], av[keep]
    assert n.shape[0] >= 30
    maps, view = estimator_maps(n, v, t, au, av)
    assert "lobe_axis" in maps and "diffuse_normal" in maps and float(maps["diffuse_normal"].abs().max()) == 0.0
    out = M.apply_mapping(maps, view, "ward", ward_table)
    a = out["brdf_ward"][0, :, 0].T
    rel = torch.cat([(a[:, 0] / au - 1).abs(), (a[:, 1] / av - 1).abs()])
    p95 = float(torch.quantile(rel, 0.95))
    assert p95 < 0.015, p95
    assert float(_angle(out["surface_normal"][0, :, 0].T, n).median()) < 0.5
    assert float(_angle(out["surface_tangent"][0, :, 0].T, t, axial=True).median()) < 1.0
    assert float(out["mapping_mask"].mean()) == 1.0
    no_axis = {k: x for k, x in maps.items() if k not in ("lobe_axis", "diffuse_normal")}
    b = M.apply_mapping(no_axis, view, "ward", ward_table)["brdf_ward"][0, :, 0].T
    rel_b = torch.cat([(b[:, 0] / au - 1).abs(), (b[:, 1] / av - 1).abs()])
    assert float(torch.quantile(rel_b, 0.95)) > 2 * p95
    # a zero lobe axis (e.g. a method without one) falls back to the tangent, pixel by pixel
    part = dict(maps)
    part["lobe_axis"] = maps["lobe_axis"].clone()
    part["lobe_axis"][..., ::2] = 0
    c = M.apply_mapping(part, view, "ward", ward_table)["brdf_ward"]
    torch.testing.assert_close(c[..., 1::2], out["brdf_ward"][..., 1::2])


def test_mapping_module_equals_apply_mapping(ward_table):
    n, v, t, au, av = _random_configs(10, 43, True)
    maps, view = estimator_maps(n, v, t, au, av)
    ref = M.apply_mapping({k: x for k, x in maps.items() if k != "diffuse_normal"}, view, "ward", ward_table)
    mod = M.MappingModule("ward", ward_table, iterations=10)
    got = mod(maps["reflection"], maps["specular_normal"], maps["roughness"], maps["tangent"], maps["lobe_axis"],
              view, maps["mask"])
    assert len(got) == len(M.MAPPING_OUTPUTS)
    for k, x in zip(M.MAPPING_OUTPUTS, got):
        y = ref["brdf_ward" if k == "params" else k]
        torch.testing.assert_close(x, y.to(x.dtype), msg=k)
    # the exported default (2 Newton steps from the inverse-table start) stays within 1 % of 10 steps
    two = M.MappingModule("ward", ward_table)(maps["reflection"], maps["specular_normal"], maps["roughness"],
                                              maps["tangent"], maps["lobe_axis"], view, maps["mask"])
    assert float((two[0] / got[0] - 1).abs().max()) < 0.01
    with pytest.raises(RoughtorchError):
        M.MappingModule("ggx", ward_table)
