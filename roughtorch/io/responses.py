"""Decode and normalise a capture's images into per-condition specular and diffuse responses.

Steps, per image (capture spec, ``images[]``):

1. decode with :func:`roughtorch.io.images.read_image` (EXR as stored, 16-bit PNG/TIFF value / 65535,
   RAW via its black/white levels); the size must match the camera block and every image must have the
   same channels;
2. **invalid input**: NaN/Inf values, EXR pixels outside the data window and negative values of
   non-RAW images (RAW keeps its below-black noise, which is unbiased) are invalid;
3. **exposure normalisation** ``x = value / exposure``, then **dark-frame subtraction** ``x -= dark``
   (one dark frame, or one per polarization; the dark is given in exposure-normalised units);
4. **HDR merge** of the exposures of one (condition, polarization) group with saturation-aware weights::

       merged = sum_k w_k x_k / sum_k w_k,   w_k = exposure_k  if the pixel is neither saturated nor invalid
                                                           in image k, else 0

   so a saturated pixel of a longer exposure is dropped, not averaged; exposure weights favour the
   longer (less noisy) exposures.  A pixel saturated in every exposure, or invalid in all of them, is
   invalid;
5. **polarization** (:mod:`roughtorch.separation`): a cross/parallel pair gives ``S = parallel - cross``,
   ``D = 2 cross``; a series of >= 3 polarizer angles is fitted per pixel by least squares to
   ``a + b cos 2(theta - phi)`` (``series="lstsq"``) or separated by the paper's max/min
   (``series="max_min"``); ``none`` gives ``S`` = the image and no diffuse;
6. **OLAT** captures: every (light, polarization) image is streamed into the synthesized pattern responses
   ``I_p += E_p(l_i) * image_i`` (spec ``images[].light``), so memory holds the P responses, not the N
   images.

Invalid pixels come out as NaN in the responses, which the estimator masks with
:attr:`~roughtorch.estimator.Reason.INVALID_INPUT`.  Arrays are numpy float32 ``(P, C, H, W)``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import CaptureError, validate_choice
from .capture import Capture, Condition, ImageEntry
from .common import Image, output_lock
from .images import read_image
from .mask import read_mask
from .memory import release, zeros
from .prefetch import ImagePrefetcher, capture_plan, claim

if TYPE_CHECKING:
    from ..patterns import PatternSet

__all__ = ["Responses", "load_responses", "merged_groups", "synthesis_weights", "SERIES_METHODS"]

SERIES_METHODS = ("lstsq", "max_min")
OVERFLOW_COUNT = "a value beyond float32's range once divided by its exposure"
"""``Responses.counts`` key: pixels of merged groups that overflowed when divided by their exposure (masked)."""
_ROWS = 256  # row chunk for per-pixel separation (bounded temporaries)


@dataclass
class Responses:
    """Per-condition responses of a capture, ready for the estimator.

    Attributes:
        specular: float32 ``(P, C, H, W)``; NaN at invalid pixels.
        diffuse: float32 ``(P, C, H, W)`` or None (unpolarized capture).
        patterns: the pattern set of the ``P`` axis.
        channels: channel names of ``C`` (``("R", "G", "B")`` or ``("Y",)``).
        mask: bool ``(H, W)`` object mask, or None when the capture has no mask.
        invalid: bool ``(H, W)``, invalid input somewhere (NaN/Inf, negative, saturated in every
            exposure, outside an EXR data window).
        counts: pixel counts per kind of invalid input.
        warnings: decode notes (8-bit files, RAW orientation, ...).
        residual: float32 ``(H, W)`` RMS misfit of the polarizer-series fit (largest over conditions and
            channels), or None without a series.
        series_angle: float32 ``(P, C, H, W)`` the specular polarization angle ``phi`` (radians) of each
            series condition (``lstsq``: the fit's; ``max_min``: the angle of the brightest image; 0 for other
            conditions; OLAT: of each synthesized pattern's series), or None without a series; the uncertainty
            uses it.

    Examples:
        >>> from roughtorch.patterns import PatternSet
        >>> r = Responses(np.zeros((2, 3, 4, 5), np.float32), None, PatternSet.from_specs(["const", "x"]),
        ...               ("R", "G", "B"), None, np.zeros((4, 5), bool))
        >>> r.specular.shape, len(r.patterns), r.diffuse is None, r.counts, r.residual
        ((2, 3, 4, 5), 2, True, {}, None)
    """

    specular: np.ndarray
    diffuse: np.ndarray | None
    patterns: PatternSet
    channels: tuple[str, ...]
    mask: np.ndarray | None
    invalid: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    residual: np.ndarray | None = None
    series_angle: np.ndarray | None = None


class _Reader:
    """Reads images of one capture with the size/channel checks and per-image invalid masks."""

    def __init__(self, capture: Capture, progress: Callable[[int], None] | None,
                 prefetch: ImagePrefetcher | None = None) -> None:
        self.capture = capture
        self.channels: tuple[str, ...] | None = None
        self.progress = progress
        self.prefetch = prefetch
        self.warnings: list[str] = []
        self._darks: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.counts = {"non-finite (NaN/Inf) input": 0, "negative input": 0,
                       "outside the EXR data window": 0, "saturated in every exposure": 0}

    def read(self, path: Path, fld: str, *, channels=None, prefetched: bool = False) -> Image:
        if prefetched and self.prefetch is not None:
            im = self.prefetch.get(path, fld)
        else:
            im = read_image(path, channels=channels, field=fld)
        c = self.capture
        if (im.height, im.width) != (c.height, c.width):
            raise CaptureError(
                f"image is {im.width}x{im.height} pixels, expected {c.width}x{c.height} (camera.width x camera.height)"
                " like every image of the capture", file=str(path), field=fld)
        for w in im.warnings:
            if w not in self.warnings:
                self.warnings.append(w)
        return im

    def bad(self, im: Image) -> np.ndarray:
        """bool ``(H, W)``: the pixels of ``im`` that are not finite, outside its data window or negative
        (counted in :attr:`counts`); :func:`_no_bad_pixels` (shared, read-only) for a clean image."""
        if im.clean() is not None:  # the common case: two reductions instead of the masks below
            return _no_bad_pixels(im.data.shape[1:])
        nonfinite = ~im.finite
        outside = ~im.valid
        neg = np.zeros_like(nonfinite)
        if im.dtype_on_disk != "raw":
            with np.errstate(invalid="ignore"):  # the channels' minimum: one pass per plane, NaN -> not < 0
                np.less(np.minimum.reduce(im.data, axis=0) if im.data.shape[0] > 1 else im.data[0], 0, out=neg)
            neg &= im.finite
        self.counts["non-finite (NaN/Inf) input"] += int(np.count_nonzero(nonfinite))
        self.counts["outside the EXR data window"] += int(np.count_nonzero(outside & im.finite))
        self.counts["negative input"] += int(np.count_nonzero(neg))
        return nonfinite | outside | neg

    def image(self, e: ImageEntry) -> Image:
        im = self.read(e.file, f"{e.field}.file", prefetched=True)
        if self.channels is None:
            self.channels = im.channels
        elif im.channels != self.channels:
            raise CaptureError(
                f"image has channels {','.join(im.channels)}, expected {','.join(self.channels)} like the capture's "
                "first image (every image of a capture needs the same channels)", file=str(e.file), field=f"{e.field}.file")
        if self.progress is not None:
            with output_lock():  # not into a background decode's captured output (roughtorch.io.prefetch)
                self.progress(1)
        return im

    def dark(self, pol) -> tuple[np.ndarray, np.ndarray] | None:
        d = self.capture.dark_for(pol)
        if d is None:
            return None
        fld, path = d
        key = str(path)
        if key not in self._darks:
            im = self.read(path, fld)
            bad = ~im.finite | ~im.valid
            n = int(np.count_nonzero(bad))
            if n:  # they mask every image the frame is subtracted from: said once, with the frame
                k = f"a non-finite or missing value in the dark frame {path.name}"
                self.counts[k] = self.counts.get(k, 0) + n
            data = np.where(bad[None], 0.0, im.data).astype(np.float32)
            if self.channels is not None and im.channels != self.channels:
                if im.channels == ("Y",):
                    data = np.broadcast_to(data, (len(self.channels),) + data.shape[1:])
                else:
                    raise CaptureError(f"dark frame has channels {','.join(im.channels)}, expected "
                                       f"{','.join(self.channels)} (or Y) like the images", file=str(path), field=fld)
            self._darks[key] = (data, bad)
        return self._darks[key]

    def merged(self, entries: list[ImageEntry]) -> tuple[np.ndarray, np.ndarray]:
        """HDR merge of the exposures of one group -> (float32 (C, H, W), invalid (H, W)).

        Works in place on the decoded images (one decoded image plus the accumulators are alive at a
        time).  A single exposure needs no weights: ``x = value / exposure - dark``, invalid where bad or
        saturated (the weighted mean of one sample is the sample).
        """
        if len(entries) == 1:
            e = entries[0]
            im = self.image(e)
            bad = self.bad(im)
            x = im.data if (im.data.flags.writeable and im.data.dtype == np.float32) else im.data.astype(np.float32)
            if e.exposure != 1:
                x *= np.float32(1.0 / e.exposure)
            d = self.dark(e.polarization)
            if d is not None:
                x -= d[0]
                bad = bad | d[1]
            if im.saturation is not None:
                sat_only = im.saturation & ~bad
                self.counts["saturated in every exposure"] += int(np.count_nonzero(sat_only))
                bad = bad | im.saturation
            if bad is not _no_bad_pixels(bad.shape) and bad.any():
                x[:, bad] = 0
            return x, bad
        num = den = None
        all_sat = None
        any_ok = None
        for e in entries:
            im = self.image(e)
            bad = self.bad(im)
            x = im.data if (im.data.flags.writeable and im.data.dtype == np.float32) else im.data.astype(np.float32)
            if bad is not _no_bad_pixels(bad.shape):
                x[:, bad] = 0
            x *= np.float32(1.0 / e.exposure)
            d = self.dark(e.polarization)
            if d is not None:
                x -= d[0]
                bad = bad | d[1]
            sat = im.saturation if im.saturation is not None else np.zeros_like(bad)
            ok = ~bad & ~sat
            w = ok.astype(np.float32)
            w *= np.float32(e.exposure)
            x *= w[None]
            if num is None:
                num, den = x, w
                all_sat, any_ok = sat & ~bad, ok
            else:
                num += x
                den += w
                all_sat &= sat | bad
                any_ok |= ok
                release(x)  # its buffer serves the next decode (io.memory.recycling)
            del im, x
        sat_only = all_sat & ~any_ok
        self.counts["saturated in every exposure"] += int(sat_only.sum())
        invalid = den <= 0
        den[invalid] = 1
        num /= den[None]
        return num, invalid


@lru_cache(maxsize=4)
def _no_bad_pixels(shape: tuple[int, int]) -> np.ndarray:
    """A read-only all-False bool ``(H, W)`` mask, one per shape: the bad pixels of every clean image
    (:meth:`Image.clean <roughtorch.io.common.Image.clean>`).  Callers may test for it by identity and skip
    work on it; it is never written (``np.zeros``: the kernel's shared zero pages until then).

    Example:
        >>> m = _no_bad_pixels((2, 3))
        >>> m is _no_bad_pixels((2, 3)), bool(m.any()), m.flags.writeable
        (True, False, False)
    """
    m = np.zeros(shape, bool)
    m.setflags(write=False)
    return m


def _check_series(series: str) -> None:
    validate_choice(series, SERIES_METHODS, "polarizer series method")


def _separate(cond: Condition, merged: list[np.ndarray], series: str, residual: np.ndarray | None,
              spec_out: np.ndarray, diff_out: np.ndarray | None, angle_out: np.ndarray | None = None) -> None:
    """Write one condition's specular (and diffuse) ``(C, H, W)`` from its merged groups (in order)."""
    if cond.mode == "none":
        spec_out[...] = merged[0]
    elif cond.mode == "pair":
        par, cross = merged
        np.subtract(par, cross, out=spec_out)
        np.multiply(cross, np.float32(2), out=diff_out)
    else:
        s, d, a = _series(merged, cond.angles, series, residual)
        spec_out[...] = s
        diff_out[...] = d
        if angle_out is not None:
            angle_out[...] = a


def _series(merged: list[np.ndarray], angles: list[float], series: str, residual: np.ndarray | None):
    import torch  # the series fit is torch's; a capture of pairs loads with numpy alone

    from ..separation import PolarizerSeriesFit, separate_max_min

    stack = np.stack(merged)  # (K, C, H, W)
    K, C, H, W = stack.shape
    spec = np.empty((C, H, W), np.float32)
    diff = np.empty((C, H, W), np.float32)
    ang = np.empty((C, H, W), np.float32)
    rad = np.deg2rad(np.asarray(angles, np.float32))
    fit = PolarizerSeriesFit(angles) if series == "lstsq" else None
    with torch.no_grad():
        for r0 in range(0, H, _ROWS):
            t = torch.from_numpy(stack[:, :, r0:r0 + _ROWS])[None]  # (1, K, C, h, w)
            if fit is not None:
                out = fit(t)
                s, d = out["specular"][0], out["diffuse"][0]
                ang[:, r0:r0 + _ROWS] = out["angle"][0].numpy()
                if residual is not None:
                    res = torch.nan_to_num(out["residual"][0], nan=0.0).amax(0).numpy()
                    np.maximum(residual[r0:r0 + _ROWS], res, out=residual[r0:r0 + _ROWS])
            else:
                s, d = separate_max_min(t)
                s, d = s[0], d[0]
                ang[:, r0:r0 + _ROWS] = rad[np.argmax(stack[:, :, r0:r0 + _ROWS], axis=0)]
            spec[:, r0:r0 + _ROWS] = s.numpy()
            diff[:, r0:r0 + _ROWS] = d.numpy()
    return spec, diff, ang


class _Tally:
    """What every merged group adds to the whole capture: the invalid pixels and the largest valid value."""

    def __init__(self, shape: tuple[int, int], mask: np.ndarray | None) -> None:
        self.mask = mask
        self.invalid = np.zeros(shape, bool)
        self.peak = -np.inf
        self.overflowed = 0

    def add(self, x: np.ndarray, bad: np.ndarray) -> None:
        """Count one merged group ``x`` ``(C, H, W)`` with its invalid pixels ``bad`` ``(H, W)``.

        A value that left float32's range when divided by its exposure (finite inputs; their bad pixels are
        already 0) makes the group's maximum non-finite: only then are such pixels found, set to 0 and made
        invalid (counted in :attr:`overflowed`), so a clean group costs nothing more than its maximum."""
        if bad is not _no_bad_pixels(bad.shape):
            self.invalid |= bad
        top = self._peak(x, bad)
        if not np.isfinite(top):
            over = ~np.isfinite(x).all(axis=0)
            x[:, over] = 0
            self.overflowed += int(np.count_nonzero(over & ~bad))
            self.invalid |= over
            top = self._peak(x, bad | over)
        self.peak = max(self.peak, top)

    def _peak(self, x: np.ndarray, bad: np.ndarray) -> float:
        """Largest value over valid (object) pixels: one reduction over channels, no gathered copy.

        Without an object mask, a positive maximum over all pixels is the answer: the merged groups hold 0 at
        their invalid pixels, so a positive maximum is a valid pixel's (one pass instead of three)."""
        if self.mask is None:
            top = float(x.max())
            if top > 0:
                return top
        sel = ~bad if self.mask is None else (~bad & self.mask)
        if not sel.any():
            return -np.inf
        top = x.max(axis=0) if x.shape[0] > 1 else x[0]
        return float(np.max(top, where=sel, initial=-np.inf))


def _zeros(P: int, C: int, H: int, W: int, with_diffuse: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Zeroed float32 ``(P, C, H, W)`` specular (and diffuse) responses."""
    s = zeros((P, C, H, W), np.float32)
    d = zeros((P, C, H, W), np.float32) if with_diffuse else None
    return s, d


def _pattern_responses(capture: Capture, patterns: PatternSet, reader: _Reader, tally: _Tally, series: str,
                       residual: np.ndarray | None, has_series: bool
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Pattern captures: each condition's groups merged and separated into its row of the responses; with a
    polarizer series also each condition's specular polarization angle (:attr:`Responses.series_angle`)."""
    P, H, W = len(patterns), capture.height, capture.width
    specular = diffuse = angle = None
    for p, cond in enumerate(capture.conditions):
        merged = []
        for g in cond.groups:
            x, bad = reader.merged(g.entries)
            tally.add(x, bad)
            merged.append(x)
        if specular is None:
            specular, diffuse = _zeros(P, merged[0].shape[0], H, W, cond.mode != "none")
            angle = zeros(specular.shape, np.float32) if has_series else None
        _separate(cond, merged, series, residual, specular[p], None if diffuse is None else diffuse[p],
                  None if angle is None else angle[p])
        for x in merged:  # their buffers serve the next decodes (io.memory.recycling)
            release(x)
        del merged
    return specular, diffuse, angle


def synthesis_weights(capture: Capture, patterns: PatternSet | None = None) -> np.ndarray:
    """OLAT synthesis weights ``W (P, L)`` float64: response ``p = sum_l W[p, l] * image of condition l``
    (:attr:`Capture.conditions` order, one condition per LED; step 6 of the module docstring, what
    :func:`_olat_responses` accumulates).  ``patterns`` defaults to :attr:`Capture.pattern_set`.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> from roughtorch.patterns import LEDEmitter, PatternSet
        >>> lights = LEDEmitter(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), torch.ones(2))
        >>> cap = SimpleNamespace(lights=lights, pattern_set=PatternSet.from_specs(["const", "x"]),
        ...                       conditions=[SimpleNamespace(light=1), SimpleNamespace(light=0)])
        >>> synthesis_weights(cap).tolist()  # rows: const, x = (1 + x) / 2; columns: conditions (LED 1, LED 0)
        [[1.0, 1.0], [1.0, 0.5]]
    """
    drive = capture.lights.drive(capture.pattern_set if patterns is None else patterns).double().numpy()
    return drive[:, [c.light for c in capture.conditions]]


def merged_groups(capture: Capture, conditions: list[Condition] | None = None, group: int | None = None):
    """Yield ``(condition, [merged group (C, H, W) float32, ...])`` for ``conditions`` (default all), each
    group decoded, exposure-normalised, dark-subtracted and HDR-merged as :func:`load_responses` does (steps
    1-4; invalid pixels 0); ``group``: only each condition's group of that index (e.g. one polarizer angle),
    so the list has one entry.  For a second pass over the images (the OLAT uncertainty:
    :func:`roughtorch.uncertainty.olat.olat_covariance`).

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cond, groups = next(merged_groups(load_capture(example_capture())))
        >>> cond.mode, [g.shape for g in groups]  # a cross/parallel pair of a 2x2 RGB capture
        ('pair', [(3, 2, 2), (3, 2, 2)])
    """
    reader = _Reader(capture, None)
    for cond in capture.conditions if conditions is None else conditions:
        groups = cond.groups if group is None else [cond.groups[group]]
        yield cond, [reader.merged(g.entries)[0] for g in groups]


def _olat_responses(capture: Capture, patterns: PatternSet, reader: _Reader, tally: _Tally, series: str,
                    residual: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """OLAT captures: every LED's merged groups streamed into the synthesized ``patterns`` (module docstring,
    step 6), then separated once per pattern; ``(specular, diffuse, series angle or None)``."""
    P = len(patterns)
    drive = capture.lights.drive(patterns).float().numpy()  # (P, N)
    acc: dict[str, np.ndarray] = {}
    for cond in capture.conditions:
        for g in cond.groups:
            x, bad = reader.merged(g.entries)
            tally.add(x, bad)
            if g.key not in acc:
                acc[g.key] = zeros((P,) + x.shape, np.float32)
            a = acc[g.key]
            for q in range(P):  # a += drive[:, i] x, one pattern at a time (no (P, C, H, W) temporary)
                a[q] += drive[q, cond.light] * x
            release(x)
            del x
    cond0 = capture.conditions[0]  # every LED has the same polarizations (manifest check)
    keys = [g.key for g in cond0.groups]
    if cond0.mode == "none":
        return acc[keys[0]], None, None
    if cond0.mode == "pair":  # separate in place: no second copy of the responses
        specular, diffuse = acc[keys[0]], acc[keys[1]]
        specular -= diffuse
        diffuse *= np.float32(2)
        return specular, diffuse, None
    specular, diffuse = _zeros(P, next(iter(acc.values())).shape[1], capture.height, capture.width, True)
    angle = np.empty_like(specular)
    for p in range(P):
        _separate(cond0, [acc[k][p] for k in keys], series, residual, specular[p], diffuse[p], angle[p])
    return specular, diffuse, angle


def load_responses(capture: Capture, *, series: str = "lstsq",
                   progress: Callable[[int], None] | None = None, prefetch: bool = True) -> Responses:
    """Decode every image of ``capture`` and build the responses (module docstring).

    Args:
        capture: a validated :class:`~roughtorch.io.capture.Capture`.
        series: polarizer-series separation, ``"lstsq"`` (sinusoid fit) or ``"max_min"`` (paper).
        progress: called with 1 after each decoded image.
        prefetch: decode the next images in a background thread while this one is merged and separated
            (:mod:`roughtorch.io.prefetch`; the one :func:`roughtorch.io.prefetch.start` began for this
            capture, if any); False decodes each image when it is needed.  Same responses either way.

    Raises:
        CaptureError / ImageReadError: unreadable, truncated, corrupt or wrongly sized images, empty mask,
        all-dark capture.

    Examples:
        >>> import json, tempfile
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.io.exr import write_exr
        >>> folder = Path(tempfile.mkdtemp())
        >>> write_exr(folder / "c.exr", np.full((1, 2, 3), 0.2, np.float32), ("Y",))
        >>> write_exr(folder / "p.exr", np.full((1, 2, 3), 0.5, np.float32), ("Y",))
        >>> m = {"format": "roughtorch.capture/1", "setup": "led_sphere",
        ...      "camera": {"model": "orthographic", "width": 3, "height": 2, "view": [0, 0, 1], "up": [0, 1, 0]},
        ...      "images": [{"file": "c.exr", "pattern": "const", "polarization": "cross"},
        ...                 {"file": "p.exr", "pattern": "const", "polarization": "parallel"}]}
        >>> _ = (folder / "capture.json").write_text(json.dumps(m))
        >>> r = load_responses(load_capture(folder))  # specular = parallel - cross, diffuse = 2 cross
        >>> r.specular.shape, r.channels, round(float(r.specular.mean()), 6), round(float(r.diffuse.mean()), 6)
        ((1, 1, 2, 3), ('Y',), 0.3, 0.4)
    """
    _check_series(series)
    pre = claim(capture) if prefetch else None
    if prefetch and pre is None:
        pre = ImagePrefetcher(capture_plan(capture))
    try:
        return _load(capture, series, progress, pre)
    finally:
        if pre is not None:
            pre.close()


def _load(capture: Capture, series: str, progress: Callable[[int], None] | None,
          prefetch: ImagePrefetcher | None) -> Responses:
    H, W = capture.height, capture.width
    reader = _Reader(capture, progress, prefetch)
    mask = read_mask(capture)
    has_series = any(c.mode == "series" for c in capture.conditions)
    residual = np.zeros((H, W), np.float32) if has_series and series == "lstsq" else None
    tally = _Tally((H, W), mask)
    patterns = capture.pattern_set
    if capture.olat:
        specular, diffuse, angle = _olat_responses(capture, patterns, reader, tally, series, residual)
    else:
        specular, diffuse, angle = _pattern_responses(capture, patterns, reader, tally, series, residual, has_series)
    if tally.overflowed:
        reader.counts[OVERFLOW_COUNT] = tally.overflowed
    if not np.isfinite(tally.peak) or tally.peak <= 0:
        bad = "; ".join(f"{v} pixel(s) with {k}" for k, v in reader.counts.items() if v)
        raise CaptureError(
            "every image is dark (no positive value" + (" among the valid pixels" if bad else "")
            + (" inside the mask" if mask is not None else "") + " after exposure normalisation and dark subtraction"
            + (f"; masked: {bad}" if bad else "") + "): nothing to fit", file=str(capture.path), field="images")
    invalid = tally.invalid
    if invalid.any():
        specular[:, :, invalid] = np.nan
        if diffuse is not None:
            diffuse[:, :, invalid] = np.nan
    return Responses(
        specular=specular, diffuse=diffuse, patterns=patterns, channels=reader.channels or ("Y",),
        mask=mask, invalid=invalid, counts={k: v for k, v in reader.counts.items() if v}, warnings=reader.warnings,
        residual=residual, series_angle=angle,
    )
