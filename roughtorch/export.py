"""ONNX export of the composed estimator and of the model mapping (``torch.onnx.export(..., dynamo=True)``,
dynamic batch, H and W).

The estimator graph takes ``specular (B, P, C, H, W)``, ``diffuse (B, P, C, H, W)`` and ``view (B, 3, H, W)``
(float32) and returns the maps in :data:`OUTPUT_NAMES` order.  The mapping graph (:class:`MappingModule`)
takes the full method's maps and returns :data:`MAPPING_OUTPUTS`.  Both run with onnxruntime on machines
without torch (see ``onnx/run_onnx.py``).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from .errors import RoughtorchError
from .estimator import Estimator
from .mapping import (
    MappingTable,
    check_model,
    get_table,
    inverse_table,
    map_pixels,
    parameter_rows,
    pixels_to_image,
    specular_scale,
)
from .onnx_export import export_onnx
from .patterns import PatternSet
from .statistics import safe_normalize

__all__ = [
    "MAPPING_OUTPUTS",
    "OUTPUT_NAMES",
    "EstimatorGraph",
    "MappingModule",
    "export_estimator",
    "export_mapping",
]

OUTPUT_NAMES: tuple[str, ...] = (
    "diffuse_albedo",
    "diffuse_normal",
    "specular_albedo",
    "reflection",
    "specular_normal",
    "roughness",
    "tangent",
    "mask",
    "reason",
)


class EstimatorGraph(nn.Module):
    """An :class:`Estimator` with positional inputs and a tuple of outputs, for export.

    Examples:
        >>> from roughtorch.patterns import SH_9
        >>> graph = EstimatorGraph(Estimator(PatternSet.from_specs(SH_9), "full"))
        >>> view = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> out = graph(torch.rand(1, 9, 1, 2, 2), torch.rand(1, 9, 1, 2, 2), view)  # (B, P, C, H, W) responses
        >>> len(out) == len(OUTPUT_NAMES), tuple(out[OUTPUT_NAMES.index("roughness")].shape)
        (True, (1, 2, 2, 2))
    """

    def __init__(self, estimator: Estimator, with_diffuse: bool = True) -> None:
        super().__init__()
        self.estimator = estimator
        self.with_diffuse = with_diffuse

    def forward(self, specular: torch.Tensor, diffuse: torch.Tensor, view: torch.Tensor):
        out = self.estimator(specular, diffuse if self.with_diffuse else None, view)
        return tuple(out[k] for k in OUTPUT_NAMES)


def export_estimator(
    path: str | Path,
    patterns: PatternSet | Sequence,
    method: str = "auto",
    *,
    channels: int = 3,
    example_size: tuple[int, int] = (8, 8),
    **estimator_kwargs,
) -> Path:
    """Export the estimator for ``patterns`` to ``path`` (ONNX, dynamic batch, H and W).

    Requires the ``onnx`` and ``onnxscript`` packages (the ``test`` extra).
    """
    est = Estimator(patterns, method, **estimator_kwargs).eval()
    graph = EstimatorGraph(est).eval()
    P = len(est.patterns)
    H, W = example_size
    spec = torch.rand(2, P, channels, H, W)
    diff = torch.rand(2, P, channels, H, W)
    view = torch.zeros(2, 3, H, W)
    view[:, 2] = 1.0
    dim = torch.export.Dim
    b, h, w = dim("batch", min=1), dim("height", min=1), dim("width", min=1)
    dynamic = ({0: b, 3: h, 4: w}, {0: b, 3: h, 4: w}, {0: b, 2: h, 3: w})
    path = Path(path)
    program = export_onnx(
        graph,
        (spec, diff, view),
        dynamic_shapes=dynamic,
        input_names=["specular", "diffuse", "view"],
        output_names=list(OUTPUT_NAMES),
    )
    program.save(str(path))
    return path


MAPPING_OUTPUTS = ("params", "surface_normal", "surface_tangent", "mapping_mask", "mapping_reason")
"""Output order of :class:`MappingModule`."""


class MappingModule(nn.Module):
    """The exportable mapping (tensors in, tensors out) for the full method's maps.

    ``forward(reflection, specular_normal, roughness, tangent, lobe_axis, view, mask[, specular_albedo])``
    with ``(B, 3, H, W)`` vectors, ``roughness (B, 2, H, W)``, ``mask (B, 1, H, W)`` and optionally the
    estimator's ``specular_albedo (B, C, H, W)`` returns the tuple :data:`MAPPING_OUTPUTS`: ``params (B, P, H,
    W)`` (``MODELS[model].params``; with ``specular_albedo``: ``(B, P + C, H, W)``, the model's specular scale
    per channel following, :func:`roughtorch.mapping.specular_scale`), ``surface_normal``,
    ``surface_tangent (B, 3, H, W)``, ``mapping_mask (B, 1, H, W)`` (1: confident) and ``mapping_reason``
    ``(B, 1, H, W)`` int32.  Equal to :func:`roughtorch.mapping.apply_mapping` without a diffuse normal (the lobe axis makes it
    unnecessary); the tables are graph constants; the graph is one inverse-table lookup (the start) then
    ``iterations`` Newton steps of 2 single-gather lookups each.  On the shipped Ward table's round trip
    (200 points, view <= 60 deg) 2 steps give alpha error 0.24 % median / 1.2 % p95 and tangent 0.7 deg p95,
    10 steps 0.23 % / 1.06 % and 0.37 deg (apply_mapping's default).

    Examples:
        >>> from roughtorch.examples import example_lobe_maps
        >>> maps, view = example_lobe_maps()  # isotropic Ward, alpha 0.2, seen along the normal: exact moments
        >>> keys = ("reflection", "specular_normal", "roughness", "tangent", "lobe_axis")
        >>> params, normal, tangent, confident, reason = MappingModule("ward")(*(maps[k] for k in keys), view,
        ...                                                                    maps["mask"])
        >>> [round(v, 2) for v in params.flatten().tolist()], confident.item()  # alpha_u, alpha_v
        ([0.2, 0.2], 1.0)
    """

    def __init__(self, model: str, table: MappingTable | None = None, iterations: int = 2,
                 max_spread: float = 0.05, max_residual: float = 0.02) -> None:
        super().__init__()
        check_model(model)
        self.model = model
        self.table = table if table is not None else get_table(model)
        if self.table.model != model:
            raise RoughtorchError(f"table: built for {self.table.model!r}, expected {model!r}")
        self.iterations = int(iterations)
        self.max_spread, self.max_residual = float(max_spread), float(max_residual)
        inverse_table(self.table)  # built (or read from the cache) now, not while tracing

    def forward(self, reflection, specular_normal, roughness, tangent, lobe_axis, view, mask, specular_albedo=None):
        B, _, H, W = roughness.shape
        dt = roughness.dtype

        def flat(x, k):
            return x.permute(0, 2, 3, 1).reshape(-1, k)

        r, _ = safe_normalize(flat(reflection, 3))
        ns, _ = safe_normalize(flat(specular_normal, 3))
        v, _ = safe_normalize(flat(view.expand(B, 3, H, W), 3))
        out = map_pixels(self.table, r, ns, v, flat(tangent, 3), flat(roughness[:, 0:1], 1)[:, 0],
                         flat(roughness[:, 1:2], 1)[:, 0], lobe_axis=flat(lobe_axis, 3),
                         input_mask=flat(mask, 1)[:, 0], iterations=self.iterations,
                         max_spread=self.max_spread, max_residual=self.max_residual)

        def img(x):
            return pixels_to_image(x, B, H, W, dt)

        params = img(parameter_rows(self.model, out))
        if specular_albedo is not None:
            scale = specular_scale(specular_albedo, out["albedo_factor"].reshape(B, H, W, 1).permute(0, 3, 1, 2))
            params = torch.cat([params, scale.to(dt)], 1)
        return (params, img(out["normal"]), img(out["tangent"]),
                img(out["confident"].to(dt)), out["reason"].reshape(B, H, W, 1).permute(0, 3, 1, 2))


def export_mapping(path, model: str, table: MappingTable | None = None, iterations: int = 2,
                   example_size: tuple[int, int] = (4, 5), albedo_channels: int = 3) -> Path:
    """Export :class:`MappingModule` to ONNX (``torch.onnx.export(dynamo=True)``, dynamic batch, H and W).

    Inputs ``reflection, specular_normal, roughness, tangent, lobe_axis, view, mask`` and, unless
    ``albedo_channels=0``, ``specular_albedo (B, albedo_channels, H, W)`` (then ``params`` carries the
    specular scale per channel)."""
    mod = MappingModule(model, table, iterations).eval()
    H, W = example_size
    g = torch.Generator().manual_seed(0)
    vec = lambda: torch.nn.functional.normalize(torch.randn(2, 3, H, W, generator=g), dim=1)
    ex = (vec(), vec(), torch.rand(2, 2, H, W, generator=g), vec(), vec(), vec(), torch.ones(2, 1, H, W))
    names = ["reflection", "specular_normal", "roughness", "tangent", "lobe_axis", "view", "mask"]
    if albedo_channels:
        ex = (*ex, torch.rand(2, albedo_channels, H, W, generator=g))
        names.append("specular_albedo")
    dim = torch.export.Dim
    b, h, w = dim("batch", min=1), dim("height", min=1), dim("width", min=1)
    dyn = tuple({0: b, 2: h, 3: w} for _ in ex)
    program = export_onnx(mod, ex, dynamic_shapes=dyn, input_names=names, output_names=list(MAPPING_OUTPUTS))
    path = Path(path)
    program.save(str(path))
    return path

