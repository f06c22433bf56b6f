"""Tests of roughtorch.calib.stage: drive tables, quadrature error, reference vMF lobes.

Physics checks: the closed-form sphere moments of quadratic patterns are compared with a dense Fibonacci
quadrature (200k points, error ~2e-8 for these smooth integrands, hence 1e-7), the vMF moments likewise (tolerance
1e-6 relative: the quadrature's error for kappa <= 50), and the paper's Fig. 5 conclusion (an 18 degree /
~150 LED sphere resolves sigma >= ~0.2) is reproduced by the lobe analysis.
"""
from __future__ import annotations

import json
import math

import pytest
import torch

from roughtorch.calib.leds import fibonacci_directions, geodesic_layout
from roughtorch.calib.stage import (
    lobe_resolution,
    pattern_table,
    quadrature_error,
    vmf_kappa,
    vmf_moments,
)
from roughtorch.errors import CalibrationError
from roughtorch.patterns import GRADIENT_9, SH_9, PatternSet

DENSE = fibonacci_directions(200_000)
DENSE_W = torch.full((DENSE.shape[0],), 4 * math.pi / DENSE.shape[0], dtype=torch.float64)


def test_quadrature_error_is_zero_for_dense_rule_and_small_for_stage():
    ps = PatternSet.from_specs(SH_9 + ("xx", "yz", {"A": [[1, 0.2, 0], [0.2, 0, 0], [0, 0, 0.5]], "b": [0.1, 0, 0],
                                                    "c": 2}))
    for row in quadrature_error(DENSE, DENSE_W, ps):
        assert row["m0_rel"] < 1e-7 and row["m1_abs"] < 1e-7 and row["m2_abs"] < 1e-7, row
    L = geodesic_layout(150)
    rows = quadrature_error(L.directions, L.weights, ps)
    assert rows[0]["name"] == ps.names[0] and rows[0]["integral"] == pytest.approx(4 * math.pi)
    assert max(r["m0_rel"] for r in rows) < 2e-3 and max(r["m2_abs"] for r in rows) < 2e-3
    assert max(r["m2_abs"] for r in quadrature_error(L.directions[:40], L.weights[:40], ps)) > 0.01


def test_pattern_table_drives_and_gains(tmp_path):
    L = geodesic_layout(60)
    ps = PatternSet.from_specs(GRADIENT_9)
    t = pattern_table(L.directions, L.weights, ps, solid_angles=L.weights)
    assert t.drive.shape == (9, 60) and t.gains.shape == (9,)
    assert float(t.drive.min()) >= 0 and float(t.drive.max()) == pytest.approx(1.0)
    assert torch.allclose(t.drive.max(dim=1).values, torch.ones(9, dtype=torch.float64))
    # the emitted light is gain * E(l_i) * solid angle_i
    E = ps(L.directions).T
    torch.testing.assert_close(t.drive, t.gains[:, None] * E * L.weights)
    t2 = pattern_table(L.directions, L.weights, "x")
    torch.testing.assert_close(t2.drive[0], (1 + L.directions[:, 0]) / 2 / float(((1 + L.directions[:, 0]) / 2).max()))
    t.write(tmp_path / "t.csv")
    lines = (tmp_path / "t.csv").read_text().splitlines()
    assert lines[0].startswith("led,dir_x,dir_y,dir_z,const,x,y,z") and len(lines) == 62
    assert lines[-1].startswith("gain,,,,")
    t.write(tmp_path / "t.json")
    d = json.loads((tmp_path / "t.json").read_text())
    assert d["format"] == "roughtorch.pattern_table/1" and len(d["conditions"][3]["drive"]) == 60
    with pytest.raises(CalibrationError, match=".csv or .json"):
        t.write(tmp_path / "t.txt")


def test_pattern_table_errors():
    L = geodesic_layout(20)
    with pytest.raises(CalibrationError, match="negative at LED"):
        pattern_table(L.directions, L.weights, [{"A": [[0] * 3] * 3, "b": [1, 0, 0], "c": 0}])
    with pytest.raises(CalibrationError, match="zero at every LED"):
        pattern_table(L.directions, L.weights, [{"A": [[0] * 3] * 3, "b": [0, 0, 0], "c": 0}])
    with pytest.raises(CalibrationError, match="weights"):
        pattern_table(L.directions, L.weights[:5], ["x"])
    with pytest.raises(CalibrationError, match="directions"):
        pattern_table(torch.zeros(3, 2), torch.ones(3), ["x"])


@pytest.mark.parametrize("kappa", [0.5, 5.0, 50.0])
def test_vmf_moments_against_quadrature(kappa):
    r = torch.tensor([0.3, -0.4, 0.8], dtype=torch.float64)
    r = r / r.norm()
    R = torch.exp(kappa * (DENSE @ r - 1)) * DENSE_W
    m0, m1, m2 = vmf_moments(kappa, r)
    assert float(R.sum() / m0 - 1) == pytest.approx(0, abs=1e-6)
    torch.testing.assert_close((R[:, None] * DENSE).sum(0), m1, atol=1e-6 * float(m0), rtol=0)
    torch.testing.assert_close(torch.einsum("n,ni,nj->ij", R, DENSE, DENSE), m2, atol=1e-6 * float(m0), rtol=0)
    assert float(torch.trace(m2)) == pytest.approx(float(m0))  # tr M2 = M0


def test_vmf_kappa():
    for s in (0.05, 0.2, 0.4):
        k = vmf_kappa(s)
        a = 1 / math.tanh(k) - 1 / k
        assert math.sqrt(a / k) == pytest.approx(s, rel=1e-10)
    assert vmf_kappa(0.1) == pytest.approx(1 / 0.01, rel=0.02)  # ~1/sigma^2
    with pytest.raises(CalibrationError):
        vmf_kappa(0.7)


def test_lobe_resolution_reproduces_paper_limit():
    L = geodesic_layout(math.radians(18.0))  # ~150 LEDs, the paper's sphere
    res = lobe_resolution(L.directions, L.weights, sigmas=(0.1, 0.15, 0.2, 0.3), n_lobes=200)
    rows = {r["sigma"]: r for r in res["lobes"]}
    assert rows[0.1]["sigma_rel_max"] > 0.3  # too sharp for 18 degree spacing
    assert rows[0.3]["sigma_rel_max"] < 0.02 and rows[0.3]["direction_deg_max"] < 0.5
    assert res["sigma_min"] in (0.15, 0.2)  # paper §5.3: ~0.2
    # the dense rule resolves every lobe
    dense = lobe_resolution(DENSE[::4], DENSE_W[::4], sigmas=(0.05,), n_lobes=20)
    assert dense["lobes"][0]["sigma_rel_max"] < 1e-3 and dense["sigma_min"] == 0.05
