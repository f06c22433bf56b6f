"""Noise model -> response covariance (steps 1-4 of ``docs/uncertainty.md``).

Image variances from the capture's noise model (``Var(y) = s y + r^2`` of a stored value), their propagation
through exposure normalisation, the HDR merge, the dark frame and the polarization separation, and the exact
covariance ``A+ Sigma A+^T`` of the moment unknowns.  numpy on capture-sized arrays, torch for the operator.
"""
from __future__ import annotations

import functools
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..errors import ShapeError

__all__ = ["CONE_NOTE", "ResponseVariances", "common_row", "covariance_rows", "image_variance", "merged_variance", "pair_variances",
           "response_variances", "saturation_level", "series_variances", "uncertainty_support", "unknowns_covariance",
           "unknowns_covariance_entries"]


CONE_NOTE = ("coverage cone: the truncation correction (limited method) through the table's bilinear slopes, the "
             "cone diffuse fit linearised at its converged normal (implicit function theorem, Gauss-Newton Hessian: "
             "exact at zero residual)")
"""The report's note for a capture under a coverage cone (:mod:`roughtorch.uncertainty.cone`)."""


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


def covariance_rows(operator: Tensor, mixing: Tensor | None = None) -> Tensor:
    """Rows ``G_i * G_j`` (``i <= j``) of ``G = A+ W``: ``Cov(x)_ij = sum_l G_il G_jl var_l``.

    ``operator (..., K, P)``, ``mixing W (P, L)`` (default the identity, ``L = P``): ``W`` maps ``L``
    independent sources with variances ``var_l`` to the responses (OLAT: the synthesis weights of
    :func:`roughtorch.io.responses.synthesis_weights`, so ``Cov(z) = W diag(var) W^T``, correlated across
    conditions).  ``G`` is formed in float64.  Returns ``(..., K (K + 1) / 2, L)`` float64, entries in
    :func:`torch.triu_indices` order (row-major upper triangle).

    Example:
        >>> covariance_rows(torch.tensor([[1.0, 1.0], [1.0, -1.0]]))  # entries (0, 0), (0, 1), (1, 1)
        tensor([[ 1.,  1.],
                [ 1., -1.],
                [ 1.,  1.]], dtype=torch.float64)
    """
    G = operator.to(torch.float64)
    if mixing is not None:
        G = torch.matmul(G, mixing.to(G))
    i, j = torch.triu_indices(G.shape[-2], G.shape[-2], device=G.device)
    return G[..., i, :] * G[..., j, :]


def unknowns_covariance_entries(operator: Tensor, variances: Tensor, common: Tensor | None = None,
                                mixing: Tensor | None = None) -> Tensor:
    """The ``K (K + 1) / 2`` distinct entries of ``Cov(x) = (A+ W) Sigma (A+ W)^T`` in one matrix product.

    ``Sigma = diag(var) + c u u^T`` over the ``L`` sources (``u`` all ones: a common term of every source,
    the dark frame), ``W`` = ``mixing (P, L)`` or the identity.  ``variances (B, L, N)``, ``common (B, N)``.
    Returns ``(B, K (K + 1) / 2, N)`` in the dtype of ``variances`` (:func:`covariance_rows` order); equals
    :func:`unknowns_covariance` (``direction = W 1``) to rounding.

    Example:
        >>> op = torch.tensor([[1.0, 1.0], [1.0, -1.0]])
        >>> unknowns_covariance_entries(op, torch.tensor([[[1.0], [2.0]]]))[0, :, 0]  # (0, 0), (0, 1), (1, 1)
        tensor([ 3., -1.,  3.])
    """
    L = operator.shape[-1] if mixing is None else mixing.shape[-1]
    if variances.dim() != 3 or variances.shape[1] != L:
        raise ShapeError(f"variances: expected (B, {L}, N), got {tuple(variances.shape)}")
    rows = covariance_rows(operator, mixing)
    out = torch.matmul(rows.to(variances), variances)
    if common is not None:
        out = out + common_row(operator, mixing).to(variances)[None, :, None] * common[:, None, :]
    return out


def common_row(operator: Tensor, mixing: Tensor | None = None) -> Tensor:
    """``a_i a_j`` (``i <= j``) for ``a = A+ W 1``: the covariance entries of a unit-variance term common to
    every source (:func:`unknowns_covariance_entries`); ``(..., K (K + 1) / 2)`` float64.

    Example:
        >>> common_row(torch.tensor([[0.5, 0.5], [1.0, -1.0]]))  # a = (1, 0): only the (0, 0) entry
        tensor([1., 0., 0.], dtype=torch.float64)
    """
    G = operator.to(torch.float64)
    if mixing is not None:
        G = torch.matmul(G, mixing.to(G))
    a = G.sum(-1)
    i, j = torch.triu_indices(a.shape[-1], a.shape[-1], device=a.device)
    return a[..., i] * a[..., j]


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

    Examples:
        >>> x = np.array([0.5])
        >>> merged_variance(x, [1.0], [0.001], [0.002]).round(9).tolist()  # s x + r^2
        [0.000504]
        >>> # two exposures 1 and 4, none saturated: (s 1 x + r^2 + s 4 x + r^2) / (1 + 4)^2
        >>> merged_variance(x, [1.0, 4.0], [0.001, 0.001], [0.002, 0.002]).round(9).tolist()
        [0.00010032]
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
    """``(Var(S), Var(D), Cov(S, D))`` of ``S = par - cross``, ``D = 2 cross`` from independent images.

    Examples:
        >>> [round(float(x), 12) for x in pair_variances(2e-4, 1e-4)]  # S = par - cross, D = 2 cross
        [0.0003, 0.0004, -0.0002]
    """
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

    Examples:
        >>> rv = ResponseVariances(np.zeros((9, 3, 4, 4), np.float32), None, notes=["images independent"])
        >>> rv.specular.shape, rv.diffuse, rv.common_specular, rv.notes
        ((9, 3, 4, 4), None, None, ['images independent'])
    """

    specular: np.ndarray
    diffuse: np.ndarray | None
    specular_diffuse: np.ndarray | None = None
    common_specular: np.ndarray | None = None
    common_diffuse: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


def uncertainty_support(capture, graph: bool = False) -> str | None:
    """None when :func:`response_variances` can propagate the capture's noise, else why not (one line).

    A coverage cone (limited setups) is propagated by ``roughtorch fit`` (:mod:`.cone`); ``graph=True`` asks
    for the exported whole-capture graph (``roughtorch export``), which does not carry the cone's diffuse fit
    and truncation correction into its standard errors.

    Examples:
        >>> from types import SimpleNamespace
        >>> print(uncertainty_support(SimpleNamespace(noise=None, images=[SimpleNamespace(noise=None)])))
        capture.json has no noise model ("noise": {"shot": s, "read": r}): uncertainty.exr not written
    """
    if capture.noise is None and not any(e.noise is not None for e in capture.images):
        return "capture.json has no noise model (\"noise\": {\"shot\": s, \"read\": r}): uncertainty.exr not written"
    missing = [e.field for e in capture.images if capture.noise_for(e) is None]
    if missing:
        return (f"{missing[0]} has no noise model (no top-level \"noise\" and none in the entry): "
                "uncertainty.exr not written")
    if capture.coverage() is not None and graph:
        return ("coverage cone (coverage_deg of a limited setup): the exported graph does not propagate the cone's "
                "diffuse fit and truncation correction (roughtorch fit writes uncertainty.exr): not exported")
    return None


def saturation_level(path) -> float:
    """Stored level at which an image saturates: 1 for integer formats (16-bit PNG/TIFF, RAW), inf for EXR.

    Examples:
        >>> saturation_level("a.exr"), saturation_level("b.png")
        (inf, 1.0)
    """
    return math.inf if str(path).lower().endswith(".exr") else 1.0


def series_variances(angles_deg: Sequence[float], S: np.ndarray, D: np.ndarray, phi: np.ndarray, var_of,
                     series: str = "lstsq") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Var(S), Var(D), Cov(S, D))`` of a polarizer-series separation (:mod:`roughtorch.separation`).

    The images are predicted from the separation as ``x_k = a + b cos 2(theta_k - phi)`` with
    ``a = (S + D) / 2``, ``b = S / 2``, and ``var_of(k, x_k)`` gives their variances ``v_k``.  ``lstsq``: the
    coefficients are ``(a, p, q) = A+ x`` (fixed pseudo-inverse), ``b = sqrt(p^2 + q^2)`` moves along
    ``(cos 2 phi, sin 2 phi)`` to first order, so with the rows ``o_a = A+_0`` and
    ``o_b = cos 2phi A+_1 + sin 2phi A+_2``: ``Var(S) = 4 sum o_b^2 v``, ``Var(D) = 4 sum (o_a - o_b)^2 v``,
    ``Cov(S, D) = 4 sum o_b (o_a - o_b) v``.  ``max_min``: ``S = x_max - x_min``, ``D = 2 x_min`` of the
    brightest and darkest predicted images (where two images nearly tie for either, e.g. 3 equally spaced
    angles at ``phi = 0``, max/min are order statistics and this first-order value overestimates).  A value common to every image (the dark frame) moves ``D`` by
    twice itself and ``S`` not at all, in both (``A+`` reproduces constants: ``sum_k o_a = 1``, ``o_b . 1 = 0``).

    Args:
        angles_deg: the ``K`` polarizer angles; S, D, phi: arrays of one shape (``phi`` in radians).

    Examples:
        >>> S, D, phi = np.array([0.4]), np.array([0.2]), np.array([0.0])
        >>> # read noise only (the same v for every image): four angles, Var(S) = 4 sum o_b^2 v = 2 v
        >>> vs, vd, csd = series_variances([0, 45, 90, 135], S, D, phi, lambda k, x: np.full_like(x, 1e-4))
        >>> vs.round(12).tolist(), vd.round(12).tolist(), csd.round(12).tolist()
        ([0.0002], [0.0003], [-0.0002])
    """
    th = np.deg2rad(np.asarray(angles_deg, np.float64))
    a, b = 0.5 * (S + D), 0.5 * S
    xs = [a + b * np.cos(2.0 * (t - phi)) for t in th]
    v = [var_of(k, x) for k, x in enumerate(xs)]
    if series == "max_min":
        pred = np.stack(xs)
        kmax, kmin = np.argmax(pred, 0), np.argmin(pred, 0)
        vv = np.stack(v)
        vmax = np.take_along_axis(vv, kmax[None], 0)[0]
        vmin = np.take_along_axis(vv, kmin[None], 0)[0]
        return vmax + vmin, 4.0 * vmin, -2.0 * vmin
    vs, vd, csd = (np.zeros_like(S) for _ in range(3))
    cs_all, cd_all = series_coefficients(angles_deg, S, D, phi, None, series)  # every image's: one cos, one sin
    for cs, cd, vk in zip(cs_all, cd_all, v):
        vs += cs * cs * vk
        vd += cd * cd * vk
        csd += cs * cd * vk
    return vs, vd, csd


@functools.lru_cache(maxsize=32)
def _series_pinv(angles_deg: tuple[float, ...]) -> np.ndarray:
    """The polarizer-series fit's pseudo-inverse ``(3, K)`` float64, made once per set of angles."""
    from ..separation import PolarizerSeriesFit

    return PolarizerSeriesFit(angles_deg).operator.numpy()


def series_coefficients(angles_deg: Sequence[float], S: np.ndarray, D: np.ndarray, phi: np.ndarray,
                        k: int | None, series: str = "lstsq") -> tuple[np.ndarray, np.ndarray]:
    """First-order weights ``(c_S, c_D)`` of image ``k`` of a polarizer series in its separation:
    ``dS = sum_k c_S,k dx_k`` and ``dD = sum_k c_D,k dx_k`` (:func:`series_variances`); ``k=None``: every
    image's, stacked ``(K, ...)``.

    ``lstsq``: ``c_S = 2 o_b``, ``c_D = 2 (o_a - o_b)`` with ``o_a = A+_0``, ``o_b = cos 2phi A+_1 +
    sin 2phi A+_2`` (the fit's pseudo-inverse ``A+``); ``max_min``: ``S = x_max - x_min``, ``D = 2 x_min`` of
    the brightest and darkest images predicted from ``(S, D, phi)``, so ``c_S`` is ``+1`` / ``-1`` at those
    and ``c_D`` is 2 at the darkest.  The weights of every image sum to 0 for ``S`` and 2 for ``D`` (a value
    common to the images, the dark frame, moves ``D`` by twice itself and ``S`` not at all).  Arrays of
    ``S``'s shape (``lstsq``: float64, as the fit's operator).

    Examples:
        >>> one, phi = np.ones(1), np.zeros(1)  # S = D = 1, polarized along 0 degrees
        >>> [round(float(series_coefficients([0, 45, 90, 135], one, one, phi, k)[1][0]), 6) for k in range(4)]
        [-0.5, 0.5, 1.5, 0.5]
        >>> [series_coefficients([0, 45, 90, 135], one, one, phi, k, "max_min")[0].tolist() for k in range(4)]
        [[1.0], [0.0], [-1.0], [0.0]]
    """
    K = len(angles_deg)
    ks = np.arange(K) if k is None else np.array([k])
    c2, s2 = np.cos(2.0 * phi), np.sin(2.0 * phi)
    if series == "max_min":  # the predicted images a + b cos 2(theta - phi) rank as b cos 2(theta - phi)
        th = np.deg2rad(np.asarray(angles_deg, np.float64))
        score = np.stack([S * (float(np.cos(2.0 * t)) * c2 + float(np.sin(2.0 * t)) * s2) for t in th])
        hi, lo = np.argmax(score, 0), np.argmin(score, 0)
        one = np.ones_like(S)
        cs = np.stack([np.where(hi == j, one, 0) - np.where(lo == j, one, 0) for j in ks])
        cd = np.stack([np.where(lo == j, 2 * one, 0) for j in ks])
    else:
        op = _series_pinv(tuple(float(a) for a in angles_deg))  # (3, K) float64
        ob = np.stack([op[1, j] * c2 + op[2, j] * s2 for j in ks])
        cs, cd = 2.0 * ob, 2.0 * (op[0, ks].reshape((-1,) + (1,) * phi.ndim) - ob)
    return (cs, cd) if k is None else (cs[0], cd[0])


class GroupVariances:
    """Variances of a capture's merged groups (one polarization of one condition or LED) from its noise model.

    :meth:`group` gives ``(Var(x) (C, H, W), dark)`` of a merged, dark-subtracted value ``x`` of a
    :class:`~roughtorch.io.capture.PolarizationGroup` (:func:`merged_variance` with the group's exposures,
    noise models and saturation levels); :meth:`dark` the group's dark frame as ``(path, (data, Var(data)))``
    or None (each dark frame read once).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_capture_responses
        >>> capture, responses = example_capture_responses()
        >>> cond = capture.conditions[0]  # a cross/parallel pair, one exposure, no dark frame
        >>> v, dark = GroupVariances(capture, 3).group(np.full((3, 4, 4), 0.5, np.float32), cond.groups[0])
        >>> v.shape, dark, bool(np.allclose(v, capture.noise.variance(0.5)))  # s x + r^2
        ((3, 4, 4), None, True)
    """

    def __init__(self, capture, channels: int) -> None:
        self.capture, self.channels = capture, channels
        self._darks: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()  # tiles run on several workers (uncertainty_maps): each frame read once

    def dark(self, pol, window: tuple[int, int, int, int] | None = None):
        """``(path, (data, Var(data)))`` of the dark frame of polarization ``pol`` (cut to ``window =
        (r0, r1, c0, c1)`` when given), or None."""
        d = self.capture.dark_for(pol)
        if d is None:
            return None
        fld, path = d
        with self._lock:
            if str(path) not in self._darks:
                self._darks[str(path)] = self._read_dark(fld, path)
        data, var = self._darks[str(path)]
        if window is not None:
            r0, r1, c0, c1 = window
            data, var = data[..., r0:r1, c0:c1], var[..., r0:r1, c0:c1]
        return str(path), (data, var)

    def _read_dark(self, fld, path) -> tuple[np.ndarray, np.ndarray]:
        """The dark frame's data (finite, broadcast to the channels) and its variance from the noise model."""
        from ..io.images import read_image

        im = read_image(path, field=fld)
        data = np.nan_to_num(im.data.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        C = self.channels
        data = np.broadcast_to(data, (C,) + data.shape[1:]) if data.shape[0] != C else data
        nz = self.capture.noise if self.capture.noise is not None else self.capture.noise_for(self.capture.images[0])
        return data, nz.variance(data)

    def group(self, x: np.ndarray, g, window: tuple[int, int, int, int] | None = None):
        """``(Var(x), dark)`` of merged values ``x`` of group ``g``; ``window = (r0, r1, c0, c1)``: ``x`` is
        that window of the image, and the dark frame's data and variance are cut to it."""
        d = self.dark(g.polarization, window)
        es = g.entries
        nz = [self.capture.noise_for(e) for e in es]
        return merged_variance(x, [e.exposure for e in es], [n.shot for n in nz], [n.read for n in nz],
                               [saturation_level(e.file) for e in es], 0.0 if d is None else d[1][0]), d


# long: one loop over the conditions' polarization modes sharing the dark frames; docstring with an Example
def response_variances(capture, responses, series: str = "lstsq", *,
                       window: tuple[int, int, int, int] | None = None,
                       groups: GroupVariances | None = None) -> ResponseVariances:
    """The response covariance of a loaded capture (``docs/uncertainty.md``, steps 1-3).

    Args:
        capture: a :class:`~roughtorch.io.capture.Capture` with a noise model.
        responses: its :class:`~roughtorch.io.responses.Responses` (``load_responses``).
        series: the polarizer-series separation the responses were loaded with (``lstsq`` or ``max_min``).
        window: ``(r0, r1, c0, c1)``: the variances of that window only (every step is per pixel), as
            :func:`~roughtorch.uncertainty.uncertainty_maps` computes them tile by tile: the whole capture's
            three ``(P, C, H, W)`` arrays are never held (1.4 GB for a 2064² RGB capture of 9 conditions).
        groups: the :class:`GroupVariances` to use (it keeps the dark frames read), e.g. one for all tiles.

    Raises:
        RoughtorchError: :func:`uncertainty_support` refuses the capture (the message says why), or it is a
            one-light-at-a-time capture (:func:`~roughtorch.uncertainty.olat.olat_covariance` propagates those).

    Examples:
        >>> from roughtorch.estimator import Estimator
        >>> from roughtorch.uncertainty.examples import example_capture_responses
        >>> capture, responses = example_capture_responses()  # a 4x4 noisy SH_9 capture of pairs, loaded
        >>> rv = response_variances(capture, responses)
        >>> rv.specular.shape, rv.diffuse.shape, bool((rv.specular > 0).all()), rv.common_specular
        ((9, 3, 4, 4), (9, 3, 4, 4), True, None)
    """
    from ..errors import RoughtorchError

    why = uncertainty_support(capture)
    if why is not None:
        raise RoughtorchError(why)
    if capture.olat:
        raise RoughtorchError("one-light-at-a-time capture: its responses are correlated across conditions; "
                              "use roughtorch.uncertainty.olat_covariance")
    r0, r1, c0, c1 = (0, responses.specular.shape[2], 0, responses.specular.shape[3]) if window is None else window
    cut = lambda a: a[..., r0:r1, c0:c1]
    S = np.nan_to_num(cut(responses.specular), nan=0.0)  # float32, as the responses (invalid pixels are masked)
    D = None if responses.diffuse is None else np.nan_to_num(cut(responses.diffuse), nan=0.0)
    C = S.shape[1]
    gv = GroupVariances(capture, C) if groups is None else groups
    box = (r0, r1, c0, c1)
    dark = lambda pol: gv.dark(pol, box)
    group_var = lambda x, g: gv.group(x, g, box)

    vs = np.empty_like(S)  # every condition writes its rows whole (below)
    vd = None if D is None else np.empty_like(D)
    csd = None if D is None else np.empty_like(D)
    common_s = common_d = None
    notes_extra: set[str] = set()
    for p, cond in enumerate(capture.conditions):
        if cond.mode == "none":
            vs[p], d = group_var(S[p], cond.groups[0])
            if vd is not None:  # no diffuse part measured in this condition
                vd[p] = csd[p] = 0.0
            if d is not None:
                common_s = d[1][1]
        elif cond.mode == "series":
            phi = cut(responses.series_angle[p])
            ds = [dark(g.polarization) for g in cond.groups]
            vs[p], vd[p], csd[p] = series_variances(
                cond.angles, S[p], D[p], phi, lambda k, x, c=cond: group_var(x, c.groups[k])[0], series)
            if ds[0] is not None:
                if all(d is not None and d[0] == ds[0][0] for d in ds):  # one dark: D shifts by -2 d, S not
                    common_d = 4.0 * ds[0][1][1]
                    common_s = np.zeros_like(ds[0][1][1])
                else:  # per-angle darks: their mean variance, added per condition (approximation)
                    vd[p] += 4.0 * sum(d[1][1] for d in ds if d is not None) / len(ds)
                    notes_extra.add("per-angle dark frames of a polarizer series: their noise is added per "
                                    "condition (its correlation across conditions is not tracked)")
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
    if any(c.mode == "series" for c in capture.conditions):
        notes.append(f"polarizer series ({series}): variances through the separation at the fitted amplitude "
                     "and angle (first order)")
    notes += sorted(notes_extra)
    if capture.coverage() is not None:
        notes.append(CONE_NOTE)
    f32 = lambda a: None if a is None else np.ascontiguousarray(a, dtype=np.float32)
    return ResponseVariances(f32(vs), f32(vd), f32(csd), f32(common_s), f32(common_d), notes)
