"""Diffuse albedo and normal under a cone emitter (LCD panel, reflective dome; paper §5.1-5.2).

Under an emitter that covers only the cone ``K`` of half-angle ``gamma`` around the axis ``a`` (the
direction toward the camera, capture spec ``coverage_deg``), the Lambertian response to a pattern
``E(w) = w^T A w + b . w + c`` is

    y = rho F(n),   F(n) = 1/pi int_K E(w) max(0, n . w) dw = c m0(n) + b . m1(n) + tr(A m2(n)),

with the clipped-cosine moments ``m0 = 1/pi int_K max(0, n.w) dw``, ``m1 = 1/pi int_K w max(0, n.w) dw``,
``m2 = 1/pi int_K w w^T max(0, n.w) dw``.  The full-sphere identities of Ma et al. (2007) (``M0 = rho``,
``M1 = 2/3 rho n``) do not hold under a cone, and the limited pattern set of eq. 9 does not even determine
``M1_z``; the response model above does.

**Moments of the clipped cosine** (:func:`cone_moment_table`).  By the cone's symmetry they depend on the
normal only through its angle ``theta`` to the axis: in the frame ``(e1, e2, a)`` with
``n = sin(theta) e1 + cos(theta) a`` the non-zero entries are ``m0``, ``m1_1``, ``m1_3``, ``m2_11``,
``m2_22``, ``m2_33``, ``m2_13`` (``e2`` components vanish by the mirror symmetry ``e2 -> -e2``).  Over a
ring of the cone at polar angle ``alpha`` (``w = (sin a cos b, sin a sin b, cos a)``) the clipped cosine is
``A cos(b) + B`` with ``A = sin(theta) sin(alpha)``, ``B = cos(theta) cos(alpha)``, positive on
``|b| < b0 = acos(clip(-B/A, -1, 1))``: the azimuthal integrals are closed-form (``int cos^k``, k <= 3) and
the polar integral is Gauss-Legendre, split at the ring where the horizon starts to cut it
(``alpha = |pi/2 - theta|``, the only kink).  Tabulated in float64 on 4097 angles over ``[0, pi]`` (linear
interpolation error ``h^2/8 f'' ~ 1e-7``), built once per cone angle and kept in memory (about 20 ms).
Exact check: for ``theta <= pi/2 - gamma`` the cone lies in the normal's hemisphere and ``m`` is linear in
``n`` (tests compare against an independent quadrature, :mod:`roughtorch.sim`).

**Per-pixel solve** (:func:`fit_cone_diffuse`).  Start: in the unclipped regime ``y = G (rho n)`` with
``G_p = 1/pi int_K E_p(w) w dw``, so ``x = G^+ y``, ``rho = |x|``, ``n = x/|x|`` (exact there).  Then a fixed
number of Gauss-Newton steps on the luminance responses over the normal's two tangent-plane angles with the
albedo eliminated (variable projection, ``rho(n) = F.y / F.F``); the Jacobian by forward differences of the
interpolated model, the 2x2 system solved in closed form; per-channel albedos ``rho_c = F.y_c / F.F`` at the
luminance normal.  No data-dependent control flow (ONNX-exportable ops only).

A pattern set whose ``G`` has rank < 3 cannot determine the diffuse normal (:attr:`ConeDiffuse.determined`
is False, with :attr:`ConeDiffuse.why`): the maps are then not written (capture spec: never a map of zeros).

References: Ma et al. (2007) (Lambertian moments, diffuse normals); Ghosh et al. (2009) §5.1-5.2.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from ._float64 import Float64Module
from .errors import ShapeError
from .patterns import PatternSet
from .statistics import REC709_LUMINANCE

__all__ = [
    "TABLE_NODES",
    "ConeDiffuse",
    "cone_moment_table",
    "cone_moments_numpy",
    "fit_cone_diffuse",
    "linear_operator",
    "pattern_coefficients",
]

TABLE_NODES = 4097
"""Angles ``theta`` in ``[0, pi]`` of the clipped-cosine table."""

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
    """Clipped-cosine moments over the cone, ``(len(theta), 7)`` float64 (module docstring).

    Columns: ``m0, m1_1, m1_3, m2_11, m2_22, m2_33, m2_13`` in the frame ``(e1, e2, a)`` of a normal at
    angle ``theta`` (radians) from the axis; ``half_angle`` in radians, ``(0, pi]``.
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
    th = np.linspace(0.0, math.pi, nodes)
    t = cone_moments_numpy(th, half_angle)
    t.setflags(write=False)
    return t


def cone_moment_table(half_angle: float, nodes: int = TABLE_NODES) -> Tensor:
    """The table ``(nodes, 7)`` float64 of :func:`cone_moments_numpy` on ``theta = linspace(0, pi, nodes)``
    (built once per cone angle and process)."""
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


def _interp(table: Tensor, theta: Tensor) -> Tensor:
    """Linear interpolation of ``table (T, 7)`` at ``theta (...)`` in ``[0, pi]`` -> ``(7, ...)``."""
    T = int(table.shape[0])  # static table size (an int, not a traced shape)
    u = (theta * ((T - 1) / math.pi)).clamp(0.0, float(T - 1))  # float bounds: the exporter's clamp takes one kind
    i0 = torch.floor(u).clamp(max=float(T - 2))  # the last cell includes its end (float32-safe)
    f = u - i0
    i0 = i0.to(torch.long)
    flat = i0.reshape(-1)
    lo = table.index_select(0, flat).T.reshape((7,) + theta.shape)
    hi = table.index_select(0, flat + 1).T.reshape((7,) + theta.shape)
    return lo + (hi - lo) * f


def pattern_coefficients(patterns: PatternSet, frame: Tensor) -> Tensor:
    """``K (P, 10)`` float64: ``F_p(n) = K_p . basis(n)`` (:func:`_basis`), from the patterns' ``(A, b, c)``
    expressed in the cone frame ``(e1, e2, a)`` (rows of ``frame``).

    With ``n = sin(theta) (cos(phi) e1 + sin(phi) e2) + cos(theta) a`` the frame of the normal is
    ``E1 = cos(phi) e1 + sin(phi) e2``, ``E2 = a x E1``, and ``c m0 + b . m1 + tr(A m2)`` expands into the ten
    products of the coefficients ``c, b1, b2, b3, A11, A22, A12, A33, A13, A23`` with the basis below.
    """
    b = patterns.b @ frame.T  # (P, 3) local
    A = frame @ patterns.A @ frame.T  # (P, 3, 3) local
    return torch.stack([patterns.c, b[:, 0], b[:, 1], b[:, 2], A[:, 0, 0], A[:, 1, 1], A[:, 0, 1], A[:, 2, 2],
                        A[:, 0, 2], A[:, 1, 2]], 1)


def _basis(n: Tensor, table: Tensor, frame: Tensor) -> Tensor:
    """The ten basis functions ``(B, 10, N)`` of :func:`pattern_coefficients` at unit normals ``n (B, 3, N)``.

    ``cos(phi), sin(phi)`` fall back to ``(1, 0)`` on the axis, where every term they multiply vanishes
    (``m1_1``, ``m2_11 - m2_22`` and ``m2_13`` are 0 at ``theta = 0`` and ``pi``), so the model is continuous.
    """
    loc = torch.einsum("ki,bin->bkn", frame, n)
    u1, u2, c = loc.unbind(1)
    s = torch.sqrt(u1 * u1 + u2 * u2)
    den = 1.0 + c  # theta = 2 atan(s / (1 + c)): accurate near the axis, and exports (atan2 is decomposed in ONNX)
    ratio = s / torch.where(den > 1e-30, den, 1.0)
    # onnxruntime's CPU Atan has a float32 kernel only: float64 input goes through float32 (1e-7 rad)
    at = torch.atan(ratio.to(torch.float32)).to(ratio.dtype) if ratio.dtype == torch.float64 else torch.atan(ratio)
    theta = torch.where(den > 1e-30, 2.0 * at, math.pi)
    ok = s > 1e-12
    inv = torch.where(ok, 1.0 / torch.where(ok, s, 1.0), 0.0)
    cp = torch.where(ok, u1 * inv, 1.0)
    sp = u2 * inv
    m0, m11, m13, m211, m222, m233, m213 = _interp(table, theta).unbind(0)
    cc, ss, cs = cp * cp, sp * sp, cp * sp
    return torch.stack([m0, m11 * cp, m11 * sp, m13, m211 * cc + m222 * ss, m211 * ss + m222 * cc,
                        2.0 * (m211 - m222) * cs, m233, 2.0 * m213 * cp, 2.0 * m213 * sp], 1)


def _model(n: Tensor, table: Tensor, frame: Tensor, K: Tensor) -> Tensor:
    """Unit-albedo responses ``F (B, P, N)`` of unit normals ``n (B, 3, N)`` (``K (P, 10)``, same dtype)."""
    return torch.einsum("pk,bkn->bpn", K, _basis(n, table, frame))


def _project(F: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Albedo ``rho = F.y / F.F`` ``(B, N)`` and the residual ``y - rho F`` ``(B, P, N)``."""
    ff = (F * F).sum(1)
    ok = ff > 0
    rho = torch.where(ok, (F * y).sum(1) / torch.where(ok, ff, 1.0), 0.0)
    return rho, y - rho[:, None] * F


def fit_cone_diffuse(
    y: Tensor,
    table: Tensor,
    frame: Tensor,
    K: Tensor,
    G_pinv: Tensor,
    *,
    iterations: int = 8,
    step: float = 1e-3,
    min_condition: float = 1e-4,
) -> dict[str, Tensor]:
    """Gauss-Newton fit of ``y = rho F(n)`` per pixel (module docstring).

    Args:
        y: luminance diffuse responses ``(B, P, N)``.
        table: :func:`cone_moment_table`; frame: :func:`_cone_frame` rows; K: :func:`pattern_coefficients`;
            G_pinv: ``(3, P)`` pseudo-inverse of :func:`linear_operator` (all in y's dtype).
        iterations: Gauss-Newton steps (fixed); step: finite-difference step (radians; forward differences:
            the Jacobian only steers the steps, the solution is where the residual's gradient vanishes).
        min_condition: smallest eigenvalue of the scaled Gauss-Newton matrix ``J^T J / |y|^2`` (per
            radian^2) at the solution below which the normal is undetermined (e.g. a cone at the horizon).
    Returns:
        ``albedo (B, N)``, ``normal (B, 3, N)``, ``F (B, P, N)`` (unit-albedo model at the solution) and
        ``valid (B, N)`` bool.
    """
    x0 = torch.einsum("kp,bpn->bkn", G_pinv, y)
    l0 = torch.linalg.vector_norm(x0, dim=1, keepdim=True)
    a = frame[2][None, :, None].to(y)
    n = torch.where(l0 > 0, x0 / torch.where(l0 > 0, l0, 1.0), a)
    yy = (y * y).sum(1).clamp_min(torch.finfo(y.dtype).tiny)

    def tangents(n: Tensor) -> tuple[Tensor, Tensor]:
        # a branch-free basis of the plane orthogonal to n (Duff et al. 2017)
        x, yv, z = n.unbind(1)
        sg = torch.where(z >= 0, 1.0, -1.0).to(z)
        k = -1.0 / (sg + z)
        bxy = x * yv * k
        t1 = torch.stack([1.0 + sg * x * x * k, sg * bxy, -sg * x], 1)
        t2 = torch.stack([bxy, sg + yv * yv * k, -yv], 1)
        return t1, t2

    def resid(n: Tensor) -> Tensor:
        return _project(_model(n, table, frame, K), y)[1]

    def unit(v: Tensor) -> Tensor:  # components summed explicitly: a norm over the 3-long dim 1 is a slow path
        n2 = v[:, 0:1] * v[:, 0:1] + v[:, 1:2] * v[:, 1:2] + v[:, 2:3] * v[:, 2:3]
        return v * torch.rsqrt(n2.clamp_min(1e-60))

    h = float(step)
    cond = torch.zeros_like(yy)
    for _ in range(iterations):  # fixed count: no data-dependent control flow
        t1, t2 = tangents(n)
        r = resid(n)
        j1 = (resid(unit(n + h * t1)) - r) / h
        j2 = (resid(unit(n + h * t2)) - r) / h
        a11, a12, a22 = (j1 * j1).sum(1), (j1 * j2).sum(1), (j2 * j2).sum(1)
        g1, g2 = (j1 * r).sum(1), (j2 * r).sum(1)
        lam = 1e-9 * (a11 + a22) + torch.finfo(y.dtype).tiny
        d11, d22 = a11 + lam, a22 + lam
        det = d11 * d22 - a12 * a12
        okd = det > 0
        inv = torch.where(okd, 1.0 / torch.where(okd, det, 1.0), 0.0)
        s1 = -(d22 * g1 - a12 * g2) * inv
        s2 = -(d11 * g2 - a12 * g1) * inv
        sl = torch.sqrt(s1 * s1 + s2 * s2)
        cap = torch.where(sl > 0.3, 0.3 / torch.where(sl > 0, sl, 1.0), 1.0)  # trust region (radians)
        n = unit(n + (s1 * cap)[:, None] * t1 + (s2 * cap)[:, None] * t2)
        tr = (a11 + a22) / yy
        dt = (a11 * a22 - a12 * a12) / (yy * yy)
        cond = 0.5 * tr - torch.sqrt((0.25 * tr * tr - dt).clamp_min(0.0))
    F = _model(n, table, frame, K)
    rho, _ = _project(F, y)
    ff = (F * F).sum(1)
    valid = (ff > 0) & (rho > 0) & (cond > min_condition) & torch.isfinite(rho) & (l0[:, 0] > 0)
    return {"albedo": rho, "normal": n, "F": F, "valid": valid}


class ConeDiffuse(Float64Module):
    """Diffuse albedo (per channel) and normal (luminance) from diffuse responses under a cone emitter.

    Args:
        patterns: the conditions, in the order of the responses' ``P`` axis.
        axis: ``(3,)`` cone axis (toward the camera); half_angle: radians.
        iterations: Gauss-Newton steps.

    Attributes:
        determined: whether the pattern set determines albedo and normal (rank of ``G`` is 3);
        why: the reason when it does not (None otherwise).

    Forward:
        diffuse ``(B, P, C, H, W)`` -> ``diffuse_albedo (B, C, H, W)``, ``diffuse_normal (B, 3, H, W)``,
        ``diffuse_normals (B, 3C, H, W)`` (the luminance normal per channel) and ``valid (B, 1, H, W)`` bool.
        Every value is finite; invalid pixels are 0.

    Example:
        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
        >>> cd.determined
        True
    """

    def __init__(self, patterns: PatternSet | Sequence, axis, half_angle: float, iterations: int = 8) -> None:
        super().__init__()
        if not isinstance(patterns, PatternSet):
            patterns = PatternSet.from_specs(patterns)
        self.patterns = patterns
        self.half_angle = float(half_angle)
        self.iterations = int(iterations)
        ax = torch.as_tensor(axis, dtype=torch.float64).reshape(3)
        self.register_buffer("frame", _cone_frame(ax))
        self.register_buffer("table", cone_moment_table(self.half_angle))
        G = linear_operator(patterns, ax, self.half_angle)
        sv = torch.linalg.svdvals(G)
        self.determined = bool(sv.numel() == 3 and float(sv[-1]) > 1e-6 * float(sv[0]))
        self.why = None if self.determined else (
            f"the patterns {patterns.names} under a {math.degrees(self.half_angle):g} deg cone do not determine a "
            f"diffuse normal (their Lambertian responses span only {int((sv > 1e-6 * sv[0]).sum())} of the 3 "
            "directions: a constant and gradients along two axes across the camera axis are needed)")
        self.register_buffer("G_pinv", torch.linalg.pinv(G))
        self.register_buffer("K", pattern_coefficients(patterns, self.frame))

    def forward(self, diffuse: Tensor) -> dict[str, Tensor]:
        P = len(self.patterns)
        if diffuse.dim() != 5 or diffuse.shape[1] != P:
            raise ShapeError(f"diffuse: expected (B, {P}, C, H, W), got {tuple(diffuse.shape)}")
        B, _, C, H, W = diffuse.shape
        dt = diffuse.dtype
        y = diffuse.reshape(B, P, C, H * W)
        w = torch.tensor(list(REC709_LUMINANCE) if C == 3 else [1.0 / C] * C, dtype=dt, device=diffuse.device)
        yl = (y * w[None, None, :, None]).sum(2)
        d, f64 = diffuse.device, torch.float64
        # the iterative solve runs in float64 (its forward-difference Jacobian and 8 steps would otherwise
        # amplify float32 rounding to ~1e-4 and differ between torch and onnxruntime); a few ops per pixel
        fit = fit_cone_diffuse(yl.to(f64), self.table.to(d, f64), self.frame.to(d, f64),
                               self.K.to(d, f64), self.G_pinv.to(d, f64),
                               iterations=self.iterations)
        F = fit["F"]
        ff = (F * F).sum(1)
        ok = fit["valid"] & torch.isfinite(y).all(1).all(1)
        inv = torch.where(ok, 1.0 / torch.where(ok & (ff > 0), ff, 1.0), 0.0)
        albedo = (torch.einsum("bpn,bpcn->bcn", F, y.to(f64)) * inv[:, None]).to(dt)
        albedo = torch.nan_to_num(albedo, nan=0.0, posinf=0.0, neginf=0.0)
        normal = torch.where(ok[:, None], torch.nan_to_num(fit["normal"]).to(dt), 0.0)
        return {"diffuse_albedo": albedo.reshape(B, C, H, W), "diffuse_normal": normal.reshape(B, 3, H, W),
                "diffuse_normals": normal.repeat(1, C, 1).reshape(B, 3 * C, H, W),
                "valid": ok.reshape(B, 1, H, W)}
