import math

import torch

from roughtorch.statistics import (
    Eig2x2Symmetric,
    branchless_onb,
    eig2x2_symmetric,
    mean_and_covariance,
    rotate_minimal,
    safe_normalize,
    sign_normalize_axis,
    specular_normal,
    surface_tangent,
    tangent_frame,
)

from .conftest import tol


def _unit(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 3, generator=g, dtype=dtype)
    return v / v.norm(dim=-1, keepdim=True)


def test_eig2x2_against_eigh(device, dtype):
    g = torch.Generator().manual_seed(0)
    a, b, c = (torch.randn(500, generator=g, dtype=dtype).to(device) for _ in range(3))
    l1, l2, ct, st = eig2x2_symmetric(a, b, c)
    M = torch.stack([torch.stack([a, b], -1), torch.stack([b, c], -1)], -2)
    ref = torch.linalg.eigvalsh(M.double().cpu())
    t = tol(dtype)
    torch.testing.assert_close(l1.cpu().double(), ref[:, 1], rtol=t["rtol"], atol=10 * t["atol"])
    torch.testing.assert_close(l2.cpu().double(), ref[:, 0], rtol=t["rtol"], atol=10 * t["atol"])
    v = torch.stack([ct, st], -1)
    Mv = (M @ v[..., None])[..., 0]
    torch.testing.assert_close(Mv, l1[:, None] * v, rtol=t["rtol"], atol=20 * t["atol"])
    assert (l1 >= l2).all()
    # angle folded to (-pi/2, pi/2]
    ang = torch.atan2(st, ct)
    assert (ang > -math.pi / 2 - 1e-6).all() and (ang <= math.pi / 2 + 1e-6).all()
    torch.testing.assert_close(Eig2x2Symmetric()(a, b, c)[0], l1)


def test_eig2x2_diagonal_exact_and_isotropic():
    a = torch.tensor([0.09, 0.01, 0.04], dtype=torch.float64)
    c = torch.tensor([0.01, 0.09, 0.04], dtype=torch.float64)
    b = torch.zeros(3, dtype=torch.float64)
    l1, l2, ct, st = eig2x2_symmetric(a, b, c)
    torch.testing.assert_close(l1, torch.tensor([0.09, 0.09, 0.04], dtype=torch.float64), rtol=1e-15, atol=1e-17)
    torch.testing.assert_close(l2, torch.tensor([0.01, 0.01, 0.04], dtype=torch.float64), rtol=1e-14, atol=1e-17)
    assert ct[0] == 1 and st[0] == 0 and abs(ct[1]) < 1e-15 and abs(st[1]) == 1


def test_eig2x2_near_isotropy_is_stable_float32():
    # eigenvalues of nearly equal size: the m +- d formulation keeps the split; the smoothing of d at
    # isotropy (eps_d = 1e-6 in float32) biases a split of 2d = 1e-5 by eps_d^2/(2 d^2) = 2 % of d
    a = torch.tensor([1e-2 + 1e-5], dtype=torch.float32)
    c = torch.tensor([1e-2], dtype=torch.float32)
    b = torch.tensor([0.0], dtype=torch.float32)
    l1, l2, _, _ = eig2x2_symmetric(a, b, c)
    assert abs(float(l1 - l2) - 1e-5) < 0.05e-5
    # a split of 1e-3 is exact to float32 round-off
    l1, l2, _, _ = eig2x2_symmetric(a + 1e-3, b, c)
    assert abs(float(l1 - l2) - 1.01e-3) < 1e-8


def test_eig2x2_finite_gradients_at_isotropy():
    a = torch.tensor([0.04], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([0.0], dtype=torch.float64, requires_grad=True)
    c = torch.tensor([0.04], dtype=torch.float64, requires_grad=True)
    l1, l2, ct, st = eig2x2_symmetric(a, b, c)
    (l1 + 2 * l2 + ct + st).sum().backward()
    for t in (a, b, c):
        assert torch.isfinite(t.grad).all()
    # eigenvalues are even in the split: central differences agree with the symmetric sub-gradient
    assert torch.autograd.gradcheck(lambda a, b, c: eig2x2_symmetric(a, b, c)[:2], (a.detach().requires_grad_(), b.detach().requires_grad_(), c.detach().requires_grad_()))


def test_gradcheck_eig2x2_generic():
    g = torch.Generator().manual_seed(4)
    a, b, c = (torch.rand(6, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3))
    assert torch.autograd.gradcheck(eig2x2_symmetric, (a, b, c))


def test_onb_and_minimal_rotation(dtype):
    n = _unit(300, dtype=dtype)
    b1, b2 = branchless_onb(n)
    t = tol(dtype)
    one = torch.ones(300, dtype=dtype)
    torch.testing.assert_close((b1 * b1).sum(-1), one, **t)
    torch.testing.assert_close((b1 * b2).sum(-1), 0 * one, rtol=0, atol=10 * t["atol"])
    torch.testing.assert_close(torch.linalg.cross(b1, b2), n, rtol=t["rtol"], atol=10 * t["atol"])
    p, q = _unit(300, 1, dtype), _unit(300, 2, dtype)
    torch.testing.assert_close(rotate_minimal(p, p, q), q, rtol=t["rtol"], atol=100 * t["atol"])
    u = _unit(300, 3, dtype)
    # rotation preserves lengths and the axis k = p x q
    torch.testing.assert_close(rotate_minimal(u, p, q).norm(dim=-1), one, rtol=t["rtol"], atol=100 * t["atol"])


def test_tangent_frame_orthonormal_and_continuous():
    r = _unit(400, 5)
    r = torch.where(r[:, 2:] < -0.5, -r, r)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(400, 3)
    e1, e2 = tangent_frame(r, v, torch.tensor([0.0, 0, 1], dtype=torch.float64))
    for a, b in ((e1, e1), (e2, e2)):
        torch.testing.assert_close((a * b).sum(-1), torch.ones(400, dtype=torch.float64))
    for a, b in ((e1, e2), (e1, r), (e2, r)):
        torch.testing.assert_close((a * b).sum(-1), torch.zeros(400, dtype=torch.float64), rtol=0, atol=1e-12)
    # continuity: a small change of r gives a small change of the frame
    dr = r + 1e-6 * _unit(400, 6)
    dr = dr / dr.norm(dim=-1, keepdim=True)
    f1, _ = tangent_frame(dr, v, torch.tensor([0.0, 0, 1], dtype=torch.float64))
    assert (f1 - e1).norm(dim=-1).max() < 1e-4


def test_mean_covariance_and_zero_albedo():
    m0 = torch.tensor([2.0, 0.0], dtype=torch.float64)
    m1 = torch.tensor([[0.0, 0.0, 1.8], [0, 0, 0]], dtype=torch.float64)
    m2 = torch.diag_embed(torch.tensor([[0.1, 0.1, 1.8], [0, 0, 0]], dtype=torch.float64))
    mu, cov = mean_and_covariance(m0, m1, m2)
    torch.testing.assert_close(mu[0], torch.tensor([0, 0, 0.9], dtype=torch.float64))
    torch.testing.assert_close(cov[0].diagonal(), torch.tensor([0.05, 0.05, 0.9 - 0.81], dtype=torch.float64))
    assert torch.isfinite(mu).all() and (mu[1] == 0).all() and (cov[1] == 0).all()


def test_specular_normal_and_tangent_conventions():
    v = torch.tensor([[0.0, 0, 1]], dtype=torch.float64)
    n_true = torch.tensor([[math.sin(0.3), 0, math.cos(0.3)]], dtype=torch.float64)
    r = 2 * (n_true * v).sum(-1, keepdim=True) * n_true - v
    ns, _ = specular_normal(r, v)
    torch.testing.assert_close(ns, n_true)
    # a tangent is projected onto the surface and sign-normalised (first non-zero of x, y, z positive)
    t, _ = surface_tangent(torch.tensor([[0.0, -1.0, 0.0]], dtype=torch.float64), ns)
    torch.testing.assert_close(t, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))
    axes = torch.tensor([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0], [-0.6, 0.8, 0]], dtype=torch.float64)
    s = sign_normalize_axis(axes)
    assert s.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, -0.8, 0]]
    # unit and orthogonal to the normal
    tt, _ = surface_tangent(_unit(50, 9), ns.expand(50, 3))
    torch.testing.assert_close(tt.norm(dim=-1), torch.ones(50, dtype=torch.float64))
    torch.testing.assert_close((tt * ns).sum(-1), torch.zeros(50, dtype=torch.float64), rtol=0, atol=1e-12)


def test_safe_normalize_zero_vector_has_finite_gradient():
    v = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    u, n = safe_normalize(v)
    (u.sum() + n.sum()).backward()
    assert torch.isfinite(v.grad).all() and (u == 0).all()
