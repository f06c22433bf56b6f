"""Closed-form Jacobians of the estimator's statistics with respect to the 9 luminance unknowns.

Every function takes unknown rows ``x (B, 9, N)`` (:data:`roughtorch.moments.UNKNOWNS` order
``[M1_x, M1_y, M1_z, M2_xx, M2_yy, M2_zz, M2_xy, M2_xz, M2_yz]``) and unit view rows ``v`` and returns
``(G, values)``: ``G (B, k, 9, N)`` gradient rows of ``k`` outputs (named in the docstring, in order) and
the values the standard errors need.  Only elementwise ops and stacks (ONNX-exportable, no loops over
pixels); the estimator's own statistics functions are called for the values, so the rows are the
gradients of exactly what the estimator computes.  The tests compare every row with forward-mode autodiff
(:func:`autodiff_jacobian`) of :mod:`roughtorch.estimator`'s statistics.

Notation (module :mod:`roughtorch.uncertainty`): ``M0 = tr M2``, ``mu = M1 / M0``,
``Sigma = M2 / M0 - mu mu^T``, ``r = M1 / |M1|`` and ``dr = P_r dM1 / |M1|`` with ``P_r = I - r r^T``,
``n = normalize(r + v)`` and ``dn = P_n dr / |r + v|``.  A unit vector's perturbation lies in the plane
orthogonal to it, so a normal's error is given along an orthonormal pair ``t_1, t_2`` orthogonal to ``n``
(two rows: radians).

- ``full``: eigenvalue ``lam_i`` of the block of ``Sigma`` orthogonal to ``r``, axis ``u_i``:
  ``dlam_i = (u_i^T dM2 u_i - lam_i dM0 - 2 (u_i . dM1)(u_i^T M2 r) / |M1|) / M0`` (Magnus & Neudecker
  ch. 8, the tilt of the plane included); the half-vector tangent's rotation about ``n`` from the
  perturbation of ``T = P_n P_r Sigma P_r P_n`` (:func:`full_gradients`).
- ``isotropic`` without an axis: ``var = (tr Sigma - r^T Sigma r) / 2 = (1 - q) / 2`` with
  ``q = r^T M2 r / M0`` (``tr M2 / M0 = 1``, ``mu`` parallel to ``r``), so
  ``dvar = -(r^T dM2 r - q dM0 + 2 (P_r M2 r) . dM1 / |M1|) / (2 M0)``.
- ``isotropic`` with axis ``a``: ``d = normalize(a x r)`` is orthogonal to ``mu``, so
  ``var = d^T M2 d / M0`` and ``dvar = (d^T dM2 d - var dM0 + 2 (P_d M2 d) . (a x dr)) / M0`` with
  ``dd = P_d (a x dr) / |a x r|``; ``w . (a x dr) = dr . (w x a)``.
- ``limited`` (paper eq. 9): ``var = (M2_xx + M2_yy) / (2 M0) - (M1_x^2 + M1_y^2) / (2 M0^2)``; the
  direction ``mu' = (mu_x, mu_y, mu_z)`` with ``mu_z = M1_z / M0`` or ``sqrt(1 - mu_xx - mu_yy)``.
- roughness ``sigma = sqrt(var)``: ``dsigma = dvar / (2 sigma)``.
"""
from __future__ import annotations

import threading

import torch
from torch import Tensor

from ..estimator import full_statistics, isotropic_statistics, limited_statistics
from ..statistics import (
    Vec3,
    branchless_onb,
    cross,
    dot,
    safe_normalize,
)
from ..threads import Workspace

__all__ = ["autodiff_jacobian", "full_gradients", "isotropic_gradients", "limited_gradients", "normal_rows",
           "normal_variance"]


def _pack_outer(u: Vec3, w: Vec3) -> list[Tensor]:
    """Gradient of ``u^T M2 w`` with respect to the packed ``(xx, yy, zz, xy, xz, yz)`` unknowns."""
    return [u[0] * w[0], u[1] * w[1], u[2] * w[2], u[0] * w[1] + u[1] * w[0], u[0] * w[2] + u[2] * w[0],
            u[1] * w[2] + u[2] * w[1]]


def _sym_mv(s, u: Vec3) -> Vec3:
    xx, yy, zz, xy, xz, yz = s
    return (xx * u[0] + xy * u[1] + xz * u[2], xy * u[0] + yy * u[1] + yz * u[2], xz * u[0] + yz * u[1] + zz * u[2])


def _proj(r: Vec3, y: Vec3) -> Vec3:
    """``P_r y = y - (y . r) r``."""
    k = dot(r, y)
    return tuple(a - k * b for a, b in zip(y, r))


def _inv(t: Tensor, floor: float | None = None) -> Tensor:
    """``1 / t`` where ``t > floor`` (default the dtype's tiny), else 0."""
    f = torch.finfo(t.dtype).tiny if floor is None else floor
    ok = t > f
    return torch.where(ok, 1.0 / torch.where(ok, t, 1.0), 0.0)


def _quadratic_rows(u: Vec3, w: Vec3, value: Tensor, m1_rows: Vec3, inv0: Tensor) -> list[Tensor]:
    """9 rows: ``m1_rows`` (the ``M1`` part) then those of ``(u^T dM2 w - value dM0) / M0``."""
    g2 = _pack_outer(u, w)
    return [*m1_rows] + [(t - value if i < 3 else t) * inv0 for i, t in enumerate(g2)]


def normal_rows(r: Vec3, n: Vec3, scale: Tensor) -> list[list[Tensor]]:
    """Rows of ``t_i . dn`` over the direction ``d`` whose normalisation is ``r``: ``P_r t_i * scale``.

    ``scale = 1 / (|d| |r + v|)``; ``t_1, t_2`` = :func:`~roughtorch.statistics.branchless_onb` of ``n``.
    Returns two lists of 3 rows (the gradient with respect to ``d``).

    Examples:
        >>> one, zero = torch.ones(1), torch.zeros(1)
        >>> rows = normal_rows((zero, zero, one), (zero, zero, one), torch.full((1,), 0.5))  # r = n = z
        >>> [[float(c) + 0.0 for c in row] for row in rows]  # P_r t_i / 2 with t_1, t_2 spanning the xy plane
        [[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]
    """
    return [[c * scale for c in _proj(r, t)] for t in branchless_onb(n)]


def normal_variance(C: Tensor, r: Vec3, n: Vec3, scale: Tensor) -> Tensor:
    """``Var(t_1 . dn) + Var(t_2 . dn)`` of the normal rows (:func:`normal_rows` over ``M1``) in one trace:
    ``sum_i (P_r t_i)(P_r t_i)^T = P_r - m m^T`` with ``m = P_r n`` (``t_1, t_2, n`` orthonormal), so the sum
    is ``scale^2 (tr C - r^T C r - m^T C m)``.

    ``C``: the 6 entries ``(xx, xy, xz, yy, yz, zz)`` of ``Cov(M1)`` as a tuple of rows.

    Examples:
        >>> one, zero = torch.ones(1), torch.zeros(1)
        >>> C = (one, zero, zero, one, zero, one)  # Cov(M1) = I
        >>> normal_variance(C, (zero, zero, one), (zero, zero, one), 0.5 * one).tolist()  # 2 rows of 0.5^2
        [0.5]
    """
    xx, xy, xz, yy, yz, zz = C

    def quad(a):
        return (a[0] * a[0] * xx + a[1] * a[1] * yy + a[2] * a[2] * zz
                + 2.0 * (a[0] * a[1] * xy + a[0] * a[2] * xz + a[1] * a[2] * yz))

    return (xx + yy + zz - quad(r) - quad(_proj(r, n))).clamp_min(0.0) * scale * scale


def _m1_normal(r: Vec3, n: Vec3, len1: Tensor, lrv: Tensor) -> list[list[Tensor]]:
    """Normal rows over the 9 unknowns when ``r = normalize(M1)`` (zero outside ``M1``)."""
    z = torch.zeros_like(len1)
    rows = normal_rows(r, n, _inv(len1) * _inv(lrv, 1e-6))
    return [[*row, z, z, z, z, z, z] for row in rows]


def _stack(rows: list[list[Tensor]], workspace: Workspace | None = None) -> Tensor:
    """``k`` lists of 9 ``(B, N)`` rows -> ``(B, k, 9, N)`` (one copy; into ``workspace``'s ``"G"`` buffer)."""
    B, N = rows[0][0].shape
    out = None if workspace is None else workspace.take("G", (B, len(rows) * 9, N), rows[0][0])
    return torch.stack([t.expand(B, N) for r in rows for t in r], 1, out=out).view(B, len(rows), 9, N)


def full_gradients(x: Tensor, v: Vec3, tangent: str = "halfvector", normal: bool = True, *,
                   workspace: Workspace | None = None, statistics: dict | None = None) -> tuple[Tensor, dict]:
    """Gradients of the ``full`` statistics: rows ``lam1``, ``lam2`` (``sigma_u^2``, ``sigma_v^2``), the
    tangent's rotation about the specular normal times ``split`` (radians), the specular normal along
    ``t_1``, ``t_2`` (radians), and the block's off-diagonal ``u_1^T Sigma u_2`` in its eigenbasis (the
    w-space axis' rotation about ``r`` times ``lam1 - lam2``; :mod:`.split`) -> ``G (B, 6, 9, N)``.

    Values: ``lam1``, ``lam2``, ``split`` (the eigenvalue split of the surface-plane tensor; the rotation's
    gradient is ``G[:, 2] / split``), ``statistics`` (the :func:`~roughtorch.estimator.full_statistics`),
    ``normal_scale`` ``1 / (|M1| |r + v|)``.  ``normal=False`` leaves the two normal rows out
    (``G (B, 4, 9, N)``: their summed variance has a trace form, :func:`normal_variance`).
    ``tangent="projection"``: the tangent row is left 0 (take it from :func:`autodiff_jacobian`).
    ``workspace`` (:class:`~roughtorch.threads.Workspace`, eager CPU inference only): ``G`` is written into
    its reused buffer, valid until the next call with the same workspace (the standard errors' blocks).
    ``statistics``: the :func:`~roughtorch.estimator.full_statistics` of ``x`` and ``v`` when the caller has
    them (the estimator's own, :func:`~roughtorch.uncertainty.estimate_with_errors`), else computed here.

    Examples:
        >>> from roughtorch.estimator import full_statistics
        >>> from roughtorch.uncertainty.examples import example_unknowns
        >>> x, v = example_unknowns()  # mean (0, 0, 0.95), covariance diag(0.04, 0.01, .): sigma_u = 0.2, sigma_v = 0.1
        >>> G, values = full_gradients(x, v)
        >>> G.shape, round(float(values["lam1"]), 9), round(float(values["lam2"]), 9)
        (torch.Size([1, 6, 9, 1]), 0.04, 0.01)
        >>> J = autodiff_jacobian(lambda y: full_statistics(y, v)["sigma_u"][:, None] ** 2, x)  # d lam1 / d x
        >>> torch.allclose(G[:, :1], J)
        True
    """
    m1 = tuple(x[:, i] for i in range(3))
    m2 = tuple(x[:, 3 + i] for i in range(6))
    m0 = m2[0] + m2[1] + m2[2]
    st = full_statistics(x, v, tangent=tangent) if statistics is None else statistics
    r, n, u1 = st["reflection"], st["specular_normal"], st["axis"]
    _, len1 = safe_normalize(m1)
    lrv = st["normal_length"]  # |r + v|
    inv0, inv1, invrv = _inv(m0), _inv(len1), _inv(lrv, 1e-6)
    M2r = _sym_mv(m2, r)
    u2 = cross(r, u1)
    lam1, lam2 = st["sigma_u"] ** 2, st["variance_minor"]
    rows = []
    for u, lam in ((u1, lam1), (u2, lam2)):
        kappa = -2.0 * dot(u, M2r) * inv1 * inv0
        rows.append(_quadratic_rows(u, u, lam, tuple(kappa * c for c in u), inv0))
    # tangent: rotation about n of the major eigenvector t of T = P_n P_r Sigma P_r P_n
    cov = st["covariance"]
    t = st["tangent"]
    m = cross(n, t)
    a, b = _proj(r, t), _proj(r, m)
    Sa, Sb = _sym_mv(cov, a), _sym_mv(cov, b)
    nr = _proj(r, n)
    split = dot(a, Sa) - dot(b, Sb)
    # coefficient vector of dr (dn folded in through dn = P_n dr / |r + v|; m and t are orthogonal to n)
    rsa, mr, rt, bsr = dot(r, Sa), dot(m, r), dot(r, t), dot(b, _sym_mv(cov, r))
    nsa, nsb = dot(nr, Sa), dot(nr, Sb)
    c_r = tuple(-rsa * mi - mr * sai - rt * sbi - bsr * ti - (nsa * mi + nsb * ti) * invrv
                for mi, sai, sbi, ti in zip(m, Sa, Sb, t))
    if tangent == "halfvector":
        rows.append(_quadratic_rows(b, a, dot(b, Sa), tuple(c * inv1 for c in _proj(r, c_r)), inv0))
    else:
        rows.append([torch.zeros_like(m0)] * 9)
    if normal:
        rows += _m1_normal(r, n, len1, lrv)
    # off-diagonal of the block in the eigenbasis (u1, u2) that stays orthogonal to r (the split's second
    # component): d(u1^T Sigma u2) = (u1^T dM2 u2 - (u1 . dM1)(r^T M2 u2) / |M1| - (u2 . dM1)(r^T M2 u1) / |M1|) / M0
    k1, k2 = -dot(M2r, u2) * inv1 * inv0, -dot(M2r, u1) * inv1 * inv0
    rows.append(_quadratic_rows(u1, u2, torch.zeros_like(m0), tuple(k1 * p + k2 * q for p, q in zip(u1, u2)), inv0))
    return _stack(rows, workspace), {"lam1": lam1, "lam2": lam2, "split": split, "statistics": st,
                          "normal_scale": inv1 * invrv}


def isotropic_gradients(x: Tensor, v: Vec3, axis: Tensor | None, normal: bool = True, *,
                        workspace: Workspace | None = None, statistics: dict | None = None) -> tuple[Tensor, dict]:
    """Gradients of :func:`~roughtorch.estimator.isotropic_statistics`: rows ``var`` (``sigma^2``) and the
    specular normal along ``t_1``, ``t_2`` -> ``G (B, 3, 9, N)``; values ``var``, ``statistics``,
    ``normal_scale``; ``normal=False``: the variance row only (:func:`normal_variance`); ``statistics``: the
    :func:`~roughtorch.estimator.isotropic_statistics` when given (as :func:`full_gradients`).

    Examples:
        >>> from roughtorch.estimator import isotropic_statistics
        >>> from roughtorch.uncertainty.examples import example_unknowns
        >>> x, v = example_unknowns()  # mean (0, 0, 0.95), covariance diag(0.04, 0.01, .): sigma_u = 0.2, sigma_v = 0.1
        >>> G, values = isotropic_gradients(x, v, None)
        >>> J = autodiff_jacobian(lambda y: isotropic_statistics(y, v, None)["variance_minor"][:, None], x)
        >>> G.shape, round(float(values["var"]), 9), torch.allclose(G[:, :1], J)
        (torch.Size([1, 3, 9, 1]), 0.025, True)
    """
    m1 = tuple(x[:, i] for i in range(3))
    m2 = tuple(x[:, 3 + i] for i in range(6))
    m0 = m2[0] + m2[1] + m2[2]
    st = isotropic_statistics(x, v, axis) if statistics is None else statistics
    r, n = st["reflection"], st["specular_normal"]
    var = st["variance_minor"]
    _, len1 = safe_normalize(m1)
    lrv = st["normal_length"]  # |r + v|
    inv0, inv1 = _inv(m0), _inv(len1)
    if axis is None:  # var = (1 - q) / 2, q = r^T M2 r / M0
        q = dot(r, _sym_mv(m2, r)) * inv0
        coef = tuple(-c * inv1 for c in _proj(r, _sym_mv(m2, r)))
        rows = [[c * inv0 for c in coef] + [-0.5 * g for g in _quadratic_rows(r, r, q, (), inv0)]]
    else:
        ax = tuple(axis.to(m0).unbind(0))
        d, dl = safe_normalize(cross(ax, r), eps=1e-3)
        w = _proj(d, _sym_mv(m2, d))
        k = 2.0 * _inv(dl, 1e-3) * inv1 * inv0
        rows = [_quadratic_rows(d, d, var, tuple(c * k for c in _proj(r, cross(w, ax))), inv0)]
    if normal:
        rows += _m1_normal(r, n, len1, lrv)
    return _stack(rows, workspace), {"var": var, "statistics": st, "normal_scale": inv1 * _inv(lrv, 1e-6)}


def limited_gradients(x: Tensor, v: Vec3, has_mz: bool, *, workspace: Workspace | None = None,
                      statistics: dict | None = None) -> tuple[Tensor, dict]:
    """Gradients of :func:`~roughtorch.estimator.limited_statistics` (paper eq. 9): rows ``var`` and the
    specular normal along ``t_1``, ``t_2`` -> ``G (B, 3, 9, N)``; values ``var``, ``statistics``,
    ``normal_scale``; ``normal=False``: the variance row only (:func:`normal_variance`); ``statistics``: the
    :func:`~roughtorch.estimator.limited_statistics` when given (as :func:`full_gradients`).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_unknowns
        >>> x, v = example_unknowns()  # the lobe of isotropic_gradients' example
        >>> G, values = limited_gradients(x, v, has_mz=True)
        >>> def eq9(y):  # (sigma_x^2 + sigma_y^2) / 2 written out, (B, 9, N) -> (B, 1, N)
        ...     m0 = y[:, 3:6].sum(1)
        ...     return (0.5 * (y[:, 3] / m0 - (y[:, 0] / m0) ** 2 + y[:, 4] / m0 - (y[:, 1] / m0) ** 2))[:, None]
        >>> J = autodiff_jacobian(eq9, x)
        >>> G.shape, round(float(values["var"]), 9), torch.allclose(G[:, :1], J)
        (torch.Size([1, 3, 9, 1]), 0.025, True)
    """
    st = limited_statistics(x, v, has_mz=has_mz) if statistics is None else statistics
    r, n = st["reflection"], st["specular_normal"]
    m0 = x[:, 3] + x[:, 4] + x[:, 5]
    inv0 = _inv(m0)
    mux, muy, mxx, myy = x[:, 0] * inv0, x[:, 1] * inv0, x[:, 3] * inv0, x[:, 4] * inv0
    var = 0.5 * (mxx - mux * mux + myy - muy * muy)
    z = torch.zeros_like(m0)
    dv0 = (2.0 * (mux * mux + muy * muy) - mxx - myy) * 0.5 * inv0  # d var / d M0
    rows = [[-mux * inv0, -muy * inv0, z, 0.5 * inv0 + dv0, 0.5 * inv0 + dv0, dv0, z, z, z]]
    mz = x[:, 2] * inv0 if has_mz else torch.sqrt((1.0 - mxx - myy).clamp_min(0.0))
    mu = (mux, muy, mz)
    _, lmu = safe_normalize(mu)
    lrv = st["normal_length"]  # |r + v|
    for y in normal_rows(r, n, _inv(lmu) * _inv(lrv, 1e-6)):  # rows over mu' -> over x
        d0 = -(y[0] * mux + y[1] * muy) * inv0  # through dM0 of mu_x, mu_y
        if has_mz:
            d0 = d0 - y[2] * mz * inv0
            rows.append([y[0] * inv0, y[1] * inv0, y[2] * inv0, d0, d0, d0, z, z, z])
        else:  # mu_z = sqrt(1 - mu_xx - mu_yy): d mu_z = -(d mu_xx + d mu_yy) / (2 mu_z)
            kz = -0.5 * y[2] * _inv(mz) * inv0
            d0 = d0 - kz * (mxx + myy)
            rows.append([y[0] * inv0, y[1] * inv0, z, d0 + kz, d0 + kz, d0, z, z, z])
    return _stack(rows, workspace), {"var": var, "statistics": st}


def autodiff_jacobian(fn, x: Tensor) -> Tensor:
    """Forward-mode Jacobian of ``fn: (B, 9, N) -> (B, k, N)``, batched over the 9 unknowns -> ``(B, k, 9, N)``.

    The reference for the closed forms (tests) and the ``full`` method's ``tangent="projection"`` row
    (:func:`torch.func.jvp` under :func:`torch.func.vmap`; does not export to ONNX).

    Examples:
        >>> x = torch.arange(1.0, 10.0, dtype=torch.float64).reshape(1, 9, 1)
        >>> J = autodiff_jacobian(lambda y: (y[:, :1] * y[:, 1:2]), x)  # d(x0 x1) = (x1, x0, 0, ...)
        >>> J.shape, J.flatten().tolist()
        (torch.Size([1, 1, 9, 1]), [2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    from torch.func import jvp, vmap

    B, K, N = x.shape
    eye = torch.eye(K, dtype=x.dtype, device=x.device)[:, None, :, None].expand(K, B, K, N)
    with _FORWARD_AD:  # one at a time: forward AD's dual level is process-wide (blocks run on several workers)
        J = vmap(lambda t: jvp(fn, (x,), (t,))[1])(eye)  # (9, B, k, N)
    return J.permute(1, 2, 0, 3)


_FORWARD_AD = threading.Lock()
"""Serialises :func:`autodiff_jacobian`: :func:`torch.func.jvp` enters and leaves a forward-AD level that
``torch.autograd.forward_ad`` keeps per process, so two workers' blocks (the standard errors of the
``full`` method with ``tangent="projection"``) interleaving their levels failed ("no level exists") or
returned wrong tangents."""
