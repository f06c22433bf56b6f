import math

import pytest
import torch

from roughtorch.errors import PatternSetError, ShapeError
from roughtorch.moments import (
    MomentSolver,
    design_matrix,
    moments_from_unknowns,
    responses_from_moments,
    solve_moments,
    unknowns_from_moments,
)
from roughtorch.patterns import (
    GRADIENT_9,
    LIMITED_7,
    PAPER_ISOTROPIC_7,
    SH_9,
    LEDEmitter,
    PatternSet,
)

from .conftest import tol
from .lobes import gaussian_lobe, moments, polar_rule


def lambert_moments(rho, n):
    """Analytic moments of rho/pi max(0, n.w): M0 = rho, M1 = 2/3 rho n, M2 = rho/4 (I + n n^T)."""
    n = torch.as_tensor(n, dtype=torch.float64)
    n = n / n.norm()
    return rho, 2.0 / 3.0 * rho * n, rho / 4.0 * (torch.eye(3, dtype=torch.float64) + torch.outer(n, n))


def test_lambert_moments_by_independent_quadrature():
    # on the hemisphere around n the integrand is a polynomial in w: Gauss-Legendre is exact
    n = torch.tensor([0.2, -0.4, 0.8], dtype=torch.float64)
    n = n / n.norm()
    w, q = polar_rule(n, [1, 0, 0], n_theta=6, n_phi=8, cos_min=0.0)
    R = 0.7 / math.pi * (w @ n)
    m0, m1, m2 = moments(R, w, q)
    e0, e1, e2 = lambert_moments(0.7, n)
    torch.testing.assert_close(m0, torch.tensor(e0, dtype=torch.float64), rtol=1e-13, atol=0)
    torch.testing.assert_close(m1, e1, rtol=0, atol=1e-13)
    torch.testing.assert_close(m2, e2, rtol=0, atol=1e-13)


@pytest.mark.parametrize("names", [SH_9, GRADIENT_9, ("const", "x", "y", "z", "-x", "-y", "-z", "xx", "yy", "zz", "xy", "xz", "yz")])
def test_responses_match_direct_quadrature(names):
    # I_p = int E_p(w) R(w) dw computed directly, not through the moments
    ps = PatternSet.from_specs(names)
    n = torch.tensor([0.1, 0.3, 0.9], dtype=torch.float64)
    n = n / n.norm()
    w, q = polar_rule(n, [1, 0, 0], n_theta=6, n_phi=8, cos_min=0.0)
    R = 0.5 / math.pi * (w @ n)
    direct = (ps(w) * (q * R)[:, None]).sum(0)
    via = responses_from_moments(ps, *[torch.as_tensor(m, dtype=torch.float64) for m in lambert_moments(0.5, n)])
    torch.testing.assert_close(via, direct, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("names", [SH_9, GRADIENT_9, SH_9 + ("-x", "-y", "-z", "xx")])
def test_exact_recovery_lambert(names, device, dtype):
    ps = PatternSet.from_specs(names)
    e0, e1, e2 = lambert_moments(0.6, [0.3, -0.2, 0.9])
    I = responses_from_moments(ps, torch.tensor(e0, dtype=torch.float64), e1, e2)
    resp = I.reshape(1, -1, 1, 1, 1).to(device, dtype)
    m0, m1, m2 = MomentSolver(ps).to(device)(resp)
    t = tol(dtype)
    torch.testing.assert_close(m0[0, 0, 0, 0].cpu(), torch.tensor(e0, dtype=dtype), **t)
    torch.testing.assert_close(m1[0, 0, 0, 0].cpu(), e1.to(dtype), **t)
    torch.testing.assert_close(m2[0, 0, 0, 0].cpu(), e2.to(dtype), **t)


MIXED = ("const", "sh:1,-1", "sh:1,0", "sh:1,1", "xx", "yy", "sh:2,-2", "xz", "sh:2,-1", "-x", "-z")


@pytest.mark.parametrize("names", [SH_9, GRADIENT_9, MIXED])
def test_exact_recovery_anisotropic_lobe_on_discrete_rule(names):
    # moments of a quadrature-integrated lobe and the responses from the same discrete measure:
    # recovery is exact to round-off for any set that determines the 9 unknowns
    r = torch.tensor([0.3, 0.2, 0.9], dtype=torch.float64)
    r = r / r.norm()
    w, q = polar_rule([0, 0, 1], [1, 0, 0], n_theta=96, n_phi=96)
    R = gaussian_lobe(w, r, torch.linalg.cross(r, torch.tensor([0.0, 0, 1], dtype=torch.float64)) / 0.36055512754639896, 0.3, 0.1)
    m0, m1, m2 = moments(R, w, q)
    ps = PatternSet.from_specs(names)
    direct = (ps(w) * (q * R)[:, None]).sum(0)
    x0, x1, x2 = solve_moments(direct.reshape(1, -1, 1, 1, 1), ps)
    torch.testing.assert_close(x0[0, 0, 0, 0], m0, rtol=1e-11, atol=0)
    torch.testing.assert_close(x1[0, 0, 0, 0], m1, rtol=0, atol=1e-12)
    torch.testing.assert_close(x2[0, 0, 0, 0], m2, rtol=0, atol=1e-12)


def test_least_squares_with_redundant_conditions_averages_noise():
    # forward + reverse gradients: the solution is the least-squares one (pseudo-inverse), and it
    # reduces the noise gain of M1 relative to forward gradients only
    fwd = MomentSolver(PatternSet.from_specs(GRADIENT_9))
    both = MomentSolver(PatternSet.from_specs(GRADIENT_9 + ("-x", "-y", "-z")))
    for k in ("M1_x", "M1_y", "M1_z"):
        assert both.noise_gain[k] < fwd.noise_gain[k]
    D = design_matrix(both.patterns)
    torch.testing.assert_close(both.operator, torch.linalg.pinv(D))
    assert both.rank == 9 and math.isfinite(both.condition_number)


@pytest.mark.parametrize(
    "names, missing",
    [
        (("const", "x", "y", "xx", "yy", "xy", "xz", "yz"), ["M1_z (no first-order condition along z)"]),
        (("const", "x", "y", "z", "xx", "xy", "xz", "yz"), ["M2_yy (no second-order condition along y)", "M2_zz"]),
        (("const", "x", "y", "z", "xx", "zz", "xz"), ["M2_xy (no second-order condition for xy)", "M2_yz"]),
        (PAPER_ISOTROPIC_7, ["M2_xy (no second-order condition for xy)", "M2_yz (no second-order condition for yz)"]),
        (("x", "y", "z"), ["M0 (no constant-like condition"]),
    ],
)
def test_rank_refusal_names_what_is_missing(names, missing):
    with pytest.raises(PatternSetError) as err:
        MomentSolver(PatternSet.from_specs(names))
    for m in missing:
        assert m in str(err.value)


def test_partial_requirements():
    iso = MomentSolver(PatternSet.from_specs(PAPER_ISOTROPIC_7), require=("M0", "M1_x", "M1_y", "M1_z"))
    assert iso.determined["M2_zz"] and iso.determined["M2_xz"] and iso.determined["M2_xx"]
    assert not iso.determined["M2_xy"] and not iso.determined["M2_yz"]
    lim = MomentSolver(PatternSet.from_specs(LIMITED_7), require=("M0", "M1_x", "M1_y", "M2_xx", "M2_yy"))
    assert not lim.determined["M1_z"] and lim.determined["M2_zz"]
    with pytest.raises(PatternSetError):
        MomentSolver(PatternSet.from_specs(LIMITED_7), require=("M0", "bogus"))


def test_unknowns_round_trip():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 9, generator=g, dtype=torch.float64)
    m0, m1, m2 = moments_from_unknowns(x)
    torch.testing.assert_close(unknowns_from_moments(m1, m2), x)
    torch.testing.assert_close(m0, m2.diagonal(dim1=-2, dim2=-1).sum(-1))
    torch.testing.assert_close(m2, m2.transpose(-1, -2))


def test_led_stage_sums_are_solved_like_integrals():
    # on a discrete stage the responses are sum_i weight_i E(l_i) R(l_i); the same operator recovers the
    # discrete moments exactly
    leds = LEDEmitter(torch.randn(150, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64))
    n = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    R = 0.8 / math.pi * (leds.directions @ n).clamp_min(0)
    ps = PatternSet.from_specs(SH_9)
    I = (leds.drive(ps) * (leds.weights * R)).sum(-1)
    m0, m1, m2 = solve_moments(I.reshape(1, -1, 1, 1, 1), ps)
    e0, e1, e2 = moments(R, leds.directions, leds.weights)
    torch.testing.assert_close(m0[0, 0, 0, 0], e0)
    torch.testing.assert_close(m1[0, 0, 0, 0], e1)
    torch.testing.assert_close(m2[0, 0, 0, 0], e2)


def test_shapes_batch_and_module_equals_function(device, dtype):
    ps = PatternSet.from_specs(SH_9)
    g = torch.Generator().manual_seed(0)
    resp = torch.rand(2, 9, 3, 4, 5, generator=g, dtype=dtype).to(device)
    solver = MomentSolver(ps).to(device)
    a = solver(resp)
    b = solve_moments(resp, ps)
    assert a[0].shape == (2, 3, 4, 5) and a[1].shape == (2, 3, 4, 5, 3) and a[2].shape == (2, 3, 4, 5, 3, 3)
    for u, v in zip(a, b):
        torch.testing.assert_close(u, v)
    # each batch element and pixel is solved independently
    one = solver(resp[1:2, :, :, 2:3, 1:2])
    torch.testing.assert_close(one[2][0, :, 0, 0], a[2][1, :, 2, 1])
    with pytest.raises(ShapeError):
        solver(resp[:, :8])
    with pytest.raises(ShapeError):
        solver(resp.to(torch.int64))


def test_gradcheck_solver():
    ps = PatternSet.from_specs(GRADIENT_9 + ("-x",))
    solver = MomentSolver(ps)
    resp = torch.rand(1, 10, 1, 2, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda r: solver(r)[2], (resp,))
