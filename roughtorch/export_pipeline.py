"""A whole capture pipeline as one ONNX graph: decoded image planes of a tile -> reflectance maps.

:class:`CaptureGraph` composes the existing modules for one capture configuration (pattern set, setup,
polarization scheme, coverage, exposures, dark frames, RAW layout) and reproduces, per tile, what
:func:`roughtorch.io.responses.load_responses` + :class:`roughtorch.pipeline.TiledFit` (+ ``--model``:
:func:`roughtorch.mapping.apply_mapping`) do for ``roughtorch fit``:

1. **decode** (camera RAW only): ``linear = (mosaic - black) / (white - black)`` with the CFA-site black
   levels and the white level fixed at export (:mod:`roughtorch.io.rawfile`), then the bilinear
   :class:`~roughtorch.io.raw.Demosaic`.  A tile carries a halo of :data:`RAW_HALO` pixels (even, so the
   CFA phase of the tile equals the image's); outside the image the halo is 0 with ``support`` 0, and
   ``D(x * support) / D(support)`` reproduces the full image's border rule exactly (the normalised
   convolution's numerator and denominator both lose the missing sites).  Saturation is ``mosaic >= white``
   carried through the demosaic (any contaminated output), the DNG crop likewise;
2. **invalid input** per plane: non-finite values, pixels without data (``nodata``: EXR data window, DNG
   crop) and, for non-RAW planes, negative values;
3. **exposure normalisation** ``x / exposure``, **dark subtraction** (the dark frame of the plane's
   polarization, in exposure-normalised units), **HDR merge** with saturation-aware weights
   ``w_k = exposure_k`` where plane ``k`` is neither saturated nor invalid, in manifest order;
4. **polarization separation**: pair ``S = parallel - cross``, ``D = 2 cross``; series: least-squares
   :class:`~roughtorch.separation.PolarizerSeriesFit` or :func:`~roughtorch.separation.separate_max_min`;
   ``none``: specular only.  Invalid pixels become NaN (the estimator flags them ``INVALID_INPUT``);
5. the :class:`~roughtorch.estimator.Estimator` (moment solve, statistics, validity flags) and optionally
   the BRDF mapping.

Inputs (float32; ``h, w`` the tile, dynamic; RAW planes are ``h + 2 halo`` by ``w + 2 halo``):
``planes (1, N, Cin, h, w)`` (the N images of ``images[]`` in manifest order; RAW: raw mosaic codes,
``Cin = 1``), ``nodata (1, N, h, w)`` (1 = no data), ``saturated (1, N, h, w)`` (non-RAW: the decoder's
saturation), ``support (1, 1, h, w)`` (RAW: 1 inside the image), ``dark (1, D, Cd, h, w)`` and
``dark_nodata (1, D, h, w)`` (captures with dark frames), ``view_vectors (1, 3, h, w)`` (unit vectors toward
the camera, e.g. from ``camera.onnx``) and ``object_mask (1, 1, h, w)`` (captures with a mask).  Outputs: the maps of :func:`output_names`, plus ``input_counts (1, 4, h, w)``
(per pixel: images with non-finite input, without data, with negative input; groups saturated in every
exposure) and ``peak (1, 1, h, w)`` (largest merged value of the valid, masked pixel; -3e38 elsewhere) that
the runner needs for the report and the all-dark check.

With a noise model (``capture.json`` ``noise``) the graph also outputs ``uncertainty``: the response
variances of :func:`roughtorch.uncertainty.response_variances` computed in the graph from the merged groups
(:class:`roughtorch.uncertainty.graph.ResponseVariancesGraph`), then :func:`roughtorch.uncertainty.standard_errors`,
so the runner writes the ``uncertainty.exr`` of ``roughtorch fit`` (and ``--model`` flags ``NOISY`` pixels as the
fit does).

Not exported (refused with :class:`ExportError`, one line): OLAT captures (the synthesis of the patterns
from one image per LED is a weighted sum over hundreds or thousands of images per tile), captures mixing RAW
and decoded images, dark frames of another kind or RAW layout than the images.  Outside the graph (numpy, in
the runner): the albedo reference patch scale, the all-dark check and the repetition of Y albedo in R, G, B.
"""
from __future__ import annotations

import hashlib
import json
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import RoughtorchError
from .onnx_export import export_onnx

__all__ = ["ExportError", "PipelineConfig", "CaptureGraph", "CameraViews", "pipeline_config", "output_names",
           "uncertainty_channels", "export_pipeline", "check_camera_views", "RAW_HALO", "COUNT_NAMES",
           "PIPELINE_FORMAT", "OPSET"]

RAW_HALO = 2
"""Halo (pixels) of a RAW tile: the bilinear demosaic reads 1 neighbour; 2 keeps the CFA phase."""

COUNT_NAMES = ("non-finite (NaN/Inf) input", "outside the EXR data window", "negative input",
               "saturated in every exposure")
"""The ``input_counts`` channels (the report's invalid-input warnings, :mod:`roughtorch.io.responses`)."""

PIPELINE_FORMAT = "roughtorch.pipeline/1"
OPSET = 18
_LOW = -3.0e38  # "no value" of the peak output (finite: every output of the graph is finite)


class ExportError(RoughtorchError):
    """A capture whose configuration cannot be exported as one graph (one-line reason).

    Examples:
        >>> issubclass(ExportError, RoughtorchError)  # bad input: a ValueError, one line
        True
    """


@dataclass
class PipelineConfig:
    """Everything of a capture's configuration that the graph fixes (JSON-able; stored in pipeline.json).

    Attributes:
        kind: ``"raw"`` (camera RAW mosaics) or ``"decoded"`` (EXR, PNG, TIFF values as decoded).
        channels: channel names of the responses; in_channels: channels of one input plane.
        exposures: per image (manifest order); dark_of: per image, the index of its dark frame or -1.
        groups: the images (indices) of each (condition, polarization) group, exposures merged in this order.
        conditions: per pattern ``{"mode", "groups", "angles"}`` (mode pair/series/none; groups in the
            capture's order: pair -> parallel, cross; series -> by angle).
        darks: the dark frames' capture fields (``dark`` or ``dark.<key>``) with their channel counts.
        raw: ``{"cfa", "black", "white"}`` for RAW captures.
        method, why, series, model: the estimator method (and the reason it was chosen), the polarizer
            series separation and the BRDF model (or None).
        noise: the noise model the graph propagates into ``uncertainty``
            (:func:`roughtorch.uncertainty.graph.noise_config`), or None when the capture has none (or
            :func:`roughtorch.uncertainty.uncertainty_support` refuses it).

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> cfg = pipeline_config(cap)
        >>> cfg.kind, cfg.method, cfg.channels, cfg.has_diffuse, cfg.halo
        ('decoded', 'full', ['R', 'G', 'B'], True, 0)
    """

    kind: str
    channels: list[str]
    in_channels: int
    width: int
    height: int
    exposures: list[float]
    dark_of: list[int]
    groups: list[list[int]]
    conditions: list[dict]
    darks: list[dict]
    raw: dict | None
    method: str
    why: str
    series: str
    model: str | None
    has_mask: bool
    has_diffuse: bool
    images: list[dict] = field(default_factory=list)
    noise: dict | None = None

    @property
    def halo(self) -> int:
        return RAW_HALO if self.kind == "raw" else 0


def _is_raw(path: Path) -> bool:
    from .io.rawfile import RAW_EXTENSIONS

    return path.suffix.lower() in RAW_EXTENSIONS


def _probe(path: Path, fld: str):
    """Decode one image as the runner will: (kind, channels, raw levels or None)."""
    if _is_raw(path):
        from .io.rawfile import read_raw

        r = read_raw(path, field=fld)
        return "raw", ("R", "G", "B"), {"cfa": r.cfa.tolist(), "black": r.black_level.tolist(),
                                        "white": float(r.white_level)}
    from .io.images import read_image

    im = read_image(path, field=fld)
    return "decoded", tuple(im.channels), None


# long: one pass over the capture's settings into the graph's config, each with its refusal
def pipeline_config(capture, method: str = "auto", series: str = "lstsq", model: str | None = None) -> PipelineConfig:
    """The configuration of ``capture`` (a :class:`~roughtorch.io.capture.Capture`) for export.

    Decodes the first image (kind, channels, RAW levels) and the dark frames.

    Raises:
        ExportError: OLAT captures; images of mixed kinds or RAW layouts; dark frames whose kind differs.
        PatternSetError / CaptureError: as ``roughtorch fit`` (method not determined, reference patch on an
            unpolarized capture, ...).

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> cfg = pipeline_config(cap, model="ward")
        >>> cfg.model, len(cfg.conditions), cfg.conditions[0]["mode"]  # 9 cross/parallel pairs
        ('ward', 9, 'pair')
    """
    from .errors import CaptureError
    from .io.responses import SERIES_METHODS
    from .pipeline import choose_method
    from .uncertainty import uncertainty_support
    from .uncertainty.graph import noise_config

    if capture.olat:
        raise ExportError(f"{capture.path}: images[].light: one-light-at-a-time captures are not exported as one "
                          f"graph (the pattern synthesis sums {len(capture.images)} images per tile); fit them with "
                          "roughtorch fit")
    if series not in SERIES_METHODS:
        raise CaptureError(f"polarizer series method: expected one of {SERIES_METHODS}, got {series!r}")
    if capture.reference is not None and not capture.has_diffuse:
        raise CaptureError("the albedo reference patch needs a diffuse albedo, which an unpolarized capture does "
                           "not separate", file=str(capture.path), field="reference")
    chosen, why = choose_method(capture, method)
    first = capture.images[0]
    kind, channels, raw = _probe(first.file, f"{first.field}.file")
    for e in capture.images[1:]:
        if _is_raw(e.file) != (kind == "raw"):
            raise ExportError(f"{capture.path}: {e.field}.file: mixes camera RAW and decoded images; one graph "
                              "takes one kind of plane")
    index = {e.index: i for i, e in enumerate(capture.images)}
    dark_keys: dict[str, int] = {}
    darks: list[dict] = []
    dark_of: list[int] = []
    for e in capture.images:
        d = capture.dark_for(e.polarization)
        if d is None:
            dark_of.append(-1)
            continue
        fld, path = d
        if str(path) not in dark_keys:
            if _is_raw(path) != (kind == "raw"):
                raise ExportError(f"{capture.path}: {fld}: the dark frame must be of the images' kind "
                                  f"({'camera RAW' if kind == 'raw' else 'decoded'}) to go through the same graph")
            _, dch, draw = _probe(path, fld)
            if kind == "raw" and draw != raw:
                raise ExportError(f"{capture.path}: {fld}: RAW dark frame levels {draw} differ from the images' {raw}")
            if dch != channels and dch != ("Y",):
                raise CaptureError(f"dark frame has channels {','.join(dch)}, expected {','.join(channels)} (or Y) "
                                   "like the images", file=str(path), field=fld)
            dark_keys[str(path)] = len(darks)
            darks.append({"field": fld, "channels": 1 if kind == "raw" else len(dch)})
        dark_of.append(dark_keys[str(path)])
    groups: list[list[int]] = []
    conditions = []
    for c in capture.conditions:
        gi = []
        for g in c.groups:
            gi.append(len(groups))
            groups.append([index[e.index] for e in g.entries])
        conditions.append({"name": c.name, "mode": c.mode, "groups": gi,
                           "angles": c.angles if c.mode == "series" else None})
    images = [{"field": e.field, "file": e.rel, "polarization": e.polarization, "exposure": e.exposure,
               "pattern": capture.manifest["images"][e.index].get("pattern"),
               "gain": capture.manifest["images"][e.index].get("gain")} for e in capture.images]
    return PipelineConfig(
        kind=kind, channels=list(channels), in_channels=1 if kind == "raw" else len(channels),
        width=capture.width, height=capture.height, exposures=[e.exposure for e in capture.images],
        dark_of=dark_of, groups=groups, conditions=conditions, darks=darks, raw=raw, method=chosen, why=why,
        series=series, model=model, has_mask=capture.mask is not None, has_diffuse=capture.has_diffuse,
        images=images, noise=noise_config(capture) if uncertainty_support(capture) is None else None)


def output_names(cfg: PipelineConfig) -> list[str]:
    """The graph's outputs: the estimator's maps, ``reason``, the mapping's maps, ``uncertainty`` (with a noise
    model: the standard errors of :func:`uncertainty_channels`), then ``input_counts``, ``peak``.

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> output_names(pipeline_config(cap))[-4:]
        ['mask', 'reason', 'input_counts', 'peak']
    """
    from .pipeline import output_channels

    names = list(output_channels(cfg.method, cfg.has_diffuse))
    names.append("reason")
    if cfg.model is not None:
        names += [f"brdf_{cfg.model}", "surface_normal", "surface_tangent", "mapping_mask", "mapping_reason"]
    if cfg.noise is not None:
        names.append("uncertainty")
    return names + ["input_counts", "peak"]


def uncertainty_channels(cfg: PipelineConfig, estimator) -> tuple[str, ...]:
    """The ``uncertainty`` output's channels (those of ``roughtorch fit``'s ``uncertainty.exr``).

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.pipeline import build_estimator
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> uncertainty_channels(pipeline_config(cap), build_estimator(cap, "full"))[:3]
        ('sigma_u', 'sigma_v', 'specular_normal_deg')
    """
    from .uncertainty import output_names as unc_names

    return unc_names(estimator.method, cfg.has_diffuse and estimator.diffuse_solver is not None)


def input_names(cfg: PipelineConfig) -> list[str]:
    """The graph's inputs, in ``forward`` order: the image planes and their flags, the dark frames (if any),
    the view vectors and the object mask (if the capture has one).

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> input_names(pipeline_config(cap))  # decoded images, no dark frame, the simulator's object mask
        ['planes', 'nodata', 'saturated', 'view_vectors', 'object_mask']
    """
    names = ["planes", "nodata"] + (["support"] if cfg.kind == "raw" else ["saturated"])
    if cfg.darks:
        names += ["dark", "dark_nodata"]
    names.append("view_vectors")
    if cfg.has_mask:
        names.append("object_mask")
    return names


class CaptureGraph(nn.Module):
    """The capture pipeline of one configuration (module docstring); ``forward(*inputs)`` in
    :func:`input_names` order returns the tuple of :func:`output_names`.

    Examples:
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.sim import example_capture
        >>> cap = load_capture(example_capture())
        >>> cfg = pipeline_config(cap)
        >>> graph = CaptureGraph(cfg, cap).eval()
        >>> out = graph(*_example(cfg, 2, 3))  # example inputs of a 2x3 tile
        >>> len(out) == len(output_names(cfg)), tuple(out[output_names(cfg).index("roughness")].shape)
        (True, (1, 2, 2, 3))
    """

    def __init__(self, cfg: PipelineConfig, capture) -> None:
        super().__init__()
        from .io.raw import Demosaic
        from .pipeline import build_estimator
        from .separation import PolarizerSeriesFit

        self.cfg = cfg

        self.estimator = build_estimator(capture, cfg.method)
        self.names = input_names(cfg)
        self.outputs = output_names(cfg)
        self.demosaic = Demosaic(np.asarray(cfg.raw["cfa"], dtype=np.int64)) if cfg.kind == "raw" else None
        if cfg.kind == "raw":
            self.register_buffer("black", torch.tensor(cfg.raw["black"], dtype=torch.float64), persistent=False)
        self.fits = nn.ModuleList()
        self._fit_of: list[int] = []
        for c in cfg.conditions:
            if c["mode"] == "series" and cfg.series == "lstsq":
                self._fit_of.append(len(self.fits))
                self.fits.append(PolarizerSeriesFit(c["angles"]))
            else:
                self._fit_of.append(-1)
        self.variances = None
        if cfg.noise is not None:  # the capture's noise model: standard errors as roughtorch fit writes them
            from .uncertainty.graph import ResponseVariancesGraph

            self.variances = ResponseVariancesGraph(cfg)
            self.unc_names = uncertainty_channels(cfg, self.estimator)
        self.table = None
        if cfg.model is not None:
            from .mapping import get_table
            from .mapping.invert import inverse_table

            leds = None if capture.lights is None else (capture.lights.directions, capture.lights.weights)
            self.table = get_table(cfg.model, leds)
            # the inversion's start table is built (or read from the cache) now: built lazily under
            # export tracing it failed (.numpy() of a traced tensor) on a machine without the cache
            inverse_table(self.table)

    # ------------------------------------------------------------------------------------------ decode
    def _raw_rgb(self, mosaic: torch.Tensor, nodata: torch.Tensor, support: torch.Tensor):
        """RAW planes ``(1, K, 1, h+2a, w+2a)`` -> rgb ``(1, K, 3, h, w)``, saturated, nodata ``(1, K, h, w)``."""
        a = RAW_HALO
        K = mosaic.shape[1]
        hh, ww = mosaic.shape[-2], mosaic.shape[-1]
        white = float(self.cfg.raw["white"])
        r = torch.arange(hh, device=mosaic.device) % 2
        c = torch.arange(ww, device=mosaic.device) % 2
        black = self.black[r][:, c]  # (h, w) per-site black level (tile origin at an even pixel)
        m = mosaic.reshape(K, 1, hh, ww)
        sup = support.reshape(1, 1, hh, ww)
        lin = ((m.to(torch.float64) - black) / (white - black)).to(torch.float32) * sup
        sat = ((m >= white).to(torch.float32)) * sup
        nod = nodata.reshape(K, 1, hh, ww) * sup
        dm = self.demosaic
        crop = (slice(None), slice(None), slice(a, hh - a), slice(a, ww - a))
        den = dm(sup)[crop]
        rgb = dm(lin)[crop] / den
        sat_o = (dm(sat)[crop] > 0).any(1)
        nod_o = (dm(nod)[crop] > 0).any(1)
        rgb = torch.where(nod_o[:, None], torch.zeros_like(rgb), rgb)
        h, w = hh - 2 * a, ww - 2 * a
        return rgb.reshape(1, K, 3, h, w), sat_o.reshape(1, K, h, w), nod_o.reshape(1, K, h, w)

    def _planes(self, planes, nodata, extra):
        """Decoded values ``(1, K, C, h, w)``, saturation and no-data flags ``(1, K, h, w)`` (bool)."""
        if self.cfg.kind == "raw":
            return self._raw_rgb(planes, nodata, extra)
        return planes, extra > 0.5, nodata > 0.5

    # ------------------------------------------------------------------------------------------ forward
    def _merge_groups(self, data, bad_all, sat, dark, dark_bad, mask):
        """Exposure-merged group images (list of ``(1, C, h, w)``), their union invalid flag ``(1, h, w)``, the
        count of all-saturated groups and the peak over valid object pixels (``(1, h, w)`` each)."""
        cfg = self.cfg
        C = len(cfg.channels)
        merged, invalid_g = [], []
        n_sat = torch.zeros_like(bad_all[:, 0], dtype=torch.float32)
        peak = torch.full_like(n_sat, _LOW)
        for members in cfg.groups:
            num = den = all_sat = any_ok = None
            for k in members:
                e = cfg.exposures[k]
                bad = bad_all[:, k]
                xk = torch.where(bad[:, None], torch.zeros_like(data[:, k]), data[:, k])
                xk = xk * torch.tensor(np.float32(1.0 / e))
                if cfg.dark_of[k] >= 0:
                    j = cfg.dark_of[k]
                    xk = xk - dark[:, j].expand(-1, C, -1, -1)
                    bad = bad | dark_bad[:, j]
                sk = sat[:, k]
                ok = ~bad & ~sk
                w = ok.to(torch.float32) * torch.tensor(np.float32(e))
                xk = xk * w[:, None]
                if num is None:
                    num, den, all_sat, any_ok = xk, w, sk & ~bad, ok
                else:
                    num, den, all_sat, any_ok = num + xk, den + w, all_sat & (sk | bad), any_ok | ok
            n_sat = n_sat + (all_sat & ~any_ok).to(torch.float32)
            inv = den <= 0
            g = num / torch.where(inv, torch.ones_like(den), den)[:, None]
            sel = ~inv if mask is None else (~inv & (mask[:, 0] > 0.5))
            peak = torch.maximum(peak, torch.where(sel, g.amax(1), torch.full_like(den, _LOW)))
            merged.append(g)
            invalid_g.append(inv)
        invalid = invalid_g[0]
        for inv in invalid_g[1:]:
            invalid = invalid | inv
        return merged, invalid, n_sat, peak

    def _separate(self, merged):
        """Per condition: specular and diffuse responses from its merged groups (pair, series or none), and
        a series' specular polarization angle (:attr:`~roughtorch.io.responses.Responses.series_angle`)."""
        spec, diff, angles = [], [], []
        for c, fi in zip(self.cfg.conditions, self._fit_of):
            gs = [merged[i] for i in c["groups"]]
            angles.append(None)
            if c["mode"] == "none":
                spec.append(gs[0])
            elif c["mode"] == "pair":
                par, cross = gs
                spec.append(par - cross)
                diff.append(cross * torch.tensor(np.float32(2)))
            elif fi >= 0:
                out = self.fits[fi](torch.stack(gs, 1))
                spec.append(out["specular"])
                diff.append(out["diffuse"])
                angles[-1] = out["angle"]
            else:
                from .separation import separate_max_min

                st = torch.stack(gs, 1)
                s, d = separate_max_min(st)
                spec.append(s)
                diff.append(d)
                rad = torch.tensor(np.deg2rad(np.asarray(c["angles"], np.float32)))
                angles[-1] = rad[st.argmax(1)]
        return spec, diff, angles

    def _maps_and_errors(self, merged, dark, S, D, angles, view, mask) -> tuple[dict, dict]:
        """The estimator's maps and the standard errors of :func:`uncertainty_channels` (``roughtorch fit``'s:
        the variances of the NaN-free responses; the errors in the estimator's own chain,
        :func:`~roughtorch.uncertainty.estimate_with_errors`, or a cone's
        :func:`~roughtorch.uncertainty.cone.cone_standard_errors` after it).  The caller zeroes the errors
        where the mask is 0 (there the responses are NaN)."""
        from .uncertainty import estimate_with_errors
        from .uncertainty.cone import cone_standard_errors, is_cone_estimator

        S0 = torch.nan_to_num(S, nan=0.0)
        D0 = None if D is None else torch.nan_to_num(D, nan=0.0)
        vs, vd, cs, cd = self.variances(merged, dark, S0, D0, angles)
        if is_cone_estimator(self.estimator):
            maps = self.estimator(S, D, view, mask)
            return maps, cone_standard_errors(self.estimator, S0, D0, view, vs, vd, cs, cd)
        return estimate_with_errors(self.estimator, S, D, view, vs, vd, cs, cd, mask)

    def _model_maps(self, maps, view_vectors, uncertainty=None) -> dict:
        """The ``--model`` outputs (:func:`roughtorch.mapping.apply_mapping`) of the estimator's maps; with
        ``uncertainty`` a roughness standard error above ``NOISY_ROUGHNESS_FRACTION`` of the roughness is not
        confident (flag ``NOISY``, as :func:`roughtorch.model_maps.add_model_maps`)."""
        from .mapping import apply_mapping

        model = self.cfg.model
        keys = ("reflection", "specular_normal", "roughness", "tangent", "mask", "diffuse_normal", "lobe_axis",
                "specular_albedo")
        mm = apply_mapping({k: maps[k] for k in keys if k in maps}, view_vectors, model, self.table)
        brdf = mm[f"brdf_{model}"]
        if maps["specular_albedo"].shape[1] == 1:  # Y capture: the scale is written as R, G, B like the albedo
            brdf = torch.cat([brdf, brdf[:, -1:], brdf[:, -1:]], 1)
        mm[f"brdf_{model}"] = brdf
        if uncertainty is not None:
            from .mapping import MappingReason
            from .uncertainty import NOISY_ROUGHNESS_FRACTION

            rough = maps["roughness"].clamp_min(0.0) * NOISY_ROUGHNESS_FRACTION
            su, sv = (uncertainty[:, self.unc_names.index(k)] for k in ("sigma_u", "sigma_v"))
            noisy = ((su > rough[:, 0]) | (sv > rough[:, 1]))[:, None]
            flag = torch.tensor(int(MappingReason.NOISY), dtype=mm["mapping_reason"].dtype)
            mm["mapping_reason"] = torch.where(noisy, torch.bitwise_or(mm["mapping_reason"], flag),
                                               mm["mapping_reason"])
            mm["mapping_mask"] = torch.where(noisy, torch.zeros_like(mm["mapping_mask"]), mm["mapping_mask"])
        return {k: mm[k] for k in (f"brdf_{model}", "surface_normal", "surface_tangent", "mapping_mask",
                                   "mapping_reason")}

    def forward(self, *inputs: torch.Tensor):
        cfg = self.cfg
        x = dict(zip(self.names, inputs))
        data, sat, nod = self._planes(x["planes"], x["nodata"], x["support"] if cfg.kind == "raw" else x["saturated"])
        finite = torch.isfinite(data).all(2)
        outside = nod & finite
        if cfg.kind == "raw":
            neg = torch.zeros_like(finite)
        else:
            neg = (data < 0).any(2) & finite
        bad_all = ~finite | nod | neg
        n_nonfinite = (~finite).to(torch.float32).sum(1)
        n_outside = outside.to(torch.float32).sum(1)
        n_neg = neg.to(torch.float32).sum(1)
        dark = dark_bad = None
        if cfg.darks:
            # a dark frame's saturation is not used (load_responses ignores it): its no-data flags fill the slot
            dd, _, dn = self._planes(x["dark"], x["dark_nodata"], x["support"] if cfg.kind == "raw" else x["dark_nodata"])
            dark_bad = ~torch.isfinite(dd).all(2) | dn
            dark = torch.where(dark_bad[:, :, None], torch.zeros_like(dd), dd)
        mask = x.get("object_mask")
        merged, invalid, n_sat, peak = self._merge_groups(data, bad_all, sat, dark, dark_bad, mask)
        spec, diff, angles = self._separate(merged)
        nan = torch.tensor(float("nan"))
        S = torch.where(invalid[:, None, None], nan, torch.stack(spec, 1))
        D = torch.where(invalid[:, None, None], nan, torch.stack(diff, 1)) if diff else None
        errors = None
        if self.variances is not None:
            maps, errors = self._maps_and_errors(merged, dark, S, D, angles, x["view_vectors"], mask)
        else:
            maps = self.estimator(S, D, x["view_vectors"], mask)
        if cfg.method != "full":
            maps.pop("lobe_axis", None)
        out = {k: maps[k] for k in self.outputs if k in maps}
        if errors is not None:
            out["uncertainty"] = torch.cat([errors[k] for k in self.unc_names], 1) * (maps["mask"] > 0.5).to(S.dtype)
        if cfg.model is not None:
            out.update(self._model_maps(maps, x["view_vectors"], out.get("uncertainty")))
        out["input_counts"] = torch.stack([n_nonfinite, n_outside, n_neg, n_sat], 1)
        out["peak"] = peak[:, None]
        return tuple(out[k] for k in self.outputs)


class CameraViews(nn.Module):
    """``uv (N, 2)`` float64 pixel coordinates -> unit view vectors ``(N, 3)`` (the capture's camera).

    Examples:
        >>> from roughtorch.calib.camera import OrthographicCamera
        >>> views = CameraViews(OrthographicCamera(4, 4))(torch.tensor([[1.5, 1.5]], dtype=torch.float64))
        >>> views.tolist()
        [[0.0, 0.0, 1.0]]
    """

    def __init__(self, camera: nn.Module) -> None:
        super().__init__()
        self.camera = camera

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        return self.camera.pixel_to_view(uv)


def _example(cfg: PipelineConfig, h: int, w: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    N, a = len(cfg.exposures), cfg.halo
    H, W = h + 2 * a, w + 2 * a
    ex = {"planes": torch.rand(1, N, cfg.in_channels, H, W, generator=g) * (1000.0 if cfg.kind == "raw" else 1.0),
          "nodata": torch.zeros(1, N, H, W), "saturated": torch.zeros(1, N, H, W), "support": torch.ones(1, 1, H, W),
          "dark": torch.zeros(1, len(cfg.darks), max([d["channels"] for d in cfg.darks] or [1]), H, W),
          "dark_nodata": torch.zeros(1, len(cfg.darks), H, W), "view_vectors": torch.zeros(1, 3, h, w),
          "object_mask": torch.ones(1, 1, h, w)}
    ex["view_vectors"][:, 2] = 1.0
    return tuple(ex[k] for k in input_names(cfg))


def _versions() -> dict:
    import onnxruntime

    import onnx

    from . import __version__

    return {"roughtorch": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "numpy": np.__version__, "python": platform.python_version()}


def _mapping_section(capture, model: str, t, channels: dict) -> dict:
    """pipeline.json's ``mapping`` section for ``--model`` (table ``t``); adds the model's maps to ``channels``."""
    from .mapping import MAPPING_REASON_TEXT, MappingReason, brdf_channels

    channels[f"brdf_{model}"] = list(brdf_channels(model, ("R", "G", "B")))  # the spec's albedo channels
    channels.update(surface_normal=["X", "Y", "Z"], surface_tangent=["X", "Y", "Z"], mapping_mask=["Y"])
    leds = capture.lights is not None
    return {"model": model, "table": t.key(), "emitter": t.emitter, "sigma_floor": t.sigma_floor,
            "table_source": t.__dict__.get("source", "given"), "table_file": t.__dict__.get("path"),
            "lights_file": str(capture.lights_file) if leds else None, "table_accuracy": t.accuracy,
            "note": "coverage cone: the continuous-emitter table is used (no cone-specific table)"
            if capture.coverage_deg is not None and not leds else None,
            "reasons": [[int(f), MAPPING_REASON_TEXT[f]] for f in MappingReason]}


def check_camera_views(capture) -> None:
    """Refuse ``capture``'s camera where ``camera.onnx`` would give the runner wrong view vectors: a lens model
    that cannot be inverted at the object's pixels (the capture mask's, else every pixel), as ``roughtorch
    fit`` refuses it (:func:`roughtorch.calib.camera.check_inversion`: CaptureError naming
    ``camera.distortion``), before anything is written.

    Examples:
        >>> from types import SimpleNamespace
        >>> from roughtorch.calib.camera import PinholeCamera
        >>> from roughtorch.errors import CaptureError
        >>> K = [[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]]  # 8x8 pixels, a wide field of view, no mask
        >>> check_camera_views(SimpleNamespace(camera=PinholeCamera(8, 8, K, distortion=[0.2, 0, 0, 0]), mask=None,
        ...                                    path="capture.json"))  # pincushion: invertible everywhere
        >>> try:  # a barrel that peaks before the image's corners
        ...     check_camera_views(SimpleNamespace(camera=PinholeCamera(8, 8, K, distortion=[-0.3, 0, 0, 0]),
        ...                                        mask=None, path="capture.json"))
        ... except CaptureError as e:
        ...     print(e.file, e.field)
        capture.json camera.distortion
    """
    from .calib.camera import check_inversion
    from .io.mask import read_mask

    check_inversion(capture.camera, read_mask(capture), file=str(capture.path))


def export_pipeline(capture, out: str | Path, *, method: str = "auto", series: str = "lstsq",
                    model: str | None = None, tile: int = 256, optimize: bool = True) -> dict:
    """Export ``capture``'s pipeline: ``out/pipeline.onnx``, ``out/camera.onnx`` and ``out/pipeline.json``.

    ``optimize``: run onnxscript's graph optimizer (:mod:`roughtorch.onnx_export`): the example capture's
    ``--model ward`` graph 18106 nodes against 28652 unoptimized, with bit-identical outputs (30473 -> 18613
    for a continuous SH capture with the tolerant no-op rules that are now left out).

    Returns the pipeline.json dict.  Requires onnx and onnxscript (the ``test`` extra).

    Raises:
        ExportError and the errors of :func:`pipeline_config` and :func:`check_camera_views`.
    """
    from .pipeline import output_channels, reason_table

    if int(tile) < 2 or int(tile) % 2:
        raise ExportError(f"--tile: expected an even number of pixels >= 2 (RAW tiles keep the CFA phase), got {tile}")
    cfg = pipeline_config(capture, method, series, model)
    check_camera_views(capture)
    graph = CaptureGraph(cfg, capture).eval()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dim = torch.export.Dim
    h, w = dim("height", min=2), dim("width", min=2)
    a = cfg.halo
    ex = _example(cfg, 6, 10)
    dyn = []
    for name, t in zip(input_names(cfg), ex):
        if name in ("view_vectors", "object_mask") or a == 0:
            dyn.append({t.dim() - 2: h, t.dim() - 1: w})
        else:
            dyn.append({t.dim() - 2: h + 2 * a, t.dim() - 1: w + 2 * a})
    with torch.no_grad():
        program = export_onnx(graph, ex, dynamic_shapes=(tuple(dyn),), input_names=input_names(cfg),
                              output_names=output_names(cfg), opset_version=OPSET, optimize=bool(optimize))
    program.save(str(out / "pipeline.onnx"))
    cam = CameraViews(capture.camera).eval()
    uv = torch.rand(12, 2, dtype=torch.float64) * 4
    with torch.no_grad():
        cprog = export_onnx(cam, (uv,), dynamic_shapes=({0: dim("pixels", min=1)},),
                            input_names=["uv"], output_names=["pixel_view"], opset_version=OPSET)
    cprog.save(str(out / "camera.onnx"))
    channels = {k: list(v) for k, v in output_channels(cfg.method, cfg.has_diffuse).items()}
    mapping = None if model is None else _mapping_section(capture, model, graph.table, channels)
    right_up = [a.tolist() for a in capture.camera.image_axes()]
    shapes = {}
    for name, t in zip(input_names(cfg), ex):
        sh = ["1"] + [str(d) for d in t.shape[1:-2]]
        edge = "" if name in ("view_vectors", "object_mask") or a == 0 else f" + {2 * a}"
        shapes[name] = sh + [f"h{edge}", f"w{edge}"]
    spec = {
        "format": PIPELINE_FORMAT,
        "graph": "pipeline.onnx",
        "camera_graph": {"file": "camera.onnx", "inputs": {"uv": ["pixels", 2]}, "outputs": {"pixel_view": ["pixels", 3]},
                         "dtype": "float64", "note": "uv = (column, row) pixel coordinates; cast view to float32"},
        "inputs": {k: {"shape": v, "dtype": "float32"} for k, v in shapes.items()},
        "outputs": output_names(cfg),
        "channels": channels,
        "tile": int(tile),
        "halo": a,
        "opset": OPSET,
        "config": asdict(cfg),
        "capture": {"setup": capture.setup, "camera": capture.manifest.get("camera"),
                    "patterns": capture.pattern_set.names, "coverage_deg": capture.coverage_deg,
                    "lights": None if capture.lights is None else {
                        "file": capture.manifest.get("lights"), "count": len(capture.lights),
                        "sha256": hashlib.sha256(capture.lights_file.read_bytes()).hexdigest()},
                    "dark": capture.manifest.get("dark"), "mask": capture.mask is not None,
                    "warnings": list(capture.warnings)},
        "reasons": reason_table().to_json(),
        "input_counts": list(COUNT_NAMES),
        "right_up": right_up,
        "mapping": mapping,
        "uncertainty": _uncertainty_note(capture, cfg, graph, channels),  # adds to the channels above
        "versions": _versions(),
    }
    from .io.atomic import atomic_write

    atomic_write(out / "pipeline.json", (json.dumps(spec, indent=1) + "\n").encode())
    return spec


def _uncertainty_note(capture, cfg: PipelineConfig, graph: CaptureGraph, channels: dict) -> dict:
    """The report's ``uncertainty`` section for the runner (that of ``roughtorch fit`` but the medians, which
    the runner adds from the map); not written, with the fit's reason, when the capture has no noise model.
    Adds the ``uncertainty`` channels to ``channels`` when written."""
    from .uncertainty import uncertainty_support
    from .uncertainty.graph import variance_notes

    if cfg.noise is None:
        return {"written": False, "why": uncertainty_support(capture)}
    from .uncertainty import NOISY_ROUGHNESS_FRACTION, UNCERTAINTY_UNITS
    from .uncertainty.cone import is_cone_estimator

    names = list(graph.unc_names)
    channels["uncertainty"] = names
    return {"written": True,  # in the estimator's chain (estimate_with_errors), a cone's after it (_maps_and_errors)
            "computed_with_maps": not is_cone_estimator(graph.estimator),
            "noise": None if capture.noise is None else capture.noise.to_dict(),
            "per_image_noise": sum(e.noise is not None for e in capture.images), "channels": names,
            "units": dict(UNCERTAINTY_UNITS), "notes": variance_notes(capture, cfg.series),
            "noisy_roughness_fraction": NOISY_ROUGHNESS_FRACTION if cfg.model is not None else None}
