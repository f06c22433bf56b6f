"""Second-order statistics of a reflectance lobe: mean, covariance, frames, 2x2 eigensolve, tangents.

From the moments of a pixel's specular reflectance function (paper eqs. 1-6)::

    albedo = M0,   mu = M1 / M0,   Sigma = M2 / M0 - mu mu^T            (eq. 3 on the sphere)

The reflection vector is ``r = mu / |mu|`` (Ma et al. 2007).  The paper rotates the second-order SH
responses into a frame whose Z is ``r`` (§3); for the quadratic-polynomial formulation this rotation is
exactly ``R Sigma R^T``, and its upper-left 2x2 block is ``E^T Sigma E`` for an orthonormal pair
``E = [e1, e2]`` orthogonal to ``r``.  Its eigenvalues are ``sigma_u^2 >= sigma_v^2`` (eq. 8) and its
major eigenvector is the lobe's major axis (§5.2).

Two layouts, one implementation
    Every function takes vectors either as ``(..., 3)`` tensors or as ``(x, y, z)`` tuples of equally
    shaped tensors (:data:`Vec3`, "structure of arrays"), and returns the layout it was given.  Symmetric
    3x3 matrices are ``(..., 3, 3)`` tensors or packed :data:`Sym3` tuples ``(xx, yy, zz, xy, xz, yz)``
    (the order of the moment solver's unknowns).  The math is written once, on components: the
    estimator's per-pixel path calls it with tuples of contiguous ``(B, N)`` rows, which keeps every
    operation a plain elementwise pass over contiguous memory (no stack/unbind/permute on 5-D tensors)
    and exports to ONNX as the same elementwise graph.

Conventions: stage frame, directions pointing away from the surface.  The pair ``(e1, e2)`` is built by
the minimal rotation taking a fixed reference axis to the view vector and then the view vector to ``r``;
it is continuous over an image except where ``r = -v`` (grazing reflections, masked).  Tangent
directions are axial (defined up to sign): they are sign-normalised so that the first component of
(x, y, z) that is not ~0 is positive.

All functions are branch-free tensor code (``torch.where`` instead of Python conditionals), so they
export to ONNX and have finite gradients everywhere, including exactly isotropic lobes, where the
eigenvalue split ``d = sqrt(((a - c)/2)^2 + b^2)`` is 0 (its gradient is taken as 0, the symmetric
sub-gradient, as PyTorch3D's ``_sqrt_positive_part`` does).

References:
    Ghosh, A., Chen, T., Peers, P., Wilson, C. A., Debevec, P. (2009). Estimating Specular Roughness and
    Anisotropy from Second Order Spherical Gradient Illumination. Computer Graphics Forum 28(4).
    Ma, W.-C., Hawkins, T., Peers, P., Chabert, C.-F., Weiss, M., Debevec, P. (2007). Rapid Acquisition of
    Specular and Diffuse Normal Maps from Polarized Spherical Gradient Illumination. EGSR.
    Duff, T., Burgess, J., Christensen, P., et al. (2017). Building an Orthonormal Basis, Revisited. JCGT 6(1).
"""
from __future__ import annotations

import math
import sys

import torch
from torch import Tensor, nn

__all__ = [
    "Vec3",
    "Sym3",
    "cross",
    "dot",
    "safe_sqrt",
    "root",
    "step",
    "exporting",
    "blend",
    "clamp_nan",
    "finite_or_zero",
    "at_least",
    "safe_normalize",
    "safe_atan2",
    "mean_and_covariance",
    "branchless_onb",
    "rotate_minimal",
    "incidence_frame",
    "tangent_frame",
    "project_2x2",
    "eig2x2_symmetric",
    "Eig2x2Symmetric",
    "principal_axis_2x2",
    "specular_normal",
    "surface_tangent",
    "halfvector_tangent",
    "sign_normalize_axis",
    "luminance",
    "REC709_LUMINANCE",
]

Vec3 = tuple[Tensor, Tensor, Tensor]
"""A 3-vector as its components ``(x, y, z)``, each a tensor of the same (broadcastable) shape."""
Sym3 = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]
"""A symmetric 3x3 matrix packed as ``(xx, yy, zz, xy, xz, yz)``."""
VecLike = Tensor | Vec3

REC709_LUMINANCE = (0.2126, 0.7152, 0.0722)
"""Rec. 709 / sRGB luminance weights of linear R, G, B (used to combine channels for geometry)."""

_SPLIT_EPS = {torch.float64: 1e-9, torch.float32: 1e-6}
_SQRT_TINY = {dt: torch.finfo(dt).tiny ** 0.5 for dt in (torch.float64, torch.float32, torch.float16, torch.bfloat16)}
"""Offset that makes the zero vector of :func:`_half_angle` the unit ``(1, 0)``: its square is still normal."""


# ----------------------------------------------------------------------------------------- layouts
def _c(v: VecLike) -> Vec3:
    """Components of a vector given as ``(..., 3)`` tensor or ``Vec3``."""
    return tuple(v.unbind(-1)) if isinstance(v, Tensor) else tuple(v)  # type: ignore[return-value]


def _like(v: Vec3, like: VecLike):
    """Return ``v`` in the layout of ``like``."""
    return torch.stack(v, -1) if isinstance(like, Tensor) else v


def _sym(m: Tensor | Sym3) -> Sym3:
    if isinstance(m, Tensor):
        return (m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], m[..., 0, 1], m[..., 0, 2], m[..., 1, 2])
    return tuple(m)  # type: ignore[return-value]


def _sym_like(s: Sym3, like) -> Tensor | Sym3:
    if not isinstance(like, Tensor):
        return s
    xx, yy, zz, xy, xz, yz = s
    return torch.stack([torch.stack([xx, xy, xz], -1), torch.stack([xy, yy, yz], -1),
                        torch.stack([xz, yz, zz], -1)], -2)


def _dot(a: Vec3, b: Vec3) -> Tensor:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _scale(s: Tensor, a: Vec3) -> Vec3:
    return (s * a[0], s * a[1], s * a[2])


def _comb(s: Tensor, a: Vec3, t: Tensor, b: Vec3) -> Vec3:
    """``s a + t b``."""
    return (s * a[0] + t * b[0], s * a[1] + t * b[1], s * a[2] + t * b[2])


def _tiny(x: Tensor) -> float:
    return torch.finfo(x.dtype).tiny


# ----------------------------------------------------------------------------------------- algebra
def cross(a: VecLike, b: VecLike) -> VecLike:
    """Cross product, broadcasting (component form: plain elementwise ops in ONNX).

    Example:
        >>> cross(torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]))
        tensor([0., 0., 1.])
    """
    return _like(_cross(_c(a), _c(b)), a if isinstance(a, Tensor) else b)


def dot(a: VecLike, b: VecLike, keepdim: bool = False) -> Tensor:
    """Dot product over the vector components, broadcasting (``keepdim`` for ``(..., 3)`` tensors).

    Example:
        >>> dot(torch.tensor([1.0, 2, 3]), torch.tensor([4.0, 5, 6]))
        tensor(32.)
    """
    if isinstance(a, Tensor) and isinstance(b, Tensor):
        return (a * b).sum(-1, keepdim=keepdim)
    d = _dot(_c(a), _c(b))
    return d[..., None] if keepdim else d


def exporting() -> bool:
    """Whether the code runs under graph export (``torch.export`` / ``torch.onnx.export``), where a few
    primitives take the form that the exported runtime executes fastest (same values; :func:`step`).

    ``torch.onnx`` is asked only once something has imported it (no export can run before): importing it
    for the question cost a fit 20-80 ms in its first tiles.

    Example:
        >>> exporting()
        False
    """
    if torch.compiler.is_exporting():
        return True
    onnx = sys.modules.get("torch.onnx")
    return onnx is not None and onnx.is_in_onnx_export()


_STEP_SCALE = 2.0 ** 100  # applied twice: the smallest positive float32 (2^-149) becomes 2^51 >= 1


def step(u: Tensor) -> Tensor:
    """``1.0`` where ``u > 0``, else ``0.0``, in ``u``'s dtype, with zero gradient.

    The per-pixel chain builds its masks with this instead of comparisons: on the CPU a comparison (a
    bool tensor) and ``torch.where`` cost 3-5 times a multiply, and a float mask blends with one.  NaN
    stays NaN, eager and exported, so a statistic that overflowed makes its pixel's reason NaN, which the
    estimator reports as ill-conditioned.  Eager: ``ceil(clip(u, 0, 1))``, the cost of the former
    ``sign(max(u, 0))``, which turned NaN into 0 (``torch.sign(nan)`` is 0), so that eager and exported
    graphs flagged such pixels differently;
    exported: ``clip(u * 2^100 * 2^100, 0, 1)``, the same values (every positive float, denormals
    included, scales to at least 1; infinities clip; NaN propagates through onnxruntime's ``Clip``),
    because onnxruntime's ``Sign`` costs ~6x its ``Mul`` or ``Clip`` (32 steps were 9 % of the estimator
    graph's time) and its ``Ceil`` 1.4x a ``Mul``.

    Example:
        >>> step(torch.tensor([-1.0, 0.0, 2.0, 1e-45, float("inf"), float("nan")]))
        tensor([0., 0., 1., 1., 1., nan])
    """
    if exporting():
        return torch.clamp(u * _STEP_SCALE * _STEP_SCALE, 0.0, 1.0)
    return torch.ceil(torch.clamp(u, 0.0, 1.0))


def at_least(x: Tensor, lo: float) -> Tensor:
    """``max(x, lo)`` with NaN kept NaN and ``+inf`` kept ``+inf``, eager and exported alike.

    Eager ``clamp_min``; exported ``Clip(x, lo, +inf)``: onnxruntime's ``Clip`` without a maximum clamps
    ``+inf`` to the largest float, so an overflowed ``|v|^2`` came out as 3.4e38 instead of infinity and
    :func:`safe_normalize` returned a tiny non-zero "unit" vector where eager torch returns 0 and masks the
    pixel (a diffuse normal of length 13 at responses of 1e21, reported valid).

    Example:
        >>> at_least(torch.tensor([-1.0, 2.0, float("inf"), float("nan")]), 0.5)
        tensor([0.5000, 2.0000,    inf,    nan])
    """
    if exporting():
        return torch.clamp(x, lo, math.inf)
    return torch.clamp_min(x, lo)


def clamp_nan(x: Tensor, lo: float, hi: float) -> Tensor:
    """``x`` clamped to ``[lo, hi]`` with NaN -> ``lo``: a table coordinate that is always on the grid (a NaN
    one, e.g. from a diverged iterate, reads the first node instead of an undefined index).

    Eager ``nan_to_num(x, nan=lo).clamp(lo, hi)``; exported ``where(x == x, x, lo).clamp(lo, hi)``, the same
    values (an infinity clamps to a bound either way), one ``Where`` where ``nan_to_num`` exports as some twenty
    nodes: the mapping's graph has ~200 such coordinates (its table look-ups, unrolled over the Newton steps);
    the coverage look-ups and the Rice split's table (:func:`roughtorch.uncertainty.split.rice_factors`) too.

    Example:
        >>> clamp_nan(torch.tensor([float("nan"), -1.0, 0.5, float("inf")]), 0.0, 2.0)
        tensor([0.0000, 0.0000, 0.5000, 2.0000])
    """
    if exporting():
        return torch.where(x == x, x, lo).clamp(lo, hi)
    return torch.nan_to_num(x, nan=lo).clamp(lo, hi)


def finite_or_zero(t: Tensor) -> Tensor:
    """``t`` with NaN and +-inf sent to 0 (integer tensors unchanged): the safety net of the contract that no
    output value is NaN or Inf (a no-op on valid maps; the pixels it touches carry a reason flag).

    Eager ``nan_to_num``; exported one ``Where`` on ``t * 0 == 0`` (false for NaN and +-inf), the same
    values: onnxruntime runs ``nan_to_num``'s export as nine nodes, three of them ``Where``.

    Example:
        >>> finite_or_zero(torch.tensor([1.5, float("nan"), float("inf"), -float("inf")]))
        tensor([1.5000, 0.0000, 0.0000, 0.0000])
    """
    if not torch.is_floating_point(t):
        return t
    if exporting():
        return torch.where(t * 0.0 == 0.0, t, 0.0)
    return torch.nan_to_num(t, nan=0.0, posinf=0.0, neginf=0.0)


def blend(mask: Tensor, a: Tensor, b: Tensor | float) -> Tensor:
    """``a`` where the float ``mask`` is 1, ``b`` where it is 0 (``b + mask (a - b)``; as ``torch.where``
    for finite values, without a bool tensor).

    Example:
        >>> blend(torch.tensor([1.0, 0.0]), torch.tensor([2.0, 2.0]), torch.tensor([5.0, 5.0]))
        tensor([2., 5.])
    """
    return b + mask * (a - b)


def root(x: Tensor) -> Tensor:
    """``sqrt(x)`` for ``x > 0`` as ``x * rsqrt(x)`` (within 1.5 ulp), so that eager torch and the exported
    ONNX graph give the same bits.

    torch's CPU ``sqrt`` and onnxruntime's ``Sqrt`` differ in the last bit for about 0.6 % of float32
    values, while ``torch.rsqrt`` and its export (``Reciprocal(Sqrt(x))``) agree exactly (measured on
    1e5 random values); a last-bit difference in a normal is enough to move a pixel across a threshold of
    the mapping's inversion, so the 2x2 eigensolve uses this form.  (:func:`safe_sqrt` keeps ``torch.sqrt``:
    the ``x * rsqrt(x)`` form broke the polarizer-series separation of the exported LED-stage pipeline graph,
    ``tests/test_export_pipeline.py``; not understood yet.)  ``x`` must be positive: callers clamp
    it to ``sqrt(tiny)`` (1e-19 in float32), where the derivative ``x^-1.5 / 2`` of ``rsqrt`` is still
    finite, so a masked-out branch contributes a zero gradient, not ``0 * inf``.

    Example:
        >>> root(torch.tensor([4.0, 2.0]))
        tensor([2.0000, 1.4142])
    """
    return x * torch.rsqrt(x)


def safe_sqrt(x: Tensor) -> Tensor:
    """``sqrt(max(x, 0))`` with gradient 0 (not inf/NaN) at and below 0.

    Example:
        >>> safe_sqrt(torch.tensor([4.0, -1.0]))
        tensor([2., 0.])
    """
    return torch.sqrt(at_least(x, _SQRT_TINY.get(x.dtype, 1e-19))) * step(x)


def safe_normalize(v: VecLike, eps: float | None = None) -> tuple[VecLike, Tensor]:
    """Unit vector and norm of ``v``; the unit vector is 0 where ``|v| <= eps``.

    ``eps`` defaults to ``finfo(dtype).eps``.  Gradients are finite everywhere.

    Example:
        >>> safe_normalize(torch.tensor([3.0, 0.0, 4.0]))
        (tensor([0.6000, 0.0000, 0.8000]), tensor(5.))
    """
    c = _c(v)
    n2 = _dot(c, c)
    e = torch.finfo(n2.dtype).eps if eps is None else eps
    inv = torch.rsqrt(at_least(n2, e * e)) * step(n2 - e * e)
    n = n2 * inv
    return _like(_scale(inv, c), v), n


def safe_atan2(y: Tensor, x: Tensor) -> Tensor:
    """``atan2(y, x)`` in (-pi, pi], 0 with zero gradient at ``x = y = 0``.

    Examples:
        >>> safe_atan2(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0]))  # pi/4, and 0 at the origin
        tensor([0.7854, 0.0000])
    """
    ok = (x * x + y * y) > _tiny(x)
    return torch.where(ok, torch.atan2(torch.where(ok, y, 0.0), torch.where(ok, x, 1.0)), 0.0)


def mean_and_covariance(m0: Tensor, m1: VecLike, m2: Tensor | Sym3) -> tuple[VecLike, Tensor | Sym3]:
    """Mean ``mu = M1 / M0`` and covariance ``Sigma = M2 / M0 - mu mu^T`` (eq. 3).

    ``m1`` is ``(..., 3)`` or :data:`Vec3`; ``m2`` is ``(..., 3, 3)`` or packed :data:`Sym3`; the outputs
    follow.  Where ``M0 <= tiny`` both are 0 (the caller masks such pixels as "M0 <= 0").

    Example:
        >>> mu, cov = mean_and_covariance(torch.tensor(2.0), torch.tensor([0.0, 0, 1.8]), torch.diag(torch.tensor([0.02, 0.02, 1.96])))
        >>> mu, cov.diagonal()
        (tensor([0.0000, 0.0000, 0.9000]), tensor([0.0100, 0.0100, 0.1700]))
    """
    inv = at_least(m0, _tiny(m0)).reciprocal() * step(m0 - _tiny(m0))
    mx, my, mz = _scale(inv, _c(m1))
    xx, yy, zz, xy, xz, yz = _sym(m2)
    cov = (xx * inv - mx * mx, yy * inv - my * my, zz * inv - mz * mz,
           xy * inv - mx * my, xz * inv - mx * mz, yz * inv - my * mz)
    return _like((mx, my, mz), m1), _sym_like(cov, m2)


def _sym_apply(s: Sym3, u: Vec3) -> Vec3:
    xx, yy, zz, xy, xz, yz = s
    return (xx * u[0] + xy * u[1] + xz * u[2], xy * u[0] + yy * u[1] + yz * u[2], xz * u[0] + yz * u[1] + zz * u[2])


# ----------------------------------------------------------------------------------------- frames
def branchless_onb(n: VecLike) -> tuple[VecLike, VecLike]:
    """Orthonormal ``(b1, b2)`` with ``(b1, b2, n)`` right-handed (Duff et al. 2017, branchless ONB).

    Example:
        >>> b1, b2 = branchless_onb(torch.tensor([0.0, 0.0, 1.0]))
        >>> b1.abs(), b2.abs()
        (tensor([1., 0., 0.]), tensor([0., 1., 0.]))
    """
    x, y, z = _c(n)
    s = 1.0 - 2.0 * step(-z)  # sign(z), +1 at z = 0
    a = -1.0 / (s + z)
    b = x * y * a
    b1 = (1.0 + s * x * x * a, s * b, -s * x)
    b2 = (b, s + y * y * a, -y)
    return _like(b1, n), _like(b2, n)


def _rotation(p: Vec3, q: Vec3) -> tuple[Vec3, Tensor, Tensor]:
    """``(k, c, 1/(1+c))`` of the minimal rotation taking unit ``p`` to unit ``q`` (0 where ``c ~ -1``)."""
    k = _cross(p, q)
    c = _dot(p, q)
    den = 1.0 + c
    ok = den > torch.finfo(c.dtype).eps
    return k, c, torch.where(ok, 1.0 / torch.where(ok, den, 1.0), 0.0)


def _rotate(rot: tuple[Vec3, Tensor, Tensor], u: Vec3) -> Vec3:
    k, c, inv = rot
    ku = _cross(k, u)
    s = _dot(k, u) * inv
    return (c * u[0] + ku[0] + s * k[0], c * u[1] + ku[1] + s * k[1], c * u[2] + ku[2] + s * k[2])


def rotate_minimal(u: VecLike, p: VecLike, q: VecLike) -> VecLike:
    """Apply the minimal rotation taking unit ``p`` to unit ``q`` to vectors ``u`` (Rodrigues form).

    ``R u = c u + k x u + k (k . u) / (1 + c)`` with ``k = p x q``, ``c = p . q``; defined for ``c > -1``
    (where ``1 + c`` is tiny the last term is dropped: such pixels are masked upstream).

    Example:
        >>> rotate_minimal(torch.tensor([1.0, 0, 0]), torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]))
        tensor([0., 1., 0.])
    """
    return _like(_rotate(_rotation(_c(p), _c(q)), _c(u)), u)


def tangent_frame(r: VecLike, view: VecLike, reference: VecLike) -> tuple[VecLike, VecLike]:
    """A continuous orthonormal pair ``(e1, e2)`` orthogonal to the unit reflection vector ``r``.

    Args:
        r: unit reflection vectors.
        view: unit view vectors of the same pixels.
        reference: a unit axis (e.g. the camera's mean view direction), broadcastable, whose branchless ONB
            is carried to ``view`` and then to ``r`` by minimal rotations.

    Example:
        >>> z = torch.tensor([0.0, 0.0, 1.0])
        >>> tangent_frame(z, z, z)
        (tensor([1., 0., 0.]), tensor([0., 1., 0.]))
    """
    if isinstance(reference, Tensor) and isinstance(view, Tensor):
        reference = reference.expand_as(view)
    ref, vc = _c(reference), _c(view)
    b1, b2 = branchless_onb(ref)
    to_view, to_r = _rotation(ref, vc), _rotation(vc, _c(r))
    e1, e2 = _rotate(to_r, _rotate(to_view, b1)), _rotate(to_r, _rotate(to_view, b2))
    return _like(e1, r), _like(e2, r)


def project_2x2(cov: Tensor | Sym3, e1: VecLike, e2: VecLike) -> tuple[Tensor, Tensor, Tensor]:
    """Entries ``(a, b, c)`` of the 2x2 block ``[[e1.S.e1, e1.S.e2], [e2.S.e1, e2.S.e2]]`` of ``cov``.

    Examples:
        >>> S = torch.diag(torch.tensor([0.01, 0.04, 0.09]))
        >>> project_2x2(S, torch.tensor([0.0, 1, 0]), torch.tensor([0.0, 0, 1]))  # the (y, z) block
        (tensor(0.0400), tensor(0.), tensor(0.0900))
    """
    u, w = _c(e1), _c(e2)
    s = _sym(cov)
    s1, s2 = _sym_apply(s, u), _sym_apply(s, w)
    return _dot(u, s1), _dot(w, s1), _dot(w, s2)


def eig2x2_symmetric(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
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

    Example:
        >>> eig2x2_symmetric(torch.tensor([0.01]), torch.tensor([0.0]), torch.tensor([0.04]))[:2]
        (tensor([0.0400]), tensor([0.0100]))
    """
    h = 0.5 * (a - c)
    m = 0.5 * (a + c)
    x = h * h + b * b
    eps_d = _SPLIT_EPS.get(a.dtype, 1e-3)
    d = x * torch.rsqrt(x + eps_d * eps_d)
    ct, st = _half_angle(h, b, x)
    return m + d, m - d, ct, st


def _half_angle(h: Tensor, b: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """``(cos t, sin t)`` of ``t = atan2(b, h) / 2`` in (-pi/2, pi/2] (``x = h^2 + b^2``), without trigonometry.

    The unit major eigenvector of ``[[h, b], [b, -h]]`` is ``(h + d, b)`` normalised for ``h >= 0`` and
    ``(|b|, sign(b) (d - h))`` for ``h < 0`` (``d = sqrt(x)``; the two are parallel, and each choice adds
    numbers of one sign, so neither cancels), with ``sign(0) = +1`` (``t = pi/2`` for ``b = 0``, ``h < 0``;
    ``atan2`` would give ``-pi/2`` for ``b = -0.0``: the same axis, opposite sign).  At ``h = b = 0`` the
    result is ``(1, 0)`` (``t = 0``), with zero gradient.  On the CPU this costs a third of ``atan2`` +
    ``cos`` + ``sin``; every op exports to ONNX.
    """
    d = root(at_least(x, _SQRT_TINY.get(x.dtype, 1e-19)))
    right = 1.0 - step(-h)  # h >= 0
    u = blend(right, h + d, b.abs()) + _SQRT_TINY.get(h.dtype, 1e-19)
    w = blend(right, b, (1.0 - 2.0 * step(-b)) * (d - h))
    inv = torch.rsqrt(u * u + w * w)
    return u * inv, w * inv


def principal_axis_2x2(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """The major eigenvector ``(cos t, sin t)`` of ``[[a, b], [b, c]]`` alone (as :func:`eig2x2_symmetric`,
    ``t = atan2(b, (a - c)/2) / 2`` in (-pi/2, pi/2], 0 at isotropy), without the eigenvalues.

    Example:
        >>> ct, st = principal_axis_2x2(torch.tensor([0.01]), torch.tensor([0.0]), torch.tensor([0.04]))
        >>> ct.abs() < 1e-6, st
        (tensor([True]), tensor([1.]))
    """
    h = 0.5 * (a - c)
    return _half_angle(h, b, h * h + b * b)


class Eig2x2Symmetric(nn.Module):
    """Module form of :func:`eig2x2_symmetric`.

    Examples:
        >>> lam1, lam2, ct, st = Eig2x2Symmetric()(torch.tensor([0.03]), torch.tensor([0.01]), torch.tensor([0.03]))
        >>> lam1, lam2, ct, st  # [[3, 1], [1, 3]] / 100: eigenvalues 0.04, 0.02, major axis at 45 degrees
        (tensor([0.0400]), tensor([0.0200]), tensor([0.7071]), tensor([0.7071]))
    """

    def forward(self, a: Tensor, b: Tensor, c: Tensor):
        return eig2x2_symmetric(a, b, c)


def specular_normal(r: VecLike, view: VecLike) -> tuple[VecLike, Tensor]:
    """``normalize(r + v)`` and ``|r + v|`` (0 where ``r = -v``; Ma et al. 2007).

    Example:
        >>> specular_normal(torch.tensor([0.0, 0, 1]), torch.tensor([0.0, 0, 1]))
        (tensor([0., 0., 1.]), tensor(2.))
    """
    rc, vc = _c(r), _c(view)
    n, length = safe_normalize((rc[0] + vc[0], rc[1] + vc[1], rc[2] + vc[2]))
    return _like(n, r if isinstance(r, Tensor) else view), length


def sign_normalize_axis(t: VecLike, tol: float = 1e-6) -> VecLike:
    """Flip axial directions so the first of (x, y, z) with ``|t_i| > tol`` is positive.

    Example:
        >>> sign_normalize_axis(torch.tensor([-0.6, 0.8, 0.0]))
        tensor([ 0.6000, -0.8000, -0.0000])
    """
    x, y, z = _c(t)
    use_x = step(x.abs() - tol)
    use_y = step(y.abs() - tol)
    lead = blend(use_x, x, blend(use_y, y, z))
    s = 1.0 - 2.0 * step(-lead)  # -1 where lead < 0, else 1 (a float mask: no boolean kernels either)
    return _like(_scale(s, (x, y, z)), t)


def surface_tangent(axis: VecLike, normal: VecLike) -> tuple[VecLike, Tensor]:
    """Map a lobe axis to the surface: project onto the plane orthogonal to ``normal``, normalise, sign-normalise.

    Returns the unit tangent and the projected length (0 where the axis is along the normal).

    Example:
        >>> surface_tangent(torch.tensor([1.0, 0, 1]), torch.tensor([0.0, 0, 1]))
        (tensor([1., 0., 0.]), tensor(1.))
    """
    a, n = _c(axis), _c(normal)
    an = _dot(a, n)
    proj = (a[0] - an * n[0], a[1] - an * n[1], a[2] - an * n[2])
    t, length = safe_normalize(proj, eps=1e-6)
    return _like(sign_normalize_axis(t), axis), length


def incidence_frame(normal: VecLike, view: VecLike) -> dict:
    """Orthonormal frames of the specular normal's plane of incidence, for the surface and the mirror lobe.

    With ``n`` the unit specular normal and ``v`` the unit view vector, ``vn = v . n``, the in-plane surface
    direction ``p = normalize(v - vn n)`` and ``q = n x p`` span the surface plane.  The mirror direction
    ``w = 2 (v . h) h - v`` moves under a small tilt ``dh`` of the half vector in the surface plane by
    ``dw = L dh = 2 vn dh + 2 (v . dh) n``; ``L`` maps ``q`` to ``2 vn q`` and ``p`` to
    ``2 (vn p + |v - vn n| n)``, a vector of length 2.  So ``w1 = vn p + |v - vn n| n`` and ``q`` are an
    orthonormal pair orthogonal to the reflection vector ``r = 2 vn n - v`` in which ``L = diag(2, 2 vn)``:
    the w-space block of the lobe's covariance in ``(w1, q)`` pulls back to the surface through a diagonal
    map (:func:`halfvector_tangent`).  Where ``v = n`` exactly (``p`` undefined) the Duff basis of ``n``
    stands in; any basis gives the same eigenvalues and axes, so this choice only fixes the arbitrary axis
    reported for exactly isotropic lobes.

    Returns:
        dict of ``p``, ``q``, ``w1`` (vectors in the layout of ``normal``) and ``vn`` (the cosine ``v . n``).

    Example:
        >>> f = incidence_frame(torch.tensor([0.0, 0, 1]), torch.tensor([0.6, 0, 0.8]))
        >>> f["p"], f["w1"], f["vn"]
        (tensor([1., 0., 0.]), tensor([0.8000, 0.0000, 0.6000]), tensor(0.8000))
    """
    n, v = _c(normal), _c(view)
    vn = _dot(v, n)
    p, length = safe_normalize((v[0] - vn * n[0], v[1] - vn * n[1], v[2] - vn * n[2]), eps=1e-12)
    b1, _ = branchless_onb(n)
    use = step(length)
    p = tuple(blend(use, a, b) for a, b in zip(p, b1))
    q = _cross(n, p)
    w1 = _comb(vn, p, length, n)
    return {"p": _like(p, normal), "q": _like(q, normal), "w1": _like(w1, normal), "vn": vn}


def halfvector_tangent(a: Tensor, b: Tensor, c: Tensor, frame: dict) -> VecLike:
    """Surface tangent from the w-space covariance block pulled back through the mirror reflection.

    ``(a, b, c)`` is the lobe's w-space covariance block in the :func:`incidence_frame` basis ``(w1, q)``,
    where the map from half-vector tilts on the surface to mirror-direction changes is ``L = diag(2, 2 vn)``
    (basis ``(p, q)`` of the surface plane).  The half-vector covariance ``L^-1 S L^-T`` is proportional to
    ``[[a vn^2, b vn], [b vn, c]]`` (scaled by ``4 vn^2``; the scale does not move the axes, so nothing is
    divided); its major axis, expressed in ``(p, q)``, is the surface tangent to first order in the lobe
    width.  At normal view ``L = 2 I`` and this equals the w-space axis projected onto the surface
    (:func:`surface_tangent`); at oblique views it undoes the foreshortening of the lobe along the plane of
    incidence, which the projection leaves in.

    Returns:
        the unit tangent (sign-normalised, layout of ``frame["p"]``).

    Examples:
        >>> f = incidence_frame(torch.tensor([0.0, 0, 1]), torch.tensor([0.6, 0, 0.8]))  # p = x, q = y, vn = 0.8
        >>> halfvector_tangent(torch.tensor(0.01), torch.tensor(0.0), torch.tensor(0.04), f).round(decimals=6)
        tensor([0., 1., 0.])
        >>> # w-space major along w1 (0.04 > 0.03), but 0.04 vn^2 = 0.0256 < 0.03: the surface tangent is q
        >>> halfvector_tangent(torch.tensor(0.04), torch.tensor(0.0), torch.tensor(0.03), f).round(decimals=6)
        tensor([0., 1., 0.])
    """
    vn = frame["vn"]
    ct, st = principal_axis_2x2(a * vn * vn, b * vn, c)
    p = frame["p"]
    return _like(sign_normalize_axis(_comb(ct, _c(p), st, _c(frame["q"]))), p)


def luminance(x: Tensor, dim: int, weights=REC709_LUMINANCE) -> Tensor:
    """Weighted channel sum along ``dim`` (Rec. 709 for 3 channels, the mean otherwise; identity for 1).

    Example:
        >>> luminance(torch.tensor([[1.0, 0.0, 0.0]]), 1)
        tensor([0.2126])
    """
    C = x.shape[dim]
    if C == 1:
        return x.select(dim, 0)
    w = torch.as_tensor(weights if C == 3 else [1.0 / C] * C, dtype=torch.float64).to(x)
    shape = [1] * x.dim()
    shape[dim] = C
    return (x * w.reshape(shape)).sum(dim)
