"""The estimator of a capture under a cone emitter (``lcd_panel``, ``reflective_dome``; paper §5.1-5.2).

Composition, same inputs and outputs as :class:`roughtorch.estimator.Estimator`:

1. the core :class:`~roughtorch.estimator.Estimator` (any method);
2. diffuse albedo and normal from the cone's Lambertian response model (:mod:`roughtorch.cone_diffuse`),
   replacing the full-sphere identities of Ma et al. (2007), which do not hold under a cone (and which the
   limited pattern set of eq. 9 cannot even evaluate); pixels where that fit is undetermined are flagged
   ``NO_DIFFUSE``;
3. for the ``limited`` method, the truncation correction of :mod:`roughtorch.coverage` instead of masking
   every lobe that reaches past the cone: the roughness and specular albedo are corrected by the
   simulator-built table and a pixel is flagged ``OUTSIDE_COVERAGE`` only where it is out of the table's
   range and its lobe leaves the cone (mirror direction plus 2.5 sigma, the core estimator's rule).  Other
   methods keep the core estimator's coverage rule.

Extra output: ``coverage_correction (B, 1, H, W)``, 1 where the correction changed the roughness or the
specular albedo by more than 0.1 % (the report counts them).  Tests: ``tests/test_cone_diffuse.py`` (diffuse
maps through ``fit_capture``) and ``tests/test_coverage.py`` (the correction and the near-flat target).

References:
    Ghosh, A., Chen, T., Peers, P., Wilson, C. A., Debevec, P. (2009). Estimating Specular Roughness and
    Anisotropy from Second Order Spherical Gradient Illumination. Computer Graphics Forum 28(4), §5.1-5.2
    (limited coverage: LCD panel, reflective dome; the limited pattern set of eq. 9).
    Ma, W.-C., Hawkins, T., Peers, P., Chabert, C.-F., Weiss, M., Debevec, P. (2007). Rapid Acquisition of
    Specular and Diffuse Normal Maps from Polarized Spherical Gradient Illumination. EGSR (the full-sphere
    diffuse identities replaced here).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._float64 import Float64Module
from .cone_diffuse import ConeDiffuse
from .coverage import TruncationCorrection
from .estimator import Estimator
from .moments import MomentSolver
from .patterns import PatternSet
from .statistics import REC709_LUMINANCE
from .validity import Reason

__all__ = ["CORRECTED_TOLERANCE", "ConeEstimator"]

CORRECTED_TOLERANCE = 1e-3
"""A pixel counts as corrected where a factor differs from 1 by more than this."""

_RULE_SIGMAS = 2.5  # the core estimator's coverage rule: reflection angle + 2.5 sigma inside the cone


class ConeEstimator(Float64Module):
    """:class:`~roughtorch.estimator.Estimator` plus the cone's diffuse fit and truncation correction.

    Args:
        patterns: the conditions; method: as for Estimator (``auto`` resolved by it).
        axis: ``(3,)`` cone axis (toward the camera); half_angle: radians.
        require_diffuse: flag pixels whose diffuse fit is undetermined (as Estimator's option).
        **kwargs: passed to the core Estimator.

    Attributes:
        core: the core estimator; method: its method; diffuse_determined / diffuse_why: whether the
        capture's patterns determine the diffuse maps under this cone, and why not;
        correction: the :class:`~roughtorch.coverage.TruncationCorrection` or None, with
        ``correction_why`` when it does not apply.

    Forward: as :meth:`Estimator.forward`; adds ``coverage_correction``.

    Examples:
        SH 9 under a 50 deg cone (no truncation table for a non-limited method: the core's rule masks); a
        Lambertian pixel, normal 20 deg off the axis in the cone's unclipped regime (``y = rho G n``,
        :func:`~roughtorch.cone_diffuse.linear_operator`), gets its albedos from the cone model, where the
        full-sphere identities would not hold:

        >>> from roughtorch.cone_diffuse import linear_operator
        >>> from roughtorch.patterns import SH_9
        >>> est = ConeEstimator(SH_9, "full", (0.0, 0.0, 1.0), math.radians(50))
        >>> est.method, est.correction, est.diffuse_determined
        ('full', None, True)
        >>> G = linear_operator(est.diffuse.patterns, est.axis, est.half_angle)
        >>> n = torch.tensor([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], dtype=torch.float64)
        >>> d = ((G @ n)[:, None] * torch.tensor([0.5, 0.4, 0.3], dtype=torch.float64)).reshape(1, 9, 3, 1, 1)
        >>> view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1)
        >>> out = est(0.1 * d, d, view)
        >>> out["diffuse_albedo"].flatten().round(decimals=6).tolist(), tuple(out["coverage_correction"].shape)
        ([0.5, 0.4, 0.3], (1, 1, 1, 1))
        >>> float(torch.acos((out["diffuse_normal"].flatten() @ n).clamp(max=1.0))) < 1e-6  # radians
        True

        The limited set under a 90 deg dome: no truncation table either, and the reason is given:

        >>> from roughtorch.patterns import LIMITED_7
        >>> ConeEstimator(LIMITED_7, "limited", (0.0, 0.0, 1.0), math.radians(90)).correction_why
        'cone half-angle of 89 deg or more: no truncation table (the rule masks)'
    """

    def __init__(self, patterns: PatternSet | Sequence, method: str, axis, half_angle: float, *,
                 require_diffuse: bool = True, **kwargs) -> None:
        super().__init__()
        if not isinstance(patterns, PatternSet):
            patterns = PatternSet.from_specs(patterns)
        ax = torch.as_tensor(axis, dtype=torch.float64).reshape(3)
        ax = ax / torch.linalg.vector_norm(ax)
        self.half_angle = float(half_angle)
        probe = Estimator(patterns, method)
        self.correction = None
        self.correction_why = None
        if probe.method == "limited":
            if not self.half_angle < math.radians(89.0):
                self.correction_why = "cone half-angle of 89 deg or more: no truncation table (the rule masks)"
            elif float(ax[2]) < math.cos(math.radians(1.0)):
                self.correction_why = ("the cone axis is not the stage z axis (eq. 9 measures along stage x/y): "
                                       "truncation not corrected, the rule masks")
            else:
                self.correction = TruncationCorrection(self.half_angle)
        cov = None if self.correction is not None else (ax, self.half_angle)
        self.core = Estimator(patterns, method, coverage=cov, require_diffuse=require_diffuse, **kwargs)
        self.method = self.core.method
        self.require_diffuse = bool(require_diffuse)
        self.register_buffer("axis", ax)
        self.diffuse = ConeDiffuse(patterns, ax, self.half_angle)
        self.diffuse_determined = self.diffuse.determined
        self.diffuse_why = self.diffuse.why
        op = None
        if self.correction is not None:
            op = MomentSolver(patterns, require=("M0", "M1_x", "M1_y", "M2_xx", "M2_yy")).operator.clone()
        self.register_buffer("moment_op", op)

    def compile_blocks(self, enable: bool = True, **options) -> ConeEstimator:
        """``torch.compile`` the CPU blocks of the core estimator
        (:meth:`~roughtorch.estimator.Estimator.compile_blocks`) and of the cone diffuse solve
        (:meth:`~roughtorch.cone_diffuse.ConeDiffuse.compile_blocks`); returns ``self``."""
        self.core.compile_blocks(enable, **options)
        self.diffuse.compile_blocks(enable, **options)
        return self

    @property
    def diffuse_solver(self):  # the pipeline asks the core estimator's question of any estimator
        return self.diffuse if self.diffuse_determined else None

    def _weights(self, C: int, like: Tensor) -> Tensor:
        w = list(REC709_LUMINANCE) if C == 3 else [1.0 / C] * C
        return torch.tensor(w, dtype=like.dtype, device=like.device)

    def forward(self, specular: Tensor, diffuse: Tensor | None = None, view: Tensor | None = None,
                mask: Tensor | None = None) -> dict[str, Tensor]:
        core_diffuse = diffuse if self.method == "full" else None  # full: the tangent plane uses it
        maps = dict(self.core(specular, core_diffuse, view, mask))
        B, P, C, H, W = specular.shape
        reason = maps["reason"].to(torch.int64)
        corrected = torch.zeros(B, 1, H, W, dtype=torch.bool, device=specular.device)
        if self.correction is not None:
            w = self._weights(C, specular)
            yl = (specular * w[None, None, :, None, None]).sum(2).reshape(B, P, H * W)
            x = torch.einsum("kp,bpn->bkn", self.moment_op.to(yl), yl)
            m0 = x[:, 3] + x[:, 4] + x[:, 5]
            cor = self.correction(m0, x[:, 0], x[:, 1], x[:, 3], x[:, 4])
            ok = cor["in_range"].reshape(B, 1, H, W)
            ks = torch.where(ok, cor["k_sigma"].reshape(B, 1, H, W), 1.0)
            ka = torch.where(ok, cor["k_albedo"].reshape(B, 1, H, W), 1.0)
            maps["roughness"] = maps["roughness"] * ks
            maps["specular_albedo"] = maps["specular_albedo"] * ka
            r = maps["reflection"]
            ang = torch.acos((r * self.axis.to(r).reshape(1, 3, 1, 1)).sum(1, keepdim=True).clamp(-1.0, 1.0))
            leaves = ang + _RULE_SIGMAS * maps["roughness"][:, :1] > self.half_angle
            reason = reason | torch.where(leaves & ~ok, int(Reason.OUTSIDE_COVERAGE), 0)
            corrected = ok & (((ks - 1).abs() > CORRECTED_TOLERANCE) | ((ka - 1).abs() > CORRECTED_TOLERANCE))
        if diffuse is not None and self.diffuse_determined:
            d = self.diffuse(diffuse)
            for k in ("diffuse_albedo", "diffuse_normal", "diffuse_normals"):
                maps[k] = d[k].to(maps["roughness"].dtype)
            if self.require_diffuse:
                reason = reason | torch.where(d["valid"], 0, int(Reason.NO_DIFFUSE))
        maps["reason"] = reason.to(torch.int32)
        maps["mask"] = (reason == 0).to(maps["roughness"].dtype)
        maps["coverage_correction"] = (corrected & (reason == 0)).to(maps["roughness"].dtype)
        return maps
