"""The small inputs of :mod:`roughtorch.uncertainty`'s examples: one lobe's unknowns and responses, and a
tiny noisy simulated capture (one line instead of the recipe in every docstring).

The lobe: mean direction ``(0, 0, 0.95)``, covariance ``diag(0.04, 0.01, .)``, so at normal view
``sigma_u = 0.2`` and ``sigma_v = 0.1`` (Ghosh et al. 2009, eqs. 3-8).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["example_capture_responses", "example_limited_lobe", "example_lobe", "example_unknowns"]


def example_unknowns() -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
    """The lobe's 9 unknowns ``x (1, 9, 1)`` (:data:`roughtorch.moments.UNKNOWNS` order, float64) and the
    normal view ``v`` as a tuple of three ``(1, 1)`` rows.

    Example:
        >>> x, v = example_unknowns()
        >>> x.flatten().tolist(), [float(c) for c in v]
        ([0.0, 0.0, 0.95, 0.04, 0.01, 0.95, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    """
    x = torch.tensor([0.0, 0.0, 0.95, 0.04, 0.01, 0.95, 0.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 9, 1)
    z = torch.zeros(1, 1, dtype=torch.float64)
    return x, (z, z, z + 1.0)


def example_lobe(size: int = 2):
    """``(estimator, specular, view)``: the 9 SH :class:`~roughtorch.estimator.Estimator`, the lobe's exact
    responses ``(1, 9, 3, size, size)`` (every pixel and channel alike) and the normal view
    ``(1, 3, size, size)``, float64.

    Example:
        >>> est, spec, view = example_lobe()
        >>> est.method, tuple(spec.shape), tuple(view.shape)
        ('full', (1, 9, 3, 2, 2), (1, 3, 2, 2))
    """
    from ..estimator import Estimator
    from ..moments import responses_from_moments
    from ..patterns import SH_9, PatternSet

    m1 = torch.tensor([0.0, 0.0, 0.95], dtype=torch.float64)
    m2 = torch.diag(torch.tensor([0.04, 0.01, 0.95], dtype=torch.float64))
    one = responses_from_moments(PatternSet.from_specs(SH_9), torch.tensor(1.0, dtype=torch.float64), m1, m2)
    spec = one.reshape(1, 9, 1, 1, 1).expand(1, 9, 3, size, size).contiguous()
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, size, size)
    return Estimator(SH_9), spec, view


def example_limited_lobe(size: int = 2):
    """``(estimator, specular, view)`` of :func:`example_lobe` under the limited set of eq. 9 (``LIMITED_7``,
    the ``limited`` method): responses ``(1, 7, 3, size, size)``, float64.

    Example:
        >>> est, spec, view = example_limited_lobe()
        >>> est.method, tuple(spec.shape)
        ('limited', (1, 7, 3, 2, 2))
    """
    from ..estimator import Estimator
    from ..moments import responses_from_moments
    from ..patterns import LIMITED_7, PatternSet

    m1 = torch.tensor([0.0, 0.0, 0.95], dtype=torch.float64)
    m2 = torch.diag(torch.tensor([0.04, 0.01, 0.95], dtype=torch.float64))
    one = responses_from_moments(PatternSet.from_specs(LIMITED_7), torch.tensor(1.0, dtype=torch.float64), m1, m2)
    spec = one.reshape(1, 7, 1, 1, 1).expand(1, 7, 3, size, size).contiguous()
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, size, size)
    return Estimator(LIMITED_7, "limited"), spec, view


def example_capture_responses(size: int = 4):
    """``(capture, responses)``: a ``size``-pixel Ward plane under the 9 SH conditions, cross/parallel pairs,
    with the simulator's default camera noise (so ``capture.json`` carries a ``noise`` block), written to a
    temporary folder, loaded and decoded.

    Example:
        >>> capture, responses = example_capture_responses()
        >>> capture.noise is not None, responses.specular.shape
        (True, (9, 3, 4, 4))
    """
    import tempfile

    from ..io.capture import load_capture
    from ..io.responses import load_responses
    from ..sim import CameraNoise, QuadratureRule, plane_scene, simulate_capture
    from ..sim.capture_writer import write_capture

    sim = simulate_capture(plane_scene(size), noise=CameraNoise(), rule=QuadratureRule(16, 32))
    capture = load_capture(write_capture(sim, tempfile.mkdtemp(), ground_truth=False))
    return capture, load_responses(capture)
