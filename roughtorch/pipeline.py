"""The composed fit: capture folder -> reflectance maps (``roughtorch fit``), tiled, on CPU or CUDA.

Stages: :func:`roughtorch.io.capture.load_capture` (manifest) -> :func:`roughtorch.io.load.load_responses`
(decode, exposure, HDR merge, dark frame, mask, polarization, OLAT synthesis) -> :class:`TiledFit` (the
core :class:`~roughtorch.estimator.Estimator` over tiles of ``tile x tile`` pixels, with per-tile view
vectors from the capture's camera) -> :func:`roughtorch.io.maps.write_outputs`.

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

import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import CaptureError, PatternSetError, RoughtorchError
from .estimator import MAP_CHANNELS, REASON_TEXT, Estimator, Reason
from .io.capture import LIMITED_SETUPS, Capture, load_capture
from .io.load import Responses, load_responses
from .report import ReasonTable, build_report, reason_counts

__all__ = ["choose_method", "method_support", "build_estimator", "TiledFit", "FitResult", "fit_capture",
           "fit", "output_channels", "resolve_device", "refine_model_maps", "reason_table", "report_inputs"]

_KEEP = tuple(MAP_CHANNELS) + ("lobe_axis",)  # maps kept from the estimator (lobe_axis: for the mapping, not written)


def method_support(capture: Capture) -> dict[str, str | None]:
    """For each method ``full``/``isotropic``/``limited``: None if the capture's pattern set determines it,
    else the reason (the :class:`PatternSetError` text)."""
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
    """
    where = f"{capture.path}: images[].pattern"
    if requested not in ("auto", "full", "isotropic", "limited"):
        raise PatternSetError(f"--method: expected auto, full, isotropic or limited, got {requested!r}")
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


def build_estimator(capture: Capture, method: str) -> Estimator:
    """The core estimator for ``capture`` with ``method`` (coverage cone for limited setups)."""
    return Estimator(capture.pattern_set, method, coverage=capture.coverage())


def output_channels(method: str, has_diffuse: bool) -> dict[str, tuple[str, ...]]:
    """The spec's maps written for ``method``: tangent only for ``full``, diffuse maps only with a diffuse part."""
    out = dict(MAP_CHANNELS)
    if method != "full":
        out.pop("tangent")
    if not has_diffuse:
        out.pop("diffuse_albedo")
        out.pop("diffuse_normal")
    return out


def resolve_device(device: str | torch.device) -> torch.device:
    """``cpu``/``cuda``/``cuda:N`` -> device; refuses CUDA when it is not available (RoughtorchError)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise RoughtorchError(f"--device: expected cpu or cuda, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RoughtorchError("--device cuda: CUDA is not available on this machine (use --device cpu)")
    if dev.type not in ("cpu", "cuda"):
        raise RoughtorchError(f"--device: expected cpu or cuda, got {device!r}")
    return dev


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
        C = spec.shape[1]
        n = {"diffuse_albedo": C, "specular_albedo": C, "roughness": 2, "mask": 1, "reason": 1}
        return {k: n.get(k, 3) for k in self.keep + ("reason",)}

    @torch.inference_mode()
    def forward(self, responses: Responses, progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
        spec, diff = responses.specular, responses.diffuse
        P, C, H, W = spec.shape
        dev = next(iter(self.estimator.buffers()), torch.zeros(0)).device
        out: dict[str, np.ndarray] = {}
        for k, c in self._channels(spec, diff).items():
            out[k] = np.zeros((c, H, W), dtype=np.int32 if k == "reason" else np.float32)
        for r0, r1, c0, c1 in self.tiles(H, W):
            if responses.mask is not None and not responses.mask[r0:r1, c0:c1].any():
                out["reason"][:, r0:r1, c0:c1] = int(Reason.OUTSIDE_MASK)  # nothing to fit: maps stay 0
                if progress is not None:
                    progress(1)
                continue
            s = torch.from_numpy(np.ascontiguousarray(spec[:, :, r0:r1, c0:c1]))[None].to(dev)
            d = None if diff is None else torch.from_numpy(np.ascontiguousarray(diff[:, :, r0:r1, c0:c1]))[None].to(dev)
            v = torch.arange(r0, r1, dtype=torch.float64)
            u = torch.arange(c0, c1, dtype=torch.float64)
            uv = torch.stack([u[None, :].expand(r1 - r0, -1), v[:, None].expand(-1, c1 - c0)], -1)
            view = self.camera.pixel_to_view(uv).to(torch.float32).permute(2, 0, 1)[None].to(dev)
            m = None
            if responses.mask is not None:
                m = torch.from_numpy(responses.mask[r0:r1, c0:c1].astype(np.float32))[None, None].to(dev)
            maps = self.estimator(s, d, view, m)
            for k in out:
                out[k][:, r0:r1, c0:c1] = maps[k][0].cpu().numpy()
            if progress is not None:
                progress(1)
        return out


@dataclass
class FitResult:
    """Maps of a fit (float32 ``(C, H, W)`` numpy, plus ``reason`` int32), the method and the report.

    ``maps`` holds the written maps (the keys of ``channels``) plus ``reason`` and, for the full method,
    ``lobe_axis`` (the w-space major axis that :mod:`roughtorch.mapping` inverts; not written).
    ``responses`` are the loaded responses (specular ``(P, C, H, W)``), kept for refinement.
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
) -> FitResult:
    """Fit a capture in memory (no files written): manifest -> responses -> tiled estimator -> maps + report.

    Args:
        capture: a :class:`Capture` or the capture folder / capture.json path.
        method: ``auto``, ``full``, ``isotropic`` or ``limited`` (:func:`choose_method`).
        device: ``cpu`` or ``cuda``.
        tile: tile edge in pixels (bounded memory).
        series: polarizer series separation, ``lstsq`` (sinusoid fit) or ``max_min`` (paper).
        quiet: no progress bars (they are also off when stderr is not a terminal).

    Raises:
        RoughtorchError (CaptureError, ImageReadError, PatternSetError): bad input, one line naming file and field.
    """
    t0 = time.perf_counter()
    cap = capture if isinstance(capture, Capture) else load_capture(capture)
    dev = resolve_device(device)
    chosen, why = choose_method(cap, method)
    if cap.reference is not None and not cap.has_diffuse:
        raise CaptureError("the albedo reference patch needs a diffuse albedo, which an unpolarized capture does "
                           "not separate", file=str(cap.path), field="reference")
    estimator = build_estimator(cap, chosen).to(dev)
    t1 = time.perf_counter()
    with _progress(quiet, len(cap.images) + (1 if cap.mask else 0), "loading") as bar:
        resp = load_responses(cap, series=series, progress=bar.update)
    t2 = time.perf_counter()
    runner = TiledFit(estimator, cap.camera, tile=tile)
    with _progress(quiet, len(runner.tiles(cap.height, cap.width)), "fitting") as bar:
        maps = runner(resp, progress=bar.update)
    t3 = time.perf_counter()
    if chosen != "full":
        maps.pop("lobe_axis", None)  # only the full method measures the lobe's axis
    if resp.specular.shape[1] == 1:  # luminance-only capture: the spec's albedo maps are R, G, B
        for k in ("diffuse_albedo", "specular_albedo"):
            maps[k] = np.repeat(maps[k], 3, axis=0)
    calibration = None
    if cap.reference is not None:  # absolute albedo from the reference patch (roughtorch.calib.albedo)
        from .calib.albedo import apply_albedo_scale, reference_scale

        scale, calibration = reference_scale(maps["diffuse_albedo"], maps["mask"][0] > 0.5, cap.reference.region,
                                             cap.reference.albedo, file=str(cap.path))
        apply_albedo_scale(maps, scale)
    channels = output_channels(chosen, resp.diffuse is not None)
    report = _report(cap, resp, maps, chosen, why, channels, series, dev, tile,
                     {"validate_s": t1 - t0, "load_s": t2 - t1, "fit_s": t3 - t2})
    report["albedo_calibration"] = calibration
    return FitResult(maps=maps, channels=channels, method=chosen, report=report, capture=cap, responses=resp)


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
    pipeline's ``pipeline.json``)."""
    return ReasonTable(primary=tuple((int(f), REASON_TEXT[f]) for f in PRIMARY_REASON_ORDER),
                       every=tuple((int(f), REASON_TEXT[f]) for f in Reason),
                       outside_mask=int(Reason.OUTSIDE_MASK), invalid_input=REASON_TEXT[Reason.INVALID_INPUT])


def _reason_counts(reason: np.ndarray, sel: np.ndarray) -> tuple[dict[str, int], dict[str, int]]:
    """Masked pixels of ``sel`` by primary reason (:data:`PRIMARY_REASON_ORDER`; each pixel counted once)
    and by every flag it carries (:func:`roughtorch.report.reason_counts`)."""
    return reason_counts(reason, sel, reason_table())


def report_inputs(cap: Capture, channels: tuple[str, ...], series: str) -> dict:
    """The report's ``inputs`` section for ``cap``."""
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
    return build_report(
        inputs=report_inputs(cap, resp.channels, series), maps=maps, channels=channels, object_mask=obj,
        method=method, why=why, reasons=reason_table(), warnings=list(cap.warnings) + list(resp.warnings),
        input_counts=resp.counts, luminance_only=resp.specular.shape[1] == 1, has_diffuse=resp.diffuse is not None,
        discrete_leds=cap.lights is not None and not cap.olat, timings=timings, device=str(dev), tile=tile,
        versions=_versions(), extra=cap.extra)


def refine_model_maps(
    res: FitResult,
    model: str,
    *,
    device: str | torch.device = "cpu",
    iterations: int = 60,
    rows_per_chunk: int = 16,
) -> dict:
    """Refine the model maps of :func:`roughtorch.mapping.add_model_maps` in place against the fit's measured
    specular responses (:func:`roughtorch.refine.refine`), with the capture's patterns and emitter
    (continuous, the coverage cone of limited setups, or the LED layout of ``lights.csv``).

    Bands of ``rows_per_chunk`` rows bound the memory.  Only confident pixels (``mapping_mask``) are refined;
    each keeps its best iterate, so no pixel ends worse than the mapping on the data term.  Returns the
    report section: iterations, data term before/after (median over refined pixels), pixels refined,
    improved and worse (always 0), ``never_worse``.
    """
    from .patterns import ConeEmitter
    from .refine import refine

    if res.responses is None:
        raise RoughtorchError("refinement needs the fit's responses (FitResult.responses is None)")
    key = f"brdf_{model}"
    for k in (key, "surface_normal", "surface_tangent", "mapping_mask"):
        if k not in res.maps:
            raise RoughtorchError(f"refinement: missing {k!r}: run roughtorch.mapping.add_model_maps first")
    dev = resolve_device(device)
    cap = res.capture
    leds = None if cap.lights is None else (cap.lights.directions, cap.lights.weights)
    cov = cap.coverage()
    cone = None if cov is None or leds is not None else ConeEmitter(cov[0], cov[1])
    emitter = "leds" if leds is not None else ("cone" if cone is not None else "continuous")
    spec = res.responses.specular  # (P, C, H, W)
    H, W = spec.shape[2:]
    view_all = cap.camera(dtype=torch.float32)
    initial, final = [], []
    for r0 in range(0, H, rows_per_chunk):
        sl = slice(r0, min(H, r0 + rows_per_chunk))
        if not (res.maps["mapping_mask"][0, sl] > 0).any():
            continue
        m = {k: torch.from_numpy(np.ascontiguousarray(res.maps[k][:, sl]))[None].to(dev)
             for k in (key, "surface_normal", "surface_tangent", "mapping_mask")}  # float32: the working precision
        s = torch.from_numpy(np.ascontiguousarray(spec[:, :, sl]))[None].to(dev)
        out, rep = refine(m, s, cap.pattern_set, view_all[:, :, sl].to(dev), model, leds=leds,
                          iterations=iterations, cone=cone)
        for k in (key, "surface_normal", "surface_tangent"):
            res.maps[k][:, sl] = out[k][0].float().cpu().numpy()
        initial.append(rep.initial.cpu())
        final.append(rep.final.cpu())
    if initial:
        li, lf = torch.cat(initial).double(), torch.cat(final).double()
    else:
        li = lf = torch.zeros(0, dtype=torch.float64)
    med = lambda x: float(x.median()) if x.numel() else None  # noqa: E731
    return {"iterations": iterations, "emitter": emitter, "pixels_refined": int(li.numel()),
            "data_term_before_median": med(li), "data_term_after_median": med(lf),
            "data_term_before_mean": float(li.mean()) if li.numel() else None,
            "data_term_after_mean": float(lf.mean()) if lf.numel() else None,
            "pixels_improved": int((lf < li).sum()), "pixels_worse": int((lf > li).sum()),
            "never_worse": bool((lf <= li).all())}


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
) -> FitResult:
    """``roughtorch fit``: fit a capture folder and write the spec's outputs into ``out`` atomically.

    The output folder is checked first (it must be new or empty unless ``overwrite``), so bad input fails
    before any work; nothing that looks complete is left behind on failure.  ``postprocess(result)`` may add
    maps (with their channel names in ``result.channels``) and report sections before anything is written.
    """
    from .io.maps import check_output_dir, write_outputs

    check_output_dir(out, overwrite)
    src = Path(capture_dir).resolve()
    src = src.parent if src.is_file() else src
    dst = Path(out).resolve()
    if dst == src or dst in src.parents:
        raise CaptureError(f"the output folder would replace the capture folder {src}: choose another --out",
                           file=str(out), field="--out")
    res = fit_capture(capture_dir, method=method, device=device, tile=tile, series=series, quiet=quiet)
    if postprocess is not None:
        postprocess(res)
    t = time.perf_counter()
    cam = res.capture.camera
    right_up = None
    if hasattr(cam, "right") and hasattr(cam, "up"):
        right_up = (cam.right.double().numpy(), cam.up.double().numpy())
    elif hasattr(cam, "R"):
        R = torch.as_tensor(cam.R).double().numpy()
        right_up = (R[0], -R[1])
    write_outputs(out, res.maps, res.channels, res.report, overwrite=overwrite, with_previews=previews,
                  right_up=right_up)
    res.report["timings"]["write_s"] = round(time.perf_counter() - t, 4)
    return res
