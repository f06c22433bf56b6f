"""roughtorch.mapping.build: stage (LED) tables flag what the layout does not resolve and correct the bias
where it does."""
from __future__ import annotations

import numpy as np
import pytest
import torch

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
    assert float(bias) < 0.01  # measured 0.0033 (median relative alpha_v bias of the resolved pixels)


@pytest.mark.parametrize("model", ["ward", "ggx", "blinn_phong", "ashikhmin_shirley"])
def test_fast_stage_build_equals_per_node_reference(model):
    """The product-grid stage build (LEDs rotated into the local frame, direction geometry shared across
    roughness nodes, component-form statistics) gives the same table as the per-node reference method it
    replaced.  Tolerance: float32 storage (2e-6 relative on columns 0-5, measured <= 1e-12 before rounding);
    the spread column is a standard deviation of logs of near-zero minor eigenvalues for the narrowest lobes,
    measured <= 9e-6 absolute (the flag threshold it feeds is 0.05)."""
    from roughtorch.calib.leds import geodesic_layout

    lay = geodesic_layout(142)
    leds = (lay.directions, lay.weights)
    g = M.TableGrid(n_alpha=4, n_q=3, n_phi=3, n_theta=5, alpha_min=0.03, alpha_max=0.5)
    fast = M.build_table(model, leds=leds, grid=g, n_rot=4, accuracy_points=0)
    ref = M.build_table(model, leds=leds, grid=g, n_rot=4, accuracy_points=0, per_node=True)
    assert fast.values.shape == ref.values.shape and np.isfinite(fast.values).all()
    a, b = fast.values[..., :6].astype(np.float64), ref.values[..., :6].astype(np.float64)
    np.testing.assert_allclose(a, b, rtol=2e-6, atol=2e-6 * np.abs(b).max())
    np.testing.assert_allclose(fast.values[..., 6], ref.values[..., 6], rtol=0, atol=2e-5)


def test_lobe_statistics_rows_equals_lobe_statistics():
    """Component-form statistics equal the tensor form (float64 rounding), including v = r (ONB fallback)."""
    from roughtorch.mapping.frames import lobe_statistics_rows

    g = torch.Generator().manual_seed(0)
    N = 200
    w = torch.nn.functional.normalize(torch.randn(N, 30, 3, generator=g, dtype=torch.float64), dim=-1)
    wt = torch.rand(N, 30, generator=g, dtype=torch.float64)
    m0, m1 = wt.sum(-1), torch.einsum("nk,nki->ni", wt, w)
    m2 = torch.einsum("nk,nki,nkj->nij", wt, w, w)
    v = torch.nn.functional.normalize(torch.randn(N, 3, generator=g, dtype=torch.float64), dim=-1)
    v[:5] = torch.nn.functional.normalize(m1[:5], dim=-1)
    _, ns, c = M.lobe_statistics(m0, m1, m2, v)
    o = lobe_statistics_rows(torch.cat([m0[:, None], m1, m2.reshape(N, 9)], -1), v)
    torch.testing.assert_close(o, torch.cat([torch.stack(c, -1), ns], -1), rtol=1e-12, atol=1e-13)


def test_table_interpolator_is_multilinear():
    """TableInterpolator against a direct multilinear interpolation (corner loop in numpy, float64) at
    random points, some outside the grid (clamped)."""
    t = M.load_table(M.shipped_table_path("ward"))
    rng = np.random.default_rng(0)
    N = 40
    pts = np.stack([rng.uniform(a[0] - 0.1, a[-1] + 0.1, N) for a in t.axes], -1)
    got = M.TableInterpolator(t, torch.zeros(1, dtype=torch.float64))(list(torch.as_tensor(pts).T)).numpy()
    vals = t.values.astype(np.float64)
    ref = np.zeros((N, vals.shape[-1]))
    for k in range(N):
        idx, frac = [], []
        for d, a in enumerate(t.axes):
            x = min(max(pts[k, d], a[0]), a[-1])
            i = min(int(np.searchsorted(a, x, side="right")) - 1, len(a) - 2) if len(a) > 1 else 0
            idx.append(i)
            frac.append((x - a[i]) / (a[i + 1] - a[i]) if len(a) > 1 else 0.0)
        for c in range(16):
            bits = [(c >> d) & 1 for d in range(4)]
            if any(b and len(a) == 1 for b, a in zip(bits, t.axes)):
                continue
            wgt = np.prod([f if b else 1 - f for b, f in zip(bits, frac)])
            ref[k] += wgt * vals[tuple(i + b for i, b in zip(idx, bits))]
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_table_interpolator_reads_a_nan_coordinate_as_the_first_node():
    """A diverged Newton iterate (NaN) used to become an undefined integer index (IndexError in ``fit --model``
    on a noisy 20x20 capture); it now reads the first node of that axis, like a coordinate below the grid."""
    t = M.load_table(M.shipped_table_path("ward"))
    interp = M.TableInterpolator(t, torch.zeros(1, dtype=torch.float64))
    lo = [torch.tensor([float(a[0])], dtype=torch.float64) for a in t.axes]
    for d in range(4):
        coords = [c.clone() for c in lo]
        coords[d] = torch.tensor([float("nan")], dtype=torch.float64)
        torch.testing.assert_close(interp(coords), interp(lo), rtol=0, atol=0)


def test_fit_model_on_a_noisy_capture_writes_finite_maps(tmp_path):
    """The capture that raised the IndexError: ``simulate --size 20 --alpha 0.3 --noise 3000,300000,5,16``."""
    import OpenEXR

    from roughtorch.cli import main

    cap, out = tmp_path / "cap", tmp_path / "maps"
    assert main(["simulate", "--out", str(cap), "--size", "20", "--alpha", "0.3", "--noise", "3000,300000,5,16"]) == 0
    assert main(["fit", str(cap), "--out", str(out), "--model", "ward", "--quiet", "--no-previews"]) == 0
    written = sorted(out.glob("*.exr"))
    assert {"brdf_ward.exr", "mapping_mask.exr"} <= {p.name for p in written}
    for p in written:
        for name, ch in OpenEXR.File(str(p), separate_channels=True).channels().items():
            assert np.isfinite(ch.pixels).all(), (p.name, name)
