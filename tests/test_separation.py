import math

import pytest
import torch

from roughtorch.errors import ShapeError
from roughtorch.separation import (
    PolarizerSeriesFit,
    SeparatePair,
    fit_polarizer_series,
    separate_max_min,
    separate_pair,
)


def _scene(dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    D = torch.rand(2, 3, 4, 5, generator=g, dtype=dtype)
    S = torch.rand(2, 3, 4, 5, generator=g, dtype=dtype)
    return D, S


def malus(D, S, theta_deg, phi=0.0):
    """Ideal polarizer at theta over specular polarized at phi: D/2 + S cos^2(theta - phi)."""
    th = math.radians(theta_deg)
    return D / 2 + S * math.cos(th - phi) ** 2


def test_pair_identities(dtype):
    D, S = _scene(dtype)
    par, cross = malus(D, S, 0), malus(D, S, 90)
    s, d = separate_pair(par, cross)
    torch.testing.assert_close(s, S)
    torch.testing.assert_close(d, D)
    s2, d2 = SeparatePair()(par, cross)
    torch.testing.assert_close(s2, s)
    with pytest.raises(ShapeError):
        separate_pair(par, cross[:, :1])


@pytest.mark.parametrize("angles", [(0, 60, 120), (0, 45, 90, 135), (10, 50, 95, 130, 170)])
def test_series_fit_recovers_malus_law(angles):
    D, S = _scene()
    phi = 0.3
    series = torch.stack([malus(D, S, a, phi) for a in angles], 1)
    out = fit_polarizer_series(series, angles)
    torch.testing.assert_close(out["specular"], S)
    torch.testing.assert_close(out["diffuse"], D)
    torch.testing.assert_close(out["angle"], torch.full_like(D, phi))
    assert out["residual"].max() < 1e-12
    mod = PolarizerSeriesFit(angles)
    torch.testing.assert_close(mod(series)["specular"], out["specular"])


def test_series_fit_least_squares_beats_max_min_on_coarse_angles():
    # with the specular polarization angle between the sampled angles, max/min underestimates S
    D, S = _scene()
    angles = (0, 45, 90, 135)
    series = torch.stack([malus(D, S, a, math.radians(22.5)) for a in angles], 1)
    s_mm, _ = separate_max_min(series)
    s_ls = fit_polarizer_series(series, angles)["specular"]
    assert (s_ls - S).abs().max() < 1e-12
    assert (s_mm - S).abs().max() > 0.05


def test_series_needs_three_distinct_angles():
    with pytest.raises(ShapeError):
        PolarizerSeriesFit([0, 90])
    with pytest.raises(ShapeError):
        PolarizerSeriesFit([0, 180, 90])  # 0 and 180 are the same polarizer
    with pytest.raises(ShapeError):
        PolarizerSeriesFit([0, 45, 90])(torch.zeros(1, 4, 2, 2))


def test_series_residual_measures_misfit():
    D, S = _scene()
    angles = (0, 45, 90, 135)
    series = torch.stack([malus(D, S, a) for a in angles], 1)
    series[:, 1] += 0.1
    # one of four samples off by 0.1; each point has leverage 3/4 in the 3-parameter fit, so the residual
    # vector has norm 0.1 * sqrt(1/4) and its RMS over 4 samples is 0.025
    res = fit_polarizer_series(series, angles)["residual"]
    torch.testing.assert_close(res, torch.full_like(res, 0.025))
