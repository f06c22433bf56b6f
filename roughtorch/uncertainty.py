"""Per-pixel uncertainty: first-order propagation of the camera noise model through the whole estimate.

Chain (capture spec, ``noise`` and ``uncertainty.exr``; design notes "data flow"):

1. **Image variances.**  A stored value ``y`` has ``Var(y) = s y + r^2`` (:class:`roughtorch.io.capture.Noise`,
   per capture or per image entry), evaluated at the measured value (an unbiased plug-in: the model is
   linear in the mean).
2. **Normalisation** (:mod:`roughtorch.io.responses`): ``x = y / e - d`` for exposure ``e`` and dark frame ``d``.
   The HDR merge ``x = sum_k w_k x_k / sum_k w_k`` with ``w_k = e_k`` over the unsaturated exposures gives
   ``Var(x) = sum_k Var(y_k) / (sum_k e_k)^2`` (the stored values are predicted as ``y_k = e_k (x + d)``;
   for 16-bit PNG/TIFF and RAW a predicted ``y_k >= 1`` counts as saturated, EXR never saturates).  The
   dark frame is subtracted from every image of its polarization: its variance ``Var(d) = s d + r^2`` is
   *common* to all conditions (a rank-one term of the response covariance, along the all-ones vector).
3. **Separation** (:mod:`roughtorch.separation`): a pair gives ``S = par - cross`` and ``D = 2 cross``, so
   ``Var(S) = Var(par) + Var(cross)``, ``Var(D) = 4 Var(cross)`` and ``Cov(S, D) = -2 Var(cross)``.  The
   response covariance is diagonal over conditions and channels (independent images) plus the dark term.
   ``Cov(S, D)`` is returned but no output needs it: every output channel is a function of the specular
   unknowns alone or of the diffuse unknowns alone (the tangent's re-expression on the diffuse plane keeps
   its azimuth), so only the marginal covariances enter.  Polarizer series and one-light-at-a-time captures
   are not propagated (:func:`uncertainty_support` says so; OLAT responses are correlated over all
   conditions through every LED image, which needs the per-LED images).
4. **Moment solve**: the unknowns are ``x = A+ z`` for the fixed pseudo-inverse ``A+``
   (:class:`roughtorch.moments.MomentSolver`), so ``Cov(x) = A+ Sigma A+^T`` exactly
   (:func:`unknowns_covariance`).  Luminance unknowns combine channels with weights ``w_c``:
   ``Sigma_lum = sum_c w_c^2 Sigma_c`` (channels are independent).
5. **Statistics**: ``Var(f) = g^T Cov(x) g`` for the gradient ``g`` of each output ``f`` with respect to the
   unknowns.  It is evaluated without forming ``Cov(x)``: ``h = A+^T g`` (one matrix product for all
   pixels) and ``Var(f) = sum_p h_p^2 Var(z_p) + (g . A+ 1)^2 Var(common)``.  Gradients of the ``full``
   method are closed form (below); ``isotropic`` and ``limited`` take them from forward-mode autodiff
   (:func:`torch.func.jvp`, batched over the 9 unknowns with :func:`torch.func.vmap`) of the estimator's
   pure statistics functions, which is exact but slower.

Closed-form gradients (``full``).  With ``M0 = tr M2``, ``mu = M1 / M0``, ``Sigma = M2 / M0 - mu mu^T``,
``r = M1 / |M1|`` (it depends on ``M1`` only), ``n = normalize(r + v)``, ``P_r = I - r r^T``:

- ``dr = P_r dM1 / |M1|`` and ``dn = P_n dr / |r + v|``;
- eigenvalue ``lam_i`` of the block of ``Sigma`` orthogonal to ``r`` with unit axis ``u_i`` (``u_i . r = 0``):
  ``dlam_i = (u_i^T dM2 u_i - lam_i dM0 - 2 (u_i . dM1)(u_i^T M2 r) / |M1|) / M0`` (first-order
  perturbation of the projected matrix ``P_r Sigma P_r``, the tilt of the plane included);
  ``sigma = sqrt(lam)``, ``dsigma = dlam / (2 sigma)``;
- the half-vector tangent is the major eigenvector ``t`` of ``T = P_n P_r Sigma P_r P_n`` on the surface
  plane (the estimator's pull-back ``diag(vn, 1) B diag(vn, 1)`` in the incidence frame is this tensor);
  its rotation about ``n`` is ``(m^T dT t) / (t^T T t - m^T T m)``, ``m = n x t``, expanded through
  ``dSigma``, ``dr`` and ``dn`` (an estimator with ``tangent="projection"`` gets this one from autodiff);
- a unit vector's RMS angle is ``sqrt(trace)`` of its covariance in the tangent plane:
  ``sum_i Var(t_i . n)`` over an orthonormal pair ``t_i`` orthogonal to ``n``;
- albedos are linear (``M0``), reported relative to the luminance albedo.

ONNX: :func:`export_standard_errors` exports the ``full`` method's graph (closed form: elementwise ops and
matrix products); the autodiff path of the other methods does not export.

Output channels (spec): ``sigma_u``, ``sigma_v`` (roughness units), ``specular_normal_deg``, ``tangent_deg``
(``full`` only), ``specular_albedo`` (relative), ``diffuse_normal_deg``, ``diffuse_albedo`` (relative) (the
diffuse ones only with a diffuse part).  ``tangent_deg`` is capped at ``90 / sqrt(3)`` degrees, the spread
of a uniformly random axis, where the lobe is too close to isotropic for a first-order answer.  Angles are
in degrees (files for people), everything else in the maps' units.  Tensors are ``(B, C, H, W)`` at the
boundaries and ``(B, K, N)`` pixel rows inside.

References:
    Ghosh et al. (2009), eqs. 3-8 (moments, covariance, eigenvalues); Ma et al. (2007) (separation, normals).
    Standard first-order (delta-method) propagation, e.g. JCGM 100:2008 (GUM) §5.1.2; eigenvalue and
    eigenvector perturbation as in Magnus & Neudecker, *Matrix Differential Calculus*, ch. 8.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from .errors import ShapeError
from .estimator import (
    Estimator,
    channel_weights,
    full_statistics,
    isotropic_statistics,
    limited_statistics,
)
from .moments import channel_operator
from .statistics import (
    Vec3,
    branchless_onb,
    cross,
    dot,
    luminance,
    mean_and_covariance,
    safe_normalize,
)

__all__ = [
    "TANGENT_CAP_DEG",
    "UNCERTAINTY_CHANNELS",
    "ResponseVariances",
    "StandardErrors",
    "full_gradients",
    "image_variance",
    "merged_variance",
    "monte_carlo_spread",
    "output_names",
    "pair_variances",
    "response_variances",
    "standard_errors",
    "uncertainty_maps",
    "uncertainty_support",
    "unknowns_covariance",
]

UNCERTAINTY_CHANNELS: tuple[str, ...] = ("sigma_u", "sigma_v", "specular_normal_deg", "tangent_deg",
                                         "specular_albedo", "diffuse_normal_deg", "diffuse_albedo")
"""Channels of ``uncertainty.exr`` (capture spec), in order."""

TANGENT_CAP_DEG = 90.0 / math.sqrt(3.0)
"""Largest reported ``tangent_deg``: the standard deviation of a uniformly random axis angle in (-90, 90]."""

_DEG = 180.0 / math.pi


# ----------------------------------------------------------------------------------------- operator
def unknowns_covariance(operator: Tensor, variances: Tensor, common: Tensor | None = None,
                        direction: Tensor | None = None) -> Tensor:
    """Exact covariance of the unknowns ``x = A+ z``: ``A+ Sigma A+^T`` with ``Sigma = diag(var) + c u u^T``.

    Args:
        operator: ``(K, P)`` the fixed operator ``A+`` (e.g. :attr:`MomentSolver.operator`, float64).
        variances: ``(B, P, N)`` per-condition response variances (diagonal of ``Sigma``).
        common: ``(B, N)`` variance ``c`` of a common-mode term (the dark frame), or None.
        direction: ``(P,)`` its direction ``u`` (default all ones).
    Returns:
        ``(B, K, K, N)`` in the dtype of ``variances``.

    Example:
        >>> op = torch.tensor([[1.0, 1.0], [1.0, -1.0]])
        >>> unknowns_covariance(op, torch.tensor([[[1.0], [2.0]]]))[0, :, :, 0]
        tensor([[ 3., -1.],
                [-1.,  3.]])
    """
    if variances.dim() != 3 or variances.shape[1] != operator.shape[1]:
        raise ShapeError(f"variances: expected (B, {operator.shape[1]}, N), got {tuple(variances.shape)}")
    op = operator.to(variances)
    cov = torch.einsum("kp,lp,bpn->bkln", op, op, variances)
    if common is not None:
        u = torch.ones(op.shape[1], dtype=op.dtype, device=op.device) if direction is None else direction.to(op)
        a = op @ u
        cov = cov + (a[:, None] * a[None, :])[None, :, :, None] * common[:, None, None, :]
    return cov


# ----------------------------------------------------------------------------------------- image noise
def image_variance(x, shot: float, read: float, exposure: float = 1.0):
    """Variance of an exposure-normalised value ``x = y / e`` (``y`` stored, ``Var(y) = s y + r^2``).

    ``Var(x) = (s e x + r^2) / e^2``; negative ``x`` (noise below black) counts as 0 signal.  Works on
    numpy arrays and tensors alike.

    Example:
        >>> round(image_variance(0.5, 0.001, 0.002, exposure=2.0), 12)
        0.000251
    """
    a, c = shot / exposure, read * read / (exposure * exposure)  # (s e x + r^2) / e^2 = (s / e) x + r^2 / e^2
    if isinstance(x, np.ndarray):  # in place on one new array: three passes over memory
        out = np.maximum(x, 0.0)
        out *= out.dtype.type(a)
        out += out.dtype.type(c)
        return out
    if isinstance(x, Tensor):
        return x.clamp_min(0.0) * a + c
    return a * max(x, 0.0) + c


def merged_variance(x: np.ndarray, exposures: Sequence[float], shots: Sequence[float], reads: Sequence[float],
                    saturation: Sequence[float] | None = None, dark: np.ndarray | float = 0.0) -> np.ndarray:
    """Variance of an HDR-merged, dark-subtracted value ``x`` (:mod:`roughtorch.io.responses` step 4).

    ``x = sum_k w_k (y_k / e_k - d) / sum_k w_k`` with ``w_k = e_k`` where exposure ``k`` is unsaturated;
    with ``y_k`` predicted as ``e_k (x + d)``, ``Var(x) = sum_k (s_k y_k + r_k^2) / (sum_k e_k)^2``.  The
    dark frame's own variance is not included (it is common to every condition; see
    :func:`response_variances`).  A pixel saturated in every exposure gets variance 0 (it is invalid).

    Args:
        x: merged values (any shape); exposures, shots, reads: per exposure ``k``; saturation: stored level
            at which exposure ``k`` saturates (``inf`` for EXR), default none; dark: the dark frame (broadcast).
    """
    x = np.asarray(x)
    dtype = x.dtype.type if x.dtype in (np.float32, np.float64) else np.float64
    if len(exposures) == 1 and (saturation is None or math.isinf(saturation[0])):  # one exposure, no saturation
        e = float(exposures[0])
        out = np.add(x, dark, dtype=dtype)
        np.maximum(out, 0.0, out=out)
        out *= dtype(shots[0] / e)
        out += dtype(reads[0] ** 2 / (e * e))
        return out
    num = np.zeros(np.shape(x), dtype)
    den = np.zeros(np.shape(x), dtype)
    signal = np.maximum(x.astype(dtype) + dark, 0.0)
    for k, e in enumerate(exposures):
        y = e * signal
        ok = np.ones(np.shape(x), bool) if saturation is None else (y < saturation[k])
        num += np.where(ok, shots[k] * y + reads[k] ** 2, 0.0)
        den += np.where(ok, e, 0.0)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0) ** 2, 0.0)


def pair_variances(var_parallel, var_cross):
    """``(Var(S), Var(D), Cov(S, D))`` of ``S = par - cross``, ``D = 2 cross`` from independent images."""
    return var_parallel + var_cross, 4.0 * var_cross, -2.0 * var_cross


# ----------------------------------------------------------------------------------------- capture
@dataclass
class ResponseVariances:
    """Response covariance of a capture (float32 numpy, layout of :class:`roughtorch.io.responses.Responses`).

    Attributes:
        specular: ``(P, C, H, W)`` ``Var(S_p)``; diffuse: ``(P, C, H, W)`` ``Var(D_p)`` or None.
        specular_diffuse: ``(P, C, H, W)`` ``Cov(S_p, D_p)`` or None (not needed by any output).
        common_specular, common_diffuse: ``(C, H, W)`` variance of the dark frame's common-mode term (the
            same for every condition), or None without a dark frame.
        notes: approximations used, for the report.
    """

    specular: np.ndarray
    diffuse: np.ndarray | None
    specular_diffuse: np.ndarray | None = None
    common_specular: np.ndarray | None = None
    common_diffuse: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


def uncertainty_support(capture) -> str | None:
    """None when :func:`response_variances` can propagate the capture's noise, else why not (one line)."""
    if capture.noise is None and not any(e.noise is not None for e in capture.images):
        return "capture.json has no noise model (\"noise\": {\"shot\": s, \"read\": r}): uncertainty.exr not written"
    missing = [e.field for e in capture.images if capture.noise_for(e) is None]
    if missing:
        return (f"{missing[0]} has no noise model (no top-level \"noise\" and none in the entry): "
                "uncertainty.exr not written")
    if capture.olat:
        return ("one-light-at-a-time capture: the synthesized responses are correlated through every LED image, "
                "which this propagation does not track: uncertainty.exr not written")
    if any(c.mode == "series" for c in capture.conditions):
        return "polarizer-angle series: the series fit is not propagated: uncertainty.exr not written"
    return None


def _saturation_level(path) -> float:
    """Stored level at which an image saturates: 1 for integer formats (16-bit PNG/TIFF, RAW), inf for EXR."""
    return math.inf if str(path).lower().endswith(".exr") else 1.0


def response_variances(capture, responses) -> ResponseVariances:
    """The response covariance of a loaded capture (module docstring, steps 1-3).

    Args:
        capture: a :class:`~roughtorch.io.capture.Capture` with a noise model.
        responses: its :class:`~roughtorch.io.responses.Responses` (``load_responses``).

    Raises:
        RoughtorchError: :func:`uncertainty_support` refuses the capture (the message says why).
    """
    from .errors import RoughtorchError
    from .io.images import read_image

    why = uncertainty_support(capture)
    if why is not None:
        raise RoughtorchError(why)
    S = np.nan_to_num(responses.specular, nan=0.0)  # float32, as the responses (invalid pixels are masked)
    D = None if responses.diffuse is None else np.nan_to_num(responses.diffuse, nan=0.0)
    C = S.shape[1]
    darks: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def dark(pol):
        d = capture.dark_for(pol)
        if d is None:
            return None
        fld, path = d
        if str(path) not in darks:
            im = read_image(path, field=fld)
            data = np.nan_to_num(im.data.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            data = np.broadcast_to(data, (C,) + data.shape[1:]) if data.shape[0] != C else data
            nz = capture.noise if capture.noise is not None else capture.noise_for(capture.images[0])
            darks[str(path)] = (data, nz.variance(data))
        return str(path), darks[str(path)]

    def group_var(x, g):
        d = dark(g.polarization)
        es = g.entries
        nz = [capture.noise_for(e) for e in es]
        return merged_variance(x, [e.exposure for e in es], [n.shot for n in nz], [n.read for n in nz],
                               [_saturation_level(e.file) for e in es], 0.0 if d is None else d[1][0]), d

    vs = np.zeros_like(S)
    vd = None if D is None else np.zeros_like(D)
    csd = None if D is None else np.zeros_like(D)
    common_s = common_d = None
    for p, cond in enumerate(capture.conditions):
        if cond.mode == "none":
            vs[p], d = group_var(S[p], cond.groups[0])
            if d is not None:
                common_s = d[1][1]
        else:  # pair: groups are (parallel, cross)
            cross_x = 0.5 * D[p]
            v_par, d_par = group_var(S[p] + cross_x, cond.groups[0])
            v_cross, d_cross = group_var(cross_x, cond.groups[1])
            vs[p], vd[p], csd[p] = pair_variances(v_par, v_cross)
            if d_cross is not None:
                common_d = 4.0 * d_cross[1][1]
                same = d_par is not None and d_par[0] == d_cross[0]
                common_s = np.zeros_like(d_cross[1][1]) if same else d_par[1][1] + d_cross[1][1]
    notes = [("first-order propagation at the measured values; images independent; HDR saturation predicted "
              "from the merged value (integer formats saturate at 1)")]
    if common_s is not None:
        notes.append("dark frame noise propagated as a common-mode term of every condition")
    f32 = lambda a: None if a is None else np.ascontiguousarray(a, dtype=np.float32)
    return ResponseVariances(f32(vs), f32(vd), f32(csd), f32(common_s), f32(common_d), notes)


# ----------------------------------------------------------------------------------------- gradients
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


def full_gradients(x: Tensor, v: Vec3, tangent: str = "halfvector") -> dict[str, Tensor]:
    """Closed-form gradients of the ``full`` method (:func:`_full_gradient_rows`) as ``(B, k, 9, N)`` tensors.

    Keys ``lam1``, ``lam2`` (k = 1), ``normal`` (k = 2, zero outside the ``M1`` part), ``tangent`` (k = 1),
    and the values ``lam1_value``, ``lam2_value``, ``split`` ``(B, N)``.
    """
    g = _full_gradient_rows(x, v, tangent)
    z = torch.zeros_like(g["split"])
    out = {k: torch.stack(g[k], 1)[:, None] for k in ("lam1", "lam2", "tangent")}
    out["normal"] = torch.stack([torch.stack([*r, z, z, z, z, z, z], 1) for r in g["normal"]], 1)
    out.update({k: g[k] for k in ("lam1_value", "lam2_value", "split")})
    return out


def _full_gradient_rows(x: Tensor, v: Vec3, tangent: str = "halfvector") -> dict:
    """Closed-form gradients of the ``full`` method's outputs with respect to the 9 luminance unknowns.

    Args:
        x: ``(B, 9, N)`` unknown rows (:data:`roughtorch.moments.UNKNOWNS` order); v: unit view rows.
        tangent: the estimator's tangent mode; the closed form covers ``"halfvector"``.
    Returns:
        lists of ``(B, N)`` gradient rows: ``lam1``/``lam2`` (9 rows: eigenvalues ``sigma^2``), ``normal``
        (two lists of 3 ``M1`` rows: the specular normal along an orthonormal pair orthogonal to it, radians),
        ``tangent`` (9 rows: rotation of the tangent about the specular normal, radians, times the
        eigenvalue split ``split``), plus the values ``lam1_value``, ``lam2_value``, ``split`` ``(B, N)``.
    """
    m1 = tuple(x[:, i] for i in range(3))
    m2 = tuple(x[:, 3 + i] for i in range(6))
    m0 = m2[0] + m2[1] + m2[2]
    st = full_statistics(x, v, tangent=tangent)
    r, n, u1 = st["reflection"], st["specular_normal"], st["axis"]
    _, len1 = safe_normalize(m1)
    _, lrv = safe_normalize(tuple(a + b for a, b in zip(r, v)))
    tiny = torch.finfo(x.dtype).tiny
    inv0 = torch.where(m0 > tiny, 1.0 / torch.where(m0 > tiny, m0, 1.0), 0.0)
    inv1 = torch.where(len1 > tiny, 1.0 / torch.where(len1 > tiny, len1, 1.0), 0.0)
    invrv = torch.where(lrv > 1e-6, 1.0 / torch.where(lrv > 1e-6, lrv, 1.0), 0.0)
    _, cov = mean_and_covariance(m0, m1, m2)
    M2r = _sym_mv(m2, r)
    out: dict[str, Tensor] = {}
    u2 = cross(r, u1)
    for key, u, lam in (("lam1", u1, st["sigma_u"] ** 2), ("lam2", u2, st["variance_minor"])):
        kappa = -2.0 * dot(u, M2r) * inv1
        g1 = [kappa * c for c in u]
        g2 = [t - lam if i < 3 else t for i, t in enumerate(_pack_outer(u, u))]
        out[key] = [g * inv0 for g in (*g1, *g2)]
        out[key + "_value"] = lam
    # specular normal: dn = P_n P_r dM1 / (|M1| |r + v|); along t_i (orthogonal to n) only the M1 part
    t1, t2 = branchless_onb(n)
    rows = []
    for t in (t1, t2):
        y = _proj(r, t)
        rows.append([c * (inv1 * invrv) for c in y])
    out["normal"] = rows  # the M1 part only (the rest is 0)
    # tangent: rotation about n of the major eigenvector t of T = P_n P_r Sigma P_r P_n
    t = st["tangent"]
    m = cross(n, t)
    a, b = _proj(r, t), _proj(r, m)
    Sa, Sb = _sym_mv(cov, a), _sym_mv(cov, b)
    nr = _proj(r, n)
    split = dot(a, Sa) - dot(b, Sb)
    g_m2 = [c * inv0 for c in _pack_outer(b, a)]
    bsa = dot(b, Sa) * inv0
    g_m2 = [g - bsa if i < 3 else g for i, g in enumerate(g_m2)]
    # coefficient vector of dr (dn folded in through dn = P_n dr / |r + v|; m and t are orthogonal to n)
    rsa, mr, rt, bsr = dot(r, Sa), dot(m, r), dot(r, t), dot(b, _sym_mv(cov, r))
    nsa, nsb = dot(nr, Sa), dot(nr, Sb)
    c_r = tuple(-rsa * mi - mr * sai - rt * sbi - bsr * ti - (nsa * mi + nsb * ti) * invrv
                for mi, sai, sbi, ti in zip(m, Sa, Sb, t))
    g_m1 = [c * inv1 for c in _proj(r, c_r)]
    out["tangent"] = [*g_m1, *g_m2]
    out["split"] = split
    return out


def _jvp_rows(fn, x: Tensor) -> Tensor:
    """Forward-mode Jacobian of ``fn: (B, 9, N) -> (B, k, N)``, batched over the 9 unknowns -> ``(B, k, 9, N)``."""
    from torch.func import jvp, vmap

    B, K, N = x.shape
    eye = torch.eye(K, dtype=x.dtype, device=x.device)[:, None, :, None].expand(K, B, K, N)
    J = vmap(lambda t: jvp(fn, (x,), (t,))[1])(eye)  # (9, B, k, N)
    return J.permute(1, 2, 0, 3)


def _variance(G: Tensor, op: Tensor, var: Tensor, common: Tensor | None) -> Tensor:
    """``g^T A+ Sigma A+^T g`` per pixel for gradient rows ``G (B, k, K, N)`` (module docstring, step 5).

    ``op (K, P)`` (or ``(B, K, P, N)`` per pixel); ``var (B, P, N)``; ``common (B, N)`` or None.
    """
    if op.dim() == 2:
        h = torch.matmul(op.transpose(0, 1), G)  # (B, k, P, N): one batched product for all pixels
        gc = torch.matmul(op.sum(1), G) if common is not None else None
    else:
        h = torch.einsum("bkpn,bjkn->bjpn", op, G)
        gc = torch.einsum("bkn,bjkn->bjn", op.sum(2), G) if common is not None else None
    out = (h * h * var[:, None]).sum(2)
    if common is not None:
        out = out + gc * gc * common[:, None]
    return out


def _fixed_variance(f: Tensor, var: Tensor, common: Tensor | None) -> Tensor:
    """Variance of the fixed linear functional ``f . z`` (``f (P,)``) of responses with ``var (B, P, N)``."""
    out = torch.matmul(f * f, var)
    return out if common is None else out + f.sum() ** 2 * common


def output_names(method: str, has_diffuse: bool) -> tuple[str, ...]:
    """The uncertainty channels a method estimates (spec: a quantity the method does not estimate is absent)."""
    names = [c for c in UNCERTAINTY_CHANNELS if (method == "full" or c != "tangent_deg")]
    return tuple(c for c in names if has_diffuse or not c.startswith("diffuse"))


def _lum_var(var: Tensor, w: Sequence[float]) -> Tensor:
    """``(B, P, C, N)`` per-channel variances -> ``(B, P, N)`` variance of the luminance combination."""
    w2 = torch.as_tensor([c * c for c in w], dtype=torch.float64).to(var)
    return (var * w2[:, None]).sum(2)


def _lum_common(common: Tensor | None, w: Sequence[float]) -> Tensor | None:
    if common is None:
        return None
    w2 = torch.as_tensor([c * c for c in w], dtype=torch.float64).to(common)
    return (common * w2[:, None]).sum(1)


def _rows(t: Tensor | None, B: int, N: int) -> Tensor | None:
    return None if t is None else t.reshape(t.shape[0], *t.shape[1:-2], N).expand(B, *t.shape[1:-2], N)


def standard_errors(
    estimator: Estimator,
    specular: Tensor,
    diffuse: Tensor | None,
    view: Tensor,
    var_specular: Tensor,
    var_diffuse: Tensor | None = None,
    common_specular: Tensor | None = None,
    common_diffuse: Tensor | None = None,
) -> dict[str, Tensor]:
    """Per-pixel standard errors of the estimator's maps (module docstring).

    Args:
        estimator: the :class:`~roughtorch.estimator.Estimator` that makes the maps.
        specular, diffuse: responses ``(B, P, C, H, W)`` as given to the estimator (diffuse may be None).
        view: ``(B|1, 3, H, W)`` unit view vectors.
        var_specular, var_diffuse: ``(B, P, C, H, W)`` response variances (:func:`response_variances`).
        common_specular, common_diffuse: ``(B, C, H, W)`` common-mode (dark frame) variances, or None.
    Returns:
        ``{channel: (B, 1, H, W)}`` for :func:`output_names` of the method (finite; 0 where undefined).

    On the CPU (without autograd) the pixel rows are processed in blocks of ``estimator.block_pixels``, as
    the estimator does; blocks change nothing but speed.
    """
    if specular.dim() != 5 or var_specular.shape != specular.shape:
        raise ShapeError(f"var_specular: expected {tuple(specular.shape)}, got {tuple(var_specular.shape)}")
    if diffuse is not None and var_diffuse is not None and var_diffuse.shape != diffuse.shape:
        raise ShapeError(f"var_diffuse: expected {tuple(diffuse.shape)}, got {tuple(var_diffuse.shape)}")
    if view.dim() != 4 or view.shape[1] != 3 or view.shape[2:] != specular.shape[3:]:
        raise ShapeError(f"view: expected (B or 1, 3, H, W) like the responses, got {tuple(view.shape)}")
    B, P, C, H, W = specular.shape
    N = H * W
    dt = specular.dtype
    with_diffuse = diffuse is not None and var_diffuse is not None and estimator.diffuse_solver is not None
    names = output_names(estimator.method, with_diffuse)
    S = specular.reshape(B, P * C, N)
    VS = var_specular.to(dt).reshape(B, P, C, N)
    D = diffuse.reshape(B, P * C, N) if with_diffuse else None
    VD = var_diffuse.to(dt).reshape(B, P, C, N) if with_diffuse else None
    cs = None if common_specular is None else common_specular.to(dt).reshape(B, C, N)
    cd = None if common_diffuse is None or not with_diffuse else common_diffuse.to(dt).reshape(B, C, N)
    vn, _ = safe_normalize(tuple(view.to(specular).reshape(view.shape[0], 3, N).unbind(1)))
    vn = tuple(c.expand(B, N) for c in vn)
    n = estimator._block(specular, N, specular, diffuse, view, var_specular, var_diffuse)
    sl = lambda t, a, b: None if t is None else t[..., a:b]
    out = {k: specular.new_empty(B, N) for k in names} if n < N else {}
    for a in range(0, N, n):
        b = min(N, a + n)
        rows = _standard_error_rows(estimator, S[..., a:b], sl(D, a, b), tuple(c[..., a:b] for c in vn),
                                    VS[..., a:b], sl(VD, a, b), sl(cs, a, b), sl(cd, a, b), C)
        if n == N:
            out = rows
            break
        for k in names:
            out[k][:, a:b] = rows[k]
    return {k: torch.nan_to_num(out[k], nan=0.0, posinf=0.0, neginf=0.0).reshape(B, 1, H, W) for k in names}


def _standard_error_rows(estimator: Estimator, S: Tensor, D: Tensor | None, vn: Vec3, VS: Tensor,
                         VD: Tensor | None, cs: Tensor | None, cd: Tensor | None, C: int) -> dict[str, Tensor]:
    """:func:`standard_errors` on pixel rows: ``S, D (B, P*C, n)``, ``VS, VD (B, P, C, n)``, ``cs, cd (B, C, n)``."""
    B, PC, N = S.shape
    P = PC // C
    dt = S.dtype
    w = channel_weights(C)
    op = estimator.solver.operator.to(dt)
    xl = torch.matmul(channel_operator(op, w), S)  # (B, 9, n)
    Vl = _lum_var(VS, w)
    cl = _lum_common(cs, w)
    out: dict[str, Tensor] = {}
    method = estimator.method
    m0 = xl[:, 3] + xl[:, 4] + xl[:, 5]
    eps = torch.finfo(dt).eps
    if method == "full":
        g = _full_gradient_rows(xl, vn, estimator.tangent)
        G = S.new_empty(B, 3, 9, N)  # rows written once: lam1, lam2, tangent
        for j, key in enumerate(("lam1", "lam2", "tangent")):
            for i, row in enumerate(g[key]):
                G[:, j, i] = row
        Gn = S.new_empty(B, 2, 3, N)
        for j, rows in enumerate(g["normal"]):
            for i, row in enumerate(rows):
                Gn[:, j, i] = row
        var = _variance(G, op, Vl, cl)
        vnorm = _variance(Gn, op[:3], Vl, cl)
        su2, sv2 = g["lam1_value"].clamp_min(0), g["lam2_value"].clamp_min(0)
        out["sigma_u"] = torch.sqrt(var[:, 0] / (4.0 * su2).clamp_min(eps))
        out["sigma_v"] = torch.sqrt(var[:, 1] / (4.0 * sv2).clamp_min(eps))
        out["specular_normal_deg"] = torch.sqrt(vnorm[:, 0] + vnorm[:, 1]) * _DEG
        split = g["split"]
        tan = torch.sqrt(var[:, 2]) / split.abs().clamp_min(torch.finfo(dt).tiny) * _DEG
        if estimator.tangent != "halfvector":  # the closed form covers the pull-back; autodiff for "projection"

            def fn(x):
                st = full_statistics(x, vn, tangent=estimator.tangent)
                return torch.stack(st["tangent"], 1)

            st = full_statistics(xl, vn, tangent=estimator.tangent)
            m = cross(st["specular_normal"], st["tangent"])
            J = _jvp_rows(fn, xl)  # (B, 3, 9, n)
            Gt = (J * torch.stack(m, 1)[:, :, None]).sum(1, keepdim=True)
            tan = torch.sqrt(_variance(Gt, op, Vl, cl)[:, 0]) * _DEG
        out["tangent_deg"] = torch.where(split > 0, tan.clamp_max(TANGENT_CAP_DEG), TANGENT_CAP_DEG)
    else:
        if method == "isotropic":
            axis = estimator.iso_axis if estimator.iso_mode == "axis" else None

            def fn(x):
                st = isotropic_statistics(x, vn, axis, min_mean_length=estimator.min_mean_length)
                return torch.stack([st["sigma_u"], *st["specular_normal"]], 1)
        else:
            def fn(x):
                st = limited_statistics(x, vn, has_mz=estimator.has_mz, min_mean_length=estimator.min_mean_length)
                return torch.stack([st["sigma_u"], *st["specular_normal"]], 1)
        opx = op
        if method == "limited" and estimator.gradients == "select":
            sel = [torch.matmul(channel_operator(s.to(dt), w), S) for s in estimator.select_ops]
            px, py = (xl[:, 0] >= 0)[:, None], (xl[:, 1] >= 0)[:, None]
            xl = torch.where(px, torch.where(py, sel[0], sel[1]), torch.where(py, sel[2], sel[3]))
            ops = estimator.select_ops.to(dt)[:, None, :, :, None]  # (4, 1, 9, P, 1)
            qx, qy = px[:, :, None], py[:, :, None]  # (B, 1, 1, N)
            opx = torch.where(qx, torch.where(qy, ops[0], ops[1]), torch.where(qy, ops[2], ops[3]))
            opx = opx.expand(B, 9, P, N)  # the sub-solve each pixel uses (paper §5.2)
        G = _jvp_rows(fn, xl)
        var = _variance(G, opx, Vl, cl)
        out["sigma_u"] = torch.sqrt(var[:, 0])
        out["sigma_v"] = out["sigma_u"]
        out["specular_normal_deg"] = torch.sqrt(var[:, 1] + var[:, 2] + var[:, 3]) * _DEG
    # specular albedo (luminance M0 of the main solve, as the estimator's albedo; linear), relative
    v0 = _fixed_variance(op[3:6].sum(0), Vl, cl)
    out["specular_albedo"] = torch.sqrt(v0) / m0.abs().clamp_min(torch.finfo(dt).tiny)
    if D is not None:
        d = estimator.diffuse_solver.operator.to(dt)
        d4 = torch.cat([d[0:3], d[3:6].sum(0, keepdim=True)])  # (4, P): M1_x, M1_y, M1_z, M0
        xd = torch.matmul(channel_operator(d4, w), D)  # luminance (B, 4, n)
        Vd = _lum_var(VD, w)
        cd = _lum_common(cd, w)
        nd, ld = safe_normalize(tuple(xd[:, i] for i in range(3)))
        invd = torch.where(ld > torch.finfo(dt).tiny, 1.0 / ld.clamp_min(torch.finfo(dt).tiny), 0.0)
        Gd = S.new_empty(B, 2, 3, N)
        for j, t in enumerate(branchless_onb(nd)):
            for i, c in enumerate(t):
                Gd[:, j, i] = c * invd
        vd = _variance(Gd, d4[:3], Vd, cd)
        out["diffuse_normal_deg"] = torch.sqrt(vd[:, 0] + vd[:, 1]) * _DEG
        out["diffuse_albedo"] = (torch.sqrt(_fixed_variance(d4[3], Vd, cd))
                                 / xd[:, 3].abs().clamp_min(torch.finfo(dt).tiny))
    return out


class StandardErrors(nn.Module):
    """Module form of :func:`standard_errors`: ``forward(...)`` returns ``(B, K, H, W)`` in the order of
    :attr:`names` (set on each call from the method and whether diffuse variances are given)."""

    def __init__(self, estimator: Estimator) -> None:
        super().__init__()
        self.estimator = estimator
        self.names: tuple[str, ...] = ()

    def forward(self, specular: Tensor, diffuse: Tensor | None, view: Tensor, var_specular: Tensor,
                var_diffuse: Tensor | None = None, common_specular: Tensor | None = None,
                common_diffuse: Tensor | None = None) -> Tensor:
        se = standard_errors(self.estimator, specular, diffuse, view, var_specular, var_diffuse,
                             common_specular, common_diffuse)
        self.names = tuple(se)
        return torch.cat([se[k] for k in self.names], 1)


# ----------------------------------------------------------------------------------------- capture maps
def uncertainty_maps(capture, responses, estimator: Estimator, *, tile: int = 256,
                     device: torch.device | str = "cpu") -> tuple[np.ndarray, tuple[str, ...], list[str]]:
    """``uncertainty.exr`` of a loaded capture: standard errors tile by tile, as :class:`~roughtorch.pipeline.TiledFit`.

    Args:
        capture: the :class:`~roughtorch.io.capture.Capture` (with a noise model; :func:`uncertainty_support`).
        responses: its loaded :class:`~roughtorch.io.responses.Responses`.
        estimator: the estimator of the fit (its method decides the channels).
        tile: tile edge in pixels; device: where the tiles are computed.
    Returns:
        float32 ``(K, H, W)`` standard errors, their channel names (:func:`output_names`) and notes for the
        report.  Pixels outside the capture mask are 0 (the caller also zeroes masked pixels).
    """
    rv = response_variances(capture, responses)
    spec, diff = responses.specular, responses.diffuse
    H, W = spec.shape[2:]
    names = output_names(estimator.method, diff is not None and estimator.diffuse_solver is not None)
    out = np.zeros((len(names), H, W), np.float32)
    dev = torch.device(device)

    def t(a, r0, r1, c0, c1, lead=True):
        if a is None:
            return None
        x = np.ascontiguousarray(a[..., r0:r1, c0:c1])
        return torch.from_numpy(np.nan_to_num(x, nan=0.0))[None].to(dev)

    with torch.no_grad():
        for r0 in range(0, H, tile):
            for c0 in range(0, W, tile):
                r1, c1 = min(H, r0 + tile), min(W, c0 + tile)
                if responses.mask is not None and not responses.mask[r0:r1, c0:c1].any():
                    continue
                v = torch.arange(r0, r1, dtype=torch.float64)
                u = torch.arange(c0, c1, dtype=torch.float64)
                uv = torch.stack([u[None, :].expand(r1 - r0, -1), v[:, None].expand(-1, c1 - c0)], -1)
                view = capture.camera.pixel_to_view(uv).to(torch.float32).permute(2, 0, 1)[None].to(dev)
                box = (r0, r1, c0, c1)
                se = standard_errors(estimator, t(spec, *box), t(diff, *box), view, t(rv.specular, *box),
                                     t(rv.diffuse, *box), t(rv.common_specular, *box), t(rv.common_diffuse, *box))
                for i, k in enumerate(names):
                    out[i, r0:r1, c0:c1] = se[k][0, 0].cpu().numpy()
    if responses.mask is not None:
        out *= responses.mask[None]
    return out, names, rv.notes


# ----------------------------------------------------------------------------------------- ONNX
class StandardErrorsGraph(nn.Module):
    """Exportable form of :class:`StandardErrors` (five required inputs, one ``(B, K, H, W)`` output)."""

    def __init__(self, estimator: Estimator) -> None:
        super().__init__()
        self.estimator = estimator

    def forward(self, specular: Tensor, diffuse: Tensor, view: Tensor, var_specular: Tensor,
                var_diffuse: Tensor) -> Tensor:
        se = standard_errors(self.estimator, specular, diffuse, view, var_specular, var_diffuse)
        return torch.cat(list(se.values()), 1)


def export_standard_errors(path, patterns, *, channels: int = 3, example_size: tuple[int, int] = (8, 8)):
    """Export the ``full`` method's standard errors to ONNX (dynamo, dynamic batch, H and W).

    Inputs ``specular``, ``diffuse``, ``view``, ``var_specular``, ``var_diffuse`` (shapes as
    :func:`standard_errors`); output ``standard_errors`` ``(B, 7, H, W)`` in :data:`UNCERTAINTY_CHANNELS`
    order.  Only the ``full`` method exports: the others take their gradients from ``torch.func``.

    Raises:
        PatternSetError: the pattern set does not determine the full second moments.
    """
    from pathlib import Path

    from .errors import PatternSetError

    est = Estimator(patterns, "full")
    if est.diffuse_solver is None:  # pragma: no cover - a full set always determines the diffuse moments
        raise PatternSetError("the pattern set gives no diffuse moments: the exported graph needs them")
    graph = StandardErrorsGraph(est).eval()
    P = len(est.patterns)
    H, W = example_size
    g = torch.Generator().manual_seed(0)
    spec = torch.rand(2, P, channels, H, W, generator=g)
    diff = torch.rand(2, P, channels, H, W, generator=g)
    view = torch.zeros(2, 3, H, W)
    view[:, 2] = 1.0
    var = torch.full_like(spec, 1e-5)
    dim = torch.export.Dim
    b, h, w = dim("batch", min=1), dim("height", min=1), dim("width", min=1)
    r5 = {0: b, 3: h, 4: w}
    program = torch.onnx.export(graph, (spec, diff, view, var, var.clone()), dynamo=True,
                                dynamic_shapes=(r5, r5, {0: b, 2: h, 3: w}, r5, r5),
                                input_names=["specular", "diffuse", "view", "var_specular", "var_diffuse"],
                                output_names=["standard_errors"])
    path = Path(path)
    program.save(str(path))
    return path


def monte_carlo_spread(estimator, parallel: Tensor, cross: Tensor, view: Tensor, mask: Tensor, noise,
                       seeds: int, generator: torch.Generator) -> tuple[dict, dict, Tensor]:
    """Predicted and empirical standard errors of a cross/parallel pair capture, for checking the propagation.

    ``seeds`` noisy copies of the noise-free ``parallel`` and ``cross`` images ``(1, P, C, H, W)`` are drawn
    with ``noise`` (a :class:`roughtorch.sim.CameraNoise`) and fitted with ``estimator``.  Returns
    ``(predicted, empirical, valid)``: per channel (``sigma_u``, ``sigma_v``, ``specular_normal_deg``,
    ``diffuse_normal_deg``, ``specular_albedo``, ``diffuse_albedo``) the RMS over seeds of
    :func:`standard_errors` and the spread over seeds of the fitted maps (``(H, W)`` each), and the pixels
    valid in every seed (and in ``mask``).
    """
    from .sim import apply_noise

    blk = noise.capture_block()
    maps, pred = [], []
    for _ in range(seeds):
        par, cr = apply_noise(parallel, noise, 1.0, generator), apply_noise(cross, noise, 1.0, generator)
        S, D = par - cr, 2 * cr
        maps.append(estimator(S, D, view, mask))
        vs, vd, _ = pair_variances(image_variance(par, blk["shot"], blk["read"]),
                                   image_variance(cr, blk["shot"], blk["read"]))
        pred.append(standard_errors(estimator, S, D, view, vs, vd))
    valid = torch.stack([m["mask"][0, 0] > 0 for m in maps]).all(0) & (mask[0, 0] > 0)

    def stack(f):
        return torch.stack([f(m) for m in maps])

    emp = {"sigma_u": stack(lambda m: m["roughness"][0, 0]).std(0),
           "sigma_v": stack(lambda m: m["roughness"][0, 1]).std(0)}
    for key in ("specular_normal", "diffuse_normal"):
        n = stack(lambda m, key=key: m[key][0])
        mean = torch.nn.functional.normalize(n.mean(0), dim=0)
        emp[key + "_deg"] = torch.rad2deg(torch.acos((n * mean).sum(1).clamp(-1, 1)).pow(2).mean(0).sqrt())
    for key in ("specular_albedo", "diffuse_albedo"):
        a = stack(lambda m, key=key: luminance(m[key][0], 0))
        emp[key] = a.std(0) / a.mean(0)
    predicted = {k: torch.stack([q[k][0, 0] for q in pred]).pow(2).mean(0).sqrt() for k in emp}
    return predicted, emp, valid
