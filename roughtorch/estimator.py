"""The composed per-pixel estimator: responses + view vectors in, the capture spec's maps out.

Methods (paper §3 and §5.2; spec ``setup`` picks the default):

``full``
    All nine unknowns determined (e.g. the 9 SH conditions, or constant + 3 linear + 5 second-order
    gradients).  Covariance ``Sigma = M2/M0 - mu mu^T`` rotated into the frame of the reflection vector
    (the paper's SH rotation), 2x2 block eigensolve -> ``sigma_u >= sigma_v`` and the lobe's major axis,
    mapped to the surface tangent.
``isotropic``
    The paper's 7 conditions (constant, 3 linear, Z^2, XZ, X^2 - Y^2) or any set whose undetermined part of
    ``M2`` is confined to one axis ``a`` (for the paper's set ``a = y``: ``M2_xy``, ``M2_yz`` are unknown).
    The variance is read along ``d = normalize(a x r)``, the Z axis of a rotated SH frame orthogonal to the
    reflection vector (§3): ``sigma^2 = d^T (M2 / M0) d``, reported as ``sigma_u = sigma_v``.  With a set
    that determines everything, the isotropic variance is the mean of the two eigenvalues.
``limited``
    LCD panel / reflective dome (eq. 9): forward and reverse x/y gradients and xx, yy second-order gradients,
    for near-flat samples whose reflection vectors are close to +z.  ``sigma_x^2 = M2_xx/M0 - mu_x^2``,
    ``sigma_y^2`` likewise, reported on the spec's scale ``sqrt((sigma_x^2 + sigma_y^2)/2)``.  Following
    §5.2 the first-order estimate along each axis is taken from the forward or the reverse gradient
    depending on the side the reflection vector points to (``gradients="select"``, the paper), or from all of
    them in the least-squares sense (``gradients="lstsq"``).  Without a z gradient,
    ``mu_z = sqrt(M2_zz / M0)`` (exact up to the lobe's variance along z, O(sigma^4)).
``auto``
    ``full`` if the set determines it, else ``isotropic``, else ``limited``.

Outputs are a dict of ``(B, C, H, W)`` tensors named after the spec's files (``diffuse_albedo``,
``diffuse_normal``, ``specular_albedo``, ``reflection``, ``specular_normal``, ``roughness``
(sigma_u, sigma_v), ``tangent``, ``mask``), plus ``reason`` (int32 bit flags of :class:`Reason`),
``anisotropy`` (``1 - sigma_v / sigma_u``), ``diffuse_normals`` (per-channel normals, ``(B, 3C, H, W)``) and
``lobe_axis`` (the w-space major axis of the lobe, orthogonal to the reflection vector; ``full`` only,
used by :mod:`roughtorch.mapping`).
Every value is finite; pixels failing a check are 0 in ``mask`` with their reason set.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Sequence

import torch

from ._checks import check_floating
from ._float64 import Float64Module
from .diffuse import diffuse_maps
from .errors import PatternSetError, ShapeError
from .moments import UNKNOWNS, MomentSolver, moments_from_unknowns
from .patterns import PatternSet
from .statistics import (
    cross,
    eig2x2_symmetric,
    halfvector_tangent,
    luminance,
    mean_and_covariance,
    project_2x2,
    safe_normalize,
    safe_sqrt,
    specular_normal,
    surface_tangent,
    tangent_frame,
)

__all__ = ["Reason", "REASON_TEXT", "Estimator", "estimate", "maps_from_moments", "MAP_CHANNELS", "METHODS"]

METHODS = ("auto", "full", "isotropic", "limited")


class Reason(enum.IntFlag):
    """Why a pixel is masked (bit flags in the ``reason`` map)."""

    NO_SIGNAL = 1
    NONPOSITIVE_M0 = 2
    BELOW_HORIZON = 4
    NEGATIVE_VARIANCE = 8
    UNRESOLVED_VARIANCE = 16
    ILL_CONDITIONED = 32
    INVALID_INPUT = 64
    OUTSIDE_MASK = 128
    NO_DIFFUSE = 256
    OUTSIDE_COVERAGE = 512


REASON_TEXT = {
    Reason.NO_SIGNAL: "specular albedo below the signal floor",
    Reason.NONPOSITIVE_M0: "specular zeroth moment M0 <= 0",
    Reason.BELOW_HORIZON: "reflection vector below the horizon (grazing: r close to -v)",
    Reason.NEGATIVE_VARIANCE: "negative variance (noise or inconsistent responses)",
    Reason.UNRESOLVED_VARIANCE: "variance not resolved (sigma_v^2 <= the resolvable floor)",
    Reason.ILL_CONDITIONED: "ill-conditioned: mean direction or estimation frame undefined",
    Reason.INVALID_INPUT: "NaN, Inf or negative input pixel",
    Reason.OUTSIDE_MASK: "outside the object mask",
    Reason.NO_DIFFUSE: "no diffuse signal (diffuse albedo or normal undefined)",
    Reason.OUTSIDE_COVERAGE: "lobe extends beyond the emitter's coverage cone",
}

MAP_CHANNELS: dict[str, tuple[str, ...]] = {
    "diffuse_albedo": ("R", "G", "B"),
    "diffuse_normal": ("X", "Y", "Z"),
    "specular_albedo": ("R", "G", "B"),
    "reflection": ("X", "Y", "Z"),
    "specular_normal": ("X", "Y", "Z"),
    "roughness": ("sigma_u", "sigma_v"),
    "tangent": ("X", "Y", "Z"),
    "mask": ("Y",),
}
"""The spec's output maps and their channel names (capture format v1, 'Output of roughtorch fit')."""


def _to_img(v: torch.Tensor) -> torch.Tensor:
    """``(B, H, W, K)`` -> ``(B, K, H, W)``."""
    return v.permute(0, 3, 1, 2)


def _functional(pairs: dict[int, float]) -> torch.Tensor:
    f = torch.zeros(9, dtype=torch.float64)
    for k, v in pairs.items():
        f[k] = v
    return f


def _find_isotropic_axis(null: torch.Tensor, tol: float = 1e-8) -> torch.Tensor | None:
    """An axis ``a`` such that every quadratic form in the plane orthogonal to ``a`` is determined.

    ``null`` is the ``(k, 9)`` null space of the design matrix.  A null vector ``n`` acts on
    ``d^T M2 d`` through the symmetric matrix ``S`` of its M2 part; the requirement is ``P S P = 0`` with
    ``P = I - a a^T`` for every ``S``, i.e. ``S = a b^T + b a^T``.  Candidates come from the eigen-
    decomposition of the first ``S`` (float64, at build time).
    """
    if null.shape[0] == 0:
        return None
    if null[:, :3].abs().max() > tol:
        return None
    S = []
    for n in null:
        xx, yy, zz, xy, xz, yz = n[3:].tolist()
        S.append(torch.tensor([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], dtype=torch.float64))
    lam, vec = torch.linalg.eigh(S[0])
    lp, ln = float(lam[-1]), float(lam[0])
    p, q = vec[:, -1], vec[:, 0]
    cands = []
    if abs(ln) < tol:
        cands.append(p)
    if abs(lp) < tol:
        cands.append(q)
    if lp > tol and ln < -tol:
        cands += [math.sqrt(lp) * p + math.sqrt(-ln) * q, math.sqrt(lp) * p - math.sqrt(-ln) * q]
    for a in cands:
        a = a / torch.linalg.vector_norm(a)
        P = torch.eye(3, dtype=torch.float64) - torch.outer(a, a)
        if all(float((P @ s @ P).abs().max()) < 1e-7 * max(1.0, float(s.abs().max())) for s in S):
            return a
    return None


class Estimator(Float64Module):
    """Responses to a pattern set + view vectors -> reflectance maps (paper §3, §5.2; Ma et al. 2007).

    Args:
        patterns: the conditions, in the order of the responses' ``P`` axis (PatternSet or specs).
        method: ``"auto"``, ``"full"``, ``"isotropic"`` or ``"limited"`` (module docstring).
        gradients: limited mode only: ``"select"`` (paper §5.2) or ``"lstsq"``.
        min_signal: luminance specular albedo below which a pixel is "no signal" (image units).
        min_mean_length: ``|mu|`` below which the mean direction is ill-conditioned (a Lambertian lobe has
            2/3, a specular lobe ~1).
        min_cos_view: pixels with ``n_s . v`` at or below this (``n_s`` the specular normal) are below the
            horizon (default cos 89 deg).
        min_variance: sigma_v^2 at or below this is unresolved (default 0).
        coverage: optional ``(axis (3,), half_angle_rad)`` of the emitter's cone: pixels whose reflection
            vector plus 2.5 sigma leave the cone are flagged ``OUTSIDE_COVERAGE``.
        require_diffuse: mask pixels without a diffuse signal when diffuse responses are given.
        tangent: ``"halfvector"`` (default): the lobe's covariance pulled back through the mirror reflection
            to the surface plane, then its major axis; ``"projection"``: the w-space major axis projected
            onto the plane orthogonal to the specular normal (paper §5.2).  Identical at normal view; the
            pull-back removes the first-order foreshortening drift at oblique views.
        tangent_plane: the surface plane the tangent is expressed in.  ``"auto"`` (default): orthogonal to
            the diffuse normal where diffuse responses give one, else to the specular normal;
            ``"specular"``: always orthogonal to the specular normal (the paper).  The mean of a rough lobe
            leans off the surface normal (by ~1 deg for alpha = 0.4 at 15 deg view), and the tangent's tilt
            follows the normal it is made orthogonal to; its azimuth is the same either way.

    Forward:
        specular ``(B, P, C, H, W)``, diffuse ``(B, P, C, H, W)`` or ``None``, view ``(B|1, 3, H, W)`` unit
        vectors toward the camera, mask ``(B|1, 1, H, W)`` optional (non-zero = object).
    """

    def __init__(
        self,
        patterns: PatternSet | Sequence,
        method: str = "auto",
        *,
        gradients: str = "select",
        min_signal: float = 1e-6,
        min_mean_length: float = 0.05,
        min_cos_view: float = math.cos(math.radians(89.0)),
        min_variance: float = 0.0,
        coverage: tuple[Sequence[float], float] | None = None,
        require_diffuse: bool = True,
        tangent: str = "halfvector",
        tangent_plane: str = "auto",
    ) -> None:
        super().__init__()
        if not isinstance(patterns, PatternSet):
            patterns = PatternSet.from_specs(patterns)
        if method not in METHODS:
            raise PatternSetError(f"method: expected one of {METHODS}, got {method!r}")
        if tangent not in ("halfvector", "projection"):
            raise PatternSetError(f"tangent: expected 'halfvector' or 'projection', got {tangent!r}")
        self.tangent = tangent
        if tangent_plane not in ("auto", "specular"):
            raise PatternSetError(f"tangent_plane: expected 'auto' or 'specular', got {tangent_plane!r}")
        self.tangent_plane = tangent_plane
        if gradients not in ("select", "lstsq"):
            raise PatternSetError(f"gradients: expected 'select' or 'lstsq', got {gradients!r}")
        self.patterns = patterns
        self.min_signal = float(min_signal)
        self.min_mean_length = float(min_mean_length)
        self.min_cos_view = float(min_cos_view)
        self.min_variance = float(min_variance)
        self.require_diffuse = bool(require_diffuse)
        probe = MomentSolver(patterns, require=())
        if method == "auto":
            if all(probe.determined[k] for k in UNKNOWNS):
                method = "full"
            elif all(probe.determined[k] for k in ("M0", "M1_x", "M1_y", "M1_z")) and (
                _find_isotropic_axis(probe._null64) is not None
            ):
                method = "isotropic"
            else:
                method = "limited"
        self.method = method
        if method == "full":
            self.solver = MomentSolver(patterns)
        elif method == "isotropic":
            self.solver = MomentSolver(patterns, require=("M0", "M1_x", "M1_y", "M1_z"))
            axis = _find_isotropic_axis(self.solver._null64)
            if self.solver._null64.shape[0] == 0:
                self.iso_mode = "mean"
                axis = torch.zeros(3, dtype=torch.float64)
            elif axis is None:
                raise PatternSetError(
                    f"pattern set {patterns.names} cannot determine an isotropic roughness: the undetermined "
                    "second-order part is not confined to one axis (e.g. the paper's Z^2, XZ, X^2-Y^2 leave only "
                    "M2_xy and M2_yz unknown, read along an axis orthogonal to y)"
                )
            else:
                self.iso_mode = "axis"
            self.register_buffer("iso_axis", axis)
        else:
            self.solver = MomentSolver(patterns, require=("M0", "M1_x", "M1_y", "M2_xx", "M2_yy"))
            self._build_limited(gradients)
        self.diffuse_solver = MomentSolver(patterns, require=("M0", "M1_x", "M1_y", "M1_z")) if all(
            probe.determined[k] for k in ("M0", "M1_x", "M1_y", "M1_z")
        ) else None
        if coverage is not None:
            ax = torch.as_tensor(coverage[0], dtype=torch.float64).reshape(3)
            self.register_buffer("coverage_axis", ax / torch.linalg.vector_norm(ax))
            self.coverage_half_angle = float(coverage[1])
        else:
            self.coverage_axis = None
            self.coverage_half_angle = None

    # ----------------------------------------------------------------------------------------- limited
    def _build_limited(self, gradients: str) -> None:
        """Sub-solvers for the paper's choice between forward and reverse gradients (§5.2).

        For each sign combination of (mu_x, mu_y) the solve uses the set without the gradients that point
        away from the reflection vector along an axis that has both; the four operators are stacked as
        ``select_ops (4, 9, P)`` in the order (+x+y, +x-y, -x+y, -x-y).
        """
        self.has_mz = self.solver.determined["M1_z"]
        b = self.patterns.b
        ops = []
        if gradients == "select":
            for sx in (1.0, -1.0):
                for sy in (1.0, -1.0):
                    keep = torch.ones(len(self.patterns), dtype=torch.bool)
                    for axis, sgn in ((0, sx), (1, sy)):
                        if (b[:, axis] > 0).any() and (b[:, axis] < 0).any():
                            keep &= ~(b[:, axis] * sgn < 0)
                    sub = PatternSet(tuple(p for p, k in zip(self.patterns.patterns, keep.tolist()) if k))
                    s = MomentSolver(sub, require=())
                    if not all(s.determined[k] for k in ("M0", "M1_x", "M1_y", "M2_xx", "M2_yy")):
                        ops = []
                        break
                    op = torch.zeros(9, len(self.patterns), dtype=torch.float64)
                    op[:, keep] = s.operator
                    ops.append(op)
                if not ops:
                    break
        self.gradients = gradients if ops else "lstsq"
        self.register_buffer(
            "select_ops", torch.stack(ops) if ops else torch.zeros(0, 9, len(self.patterns), dtype=torch.float64)
        )

    # ----------------------------------------------------------------------------------------- forward
    def forward(
        self,
        specular: torch.Tensor,
        diffuse: torch.Tensor | None = None,
        view: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        P = len(self.patterns)
        if specular.dim() != 5 or specular.shape[1] != P:
            raise ShapeError(f"specular: expected (B, {P}, C, H, W), got {tuple(specular.shape)}")
        check_floating(specular, "specular")
        B, _, C, H, W = specular.shape
        if diffuse is not None and diffuse.shape != specular.shape:
            raise ShapeError(f"diffuse: expected {tuple(specular.shape)}, got {tuple(diffuse.shape)}")
        if view is None:
            raise ShapeError("view: expected (B, 3, H, W) unit view vectors, got None")
        if view.dim() != 4 or view.shape[1] != 3 or view.shape[2:] != (H, W) or view.shape[0] not in (1, B):
            raise ShapeError(f"view: expected ({B} or 1, 3, {H}, {W}), got {tuple(view.shape)}")
        view = view.to(specular)
        v = view.permute(0, 2, 3, 1).expand(B, H, W, 3)
        v, _ = safe_normalize(v)

        fin = torch.isfinite(specular)
        finite = fin.all(1).all(1)
        spec = torch.where(fin, specular, 0.0)
        if diffuse is not None:
            fin = torch.isfinite(diffuse)
            finite = finite & fin.all(1).all(1)
            diff = torch.where(fin, diffuse, 0.0)
        x = self.solver.unknowns(spec)  # (B, C, H, W, 9)
        albedo = x[..., 3:6].sum(-1)  # M0 per channel
        xl = luminance(x, 1)  # (B, H, W, 9)
        ref, _ = safe_normalize(v.mean((1, 2), keepdim=True))

        if self.method == "full":
            out = _full_statistics(*moments_from_unknowns(xl), v, ref, self.min_mean_length, self.tangent)
        elif self.method == "isotropic":
            out = self._isotropic(xl, v, ref)
        else:
            out = self._limited(xl, spec, v)

        reason = out["reason"] | _flag(~finite, Reason.INVALID_INPUT)
        m0l = luminance(albedo, 1)
        reason = reason | _flag(m0l <= 0, Reason.NONPOSITIVE_M0) | _flag((m0l > 0) & (m0l < self.min_signal), Reason.NO_SIGNAL)
        ns, r = out["specular_normal"], out["reflection"]
        reason = reason | _flag((ns * v).sum(-1) <= self.min_cos_view, Reason.BELOW_HORIZON)
        lam2 = out["variance_minor"]
        tol = 64 * torch.finfo(spec.dtype).eps
        reason = reason | _flag(lam2 < -tol, Reason.NEGATIVE_VARIANCE)
        reason = reason | _flag((lam2 >= -tol) & (lam2 <= self.min_variance), Reason.UNRESOLVED_VARIANCE)
        if self.coverage_axis is not None:
            ang = torch.acos((r * self.coverage_axis.to(r)).sum(-1).clamp(-1.0, 1.0))
            reach = ang + 2.5 * out["sigma_u"]
            reason = reason | _flag(reach > self.coverage_half_angle, Reason.OUTSIDE_COVERAGE)

        maps: dict[str, torch.Tensor] = {}
        if diffuse is not None and self.diffuse_solver is not None:
            dm0, dm1, _ = moments_from_unknowns(self.diffuse_solver.unknowns(diff))
            d = diffuse_maps(dm0, dm1)
            maps["diffuse_albedo"] = dm0
            maps["diffuse_normal"] = _to_img(d["normal"])
            maps["diffuse_normals"] = d["normals"].permute(0, 1, 4, 2, 3).reshape(B, 3 * C, H, W)
            if self.require_diffuse:
                reason = reason | _flag(~d["valid"], Reason.NO_DIFFUSE)
            if self.method == "full" and self.tangent_plane == "auto":
                out["tangent"] = _tangent_on_diffuse_plane(out["tangent"], d)
        else:
            zeros3 = spec.new_zeros(B, 3, H, W)
            maps["diffuse_albedo"] = spec.new_zeros(B, C, H, W)
            maps["diffuse_normal"] = zeros3
            maps["diffuse_normals"] = spec.new_zeros(B, 3 * C, H, W)
        if mask is not None:
            m = mask.to(spec.device)
            if m.dim() != 4 or m.shape[1] != 1 or m.shape[2:] != (H, W):
                raise ShapeError(f"mask: expected (B or 1, 1, {H}, {W}), got {tuple(m.shape)}")
            reason = reason | _flag(m[:, 0].expand(B, H, W) == 0, Reason.OUTSIDE_MASK)

        valid = reason == 0
        su, sv = out["sigma_u"], out["sigma_v"]
        maps["specular_albedo"] = albedo
        maps["reflection"] = _to_img(r)
        maps["specular_normal"] = _to_img(ns)
        maps["roughness"] = torch.stack([su, sv], 1)
        maps["tangent"] = _to_img(out["tangent"])
        maps["lobe_axis"] = _to_img(out.get("axis", torch.zeros_like(r)))
        aniso = torch.where(su > 0, 1.0 - sv / torch.where(su > 0, su, 1.0), 0.0)
        maps["anisotropy"] = aniso[:, None]
        maps["mask"] = valid.to(spec.dtype)[:, None]
        maps["reason"] = reason[:, None]
        for k, t in maps.items():  # safety net: a finite output is part of the contract
            if torch.is_floating_point(t):
                maps[k] = torch.where(torch.isfinite(t), t, 0.0)
        return maps

    def _isotropic(self, xl: torch.Tensor, v: torch.Tensor, ref: torch.Tensor) -> dict[str, torch.Tensor]:
        m0, m1, m2 = moments_from_unknowns(xl)
        mu, cov = mean_and_covariance(m0, m1, m2)
        r, length = safe_normalize(mu)
        ns, _ = specular_normal(r, v)
        if self.iso_mode == "mean":
            e1, e2 = tangent_frame(r, v, ref)
            a, _, c = project_2x2(cov, e1, e2)
            var = 0.5 * (a + c)
            reason = _flag(length < self.min_mean_length, Reason.ILL_CONDITIONED)
        else:
            d, dl = safe_normalize(cross(self.iso_axis.to(r), r), eps=1e-3)
            var = (d * (cov @ d[..., None])[..., 0]).sum(-1)
            reason = _flag((length < self.min_mean_length) | (dl <= 0), Reason.ILL_CONDITIONED)
        return _isotropic_result(r, ns, var, var, reason)

    def _limited(self, xl: torch.Tensor, spec: torch.Tensor, v: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.gradients == "select":
            lum = luminance(spec, 2)  # (B, P, H, W)
            xs = torch.einsum("skp,bphw->sbhwk", self.select_ops.to(lum), lum)
            px = (xl[..., 0] >= 0)[..., None]
            py = (xl[..., 1] >= 0)[..., None]
            xl = torch.where(px, torch.where(py, xs[0], xs[1]), torch.where(py, xs[2], xs[3]))
        m0 = xl[..., 3:6].sum(-1)
        ok = m0 > torch.finfo(m0.dtype).tiny
        inv = torch.where(ok, 1.0 / torch.where(ok, m0, 1.0), 0.0)
        mux, muy = xl[..., 0] * inv, xl[..., 1] * inv
        mxx, myy = xl[..., 3] * inv, xl[..., 4] * inv
        if self.has_mz:
            mz = xl[..., 2] * inv
        else:
            mz = safe_sqrt(1.0 - mxx - myy)
        vx, vy = mxx - mux**2, myy - muy**2
        var = 0.5 * (vx + vy)
        r, length = safe_normalize(torch.stack([mux, muy, mz], -1))
        ns, _ = specular_normal(r, v)
        reason = _flag(length < self.min_mean_length, Reason.ILL_CONDITIONED)
        return _isotropic_result(r, ns, var, torch.minimum(vx, vy), reason)


def _isotropic_result(
    r: torch.Tensor, ns: torch.Tensor, var: torch.Tensor, minor: torch.Tensor, reason: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Statistics of a method that reports one variance (``sigma_u = sigma_v``) and no tangent."""
    s = safe_sqrt(var)
    return {
        "reflection": r,
        "specular_normal": ns,
        "sigma_u": s,
        "sigma_v": s,
        "variance_minor": minor,
        "tangent": torch.zeros_like(r),
        "reason": reason,
    }


def _tangent_on_diffuse_plane(tangent: torch.Tensor, diffuse: dict[str, torch.Tensor]) -> torch.Tensor:
    """Re-express ``tangent (B, H, W, 3)`` orthogonal to the diffuse normal where that is defined.

    The mean of a rough lobe leans off the surface normal (cosine weighting), which tilts a tangent taken
    orthogonal to the specular normal; the diffuse normal is the unbiased surface normal wherever a diffuse
    signal exists (Ma et al. 2007).  The tangent's azimuth about the normal is unchanged.
    """
    t_d, t_len = surface_tangent(tangent, diffuse["normal"])
    use = (diffuse["valid"] & (t_len > 0))[..., None]
    return torch.where(use, t_d, tangent)


def _flag(cond: torch.Tensor, flag: Reason) -> torch.Tensor:
    return cond.to(torch.int32) * int(flag)


def _full_statistics(
    m0: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor, v: torch.Tensor, ref: torch.Tensor,
    min_mean_length: float = 0.05, tangent: str = "halfvector",
) -> dict[str, torch.Tensor]:
    """Full second-order statistics of luminance moments ``m0 (B,H,W)``, ``m1 (...,3)``, ``m2 (...,3,3)``.

    ``tangent``: ``"halfvector"`` pulls the lobe's covariance back through the mirror reflection
    (:func:`~roughtorch.statistics.halfvector_tangent`); ``"projection"`` projects the w-space major axis
    onto the plane orthogonal to the specular normal (the paper's mapping).  Both agree at normal view.
    """
    mu, cov = mean_and_covariance(m0, m1, m2)
    r, length = safe_normalize(mu)
    e1, e2 = tangent_frame(r, v, ref)
    a, b, c = project_2x2(cov, e1, e2)
    lam1, lam2, ct, st = eig2x2_symmetric(a, b, c)
    axis = ct[..., None] * e1 + st[..., None] * e2
    ns, _ = specular_normal(r, v)
    t_proj, tlen = surface_tangent(axis, ns)
    if tangent == "halfvector":
        t_out, _ = halfvector_tangent(a, b, c, e1, e2, ns, v, ref)
    else:
        t_out = t_proj
    reason = _flag((length < min_mean_length) | (tlen <= 0) | (1.0 + (r * v).sum(-1) <= 1e-6), Reason.ILL_CONDITIONED)
    return {
        "reflection": r,
        "specular_normal": ns,
        "sigma_u": safe_sqrt(lam1),
        "sigma_v": safe_sqrt(lam2),
        "variance_minor": lam2,
        "tangent": t_out,
        "axis": axis,
        "reason": reason,
    }


def maps_from_moments(
    spec_m0: torch.Tensor,
    spec_m1: torch.Tensor,
    spec_m2: torch.Tensor,
    view: torch.Tensor,
    diff_m0: torch.Tensor | None = None,
    diff_m1: torch.Tensor | None = None,
    tangent: str = "halfvector",
    tangent_plane: str = "auto",
) -> dict[str, torch.Tensor]:
    """The spec's maps computed directly from exact moments (ground truth for simulators).

    Args:
        spec_m0 ``(B, C, H, W)``, spec_m1 ``(B, C, H, W, 3)``, spec_m2 ``(B, C, H, W, 3, 3)``: specular
            moments per channel; geometry uses their Rec. 709 luminance combination, as the estimator does.
        view ``(B|1, 3, H, W)``; diff_m0, diff_m1: diffuse moments per channel (optional).
        tangent, tangent_plane: as for :class:`Estimator`.
    Returns:
        The same keys as :class:`Estimator` (``full`` method).
    """
    B, C, H, W = spec_m0.shape
    v, _ = safe_normalize(view.to(spec_m0).permute(0, 2, 3, 1).expand(B, H, W, 3))
    ref, _ = safe_normalize(v.mean((1, 2), keepdim=True))
    out = _full_statistics(luminance(spec_m0, 1), luminance(spec_m1, 1), luminance(spec_m2, 1), v, ref, tangent=tangent)
    reason = out["reason"] | _flag(luminance(spec_m0, 1) <= 0, Reason.NONPOSITIVE_M0)
    maps = {
        "specular_albedo": spec_m0,
        "reflection": _to_img(out["reflection"]),
        "specular_normal": _to_img(out["specular_normal"]),
        "roughness": torch.stack([out["sigma_u"], out["sigma_v"]], 1),
        "tangent": _to_img(out["tangent"]),
        "lobe_axis": _to_img(out["axis"]),
    }
    if diff_m0 is not None and diff_m1 is not None:
        d = diffuse_maps(diff_m0, diff_m1)
        maps["diffuse_albedo"] = diff_m0
        maps["diffuse_normal"] = _to_img(d["normal"])
        reason = reason | _flag(~d["valid"], Reason.NO_DIFFUSE)
        if tangent_plane == "auto":
            maps["tangent"] = _to_img(_tangent_on_diffuse_plane(out["tangent"], d))
    maps["mask"] = (reason == 0).to(spec_m0.dtype)[:, None]
    maps["reason"] = reason[:, None]
    return maps


def estimate(
    specular: torch.Tensor,
    patterns: PatternSet | Sequence,
    view: torch.Tensor,
    diffuse: torch.Tensor | None = None,
    method: str = "auto",
    **kwargs,
) -> dict[str, torch.Tensor]:
    """Function form of :class:`Estimator` (builds the operators on every call)."""
    return Estimator(patterns, method, **kwargs).to(specular.device)(specular, diffuse, view)
