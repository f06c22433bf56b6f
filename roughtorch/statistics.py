"""Second-order statistics of a reflectance lobe: mean, covariance, frames, 2x2 eigensolve, tangents.

From the moments of a pixel's specular reflectance function (paper eqs. 1-6)::

    albedo = M0,   mu = M1 / M0,   Sigma = M2 / M0 - mu mu^T            (eq. 3 on the sphere)

The reflection vector is ``r = mu / |mu|`` (Ma et al. 2007).  The paper rotates the second-order SH
responses into a frame whose Z is ``r`` (§3); for the quadratic-polynomial formulation this rotation is
exactly ``R Sigma R^T``, and its upper-left 2x2 block is ``E^T Sigma E`` for an orthonormal pair
``E = [e1, e2]`` orthogonal to ``r``.  Its eigenvalues are ``sigma_u^2 >= sigma_v^2`` (eq. 8) and its
major eigenvector is the lobe's major axis (§5.2: "the local X and Y orientations with the largest
anisotropy").

Conventions: vectors in the last dimension ``(..., 3)``; matrices ``(..., 3, 3)``; stage frame, directions
pointing away from the surface.  The pair ``(e1, e2)`` is built by the minimal rotation taking a fixed
reference axis to the view vector and then the view vector to ``r``; it is continuous over an image except
where ``r = -v`` (grazing reflections, masked).  Tangent directions are axial (defined up to sign): they
are sign-normalised so that the first component of (x, y, z) that is not ~0 is positive.

All functions are branch-free tensor code (``torch.where`` instead of Python conditionals), so they
export to ONNX and have finite gradients everywhere, including exactly isotropic lobes, where the
eigenvalue split ``d = sqrt(((a - c)/2)^2 + b^2)`` is 0 (its gradient is taken as 0, the symmetric
sub-gradient, as PyTorch3D's ``_sqrt_positive_part`` does).
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = [
    "cross",
    "dot",
    "safe_sqrt",
    "safe_normalize",
    "safe_atan2",
    "mean_and_covariance",
    "branchless_onb",
    "rotate_minimal",
    "tangent_frame",
    "project_2x2",
    "eig2x2_symmetric",
    "Eig2x2Symmetric",
    "specular_normal",
    "surface_tangent",
    "halfvector_tangent",
    "sign_normalize_axis",
    "luminance",
    "REC709_LUMINANCE",
]

REC709_LUMINANCE = (0.2126, 0.7152, 0.0722)
"""Rec. 709 / sRGB luminance weights of linear R, G, B (used to combine channels for geometry)."""


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last dimension, broadcasting (component form: faster than
    ``torch.linalg.cross`` with expanded inputs on CPU, and plain elementwise ops in ONNX)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


def dot(a: torch.Tensor, b: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Dot product over the last dimension, broadcasting."""
    return (a * b).sum(-1, keepdim=keepdim)


def _tiny(x: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(torch.finfo(x.dtype).tiny, dtype=x.dtype, device=x.device)


_SPLIT_EPS = {torch.float64: 1e-9, torch.float32: 1e-6}


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, 0))`` with gradient 0 (not inf/NaN) at and below 0."""
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, 1.0)), 0.0)


def safe_normalize(v: torch.Tensor, eps: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit vector and norm of ``v`` ``(..., 3)``; the unit vector is 0 where ``|v| <= eps``.

    ``eps`` defaults to ``finfo(dtype).eps``-scale.  Gradients are finite everywhere.
    """
    n2 = (v * v).sum(-1, keepdim=True)
    e = torch.finfo(v.dtype).eps if eps is None else eps
    ok = n2 > e * e
    n = torch.sqrt(torch.where(ok, n2, 1.0))
    unit = torch.where(ok, v / n, 0.0)
    return unit, torch.where(ok, n, 0.0)[..., 0]


def safe_atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``atan2(y, x)`` in (-pi, pi], 0 with zero gradient at ``x = y = 0``."""
    ok = (x * x + y * y) > _tiny(x)
    return torch.where(ok, torch.atan2(torch.where(ok, y, 0.0), torch.where(ok, x, 1.0)), 0.0)


def mean_and_covariance(
    m0: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``mu = M1 / M0`` ``(..., 3)`` and covariance ``Sigma = M2 / M0 - mu mu^T`` ``(..., 3, 3)``.

    Where ``M0 <= tiny`` both are 0 (the caller masks such pixels as "M0 <= 0").
    """
    ok = m0 > _tiny(m0)
    inv = torch.where(ok, 1.0 / torch.where(ok, m0, 1.0), 0.0)
    mu = m1 * inv[..., None]
    cov = m2 * inv[..., None, None] - mu[..., :, None] * mu[..., None, :]
    return mu, cov


def branchless_onb(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal ``(b1, b2)`` with ``(b1, b2, n)`` right-handed (Duff et al. 2017, branchless ONB)."""
    x, y, z = n.unbind(-1)
    s = torch.where(z >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (s + z)
    b = x * y * a
    b1 = torch.stack([1.0 + s * x * x * a, s * b, -s * x], -1)
    b2 = torch.stack([b, s + y * y * a, -y], -1)
    return b1, b2


def rotate_minimal(u: torch.Tensor, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Apply the minimal rotation taking unit ``p`` to unit ``q`` to vectors ``u`` (Rodrigues form).

    ``R u = c u + k x u + k (k . u) / (1 + c)`` with ``k = p x q``, ``c = p . q``; defined for ``c > -1``
    (where ``1 + c`` is tiny the result is taken as ``-u`` reflected about ``p``'s plane: masked upstream).
    """
    k = cross(p, q)
    c = dot(p, q, keepdim=True)
    den = 1.0 + c
    ok = den > torch.finfo(u.dtype).eps
    inv = torch.where(ok, 1.0 / torch.where(ok, den, 1.0), 0.0)
    return c * u + cross(k, u) + k * (dot(k, u, keepdim=True) * inv)


def tangent_frame(
    r: torch.Tensor, view: torch.Tensor, reference: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A continuous orthonormal pair ``(e1, e2)`` orthogonal to the unit reflection vector ``r``.

    Args:
        r: ``(..., 3)`` unit reflection vectors.
        view: ``(..., 3)`` unit view vectors of the same pixels.
        reference: ``(3,)`` or broadcastable unit axis (e.g. the camera's mean view direction), whose
            branchless ONB is carried to ``view`` and then to ``r`` by minimal rotations.
    """
    ref = reference.expand_as(view)
    b1, b2 = branchless_onb(ref)
    v1, v2 = rotate_minimal(b1, ref, view), rotate_minimal(b2, ref, view)
    return rotate_minimal(v1, view, r), rotate_minimal(v2, view, r)


def project_2x2(cov: torch.Tensor, e1: torch.Tensor, e2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entries ``(a, b, c)`` of the 2x2 block ``[[e1.S.e1, e1.S.e2], [e2.S.e1, e2.S.e2]]`` of ``cov``."""
    s1 = (cov @ e1[..., None])[..., 0]
    s2 = (cov @ e2[..., None])[..., 0]
    return (e1 * s1).sum(-1), (e2 * s1).sum(-1), (e2 * s2).sum(-1)


def eig2x2_symmetric(
    a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closed-form eigensolve of ``[[a, b], [b, c]]``.

    Returns ``(lam1, lam2, cos_t, sin_t)`` with ``lam1 >= lam2`` and ``(cos_t, sin_t)`` the unit major
    eigenvector, ``t = atan2(b, (a - c) / 2) / 2`` folded into (-pi/2, pi/2].

    Stability: ``lam = m +- d`` with ``m = (a + c)/2`` and ``d = sqrt(h^2 + b^2)``, ``h = (a - c)/2``,
    never subtracts nearly equal large numbers (unlike the characteristic polynomial) and is accurate to
    round-off for diagonal inputs.  At isotropy (``d = 0``) ``sqrt`` has an infinite derivative and the
    eigenvalues a cone singularity; ``d`` is therefore evaluated as ``x / sqrt(x + eps_d^2)`` with
    ``x = h^2 + b^2`` and ``eps_d`` = 1e-9 in float64, 1e-6 in float32 (above the round-off of ``Sigma``,
    whose entries come from differences of O(1) moments), which differs from ``sqrt(x)`` by a relative
    ``eps_d^2 / (2x)`` (5e-7 of ``d`` at ``d = 1e-6`` in float64, 5e-5 at ``d = 1e-4`` in float32, i.e.
    eigenvalue errors of 5e-13 and 5e-9) and has the symmetric sub-gradient 0 at isotropy, also a
    round-off distance away from it, so float64 gradcheck passes there.
    The axis is undefined at isotropy and reported as ``t = 0`` with zero gradient.
    """
    h = 0.5 * (a - c)
    m = 0.5 * (a + c)
    x = h * h + b * b
    # d = x / sqrt(x + eps_d^2) equals sqrt(x) to a relative eps_d^2 / (2 x) and is smooth at x = 0, so the
    # eigenvalues keep a well-defined gradient at (and at round-off distance from) isotropy.  eps_d is
    # absolute (variances of unit directions are <= 1) and sits well above the round-off of Sigma.
    eps_d = _SPLIT_EPS.get(a.dtype, 1e-3)
    d = x / torch.sqrt(x + eps_d * eps_d)
    t = 0.5 * safe_atan2(b, h)
    return m + d, m - d, torch.cos(t), torch.sin(t)


class Eig2x2Symmetric(nn.Module):
    """Module form of :func:`eig2x2_symmetric`."""

    def forward(self, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
        return eig2x2_symmetric(a, b, c)


def specular_normal(r: torch.Tensor, view: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``normalize(r + v)`` ``(..., 3)`` and ``|r + v|`` (0 where ``r = -v``; Ma et al. 2007)."""
    return safe_normalize(r + view)


def sign_normalize_axis(t: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
    """Flip axial directions so the first of (x, y, z) with ``|t_i| > tol`` is positive."""
    x, y, z = t.unbind(-1)
    # float-valued selections: onnxruntime's CPU Where has no boolean kernel
    sx, sy, sz = (torch.where(c < 0, -1.0, 1.0).to(t.dtype) for c in (x, y, z))
    s = torch.where(x.abs() > tol, sx, torch.where(y.abs() > tol, sy, sz))
    return t * s[..., None]


def surface_tangent(axis: torch.Tensor, normal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Map a lobe axis to the surface: project onto the plane orthogonal to ``normal``, normalise, sign-normalise.

    Returns the unit tangent ``(..., 3)`` and the projected length (0 where the axis is along the normal).
    """
    proj = axis - (axis * normal).sum(-1, keepdim=True) * normal
    t, n = safe_normalize(proj, eps=1e-6)
    return sign_normalize_axis(t), n


def halfvector_tangent(
    a: torch.Tensor,
    b: torch.Tensor,
    c: torch.Tensor,
    e1: torch.Tensor,
    e2: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    reference: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface tangent from the w-space covariance block pulled back through the mirror reflection.

    A small tilt ``dh`` of the half vector in the surface plane (orthogonal to ``normal``) moves the mirror
    direction ``w = 2 (v . h) h - v`` by ``dw = 2 (v . n) dh + 2 (v . dh) n``, which lies in the plane
    orthogonal to ``r``.  With ``J`` the 2x2 matrix of this map from a continuous basis ``(t1, t2)`` of the
    surface plane to ``(e1, e2)``, the half-vector covariance is ``J^-1 S J^-T`` for the w-space block ``S``;
    its major axis is the surface tangent to first order in the lobe width.  At normal view ``J = 2 I`` and
    this equals the projection of :func:`surface_tangent`; at oblique views it undoes the foreshortening of
    the lobe along the plane of incidence, which the projection leaves in.  ``adj(J)`` replaces ``J^-1``
    (the scale does not move the axes), so nothing is divided.

    Args:
        a, b, c: ``(...)`` entries of ``S`` in the basis ``(e1, e2)`` orthogonal to ``r``.
        normal: ``(..., 3)`` unit specular normal; view: ``(..., 3)``; reference: axis for the surface basis.
    Returns:
        unit tangent ``(..., 3)`` (sign-normalised) and the major/minor ratio of the pulled-back covariance's
        eigenvalue split (0 at isotropy).
    """
    t1, t2 = tangent_frame(normal, view, reference)
    vn = (view * normal).sum(-1, keepdim=True)

    def dw(t):
        return 2.0 * vn * t + 2.0 * (view * t).sum(-1, keepdim=True) * normal

    d1, d2 = dw(t1), dw(t2)
    p, q = (e1 * d1).sum(-1), (e1 * d2).sum(-1)
    r, s = (e2 * d1).sum(-1), (e2 * d2).sum(-1)
    # adj(J) = [[s, -q], [-r, p]];  S' = adj(J) S adj(J)^T
    u11, u12, u21, u22 = s, -q, -r, p
    w11 = u11 * a + u12 * b
    w12 = u11 * b + u12 * c
    w21 = u21 * a + u22 * b
    w22 = u21 * b + u22 * c
    A = w11 * u11 + w12 * u12
    B = w11 * u21 + w12 * u22
    C = w21 * u21 + w22 * u22
    l1, l2, ct, st = eig2x2_symmetric(A, B, C)
    t = ct[..., None] * t1 + st[..., None] * t2
    return sign_normalize_axis(t), l1 - l2


def luminance(x: torch.Tensor, dim: int, weights=REC709_LUMINANCE) -> torch.Tensor:
    """Weighted channel sum along ``dim`` (Rec. 709 for 3 channels; identity for 1 channel)."""
    C = x.shape[dim]
    if C == 1:
        return x.select(dim, 0)
    w = torch.as_tensor(weights if C == 3 else [1.0 / C] * C, dtype=torch.float64).to(x)
    shape = [1] * x.dim()
    shape[dim] = C
    return (x * w.reshape(shape)).sum(dim)
