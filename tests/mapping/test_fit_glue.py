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
