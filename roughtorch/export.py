"""ONNX export of the composed estimator (``torch.onnx.export(..., dynamo=True)``, dynamic H and W).

The exported graph takes ``specular (B, P, C, H, W)``, ``diffuse (B, P, C, H, W)`` and ``view (B, 3, H, W)``
(float32) and returns the maps in :data:`OUTPUT_NAMES` order.  It runs with onnxruntime on machines
without torch (see ``onnx/run_onnx.py``).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from .estimator import Estimator
from .patterns import PatternSet

__all__ = ["OUTPUT_NAMES", "EstimatorGraph", "export_estimator", "freeze_operators"]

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


def freeze_operators(estimator: Estimator, channels: int, dtype: torch.dtype = torch.float32) -> Estimator:
    """Compute ``estimator``'s fused moment operators for ``channels`` now, so that tracing sees constants.

    The estimator builds its ``(K, P*C)`` operators per call from float64 buffers (``Tensor.tolist`` on the
    way), which ``torch.export`` cannot trace (a data-dependent guard).  Exported graphs hold them as
    constants instead; the values are the ones the eager estimator uses.  Returns ``estimator``.
    """
    frozen = {(channels, dtype): estimator._operators(channels, dtype)}

    def operators(C: int, dt: torch.dtype):
        return frozen[(C, dt)] if (C, dt) in frozen else type(estimator)._operators(estimator, C, dt)

    estimator._operators = operators  # instance attribute: shadows the method for this estimator only
    return estimator


class EstimatorGraph(nn.Module):
    """An :class:`Estimator` with positional inputs and a tuple of outputs, for export."""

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
    est = freeze_operators(Estimator(patterns, method, **estimator_kwargs).eval(), channels)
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
    program = torch.onnx.export(
        graph,
        (spec, diff, view),
        dynamo=True,
        dynamic_shapes=dynamic,
        input_names=["specular", "diffuse", "view"],
        output_names=list(OUTPUT_NAMES),
    )
    program.save(str(path))
    return path
