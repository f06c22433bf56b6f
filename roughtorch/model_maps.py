"""Model maps of a fit: the BRDF parameters of a model (``fit --model``) and their refinement (``--refine``).

:func:`add_model_maps` inverts the estimator's statistics into a model's parameters through the model's
table (:mod:`roughtorch.mapping`); :func:`refine_model_maps` refines them against the measured responses
(:mod:`roughtorch.refine`); :func:`model_maps_postprocess` is the :func:`roughtorch.pipeline.fit`
postprocess that does both.

References:
    Ghosh et al. (2009), §4 (from statistics to BRDF parameters).
    Walter et al. (2007), Ward (1992): the mapped models.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch

from ._checks import resolve_device
from .errors import RoughtorchError
from .mapping import (
    MAPPING_REASON_TEXT,
    MappingReason,
    apply_mapping,
    brdf_channels,
    get_table,
    inverse_table,
    specular_scale,
)
from .threads import map_in_workers

if TYPE_CHECKING:
    from .pipeline import FitResult

__all__ = ["MAPPING_BAND_PIXELS", "MAPPING_IN_FLIGHT_PIXELS", "add_model_maps", "model_maps_postprocess", "refine_model_maps"]


MAPPING_BAND_PIXELS = 1 << 13
"""Pixels per band of :func:`add_model_maps` (whole rows; the table look-ups' temporaries, ~6 kB a pixel,
then stay below glibc's 32 MiB mapping threshold and are reused instead of mapped and faulted in afresh:
a 2064-wide capture's mapping ran at 23-24 kpix/s with 8192-pixel bands, 13.6 with 131072, 10.4-10.7
at one 128-row band on torch's threads, 2 cores; its kernel time fell from 18.5 to ~5 s)."""
MAPPING_IN_FLIGHT_PIXELS = 1 << 17
"""Most pixels :func:`add_model_maps` maps at once across its workers (~0.8 GB of temporaries)."""


# long: band loop over the table look-up that fills five maps in place; docstring with an Example
def add_model_maps(
    maps: dict[str, np.ndarray],
    channels: dict[str, tuple[str, ...]],
    capture,
    model: str,
    device: str | torch.device = "cpu",
    rows_per_chunk: int | None = None,
) -> dict:
    """Integration with ``roughtorch fit --model``: add the model maps to a fit's numpy maps in place.

    Args:
        maps: the fit's maps, float32 ``(C, H, W)`` numpy keyed by stem (``reflection``, ``specular_normal``,
            ``roughness``, ``tangent``, ``mask``), as in :attr:`FitResult.maps`.
        channels: the fit's stem -> channel names (what gets written); extended here.
        capture: the :class:`roughtorch.io.capture.Capture` (its ``camera`` gives the view vectors and its
            ``lights`` (an LEDEmitter or None) picks the stage-aware table).
        model: one of :data:`roughtorch.mapping.MAPPED_MODELS`.
        rows_per_chunk: rows per band (default: :data:`MAPPING_BAND_PIXELS` pixels' worth).  On the CPU up to
            ``torch.get_num_threads()`` bands run at once, one per single-threaded worker
            (:func:`roughtorch.threads.map_in_workers`), holding at most :data:`MAPPING_IN_FLIGHT_PIXELS`
            pixels.
    Adds ``brdf_<model>`` (the model's parameter names, then its specular scale per channel of
    ``specular_albedo`` when the fit has one: :func:`roughtorch.mapping.brdf_channels`), ``surface_normal``, ``surface_tangent`` (X, Y, Z)
    and ``mapping_mask`` (Y: 1 where the mapping is confident); returns a JSON-able report section.

    Examples:
        >>> from roughtorch.pipeline import fit_capture
        >>> from roughtorch.examples import load_example_capture
        >>> res = fit_capture(load_example_capture())  # a Ward plane (alpha 0.2) seen along its normal
        >>> rep = add_model_maps(res.maps, res.channels, res.capture, "ward")
        >>> [round(float(v), 2) for v in res.maps["brdf_ward"][:, 0, 0]], rep["model"]  # alpha_u, alpha_v, rho_s
        ([0.2, 0.2, 1.0, 1.0, 1.0], 'ward')
    """

    leds = None
    if getattr(capture, "lights", None) is not None:
        leds = (capture.lights.directions, capture.lights.weights)
    table = get_table(model, leds)
    dev = torch.device(device)
    view = capture.camera(dtype=torch.float32).to(dev)
    H, W = maps["roughness"].shape[1:]
    keys = ("reflection", "specular_normal", "roughness", "tangent", "mask", "diffuse_normal", "lobe_axis",
            "specular_albedo")
    out_keys = (f"brdf_{model}", "surface_normal", "surface_tangent", "mapping_mask", "mapping_reason")
    # CPU: small bands on single-threaded workers (the look-ups' gathers and small products parallelise
    # poorly inside an op; MAPPING_BAND_PIXELS).  A band's rows follow the width alone, so the maps do not
    # depend on the thread count (torch's vectorised kernels and their scalar tails round differently: a
    # band's length moves the last bits of some pixels)
    rows = int(rows_per_chunk) if rows_per_chunk else max(1, MAPPING_BAND_PIXELS // W)
    workers = torch.get_num_threads() if dev.type == "cpu" else 1
    workers = max(1, min(workers, MAPPING_IN_FLIGHT_PIXELS // (rows * W)))

    def band(r0: int) -> list[np.ndarray]:
        sl = slice(r0, min(H, r0 + rows))
        m = {k: torch.from_numpy(np.ascontiguousarray(maps[k][:, sl])).to(dev)[None] for k in keys if k in maps}
        out = apply_mapping(m, view[:, :, sl], model, table)
        return [out[k][0].cpu().numpy() for k in out_keys]

    inverse_table(table)  # built (or loaded) once here, not by two workers at once
    parts = map_in_workers(band, range(0, H, rows), threads=workers)
    for i, k in enumerate(out_keys):
        maps[k] = np.concatenate([p[i] for p in parts], axis=1).astype(np.int32 if k == "mapping_reason" else np.float32)
    noisy_fraction = None
    if "uncertainty" in maps and "uncertainty" in channels:  # noise: a too uncertain roughness is not confident
        from .uncertainty import NOISY_ROUGHNESS_FRACTION, noisy_roughness

        noisy = noisy_roughness(maps["uncertainty"], channels["uncertainty"], maps["roughness"])
        maps["mapping_reason"][0] |= np.where(noisy, np.int32(MappingReason.NOISY), np.int32(0))
        maps["mapping_mask"][0][noisy] = 0.0
        noisy_fraction = NOISY_ROUGHNESS_FRACTION
    albedo_ch = None
    if "specular_albedo" in maps:
        n_ch = maps["specular_albedo"].shape[0]
        albedo_ch = channels.get("specular_albedo") or (("Y",) if n_ch == 1 else ("R", "G", "B")[:n_ch])
    channels[f"brdf_{model}"] = brdf_channels(model, albedo_ch)
    channels["surface_normal"] = ("X", "Y", "Z")
    channels["surface_tangent"] = ("X", "Y", "Z")
    channels["mapping_mask"] = ("Y",)
    reason = maps["mapping_reason"][0]
    obj = maps["mask"][0] > 0 if "mask" in maps else np.ones((H, W), bool)
    counts = {MAPPING_REASON_TEXT[f]: int(((reason & int(f)) > 0)[obj].sum()) for f in MappingReason}
    stats = {}
    conf = (maps["mapping_mask"][0] > 0) & obj
    for i, name in enumerate(channels[f"brdf_{model}"]):
        vals = maps[f"brdf_{model}"][i][conf]
        stats[name] = {"median": float(np.median(vals)) if vals.size else None,
                       "p05": float(np.percentile(vals, 5)) if vals.size else None,
                       "p95": float(np.percentile(vals, 95)) if vals.size else None}
    note = None
    if getattr(capture, "coverage_deg", None) is not None and leds is None:
        note = "coverage cone: the continuous-emitter table is used (no cone-specific table)"
    lights = getattr(capture, "lights_file", None)
    return {"model": model, "table": table.key(), "emitter": table.emitter, "sigma_floor": table.sigma_floor,
            "table_source": table.source, "table_file": table.path,
            "lights_file": None if lights is None or leds is None else str(lights),
            "table_accuracy": table.accuracy, "refinement": "off", "confident_pixels": int(conf.sum()),
            "object_pixels": int(obj.sum()), "flags": counts, "parameters": stats, "note": note,
            "noisy_roughness_fraction": noisy_fraction}


def _rescale_band(maps: dict, key: str, n_par: int, model: str, table, view: torch.Tensor, sl: slice) -> None:
    """Recompute the specular scale channels of ``maps[key]`` (rows ``sl``) at the refined parameters, for the
    confident pixels (the refined ones): ``specular_albedo / a`` with ``a`` the table's directional albedo."""
    from .mapping import lobe_albedo

    prm = torch.from_numpy(np.ascontiguousarray(maps[key][:n_par, sl])).double()
    if model in ("ward", "beckmann", "ggx"):
        au, av = prm[0], prm[1]
    else:  # exponents: alpha = sqrt(2 / (n + 2)) (Walter et al. 2007)
        au = torch.sqrt(2.0 / (prm[0].clamp_min(0.0) + 2.0))
        av = torch.sqrt(2.0 / (prm[-1].clamp_min(0.0) + 2.0))
    rows = lambda x: torch.from_numpy(np.ascontiguousarray(x)).double().reshape(3, -1).T  # noqa: E731
    n, t = rows(maps["surface_normal"][:, sl]), rows(maps["surface_tangent"][:, sl])
    v = view[0].double().reshape(3, -1).T
    a = lobe_albedo(table, au.reshape(-1), av.reshape(-1), n, t, v).reshape(1, 1, *au.shape)
    rho = torch.from_numpy(np.ascontiguousarray(maps["specular_albedo"][:, sl])).double()[None]
    scale = specular_scale(rho, a)[0].numpy().astype(np.float32)
    conf = maps["mapping_mask"][0, sl] > 0
    maps[key][n_par:, sl] = np.where(conf[None], scale, maps[key][n_par:, sl])


# long: band loop over the refinement plus its report section; docstring with an Example
def refine_model_maps(
    res: FitResult,
    model: str,
    *,
    device: str | torch.device = "cpu",
    iterations: int = 60,
    rows_per_chunk: int = 64,
) -> dict:
    """Refine the model maps of :func:`add_model_maps` in place against the fit's measured
    specular responses (:func:`roughtorch.refine.refine`), with the capture's patterns and emitter
    (continuous, the coverage cone of limited setups, or the LED layout of ``lights.csv``).

    Bands of ``rows_per_chunk`` rows bound the memory; within a band all confident pixels (``mapping_mask``)
    are refined at once (batched Levenberg-Marquardt, at most ``iterations`` steps per pixel); each keeps its
    best iterate, so no pixel ends worse than the mapping on the data term.  Returns the report section:
    iterations (the most per pixel) and ``mean_iterations`` (run), data term before/after (median over
    refined pixels), pixels refined, improved and worse (always 0), ``never_worse``, ``seconds`` and
    ``pixels_per_second``.

    Examples:
        >>> from roughtorch.pipeline import fit_capture
        >>> from roughtorch.examples import load_example_capture
        >>> res = fit_capture(load_example_capture())  # a Ward plane (alpha 0.2) seen along its normal
        >>> _ = add_model_maps(res.maps, res.channels, res.capture, "ward")
        >>> rep = refine_model_maps(res, "ward", iterations=20)
        >>> rep["never_worse"], rep["pixels_refined"], rep["pixels_worse"], rep["emitter"]
        (True, 4, 0, 'continuous')
        >>> [round(float(v), 2) for v in res.maps["brdf_ward"][:2, 0, 0]]  # alpha_u, alpha_v
        [0.2, 0.2]
    """
    from .patterns import ConeEmitter
    from .refine import refine

    if res.responses is None:
        raise RoughtorchError("refinement needs the fit's responses (FitResult.responses is None)")
    key = f"brdf_{model}"
    for k in (key, "surface_normal", "surface_tangent", "mapping_mask"):
        if k not in res.maps:
            raise RoughtorchError(f"refinement: missing {k!r}: run roughtorch.pipeline.add_model_maps first")
    dev = resolve_device(device)
    cap = res.capture
    leds = None if cap.lights is None else (cap.lights.directions, cap.lights.weights)
    cov = cap.coverage()
    cone = None if cov is None or leds is not None else ConeEmitter(cov[0], cov[1])
    emitter = "leds" if leds is not None else ("cone" if cone is not None else "continuous")
    spec = res.responses.specular  # (P, C, H, W)
    from .brdf import MODELS

    n_par = len(MODELS[model].params)
    rescale = res.maps[key].shape[0] > n_par and "specular_albedo" in res.maps
    H, W = spec.shape[2:]
    view_all = cap.camera(dtype=torch.float32)
    initial, final, used = [], [], []
    t0 = time.perf_counter()
    for r0 in range(0, H, rows_per_chunk):
        sl = slice(r0, min(H, r0 + rows_per_chunk))
        if not (res.maps["mapping_mask"][0, sl] > 0).any():
            continue
        m = {k: torch.from_numpy(np.ascontiguousarray(res.maps[k][:, sl]))[None].to(dev)
             for k in (key, "surface_normal", "surface_tangent", "mapping_mask")}  # float32: the working precision
        m[key] = m[key][:, :n_par]  # the parameters (the specular scale channels that follow are kept)
        s = torch.from_numpy(np.ascontiguousarray(spec[:, :, sl]))[None].to(dev)
        out, rep = refine(m, s, cap.pattern_set, view_all[:, :, sl].to(dev), model, leds=leds,
                          iterations=iterations, cone=cone)
        res.maps[key][:n_par, sl] = out[key][0].float().cpu().numpy()
        for k in ("surface_normal", "surface_tangent"):
            res.maps[k][:, sl] = out[k][0].float().cpu().numpy()
        if rescale:  # the specular scale follows the refined roughness, normal and tangent: M0 / a(refined)
            _rescale_band(res.maps, key, n_par, model, get_table(model, leds), view_all[:, :, sl], sl)
        initial.append(rep.initial.cpu())
        final.append(rep.final.cpu())
        used.append(rep.mean_iterations * rep.initial.numel())
    seconds = time.perf_counter() - t0
    if initial:
        li, lf = torch.cat(initial).double(), torch.cat(final).double()
    else:
        li = lf = torch.zeros(0, dtype=torch.float64)
    med = lambda x: float(x.median()) if x.numel() else None  # noqa: E731
    return {"iterations": iterations, "method": "levenberg_marquardt", "emitter": emitter,
            "mean_iterations": (sum(used) / li.numel()) if li.numel() else 0.0, "pixels_refined": int(li.numel()),
            "data_term_before_median": med(li), "data_term_after_median": med(lf),
            "data_term_before_mean": float(li.mean()) if li.numel() else None,
            "data_term_after_mean": float(lf.mean()) if lf.numel() else None,
            "pixels_improved": int((lf < li).sum()), "pixels_worse": int((lf > li).sum()),
            "never_worse": bool((lf <= li).all()), "seconds": round(seconds, 4),
            "pixels_per_second": (li.numel() / seconds) if seconds > 0 and li.numel() else None}


def model_maps_postprocess(
    model: str,
    *,
    device: str | torch.device = "cpu",
    refine: bool = False,
    refine_iterations: int = 60,
) -> Callable[[FitResult], None]:
    """The :func:`fit` ``postprocess`` of ``roughtorch fit --model`` (and ``--refine``): :func:`add_model_maps`,
    then :func:`refine_model_maps` when ``refine``; the report gains a ``mapping`` section.

    Example:
        >>> post = model_maps_postprocess("ward", refine=True, refine_iterations=30)
        >>> callable(post)
        True
    """

    def post(res: FitResult) -> None:
        rep = add_model_maps(res.maps, res.channels, res.capture, model, device=device)
        rep["refinement"] = "off"
        if refine:
            rep["refinement"] = "on"
            rep["refinement_report"] = refine_model_maps(res, model, device=device, iterations=refine_iterations)
        res.report["mapping"] = rep

    return post
