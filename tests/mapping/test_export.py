"""roughtorch.export.MappingModule: equal to apply_mapping; the exported default (2 Newton steps) is close
to 10 steps."""
from __future__ import annotations

import pytest
import torch

from roughtorch import export as X
from roughtorch import mapping as M
from roughtorch.errors import RoughtorchError

from .common import estimator_maps, random_configs


def test_mapping_module_equals_apply_mapping(ward_table):
    n, v, t, au, av = random_configs(10, 43, True)
    maps, view = estimator_maps(n, v, t, au, av)
    ref = M.apply_mapping({k: x for k, x in maps.items() if k != "diffuse_normal"}, view, "ward", ward_table)
    mod = X.MappingModule("ward", ward_table, iterations=10)
    got = mod(maps["reflection"], maps["specular_normal"], maps["roughness"], maps["tangent"], maps["lobe_axis"],
              view, maps["mask"], maps["specular_albedo"])
    assert got[0].shape[1] == 2 + maps["specular_albedo"].shape[1]  # alpha_u, alpha_v, rho_s per channel
    assert len(got) == len(X.MAPPING_OUTPUTS)
    for k, x in zip(X.MAPPING_OUTPUTS, got):
        y = ref["brdf_ward" if k == "params" else k]
        torch.testing.assert_close(x, y.to(x.dtype), msg=k)
    # the exported default (2 Newton steps from the inverse-table start) stays within 1 % of 10 steps
    two = X.MappingModule("ward", ward_table)(maps["reflection"], maps["specular_normal"], maps["roughness"],
                                              maps["tangent"], maps["lobe_axis"], view, maps["mask"])
    assert float((two[0] / got[0][:, :2] - 1).abs().max()) < 0.01
    with pytest.raises(RoughtorchError):
        X.MappingModule("ggx", ward_table)
