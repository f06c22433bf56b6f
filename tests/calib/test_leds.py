"""Tests of roughtorch.calib.leds: layouts, exact spherical-Voronoi solid angles, intensities, lights.csv.

Voronoi cells are checked against symmetric layouts (exact values: 4 pi / N for Platonic solids, 2 pi for
antipodal pairs), against an independent dense nearest-neighbour quadrature (200k Fibonacci samples; its own
error is ~1e-3 sr per cell, hence that tolerance), and for the 4 pi sum to 1e-12.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch.calib.leds import (
    LEDLayout,
    fibonacci_directions,
    geodesic_layout,
    icosphere_directions,
    nearest_neighbour_angles,
    read_lights_csv,
    relative_intensities,
    resolvable_roughness,
    voronoi_solid_angles,
    write_lights_csv,
)
from roughtorch.errors import CalibrationError, CaptureError

FOUR_PI = 4 * math.pi


@pytest.mark.parametrize(
    "points,expected",
    [
        ([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], FOUR_PI / 6),
        ([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], FOUR_PI / 8),
        ([[0, 0, 1], [0, 0, -1]], 2 * math.pi),
        ([[0, 0, 1], [1, 0, 0]], 2 * math.pi),
        ([[0.3, 0.1, 0.9]], FOUR_PI),
    ],
)
def test_voronoi_symmetric(points, expected):
    w = voronoi_solid_angles(torch.tensor(points, dtype=torch.float64))
    torch.testing.assert_close(w, torch.full_like(w, expected), atol=1e-12, rtol=0)


def test_voronoi_icosahedron_and_sum():
    d = icosphere_directions(1)
    assert d.shape == (12, 3)
    w = voronoi_solid_angles(d)
    torch.testing.assert_close(w, torch.full_like(w, FOUR_PI / 12), atol=1e-12, rtol=0)
    rng = np.random.default_rng(3)
    P = rng.normal(size=(40, 3))
    w = voronoi_solid_angles(torch.as_tensor(P))
    assert abs(float(w.sum()) - FOUR_PI) < 1e-11 and (w > 0).all()


def test_voronoi_against_dense_nearest_neighbour():
    rng = np.random.default_rng(7)
    P = rng.normal(size=(25, 3))
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    w = voronoi_solid_angles(torch.as_tensor(P)).numpy()
    S = fibonacci_directions(200_000).numpy()
    lab = np.argmax(S @ P.T, axis=1)
    est = np.bincount(lab, minlength=len(P)) * FOUR_PI / len(S)
    np.testing.assert_allclose(w, est, atol=2e-3)


def test_voronoi_cap():
    w = voronoi_solid_angles(torch.tensor([[0, 0, 1.0]]), cap=([0, 0, 1], 0.5))
    exact = 2 * math.pi * (1 - math.cos(0.5))
    assert 0 < float(w[0]) / exact - 1 < 1e-3  # circumscribed 64-gon cone: slightly larger, < 0.1 %
    L = fibonacci_directions(200)
    half = L[L[:, 2] > 0.05]
    w = voronoi_solid_angles(half, cap=([0, 0, 1], math.pi / 2))
    assert abs(float(w.sum()) / (2 * math.pi) - 1) < 1e-3
    with pytest.raises(CalibrationError, match="half-angle"):
        voronoi_solid_angles(half, cap=([0, 0, 1], 2.0))


def test_voronoi_errors():
    with pytest.raises(CalibrationError, match="duplicate"):
        voronoi_solid_angles(torch.tensor([[0, 0, 1.0], [0, 0, 2.0], [1, 0, 0]]))
    with pytest.raises(CalibrationError, match="finite"):
        voronoi_solid_angles(torch.tensor([[0, 0, float("nan")]]))
    with pytest.raises(CalibrationError, match="non-zero"):
        voronoi_solid_angles(torch.tensor([[0, 0, 0.0], [1, 0, 0]]))


def test_geodesic_layout():
    L = geodesic_layout(150)
    assert isinstance(L, LEDLayout) and L.directions.shape == (150, 3) and L.weights.dtype == torch.float64
    torch.testing.assert_close(L.directions.norm(dim=-1), torch.ones(150, dtype=torch.float64))
    assert abs(float(L.weights.sum()) - FOUR_PI) < 1e-11
    # near-uniform: every cell within 15 % of the mean
    assert float((L.weights / (FOUR_PI / 150) - 1).abs().max()) < 0.15
    L18 = geodesic_layout(math.radians(18.0))
    assert 140 <= L18.directions.shape[0] <= 155  # the paper's ~150-LED sphere
    nn = nearest_neighbour_angles(L18.directions)
    assert math.radians(14) < float(nn.median()) < math.radians(18.5)
    I = geodesic_layout(4, method="icosphere")
    assert I.directions.shape == (162, 3) and abs(float(I.weights.sum()) - FOUR_PI) < 1e-11
    assert geodesic_layout(math.radians(16.0), method="icosphere").directions.shape == (162, 3)
    for bad in (0, -3, True, "150"):
        with pytest.raises(CalibrationError):
            geodesic_layout(bad)
    with pytest.raises(CalibrationError, match="method"):
        geodesic_layout(10, method="hex")
    with pytest.raises(CalibrationError, match="spacing"):
        geodesic_layout(2.0)


def test_nearest_neighbour_and_resolvable():
    d = torch.tensor([[1.0, 0, 0], [math.cos(0.1), math.sin(0.1), 0], [0, 0, 1]])
    nn = nearest_neighbour_angles(d)
    torch.testing.assert_close(nn, torch.tensor([0.1, 0.1, math.pi / 2], dtype=torch.float64))
    assert resolvable_roughness(math.radians(18)) == pytest.approx(0.2)  # paper §5.3
    with pytest.raises(CalibrationError):
        nearest_neighbour_angles(d[:1])


def test_relative_intensities_ball_and_flat():
    L = geodesic_layout(60)
    true = torch.linspace(0.5, 1.5, 60, dtype=torch.float64)
    # white ball: normals of the visible hemisphere (toward +z)
    n = fibonacci_directions(2000)
    n = n[n[:, 2] > 0]
    rho = 0.9
    vals = rho / math.pi * true[:, None] * (L.directions @ n.T).clamp_min(0)
    inten, valid = relative_intensities(vals, L.directions, n)
    assert valid.sum() > 30 and not valid.all()  # LEDs behind the ball are not measurable
    ref = true[valid] / true[valid].mean()
    torch.testing.assert_close(inten[valid], ref, rtol=1e-12, atol=1e-12)
    assert (inten[~valid] == 1).all()
    # flat target facing +z, 10 pixels
    vals = (true[:, None] * (L.directions[:, 2:3]).clamp_min(0)).expand(60, 10)
    inten, valid = relative_intensities(vals, L.directions, torch.tensor([0, 0, 1.0]))
    torch.testing.assert_close(inten[valid], true[valid] / true[valid].mean())
    with pytest.raises(CalibrationError, match="expected"):
        relative_intensities(vals[:5], L.directions, n)
    with pytest.raises(CalibrationError, match="not lit"):
        relative_intensities(-vals, L.directions, torch.tensor([0, 0, 1.0]))
    with pytest.raises(CalibrationError, match="no LED"):
        relative_intensities(vals, L.directions, torch.tensor([0, 0, 1.0]), min_cosine=1.5)


def test_lights_csv_roundtrip(tmp_path):
    L = geodesic_layout(20)
    p = tmp_path / "lights.csv"
    write_lights_csv(p, L.directions * 3, L.weights)
    text = p.read_text()
    assert text.splitlines()[0] == "x,y,z,weight" and len(text.splitlines()) == 21
    R = read_lights_csv(p)
    torch.testing.assert_close(R.directions, L.directions, rtol=0, atol=1e-15)
    torch.testing.assert_close(R.weights, L.weights, rtol=0, atol=0)
    assert not list(tmp_path.glob(".lights.csv*"))  # no temporary left behind
    # other column order and spaces
    p.write_text("weight, z, y, x\n0.5, 1, 0, 0\n")
    R = read_lights_csv(p)
    torch.testing.assert_close(R.directions, torch.tensor([[0, 0, 1.0]], dtype=torch.float64))


@pytest.mark.parametrize(
    "text,match",
    [
        ("", "empty"),
        ("a,b,c,d\n1,2,3,4\n", "header"),
        ("x,y,z,weight\n", "no LED rows"),
        ("x,y,z,weight\n1,0,0\n", "line 2: expected 4"),
        ("x,y,z,weight\n1,0,zero,1\n", "line 2: expected numbers"),
        ("x,y,z,weight\n1,0,0,1\n0,0,0,1\n", "line 3: direction"),
        ("x,y,z,weight\n1,0,0,-1\n", "weight must be >= 0"),
        ("x,y,z,weight\n1,0,0,inf\n", "finite"),
    ],
)
def test_lights_csv_errors(tmp_path, text, match):
    p = tmp_path / "lights.csv"
    p.write_text(text)
    with pytest.raises(CaptureError, match=match) as exc:
        read_lights_csv(p)
    assert exc.value.field == "lights" and exc.value.file == str(p)


def test_lights_csv_write_errors(tmp_path):
    with pytest.raises(CalibrationError):
        write_lights_csv(tmp_path / "l.csv", torch.ones(3, 3), torch.ones(2))
    with pytest.raises(CalibrationError):
        write_lights_csv(tmp_path / "l.csv", torch.ones(3, 3), -torch.ones(3))
    with pytest.raises(CaptureError, match="cannot read"):
        read_lights_csv(tmp_path / "missing.csv")
