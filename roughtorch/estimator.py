"""The composed per-pixel estimator: responses + view vectors in, the capture spec's maps out.

Methods (paper §3 and §5.2; spec ``setup`` picks the default): ``full`` (all nine unknowns: the 2x2
covariance block orthogonal to the reflection vector gives ``sigma_u >= sigma_v`` and the tangent),
``isotropic`` (the paper's 7 conditions, or any set whose unknown part of ``M2`` lies along one axis: one
variance), ``limited`` (LCD panel / dome gradients, eq. 9) and ``auto`` (the first the set supports).  The
per-pixel path is a chain of pure functions over ``(B, N)`` pixel rows: one moment solve
(:func:`roughtorch.moments.apply_operator`) -> the method's statistics (:func:`full_statistics`,
:func:`isotropic_statistics`, :func:`limited_statistics`, :func:`diffuse_statistics`) -> validity flags
(:mod:`roughtorch.validity`) -> :func:`assemble_maps`; on the CPU in blocks of
:attr:`Estimator.block_pixels` pixels.

Outputs: ``(B, C, H, W)`` tensors named after the spec's files (:data:`MAP_CHANNELS`), plus ``reason``
(int32 bit flags of :class:`Reason`), ``anisotropy``, ``diffuse_normals`` and ``lobe_axis``; every value is
finite, and pixels failing a check are 0 in ``mask`` with their reason set.  The methods in detail:
``docs/estimator.md``.

References:
    Ghosh et al. (2009), §3 (SH rotation, eq. 8), §5.2 (limited coverage, eq. 9, tangents).
    Ma et al. (2007): polarized separation, reflection vector and specular normal, diffuse normals.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._checks import check_floating, validate_choice
from ._float64 import Float64Module
from .errors import PatternSetError, ShapeError
from .lobe_statistics import (
    assemble_maps,
    channel_weights,
    diffuse_statistics,
    full_statistics,
    isotropic_statistics,
    limited_statistics,
    maps_from_moments,
    stacked_rows,
    tangent_on_diffuse_plane,
)
from .moments import UNKNOWNS, MomentSolver, apply_operator, channel_operator
from .patterns import PatternSet
from .statistics import (
    Vec3,
    blend,
    dot,
    exporting,
    finite_or_zero,
    safe_normalize,
    step,
)
from .threads import block_pixels, compile_block, map_in_workers, run_compiled
from .validity import ILL_CONDITIONED_BIT as _ILL
from .validity import REASON_TEXT, Reason, flag, validity_flags

__all__ = ["Reason", "REASON_TEXT", "Estimator", "estimate", "maps_from_moments", "MAP_CHANNELS", "map_channel_counts",
           "METHODS", "full_statistics", "isotropic_statistics", "limited_statistics", "diffuse_statistics",
           "assemble_maps", "channel_weights"]

METHODS = ("auto", "full", "isotropic", "limited")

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

_DEFAULT_BLOCK = 131072
_INVALID = float(int(Reason.INVALID_INPUT))  # float bit value
_DIFFUSE_MAPS = ("diffuse_albedo", "diffuse_normal", "diffuse_normals")


def map_channel_counts(C: int) -> dict[str, int]:
    """Channels of every map :class:`Estimator` returns, for ``C`` response channels.

    Example:
        >>> counts = map_channel_counts(3)
        >>> counts["roughness"], counts["diffuse_normals"], counts["reason"]
        (2, 9, 1)
    """
    return {**{k: len(v) for k, v in MAP_CHANNELS.items()}, "specular_albedo": C, "diffuse_albedo": C,
            "reason": 1, "anisotropy": 1, "lobe_axis": 3, "diffuse_normals": 3 * C}


def _find_isotropic_axis(null: Tensor, tol: float = 1e-8) -> Tensor | None:
    """An axis ``a`` such that every quadratic form in the plane orthogonal to ``a`` is determined.

    ``null`` is the ``(k, 9)`` null space of the design matrix.  A null vector ``n`` acts on
    ``d^T M2 d`` through the symmetric matrix ``S`` of its M2 part; the requirement is ``P S P = 0`` with
    ``P = I - a a^T`` for every ``S``, i.e. ``S = a b^T + b a^T``.  Candidates come from the eigen-
    decomposition of the first ``S`` (float64, at build time, not per pixel).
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


# ----------------------------------------------------------------------------------------- module
class Estimator(Float64Module):
    """Responses to a pattern set + view vectors -> reflectance maps (paper §3, §5.2; Ma et al. 2007).

    Args:
        patterns: the conditions, in the order of the responses' ``P`` axis (PatternSet or specs).
        method: ``"auto"``, ``"full"``, ``"isotropic"`` or ``"limited"`` (module docstring; ``docs/estimator.md``).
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

    Attributes:
        block_pixels: pixels per block of the CPU path (default 131072).  Blocks run on single-threaded
            workers; each of a block's ~700 elementwise ops hands the GIL to the other worker, so short
            ops scale badly across threads (two threads running 32k-element multiplies took 1.04x the
            wall time of one), and longer blocks amortise the hand-over.  Measured on the 2-core machines
            (1024² full method, medians of 6 alternating runs): 5.1 / 6.4 / 7.0 Mpix/s for 32k / 64k /
            128k-pixel blocks idle, 3.9 / 4.0 / 4.4 with the other core busy (262k: 4.2); splitting each
            op over OpenMP threads instead was 6.9 idle but 1.7 loaded.  A block's transient rows take
            ~30 MB.
            0 processes the whole input as one block.  Blocks change nothing but speed.

    Forward:
        specular ``(B, P, C, H, W)``, diffuse ``(B, P, C, H, W)`` or ``None``, view ``(B|1, 3, H, W)`` unit
        vectors toward the camera, mask ``(B|1, 1, H, W)`` optional (non-zero = object).

    Example:
        >>> from roughtorch.patterns import SH_9
        >>> est = Estimator(SH_9)
        >>> spec = torch.rand(1, 9, 3, 4, 4)
        >>> view = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 4, 4)
        >>> est(spec, None, view)["roughness"].shape
        torch.Size([1, 2, 4, 4])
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
        validate_choice(method, METHODS, "method")
        validate_choice(tangent, ("halfvector", "projection"), "tangent")
        self.tangent = tangent
        validate_choice(tangent_plane, ("auto", "specular"), "tangent_plane")
        self.tangent_plane = tangent_plane
        validate_choice(gradients, ("select", "lstsq"), "gradients")
        self.patterns = patterns
        self.min_signal = float(min_signal)
        self.min_mean_length = float(min_mean_length)
        self.min_cos_view = float(min_cos_view)
        self.min_variance = float(min_variance)
        self.require_diffuse = bool(require_diffuse)
        self.block_pixels = _DEFAULT_BLOCK
        self._compiled = None  # compile_blocks()
        self._operator_cache: dict = {}  # (C, dtype, device) -> fused operators (:meth:`_operators`)
        probe = MomentSolver(patterns, require=())
        if method == "auto":
            if all(probe.determined[k] for k in UNKNOWNS):
                method = "full"
            elif all(probe.determined[k] for k in ("M0", "M1_x", "M1_y", "M1_z")) and (
                _find_isotropic_axis(probe.null_space64) is not None
            ):
                method = "isotropic"
            else:
                method = "limited"
        self.method = method
        if method == "full":
            self.solver = MomentSolver(patterns)
        elif method == "isotropic":
            self.solver = MomentSolver(patterns, require=("M0", "M1_x", "M1_y", "M1_z"))
            axis = _find_isotropic_axis(self.solver.null_space64)
            if self.solver.null_space64.shape[0] == 0:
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


    # ----------------------------------------------------------------------------------------- operators
    def _operators(self, C: int, dtype: torch.dtype) -> tuple[Tensor, Tensor | None]:
        """Fused specular and diffuse operators on responses viewed as ``(B, P*C, N)`` (float64 -> dtype).

        Specular ``(K, P*C)``: the 9 luminance unknowns, then each channel's ``M0``, then (limited,
        ``select``) the 9 luminance unknowns of each of the four sub-solves, and last a row of ones (the sum
        of the responses: the finiteness check, :func:`_finite_rows`).  Diffuse ``(C, 5, P)``: per channel
        ``M1_x, M1_y, M1_z, M0`` and a row of ones, applied to that channel's rows only (a dense
        ``(4 C, P C)`` operator would be two-thirds zeros: the per-channel products cost 0.75x the dense one,
        scripts/bench_estimator.py).  Cached per ``(C, dtype, device)`` outside tracing (export/compile build
        them in the graph).
        """
        tracing = torch.compiler.is_compiling() or exporting()
        key = (C, dtype, self.solver.operator.device)
        cache = self._operator_cache
        if not tracing and key in cache:
            return cache[key]
        w = channel_weights(C)
        op = self.solver.operator
        m0 = op[3:6].sum(0, keepdim=True)
        eye = [[float(i == j) for j in range(C)] for i in range(C)]
        rows = [channel_operator(op, w)] + [channel_operator(m0, e) for e in eye]
        if self.method == "limited" and self.gradients == "select":
            rows += [channel_operator(s, w) for s in self.select_ops]
        rows.append(torch.ones_like(rows[0][:1]))
        spec = torch.cat(rows).to(dtype)
        diff = None
        if self.diffuse_solver is not None:
            d = self.diffuse_solver.operator
            d5 = torch.cat([d[0:3], d[3:6].sum(0, keepdim=True), torch.ones_like(d[:1])])
            diff = d5.expand(C, 5, d5.shape[1]).to(dtype)
        if not tracing:
            cache[key] = (spec, diff)
        return spec, diff

    # ----------------------------------------------------------------------------------------- rows
    def estimate_rows(
        self,
        xs: Tensor,
        xd: Tensor | None,
        v: Vec3,
        finite: Tensor,
        object_mask: Tensor | None,
        C: int,
        keep: dict | None = None,
    ) -> dict[str, list[Tensor]]:
        """The per-pixel chain on one block of rows: statistics -> validity -> :func:`assemble_maps`.

        Args:
            xs: ``(B, K, n)`` fused specular unknowns (:meth:`_operators` row order); xd: the ``C``
                channels' ``(B, 5, n)`` diffuse rows ``M1_x, M1_y, M1_z, M0, sum`` or None.
            v: unit view vectors (rows).
            finite: ``(B, n)`` float 1/0: all responses of the pixel finite; object_mask: ``(B|1, n)`` or None.
            keep: a dict that receives what a second chain on the same rows can share (the standard errors,
                :func:`roughtorch.uncertainty.estimate_with_errors`): ``xs``, ``xd``, ``v``, ``statistics``, the
                lobe statistics of the luminance unknowns (the half-vector tangent, before
                :func:`tangent_on_diffuse_plane`), and ``selected``, the rows the statistics were taken
                at (the limited method's sub-solve); None: nothing kept.
        """
        xl = xs[:, :9]
        albedo = list(xs[:, 9:9 + C].unbind(1))
        m0l = xl[:, 3] + xl[:, 4] + xl[:, 5]
        if self.method == "full":
            st = full_statistics(xl, v, min_mean_length=self.min_mean_length, tangent=self.tangent)
        elif self.method == "isotropic":
            axis = self.iso_axis if self.iso_mode == "axis" else None
            st = isotropic_statistics(xl, v, axis, min_mean_length=self.min_mean_length)
        else:
            if self.gradients == "select":
                xl = _select_subsolve(xs, xl, 9 + C)
            st = limited_statistics(xl, v, has_mz=self.has_mz, min_mean_length=self.min_mean_length)
        if keep is not None:
            keep.update(xs=xs, xd=xd, v=v, statistics=dict(st), selected=xl)
        # flags as float bit sums (each bit set once; validity.flag), cast to int32 in assemble_maps
        reason = st["reason"] + validity_flags(
            m0l, dot(st["specular_normal"], v), st["variance_minor"], min_signal=self.min_signal,
            min_cos_view=self.min_cos_view, min_variance=self.min_variance)
        if self.coverage_axis is not None:
            ax = tuple(self.coverage_axis.to(m0l).unbind(0))
            ang = torch.acos(dot(st["reflection"], ax).clamp(-1.0, 1.0))
            reason = reason + flag(step(ang + 2.5 * st["sigma_u"] - self.coverage_half_angle), Reason.OUTSIDE_COVERAGE)
        diffuse = None
        if xd is not None:
            diffuse = diffuse_statistics([x[:, 3] for x in xd], [tuple(x[:, :3].unbind(1)) for x in xd],
                                         channel_weights(C))
            if self.require_diffuse:
                reason = reason + flag(1.0 - diffuse["valid"], Reason.NO_DIFFUSE)
            if self.method == "full" and self.tangent_plane == "auto":
                st["tangent"] = tangent_on_diffuse_plane(st["tangent"], diffuse)
        # a pixel with non-finite input carries exactly INVALID_INPUT (its other tests read garbage); a
        # pixel whose statistics are not finite (float overflow) is ill-conditioned
        reason = blend(finite, _nan_to(reason, _ILL), _INVALID)
        if object_mask is not None:
            inside = step(torch.nan_to_num(object_mask.to(reason.dtype).abs(), nan=1.0))  # non-zero = object
            reason = reason + flag(1.0 - inside, Reason.OUTSIDE_MASK)
        return assemble_maps(st, albedo, reason, diffuse)

    # ----------------------------------------------------------------------------------------- forward
    def _check(self, specular, diffuse, view, mask) -> None:
        P = len(self.patterns)
        if specular.dim() != 5 or specular.shape[1] != P:
            raise ShapeError(f"specular: expected (B, {P}, C, H, W), got {tuple(specular.shape)}")
        check_floating(specular, "specular")
        B, H, W = specular.shape[0], specular.shape[3], specular.shape[4]
        if diffuse is not None and diffuse.shape != specular.shape:
            raise ShapeError(f"diffuse: expected {tuple(specular.shape)}, got {tuple(diffuse.shape)}")
        if view is None:
            raise ShapeError("view: expected (B, 3, H, W) unit view vectors, got None")
        if view.dim() != 4 or view.shape[1] != 3 or view.shape[2:] != (H, W) or view.shape[0] not in (1, B):
            raise ShapeError(f"view: expected ({B} or 1, 3, {H}, {W}), got {tuple(view.shape)}")
        if mask is not None and (mask.dim() != 4 or mask.shape[1] != 1 or mask.shape[2:] != (H, W)
                                 or mask.shape[0] not in (1, B)):
            raise ShapeError(f"mask: expected (B or 1, 1, {H}, {W}), got {tuple(mask.shape)}")

    def block_maps(self, ops: tuple[Tensor, Tensor | None], S: Tensor, D: Tensor | None, V: Tensor,
                   M: Tensor | None, C: int, keep: dict | None = None) -> dict:
        """The per-pixel chain on one block of pixel rows: moment solve, finiteness, view normalisation,
        :meth:`estimate_rows`.

        Args:
            ops: the fused operators of :meth:`_operators` (in the responses' dtype and device).
            S, D: ``(B, P*C, n)`` specular / diffuse responses (D may be None); V: ``(B|1, 3, n)`` views;
                M: ``(B|1, n)`` object mask or None.
            keep: passed to :meth:`estimate_rows`.
        """
        xs = apply_operator(ops[0], S)
        xd = None if D is None else [apply_operator(ops[1][c], D[:, c::C]) for c in range(C)]
        fin = _finite_rows(xs[:, -1] if xd is None else xs[:, -1] + sum(x[:, 4] for x in xd))
        v, _ = safe_normalize(tuple(V.unbind(1)))
        return self.estimate_rows(xs, xd, v, fin, M, C, keep)

    def compile_blocks(self, enable: bool = True, **options) -> Estimator:
        """Run the CPU path's full-size blocks through ``torch.compile`` (default off; returns ``self``).

        Eager, a block costs some 600 elementwise passes over its rows; inductor fuses them into a few C++
        loops, run with the GIL released (:func:`roughtorch.threads.compile_block`; 1.6-2x eager's speed
        on the 2-core machines, scripts/bench_estimator.py, where the moment solve's matrix products are
        then about 40 % of a block).  The first block compiles (10-20 s on 2 cores; 2-5 s in a later
        process, which loads inductor's cached code), and inputs of a second size (other block strides)
        once more (:func:`~roughtorch.threads.compile_block`), so this pays off for repeated inputs in one
        process (a training loop, a batch worker), not for one fit: ~7 s of set-up with a warm cache
        against a 24 MP fit's 2.5 s eager estimate.  Blocks other than :attr:`block_pixels` long (the
        last one) run eagerly; compiled blocks agree with eager ones to float32 round-off (fused
        multiply-adds).  Without a working compiler the first block warns once and the estimator stays
        eager.  CUDA, autograd and export run the whole input as one eager block, as before.

        Args:
            enable: compile (True) or go back to eager (False).
            options: passed to ``torch.compile`` (defaults of :func:`roughtorch.threads.compile_block`: one
                block shape, the C++ wrapper that releases the GIL).
        """
        self._compiled = compile_block(self._block_into, **options) if enable else None
        return self

    def _block_into(self, ops, S, D, V, M, C: int, dst: dict[str, Tensor]) -> None:
        """:meth:`block_maps` written through the safety net of :func:`finite_or_zero` into ``dst`` (the block's
        ``(B, K, n)`` slices of the outputs): the compiled form, so that the fused kernels store straight
        into the outputs (no block-sized intermediate maps, no second pass)."""
        for k, r in self.block_maps(ops, S, D, V, M, C).items():
            dst[k].copy_(finite_or_zero(stacked_rows(r)))

    @staticmethod
    def _check_out(out: dict[str, Tensor], like: Tensor, B: int, C: int, H: int, W: int) -> None:
        channels = map_channel_counts(C)
        for k, t in out.items():
            if k not in channels:
                raise ShapeError(f"out: {k!r} is not a map of the estimator (maps: {sorted(channels)})")
            shape = (B, channels[k], H, W)
            dtype = torch.int32 if k == "reason" else like.dtype
            if (not isinstance(t, Tensor) or tuple(t.shape) != shape or t.dtype != dtype
                    or t.device != like.device or not t.is_contiguous()):
                got = (f"{tuple(t.shape)} {t.dtype} on {t.device}{'' if t.is_contiguous() else ', not contiguous'}"
                       if isinstance(t, Tensor) else type(t).__name__)
                raise ShapeError(f"out[{k!r}]: expected a contiguous {shape} {dtype} tensor on {like.device}, got {got}")

    def forward(
        self,
        specular: Tensor,
        diffuse: Tensor | None = None,
        view: Tensor | None = None,
        mask: Tensor | None = None,
        *,
        out: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """The maps of the given responses (class docstring).

        ``out``: optional preallocated maps, by name (any of the returned ones), each a contiguous
        ``(B, K, H, W)`` tensor of the responses' dtype (``reason``: int32) and device; they are filled and
        returned in the result (as ``torch`` ``out=`` arguments: no gradient flows into them).  A caller that
        estimates many images of one size saves the allocation: first-touching fresh output pages cost the
        2-core machines about as much as the compiled estimate itself (``scripts/bench_estimator.py``).
        """
        return self._estimate(specular, diffuse, view, mask, out)

    # long: the block loop of forward, shared with a second chain on the same rows (``extra``)
    def _estimate(self, specular: Tensor, diffuse: Tensor | None, view: Tensor | None, mask: Tensor | None,
                  out: dict[str, Tensor] | None, extra=None) -> dict[str, Tensor]:
        """:meth:`forward`; ``extra(s, e, keep)``, when given, returns more ``(B, K, n)`` outputs of the block
        of pixel rows ``s:e`` from what :meth:`estimate_rows` kept of it (``keep``), and they are returned
        with the maps, as ``(B, K, H, W)`` (:func:`roughtorch.uncertainty.estimate_with_errors`; the blocks
        then run eagerly)."""
        self._check(specular, diffuse, view, mask)
        B, P, C, H, W = specular.shape
        N = H * W
        S = specular.reshape(B, P * C, N)
        D = None if diffuse is None or self.diffuse_solver is None else diffuse.reshape(B, P * C, N)
        zeros: dict[str, Tensor] = {}  # given diffuse maps without a diffuse solve: filled with 0
        if out is not None:
            self._check_out(out, specular, B, C, H, W)
            out = dict(out)
            zeros = {k: out.pop(k) for k in _DIFFUSE_MAPS if D is None and k in out}
        V = view.to(specular).reshape(view.shape[0], 3, N)
        M = None if mask is None else mask.to(specular.device).reshape(mask.shape[0], N)
        ops = self._operators(C, specular.dtype)
        n = block_pixels(self.block_pixels, N, specular, diffuse, view)  # the CPU in inference, else one block
        given = {} if out is None else {k: t.reshape(B, t.shape[1], N) for k, t in out.items()}

        def extended(s: int, e: int) -> dict:
            if extra is None:
                return self.block_maps(*args_of(s, e))
            keep: dict = {}
            rows = self.block_maps(*args_of(s, e), keep=keep)
            return {**rows, **extra(s, e, keep)}

        def args_of(s: int, e: int) -> tuple:
            return (ops, S[..., s:e], None if D is None else D[..., s:e], V[..., s:e],
                    None if M is None else M[:, s:e], C)

        if n == N:  # one block: autograd, export, compile and non-CPU devices
            rows = extended(0, N)
            res = {k: finite_or_zero(stacked_rows(r)) for k, r in rows.items()}
            for k, t in given.items():
                with torch.no_grad():
                    t.copy_(res[k])
                res[k] = t
        else:
            def into(s: int, e: int, dst: dict) -> bool:
                if self._compiled is None or e - s != n or extra is not None:
                    return False
                run_compiled(self, self._block_into, (*args_of(s, e), dst), "Estimator")
                return True

            res = _run_blocks(extended, B, N, n, specular, given, into)
        maps = {k: t.reshape(B, t.shape[1], H, W) for k, t in res.items()}
        maps.update(out or {})  # the caller's own tensors, not views of them
        if "diffuse_albedo" not in maps:
            for k, K in zip(_DIFFUSE_MAPS, (C, 3, 3 * C)):
                maps[k] = zeros[k].zero_() if k in zeros else specular.new_zeros(B, K, H, W)
        return maps


def _select_subsolve(xs: Tensor, xl: Tensor, k: int) -> Tensor:
    """The limited method's per-pixel choice among the four sub-solves (``select``, paper §5.2): rows
    ``k + 9 i .. k + 9 i + 5`` of ``xs`` for ``i`` = (+x+y, +x-y, -x+y, -x-y) by the signs of the full
    solve's ``M1_x, M1_y`` (``xl``, 0 counts as +).  Returns the 6 rows :func:`limited_statistics` reads
    (``M1``, ``M2_xx, M2_yy, M2_zz``) as ``(B, 6, n)``.

    Selected by products with 0/1 weights (``w a + (1 - w) b`` is ``a`` or ``b`` exactly for finite
    values): a broadcast ``torch.where`` costs ~20x a multiply per element in eager torch, and its export
    took 30 % of the limited graph's onnxruntime time.
    """
    w = select_weights(xl)
    sel = [xs[:, k + 9 * i:k + 9 * i + 6] for i in range(4)]
    return sel[0] * w[0] + sel[1] * w[1] + sel[2] * w[2] + sel[3] * w[3]


def select_weights(xl: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The 0/1 weights ``(B, 1, n)`` of the four sub-solves (+x+y, +x-y, -x+y, -x-y) for the signs of the
    full solve's ``M1_x, M1_y`` (``xl (B, >=2, n)``, 0 counts as +): :func:`_select_subsolve`, and the
    standard errors' choice of the same sub-solve's operator.  Exactly one weight is 1 per pixel.

    Examples:
        >>> xl = torch.tensor([[[0.3, 0.0, -0.2], [-0.1, 0.4, 0.0]]])  # (1, 2, 3): signs (+-), (++), (-+)
        >>> [w.flatten().tolist() for w in select_weights(xl)]
        [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]
    """
    px, py = 1.0 - step(-xl[:, 0:1]), 1.0 - step(-xl[:, 1:2])  # (B, 1, n): >= 0
    qx, qy = 1.0 - px, 1.0 - py
    return px * py, px * qy, qx * py, qx * qy


def _finite_rows(total: Tensor) -> Tensor:
    """``(B, n)`` float 1/0: every response of the pixel is finite, from ``total``, the sum of its responses
    (the ones rows of :meth:`Estimator._operators`, one more row of the moment solve).

    A NaN or infinite response makes the sum NaN or infinite (IEEE: ``1 * inf`` is infinite, ``inf - inf``
    and ``1 * nan`` are NaN; a row of ones has no zero coefficient that a runtime's matrix product might
    skip); the sum of finite responses overflows only beyond float range, which is then reported as invalid
    input too.  ``x * 0`` is 0 for finite ``x`` and NaN otherwise: the test is float arithmetic
    (``torch.isfinite`` builds a bool tensor at 20x the cost of a multiply on the CPU), and it is the same
    in eager torch and the exported graph (onnxruntime's ``ReduceSum`` over the response rows had taken a
    quarter of the estimator graph's time).
    """
    return 1.0 - _nan_to(total * 0.0, 1.0)


def _nan_to(t: Tensor, value: float) -> Tensor:
    """NaN (and, exported, also +-inf) -> ``value``: eager ``nan_to_num``; exported one ``Where`` on
    ``t * 0 == 0`` (onnxruntime runs ``nan_to_num``'s export as nine nodes, three of them ``Where``)."""
    if exporting():
        return torch.where(t * 0.0 == 0.0, t, value)
    return torch.nan_to_num(t, nan=value)


def _run_blocks(rows_of, B: int, N: int, n: int, like: Tensor, out: dict[str, Tensor] | None = None,
                into=None) -> dict[str, Tensor]:
    """Evaluate ``rows_of(s, e)`` over blocks of ``n`` pixels into ``(B, K, N)`` outputs (``out``'s given
    ones, the others allocated here).

    The blocks run on :func:`roughtorch.threads.map_in_workers` (``torch.get_num_threads()`` workers of the
    calling thread, each running its ops on one thread: the blocks are small enough for the cache, so
    parallelism across blocks beats splitting each small op over threads).  Each block's rows pass the
    safety net of :func:`finite_or_zero` on their way into the outputs (:func:`_write_rows`: one pass while they
    are in the cache; a separate pass over the finished maps cost as much as the statistics of the
    compiled path, scripts/bench_estimator.py).  ``into(s, e, dst)``, when given, may write a block
    itself (the compiled path) and returns whether it did.
    """
    out = dict(out or {})

    def block(s: int) -> None:
        e = min(N, s + n)
        dst = {k: t[:, :, s:e] for k, t in out.items()}
        if into is None or not into(s, e, dst):
            _write_rows(rows_of(s, e), dst)

    # one pixel fixes the outputs' channels and dtypes, so that every block runs in parallel (a first
    # full block run alone to learn them cost 1/16 of the image serially)
    for k, r in rows_of(0, 1).items():
        if k not in out:
            K, dtype = (r.shape[1], r.dtype) if isinstance(r, Tensor) else (len(r), r[0].dtype)
            out[k] = like.new_empty((B, K, N), dtype=dtype)
    map_in_workers(block, range(0, N, n))
    return out


def _write_rows(rows: dict, dst: dict[str, Tensor]) -> None:
    """Write a block's maps (rows or ``(B, K, n)`` tensors) into their ``dst`` slices through :func:`finite_or_zero`."""
    for k, r in rows.items():
        d = dst[k]
        if isinstance(r, Tensor):
            _finite_into(r, d)
        else:
            for i, row in enumerate(r):
                _finite_into(row, d[:, i])


def _finite_into(src: Tensor, dst: Tensor) -> None:
    """``dst[...] = finite_or_zero(src)`` in one pass (``src`` broadcasts to ``dst``)."""
    if dst.is_floating_point() and src.shape == dst.shape and src.dtype == dst.dtype:
        torch.nan_to_num(src, nan=0.0, posinf=0.0, neginf=0.0, out=dst)
    else:
        dst.copy_(finite_or_zero(src))


def estimate(
    specular: Tensor,
    patterns: PatternSet | Sequence,
    view: Tensor,
    diffuse: Tensor | None = None,
    method: str = "auto",
    **kwargs,
) -> dict[str, Tensor]:
    """Function form of :class:`Estimator` (builds the operators on every call).

    Examples:
        >>> from roughtorch.moments import responses_from_moments
        >>> from roughtorch.patterns import SH_9
        >>> m1 = torch.tensor([0.0, 0.0, 0.95], dtype=torch.float64)  # the lobe of maps_from_moments' example
        >>> m2 = torch.diag(torch.tensor([0.04, 0.01, 0.95], dtype=torch.float64))
        >>> I = responses_from_moments(PatternSet.from_specs(SH_9), torch.tensor(1.0, dtype=torch.float64), m1, m2)
        >>> spec = I.reshape(1, 9, 1, 1, 1).expand(1, 9, 3, 2, 2)  # (B, P, C, H, W): the same lobe at 2x2 pixels
        >>> view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> out = estimate(spec, SH_9, view)
        >>> [round(v, 9) for v in out["roughness"][0, :, 0, 0].tolist()], out["mask"].flatten().tolist()
        ([0.2, 0.1], [1.0, 1.0, 1.0, 1.0])
    """
    return Estimator(patterns, method, **kwargs).to(specular.device)(specular, diffuse, view)
