"""Closed-form Jacobians (:mod:`roughtorch.uncertainty.jacobians`) against forward-mode autodiff.

Tolerance: 1e-9 relative (measured ~1e-13; the estimator's eigen-split regularisation eps_d = 1e-9 changes
the eigenvalues' gradients by ~eps_d^2 / split^2).
"""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.estimator import full_statistics
from roughtorch.statistics import branchless_onb, cross
from roughtorch.uncertainty import (
    autodiff_jacobian,
    full_gradients,
    isotropic_gradients,
    limited_gradients,
    normal_variance,
)


# ----------------------------------------------------------------------------------------- gradients
def _lobe_unknowns(view_angle_deg: float, n: int = 40) -> tuple[torch.Tensor, tuple]:
    """Luminance unknowns of anisotropic lobes around the mirror directions of random normals (float64)."""
    g = torch.Generator().manual_seed(1)
    a = math.radians(view_angle_deg)
    v = torch.tensor([math.sin(a), 0.0, math.cos(a)], dtype=torch.float64).expand(n, 3)
    nrm = torch.nn.functional.normalize(v + 0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    r = 2 * (nrm * v).sum(-1, keepdim=True) * nrm - v
    e1 = torch.nn.functional.normalize(torch.linalg.cross(r, torch.randn(n, 3, generator=g, dtype=torch.float64)), dim=-1)
    e2 = torch.linalg.cross(r, e1)
    su = 0.05 + 0.2 * torch.rand(n, generator=g, dtype=torch.float64)
    sv = su * (0.3 + 0.6 * torch.rand(n, generator=g, dtype=torch.float64))
    k = 0.9
    outer = lambda p, q: p[:, :, None] * q[:, None, :]
    m2 = (su**2)[:, None, None] * outer(e1, e1) + (sv**2)[:, None, None] * outer(e2, e2) + k * k * outer(r, r)
    m2 = m2 / m2.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None]
    x = torch.stack([k * r[:, 0], k * r[:, 1], k * r[:, 2], m2[:, 0, 0], m2[:, 1, 1], m2[:, 2, 2], m2[:, 0, 1],
                     m2[:, 0, 2], m2[:, 1, 2]], 0)[None]
    return x, tuple(c[None] for c in v.unbind(-1))


@pytest.mark.parametrize("view_angle", [0.0, 35.0])
def test_closed_form_gradients_match_autodiff(view_angle):
    x, v = _lobe_unknowns(view_angle)
    G, val = full_gradients(x, v)

    def fn(xx):
        st = full_statistics(xx, v)
        return torch.stack([st["sigma_u"] ** 2, st["variance_minor"], *st["specular_normal"], *st["tangent"]], 1)

    J = autodiff_jacobian(fn, x)
    st = full_statistics(x, v)
    scale = J.abs().amax()
    assert torch.allclose(G[:, 0], J[:, 0], atol=1e-9 * scale)
    assert torch.allclose(G[:, 1], J[:, 1], atol=1e-9 * scale)
    for i, t in enumerate(branchless_onb(st["specular_normal"])):
        want = sum(J[:, 2 + k] * t[k][:, None] for k in range(3))
        assert torch.allclose(G[:, 3 + i], want, atol=1e-9 * scale)
    m = cross(st["specular_normal"], st["tangent"])  # rotation of the tangent about the normal
    want = sum(J[:, 5 + k] * m[k][:, None] for k in range(3))
    assert torch.allclose(G[:, 2] / val["split"][:, None], want, atol=1e-9 * scale)
    # the off-diagonal row: rotation of the w-space axis about r times lam1 - lam2
    Ja = autodiff_jacobian(lambda xx: torch.stack(full_statistics(xx, v)["axis"], 1), x)
    u2 = cross(st["reflection"], st["axis"])
    want = sum(Ja[:, k] * u2[k][:, None] for k in range(3)) * (st["sigma_u"] ** 2 - st["variance_minor"])[:, None]
    assert torch.allclose(G[:, 5], want, atol=1e-8 * scale)


@pytest.mark.parametrize("method, option", [("isotropic", None), ("isotropic", (0.0, 1.0, 0.0)),
                                            ("isotropic", (0.6, 0.0, 0.8)), ("limited", True),
                                            ("limited", False)])
@pytest.mark.parametrize("view_angle", [0.0, 35.0])
def test_single_variance_gradients_match_autodiff(method, option, view_angle):
    """isotropic (no axis, the paper's y axis, an oblique axis) and limited (with / without M1_z) closed forms
    against forward-mode autodiff of the estimator's statistics, float64: 1e-9 relative (measured ~1e-15)."""
    from roughtorch.estimator import isotropic_statistics, limited_statistics

    x, v = _lobe_unknowns(view_angle)
    if method == "isotropic":
        axis = None if option is None else torch.tensor(option, dtype=torch.float64)
        G, val = isotropic_gradients(x, v, axis)
        stats = lambda xx: isotropic_statistics(xx, v, axis)
    else:
        G, val = limited_gradients(x, v, option)
        stats = lambda xx: limited_statistics(xx, v, has_mz=option)
    J = autodiff_jacobian(lambda xx: torch.stack([stats(xx)["variance_minor"] if method == "isotropic"
                                                  else stats(xx)["sigma_u"] ** 2, *stats(xx)["specular_normal"]], 1), x)
    st = stats(x)
    assert torch.allclose(val["var"], st["sigma_u"] ** 2, rtol=1e-12)
    scale = J.abs().amax()
    assert torch.allclose(G[:, 0], J[:, 0], atol=1e-9 * scale)
    for i, t in enumerate(branchless_onb(st["specular_normal"])):
        assert torch.allclose(G[:, 1 + i], sum(J[:, 1 + k] * t[k][:, None] for k in range(3)), atol=1e-9 * scale)


@pytest.mark.parametrize("view_angle", [0.0, 35.0])
def test_normal_variance_trace_form_equals_the_rows(view_angle):
    """The trace form of the two normal rows' summed variance (what the propagation evaluates) equals
    ``g_1^T C g_1 + g_2^T C g_2`` of the rows themselves, for a random SPD ``Cov(M1)``: 1e-12 (float64)."""
    x, v = _lobe_unknowns(view_angle)
    N = x.shape[-1]
    g = torch.Generator().manual_seed(5)
    A = torch.randn(N, 3, 3, generator=g, dtype=torch.float64)
    C = A @ A.transpose(1, 2) + 0.1 * torch.eye(3, dtype=torch.float64)  # (N, 3, 3)
    entries = tuple(C[:, i, j][None] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    for fn, rows in ((lambda n: full_gradients(x, v, normal=n), (3, 4)),
                     (lambda n: isotropic_gradients(x, v, None, normal=n), (1, 2)),
                     (lambda n: isotropic_gradients(x, v, torch.tensor([0.0, 1.0, 0.0]), normal=n), (1, 2))):
        G, _ = fn(True)
        Gn = G[0, list(rows), :3]  # (2, 3, N): the rows over M1 (zero elsewhere)
        assert (G[0, list(rows), 3:] == 0).all()
        want = torch.einsum("kin,nij,kjn->n", Gn, C, Gn)
        G4, val4 = fn(False)
        assert G4.shape[1] == G.shape[1] - 2
        st = val4["statistics"]
        got = normal_variance(entries, st["reflection"], st["specular_normal"], val4["normal_scale"])[0]
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-12 * float(want.abs().max()))
