"""roughtorch.pipeline.add_model_maps: the ``fit --model`` integration on numpy maps."""
from __future__ import annotations

import numpy as np
import torch

from roughtorch.pipeline import add_model_maps

from .common import exact_maps, random_configs


def test_add_model_maps_fit_integration(ward_table):
    from types import SimpleNamespace

    from roughtorch.calib.camera import OrthographicCamera

    n, v, t, au, av = random_configs(12, 21, True)
    maps, view = exact_maps(n, v, t, au, av)
    np_maps = {k: maps[k][0].float().numpy() for k in ("reflection", "specular_normal", "roughness", "tangent", "mask")}
    channels = {"roughness": ("sigma_u", "sigma_v")}
    cap = SimpleNamespace(camera=OrthographicCamera(12, 1), lights=None, coverage_deg=None)
    rep = add_model_maps(np_maps, channels, cap, "ward", rows_per_chunk=1)
    assert np_maps["brdf_ward"].shape == (2, 1, 12) and channels["brdf_ward"] == ("alpha_u", "alpha_v")
    assert channels["surface_normal"] == ("X", "Y", "Z") and rep["refinement"] == "off"
    assert rep["confident_pixels"] >= 11 and rep["emitter"] == "continuous"
    rel = np.abs(np_maps["brdf_ward"][:, 0].T / torch.stack([au, av], -1).numpy() - 1)
    assert float(np.median(rel)) < 0.01  # float32 maps, 12 lobes: measured 0.46 % (float64 tests: <= 0.36 %)


def test_add_model_maps_writes_the_specular_scale():
    """With the fit's specular_albedo, brdf_<model> gains rho_s per channel (named after the albedo's
    channels) = M0 / a: exact moments of unit-scale Ward lobes times (0.8, 0.7, 0.6) give those numbers back
    within 1 % (measured <= 0.5 %: the table's albedo interpolation)."""
    from types import SimpleNamespace

    from roughtorch.calib.camera import OrthographicCamera

    n, v, t, au, av = random_configs(12, 22, True)
    maps, _ = exact_maps(n, v, t, au, av)
    keys = ("reflection", "specular_normal", "roughness", "tangent", "mask")
    np_maps = {k: maps[k][0].float().numpy() for k in keys}
    rho = np.array([0.8, 0.7, 0.6], np.float32)[:, None, None]
    np_maps["specular_albedo"] = maps["specular_albedo"][0].float().numpy() * rho
    channels = {"specular_albedo": ("R", "G", "B")}
    cap = SimpleNamespace(camera=OrthographicCamera(12, 1), lights=None, coverage_deg=None)
    rep = add_model_maps(np_maps, channels, cap, "ward")
    assert channels["brdf_ward"] == ("alpha_u", "alpha_v", "rho_s.R", "rho_s.G", "rho_s.B")
    assert np_maps["brdf_ward"].shape == (5, 1, 12) and np.isfinite(np_maps["brdf_ward"]).all()
    np.testing.assert_allclose(np_maps["brdf_ward"][2:, 0], np.broadcast_to(rho[:, 0], (3, 12)), rtol=0.01)
    assert abs(rep["parameters"]["rho_s.G"]["median"] / 0.7 - 1) < 0.01


def test_add_model_maps_bands_on_the_workers_give_the_same_maps():
    """The row bands run on torch.get_num_threads() single-threaded workers; a band's rows do not depend on
    the thread count, so one worker and two give the same maps, bit for bit."""
    from types import SimpleNamespace

    from roughtorch.calib.camera import OrthographicCamera

    n, v, t, au, av = random_configs(12, 23, True)
    maps, _ = exact_maps(n, v, t, au, av)
    keys = ("reflection", "specular_normal", "roughness", "tangent", "mask")
    base = {k: np.ascontiguousarray(maps[k][0].float().numpy().reshape(-1, 4, 3)) for k in keys}  # 4 rows of 3
    cap = SimpleNamespace(camera=OrthographicCamera(3, 4), lights=None, coverage_deg=None)
    before = torch.get_num_threads()
    got = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            m = {k: a.copy() for k, a in base.items()}
            add_model_maps(m, {}, cap, "ward", rows_per_chunk=1)
            got.append(m)
    finally:
        torch.set_num_threads(before)
    for k in ("brdf_ward", "surface_normal", "surface_tangent", "mapping_mask", "mapping_reason"):
        assert got[0][k].shape[1:] == (4, 3), k
        np.testing.assert_array_equal(got[0][k], got[1][k], err_msg=k)
    assert float(got[0]["mapping_mask"].mean()) > 0.9
