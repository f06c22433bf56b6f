"""roughtorch.mapping.maps: exact-moment round trips through the estimator's statistics (ground truth in
``tests/mapping/common.py``); the mapping must undo the view dependence to the documented accuracy."""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch import mapping as M
from roughtorch.errors import RoughtorchError, ShapeError

from .common import angle_deg, estimator_maps, exact_maps, random_configs

# Bounds on the relative alpha error (both axes).  Source: the shipped Ward table's own round trip
# (table.accuracy, 200 held-out points, views <= 60 deg: 0.23 % median, 0.97 % p95, README "Measured
# accuracy") and these tests' measured values (median 0.14-0.36 %, p95 0.39-1.05 %, float64, 40-60 lobes);
# the bounds leave a margin of ~1.4x (median) and ~2x (p95) over the worst measured case for the small samples.
MEDIAN_BOUND = 0.005
P95_BOUND = 0.02
# Bounds on the surface normal and tangent errors (median, degrees).  README "From statistics to BRDF
# parameters" documents <= 0.034 deg (normal) and <= 0.12 deg (tangent) p95 end to end; these exact-moment
# tests measure 0.0018-0.0049 deg (normal) and 0.023-0.033 deg (tangent) median: bounds at ~3x.
NORMAL_BOUND_DEG = 0.015
TANGENT_BOUND_DEG = 0.1


@pytest.mark.parametrize("aniso", [False, True], ids=["isotropic", "anisotropic"])
def test_continuous_ward_acceptance(ward_table, aniso):
    n, v, t, au, av = random_configs(60, 3 + aniso, aniso)
    maps, view = exact_maps(n, v, t, au, av)
    out = M.apply_mapping(maps, view, "ward", ward_table)
    a = out["brdf_ward"][0, :, 0].T  # (N, 2)
    rel = torch.cat([(a[:, 0] / au - 1).abs(), (a[:, 1] / av - 1).abs()])
    assert float(rel.median()) < MEDIAN_BOUND and float(torch.quantile(rel, 0.95)) < P95_BOUND
    sn = out["surface_normal"][0, :, 0].T
    en = angle_deg(sn, n)
    assert float(en.median()) < NORMAL_BOUND_DEG
    # the uncorrected specular normal is measurably worse (this is what the correction is for)
    e_raw = angle_deg(maps["specular_normal"][0, :, 0].T, n)
    assert float(e_raw.max()) > float(en.max())
    if aniso:
        et = angle_deg(out["surface_tangent"][0, :, 0].T, t, axial=True)
        assert float(et.median()) < TANGENT_BOUND_DEG
    assert float(out["mapping_mask"].mean()) > 0.95
    for k in ("brdf_ward", "surface_normal", "surface_tangent", "mapping_residual", "lobe_albedo"):
        assert torch.isfinite(out[k]).all()


@pytest.mark.parametrize("convention", ["projection", "lobe_axis", "no_diffuse"])
def test_tangent_conventions(ward_table, convention):
    """The estimator's tangent as the projected w-space axis, an explicit lobe axis, or the half-vector
    pull-back without a diffuse normal to break its ambiguity (then isotropic lobes still map exactly)."""
    aniso = convention != "no_diffuse"
    n, v, t, au, av = random_configs(40, 30, aniso)
    kw = {}
    if convention == "projection":
        maps, view = exact_maps(n, v, t, au, av, tangent="projection")
        kw["tangent_convention"] = "projection"
    else:
        maps, view = exact_maps(n, v, t, au, av)
        if convention == "lobe_axis":
            ref = exact_maps(n, v, t, au, av, tangent="projection")[0]
            r, tp, ns = (ref[k][0, :, 0].T for k in ("reflection", "tangent", "specular_normal"))
            a = tp - (tp * r).sum(-1, keepdim=True) / (ns * r).sum(-1, keepdim=True) * ns
            maps["lobe_axis"] = a.T.reshape(1, 3, 1, -1)
        else:
            del maps["diffuse_normal"]
    out = M.apply_mapping(maps, view, "ward", ward_table, **kw)
    a = out["brdf_ward"][0, :, 0].T
    rel = torch.cat([(a[:, 0] / au - 1).abs(), (a[:, 1] / av - 1).abs()])
    assert float(rel.median()) < MEDIAN_BOUND and float(torch.quantile(rel, 0.95)) < P95_BOUND
    assert float(angle_deg(out["surface_normal"][0, :, 0].T, n).median()) < NORMAL_BOUND_DEG
    with pytest.raises(RoughtorchError):
        M.apply_mapping(maps, view, "ward", ward_table, tangent_convention="sideways")


def test_raw_sigma_is_not_a_scale_factor(ward_table):
    """The measurement behind the table: sigma / (sqrt(2) alpha) varies with view angle (why a table is needed)."""
    n, v, t, au, av = random_configs(40, 7, False)
    maps, _ = exact_maps(n, v, t, au, av)
    ratio = maps["roughness"][0, 1, 0] / (math.sqrt(2) * au)
    assert float(ratio.max() - ratio.min()) > 0.1


def test_errors(ward_table):
    n, v, t, au, av = random_configs(4, 0, False)
    maps, view = exact_maps(n, v, t, au, av)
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


def test_masked_input_and_float32(ward_table):
    n, v, t, au, av = random_configs(6, 5, True)
    maps, view = exact_maps(n, v, t, au, av)
    maps["mask"] = maps["mask"].clone()
    maps["mask"][..., 0] = 0
    a = M.apply_mapping(maps, view, "ward", ward_table, iterations=10)
    b = M.apply_mapping(maps, view, "ward", ward_table)
    torch.testing.assert_close(a["brdf_ward"], b["brdf_ward"])
    assert int(a["mapping_reason"][0, 0, 0, 0]) & int(M.MappingReason.INPUT_MASKED)
    assert float(a["mapping_mask"][0, 0, 0, 0]) == 0.0
    # float32 maps give float32 outputs close to float64
    m32 = {k: (x.float() if torch.is_floating_point(x) else x) for k, x in maps.items()}
    c = M.apply_mapping(m32, view.float(), "ward", ward_table)
    assert c["brdf_ward"].dtype == torch.float32
    torch.testing.assert_close(c["brdf_ward"].double(), b["brdf_ward"], rtol=2e-3, atol=1e-4)


def test_lobe_axis_oblique_anisotropic_without_diffuse_normal(ward_table):
    """With the estimator's lobe_axis the half-vector tangent's ambiguity does not arise: random anisotropic
    lobes at oblique views (35-60 deg), no diffuse normal, alpha within ~1 % at the 95th percentile.  The
    same maps without lobe_axis (the pull-back's first root) are measurably worse there."""
    n, v, t, au, av = random_configs(80, 41, True, theta_max=60.0)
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
    assert float(angle_deg(out["surface_normal"][0, :, 0].T, n).median()) < NORMAL_BOUND_DEG
    assert float(angle_deg(out["surface_tangent"][0, :, 0].T, t, axial=True).median()) < TANGENT_BOUND_DEG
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
