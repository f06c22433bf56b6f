"""Standard errors under a coverage cone (:class:`~roughtorch.cone_fit.ConeEstimator`: LCD panel, dome).

The cone estimator is the core :class:`~roughtorch.estimator.Estimator` plus two non-linear steps that the
closed-form rows of :mod:`.jacobians` do not cover; both are linearised here, as response-space gradient rows
``h (B, k, P, N)`` (one per output and luminance response), so that ``Var(f) = sum_p h_p^2 Var(y_p) +
(h . 1)^2 Var(common)`` as for the other setups (``docs/uncertainty.md``, step 5; independent responses).

* **Truncation correction** (``limited`` method, :mod:`roughtorch.coverage`): ``sigma = sigma_c k_sigma(s, p)``
  and ``albedo = M0 k_albedo(s, p)`` with ``(s, p)`` the measured coordinates of the main solve.  The
  factors are the bilinear interpolant of the table, whose derivatives inside the cell read are exact
  (:func:`~roughtorch.coverage.lookup_gradients`, closed form: the same as forward-mode autodiff of the
  look-up); ``s`` and ``p`` are closed-form functions of the unknowns.  The chain rule is then exact to
  first order: ``dsigma = k ds_c + s_c (k_s ds + k_p dp)`` (:func:`truncation_errors`).
* **Cone diffuse fit** (:mod:`roughtorch.cone_diffuse`): the normal ``n`` minimises ``|y - rho F(n)|^2``
  with ``rho = F . y / F . F`` eliminated.  At the solution the stationarity ``h_i = J_i^T P y = 0``
  (``P = I - F F^T / F . F``, ``J_i = dF / dt_i``) holds; the implicit function theorem gives
  ``dt = (1 / rho) M^-1 (P J)^T dy`` with ``M_ij = (P J_i) . (P J_j)`` and
  ``drho = F . dy / F . F + q . dt``, ``q_j = (J_j . y - 2 rho J_j . F) / F . F`` (:func:`cone_diffuse_rows`).
  The Hessian is the Gauss-Newton one: the terms dropped are proportional to the residual ``y - rho F``,
  which vanishes at noise-free Lambertian responses, so the rows are the exact first-order sensitivities
  of the least-squares solution there (at measured values they are off by O(noise), a second-order change
  of the variance, the same order as the plug-in of the measured values everywhere in this package).  The
  fixed-step solve (:func:`~roughtorch.cone_diffuse.solver_iterations`) converges on noise-free probes, so
  the derivative of the iterated map is the same; forward-mode autodiff through its steps would give it
  at ``P`` times the cost of all the steps (and not export), one evaluation of ``F`` and ``J`` does here.

Correlated responses (one-light-at-a-time captures under a cone): the rows are response-space rows, so
``Var(f) = h^T Cov(Y) h`` with the luminance responses' covariance entries (``W diag(var) W^T``, accumulated
image by image by :func:`~roughtorch.uncertainty.olat.olat_covariance` with ``of="responses"``), and the core's
unknowns get ``A+ Cov(Y) A+^T`` (:func:`cone_standard_errors`, ``mixing`` or ``response_covariance``).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..cone_diffuse import fit_cone_diffuse, model_jacobian
from ..errors import ShapeError
from ..estimator import Estimator, channel_weights
from ..statistics import finite_or_zero, safe_normalize
from .jacobians import limited_gradients
from .propagate import (
    StandardErrors,
    covariance_from_responses,
    output_names,
    quadratic_forms,
    response_covariance_operators,
    standard_errors,
)

__all__ = ["ConeStandardErrors", "cone_diffuse_errors", "cone_diffuse_rows", "cone_standard_errors",
           "is_cone_estimator", "row_variance", "truncation_errors"]

_DEG = 180.0 / math.pi


def is_cone_estimator(estimator) -> bool:
    """Whether ``estimator`` is a cone estimator (a core estimator with the cone's diffuse fit).

    Example:
        >>> from roughtorch.patterns import SH_9
        >>> is_cone_estimator(Estimator(SH_9))
        False
    """
    return hasattr(estimator, "core") and hasattr(estimator, "diffuse_determined")


def _inv(t: Tensor) -> Tensor:
    ok = t > 0
    return torch.where(ok, 1.0 / torch.where(ok, t, 1.0), 0.0)


def _luminance(x: Tensor, w, axis: int) -> Tensor:
    """Weighted sum over the channel axis with weights ``w``."""
    shape = [1] * x.dim()
    shape[axis] = len(w)
    return (x * torch.tensor(w, dtype=x.dtype, device=x.device).reshape(shape)).sum(axis)


def row_variance(h: Tensor, var: Tensor, common: Tensor | None = None) -> Tensor:
    """``sum_p h_p^2 var_p + (sum_p h_p)^2 common`` for response-space rows ``h (B, k, P, N)``.

    ``var (B, P, N)``: the luminance responses' variances (independent); ``common (B, N)``: a term common to
    every response (the dark frame), or None.  Returns ``(B, k, N)``.

    Example:
        >>> h = torch.tensor([1.0, -2.0]).reshape(1, 1, 2, 1)
        >>> row_variance(h, torch.tensor([0.5, 0.25]).reshape(1, 2, 1), torch.tensor([[0.1]])).flatten().tolist()
        [1.600000023841858]
    """
    out = (h * h * var[:, None]).sum(2)
    if common is not None:
        out = out + h.sum(2) ** 2 * common[:, None]
    return out


def _rows_variance(h: Tensor, V: Tensor | None, c: Tensor | None, R: Tensor | None) -> Tensor:
    """:func:`row_variance` for independent responses, or ``h^T R h`` for the luminance responses' covariance
    entries ``R (B, P (P + 1) / 2, N)`` (correlated responses: OLAT, :func:`cone_standard_errors`)."""
    return row_variance(h, V, c) if R is None else quadratic_forms(h, R.to(h), h.shape[2])


def _pick(t: list[Tensor], px: Tensor, py: Tensor) -> Tensor:
    """The sub-solve of each pixel from the four ``t`` (order +x+y, +x-y, -x+y, -x-y; ``px, py (B, N)`` the
    signs of the main solve's ``M1_x``, ``M1_y``), broadcast over the middle axes of ``(B, ..., N)``."""
    shape = (px.shape[0],) + (1,) * (t[0].dim() - 2) + (px.shape[1],)
    qx, qy = px.reshape(shape), py.reshape(shape)
    return torch.where(qx, torch.where(qy, t[0], t[1]), torch.where(qy, t[2], t[3]))


def _to_rows(op: Tensor, g: Tensor) -> Tensor:
    """``op^T g``: unknown-space rows ``g (B, k, 9, N)`` -> response space ``(B, k, P, N)`` (``op (9, P)``)."""
    return torch.matmul(op.transpose(0, 1).to(g), g)


def _luminance_or_covariance(x: Tensor, var: Tensor | None, common: Tensor | None, R: Tensor | None, name: str):
    """``(y, V, c, None)`` of :func:`_luminance_inputs`, or ``(y, None, None, R)`` with ``R`` the given luminance
    covariance entries ``(B, T, H, W)`` as float64 rows ``(B, T, N)``; shapes checked."""
    B, P, C, H, W = x.shape if x.dim() == 5 else (0,) * 5
    if R is None:
        if x.dim() != 5 or var is None or var.shape != x.shape:
            raise ShapeError(f"{name}: expected {tuple(x.shape)}, got {None if var is None else tuple(var.shape)}")
        return (*_luminance_inputs(x, var, common), None)
    T = P * (P + 1) // 2
    if x.dim() != 5 or tuple(R.shape) != (B, T, H, W):
        raise ShapeError(f"response covariance: expected ({B}, {T}, {H}, {W}) for responses {tuple(x.shape)}, "
                         f"got {tuple(R.shape)}")
    y = _luminance(x.to(torch.float64), channel_weights(C), 2).reshape(B, P, H * W)
    return y, None, None, R.to(torch.float64).reshape(B, T, H * W)


def _luminance_inputs(x: Tensor, var: Tensor, common: Tensor | None):
    """``(B, P, C, H, W)`` responses and variances, ``(B, C, H, W)`` common -> luminance float64 rows."""
    B, P, C, H, W = x.shape
    w = channel_weights(C)
    w2 = [c * c for c in w]
    f = torch.float64
    y = _luminance(x.to(f), w, 2).reshape(B, P, H * W)
    v = _luminance(var.to(f), w2, 2).reshape(B, P, H * W)
    c = None if common is None else _luminance(common.to(f), w2, 1).reshape(B, H * W)
    return y, v, c


def truncation_errors(core: Estimator, correction, specular: Tensor, view: Tensor, var_specular: Tensor | None,
                      common_specular: Tensor | None = None, *,
                      response_covariance: Tensor | None = None) -> dict[str, Tensor]:
    """Standard errors of the truncation-corrected ``limited`` estimate (module docstring).

    Args:
        core: the ``limited`` :class:`~roughtorch.estimator.Estimator` (its main solve gives ``(s, p)`` and the
            albedo's ``M0``, as :class:`~roughtorch.cone_fit.ConeEstimator`'s ``moment_op``; with
            ``gradients="select"`` each pixel's sigma comes from its sub-solve).
        correction: the :class:`~roughtorch.coverage.TruncationCorrection`.
        specular: ``(B, P, C, H, W)`` responses; view: ``(B|1, 3, H, W)``; var_specular: their variances;
            common_specular: ``(B, C, H, W)`` dark-frame variance or None.
        response_covariance: instead of the variances, ``(B, P (P + 1) / 2, H, W)`` the luminance responses'
            covariance entries (:func:`~.propagate.response_covariance_operators`; correlated responses).
    Returns:
        ``sigma_u``, ``sigma_v`` (equal; roughness units) and ``specular_albedo`` (relative), ``(B, 1, H, W)``
        in the input's dtype, 0 where undefined.  Where the table does not apply the factors are 1 and the
        errors are the core's.

    Example:
        A constant table (``k_sigma = 1.1``, ``k_albedo = 1.3``: no slope) scales the core's sigma error by 1.1
        and leaves the relative albedo error as it is:

        >>> import math
        >>> import numpy as np
        >>> from roughtorch.coverage import CoverageTable, TruncationCorrection
        >>> from roughtorch.uncertainty.examples import example_limited_lobe
        >>> core, spec, view = example_limited_lobe()  # LIMITED_7, the lobe of example_lobe; (1, 7, 3, 2, 2)
        >>> g = math.radians(50)
        >>> const = np.stack([np.full((2, 2), 1.1), np.full((2, 2), 1.3), np.ones((2, 2))], -1)
        >>> tc = TruncationCorrection(g, CoverageTable(g, np.log([0.02, 0.9]), np.array([0.0, math.sin(g)]), const))
        >>> var = torch.full_like(spec, 1e-6)
        >>> se, base = truncation_errors(core, tc, spec, view, var), standard_errors(core, spec, None, view, var)
        >>> [round(float(se[k][0, 0, 0, 0] / base[k][0, 0, 0, 0]), 6) for k in ("sigma_u", "specular_albedo")]
        [1.1, 1.0]
    """
    B, _, _, H, W = specular.shape
    f = torch.float64
    y, V, c, R = _luminance_or_covariance(specular, var_specular, common_specular, response_covariance,
                                          "var_specular")
    vn, _ = safe_normalize(tuple(view.to(f).reshape(view.shape[0], 3, H * W).unbind(1)))
    vn = tuple(t.expand(B, H * W) for t in vn)
    op = core.solver.operator.to(f)
    xm = torch.einsum("kp,bpn->bkn", op, y)  # the main solve (ConeEstimator.moment_op is the same solve)
    select = core.gradients == "select"
    ops = core.select_ops.to(f) if select else op[None]
    px, py = xm[:, 0] >= 0, xm[:, 1] >= 0  # each pixel's sub-solve (paper section 5.2), as the estimator picks it
    xs = _pick([torch.einsum("kp,bpn->bkn", o, y) for o in ops], px, py) if select else xm
    Gc, vc = limited_gradients(xs, vn, core.has_mz)
    sc = torch.sqrt(vc["var"].clamp_min(0.0))
    gc = Gc[:, :1] * (0.5 * _inv(sc))[:, None, None]  # d sigma_c / d x_sub (B, 1, 9, N)
    h_core = _pick([_to_rows(o, gc) for o in ops], px, py) if select else _to_rows(op, gc)
    m0 = xm[:, 3] + xm[:, 4] + xm[:, 5]
    cor = correction(m0, xm[:, 0], xm[:, 1], xm[:, 3], xm[:, 4])
    ok = cor["in_range"]
    ks, ka = torch.where(ok, cor["k_sigma"], 1.0), torch.where(ok, cor["k_albedo"], 1.0)
    s, p = cor["s"], cor["p"]
    dks, dkp, das, dap = correction.gradients(s, p)
    Gm, _ = limited_gradients(xm, vn, core.has_mz)
    g_s = Gm[:, 0] * (0.5 * _inv(s))[:, None]  # ds / dx (B, 9, N)
    i0, ip = _inv(m0), _inv(p)
    mux, muy = xm[:, 0] * i0, xm[:, 1] * i0
    z = torch.zeros_like(m0)
    k = ip * i0
    g_p = torch.stack([mux * k, muy * k, z, -p * p * k, -p * p * k, -p * p * k, z, z, z], 1)  # dp / dx
    g_sig = (dks[:, None] * g_s + dkp[:, None] * g_p) * sc[:, None]
    h_sig = ks[:, None, None] * h_core + _to_rows(op, g_sig[:, None])
    g_m0 = torch.stack([z, z, z, i0, i0, i0, z, z, z], 1)  # d M0 / M0
    g_alb = (das[:, None] * g_s + dap[:, None] * g_p) * _inv(ka)[:, None] + g_m0
    h_alb = _to_rows(op, g_alb[:, None])
    var = _rows_variance(torch.cat([h_sig, h_alb], 1), V, c, R)
    out = finite_or_zero(torch.sqrt(var.clamp_min(0.0)).to(specular.dtype)).reshape(B, 2, 1, H, W)
    return {"sigma_u": out[:, 0], "sigma_v": out[:, 0].clone(), "specular_albedo": out[:, 1]}


def cone_diffuse_rows(y: Tensor, loc: Tensor, table: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Response-space rows of the cone diffuse fit's solution (module docstring: implicit function theorem).

    Args:
        y: ``(B, P, N)`` luminance diffuse responses; loc: ``(B, 3, N)`` the fitted unit normals in the cone
            frame; table, K: the :class:`~roughtorch.cone_diffuse.ConeDiffuse`'s (one dtype, float64 advised).
    Returns:
        ``h_normal (B, 2, P, N)``: the normal's displacement along the solve's two tangents ``t_1, t_2``
        (:func:`~roughtorch.cone_diffuse.model_jacobian`; radians) per unit response,
        and ``h_albedo (B, 1, P, N)``: the albedo's relative change per unit response; 0 where ``rho <= 0``
        or the normal is undetermined (``M`` singular).

    Example:
        The unclipped regime is linear, ``y = rho G n``: the rows are those of the least-squares fit of
        ``y = G x`` with ``x = rho n``, so a response change along ``G t_1`` rotates ``n`` by ``1 / rho``
        radians along ``t_1`` and leaves the albedo:

        >>> import math
        >>> from roughtorch.cone_diffuse import ConeDiffuse, linear_operator, model_jacobian
        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
        >>> n = torch.tensor([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], dtype=torch.float64)
        >>> G = linear_operator(cd.patterns, cd.frame[2], cd.half_angle)
        >>> loc = n.reshape(1, 3, 1)
        >>> hn, ha = cone_diffuse_rows((0.5 * G @ n).reshape(1, 7, 1), loc, cd.table, cd.K)
        >>> t1 = model_jacobian(loc, cd.table, cd.K)[2][0][0, :, 0]
        >>> dy = G @ t1
        >>> [round(float(v), 6) + 0.0 for v in (hn[0, 0, :, 0] @ dy, hn[0, 1, :, 0] @ dy, ha[0, 0, :, 0] @ dy)]
        [2.0, 0.0, 0.0]
    """
    F, J, _ = model_jacobian(loc, table, K)
    ff = (F * F).sum(1)
    iff = _inv(ff)
    rho = (F * y).sum(1) * iff
    a = (J * F[:, None]).sum(2)  # (B, 2, N): J_i . F
    PJ = J - (a * iff[:, None])[:, :, None] * F[:, None]  # (B, 2, P, N): P J_i
    m11, m22, m12 = (PJ[:, 0] ** 2).sum(1), (PJ[:, 1] ** 2).sum(1), (PJ[:, 0] * PJ[:, 1]).sum(1)
    det = m11 * m22 - m12 * m12
    ok = (det > 1e-12 * (m11 + m22) ** 2) & (rho > 0)
    k = torch.where(ok, 1.0 / torch.where(ok, det * rho, 1.0), 0.0)
    h1 = (m22 * k)[:, None] * PJ[:, 0] - (m12 * k)[:, None] * PJ[:, 1]
    h2 = (m11 * k)[:, None] * PJ[:, 1] - (m12 * k)[:, None] * PJ[:, 0]
    q = ((J * y[:, None]).sum(2) - 2.0 * rho[:, None] * a) * iff[:, None]  # (B, 2, N): d rho / d t_j
    ha = F * iff[:, None] + q[:, :1] * h1 + q[:, 1:] * h2
    ha = ha * torch.where(ok, _inv(rho), 0.0)[:, None]
    return torch.stack([h1, h2], 1), ha[:, None]


def cone_diffuse_errors(diffuse, D: Tensor, var_diffuse: Tensor | None, common_diffuse: Tensor | None = None, *,
                        response_covariance: Tensor | None = None) -> dict[str, Tensor]:
    """``diffuse_normal_deg`` and ``diffuse_albedo`` (relative, luminance) of the cone diffuse fit.

    Args:
        diffuse: the :class:`~roughtorch.cone_diffuse.ConeDiffuse` (``ConeEstimator.diffuse``).
        D: ``(B, P, C, H, W)`` diffuse responses; var_diffuse: their variances; common_diffuse: ``(B, C, H, W)``
            dark-frame variance or None.
        response_covariance: instead of the variances, ``(B, P (P + 1) / 2, H, W)`` the luminance responses'
            covariance entries (correlated responses, :func:`cone_standard_errors`).
    Returns:
        ``(B, 1, H, W)`` each in ``D``'s dtype; 0 where the fit is not valid.  The solve is re-run (float64,
        as the estimator's) for the normal the rows are taken at (:func:`cone_diffuse_rows`).

    Example:
        A Lambertian pixel 20 deg off the axis of a 50 deg cone, albedo 0.5 in every channel, read noise only:

        >>> import math
        >>> from roughtorch.cone_diffuse import ConeDiffuse, linear_operator
        >>> from roughtorch.patterns import LIMITED_7
        >>> cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
        >>> n = torch.tensor([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], dtype=torch.float64)
        >>> G = linear_operator(cd.patterns, cd.frame[2], cd.half_angle)
        >>> D = (0.5 * G @ n).reshape(1, 7, 1, 1, 1).expand(1, 7, 3, 1, 1)
        >>> se = cone_diffuse_errors(cd, D, torch.full_like(D, 1e-6))
        >>> sorted(se), [round(float(v), 3) for v in (se["diffuse_normal_deg"], 1e3 * se["diffuse_albedo"])]
        (['diffuse_albedo', 'diffuse_normal_deg'], [1.483, 6.666])
    """
    P = len(diffuse.patterns)
    if D.dim() != 5 or D.shape[1] != P:
        raise ShapeError(f"diffuse responses: expected (B, {P}, C, H, W), got {tuple(D.shape)}")
    B, _, _, H, W = D.shape  # the variances (or covariance entries) are checked against D below
    f = torch.float64
    y, V, c, R = _luminance_or_covariance(D, var_diffuse, common_diffuse, response_covariance, "var_diffuse")
    frame, table, K = diffuse.frame.to(f), diffuse.table.to(f), diffuse.K.to(f)
    fit = fit_cone_diffuse(y, table, frame, K, diffuse.G_pinv.to(f), diffuse.start.to(f),
                           iterations=diffuse.iterations)
    loc = torch.einsum("ki,bin->bkn", frame, fit["normal"])
    hn, ha = cone_diffuse_rows(y, loc, table, K)
    var = _rows_variance(torch.cat([hn, ha], 1), V, c, R)
    ok = (fit["valid"] & torch.isfinite(y.sum(1)))[:, None]
    sd = torch.where(ok, torch.sqrt(torch.cat([var[:, :2].sum(1, keepdim=True), var[:, 2:]], 1).clamp_min(0.0)), 0.0)
    sd = sd.reshape(B, 2, 1, H, W)
    # the cast after the float64 propagation can overflow float32: sent to 0 with NaN, as standard_errors does
    return {"diffuse_normal_deg": finite_or_zero((sd[:, 0] * _DEG).to(D.dtype)),
            "diffuse_albedo": finite_or_zero(sd[:, 1].to(D.dtype))}


def cone_standard_errors(estimator, specular: Tensor, diffuse: Tensor | None, view: Tensor,
                         var_specular: Tensor | None, var_diffuse: Tensor | None = None,
                         common_specular: Tensor | None = None, common_diffuse: Tensor | None = None, *,
                         rice: bool = True, mixing: Tensor | None = None,
                         response_covariance: tuple[Tensor, Tensor | None] | None = None) -> dict[str, Tensor]:
    """:func:`~.propagate.standard_errors` of a :class:`~roughtorch.cone_fit.ConeEstimator` (same arguments).

    Correlated responses (one-light-at-a-time captures): ``mixing W (P, L)`` with ``var_specular``,
    ``var_diffuse`` the ``(B, L, C, H, W)`` variances of ``L`` independent sources (``common_*`` a term common
    to every source), as for :func:`~.propagate.standard_errors`; or ``response_covariance = (R_specular,
    R_diffuse or None)``, the luminance responses' covariance entries ``(B, P (P + 1) / 2, H, W)`` that
    :func:`~roughtorch.uncertainty.olat.olat_covariance` accumulates image by image (the variances are then
    not used).  The cone's rows are response-space rows ``h``, so ``Var = h^T Cov(Y) h``; the core's unknowns
    get ``A+ Cov(Y) A+^T`` (:func:`~.propagate.covariance_from_responses`).

    The specular channels are the core estimator's (:func:`~.propagate.standard_errors`), with ``sigma_u``,
    ``sigma_v`` and ``specular_albedo`` through the truncation correction where the cone estimator applies it
    (:func:`truncation_errors`); the diffuse channels are the cone diffuse fit's (:func:`cone_diffuse_errors`)
    where it determines them.  Returns ``{channel: (B, 1, H, W)}`` in :func:`~.propagate.output_names` order.

    Example:
        SH 9 under a 50 deg cone (``full``; no truncation table: the core's errors), a Lambertian pixel:

        >>> import math
        >>> from roughtorch.cone_diffuse import linear_operator
        >>> from roughtorch.cone_fit import ConeEstimator
        >>> from roughtorch.patterns import SH_9
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> _, spec, view = example_lobe(1)  # the SH 9 responses of a lobe (1, 9, 3, 1, 1)
        >>> est = ConeEstimator(SH_9, "full", (0.0, 0.0, 1.0), math.radians(50))
        >>> G = linear_operator(est.diffuse.patterns, est.axis, est.half_angle)
        >>> d = (0.5 * G[:, 2]).reshape(1, 9, 1, 1, 1).expand(1, 9, 3, 1, 1)  # normal on the axis
        >>> v = torch.full_like(spec, 1e-6)
        >>> se = cone_standard_errors(est, spec, d, view, v, torch.full_like(d, 1e-6))
        >>> list(se)[-2:], bool(se["diffuse_normal_deg"] > 0)
        (['diffuse_normal_deg', 'diffuse_albedo'], True)
    """
    if mixing is not None:  # the sources' variances -> the responses' covariance entries (one product each)
        response_covariance = tuple(None if v is None else _mixed_covariance(v, c, mixing)
                                    for v, c in ((var_specular, common_specular), (var_diffuse, common_diffuse)))
    if response_covariance is None:
        with_diffuse = diffuse is not None and var_diffuse is not None and estimator.diffuse_determined
        out = standard_errors(estimator.core, specular, None, view, var_specular, None, common_specular, None,
                              rice=rice)
        Rs = Rd = None
    else:
        Rs, Rd = response_covariance
        with_diffuse = diffuse is not None and Rd is not None and estimator.diffuse_determined
        B, T, H, W = Rs.shape
        cov = covariance_from_responses(estimator.core, Rs.reshape(B, T, H * W)).reshape(B, -1, H, W)
        out = standard_errors(estimator.core, specular, None, view, None, rice=rice, covariance=(cov, None))
    if estimator.correction is not None:
        out.update(truncation_errors(estimator.core, estimator.correction, specular, view, var_specular,
                                     common_specular, response_covariance=Rs))
    if with_diffuse:
        out.update(cone_diffuse_errors(estimator.diffuse, diffuse, var_diffuse, common_diffuse,
                                       response_covariance=Rd))
    return {k: out[k] for k in output_names(estimator.method, with_diffuse)}


def _mixed_covariance(var: Tensor, common: Tensor | None, mixing: Tensor) -> Tensor:
    """Luminance responses' covariance entries ``(B, T, H, W)`` of sources with variances ``var (B, L, C, H, W)``
    (``common (B, C, H, W)``: a term common to every source) mixed by ``W (P, L)``."""
    B, L, C, H, W = var.shape
    P = mixing.shape[0]
    if tuple(mixing.shape) != (P, L):
        raise ShapeError(f"mixing: expected (P, {L}), got {tuple(mixing.shape)}")
    ops = response_covariance_operators(P, C, mixing)
    R = torch.matmul(ops["rows"].to(var), var.reshape(B, L * C, H * W))
    if common is not None:
        R = R + torch.matmul(ops["common"].to(var), common.reshape(B, C, H * W))
    return R.reshape(B, -1, H, W)


class ConeStandardErrors(StandardErrors):
    """Module form of :func:`cone_standard_errors` (as :class:`~.propagate.StandardErrors`): ``forward``
    returns ``(B, K, H, W)`` in the order of :attr:`names`.

    Example:
        >>> import math
        >>> from roughtorch.cone_fit import ConeEstimator
        >>> from roughtorch.patterns import SH_9
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> _, spec, view = example_lobe()
        >>> module = ConeStandardErrors(ConeEstimator(SH_9, "full", (0.0, 0.0, 1.0), math.radians(50)))
        >>> out = module(spec, None, view, torch.full_like(spec, 1e-6))
        >>> out.shape, module.names[:2]
        (torch.Size([1, 5, 2, 2]), ('sigma_u', 'sigma_v'))
    """

    errors = staticmethod(cone_standard_errors)
