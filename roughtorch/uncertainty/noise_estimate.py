"""The camera noise model estimated from a capture's repeated frames (the photon transfer curve).

Two images of one condition (same pattern or light, polarization and exposure) differ only by their noise:
for stored values ``a`` and ``b`` of a pixel, ``Var(a - b) = 2 Var(x)`` with ``Var(x) = shot * x + read**2``
(capture spec, ``noise``) at the pixel's mean ``x ~ (a + b) / 2``.  The scene, its shading and any fixed
pattern of the sensor cancel in the difference.  The pixels of every repeated pair are binned by their mean
(:data:`BINS` bins of equal count; the darkest and brightest are dropped, as the pixels that noise moved
there carry the variance of another mean), each bin's variance is half the robust variance of its differences
(``(1.4826 MAD)^2``: dead pixels and small motions do not count), and ``shot`` and ``read**2`` are the
weighted least-squares line through the bins (weights ``n / Var^2``: the precision of a variance estimated
from ``n`` values), kept non-negative.

Only linear stored values are used: EXR, PNG and TIFF images; camera RAW is refused (its demosaic
correlates neighbouring pixels, so a difference of demosaiced frames does not carry the sensor's
variance).  Saturated, non-finite and out-of-window pixels are left out (negative values are kept: near
black they are the noise being measured).  Dark frames are not
used: one dark frame per polarization cannot separate the read noise from the sensor's fixed pattern.

numpy only.

Example:
    >>> rng = np.random.default_rng(0)
    >>> x = np.tile(np.geomspace(1e-3, 0.9, 500), (500, 1))  # a ramp, stored values
    >>> var = 2e-4 * x + 3e-3 ** 2  # shot 2e-4, read 3e-3
    >>> a, b = (x + rng.standard_normal(x.shape) * np.sqrt(var) for _ in range(2))
    >>> shot, read, _ = fit_noise_model(*photon_transfer([(a, b, np.ones(x.shape, bool))]))
    >>> abs(shot / 2e-4 - 1) < 0.05, abs(read / 3e-3 - 1) < 0.05
    (True, True)
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BINS", "NoiseEstimate", "repeated_pairs", "photon_transfer", "fit_noise_model", "estimate_noise_model"]

BINS = 32
"""Bins of the photon transfer curve (equal pixel counts, by the pixels' mean value)."""

_MAD_TO_SD = 1.4826  # sd of a normal distribution over its median absolute deviation
_MIN_PIXELS = 1000  # fewer valid pixels in all pairs: no estimate


@dataclass(frozen=True)
class NoiseEstimate:
    """A noise model estimated from repeated frames, and what it rests on.

    Attributes:
        shot, read: the model (capture spec ``noise``: ``Var(x) = shot * x + read**2``, stored units).
        pairs: the ``(file, file)`` pairs used (as in capture.json); pixels: their valid pixels (per pair and
            channel, summed).
        curve: the photon transfer curve ``(mean, variance, count)`` per bin.
        rms_relative_residual: root mean square of ``(binned - model) / model`` over the bins (a model
            that fits the sensor gives about ``sqrt(2 / n)`` per bin).

    Example:
        >>> e = NoiseEstimate(shot=2e-4, read=3e-3, pairs=(("a.exr", "b.exr"),), pixels=5000,
        ...                   curve=((0.1, 2.9e-5, 2500), (0.5, 1.09e-4, 2500)), rms_relative_residual=0.01)
        >>> d = e.to_dict(); d["shot"], d["bins"], d["curve"][0]["pixels"]
        (0.0002, 2, 2500)
    """

    shot: float
    read: float
    pairs: tuple[tuple[str, str], ...]
    pixels: int
    curve: tuple[tuple[float, float, int], ...] = field(repr=False)
    rms_relative_residual: float

    def to_dict(self) -> dict:
        """The report's ``uncertainty.noise_estimate`` section."""
        return {"shot": self.shot, "read": self.read, "pairs": [list(p) for p in self.pairs], "pixels": self.pixels,
                "bins": len(self.curve), "rms_relative_residual": self.rms_relative_residual,
                "curve": [{"mean": m, "variance": v, "pixels": n} for m, v, n in self.curve]}


def repeated_pairs(capture) -> list[tuple]:
    """Pairs of ``capture.images`` entries of one condition: same pattern (or light), polarization and
    exposure, in manifest order (entries ``0-1``, ``2-3``, ... of each group).

    Example:
        >>> from types import SimpleNamespace as E
        >>> imgs = [E(pattern="const", light=None, polarization=p, exposure=1.0, file=f)
        ...         for p, f in (("cross", "a"), ("cross", "b"), ("parallel", "c"), ("cross", "d"))]
        >>> [(a.file, b.file) for a, b in repeated_pairs(E(images=imgs))]
        [('a', 'b')]
    """
    groups: dict = {}
    for e in capture.images:
        key = (str(getattr(e, "pattern", None)), str(getattr(e, "light", None)), str(e.polarization), float(e.exposure))
        groups.setdefault(key, []).append(e)
    return [(g[i], g[i + 1]) for g in groups.values() for i in range(0, len(g) - 1, 2)]


def photon_transfer(pairs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], bins: int = BINS
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The binned photon transfer curve of repeated frames.

    Args:
        pairs: ``(a, b, valid)``: two frames of one condition as stored values (any equal shapes) and a
            bool mask of the pixels to use (broadcast to them).
        bins: bins of equal pixel counts by the mean ``(a + b) / 2``.
    Returns:
        ``mean``, ``variance`` (of one frame: half the robust variance of ``a - b``) and ``count`` per bin,
        float64 / int64 ``(bins - 2,)`` (the extreme bins dropped; fewer bins where pixels are few).

    Example:
        >>> rng = np.random.default_rng(1)
        >>> x = np.full((200, 200), 0.25)  # a flat field: one mean, variance 1e-4 * 0.25 + 0
        >>> a, b = (x + rng.standard_normal(x.shape) * 5e-3 for _ in range(2))
        >>> mean, var, n = photon_transfer([(a, b, np.ones(x.shape, bool))])
        >>> len(n), int(n.sum()), abs(float(np.median(var)) / 2.5e-5 - 1) < 0.1
        (30, 37500, True)
    """
    means, diffs = [], []
    for a, b, valid in pairs:
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        ok = np.broadcast_to(np.asarray(valid, bool), a.shape) & np.isfinite(a) & np.isfinite(b)
        means.append(((a + b) * 0.5)[ok])
        diffs.append((a - b)[ok])
    m, d = np.concatenate(means or [np.zeros(0)]), np.concatenate(diffs or [np.zeros(0)])
    bins = max(1, min(int(bins), m.size // 64))
    order = np.argsort(m, kind="stable")
    out = []
    for idx in np.array_split(order, bins):
        if idx.size < 2:
            continue
        dd = d[idx]
        mad = np.median(np.abs(dd - np.median(dd)))
        out.append((float(m[idx].mean()), 0.5 * (_MAD_TO_SD * mad) ** 2, idx.size))
    if len(out) >= 8:  # the darkest and brightest bins hold pixels whose noise moved their mean past the
        out = out[1:-1]  # others' (selection by a noisy mean): their variance belongs to another mean
    if not out:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    mean, var, n = (np.array(c) for c in zip(*out))
    return mean.astype(np.float64), var.astype(np.float64), n.astype(np.int64)


def fit_noise_model(mean: np.ndarray, variance: np.ndarray, count: np.ndarray) -> tuple[float, float, float]:
    """``(shot, read, rms relative residual)``: the weighted least-squares line ``variance = shot * mean +
    read**2`` through the bins (weights ``count / variance^2``), each term kept non-negative (a negative one
    is refitted as 0).

    Example:
        >>> m = np.array([0.1, 0.2, 0.4, 0.8])
        >>> shot, read, res = fit_noise_model(m, 0.01 * m + 0.001, np.full(4, 1000))
        >>> round(shot, 6), round(read ** 2, 6), res < 1e-9
        (0.01, 0.001, True)
    """
    mean, variance, count = (np.asarray(v, np.float64) for v in (mean, variance, count))
    if mean.size < 2:
        raise ValueError(f"photon transfer curve: expected at least 2 bins, got {mean.size}")
    w = count / np.maximum(variance, np.finfo(np.float64).tiny) ** 2
    A = np.stack([mean, np.ones_like(mean)], 1)

    def solve(cols: list[int]) -> np.ndarray:
        coef = np.zeros(2)
        sw = np.sqrt(w)
        coef[cols] = np.linalg.lstsq(A[:, cols] * sw[:, None], variance * sw, rcond=None)[0]
        return coef

    coef = solve([0, 1])
    if coef[1] < 0:
        coef = solve([0])
    if coef[0] < 0:
        coef = solve([1])
    coef = np.maximum(coef, 0.0)
    model = A @ coef
    rel = (variance - model) / np.maximum(model, np.finfo(np.float64).tiny)
    return float(coef[0]), float(np.sqrt(coef[1])), float(np.sqrt(np.mean(rel ** 2)))


def estimate_noise_model(capture, *, max_pairs: int = 4, read=None) -> NoiseEstimate:
    """The noise model of ``capture`` (:class:`~roughtorch.io.capture_types.Capture`) from up to
    ``max_pairs`` of its repeated frames (:func:`repeated_pairs`), as stored in the files.

    Args:
        read: image reader ``read(path) -> Image`` (default :func:`roughtorch.io.read_image`).
    Raises:
        CaptureError: no repeated frames, camera RAW frames, or too few valid pixels (one line naming the
            capture and ``images``).

    Example:
        >>> from roughtorch.examples import load_example_capture
        >>> try:  # the example capture holds one image per condition
        ...     estimate_noise_model(load_example_capture())
        ... except ValueError as e:
        ...     print(str(e).split("images: ", 1)[-1][:56])
        the noise model cannot be estimated: no two images share
    """
    from ..errors import CaptureError
    from ..io.images import read_image

    read = read_image if read is None else read
    pairs = repeated_pairs(capture)[:max(1, int(max_pairs))]
    where = str(getattr(capture, "path", "capture.json"))
    if not pairs:
        raise CaptureError("the noise model cannot be estimated: no two images share a pattern, polarization "
                           "and exposure (repeated frames)", file=where, field="images")
    data = []
    for ea, eb in pairs:
        ia, ib = read(ea.file), read(eb.file)
        if "raw" in (ia.dtype_on_disk, ib.dtype_on_disk):
            raise CaptureError("the noise model cannot be estimated from camera RAW frames (the demosaic correlates "
                               "neighbouring pixels); give noise in capture.json", file=where, field="images")
        ok = ia.valid & ib.valid & ia.finite & ib.finite
        for im in (ia, ib):  # negative values stay: they are noise near black, not bad data, here
            if im.saturation is not None:
                ok &= ~im.saturation
        data.append((ia.data, ib.data, ok[None]))
    mean, var, n = photon_transfer(data)
    if int(n.sum()) < _MIN_PIXELS or mean.size < 2:
        raise CaptureError(f"the noise model cannot be estimated: {int(n.sum())} valid pixels in the repeated frames "
                           f"(at least {_MIN_PIXELS} are needed)", file=where, field="images")
    shot, rd, res = fit_noise_model(mean, var, n)
    name = (lambda e: str(getattr(e, "rel", e.file)))  # as written in capture.json
    return NoiseEstimate(shot=shot, read=rd, pairs=tuple((name(a), name(b)) for a, b in pairs),
                         pixels=int(n.sum()), curve=tuple(zip(mean.tolist(), var.tolist(), n.tolist())),
                         rms_relative_residual=res)
