"""The composed fit: capture folder -> reflectance maps (``roughtorch fit``), tiled, on CPU or CUDA.

Stages: :func:`roughtorch.io.capture.load_capture` (manifest) -> :func:`roughtorch.io.responses.load_responses`
(decode, exposure, HDR merge, dark frame, mask, polarization, OLAT synthesis) -> :class:`TiledFit` (the
core :class:`~roughtorch.estimator.Estimator` over tiles of ``tile x tile`` pixels, with per-tile view
vectors from the capture's camera) -> :func:`roughtorch.io.outputs.write_outputs`.

Memory: the responses (``P`` conditions, specular + diffuse, float32) and the output maps are the only
full-size arrays; one tile's worth of estimator temporaries is added, so peak memory does not grow with
image size beyond the inputs (``scripts/bench_fit.py`` measures it).

Method selection (:func:`choose_method`): ``auto`` follows the spec's ``setup``: ``led_sphere`` and
``continuous`` -> ``full`` when the pattern set determines all nine unknowns, else ``isotropic`` when it
determines that, else ``limited`` when only that is determined; ``lcd_panel`` and ``reflective_dome`` ->
``limited`` (eq. 9) with the coverage cone of ``coverage_deg`` around the camera axis.  A set that cannot determine the requested method raises
:class:`~roughtorch.errors.PatternSetError`.  ``tangent.exr`` is written for ``full`` only (the other
methods do not estimate a tangent); the diffuse maps only when polarization separates a diffuse part.
"""
from __future__ import annotations

import dataclasses
import math
import platform
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ._checks import resolve_device, validate_choice
from .calib.camera import check_inversion
from .errors import CaptureError, PatternSetError, RoughtorchError
from .estimator import MAP_CHANNELS, REASON_TEXT, Estimator, Reason, map_channel_counts
from .io.capture import LIMITED_SETUPS, Capture, load_capture
from .io.exr import MAP_COMPRESSION, MAP_COMPRESSIONS
from .io.memory import recycling, trim
from .io.outputs import available_cores
from .io.responses import Responses, load_responses
from .io.spill import InMemoryMaps, ReusedMaps, SpilledMaps
from .model_maps import add_model_maps, model_maps_postprocess, refine_model_maps
from .report import ReasonTable, build_report, reason_counts
from .threads import map_in_workers

__all__ = [
    "FitResult",
    "TiledFit",
    "add_model_maps",
    "available_cores",
    "build_estimator",
    "choose_method",
    "diffuse_support",
    "fit",
    "fit_capture",
    "method_support",
    "model_maps_postprocess",
    "output_channels",
    "reason_table",
    "refine_model_maps",
    "report_inputs",
    "resolve_device",
    "set_threads",
]

_KEEP = tuple(MAP_CHANNELS) + ("lobe_axis",)  # maps kept from the estimator (lobe_axis: for the mapping, not written)


def method_support(capture: Capture) -> dict[str, str | None]:
    """For each method ``full``/``isotropic``/``limited``: None if the capture's pattern set determines it,
    else the reason (the :class:`PatternSetError` text).

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> method_support(cap)  # the 9 SH patterns determine every method
        {'full': None, 'isotropic': None, 'limited': None}
    """
    out: dict[str, str | None] = {}
    for m in ("full", "isotropic", "limited"):
        try:
            Estimator(capture.pattern_set, m)
            out[m] = None
        except PatternSetError as e:
            out[m] = " ".join(str(e).split())
    return out


def choose_method(capture: Capture, requested: str = "auto") -> tuple[str, str]:
    """The method to run and why (module docstring).

    Raises:
        PatternSetError: the capture's pattern set cannot determine ``requested`` (or any method that
            ``auto`` allows for the setup); the message names capture.json, the patterns and what is missing.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> choose_method(cap)
        ('full', "setup 'continuous': the pattern set determines all second moments")
        >>> choose_method(cap, "isotropic")[1]
        'requested with --method isotropic'
    """
    where = f"{capture.path}: images[].pattern"
    validate_choice(requested, ("auto", "full", "isotropic", "limited"), "--method")
    support = method_support(capture)
    names = capture.pattern_set.names
    if requested != "auto":
        if support[requested] is not None:
            raise PatternSetError(f"{where}: method {requested!r} cannot be estimated from {names}: {support[requested]}")
        return requested, f"requested with --method {requested}"
    if capture.setup in LIMITED_SETUPS:
        if support["limited"] is not None:
            raise PatternSetError(f"{where}: setup {capture.setup!r} needs the limited-coverage method, which "
                                  f"{names} cannot give: {support['limited']}")
        return "limited", f"setup {capture.setup!r}: limited-coverage estimate (paper eq. 9)"
    if support["full"] is None:
        return "full", f"setup {capture.setup!r}: the pattern set determines all second moments"
    if support["isotropic"] is None:
        return "isotropic", (f"setup {capture.setup!r}: the pattern set determines an isotropic roughness only "
                             f"({support['full']})")
    if support["limited"] is None:
        return "limited", (f"setup {capture.setup!r}: the pattern set determines neither the full second moments nor "
                           "an isotropic roughness, only the limited-coverage estimate (eq. 9, near-flat samples)")
    raise PatternSetError(f"{where}: {names} determine neither the full second moments ({support['full']}), nor an "
                          f"isotropic roughness ({support['isotropic']}), nor the limited-coverage estimate "
                          f"({support['limited']})")


def build_estimator(capture: Capture, method: str) -> nn.Module:
    """The estimator for ``capture`` with ``method``: the core :class:`Estimator`, or under a coverage cone
    (limited setups) a :class:`~roughtorch.cone_fit.ConeEstimator` (cone diffuse fit, truncation correction).

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> type(build_estimator(cap, "full")).__name__  # no coverage cone: the core estimator
        'Estimator'
    """
    cov = capture.coverage()
    if cov is None:
        return Estimator(capture.pattern_set, method)
    from .cone_fit import ConeEstimator

    return ConeEstimator(capture.pattern_set, method, cov[0], cov[1])


def diffuse_support(estimator: nn.Module, has_diffuse: bool) -> str | None:
    """None if the fit writes diffuse maps, else why not (the capture spec: never a map of zeros).

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> est = build_estimator(cap, "full")
        >>> diffuse_support(est, has_diffuse=True), diffuse_support(est, has_diffuse=False)
        (None, 'unpolarized capture: no diffuse part is separated')
    """
    if not has_diffuse:
        return "unpolarized capture: no diffuse part is separated"
    if getattr(estimator, "diffuse_solver", None) is not None:
        return None
    why = getattr(estimator, "diffuse_why", None)
    if why:
        return why
    names = estimator.patterns.names if hasattr(estimator, "patterns") else "the patterns"
    return (f"the patterns {names} do not determine the diffuse moments M0, M1_x, M1_y and M1_z of the "
            "full-sphere Lambertian model (Ma et al. 2007: a constant and three linear gradients)")


def output_channels(method: str, has_diffuse: bool) -> dict[str, tuple[str, ...]]:
    """The spec's maps written for ``method``: tangent only for ``full``, diffuse maps only with a diffuse part.

    Examples:
        >>> list(output_channels("isotropic", has_diffuse=False))
        ['specular_albedo', 'reflection', 'specular_normal', 'roughness', 'mask']
    """
    out = dict(MAP_CHANNELS)
    if method != "full":
        out.pop("tangent")
    if not has_diffuse:
        out.pop("diffuse_albedo")
        out.pop("diffuse_normal")
    return out


def set_threads(threads: int | None) -> int:
    """Use ``threads`` cores (None: :func:`available_cores`) for this process's torch ops, the estimator's
    block workers (:class:`~roughtorch.estimator.Estimator` runs blocks on ``torch.get_num_threads()``
    workers) and OpenEXR's decode/encode pool.  Returns the number set.

    Raises:
        RoughtorchError: ``threads`` is not a positive integer.

    Examples:
        >>> before = torch.get_num_threads()
        >>> set_threads(1), torch.get_num_threads()
        (1, 1)
        >>> _ = set_threads(before)
    """
    from .io.exr import set_exr_threads

    n = available_cores() if threads is None else threads
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise RoughtorchError(f"--threads: expected a positive number of threads, got {threads!r}")
    torch.set_num_threads(n)
    set_exr_threads(n)
    return n




class TiledFit(nn.Module):
    """Run an :class:`Estimator` over ``(tile x tile)`` pixel tiles of full-size numpy responses.

    Args:
        estimator: the core estimator.
        camera: a :class:`roughtorch.calib.camera.Camera` (per-tile view vectors via ``pixel_to_view``).
        tile: tile edge in pixels.
        keep: map keys to keep (default the spec's maps), plus ``reason``.

    ``forward(responses, progress=None)`` returns float32 numpy maps ``(C, H, W)`` and ``reason`` int32
    ``(1, H, W)``.  Tiles without any object pixel (with a capture mask) are not evaluated: their maps
    are 0 and their reason is ``OUTSIDE_MASK``.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> from roughtorch.io.responses import load_responses
        >>> tiled = TiledFit(build_estimator(cap, "full"), cap.camera, tile=1)  # one pixel per tile
        >>> maps = tiled(load_responses(cap))
        >>> maps["roughness"].shape, maps["reason"].dtype, round(float(maps["roughness"][0, 0, 0]), 3)
        ((2, 2, 2), dtype('int32'), 0.251)
    """

    def __init__(self, estimator: Estimator, camera: nn.Module, tile: int = 256, keep=_KEEP) -> None:
        super().__init__()
        if int(tile) < 1:
            raise RoughtorchError(f"tile: expected a positive number of pixels, got {tile}")
        self.estimator = estimator
        self.camera = camera
        self.tile = int(tile)
        self.keep = tuple(keep)

    def tiles(self, H: int, W: int) -> list[tuple[int, int, int, int]]:
        t = self.tile
        return [(r, min(r + t, H), c, min(c + t, W)) for r in range(0, H, t) for c in range(0, W, t)]

    def _channels(self, spec: np.ndarray, diff: np.ndarray | None) -> dict[str, int]:
        n = {**map_channel_counts(spec.shape[1]), "coverage_correction": 1}
        return {k: n.get(k, 3) for k in self.keep + ("reason",)}

    @torch.inference_mode()
    def forward(self, responses: Responses, progress: Callable[[int], None] | None = None,
                store: SpilledMaps | ReusedMaps | None = None,
                errors=None) -> dict[str, np.ndarray] | SpilledMaps | ReusedMaps:
        """Fit every tile, one row band of tiles at a time, into ``store`` (default: maps in memory).

        ``errors``: a :class:`~roughtorch.uncertainty.TileVariances` of the capture: each tile then also
        computes its standard errors in the same chain as its maps
        (:func:`~roughtorch.uncertainty.estimate_with_errors`), into the map ``uncertainty`` (channels
        ``errors.names``; 0 in tiles without object pixels).

        A :class:`~roughtorch.io.spill.SpilledMaps` store receives each finished band as one write per map
        channel, written while the next band is computed: at most two bands of maps are held in memory.  A
        :class:`~roughtorch.io.spill.ReusedMaps` store lays the maps over the responses' own planes: each tile
        copies its responses before it writes its maps over the same pixels, and every pixel of every map is
        written (the responses are gone afterwards).
        """
        spec, diff = responses.specular, responses.diffuse
        P, C, H, W = spec.shape
        dev = next(iter(self.estimator.buffers()), torch.zeros(0)).device
        out = InMemoryMaps(H, W) if store is None else store
        for k, c in self._channels(spec, diff).items():  # a spilled map with its output channels: that EXR file
            out.allocate(k, c, np.int32 if k == "reason" else np.float32, names=MAP_CHANNELS.get(k))
        if errors is not None:
            from .uncertainty import estimate_with_errors

            out.allocate("uncertainty", len(errors.names), np.float32)
        trim()  # the maps took the decoded images' buffers they could use (io.memory.recycling); drop the rest

        def one(tile: tuple[int, int, int, int], band: dict[str, np.ndarray]) -> None:
            r0, r1, c0, c1 = tile
            if responses.mask is not None and not responses.mask[r0:r1, c0:c1].any():
                for a in band.values():  # nothing to fit: maps 0 (a ReusedMaps store is not zeroed beforehand)
                    a[:, :, c0:c1] = 0
                band["reason"][:, :, c0:c1] = int(Reason.OUTSIDE_MASK)
                return
            s = torch.from_numpy(np.ascontiguousarray(spec[:, :, r0:r1, c0:c1]))[None].to(dev)
            d = None if diff is None else torch.from_numpy(np.ascontiguousarray(diff[:, :, r0:r1, c0:c1]))[None].to(dev)
            v = torch.arange(r0, r1, dtype=torch.float64)
            u = torch.arange(c0, c1, dtype=torch.float64)
            uv = torch.stack([u[None, :].expand(r1 - r0, -1), v[:, None].expand(-1, c1 - c0)], -1)
            view = self.camera.pixel_to_view(uv).to(torch.float32).permute(2, 0, 1)[None].to(dev)
            m = None
            if responses.mask is not None:
                m = torch.from_numpy(responses.mask[r0:r1, c0:c1].astype(np.float32))[None, None].to(dev)
            if errors is None:
                maps = self.estimator(s, d, view, m)
            else:  # the standard errors share the tile's solve and statistics
                maps, se = estimate_with_errors(self.estimator, s, d, view, *errors.tensors(*tile, dev), m)
                for i, k in enumerate(errors.names):
                    band["uncertainty"][i, :, c0:c1] = se[k][0, 0].cpu().numpy()
            for k in band:
                if k != "uncertainty":
                    band[k][:, :, c0:c1] = maps[k][0].cpu().numpy()

        # CPU: the tiles of a band on single-threaded workers (roughtorch.threads), one per core; the
        # estimator then runs each tile's blocks in its worker.  Other devices: tiles in order.
        threads = torch.get_num_threads() if dev.type == "cpu" else 1
        tiles = self.tiles(H, W)
        for r0 in range(0, H, self.tile):
            r1 = min(r0 + self.tile, H)
            band = out.band(r0, r1)
            map_in_workers(lambda t: one(t, band), [t for t in tiles if t[0] == r0], threads,
                           done=None if progress is None else (lambda _: progress(1)))
            out.flush()
        return dict(out) if store is None else out


@dataclass
class FitResult:
    """Maps of a fit (float32 ``(C, H, W)`` numpy, plus ``reason`` int32), the method and the report.

    ``maps`` holds the written maps (the keys of ``channels``) plus ``reason`` and, for the full method,
    ``lobe_axis`` (the w-space major axis that :mod:`roughtorch.mapping` inverts; not written).
    ``responses`` are the loaded responses (specular ``(P, C, H, W)``), kept for refinement.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> res = fit_capture(cap)
        >>> type(res).__name__, res.method, res.maps["mask"].shape, res.responses.specular.shape
        ('FitResult', 'full', (1, 2, 2), (9, 3, 2, 2))
    """

    maps: dict[str, np.ndarray]
    channels: dict[str, tuple[str, ...]]
    method: str
    report: dict
    capture: Capture = field(repr=False)
    responses: Responses | None = field(default=None, repr=False)


def _progress(quiet: bool, total: int, desc: str):
    from tqdm import tqdm

    disable = quiet or not sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit="img" if desc == "loading" else "tile", disable=disable,
                leave=False, file=sys.stderr)


def _versions() -> dict:
    import numpy

    from . import __version__

    return {"roughtorch": __version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "python": platform.python_version()}


def fit_capture(
    capture: Capture | str | Path,
    *,
    method: str = "auto",
    device: str | torch.device = "cpu",
    tile: int = 256,
    series: str = "lstsq",
    quiet: bool = True,
    spill: str | Path | None = None,
    compile: bool = False,
    estimate_noise: bool = False,
    reuse_responses: bool = False,
) -> FitResult:
    """Fit a capture (no output files written): manifest -> responses -> tiled estimator -> maps + report.

    Args:
        capture: a :class:`Capture` or the capture folder / capture.json path.
        method: ``auto``, ``full``, ``isotropic`` or ``limited`` (:func:`choose_method`).
        device: ``cpu`` or ``cuda``.
        tile: tile edge in pixels (bounded memory).
        series: polarizer series separation, ``lstsq`` (sinusoid fit) or ``max_min`` (paper).
        quiet: no progress bars (they are also off when stderr is not a terminal).
        spill: an existing folder: keep the full-size maps there (:class:`~roughtorch.io.spill.SpilledMaps`,
            written band by band) instead of in memory; ``result.maps[key]`` then reads a copy back.  A
            spilled fit keeps the spec's maps only (not ``lobe_axis``, which only the mapping reads), and
            releases the decoded images before its report (``result.responses`` is None).
        compile: on the CPU, run the estimator's pixel blocks through ``torch.compile``
            (:meth:`~roughtorch.estimator.Estimator.compile_blocks`; estimators without it run eagerly).
        estimate_noise: estimate the camera noise model from the capture's repeated frames
            (:func:`roughtorch.uncertainty.noise_estimate.estimate_noise_model`) and, where ``capture.json``
            gives none, use it for ``uncertainty.exr``; the report's ``uncertainty`` section gives the estimate
            (beside a given model, as a check of it) and ``noise_source``.
        reuse_responses: where nothing reads the decoded responses after the tiles (no ``uncertainty.exr``
            to compute, no ``spill``), lay the maps over their memory (:class:`~roughtorch.io.spill.ReusedMaps`)
            instead of fresh memory: the fit then holds its inputs and nothing of the maps' size
            (``result.responses`` is None, ``lobe_axis`` is not kept and a luminance capture's albedo maps
            are read-only R, G, B broadcasts).  What :func:`fit` does when it has no ``postprocess``.

    Raises:
        RoughtorchError (CaptureError, ImageReadError, PatternSetError): bad input, one line naming file and field.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> res = fit_capture(cap.root)  # the folder (or capture.json, or a Capture)
        >>> res.method, res.report["valid_fraction"], [round(float(s), 3) for s in res.maps["roughness"][:, 0, 0]]
        ('full', 1.0, [0.251, 0.251])
    """
    res, finish = _fit_capture(capture, method=method, device=device, tile=tile, series=series, quiet=quiet,
                               spill=spill, compile=compile, estimate_noise=estimate_noise,
                               reuse_responses=reuse_responses)
    finish()
    return res


# long: the fit's stages in order (load, estimate tile by tile, uncertainty, report) and their timers
def _fit_capture(capture, *, method, device, tile, series, quiet, spill, compile, estimate_noise,
                 reuse_responses) -> tuple[FitResult, Callable[[], dict]]:
    """:func:`fit_capture` (its arguments, all given) without its report: ``(result, finish)``, where
    ``finish()`` builds the report into ``result.report`` (and returns it).  :func:`fit` calls it while the
    maps are being written: the report's statistics and the encoders then share the cores.  The report reads
    the maps and what it needs of the responses (mask, counts, channels), so ``finish`` holds no decoded
    images where the result holds none."""
    t0 = time.perf_counter()
    cap = capture if isinstance(capture, Capture) else load_capture(capture)
    noise_estimate = noise_source = None
    if estimate_noise:  # before any other work: a capture without repeated frames fails here, in one line
        from .io.capture_types import Noise
        from .uncertainty.noise_estimate import estimate_noise_model

        noise_estimate = estimate_noise_model(cap)
        noise_source = "capture.json"  # a given model is used; the estimate is reported beside it
        if cap.noise is None and not any(e.noise is not None for e in cap.images):
            cap = dataclasses.replace(cap, noise=Noise(shot=noise_estimate.shot, read=noise_estimate.read))
            noise_source = "estimated from repeated frames"
    dev = resolve_device(device)
    chosen, why = choose_method(cap, method)
    if cap.reference is not None and not cap.has_diffuse:
        raise CaptureError("the albedo reference patch needs a diffuse albedo, which an unpolarized capture does "
                           "not separate", file=str(cap.path), field="reference")
    estimator = build_estimator(cap, chosen).to(dev)
    compiling = compile and dev.type == "cpu" and hasattr(estimator, "compile_blocks")
    if compiling:
        estimator.compile_blocks()
    if cap.reference is not None and diffuse_support(estimator, True) is not None:
        raise CaptureError(f"the albedo reference patch needs a diffuse albedo, which this capture does not "
                           f"determine: {diffuse_support(estimator, True)}", file=str(cap.path), field="reference")
    t1 = time.perf_counter()
    with recycling():  # the decoded images' buffers serve the next decodes, then the maps (io.memory)
        with _progress(quiet, len(cap.images) + (1 if cap.mask else 0), "loading") as bar:
            resp = load_responses(cap, series=series, progress=bar.update)
        # a lens model that does not cover the object's pixels would give them wrong view vectors
        check_inversion(cap.camera, resp.mask, file=str(cap.path))
        t2 = time.perf_counter()
        no_diffuse = diffuse_support(estimator, resp.diffuse is not None)
        correcting = getattr(estimator, "correction", None) is not None
        from .uncertainty import TileVariances, uncertainty_support

        reuse = reuse_responses and spill is None and uncertainty_support(cap) is not None
        # the standard errors in the maps' own tiles where they can (independent responses, a plain estimator)
        tile_errors = TileVariances(cap, resp, estimator, series) if TileVariances.supports(cap, estimator) else None
        keep = _KEEP if spill is None and not reuse else tuple(MAP_CHANNELS)  # no postprocess reads lobe_axis
        runner = TiledFit(estimator, cap.camera, tile=tile,
                          keep=keep + (("coverage_correction",) if correcting else ()))
        if spill is not None:
            store = SpilledMaps(spill, cap.height, cap.width)
        elif reuse:  # the maps over the responses' planes: nothing reads the responses after their tile
            H, W = cap.height, cap.width
            store = ReusedMaps(H, W, [a.reshape(-1, H, W) for a in (resp.specular, resp.diffuse) if a is not None])
        else:
            store = None
        with _progress(quiet, len(runner.tiles(cap.height, cap.width)), "fitting") as bar:
            maps = runner(resp, progress=bar.update, store=store, errors=tile_errors)
        if reuse:
            maps = dict(maps)
    t3 = time.perf_counter()
    unc_names, unc_report = _add_uncertainty(cap, resp, estimator, maps, tile, dev, series, tile_errors)
    t4 = time.perf_counter()
    if chosen != "full":
        if "lobe_axis" in maps:
            del maps["lobe_axis"]  # only the full method measures the lobe's axis
    if resp.specular.shape[1] == 1:  # luminance-only capture: the spec's albedo maps are R, G, B
        for k in ("diffuse_albedo", "specular_albedo"):
            if isinstance(maps, SpilledMaps):  # read back as 3 equal channels; nothing written again
                maps.repeat_channels(k, 3)
            elif reuse:  # read-only broadcasts (fit() writes them; a copy would be fresh memory)
                maps[k] = np.broadcast_to(maps[k], (3,) + maps[k].shape[1:])
            else:  # writable arrays for the caller
                maps[k] = np.repeat(maps[k], 3, axis=0)
    calibration = None
    if cap.reference is not None:  # absolute albedo from the reference patch (roughtorch.calib.albedo)
        from .calib.albedo import apply_albedo_scale, reference_scale

        scale, calibration = reference_scale(maps["diffuse_albedo"], maps["mask"][0] > 0.5, cap.reference.region,
                                             cap.reference.albedo, file=str(cap.path))
        apply_albedo_scale(maps, scale)
    channels = output_channels(chosen, no_diffuse is None)
    corrected_map = maps.pop("coverage_correction", None)
    if unc_names:
        channels["uncertainty"] = unc_names
    timings = {"validate_s": t1 - t0, "load_s": t2 - t1, "fit_s": t3 - t2, "uncertainty_s": t4 - t3}
    res = FitResult(maps=maps, channels=channels, method=chosen, report={}, capture=cap,
                    responses=None if spill is not None or reuse else resp)
    resp = _without_images(resp)  # what the report reads: the caller may release the images before finish()

    def finish() -> dict:
        report = _report(cap, resp, res.maps, chosen, why, channels, series, dev, tile, timings)
        report["albedo_calibration"] = calibration
        report["diffuse"] = _diffuse_report(estimator, no_diffuse)
        if no_diffuse is not None and resp.diffuse is not None:
            report["warnings"].append(f"diffuse_albedo.exr and diffuse_normal.exr not written: {no_diffuse}")
        if cap.coverage() is not None:
            report["coverage_correction"] = _coverage_report(estimator, corrected_map, resp, res.maps)
        report["uncertainty"] = unc_report
        if noise_estimate is not None:
            unc_report["noise_source"] = noise_source
            unc_report["noise_estimate"] = noise_estimate.to_dict()
        if not unc_names:
            report["warnings"].append(unc_report["why"])
        eager = _eager_blocks(estimator, min(tile, cap.height), min(tile, cap.width)) if compiling else None
        if eager is not None:
            report["warnings"].append(eager)
        res.report = report
        return report

    return res, finish


def _eager_blocks(estimator: nn.Module, height: int, width: int) -> str | None:
    """Why ``compile`` left the estimator's blocks eager, or None: its largest tile (``height x width``
    pixels: the tile size, or the image where it is smaller) is shorter than one compiled block.

    Example:
        >>> from roughtorch.patterns import SH_9
        >>> print(_eager_blocks(Estimator(SH_9), 256, 256))
        --compile: tiles of 256x256 pixels are smaller than the estimator's compiled blocks of 131072 pixels, so its blocks ran eagerly (tiles of 363x363 or more are compiled)
        >>> _eager_blocks(Estimator(SH_9), 512, 512) is None
        True
    """
    core = getattr(estimator, "core", estimator)  # ConeEstimator: the cone solve's own blocks are smaller
    n = int(getattr(core, "block_pixels", 0) or 0)
    if n <= 0 or height * width >= n:
        return None
    side = math.isqrt(n - 1) + 1
    return (f"--compile: tiles of {height}x{width} pixels are smaller than the estimator's compiled blocks of "
            f"{n} pixels, so its blocks ran eagerly (tiles of {side}x{side} or more are compiled)")


def _without_images(resp: Responses) -> Responses:
    """``resp`` with its images as ``(P, C, 0, 0)`` arrays: what the report reads of the responses (mask,
    counts, channels, whether diffuse) without holding the decoded images (a spilled fit's are released
    before its report, a reused fit's maps overwrote them)."""
    P, C = resp.specular.shape[:2]
    none = np.empty((P, C, 0, 0), np.float32)
    return dataclasses.replace(resp, specular=none, diffuse=None if resp.diffuse is None else none,
                               series_angle=None)


def _diffuse_report(estimator: nn.Module, no_diffuse: str | None) -> dict:
    """The report's ``diffuse`` section: written or not (and why), and the model used."""
    cone = hasattr(estimator, "diffuse_determined")
    model = ("Lambertian response model under the coverage cone (roughtorch.cone_diffuse)" if cone
             else "full-sphere Lambertian moments (Ma et al. 2007)")
    return {"written": no_diffuse is None, "why_not": no_diffuse, "model": model}


def _coverage_report(estimator: nn.Module, corrected: np.ndarray | None, resp: Responses, maps) -> dict:
    """The report's ``coverage_correction`` section (limited setups with a cone)."""
    corr = getattr(estimator, "correction", None)
    if corr is None or corrected is None:
        why = getattr(estimator, "correction_why", None) or "the method's own coverage rule applies (not limited)"
        return {"applied": False, "why_not": why, "pixels_corrected": 0}
    obj = resp.mask if resp.mask is not None else np.ones(corrected.shape[1:], bool)
    sel = (corrected[0] > 0.5) & obj & (maps["mask"][0] > 0.5)
    outside = int(((maps["reason"][0] & int(Reason.OUTSIDE_COVERAGE)) != 0)[obj].sum())
    return {"applied": True, "pixels_corrected": int(sel.sum()), "pixels_out_of_table_range": outside,
            "table": corr.table_info}


def _add_uncertainty(cap: Capture, resp: Responses, estimator: Estimator, maps: dict, tile: int,
                     dev: torch.device, series: str = "lstsq", tile_errors=None) -> tuple[tuple[str, ...], dict]:
    """``maps["uncertainty"]`` from the capture's noise model (:mod:`roughtorch.uncertainty`), zero where the
    mask is 0; returns its channel names (empty when not computed) and the report section.  With
    ``tile_errors`` (the :class:`~roughtorch.uncertainty.TileVariances` the fit's tiles used) the map is
    already there; else :func:`~roughtorch.uncertainty.uncertainty_maps` computes it now."""
    from .uncertainty import uncertainty_maps, uncertainty_support

    why = uncertainty_support(cap)
    if why is not None:
        return (), {"written": False, "why": why}
    if tile_errors is not None:
        unc, names, notes = maps["uncertainty"], tile_errors.names, tile_errors.notes
    else:
        unc, names, notes = uncertainty_maps(cap, resp, estimator, tile=tile, device=dev, series=series)
    valid = maps["mask"][0] > 0.5
    unc *= valid[None]
    maps["uncertainty"] = unc
    med = {n: (float(np.median(unc[i][valid])) if valid.any() else None) for i, n in enumerate(names)}
    return names, {"written": True, "computed_with_maps": tile_errors is not None,
                   "noise": None if cap.noise is None else cap.noise.to_dict(),
                   "per_image_noise": sum(e.noise is not None for e in cap.images), "channels": list(names),
                   "median_standard_errors": med,
                   "units": {"sigma_u": "roughness", "sigma_v": "roughness", "specular_normal_deg": "degrees",
                             "tangent_deg": "degrees", "specular_albedo": "relative", "diffuse_normal_deg": "degrees",
                             "diffuse_albedo": "relative"},
                   "notes": notes}


PRIMARY_REASON_ORDER: tuple[Reason, ...] = (
    Reason.INVALID_INPUT, Reason.NO_SIGNAL, Reason.NONPOSITIVE_M0, Reason.BELOW_HORIZON, Reason.ILL_CONDITIONED,
    Reason.NEGATIVE_VARIANCE, Reason.UNRESOLVED_VARIANCE, Reason.OUTSIDE_COVERAGE, Reason.NO_DIFFUSE,
    Reason.OUTSIDE_MASK,
)
"""Priority of the reasons when a masked pixel carries several flags: the report counts it once, under the
first flag it has in this order.  Causes come before their consequences: invalid input, then no specular
signal (a pixel without signal also fails every later test: M0, variance, conditioning, diffuse), then the
geometric and variance tests, then coverage, then the diffuse-only flag.  ``OUTSIDE_MASK`` is last and never
counted inside the object.  The ``reason`` map keeps every flag."""


def reason_table() -> ReasonTable:
    """The estimator's reason bits for :func:`roughtorch.report.build_report` (also stored in an exported
    pipeline's ``pipeline.json``).

    Examples:
        >>> t = reason_table()
        >>> t.invalid_input in {text for _, text in t.every}, t.outside_mask in {bit for bit, _ in t.every}
        (True, True)
    """
    return ReasonTable(primary=tuple((int(f), REASON_TEXT[f]) for f in PRIMARY_REASON_ORDER),
                       every=tuple((int(f), REASON_TEXT[f]) for f in Reason),
                       outside_mask=int(Reason.OUTSIDE_MASK), invalid_input=REASON_TEXT[Reason.INVALID_INPUT])


def _reason_counts(reason: np.ndarray, sel: np.ndarray) -> tuple[dict[str, int], dict[str, int]]:
    """Masked pixels of ``sel`` by primary reason (:data:`PRIMARY_REASON_ORDER`; each pixel counted once)
    and by every flag it carries (:func:`roughtorch.report.reason_counts`)."""
    return reason_counts(reason, sel, reason_table())


def report_inputs(cap: Capture, channels: tuple[str, ...], series: str) -> dict:
    """The report's ``inputs`` section for ``cap``.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> inputs = report_inputs(cap, ("R", "G", "B"), "lstsq")
        >>> inputs["setup"], inputs["size"], inputs["images"], inputs["patterns"][:2]
        ('continuous', [2, 2], 18, ['sh:0,0', 'sh:1,-1'])
    """
    return {
        "capture": str(cap.path),
        "setup": cap.setup,
        "camera": cap.manifest.get("camera"),
        "size": [cap.width, cap.height],
        "channels": list(channels),
        "images": len(cap.images),
        "conditions": [{"name": c.name, "polarization": c.mode, "images": [e.rel for e in c.entries]}
                       for c in cap.conditions],
        "patterns": cap.pattern_set.names,
        "olat": cap.olat,
        "lights": None if cap.lights is None else {"file": str(cap.lights_file), "count": len(cap.lights)},
        "coverage_deg": cap.coverage_deg,
        "mask": None if cap.mask is None else str(cap.mask),
        "dark": None if cap.dark is None else (str(cap.dark) if isinstance(cap.dark, Path)
                                              else {k: str(v) for k, v in cap.dark.items()}),
        "polarizer_series": series if any(c.mode == "series" for c in cap.conditions) else None,
    }


def _report(cap: Capture, resp: Responses, maps, method, why, channels, series, dev, tile, timings) -> dict:
    obj = resp.mask if resp.mask is not None else np.ones((cap.height, cap.width), bool)
    # statistics on the threads, chunk by chunk (roughtorch.report.STATS_CHUNK): a spilled (large) fit's maps
    # come back from disk one at a time and the chunks add a few MB, so the peak stays the fit's
    threads = torch.get_num_threads()
    return build_report(
        inputs=report_inputs(cap, resp.channels, series),
        maps=_readable(maps), channels=channels, object_mask=obj,
        method=method, why=why, reasons=reason_table(), warnings=list(cap.warnings) + list(resp.warnings),
        input_counts=resp.counts, luminance_only=resp.specular.shape[1] == 1, has_diffuse=resp.diffuse is not None,
        discrete_leds=cap.lights is not None and not cap.olat, timings=timings, device=str(dev), tile=tile,
        versions=_versions(), extra=cap.extra, threads=threads)


def _readable(maps):
    """``maps`` for readers that only look (the report, the encoder): a spilled store's read-only memory maps
    (:meth:`~roughtorch.io.spill.SpilledMaps.views`), the maps themselves otherwise."""
    return maps.views() if isinstance(maps, SpilledMaps) else maps


# long: output folder checks, the maps' memory (reused, spilled or fresh), fit and write; docstring example
def fit(
    capture_dir: str | Path,
    out: str | Path,
    *,
    method: str = "auto",
    device: str | torch.device = "cpu",
    quiet: bool = True,
    overwrite: bool = False,
    tile: int = 256,
    series: str = "lstsq",
    previews: bool = True,
    postprocess: Callable[[FitResult], None] | None = None,
    spill: bool | str = "auto",
    compile: bool = False,
    compression: str = MAP_COMPRESSION,
    estimate_noise: bool = False,
) -> FitResult:
    """``roughtorch fit``: fit a capture folder and write the spec's outputs into ``out`` atomically.

    ``estimate_noise``: as for :func:`fit_capture` (the noise model from repeated frames).

    ``compression`` is the maps' lossless EXR compression (:data:`~roughtorch.io.exr.MAP_COMPRESSIONS`):
    default :data:`~roughtorch.io.exr.MAP_COMPRESSION` (``auto``: ``rle`` for a map with runs of equal pixels,
    ``none`` for the others, :func:`~roughtorch.io.exr.map_compression`), ``zip``/``piz``/``zstd`` for smaller
    files.

    The output folder is checked first (it must be new or empty unless ``overwrite``), so bad input fails
    before any work; nothing that looks complete is left behind on failure.  ``postprocess(result)`` may add
    maps (with their channel names in ``result.channels``) and report sections before anything is written.

    Memory: without ``postprocess`` the decoded responses are released before the maps are encoded.  When
    there is no ``uncertainty.exr`` to compute either, nothing reads the responses after their tiles, so the
    maps are laid over the responses' memory (:class:`~roughtorch.io.spill.ReusedMaps`; not with
    ``spill=True``): the fit holds its inputs and no full-size memory of its own.  Otherwise, with ``spill``
    (``"auto"``: captures of :data:`SPILL_PIXELS` pixels or more; ``True``; ``False``) the full-size maps
    wait in raw files beside ``out`` (:class:`~roughtorch.io.spill.SpilledMaps`, removed afterwards) instead
    of in memory, so the fit holds its inputs plus two bands of maps, then one map being encoded at a time
    per encoder thread.  ``postprocess`` edits maps in place, so it keeps them in memory.  The written files
    are the same either way.

    Examples:
        >>> from roughtorch.examples import load_example_capture
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> import os, tempfile
        >>> out = os.path.join(tempfile.mkdtemp(), "maps")
        >>> res = fit(cap.root, out)
        >>> sorted(f for f in os.listdir(out) if f.endswith(".exr"))[:4]
        ['diffuse_albedo.exr', 'diffuse_normal.exr', 'mask.exr', 'reflection.exr']
        >>> os.path.isfile(os.path.join(out, "report.json"))
        True
    """
    import contextlib
    import tempfile

    from .io.outputs import check_output_dir, write_outputs

    check_output_dir(out, overwrite)
    src = Path(capture_dir).resolve()
    src = src.parent if src.is_file() else src
    dst = Path(out).resolve()
    if dst == src or dst in src.parents:
        raise CaptureError(f"the output folder would replace the capture folder {src}: choose another --out",
                           file=str(out), field="--out")
    validate_choice(spill, (True, False, "auto"), "spill")
    validate_choice(compression, MAP_COMPRESSIONS, "--compression")
    cap = load_capture(capture_dir)
    from .uncertainty import uncertainty_support

    # without uncertainty.exr to compute, nothing reads the responses after their tiles: the maps take their
    # memory (ReusedMaps), in place of fresh memory or a spill to disk
    reuse = postprocess is None and spill is not True and not estimate_noise and uncertainty_support(cap) is not None
    use_spill = postprocess is None and not reuse and (
        spill is True or (spill == "auto" and cap.height * cap.width >= SPILL_PIXELS))
    with tempfile.TemporaryDirectory(prefix=".roughtorch-maps-", dir=_spill_parent(dst)) if use_spill \
            else contextlib.nullcontext() as folder:
        res, finish = _fit_capture(cap, method=method, device=device, tile=tile, series=series, quiet=quiet,
                                   spill=folder, compile=compile, estimate_noise=estimate_noise,
                                   reuse_responses=reuse)
        if postprocess is not None:  # it may add maps and report sections: the report first
            finish()
            postprocess(res)
        else:
            res.responses = None  # nothing reads them any more: release the decoded inputs before encoding
        t = time.perf_counter()
        # without a postprocess the report is built while the maps are written (its statistics beside the encoders)
        write_outputs(out, _readable(res.maps), res.channels, res.report if postprocess is not None else finish,
                      overwrite=overwrite,
                      with_previews=previews,
                      right_up=tuple(a.numpy() for a in res.capture.camera.image_axes()), compression=compression)
        res.report["timings"]["write_s"] = round(time.perf_counter() - t, 4)
        if use_spill:  # the spill folder goes away: the result reads the written maps back on access
            res.maps = WrittenMaps(out, res.channels)
    return res


class WrittenMaps(Mapping):
    """The maps a :func:`fit` wrote into ``out``, read back from their EXR files on access (float32
    ``(C, H, W)``, keyed by stem as ``channels``); what a spilled fit returns as ``FitResult.maps``.

    Examples:
        >>> import tempfile
        >>> from roughtorch.io.exr import write_exr
        >>> out = Path(tempfile.mkdtemp())
        >>> write_exr(out / "mask.exr", np.ones((1, 2, 3), np.float32), ("Y",))
        >>> maps = WrittenMaps(out, {"mask": ("Y",)})
        >>> list(maps), maps["mask"].shape, float(maps["mask"].sum())
        (['mask'], (1, 2, 3), 6.0)
    """

    def __init__(self, out: str | Path, channels: Mapping[str, tuple[str, ...]]) -> None:
        self.out, self.channels = Path(out), dict(channels)

    def __getitem__(self, key: str) -> np.ndarray:
        from .io.exr import read_exr

        if key not in self.channels:
            raise KeyError(key)
        return read_exr(self.out / f"{key}.exr", channels=self.channels[key]).data

    def __iter__(self):
        return iter(self.channels)

    def __len__(self) -> int:
        return len(self.channels)


SPILL_PIXELS = 12_000_000
"""Captures of this many pixels or more keep their maps on disk during ``fit`` (``spill="auto"``): from
about 12 megapixels the maps of a fit (17 to 30 float32 planes) outgrow a gigabyte."""


def _spill_parent(dst: Path) -> Path | None:
    """The folder for the spilled maps: beside the output folder (same disk), else the system's default."""
    parent = dst.parent
    return parent if parent.is_dir() else None
