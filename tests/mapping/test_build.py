"""roughtorch.mapping.build: stage (LED) tables flag what the layout does not resolve and correct the bias
where it does."""
from __future__ import annotations

from roughtorch import mapping as M

from .common import exact_maps, random_configs


def test_led_stage_table_flags_and_bias():
    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.sim import QuadratureRule

    lay = geodesic_layout(142)
    leds = (lay.directions, lay.weights)
    g = M.TableGrid(n_alpha=6, n_q=3, n_phi=3, n_theta=5, alpha_min=0.04, alpha_max=0.5, theta_max_deg=60)
    tab = M.build_table("ward", leds=leds, grid=g, n_rot=6, accuracy_points=0, rule=QuadratureRule(8, 8))
    assert tab.emitter == "leds" and tab.sigma_floor > 0.1 and len(tab.layout) == 16
    n, v, t, au, av = random_configs(80, 11, False, theta_max=50.0, a_lo=0.05, a_hi=0.4)
    maps, view = exact_maps(n, v, t, au, av, leds=leds)
    out = M.apply_mapping(maps, view, "ward", tab)
    flag = (out["mapping_reason"][0, 0, 0] & int(M.MappingReason.UNRESOLVED_BY_LAYOUT)) > 0
    sv = maps["roughness"][0, 1, 0]
    assert bool(flag[sv < tab.sigma_floor].all())  # below the layout's resolution: always flagged
    ok = ~flag & (out["mapping_mask"][0, 0, 0] > 0)
    assert int(ok.sum()) >= 10
    a = out["brdf_ward"][0, :, 0].T
    bias = (a[ok, 1] / av[ok] - 1).median().abs()
    assert float(bias) < 0.03
