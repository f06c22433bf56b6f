"""Per-pixel inversion of a forward table: from measured lobe statistics to roughness, normal and tangent.

Unknowns: the true normal ``n`` and the tangent-plane tensor ``Q = R(ph) diag(a_u^2, a_v^2) R(ph)^T`` in the
plane frame ``(p, s)`` of ``n`` (smooth through isotropy, where ``ph`` is undefined).  Start: one lookup in
the resampled inverse table (:func:`inverse_table`) where it explains the measurement better than the crude
start ``n = n_s``, ``Q = C / 2``.  Each of a fixed number of iterations: one Newton step for ``Q`` on the
three covariance equations (Jacobian by finite differences of the interpolated table, 3x3 solved by the
adjugate), then the normal is rotated by the minimal rotation taking the predicted specular normal to the
measured one.  Multilinear interpolation is an explicit ``2^D``-corner gather.  No data-dependent control
flow: the graph exports to ONNX.

References:
    Ghosh et al. 2009, §5.2; Walter et al. 2007 (roughness conventions).
"""
from __future__ import annotations

import contextlib
import hashlib
import math

import numpy as np
import torch

from ..errors import RoughtorchError
from ..statistics import (
    clamp_nan,
    dot,
    eig2x2_symmetric,
    rotate_minimal,
    safe_normalize,
    sign_normalize_axis,
)
from .frames import plane_frame
from .table import MappingTable, cache_dir, load_table, save_table

__all__ = ["TableInterpolator", "forward_lookup", "inverse_table", "invert"]


class TableInterpolator:
    """Multilinear interpolation of a table on a regular grid, clamped to the grid.

    Vectorised for export: the ``2^D`` corners (``D`` = axes with more than one node) are one constant
    offset vector added to the base index, gathered with a single ``index_select`` and weighted by
    ``prod_d (bit_d ? f_d : 1 - f_d)`` (one matmul); the Python loop over the ``D <= 4`` axes only builds
    the graph (elementwise per axis: no reductions over a length-D dimension, which are slow on CPU).

    Examples:
        >>> from roughtorch.mapping import get_table
        >>> table = get_table("ward")
        >>> interp = TableInterpolator(table, torch.zeros(1, dtype=torch.float64))
        >>> interp.shape == table.values.shape[:4], interp.K, interp.active  # axes with more than one node
        (True, 7, [0, 1, 2, 3])
    """

    def __init__(self, table: MappingTable, like: torch.Tensor) -> None:
        vals = torch.as_tensor(table.values).to(like)
        self.shape = tuple(vals.shape[:4])
        self.K = vals.shape[4]
        self.flat = vals.reshape(-1, self.K)
        self.active = [d for d in range(4) if self.shape[d] > 1]
        strides = [int(np.prod(self.shape[d + 1:])) for d in range(4)]
        axes = table.axes
        f64 = {"dtype": torch.float64}
        self.lo = torch.tensor([float(axes[d][0]) for d in self.active], **f64).to(like)
        self.inv_step = torch.tensor([1.0 / float(axes[d][1] - axes[d][0]) for d in self.active], **f64).to(like)
        self.umax = torch.tensor([self.shape[d] - 1.0 for d in self.active], **f64).to(like)
        self.imax = torch.tensor([self.shape[d] - 2.0 for d in self.active], **f64).to(like)
        self.strides = torch.tensor([strides[d] for d in self.active], dtype=torch.long, device=like.device)
        D = len(self.active)
        bits = torch.tensor([[(c >> k) & 1 for k in range(D)] for c in range(2 ** D)], dtype=torch.long,
                            device=like.device)
        self.offsets = (bits * self.strides).sum(-1)  # (2^D,)
        self.bits = bits.to(torch.bool)
        self._lo = [float(axes[d][0]) for d in self.active]  # graph constants of __call__
        self._inv = [1.0 / float(axes[d][1] - axes[d][0]) for d in self.active]
        self._umax = [self.shape[d] - 1.0 for d in self.active]
        self._imax = [self.shape[d] - 2.0 for d in self.active]
        self._strides = [strides[d] for d in self.active]

    def __call__(self, coords: list[torch.Tensor]) -> torch.Tensor:
        """``coords``: 4 tensors of one shape ``(...)`` (log a_u, q, phi, theta) -> ``(..., K)``."""
        if not self.active:
            return self.flat[0].expand(*coords[0].shape, self.K)
        # per axis, elementwise (no reductions over the short axis dimension: they are slow on CPU)
        base, w = None, None
        for j, d in enumerate(self.active):
            # a NaN coordinate (a diverged Newton iterate) reads the first node instead of an undefined index
            u = clamp_nan((coords[d] - self._lo[j]) * self._inv[j], 0.0, self._umax[j])
            i0 = torch.minimum(torch.floor(u), torch.full_like(u, self._imax[j]))
            f = (u - i0)[..., None]
            term = i0.to(torch.long) * self._strides[j]
            base = term if base is None else base + term
            wj = torch.where(self.bits[:, j], f, 1.0 - f)  # (..., 2^D)
            w = wj if w is None else w * wj
        lin = base[..., None] + self.offsets  # (..., 2^D)
        vals = torch.index_select(self.flat, 0, lin.reshape(-1)).reshape(*lin.shape, self.K)
        return (w[..., None, :] @ vals)[..., 0, :]


def _q_to_params(Q):
    """``Q = (qpp, qps, qss)`` -> ``a_u^2 >= a_v^2``, ``cos/sin`` of the major axis in ``(p, s)``."""
    l1, l2, ct, st = eig2x2_symmetric(Q[..., 0], Q[..., 1], Q[..., 2])
    return l1, l2, ct, st


def forward_lookup(interp: TableInterpolator, Q: torch.Tensor, theta: torch.Tensor, alpha_min: float) -> torch.Tensor:
    """Interpolated forward map at tangent-plane tensors ``Q (..., 3)`` and view angles ``theta (...)``.

    Returns ``(..., 7)``: predicted ``c_pp, c_ps, c_ss`` (absolute), ``n_s . p, n_s . s`` (absolute), ``M0``, spread.

    Examples:
        >>> from roughtorch.mapping import get_table
        >>> table = get_table("ward")
        >>> Q = torch.tensor([[0.04, 0.0, 0.04]], dtype=torch.float64)  # isotropic, alpha 0.2
        >>> F = forward_lookup(TableInterpolator(table, Q), Q, torch.zeros(1, dtype=torch.float64),
        ...                    math.exp(table.axes[0][0]))  # seen along the normal
        >>> round(F[0, 0].item(), 4), round(F[0, 2].item(), 4), round(F[0, 5].item(), 3)  # c_pp, c_ss, M0
        (0.0625, 0.0625, 0.892)
    """
    l1, l2, ct, st = _q_to_params(Q)
    tiny = alpha_min * alpha_min * 1e-2
    l1c = l1.clamp_min(tiny)
    q = (l2.clamp_min(0.0) / l1c).clamp(0.0, 1.0)
    phi = torch.atan2(st, ct)  # (-pi/2, pi/2]
    sgn = torch.where(phi < 0, -1.0, 1.0).to(phi.dtype)
    out = interp([0.5 * torch.log(l1c), q, phi.abs(), theta])
    flip_mask = torch.tensor([False, True, False, False, True, False, False], device=Q.device)
    scale_mask = torch.tensor([True, True, True, True, True, False, False], device=Q.device)
    flip = torch.where(flip_mask, sgn[..., None], 1.0)
    scale = torch.where(scale_mask, l1c[..., None], 1.0)
    return out * flip * scale


def _solve3(J: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``J x = b`` for ``(..., 3, 3)`` by the adjugate (0 where singular)."""
    a, bb, c = J[..., 0, 0], J[..., 0, 1], J[..., 0, 2]
    d, e, f = J[..., 1, 0], J[..., 1, 1], J[..., 1, 2]
    g, h, i = J[..., 2, 0], J[..., 2, 1], J[..., 2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + bb * B + c * C
    adj = torch.stack([
        torch.stack([A, -(bb * i - c * h), bb * f - c * e], -1),
        torch.stack([B, a * i - c * g, -(a * f - c * d)], -1),
        torch.stack([C, -(a * h - bb * g), a * e - bb * d], -1),
    ], -2)
    ok = det.abs() > torch.finfo(J.dtype).tiny * 1e6
    inv_det = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
    return (adj @ b[..., None])[..., 0] * inv_det[..., None]


def _project_pd(Q, lo2, hi2):
    l1, l2, ct, st = _q_to_params(Q)
    l1 = l1.clamp(lo2, hi2)
    l2 = l2.clamp(lo2, hi2)
    c2, s2, cs = ct * ct, st * st, ct * st
    return torch.stack([l1 * c2 + l2 * s2, (l1 - l2) * cs, l1 * s2 + l2 * c2], -1)


def _misfit(interp, C, trace, ns, v, n, Q, amin):
    """How well ``(n, Q)`` explains the measured ``C`` and ``n_s`` (L1, relative covariance + normal)."""
    F = forward_lookup(interp, Q, torch.acos(dot(n, v, keepdim=True)[..., 0].clamp(-1.0, 1.0)), amin)
    return (C - F[..., :3]).abs().sum(-1) / trace + (_predicted_ns(F, n, v) - ns).abs().sum(-1)


def _predicted_ns(F, n, v):
    """The specular normal predicted by table values ``F (..., 7)`` around the normal ``n``."""
    p, s = plane_frame(n, v)
    xs, ys = F[..., 3:4], F[..., 4:5]
    zs = torch.sqrt((1 - xs * xs - ys * ys).clamp_min(0.0))
    ns_pred, _ = safe_normalize(xs * p + ys * s + zs * n)
    return ns_pred


def _start(table, interp, r, ns, C, v, trace, lo2, hi2, amin, use_inverse):
    """Start ``(n, Q, Qiso)``: the crude start ``n = n_s``, ``Q = C / 2`` (the measured frame is close to
    ``(p, s)`` carried onto the plane orthogonal to ``r``, and Ward's sigma ~ sqrt(2) alpha near normal view),
    replaced by the inverse table's start where that explains the measurement better (it can be poor for
    measurements outside its range, e.g. a wrong root of the tangent pull-back)."""
    n = ns
    Q = _project_pd(0.5 * C, lo2, hi2)
    Qiso = 0.25 * trace
    if not use_inverse:
        return n, Q, Qiso
    n_i, Q_i = _inverse_start(table, r, ns, C, v)
    Q_i = _project_pd(Q_i, lo2, hi2)
    use = _misfit(interp, C, trace, ns, v, n_i, Q_i, amin) < _misfit(interp, C, trace, ns, v, n, Q, amin)
    n = torch.where(use[..., None], n_i, n)
    Q = torch.where(use[..., None], Q_i, Q)
    Qiso = torch.where(use, (0.5 * (Q_i[..., 0] + Q_i[..., 2])).clamp(lo2, hi2), Qiso)
    return n, Q, Qiso


def _newton_step(interp, C, trace, ns, v, iso, n, Q, Qiso, lo2, hi2, amin, eye_iso, eye3):
    """One iteration: a Newton step for ``Q`` (and the isotropic trace ``Qiso``), then the normal update;
    ``eye_iso (N, 3)`` is ``(1, 0, 1)`` per pixel and ``eye3`` the 3x3 identity (built once by the caller)."""
    theta = torch.acos(dot(n, v, keepdim=True)[..., 0].clamp(-1.0, 1.0))
    # one batched lookup: Q, Q + h e_k (finite-difference Jacobian), the isotropic trace and trace + h
    h = 1e-3 * (Q[..., 0] + Q[..., 2]).clamp_min(lo2)
    hi = 1e-3 * Qiso.clamp_min(lo2)
    Qs = torch.cat([Q[..., None, :], Q[..., None, :] + h[..., None, None] * eye3,
                    Qiso[..., None, None] * eye_iso[..., None, :],
                    (Qiso + hi)[..., None, None] * eye_iso[..., None, :]], -2)  # (N, 6, 3)
    Fs = forward_lookup(interp, Qs, theta[..., None].expand(Qs.shape[:-1]), amin)
    F0 = Fs[..., 0, :]
    J = ((Fs[..., 1:4, :3] - F0[..., None, :3]) / h[..., None, None]).transpose(-1, -2)
    Qn = _project_pd(Q + _solve3(J, C - F0[..., :3]), lo2, hi2)
    # isotropic scalar Newton step on the trace
    ti, ti2 = Fs[..., 4, 0] + Fs[..., 4, 2], Fs[..., 5, 0] + Fs[..., 5, 2]
    slope = (ti2 - ti) / hi
    ok = slope.abs() > 0
    step = torch.where(ok, (trace - ti) / torch.where(ok, slope, torch.ones_like(slope)), torch.zeros_like(slope))
    Qiso = (Qiso + step).clamp(lo2, hi2)
    Q = torch.where(iso[..., None], Qiso[..., None] * eye_iso, Qn)
    # normal update: rotate n by the rotation taking the predicted specular normal to the measured one
    ns_pred = _predicted_ns(forward_lookup(interp, Q, theta, amin), n, v)
    n, _ = safe_normalize(rotate_minimal(n, ns_pred, ns))
    return n, Q, Qiso


def _result(interp, C, trace, v, iso, n, Q, lo2, amin):
    """The output dict of :func:`invert` at the final ``(n, Q)``."""
    theta = torch.acos(dot(n, v, keepdim=True)[..., 0].clamp(-1.0, 1.0))
    F = forward_lookup(interp, Q, theta, amin)
    res = (C - F[..., :3]).abs().sum(-1) / trace
    res = torch.where(iso, ((F[..., 0] + F[..., 2]) - trace).abs() / trace, res)
    l1, l2, ct, st = _q_to_params(Q)
    p, s = plane_frame(n, v)
    t = ct[..., None] * p + st[..., None] * s
    return {
        "a_u": torch.sqrt(l1.clamp_min(0.0)),
        "a_v": torch.sqrt(l2.clamp_min(0.0)),
        "normal": n,
        "tangent": sign_normalize_axis(t),
        "theta": theta,
        "residual": res,
        "albedo_factor": F[..., 5],
        "spread": F[..., 6],
        "q": (l2 / l1.clamp_min(lo2)),
    }


def invert(
    table: MappingTable,
    r: torch.Tensor,
    ns: torch.Tensor,
    cov: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    v: torch.Tensor,
    isotropic: torch.Tensor | None = None,
    iterations: int = 10,
    start: bool = True,
) -> dict[str, torch.Tensor]:
    """Per-pixel inversion (module docstring).

    ``start=True`` starts the Newton iterations from one lookup in the resampled inverse table
    (:func:`inverse_table`), so a few iterations suffice (the exported graph stays small); ``False`` from
    ``n = n_s``, ``Q = C / 2``.

    Args:
        r, ns, v: ``(N, 3)`` measured reflection vector, specular normal and view vector.
        cov: measured ``(c_pp, c_ps, c_ss)`` ``(N,)`` each, in :func:`roughtorch.mapping.measured_frame`.
        isotropic: ``(N,)`` bool, pixels to invert with ``a_u = a_v`` on the trace only.
    Returns:
        dict of ``a_u, a_v (N,)``, ``normal, tangent (N, 3)``, ``theta (N,)``, ``residual (N,)`` (relative),
        ``albedo_factor (N,)`` (the lobe's directional albedo ``M0`` at unit scale), ``spread (N,)``, ``q (N,)``.

    Examples:
        >>> from roughtorch.mapping import exact_measurements, get_table
        >>> from roughtorch.sim import QuadratureRule
        >>> z, x = torch.eye(3, dtype=torch.float64)[[2, 0]][:, None]  # normal = view = z, tangent x
        >>> a = torch.tensor([0.2], dtype=torch.float64)
        >>> m = exact_measurements("ward", a, a, z, z, x, rule=QuadratureRule(24, 48))
        >>> out = invert(get_table("ward"), m["r"], m["ns"], m["cov"], z)
        >>> round(float(out["a_u"]), 2), round(float(out["a_v"]), 2)
        (0.2, 0.2)
        >>> [round(v, 6) + 0.0 for v in out["normal"][0].tolist()]
        [0.0, 0.0, 1.0]
    """
    interp = TableInterpolator(table, r)
    amin, amax = float(math.exp(table.axes[0][0])), float(math.exp(table.axes[0][-1]))
    lo2, hi2 = (0.5 * amin) ** 2, (1.5 * amax) ** 2
    C = torch.stack(cov, -1)
    trace = (C[..., 0] + C[..., 2]).clamp_min(torch.finfo(C.dtype).tiny)
    iso = torch.zeros_like(trace, dtype=torch.bool) if isotropic is None else isotropic
    if table.isotropic:
        iso = torch.ones_like(iso)
    n, Q, Qiso = _start(table, interp, r, ns, C, v, trace, lo2, hi2, amin, start)
    eye_iso = torch.stack([torch.ones_like(trace), torch.zeros_like(trace), torch.ones_like(trace)], -1)
    eye3 = torch.eye(3, dtype=C.dtype, device=C.device)
    for _ in range(iterations):  # a fixed number of steps (exportable, no data-dependent control flow)
        n, Q, Qiso = _newton_step(interp, C, trace, ns, v, iso, n, Q, Qiso, lo2, hi2, amin, eye_iso, eye3)
    return _result(interp, C, trace, v, iso, n, Q, lo2, amin)


def _inverse_axes(table: MappingTable) -> list[np.ndarray]:
    """Axes of the inverse table: ``0.5 log lambda1`` of the measured covariance, ``rho = sqrt(lambda2/lambda1)``,
    the measured major axis angle ``phi_m in [0, pi/2]`` in :func:`measured_frame`, and ``theta_s`` (specular
    normal to view)."""
    la, q, ph, th = table.axes
    lo, hi = math.log(0.5 * math.exp(la[0])), math.log(2.0 * math.exp(la[-1]))
    la_m = np.linspace(lo, hi, len(la))
    if table.isotropic:
        return [la_m, np.ones(1), np.zeros(1), th.copy()]
    rho = np.linspace(0.1, 1.0, len(q) + 1)
    return [la_m, rho, ph.copy(), th.copy()]


def inverse_table(table: MappingTable, iterations: int = 10) -> MappingTable:
    """The forward table resampled as an inverse table (memoised on ``table``).

    Each node is a measured lobe (axes of :func:`_inverse_axes`) in a canonical configuration
    (``n_s = z``, ``v`` in the xz plane); it is inverted with ``iterations`` Newton steps from the crude
    start and stored as ``(n . p_s, n . s_s, Q_pp, Q_ps, Q_ss)`` with ``Q`` divided by ``lambda1`` (``p_s, s_s``
    the plane frame of ``n_s``; ``Q`` in the plane frame of the true normal).  Used only as a start: the
    Newton iterations on the forward table that follow make the result independent of its resolution.

    Examples:
        >>> from roughtorch.mapping import get_table
        >>> table = get_table("ward")
        >>> inv = inverse_table(table)  # built once, then cached on disk and memoised
        >>> inv is inverse_table(table), inv.values.shape[-1]
        (True, 7)
    """
    if table.inverse is not None:
        return table.inverse
    digest = hashlib.sha256(np.ascontiguousarray(table.values, np.float32).tobytes()).hexdigest()[:16]
    path = cache_dir() / "lut" / f"inverse-{table.key()}-{digest}-{iterations}.npz"
    if path.is_file():
        with contextlib.suppress(RoughtorchError):  # a damaged cache entry is rebuilt below
            inv = load_table(path)
            table.inverse = inv
            return inv
    axes = _inverse_axes(table)
    g = [torch.as_tensor(a, dtype=torch.float32) for a in axes]  # the table's precision
    L, Rh, P, T = (x.reshape(-1) for x in torch.meshgrid(*g, indexing="ij"))
    z = torch.zeros_like(T)
    ns = torch.stack([z, z, torch.ones_like(z)], -1)
    v = torch.stack([torch.sin(T), z, torch.cos(T)], -1)
    r = 2 * dot(ns, v, keepdim=True) * ns - v
    l1 = torch.exp(2 * L)
    l2 = l1 * Rh * Rh
    c, s_ = torch.cos(P), torch.sin(P)
    cov = (l1 * c * c + l2 * s_ * s_, (l1 - l2) * c * s_, l1 * s_ * s_ + l2 * c * c)  # in (e_p, e_s)
    iso = torch.ones_like(T, dtype=torch.bool) if table.isotropic else None
    out = invert(table, r, ns, cov, v, isotropic=iso, iterations=iterations, start=False)
    n = out["normal"]
    p_s, s_s = plane_frame(ns, v)
    pt, st_ = plane_frame(n, v)
    tt = out["tangent"]
    ct, sn = (tt * pt).sum(-1), (tt * st_).sum(-1)
    a2, b2 = out["a_u"] ** 2, out["a_v"] ** 2
    Q = torch.stack([a2 * ct * ct + b2 * sn * sn, (a2 - b2) * ct * sn, a2 * sn * sn + b2 * ct * ct], -1) / l1[:, None]
    vals = torch.cat([(n * p_s).sum(-1, keepdim=True), (n * s_s).sum(-1, keepdim=True), Q, torch.zeros_like(Q[:, :2])], -1)
    shape = [len(a) for a in axes] + [vals.shape[-1]]
    inv = MappingTable(table.model, axes, vals.reshape(shape).to(torch.float32).numpy(), table.emitter, table.layout,
                       source="built", path=str(path))
    table.inverse = inv
    with contextlib.suppress(OSError):  # a read-only cache is not an error: the table stays in memory
        save_table(inv, path)
    return inv


def _inverse_start(table: MappingTable, r, ns, C, v):
    """Start ``(n (N, 3), Q (N, 3))`` of the inversion: one lookup in :func:`inverse_table`."""
    inv = inverse_table(table)
    interp = TableInterpolator(inv, r)
    l1, l2, ct, st = eig2x2_symmetric(C[..., 0], C[..., 1], C[..., 2])
    l1c = l1.clamp_min(torch.finfo(C.dtype).tiny)
    rho = torch.sqrt((l2.clamp_min(0.0) / l1c).clamp(0.0, 1.0))
    phi = torch.atan2(st, ct)
    sgn = torch.where(phi < 0, -1.0, 1.0).to(phi.dtype)
    theta_s = torch.acos(dot(ns, v, keepdim=True)[..., 0].clamp(-1.0, 1.0))
    F = interp([0.5 * torch.log(l1c), rho, phi.abs(), theta_s])
    p_s, s_s = plane_frame(ns, v)
    x, y = F[..., 0:1], sgn[..., None] * F[..., 1:2]
    zc = torch.sqrt((1 - x * x - y * y).clamp_min(0.0))
    n, _ = safe_normalize(x * p_s + y * s_s + zc * ns)
    Q = torch.stack([F[..., 2], sgn * F[..., 3], F[..., 4]], -1) * l1c[..., None]
    return n, Q


def lobe_albedo(table: MappingTable, a_u: torch.Tensor, a_v: torch.Tensor, normal: torch.Tensor,
                tangent: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """The model's directional albedo at unit scale ``a(v, roughness)`` from the table's ``albedo`` column.

    Args:
        a_u, a_v: ``(N,)`` equivalent roughness pair (``a_u >= a_v`` not required).
        normal, tangent, view: ``(N, 3)`` unit surface normal, tangent (``a_u`` axis) and view vector.
    Returns:
        ``(N,)``: ``M0`` of the unit-scale lobe for that configuration (continuous: the quadrature; stage
        table: the median LED sum), so that ``specular_albedo = rho_s * a``.

    Examples:
        >>> from roughtorch.mapping import get_table
        >>> z, x = torch.eye(3, dtype=torch.float64)[[2, 0]][:, None]  # normal = view = z, tangent x
        >>> a = torch.tensor([0.2], dtype=torch.float64)
        >>> round(lobe_albedo(get_table("ward"), a, a, z, x, z).item(), 3)  # the quadrature gives 0.8949
        0.892
    """
    p, s = plane_frame(normal, view)
    c, sn = (tangent * p).sum(-1), (tangent * s).sum(-1)
    a2, b2 = a_u * a_u, a_v * a_v
    Q = torch.stack([a2 * c * c + b2 * sn * sn, (a2 - b2) * c * sn, a2 * sn * sn + b2 * c * c], -1)
    theta = torch.acos(dot(normal, view, keepdim=True)[..., 0].clamp(-1.0, 1.0))
    amin = float(math.exp(table.axes[0][0]))
    return forward_lookup(TableInterpolator(table, a_u), Q, theta, amin)[..., 5]

