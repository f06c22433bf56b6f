"""Diffuse albedo and normal under a cone emitter (LCD panel, reflective dome; paper §5.1-5.2).

Under an emitter that covers only the cone ``K`` of half-angle ``gamma`` around the axis ``a`` (toward the
camera, capture spec ``coverage_deg``) the Lambertian response to a pattern ``E(w) = w^T A w + b . w + c`` is

    y = rho F(n),   F(n) = 1/pi int_K E(w) max(0, n . w) dw = c m0(n) + b . m1(n) + tr(A m2(n))

with the clipped-cosine moments ``m0, m1, m2`` (:func:`cone_moments_numpy`).  The full-sphere identities of
Ma et al. (2007) (``M0 = rho``, ``M1 = 2/3 rho n``) do not hold under a cone, and the limited pattern set of
eq. 9 does not even determine ``M1_z``; the response model above does.  The moments are tabulated on
``cos(theta) = n . a`` (:func:`cone_basis_table`); per pixel (:func:`fit_cone_diffuse`) the unclipped-regime
solution ``G^+ y`` (:func:`linear_operator`) is mapped to a start (:func:`start_table`), then a fixed number
of Gauss-Newton steps (:func:`solver_iterations`) on the normal with the albedo eliminated.  No
data-dependent control flow (ONNX-exportable ops); the solve runs in float64.  A pattern set whose ``G`` has
rank < 3 cannot determine the normal (:attr:`ConeDiffuse.determined` False, with :attr:`ConeDiffuse.why`):
the maps are then not written (capture spec: never a map of zeros).

The derivation (the moments' symmetry, the closed-form azimuthal integrals, the table's reduced functions,
the solver) and the measured accuracy (``tests/test_cone_diffuse.py``) are in ``docs/cone-diffuse.md``.

References:
    Ma, W.-C., Hawkins, T., Peers, P., Chabert, C.-F., Weiss, M., Debevec, P. (2007). Rapid Acquisition of
    Specular and Diffuse Normal Maps from Polarized Spherical Gradient Illumination. EGSR (Lambertian
    moments, diffuse normals).
    Ghosh, A., Chen, T., Peers, P., Wilson, C. A., Debevec, P. (2009). Estimating Specular Roughness and
    Anisotropy from Second Order Spherical Gradient Illumination. Computer Graphics Forum 28(4), §5.1-5.2
    (limited coverage: LCD panel, reflective dome).
    Duff, T., Burgess, J., Christensen, P., Hery, C., Kensler, A., Liani, M., Villemin, R. (2017). Building an
    Orthonormal Basis, Revisited. Journal of Computer Graphics Techniques 6(1) (the tangents of the solve).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from ._float64 import Float64Module
from .errors import RoughtorchError, ShapeError
from .patterns import PatternSet
from .statistics import REC709_LUMINANCE, exporting
from .threads import block_pixels, compile_block, run_compiled

__all__ = [
    "CONVERGED_RAD",
    "MAX_ITERATIONS",
    "MIN_ITERATIONS",
    "START_NODES",
    "TABLE_NODES",
    "ConeDiffuse",
    "cone_basis_table",
    "cone_moments_numpy",
    "fit_cone_diffuse",
    "linear_operator",
    "model_jacobian",
    "pattern_coefficients",
    "solver_iterations",
    "start_table",
]

TABLE_NODES = 4097
"""Values of ``cos(theta)`` in ``[-1, 1]`` of the clipped-cosine table."""

_GL = 96  # Gauss-Legendre nodes per polar piece (the integrand is smooth inside a piece; x^{3/2} at the kink)


def _azimuth_integrals(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, ...]:
    """Closed-form ``int_{-b0}^{b0} (A cos b + B) g(b) db`` for ``g = 1, cos, cos^2, sin^2``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(A > 0, -B / np.where(A > 0, A, 1.0), np.where(B > 0, -np.inf, np.inf))
    b0 = np.arccos(np.clip(t, -1.0, 1.0))
    s, c = np.sin(b0), np.cos(b0)
    I0, I1 = 2 * b0, 2 * s
    I2 = b0 + s * c
    I3 = 2 * (s - s ** 3 / 3)
    return (A * I1 + B * I0, A * I2 + B * I1, A * I3 + B * I2, A * (I1 - I3) + B * (I0 - I2))


def cone_moments_numpy(theta: np.ndarray, half_angle: float, nodes: int = _GL) -> np.ndarray:
    """Clipped-cosine moments over the cone, ``(len(theta), 7)`` float64 (``docs/cone-diffuse.md``,
    *Moments of the clipped cosine*).

    Columns: ``m0, m1_1, m1_3, m2_11, m2_22, m2_33, m2_13`` in the frame ``(e1, e2, a)`` of a normal at
    angle ``theta`` (radians) from the axis; ``half_angle`` in radians, ``(0, pi]``.

    Examples:
        The hemisphere around the normal (``theta = 0``, ``gamma = 90 deg``) gives the full-sphere Lambertian
        moments of Ma et al. (2007): ``m0 = 1``, ``m1 = 2/3 n``, ``m2 = diag(1/4, 1/4, 1/2)``:

        >>> cone_moments_numpy(np.array([0.0]), math.pi / 2).round(4)
        array([[1.    , 0.    , 0.6667, 0.25  , 0.25  , 0.5   , 0.    ]])

        Unclipped regime (``theta <= pi/2 - gamma``): ``m0 = cos(theta) sin^2(gamma)``; a normal more than
        ``90 deg + gamma`` from the axis sees none of the cone:

        >>> g = math.radians(50)
        >>> m = cone_moments_numpy(np.radians([20.0, 141.0]), g)
        >>> round(float(m[0, 0]), 9) == round(math.cos(math.radians(20)) * math.sin(g) ** 2, 9)
        True
        >>> float(np.abs(m[1]).max())
        0.0
    """
    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    g = float(half_angle)
    x, wq = np.polynomial.legendre.leggauss(nodes)
    kink = np.abs(math.pi / 2 - th)
    out = np.zeros((th.size, 7), dtype=np.float64)
    # two pieces [0, k] and [k, gamma] with k = min(kink, gamma) (an empty piece contributes nothing)
    k = np.minimum(kink, g)
    for lo, hi in ((np.zeros_like(k), k), (k, np.full_like(k, g))):
        half = 0.5 * (hi - lo)
        al = (lo + half)[:, None] + half[:, None] * x[None, :]  # (T, nodes)
        wt = half[:, None] * wq[None, :]
        sa, ca = np.sin(al), np.cos(al)
        A = np.sin(th)[:, None] * sa
        B = np.cos(th)[:, None] * ca
        J0, J1, J2, Js = _azimuth_integrals(A, B)
        ring = wt * sa / math.pi  # dw = sin(alpha) d alpha d beta, and the 1/pi of the Lambertian
        cols = (J0, sa * J1, ca * J0, sa * sa * J2, sa * sa * Js, ca * ca * J0, sa * ca * J1)
        for i, col in enumerate(cols):
            out[:, i] += (ring * col).sum(1)
    return out


@lru_cache(maxsize=16)
def _table_cached(half_angle: float, nodes: int) -> np.ndarray:
    c = np.linspace(-1.0, 1.0, nodes)
    # the reduced functions are smooth through the poles; their end values are taken 1e-6 inside (s^2 = 2e-6:
    # the difference m2_11 - m2_22 keeps ~1e-10 relative, and the offset moves a value by ~1e-6 f')
    th = np.arccos(np.clip(c, -1.0 + 1e-6, 1.0 - 1e-6))
    m = cone_moments_numpy(th, half_angle)
    s = np.sin(th)
    red = np.stack([m[:, 0], m[:, 1] / s, m[:, 2], m[:, 4], (m[:, 3] - m[:, 4]) / (s * s), m[:, 5], m[:, 6] / s])
    t = np.concatenate([red[:, :-1], np.diff(red, axis=1)], 0)  # (14, nodes - 1): value at a cell's start, step
    t.setflags(write=False)
    return t


def cone_basis_table(half_angle: float, nodes: int = TABLE_NODES) -> Tensor:
    """The reduced clipped-cosine moments on ``c = cos(theta) = linspace(-1, 1, nodes)``, ``(14, nodes - 1)``
    float64: rows 0-6 the values at each cell's lower node, rows 7-13 the step to its upper node.

    The seven functions of ``c`` (``docs/cone-diffuse.md``, *Table*): ``m0``, ``m1_1 / s``, ``m1_3``,
    ``m2_22``, ``(m2_11 - m2_22) / s^2``, ``m2_33``, ``m2_13 / s`` with ``s = sin(theta)``; built once per cone angle
    and process (0.15 s measured, ``docs/cone-diffuse.md``).  ``half_angle`` in radians, ``(0, pi]``.

    Examples:
        >>> t = cone_basis_table(math.radians(50))
        >>> tuple(t.shape), t.dtype
        ((14, 4096), torch.float64)

        ``m0`` at ``c = 1`` (the normal on the axis; upper node of the last cell) is ``sin^2(gamma)``:

        >>> round(float(t[0, -1] + t[7, -1]), 5), round(math.sin(math.radians(50)) ** 2, 5)
        (0.58682, 0.58682)
        >>> cone_basis_table(0.0)
        Traceback (most recent call last):
        ...
        roughtorch.errors.ShapeError: cone half-angle: expected radians in (0, pi], got 0.0
    """
    if not (0.0 < half_angle <= math.pi):
        raise ShapeError(f"cone half-angle: expected radians in (0, pi], got {half_angle!r}")
    return torch.from_numpy(_table_cached(float(half_angle), int(nodes)).copy())


def _cone_frame(axis: Tensor) -> Tensor:
    """Rows ``(e1, e2, a)`` ``(3, 3)`` float64 of a right-handed frame around ``axis``."""
    a = axis / torch.linalg.vector_norm(axis)
    ref = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64) if abs(float(a[0])) < 0.9 else \
        torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    e1 = ref - (ref @ a) * a
    e1 = e1 / torch.linalg.vector_norm(e1)
    return torch.stack([e1, torch.linalg.cross(a, e1), a])


def linear_operator(patterns: PatternSet, axis: Tensor, half_angle: float, n_polar: int = 64,
                    n_azimuth: int = 16) -> Tensor:
    """``G (P, 3)`` float64: ``G_p = 1/pi int_K E_p(w) w dw`` (the unclipped-regime response ``y = rho G n``).

    ``E_p(w) w`` is a cubic polynomial: the trapezoid rule in azimuth with 16 nodes is exact, Gauss-Legendre
    in ``cos(alpha)`` (64 nodes) exact to round-off.

    Examples:
        The constant pattern's row is ``1/pi int_K w dw = sin^2(gamma) a``:

        >>> from roughtorch.patterns import LIMITED_7, PatternSet
        >>> G = linear_operator(PatternSet.from_specs(LIMITED_7), torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
        >>> tuple(G.shape), round(float(G[0, 2]), 6), float(G[0, :2].abs().max()) < 1e-12
        ((7, 3), 0.586824, True)
    """
    fr = _cone_frame(axis.to(torch.float64))
    x, wq = np.polynomial.legendre.leggauss(n_polar)
    c0 = math.cos(half_angle)
    ca = torch.from_numpy(c0 + (1 - c0) * (x + 1) / 2)  # cos(alpha) in [cos gamma, 1]
    wc = torch.from_numpy(wq * (1 - c0) / 2)
    b = torch.arange(n_azimuth, dtype=torch.float64) * (2 * math.pi / n_azimuth)
    sa = torch.sqrt((1 - ca * ca).clamp_min(0))
    loc = torch.stack([sa[:, None] * torch.cos(b)[None], sa[:, None] * torch.sin(b)[None],
                       ca[:, None].expand(-1, n_azimuth)], -1).reshape(-1, 3)
    w = loc @ fr  # stage frame
    dw = (wc[:, None].expand(-1, n_azimuth) * (2 * math.pi / n_azimuth)).reshape(-1)
    E = patterns(w)  # (Nq, P)
    return torch.einsum("qp,qi,q->pi", E, w, dw) / math.pi


def _columns(table: Tensor, idx: Tensor) -> Tensor:
    """``table[:, idx]`` for flat int64 ``idx``: eagerly ``gather`` over the expanded indices, exported
    ``index_select`` (one ONNX ``Gather``); the same values.  torch's CPU ``index_select`` along dim 1 took
    5.6x as long (0.95 against 0.17 ms for the 14 rows of 32768 pixels), 14 % of a block of the solve."""
    if exporting():
        return table.index_select(1, idx)
    return table.gather(1, idx[None].expand(table.shape[0], -1))


def _lookup(table: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """The reduced moments ``(7, ...)`` at ``c (...)`` in ``[-1, 1]`` (linear interpolation of
    :func:`cone_basis_table`) and their derivatives ``d/dc`` (the cell's slope), one gather."""
    T = int(table.shape[1]) + 1  # static table size (an int, not a traced shape)
    k = (T - 1) / 2.0
    u = ((c + 1.0) * k).clamp(0.0, float(T - 1))  # float bounds: the exporter's clamp takes one kind
    u = torch.where(u == u, u, 0.0)  # NaN (non-finite input) -> the first cell: a valid index, garbage value
    i0 = torch.floor(u).clamp(max=float(T - 2))  # the last cell includes its end
    f = u - i0
    g = _columns(table, i0.to(torch.long).reshape(-1)).reshape((14,) + c.shape)
    lo, d = g[:7], g[7:]
    return lo + d * f, d * k


def pattern_coefficients(patterns: PatternSet, frame: Tensor) -> Tensor:
    """``K (P, 10)`` float64: ``F_p(n) = K_p . basis(n)`` (:func:`_basis`), from the patterns' ``(A, b, c)``
    expressed in the cone frame ``(e1, e2, a)`` (rows of ``frame``).

    With ``n = sin(theta) (cos(phi) e1 + sin(phi) e2) + cos(theta) a`` the frame of the normal is
    ``E1 = cos(phi) e1 + sin(phi) e2``, ``E2 = a x E1``, and ``c m0 + b . m1 + tr(A m2)`` expands into the ten
    products of the coefficients ``c, b1, b2, b3, A11, A22, A12, A33, A13, A23`` with the basis below.

    Examples:
        The limited set in the frame of the axis ``z`` (identity): ``const`` is ``c = 1``, ``x`` is
        ``(1 + x) / 2``, ``xx`` is ``x^2``:

        >>> from roughtorch.patterns import LIMITED_7, PatternSet
        >>> K = pattern_coefficients(PatternSet.from_specs(LIMITED_7), torch.eye(3, dtype=torch.float64))
        >>> tuple(K.shape), K[0].tolist()[:2], K[1].tolist()[:2], K[5].tolist()[4]
        ((7, 10), [1.0, 0.0], [0.5, 0.5], 1.0)
    """
    b = patterns.b @ frame.T  # (P, 3) local
    A = frame @ patterns.A @ frame.T  # (P, 3, 3) local
    return torch.stack([patterns.c, b[:, 0], b[:, 1], b[:, 2], A[:, 0, 0], A[:, 1, 1], A[:, 0, 1], A[:, 2, 2],
                        A[:, 0, 2], A[:, 1, 2]], 1)


def _basis(loc: Tensor, table: Tensor, tangents: tuple[Tensor, ...] = ()) -> tuple[Tensor, ...]:
    """The ten basis functions ``(B, 10, N)`` of :func:`pattern_coefficients` at unit normals ``loc (B, 3, N)``
    in the cone frame, and their directional derivatives along each of ``tangents`` (``(B, 3, N)``, cone frame)
    (views of :func:`_basis_stack`).
    """
    return _basis_stack(loc, table, tangents).unbind(1)


def _basis_stack(loc: Tensor, table: Tensor, tangents: tuple[Tensor, ...] = ()) -> Tensor:
    """:func:`_basis` as one tensor ``(B, 1 + len(tangents), 10, N)`` (a single copy).

    With ``n = (u1, u2, c)`` the moments are ``m1 = (g u1, g u2, m1_3)``, ``m2 = alpha I + beta a a^T +
    delta n_t n_t^T + gamma (a n_t^T + n_t a^T)`` (``n_t = (u1, u2, 0)``), so the basis is polynomial in
    ``u1, u2`` times the reduced moments of ``c`` (:func:`cone_basis_table`): no angles, no division, and
    continuous through the axis.
    """
    u1, u2, c = loc.unbind(1)
    (m0, g, m13, al, de, m33, ga), (dm0, dg, dm13, dal, dde, dm33, dga) = _lookup(table, c)
    d11, d22, d12 = de * u1 * u1, de * u2 * u2, de * u1 * u2
    out = [m0, g * u1, g * u2, m13, al + d11, al + d22, 2.0 * d12, m33, 2.0 * ga * u1, 2.0 * ga * u2]
    for t in tangents:
        t1, t2, tc = t.unbind(1)
        e1, e2 = 2.0 * de * (u1 * t1), 2.0 * de * (u2 * t2)
        gc, dec, gac = dg * tc, dde * tc, dga * tc
        alc = dal * tc
        out += [dm0 * tc, g * t1 + gc * u1, g * t2 + gc * u2, dm13 * tc,
                alc + dec * u1 * u1 + e1, alc + dec * u2 * u2 + e2,
                2.0 * (dec * u1 * u2 + de * (u2 * t1 + u1 * t2)), dm33 * tc,
                2.0 * (ga * t1 + gac * u1), 2.0 * (ga * t2 + gac * u2)]
    return torch.stack(out, 1).unflatten(1, (1 + len(tangents), 10))  # one copy for all (B, 1 + T, 10, N)


def model_jacobian(loc: Tensor, table: Tensor, K: Tensor) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
    """The unit-albedo model ``F(n)`` and its derivatives along the tangent plane at unit normals ``loc``.

    ``loc (B, 3, N)`` in the cone frame (rows of ``frame``: ``loc = frame @ n``), ``table``
    (:func:`cone_basis_table`) and ``K (P, 10)`` (:func:`pattern_coefficients`) in one dtype.  Returns ``F
    (B, P, N)``, ``J (B, 2, P, N)`` (``J_i = dF / dt_i``, the directional derivative along the tangent ``t_i``,
    per radian) and the tangents ``(t_1, t_2)`` (``(B, 3, N)`` each, cone frame; with ``n`` orthonormal, the
    Duff et al. basis the solve steps along).  What the Gauss-Newton solve of :func:`fit_cone_diffuse`
    linearises, for the standard errors of its solution (:mod:`roughtorch.uncertainty.cone`).

    Examples:
        The limited set under a 50 deg cone, a normal 20 deg off the axis toward ``e1`` (unclipped regime,
        ``F = G n``): ``J_1 = G t_1``.

        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
        >>> n = torch.tensor([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], dtype=torch.float64)
        >>> F, J, (t1, t2) = model_jacobian(n.reshape(1, 3, 1), cd.table, cd.K)
        >>> G = linear_operator(cd.patterns, cd.frame[2], cd.half_angle)
        >>> tuple(J.shape), torch.allclose(F[0, :, 0], G @ n), torch.allclose(J[0, 0, :, 0], G @ t1[0, :, 0])
        ((1, 2, 7, 1), True, True)
    """
    t = _tangents(loc)
    F, J1, J2 = torch.matmul(K, _basis_stack(loc, table, t)).unbind(1)
    return F, torch.stack([J1, J2], 1), t


def _model(n: Tensor, table: Tensor, frame: Tensor, K: Tensor) -> Tensor:
    """Unit-albedo responses ``F (B, P, N)`` of unit normals ``n (B, 3, N)`` (stage frame; ``K (P, 10)``)."""
    loc = torch.einsum("ki,bin->bkn", frame, n)
    return torch.matmul(K, _basis(loc, table)[0])


def _tangents(n: Tensor) -> tuple[Tensor, Tensor]:
    """A branch-free orthonormal basis ``(B, 3, N)`` x 2 of the plane orthogonal to unit ``n`` (Duff et al. 2017)."""
    x, yv, z = n.unbind(1)
    sg = torch.where(z >= 0, 1.0, -1.0).to(z)
    k = -1.0 / (sg + z)
    bxy = x * yv * k
    t1 = torch.stack([1.0 + sg * x * x * k, sg * bxy, -sg * x], 1)
    t2 = torch.stack([bxy, sg + yv * yv * k, -yv], 1)
    return t1, t2


def _unit(v: Tensor) -> Tensor:
    """``v / |v|`` over dim 1 of ``(B, 3, N)`` (components summed explicitly: a norm over a 3-long dim is slow)."""
    n2 = v[:, 0:1] * v[:, 0:1] + v[:, 1:2] * v[:, 1:2] + v[:, 2:3] * v[:, 2:3]
    return v * torch.rsqrt(n2.clamp_min(1e-60))


BLOCK_PIXELS = 32768
"""Pixels per block of :class:`ConeDiffuse` on the CPU (inference), so that the float64 solve's few dozen
live rows stay in cache.  256² tiles of an LCD capture, the fit's 2 single-threaded workers: 29 ms per tile
in blocks of 32768, 30 in blocks of 16384, 30-31 in one block (two runs each; 36 against 46 ms in blocks of
16384 against one block on one thread).  The blocks give the bits of one block."""

START_NODES = 1025
"""Nodes of the start table (:func:`start_table`) on ``cos(theta_0)`` in ``[-1, 1]``."""


def start_table(table: Tensor, K: Tensor, G_pinv: Tensor, frame: Tensor, nodes: int = START_NODES,
                n_azimuth: int = 8) -> Tensor:
    """The start of the per-pixel solve: ``cos(theta)`` as a function of ``cos(theta_0)``, ``(2, nodes - 1)``
    float64 (the value at each cell's lower node and the step to its upper node, as :func:`cone_basis_table`).

    ``theta_0`` is the polar angle of the unclipped-regime solution ``x_0 = G^+ F(n)`` of a normal at polar
    angle ``theta``: equal to ``theta`` inside the unclipped regime, smaller past it (the clipped part of the
    cone is missing from the responses).  Averaged over ``n_azimuth`` azimuths (exactly azimuth-independent
    for the limited set, whose ``x_0`` also keeps the azimuth; within a degree for SH 9 under a hemisphere)
    and inverted on its monotone part, ``theta`` from 0 to where ``theta_0`` is largest (responses vanish
    beyond ``pi/2 + gamma``); ``cos(theta_0)`` outside that range maps to its end.

    Examples:
        >>> from roughtorch.patterns import LIMITED_7, PatternSet
        >>> ps, g = PatternSet.from_specs(LIMITED_7), math.radians(50)
        >>> table, frame = cone_basis_table(g), torch.eye(3, dtype=torch.float64)  # the cone frame of axis z
        >>> K, G = pattern_coefficients(ps, frame), linear_operator(ps, frame[2], g)
        >>> st = start_table(table, K, torch.linalg.pinv(G), frame, n_azimuth=1)  # limited: azimuth-free
        >>> tuple(st.shape)
        (2, 1024)
        >>> v = np.append(st[0].numpy(), float(st[0, -1] + st[1, -1]))  # cos(theta) on the nodes of cos(theta_0)
        >>> c0 = np.linspace(-1.0, 1.0, 1025)
        >>> start = lambda deg: math.degrees(math.acos(np.interp(math.cos(math.radians(deg)), c0, v)))

        Inside the unclipped regime (``theta <= 40 deg`` here) the start is the unclipped solution's angle;
        past it the clipped part of the cone is missing and ``theta_0 < theta``:

        >>> round(start(20.0), 2), start(45.0) > 45.0
        (20.0, True)
    """
    T = 4097
    th = np.linspace(0.0, math.pi, T)
    ph = (np.arange(n_azimuth) + 0.5) * (2 * math.pi / n_azimuth)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    loc = torch.from_numpy(np.stack([st * np.cos(ph)[None], st * np.sin(ph)[None], np.broadcast_to(ct, (T, n_azimuth))]))
    loc = loc.reshape(1, 3, -1).to(torch.float64)
    F = torch.matmul(K.to(torch.float64), _basis(loc, table.to(torch.float64))[0])  # (1, P, T * n_azimuth)
    x0 = torch.einsum("kp,bpn->bkn", frame.to(torch.float64) @ G_pinv.to(torch.float64), F)[0]
    l0 = torch.linalg.vector_norm(x0, dim=0).reshape(T, n_azimuth)
    c0 = (x0[2].reshape(T, n_azimuth) / l0.clamp_min(1e-300)).mean(1).numpy()
    lit = (l0.min(1).values > 1e-9 * float(l0.max())).numpy()  # responses vanish past pi/2 + gamma
    n_lit = int(np.argmin(lit)) if not lit.all() else T
    grid = np.linspace(-1.0, 1.0, nodes)
    if n_lit < 2:  # x0 vanishes even on the axis (no such pattern set is known): start from x0's direction
        v = grid
    else:
        end = int(np.argmin(c0[:n_lit]))  # theta_0 grows with theta up to here
        xp, fp = c0[:end + 1][::-1], np.cos(th[:end + 1])[::-1]
        xp = np.maximum.accumulate(xp)  # increasing for np.interp (flat where round-off makes it wiggle)
        v = np.interp(grid, xp, fp)
    return torch.from_numpy(np.stack([v[:-1], np.diff(v)]))


def _start(x0: Tensor, start: Tensor) -> Tensor:
    """Unit start normals ``(B, 3, N)`` (cone frame) from ``x0 (B, 3, N)``: the azimuth of ``x0`` and the polar
    angle of :func:`start_table`; the axis where ``x0 = 0``."""
    T = int(start.shape[1]) + 1
    k = (T - 1) / 2.0
    r2 = x0[:, 0] * x0[:, 0] + x0[:, 1] * x0[:, 1]
    l2 = r2 + x0[:, 2] * x0[:, 2]
    okl = l2 > 0
    c0 = torch.where(okl, x0[:, 2] * torch.rsqrt(torch.where(okl, l2, 1.0)), 1.0)
    u = ((c0 + 1.0) * k).clamp(0.0, float(T - 1))
    u = torch.where(u == u, u, 0.0)  # NaN (non-finite input) -> the first cell: a valid index
    i0 = torch.floor(u).clamp(max=float(T - 2))
    g = _columns(start, i0.to(torch.long).reshape(-1)).reshape((2,) + c0.shape)
    c = (g[0] + g[1] * (u - i0)).clamp(-1.0, 1.0)
    okr = r2 > 0
    ratio = torch.where(okr, torch.sqrt(1.0 - c * c) * torch.rsqrt(torch.where(okr, r2, 1.0)), 0.0)
    n = torch.stack([x0[:, 0] * ratio, x0[:, 1] * ratio, torch.where(okr, c, torch.where(c >= 0, 1.0, -1.0))], 1)
    return _unit(n)


def _step(n: Tensor, y: Tensor, yy: Tensor, table: Tensor, K: Tensor,
          condition: bool = True) -> tuple[Tensor, Tensor | None]:
    """One Gauss-Newton step from unit normals ``n (B, 3, N)`` (cone frame) on ``y (B, P, N)``; returns the new
    normals and the smallest eigenvalue of ``J^T J / |y|^2`` at ``n`` (``yy = |y|^2``, ``(B, N)``), or None
    without ``condition`` (the solve reads it at its last step only)."""
    t1, t2 = _tangents(n)
    F, J1, J2 = torch.matmul(K, _basis_stack(n, table, (t1, t2))).unbind(1)  # (B, P, N) each
    # variable projection (rho = F.y / F.F eliminated): the exact Jacobian of r = y - rho F from dot products
    ff = (F * F).sum(1)
    okf = ff > 0
    iff = torch.where(okf, 1.0 / torch.where(okf, ff, 1.0), 0.0)
    rho = (F * y).sum(1) * iff
    r = y - rho[:, None] * F  # formed explicitly: J . y - rho J . F would cancel near the solution
    a1, a2 = (J1 * F).sum(1), (J2 * F).sum(1)
    e1, e2 = (J1 * r).sum(1), (J2 * r).sum(1)
    q1, q2 = (e1 - rho * a1) * iff, (e2 - rho * a2) * iff  # d rho / d t_i = (J_i . y - 2 rho J_i . F) / F . F
    r2 = rho * rho
    a11 = r2 * (J1 * J1).sum(1) + 2.0 * rho * q1 * a1 + q1 * q1 * ff
    a22 = r2 * (J2 * J2).sum(1) + 2.0 * rho * q2 * a2 + q2 * q2 * ff
    a12 = r2 * (J1 * J2).sum(1) + rho * (q1 * a2 + q2 * a1) + q1 * q2 * ff
    g1, g2 = -rho * e1, -rho * e2  # J_r^T r (F . r = 0)
    lam = 1e-9 * (a11 + a22) + torch.finfo(y.dtype).tiny
    d11, d22 = a11 + lam, a22 + lam
    det = d11 * d22 - a12 * a12
    okd = det > 0
    inv = torch.where(okd, 1.0 / torch.where(okd, det, 1.0), 0.0)
    s1 = -(d22 * g1 - a12 * g2) * inv
    s2 = -(d11 * g2 - a12 * g1) * inv
    sl = s1 * s1 + s2 * s2
    cap = torch.where(sl > 0.09, 0.3 * torch.rsqrt(torch.where(sl > 0.09, sl, 1.0)), 1.0)  # trust region
    n = _unit(n + (s1 * cap)[:, None] * t1 + (s2 * cap)[:, None] * t2)
    if not condition:
        return n, None
    tr = (a11 + a22) / yy
    dt = (a11 * a22 - a12 * a12) / (yy * yy)
    cond = 0.5 * tr - torch.sqrt((0.25 * tr * tr - dt).clamp_min(0.0))
    return n, cond


def fit_cone_diffuse(
    y: Tensor,
    table: Tensor,
    frame: Tensor,
    K: Tensor,
    G_pinv: Tensor,
    start: Tensor | None = None,
    *,
    iterations: int = 3,
    min_condition: float = 1e-4,
) -> dict[str, Tensor]:
    """Gauss-Newton fit of ``y = rho F(n)`` per pixel (``docs/cone-diffuse.md``, *Per-pixel solve*).

    Args:
        y: luminance diffuse responses ``(B, P, N)``.
        table: :func:`cone_basis_table`; frame: :func:`_cone_frame` rows; K: :func:`pattern_coefficients`;
            G_pinv: ``(3, P)`` pseudo-inverse of :func:`linear_operator`; start: :func:`start_table` (None:
            start from the direction of the unclipped-regime solution) (all in y's dtype).
        iterations: Gauss-Newton steps (fixed).
        min_condition: smallest eigenvalue of the scaled Gauss-Newton matrix ``J^T J / |y|^2`` (per
            radian^2) at the solution below which the normal is undetermined (e.g. a cone at the horizon).
    Returns:
        ``albedo (B, N)``, ``normal (B, 3, N)`` (stage frame), ``F (B, P, N)`` (unit-albedo model at the
        solution), ``FF (B, N)`` (``F . F``) and ``valid (B, N)`` bool.

    Examples:
        A Lambertian normal 20 deg off the axis of a 50 deg cone, albedo 0.6 (unclipped regime:
        ``y = rho G n``), and a normal facing away from the whole cone (no response: not valid):

        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))  # its table, frame, K, ...
        >>> G = linear_operator(cd.patterns, cd.frame[2], cd.half_angle)
        >>> n = torch.tensor([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], dtype=torch.float64)
        >>> y = torch.stack([0.6 * G @ n, torch.zeros(7, dtype=torch.float64)], 1)[None]  # (1, 7, 2)
        >>> out = fit_cone_diffuse(y, cd.table, cd.frame, cd.K, cd.G_pinv, cd.start, iterations=2)
        >>> round(float(out["albedo"][0, 0]), 6), out["valid"][0].tolist()
        (0.6, [True, False])
        >>> float(torch.acos((out["normal"][0, :, 0] @ n).clamp(max=1.0))) < 1e-6  # radians
        True
    """
    x0 = torch.einsum("kp,bpn->bkn", frame @ G_pinv, y)  # the unclipped-regime solution, in the cone frame
    l0 = x0[:, 0] * x0[:, 0] + x0[:, 1] * x0[:, 1] + x0[:, 2] * x0[:, 2]
    if start is None:
        axis = torch.tensor([0.0, 0.0, 1.0], dtype=y.dtype, device=y.device)[None, :, None]
        n = torch.where((l0 > 0)[:, None], _unit(x0), axis)
    else:
        n = _start(x0, start)
    yy = (y * y).sum(1).clamp_min(torch.finfo(y.dtype).tiny)
    cond = torch.zeros_like(yy)
    for i in range(iterations):  # fixed count: no data-dependent control flow
        n, c = _step(n, y, yy, table, K, condition=i == iterations - 1)
        cond = cond if c is None else c
    F = torch.matmul(K, _basis(n, table)[0])
    ff = (F * F).sum(1)
    ok = ff > 0
    rho = torch.where(ok, (F * y).sum(1) / torch.where(ok, ff, 1.0), 0.0)
    valid = ok & (rho > 0) & (cond > min_condition) & torch.isfinite(rho) & (l0 > 0)
    return {"albedo": rho, "normal": torch.einsum("ki,bkn->bin", frame, n), "F": F, "FF": ff, "valid": valid}


MAX_ITERATIONS = 12
"""Most Gauss-Newton steps :func:`solver_iterations` chooses."""

MIN_ITERATIONS = 2
"""Fewest: one step beyond an exact start (noisy responses move the least-squares normal off the noise-free
map the start table inverts; the step removes that offset to second order)."""

CONVERGED_RAD = 1e-8
"""Normal error (radians) at which :func:`solver_iterations` calls the probe converged."""


def solver_iterations(table: Tensor, K: Tensor, G_pinv: Tensor, frame: Tensor, start: Tensor, half_angle: float,
                      max_theta: float = math.radians(100.0), min_condition: float = 1e-4) -> int:
    """The number of Gauss-Newton steps that recover every probe normal to :data:`CONVERGED_RAD`, at most
    :data:`MAX_ITERATIONS` (a property of the pattern set and cone, fixed before any pixel is seen).

    Probes: exact model responses of normals on a grid of polar angles ``0 .. min(max_theta, pi/2 + gamma)``
    (1 deg steps; a camera along the axis sees at most 90 deg, a little more in perspective) and 24 azimuths,
    those the solve reports determined.  The limited set needs 2 steps from :func:`start_table` (its start is
    exact to the table's interpolation), SH 9 under a hemisphere 6 (``tests/test_cone_diffuse.py``).

    Examples:
        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))  # its table, frame, K, ...
        >>> solver_iterations(cd.table, cd.K, cd.G_pinv, cd.frame, cd.start, cd.half_angle)
        2
    """
    top = min(max_theta, math.pi / 2 + half_angle - math.radians(1.0))
    th = torch.arange(0.0, math.degrees(top), 1.0, dtype=torch.float64).deg2rad()
    ph = (torch.arange(24, dtype=torch.float64) + 0.5) * (2 * math.pi / 24)
    n = torch.stack([th[:, None].sin() * ph.cos(), th[:, None].sin() * ph.sin(), th[:, None].cos().expand(-1, 24)])
    n = n.reshape(1, 3, -1)
    y = torch.matmul(K, _basis(n, table)[0])
    yy = (y * y).sum(1).clamp_min(torch.finfo(y.dtype).tiny)
    keep = (_step(n, y, yy, table, K)[1] > min_condition) & ((y * y).sum(1) > 0)  # determined at the solution
    x0 = torch.einsum("kp,bpn->bkn", frame @ G_pinv, y)
    m = _start(x0, start)
    for it in range(1, MAX_ITERATIONS + 1):
        m = _step(m, y, yy, table, K, condition=False)[0]
        sin = torch.linalg.vector_norm(torch.linalg.cross(m, n, dim=1), dim=1)
        err = torch.where(keep, torch.atan2(sin, (m * n).sum(1)), 0.0)
        if float(err.max()) <= CONVERGED_RAD:
            return max(it, MIN_ITERATIONS)
    return MAX_ITERATIONS


class ConeDiffuse(Float64Module):
    """Diffuse albedo (per channel) and normal (luminance) from diffuse responses under a cone emitter.

    Args:
        patterns: the conditions, in the order of the responses' ``P`` axis.
        axis: ``(3,)`` cone axis (toward the camera); half_angle: radians.
        iterations: Gauss-Newton steps; None: :func:`solver_iterations` (2 for the limited set).

    Attributes:
        iterations: the steps the solve takes (fixed for this pattern set and cone);
        determined: whether the pattern set determines albedo and normal (rank of ``G`` is 3);
        why: the reason when it does not (None otherwise).

    Forward:
        diffuse ``(B, P, C, H, W)`` -> ``diffuse_albedo (B, C, H, W)``, ``diffuse_normal (B, 3, H, W)``,
        ``diffuse_normals (B, 3C, H, W)`` (the luminance normal per channel) and ``valid (B, 1, H, W)`` bool.
        Every value is finite; invalid pixels are 0.

    Example:
        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
        >>> cd.determined, cd.iterations
        (True, 2)

        A Lambertian pixel (normal 20 deg off the axis, albedos 0.5, 0.4, 0.3) in the unclipped regime:

        >>> G = linear_operator(cd.patterns, torch.tensor([0.0, 0.0, 1.0]), cd.half_angle)
        >>> n = torch.tensor([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], dtype=torch.float64)
        >>> rho = torch.tensor([0.5, 0.4, 0.3], dtype=torch.float64)
        >>> out = cd(((G @ n)[:, None] * rho[None, :]).reshape(1, 7, 3, 1, 1))
        >>> out["diffuse_albedo"].flatten().round(decimals=6).tolist(), bool(out["valid"])
        ([0.5, 0.4, 0.3], True)
        >>> float(torch.acos((out["diffuse_normal"].flatten() @ n).clamp(max=1.0))) < 1e-6  # radians
        True
    """

    def __init__(self, patterns: PatternSet | Sequence, axis, half_angle: float,
                 iterations: int | None = None) -> None:
        super().__init__()
        if iterations is not None and (isinstance(iterations, bool) or int(iterations) != iterations
                                       or int(iterations) < 1):
            raise RoughtorchError(f"iterations: expected a positive whole number of Gauss-Newton steps, "
                                  f"got {iterations!r}")
        if not isinstance(patterns, PatternSet):
            patterns = PatternSet.from_specs(patterns)
        self.patterns = patterns
        self.half_angle = float(half_angle)
        ax = torch.as_tensor(axis, dtype=torch.float64).reshape(3)
        self.register_buffer("frame", _cone_frame(ax))
        self.register_buffer("table", cone_basis_table(self.half_angle))
        G = linear_operator(patterns, ax, self.half_angle)
        sv = torch.linalg.svdvals(G)
        self.determined = bool(sv.numel() == 3 and float(sv[-1]) > 1e-6 * float(sv[0]))
        self.why = None if self.determined else (
            f"the patterns {patterns.names} under a {math.degrees(self.half_angle):g} deg cone do not determine a "
            f"diffuse normal (their Lambertian responses span only {int((sv > 1e-6 * sv[0]).sum())} of the 3 "
            "directions: a constant and gradients along two axes across the camera axis are needed)")
        self.register_buffer("G_pinv", torch.linalg.pinv(G))
        self.register_buffer("K", pattern_coefficients(patterns, self.frame))
        self.register_buffer("start", start_table(self.table, self.K, self.G_pinv, self.frame))
        self.iterations = int(iterations) if iterations is not None else (
            solver_iterations(self.table, self.K, self.G_pinv, self.frame, self.start, self.half_angle)
            if self.determined else 1)
        self._compiled = None

    def compile_blocks(self, enable: bool = True, **options) -> ConeDiffuse:
        """Run the CPU path's full-size blocks (:data:`BLOCK_PIXELS`) through ``torch.compile`` (default off;
        returns ``self``), as :meth:`roughtorch.estimator.Estimator.compile_blocks` does for the estimator.

        Inductor fuses the float64 Gauss-Newton solve's elementwise passes: a 256² LCD tile's solve took
        10-11 ms against 19-21 ms eagerly on the 2-core machines (after an 18 s first compile, cached on disk
        for later processes); the maps agree with eager to float64 round-off (measured 6e-14 on the normal),
        the flags exactly.  The last, shorter block runs eagerly; without a working compiler the first block
        warns once and the solve stays eager.

        Args:
            enable: compile (True) or go back to eager (False).
            options: passed to ``torch.compile`` (defaults of :func:`roughtorch.threads.compile_block`: one
                block shape, the C++ wrapper that releases the GIL).
        """
        self._compiled = compile_block(self._rows, **options) if enable else None
        return self

    def _block_rows(self, y: Tensor) -> dict[str, Tensor]:
        """:meth:`_rows` of one full-size block, compiled when :meth:`compile_blocks` is on."""
        return self._rows(y) if self._compiled is None else run_compiled(self, self._rows, (y,), "ConeDiffuse")

    def forward(self, diffuse: Tensor) -> dict[str, Tensor]:
        P = len(self.patterns)
        if diffuse.dim() != 5 or diffuse.shape[1] != P:
            raise ShapeError(f"diffuse: expected (B, {P}, C, H, W), got {tuple(diffuse.shape)}")
        B, _, C, H, W = diffuse.shape
        N = H * W
        y = diffuse.reshape(B, P, C, N)
        n = block_pixels(BLOCK_PIXELS, N, diffuse)
        if n == N:  # one block: export, autograd, other devices, small inputs
            rows = self._rows(y)
        else:  # cache-sized blocks of pixel rows (the same ops on each; the result does not depend on n)
            dt, dev = diffuse.dtype, diffuse.device
            rows = {"diffuse_albedo": torch.empty(B, C, N, dtype=dt, device=dev),
                    "diffuse_normal": torch.empty(B, 3, N, dtype=dt, device=dev),
                    "valid": torch.empty(B, N, dtype=torch.bool, device=dev)}
            for a in range(0, N, n):
                b = min(N, a + n)
                for k, v in (self._block_rows if b - a == n else self._rows)(y[..., a:b]).items():
                    rows[k][..., a:b] = v
        normal = rows["diffuse_normal"]
        return {"diffuse_albedo": rows["diffuse_albedo"].reshape(B, C, H, W), "diffuse_normal": normal.reshape(B, 3, H, W),
                "diffuse_normals": normal.repeat(1, C, 1).reshape(B, 3 * C, H, W),
                "valid": rows["valid"].reshape(B, 1, H, W)}

    def _rows(self, y: Tensor) -> dict[str, Tensor]:
        """:meth:`forward` on pixel rows ``y (B, P, C, n)``: albedo ``(B, C, n)``, normal ``(B, 3, n)``, valid ``(B, n)``."""
        C = y.shape[2]
        dt = y.dtype
        w = torch.tensor(list(REC709_LUMINANCE) if C == 3 else [1.0 / C] * C, dtype=dt, device=y.device)
        yl = (y * w[None, None, :, None]).sum(2).to(torch.float64)
        d, f64 = y.device, torch.float64
        # the iterative solve runs in float64 (torch and onnxruntime then agree to ~1e-12; float32 rounding of
        # the responses would move the normal by ~1e-6 rad); a few ops per pixel
        fit = fit_cone_diffuse(yl, self.table.to(d, f64), self.frame.to(d, f64),
                               self.K.to(d, f64), self.G_pinv.to(d, f64), self.start.to(d, f64),
                               iterations=self.iterations)
        F, ff = fit["F"], fit["FF"]
        # a non-finite response makes the luminance sum over conditions non-finite (positive weights)
        ok = fit["valid"] & torch.isfinite(yl.sum(1))
        inv = torch.where(ok, 1.0 / torch.where(ok & (ff > 0), ff, 1.0), 0.0).to(dt)
        # per-channel albedos in the input's dtype (rounding ~1e-7 relative), summed over the conditions in
        # order: einsum's batched (1, P) x (P, C) products per pixel cost 9x as much, and a sum over the
        # condition axis rounds by the row's length (the blocks would not give the bits of one block)
        Fd = F.to(dt)
        fy = Fd[:, 0, None] * y[:, 0]
        for p in range(1, y.shape[1]):
            fy = fy + Fd[:, p, None] * y[:, p]
        albedo = fy * inv[:, None]
        # an albedo beyond the input dtype's range (responses near its largest values: the float64 solve
        # does not overflow, its float32 albedo does) is no map value: the pixel is not valid
        ok = ok & torch.isfinite(albedo).all(1)
        albedo = torch.where(ok[:, None], albedo, 0.0)
        normal = torch.where(ok[:, None], torch.nan_to_num(fit["normal"]).to(dt), 0.0)
        return {"diffuse_albedo": albedo, "diffuse_normal": normal, "valid": ok}
