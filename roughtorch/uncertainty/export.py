"""ONNX export of the standard errors (closed-form Jacobians: elementwise ops and matrix products)."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from ..estimator import Estimator
from ..onnx_export import export_onnx
from .propagate import standard_errors

__all__ = ["SpecularErrorsGraph", "StandardErrorsGraph", "export_standard_errors"]


class StandardErrorsGraph(nn.Module):
    """Exportable form of :class:`~roughtorch.uncertainty.StandardErrors` (five required inputs, one
    ``(B, K, H, W)`` output in :func:`~roughtorch.uncertainty.output_names` order).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> est, spec, view = example_lobe()  # SH_9; sigma_u = 0.2, sigma_v = 0.1 at normal view; (1, 9, 3, 2, 2)
        >>> var = torch.full_like(spec, 1e-6)
        >>> out = StandardErrorsGraph(est)(spec, spec, view, var, var)  # with diffuse responses: 7 channels
        >>> out.shape
        torch.Size([1, 7, 2, 2])
    """

    def __init__(self, estimator: Estimator) -> None:
        super().__init__()
        self.estimator = estimator

    def forward(self, specular: Tensor, diffuse: Tensor, view: Tensor, var_specular: Tensor,
                var_diffuse: Tensor) -> Tensor:
        se = standard_errors(self.estimator, specular, diffuse, view, var_specular, var_diffuse)
        return torch.cat(list(se.values()), 1)


class SpecularErrorsGraph(StandardErrorsGraph):
    """:class:`StandardErrorsGraph` of an estimator without diffuse moments: inputs ``specular, view,
    var_specular``.

    Examples:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> est, spec, view = example_lobe()  # SH_9; sigma_u = 0.2, sigma_v = 0.1 at normal view; (1, 9, 3, 2, 2)
        >>> out = SpecularErrorsGraph(est)(spec, view, torch.full_like(spec, 1e-6))
        >>> out.shape, torch.equal(out, torch.cat(list(standard_errors(est, spec, None, view, torch.full_like(spec, 1e-6)).values()), 1))
        (torch.Size([1, 5, 2, 2]), True)
    """

    def forward(self, specular: Tensor, view: Tensor, var_specular: Tensor) -> Tensor:  # type: ignore[override]
        se = standard_errors(self.estimator, specular, None, view, var_specular)
        return torch.cat(list(se.values()), 1)


def export_standard_errors(path, patterns, method: str = "full", *, channels: int = 3,
                           example_size: tuple[int, int] = (8, 8), **estimator_options):
    """Export a method's standard errors to ONNX (dynamo; dynamic batch, H and W).

    Inputs as :class:`StandardErrorsGraph` (or :class:`SpecularErrorsGraph` without diffuse moments; shapes as :func:`~roughtorch.uncertainty.standard_errors`);
    output ``standard_errors`` ``(B, K, H, W)`` in :func:`~roughtorch.uncertainty.output_names` order (7
    channels for ``full`` with diffuse moments).  ``estimator_options`` go to
    :class:`~roughtorch.estimator.Estimator` (``tangent="projection"`` does not export: its row is autodiff).

    Raises:
        PatternSetError: the pattern set does not support ``method``.
    """
    from pathlib import Path

    est = Estimator(patterns, method, **estimator_options)
    with_diffuse = est.diffuse_solver is not None
    graph = (StandardErrorsGraph(est) if with_diffuse else SpecularErrorsGraph(est)).eval()
    P = len(est.patterns)
    H, W = example_size
    g = torch.Generator().manual_seed(0)
    spec = torch.rand(2, P, channels, H, W, generator=g)
    diff = torch.rand(2, P, channels, H, W, generator=g)
    view = torch.zeros(2, 3, H, W)
    view[:, 2] = 1.0
    var = torch.full_like(spec, 1e-5)
    dim = torch.export.Dim
    b, h, w = dim("batch", min=1), dim("height", min=1), dim("width", min=1)
    r5, r4 = {0: b, 3: h, 4: w}, {0: b, 2: h, 3: w}
    if with_diffuse:
        args, shapes = (spec, diff, view, var, var.clone()), (r5, r5, r4, r5, r5)
        names = ["specular", "diffuse", "view", "var_specular", "var_diffuse"]
    else:
        args, shapes, names = (spec, view, var), (r5, r4, r5), ["specular", "view", "var_specular"]
    program = export_onnx(graph, args, dynamic_shapes=shapes, input_names=names, output_names=["standard_errors"])
    path = Path(path)
    program.save(str(path))
    return path
