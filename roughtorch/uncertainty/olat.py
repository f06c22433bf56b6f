"""One-light-at-a-time captures: the exact covariance of the synthesized responses' unknowns.

Every synthesized condition is a fixed linear combination of the LED images, ``z_k = sum_l W_kl I_l``
(:func:`roughtorch.io.responses.synthesis_weights`), so with independent LED images of variances
``var_l`` the responses' covariance is ``W diag(var) W^T`` -- correlated across conditions -- and the
unknowns' is ``(A+ W) diag(var) (A+ W)^T``.  ``G = A+ W`` is formed once in float64
(:func:`~roughtorch.uncertainty.propagate.covariance_operators`); the 45 luminance covariance entries of
every pixel are then one matrix product of the fixed ``(45, L C)`` rows ``G_i G_j w_c^2`` with the LED
images' ``(L C, H W)`` variances, accumulated over chunks of LEDs, so neither the ``L`` variance images nor
a ``(P, P)`` covariance per pixel is ever held.  The variances of the LED images come from the capture's
noise model at the merged (HDR, dark-subtracted) values, which needs the images once more: the responses
keep only their sums.

Under a coverage cone the estimator's diffuse fit and truncation correction are linearised as response-space
rows (:mod:`.cone`), so ``of="responses"`` accumulates the synthesized (luminance) responses' own covariance
entries instead, ``P (P + 1) / 2`` per pixel and polarization (28 for the limited set).

Polarization: a cross/parallel pair gives each LED the sources ``s_l = par_l - cross_l`` and
``d_l = 2 cross_l`` (``Var = v_par + v_cross`` and ``4 v_cross``); ``none`` gives ``s_l`` only.  A dark
frame, subtracted from every LED image, is a common term of direction ``W 1``.

A polarizer series of ``K`` angles is synthesized angle by angle, ``z_pk = sum_l W_pl I_lk``, and each
pattern's series is then separated (:mod:`roughtorch.separation`), which is not linear in the images.  To
first order at the measured separation, ``dS_p = sum_k a_pk dz_pk`` and ``dD_p = sum_k b_pk dz_pk`` with the
per-pixel weights of :func:`~roughtorch.uncertainty.variances.series_coefficients` (they depend on the
pattern's own polarization angle ``phi_p``).  With the LED images independent across LEDs and angles,
``Cov(S_p, S_q) = sum_k a_pk a_qk R_k[p, q]`` (and ``b`` for ``D``), where ``R_k = W diag(var_k) W^T`` is
angle ``k``'s synthesized covariance: :class:`SeriesCovariance` accumulates ``R_k`` over the LEDs (one
matrix product per chunk), folds it with the weights and moves to the next angle, so each LED image is read
once and only one angle's ``(C, P (P + 1) / 2, H, W)`` entries are held.  A dark frame shared by several
angles enters through the summed weights of those angles (0 for ``S``, 2 for ``D``); a dark frame of one
angle only through that angle's.  The result is the luminance responses' entries, made the unknowns' by
:func:`~roughtorch.uncertainty.propagate.covariance_from_responses` (or used as they are under a cone).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import RoughtorchError
from ..estimator import channel_weights
from .propagate import (
    covariance_from_responses,
    covariance_operators,
    response_covariance_operators,
)
from .variances import (
    GroupVariances,
    covariance_rows,
    series_coefficients,
    uncertainty_support,
)

__all__ = ["OlatCovariance", "SeriesCovariance", "olat_covariance"]

_CHUNK = 8
"""LED images whose variances are stacked for one matrix product (memory: ``_CHUNK * C * H * W`` floats)."""

_PIXELS = 1 << 16
"""Pixels per step where a polarizer series' per-pixel weights multiply its entries (``(T, n)`` temporaries)
and where its response entries are made the unknowns' (``(P, P)`` per pixel)."""


@dataclass
class OlatCovariance:
    """The unknowns' covariance entries of an OLAT capture (float32 numpy, layout of
    :func:`~roughtorch.uncertainty.propagate.covariance_operators`).

    Attributes:
        specular: ``(E, H, W)``: the 45 luminance entries of the moment unknowns (4 x 45 for the ``limited``
            method's sub-solves), then ``Var(M0)``; diffuse: ``(10, H, W)`` entries of the diffuse
            ``(M1, M0)`` or None (:func:`olat_covariance` ``of="responses"``: the luminance responses'
            ``P (P + 1) / 2`` entries, each).
        notes: approximations used, for the report.

    Examples:
        >>> cov = OlatCovariance(np.zeros((46, 2, 3), np.float32), None)
        >>> cov.specular.shape, cov.diffuse, cov.notes
        ((46, 2, 3), None, [])
    """

    specular: np.ndarray
    diffuse: np.ndarray | None
    notes: list[str] = field(default_factory=list)


class SeriesCovariance:
    """The luminance covariance entries of OLAT polarizer series' separated responses (module docstring).

    Args:
        mixing: ``W (P, L)`` synthesis weights (:func:`~roughtorch.io.responses.synthesis_weights`).
        angles_deg: the ``K`` polarizer angles; series: the separation (``lstsq`` or ``max_min``).
        specular, diffuse, angle: the separated responses and their polarization angle ``phi`` (radians),
            ``(P, C, N)`` each (:class:`~roughtorch.io.responses.Responses`, pixels flattened); ``lstsq``
            reads only ``angle``, ``max_min`` all three (finite).

    Feed every angle's LED image variances with :meth:`add` (any chunks of LEDs, any order within the
    angle), end the angle with :meth:`close` (its dark frame's variance, if any), then :meth:`result` gives
    ``(specular (T, N), diffuse (T, N))``: ``T = P (P + 1) / 2`` entries of the luminance responses'
    covariance in :func:`torch.triu_indices` order, in ``specular``'s dtype (float32 in a fit; float64 for
    checks against an exact reference).  Memory: one open angle's ``(C, T, N)`` entries and the two results;
    a dark frame keeps the ``(P, C, N)`` weights summed over its angles until :meth:`result`.

    Example:
        >>> W = np.eye(2)  # two LEDs, each its own pattern; 4 angles, 1 channel, 1 pixel, unpolarized light
        >>> one = np.ones((2, 1, 1), np.float32)
        >>> acc = SeriesCovariance(W, [0, 45, 90, 135], "lstsq", one, one, 0 * one)
        >>> for k in range(4):
        ...     acc.add(k, slice(0, 2), np.full((2, 1, 1), 1e-4, np.float32))
        ...     acc.close(k)
        >>> s, d = acc.result()  # Var(S) = 4 sum o_b^2 v = 2 v, Var(D) = 3 v (series_variances), no covariance
        >>> [round(float(x), 9) for x in s[:, 0]], [round(float(x), 9) for x in d[:, 0]]
        ([0.0002, 0.0, 0.0002], [0.0003, 0.0, 0.0003])
    """

    def __init__(self, mixing, angles_deg, series: str, specular: np.ndarray, diffuse: np.ndarray,
                 angle: np.ndarray) -> None:
        if series not in ("lstsq", "max_min"):
            raise ValueError(f"SeriesCovariance: series must be 'lstsq' or 'max_min', got {series!r}")
        W = torch.as_tensor(np.asarray(mixing, np.float64))
        self.P, self.L = W.shape
        self.C, self.N = specular.shape[1:]
        self.angles, self.series = list(angles_deg), series
        self.S, self.D, self.phi = specular, diffuse, angle
        self.dtype = specular.dtype
        self.rows = covariance_rows(torch.eye(self.P, dtype=torch.float64), W).numpy().astype(self.dtype)  # (T, L)
        self.w2 = [c * c for c in channel_weights(self.C)]
        self.i, self.j = (t.numpy() for t in torch.triu_indices(self.P, self.P))
        self.common = W.sum(1).numpy()  # W 1: the dark frame's direction
        T = len(self.i)
        self.spec = np.zeros((T, self.N), self.dtype)
        self.diff = np.zeros((T, self.N), self.dtype)
        self._R: dict[int, np.ndarray] = {}
        self._darks: dict[str, list] = {}

    def add(self, k: int, leds: slice, var: np.ndarray) -> None:
        """Variances ``var (n, C, N)`` of angle ``k``'s images of the LEDs ``leds`` (``n`` of them)."""
        R = self._R.get(k)
        if R is None:
            R = self._R[k] = np.zeros((self.C, len(self.i), self.N), self.dtype)
        rows = np.ascontiguousarray(self.rows[:, leds])
        var = np.asarray(var, self.dtype)
        for c in range(self.C):
            R[c] += rows @ var[:, c]

    def close(self, k: int, dark: tuple[str, np.ndarray] | None = None) -> None:
        """Fold angle ``k``'s synthesized covariance with its separation weights; ``dark``: ``(key, Var
        (C, N))`` of the dark frame subtracted from this angle's images."""
        R = self._R.pop(k, None)
        sums = None
        if dark is not None:
            sums = self._darks.get(dark[0])
            if sums is None:
                sums = self._darks[dark[0]] = [np.zeros(self.S.shape, self.dtype), np.zeros(self.S.shape, self.dtype),
                                               np.asarray(dark[1], self.dtype)]
        for a in range(0, self.N, _PIXELS):  # the weights of a chunk of pixels at a time
            px = slice(a, min(self.N, a + _PIXELS))
            cs, cd = (w.astype(self.dtype, copy=False) for w in
                      series_coefficients(self.angles, self.S[..., px], self.D[..., px], self.phi[..., px], k,
                                          self.series))
            if R is not None:
                self._fold(R[..., px], cs, cd, px)
            if sums is not None:
                sums[0][..., px] += cs
                sums[1][..., px] += cd

    def _fold(self, R: np.ndarray, cs: np.ndarray, cd: np.ndarray, px: slice) -> None:
        """``out[t] += w_c^2 a_i a_j R_c[t]`` over the channels for the pixels ``px`` (``R (C, T, n)``,
        weights ``(P, C, n)``)."""
        i, j = self.i, self.j
        for c in range(self.C):
            for out, w in ((self.spec, cs), (self.diff, cd)):
                wc = w[:, c]
                prod = wc[i]
                prod *= wc[j]
                prod *= R[c]
                prod *= self.dtype.type(self.w2[c])
                out[:, px] += prod

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """``(specular, diffuse)`` luminance response entries ``(T, N)`` (class docstring)."""
        if self._R:
            raise RoughtorchError(f"SeriesCovariance: angles {sorted(self._R)} were added but not closed")
        aa = (self.common[self.i] * self.common[self.j]).astype(self.dtype)[None, :, None]  # (W 1)_i (W 1)_j
        for ss, sd, var in self._darks.values():  # the weights summed over the angles that share the frame
            for a in range(0, self.N, _PIXELS):
                px = slice(a, min(self.N, a + _PIXELS))
                self._fold(aa * var[:, None, px], ss[..., px], sd[..., px], px)
        self._darks.clear()
        return self.spec, self.diff


# long: one pass over the LEDs' merged groups with the chunked matrix products; docstring with an Example
def olat_covariance(capture, responses, estimator, *, chunk: int = _CHUNK, of: str = "unknowns",
                    series: str = "lstsq") -> OlatCovariance:
    """Covariance entries of the unknowns of an OLAT capture's synthesized responses (module docstring).

    Args:
        capture: a one-light-at-a-time :class:`~roughtorch.io.capture.Capture` with a noise model.
        responses: its :class:`~roughtorch.io.responses.Responses` (for the channels and pattern set).
        estimator: the estimator of the fit (its operators, method and diffuse solver).
        chunk: LED images per matrix product.
        of: ``"unknowns"``: the unknowns' entries (``specular (E, H, W)``, ``diffuse (10, H, W)``);
            ``"responses"``: the luminance synthesized responses' own entries ``(P (P + 1) / 2, H, W)`` each
            (:func:`~roughtorch.uncertainty.propagate.response_covariance_operators`), which a cone estimator's
            response-space rows need (:func:`~roughtorch.uncertainty.cone.cone_standard_errors`).
        series: the polarizer-series separation the responses were loaded with (``lstsq`` or ``max_min``).

    Raises:
        RoughtorchError: :func:`uncertainty_support` refuses the capture, or it is not OLAT.

    Examples:
        >>> import tempfile
        >>> from roughtorch.calib.leds import geodesic_layout
        >>> from roughtorch.estimator import Estimator
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.io.responses import load_responses
        >>> from roughtorch.patterns import LEDEmitter
        >>> from roughtorch.sim import CameraNoise, QuadratureRule, plane_scene, simulate_capture
        >>> from roughtorch.sim.capture_writer import write_capture
        >>> lay = geodesic_layout(40)
        >>> sim = simulate_capture(plane_scene(2), emitter=LEDEmitter(lay.directions, lay.weights), olat=True,
        ...                        noise=CameraNoise(), rule=QuadratureRule(8, 16))
        >>> capture = load_capture(write_capture(sim, tempfile.mkdtemp(), ground_truth=False))
        >>> cov = olat_covariance(capture, load_responses(capture), Estimator(capture.pattern_set))
        >>> cov.specular.shape, cov.diffuse.shape  # 45 entries + Var(M0); 10 diffuse entries
        ((46, 2, 2), (10, 2, 2))
    """
    from ..io.responses import merged_groups, synthesis_weights

    why = uncertainty_support(capture)
    if why is not None:
        raise RoughtorchError(why)
    if not capture.olat:
        raise RoughtorchError("olat_covariance: not a one-light-at-a-time capture (use response_variances)")
    C = responses.specular.shape[1]
    H, W = capture.height, capture.width
    mixing = torch.from_numpy(synthesis_weights(capture, responses.patterns))  # (P, L) float64
    with_diffuse = responses.diffuse is not None
    if of not in ("unknowns", "responses"):
        raise ValueError(f"olat_covariance: of must be 'unknowns' or 'responses', got {of!r}")
    if capture.conditions[0].mode == "series":
        return _series_covariance(capture, responses, estimator, mixing, chunk, of, series)
    if of == "responses":
        r = response_covariance_operators(mixing.shape[0], C, mixing)
        ops = {"specular": r["rows"], "specular_common": r["common"],
               "diffuse": r["rows"] if with_diffuse else None, "diffuse_common": r["common"]}
    else:
        ops = covariance_operators(estimator, C, mixing, with_diffuse)
    rows_s = ops["specular"].to(torch.float32).numpy()  # (E, L C)
    rows_d = None if ops["diffuse"] is None else ops["diffuse"].to(torch.float32).numpy()
    cov_s = np.zeros((rows_s.shape[0], H * W), np.float32)
    cov_d = None if rows_d is None else np.zeros((rows_d.shape[0], H * W), np.float32)
    gv = GroupVariances(capture, C)
    common_s = common_d = None
    conds = capture.conditions
    stream = merged_groups(capture)  # one reader for the pass: the dark frames read once
    for l0 in range(0, len(conds), chunk):
        part = conds[l0:l0 + chunk]
        vs = np.empty((len(part), C, H * W), np.float32)
        vd = None if cov_d is None else np.empty_like(vs)
        for i, (cond, merged) in enumerate(itertools.islice(stream, len(part))):
            if cond.mode == "none":
                v, d = gv.group(merged[0], cond.groups[0])
                vs[i] = v.reshape(C, -1)
                if d is not None:
                    common_s = d[1][1]
            else:  # pair: groups are (parallel, cross)
                (v_par, d_par), (v_cross, d_cross) = (gv.group(x, g) for x, g in zip(merged, cond.groups))
                vs[i] = (v_par + v_cross).reshape(C, -1)
                if vd is not None:
                    vd[i] = (4.0 * v_cross).reshape(C, -1)
                if d_cross is not None:
                    common_d = 4.0 * d_cross[1][1]
                    same = d_par is not None and d_par[0] == d_cross[0]
                    common_s = np.zeros_like(d_cross[1][1]) if same else d_par[1][1] + d_cross[1][1]
            del merged
        cols = slice(l0 * C, (l0 + len(part)) * C)
        cov_s += rows_s[:, cols] @ vs.reshape(-1, H * W)
        if cov_d is not None:
            cov_d += rows_d[:, cols] @ vd.reshape(-1, H * W)
    notes = [("one-light-at-a-time: the synthesized responses' covariance W diag(var) W^T (correlated across "
              "conditions) propagated exactly through " + ("(A+ W)" if of == "unknowns" else
                                                           "the coverage cone's response-space rows") +
              "; LED images independent, read a second time for their variances")]
    if common_s is not None:
        cov_s += ops["specular_common"].to(torch.float32).numpy() @ np.ascontiguousarray(common_s).reshape(C, -1)
        notes.append("dark frame noise propagated as a common-mode term of every LED image")
    if cov_d is not None and common_d is not None:
        cov_d += ops["diffuse_common"].to(torch.float32).numpy() @ np.ascontiguousarray(common_d).reshape(C, -1)
    shape = lambda a: None if a is None else a.reshape(-1, H, W)
    return OlatCovariance(shape(cov_s), shape(cov_d), notes)


def _series_covariance(capture, responses, estimator, mixing, chunk: int, of: str, series: str) -> OlatCovariance:
    """:func:`olat_covariance` of a polarizer series: :class:`SeriesCovariance` fed angle by angle (each LED
    image read once), then the unknowns' entries (``of="unknowns"``) in chunks of pixels."""
    from ..io.responses import merged_groups

    C = responses.specular.shape[1]
    H, W = capture.height, capture.width
    flat = lambda a: np.nan_to_num(a, nan=0.0).reshape(a.shape[0], C, H * W)
    cond0 = capture.conditions[0]
    if series == "max_min":  # its weights read the separated values (invalid pixels are NaN there)
        spec, diff = flat(responses.specular), flat(responses.diffuse)
    else:  # the fit's weights need only the angle (finite everywhere)
        spec, diff = (a.reshape(a.shape[0], C, H * W) for a in (responses.specular, responses.diffuse))
    acc = SeriesCovariance(mixing.numpy(), cond0.angles, series, spec, diff,
                           responses.series_angle.reshape(-1, C, H * W))
    gv = GroupVariances(capture, C)
    conds = capture.conditions
    darks = False
    for k in range(len(cond0.groups)):
        dark = None
        stream = merged_groups(capture, group=k)  # one reader per angle: its dark frame read once
        for l0 in range(0, len(conds), chunk):
            part = conds[l0:l0 + chunk]
            var = np.empty((len(part), C, H * W), np.float32)
            for i, (cond, merged) in enumerate(itertools.islice(stream, len(part))):
                v, dark = gv.group(merged[0], cond.groups[k])
                var[i] = v.reshape(C, -1)
                del merged
            acc.add(k, slice(l0, l0 + len(part)), var)
        acc.close(k, None if dark is None else (dark[0], np.ascontiguousarray(dark[1][1]).reshape(C, -1)))
        darks = darks or dark is not None
    Rs, Rd = acc.result()
    notes = ["one-light-at-a-time polarizer series: the synthesized responses' covariance W diag(var) W^T per angle, "
             "through the first-order weights of each pattern's separation at its measured polarization angle, "
             "propagated exactly through " + ("(A+ W)" if of == "unknowns" else
                                               "the coverage cone's response-space rows") +
             "; LED images independent, read a second time for their variances"]
    if darks:
        notes.append("dark frame noise propagated as a common-mode term of the LED images of every angle that "
                     "shares the frame")
    if of == "unknowns":
        Rs, Rd = (_unknowns(estimator, R, d) for R, d in ((Rs, False), (Rd, True)))
    shape = lambda a: None if a is None else a.reshape(-1, H, W)
    return OlatCovariance(shape(Rs), shape(Rd), notes)


def _unknowns(estimator, R: np.ndarray, diffuse: bool) -> np.ndarray | None:
    """The unknowns' entries ``(E, N)`` of response entries ``R (T, N)`` (diffuse: None without a diffuse
    solve), :func:`~roughtorch.uncertainty.propagate.covariance_from_responses` in chunks of pixels."""
    if diffuse and estimator.diffuse_solver is None:
        return None
    Rt = torch.from_numpy(R)
    parts = [covariance_from_responses(estimator, Rt[None, :, a:a + _PIXELS], diffuse=diffuse)[0].numpy()
             for a in range(0, R.shape[1], _PIXELS)]
    return np.concatenate(parts, 1)
