"""The eigenvalue split's Rice law (:mod:`roughtorch.uncertainty.split`)."""
from __future__ import annotations

import math

import pytest
import torch


def test_rice_factors_exact_and_monte_carlo():
    """The split's Rice factors: against the exact Bessel forms (torch.special; 1e-4: the table's linear
    interpolation, measured ~1e-5) and 400k Gaussian draws (sampling error of a variance ~0.2 %: 1 %
    tolerance); the limits 2 - pi / 2 at 0 and 1 at large x."""
    from roughtorch.uncertainty.split import rice_factors

    x = torch.linspace(0.0, 8.0, 161, dtype=torch.float64)
    z = x * x / 4
    i0, i1 = torch.special.i0e(z), torch.special.i1e(z)
    mu = math.sqrt(math.pi / 2) * ((1 + 2 * z) * i0 + 2 * z * i1)
    rho, kappa = rice_factors(x)
    assert torch.allclose(rho, 2 + x * x - mu * mu, atol=1e-4)
    assert torch.allclose(kappa, math.sqrt(math.pi / 8) * x * (i0 + i1), atol=1e-4)
    assert float(rho[0]) == pytest.approx(2 - math.pi / 2, abs=1e-6)
    assert float(rice_factors(torch.tensor(100.0))[0]) == pytest.approx(1.0, abs=1e-4)
    edge = torch.stack(rice_factors(torch.tensor([float("nan"), float("inf"), -1.0])))
    assert torch.isfinite(edge).all() and (edge >= 0).all() and (edge <= 1).all()
    g = torch.Generator().manual_seed(3)
    for xv in (0.0, 1.0, 3.0, 10.0):
        e = torch.randn(2, 400_000, generator=g, dtype=torch.float64)
        d = torch.hypot(xv + e[0], e[1])
        r, k = rice_factors(torch.tensor(xv, dtype=torch.float64))
        assert float(d.var()) == pytest.approx(float(r), rel=0.01)
        assert float(((xv + e[0]) / d).mean()) == pytest.approx(float(k), abs=0.01)  # Stein: E cos(phi)
