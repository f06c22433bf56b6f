"""Angles between directions: the stable angle of two vectors, LED spacing and the roughness it resolves.

The angle of two vectors is computed as ``atan2(|a x b|, a . b)``, accurate at every angle (``acos`` of the
dot product loses half the digits near 0 and pi).  The spacing of an LED layout is the angle from each LED to
its nearest neighbour; the roughness it resolves follows the sampling argument of Ghosh et al. 2009, §5.3.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * R. Ramamoorthi, P. Hanrahan. "Frequency Space Environment Map Rendering". SIGGRAPH 2002 ([RH02]).
    * W. Kahan. "How Futile are Mindless Assessments of Roundoff in Floating-Point Computation?", 2006
      (the ``atan2`` form of the angle between vectors).
"""
from __future__ import annotations

import math

import torch

from ..errors import CalibrationError

__all__ = ["angle_between", "nearest_neighbour_angles", "resolvable_roughness"]


def angle_between(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Angle (radians, in ``[0, pi]``) between the vectors ``a`` and ``b`` along ``dim`` (size 3).

    Args:
        a, b: broadcastable tensors with 3-vectors along ``dim`` (need not be unit).

    Returns:
        The broadcast shape without ``dim``, in ``a``'s dtype.

    Examples:
        >>> x, y = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 0.0])
        >>> round(math.degrees(float(angle_between(x, y))), 4)
        45.0
        >>> float(angle_between(x, x))
        0.0
    """
    return torch.atan2(torch.linalg.cross(a, b, dim=dim).norm(dim=dim), (a * b).sum(dim))


def nearest_neighbour_angles(directions: torch.Tensor) -> torch.Tensor:
    """Angle (radians) from each LED to its nearest neighbour, ``(N,)`` float64.

    Args:
        directions: ``(N, 3)`` LED directions, ``N >= 2`` (normalised here).

    Raises:
        CalibrationError: fewer than 2 LEDs.

    Examples:
        >>> d = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
        >>> [round(math.degrees(a), 9) for a in nearest_neighbour_angles(d).tolist()]
        [90.0, 90.0, 90.0]
    """
    d = torch.as_tensor(directions, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    if d.shape[0] < 2:
        raise CalibrationError("nearest-neighbour spacing needs at least 2 LEDs")
    c = (d @ d.T).clamp(-1, 1)
    c.fill_diagonal_(-2.0)
    # stable small angles: 2 asin(|a - b| / 2)
    idx = c.argmax(dim=1)
    return 2 * torch.asin(((d - d[idx]).norm(dim=-1) / 2).clamp(max=1.0))


def resolvable_roughness(spacing: float) -> float:
    """Smallest model-independent roughness sigma an LED stage of nearest-neighbour ``spacing`` (radians)
    resolves, after paper §5.3: the ring of ``2 pi / spacing`` LEDs resolves SH order ``F_max = pi / spacing``;
    a BRDF over a hemisphere halves it, ``F = pi / (2 spacing)``, and ``sigma ~ 1 / F`` [RH02], so
    ``sigma_min = 2 spacing / pi`` (18 degrees -> 0.2, the paper's value).

    Examples:
        >>> round(resolvable_roughness(math.radians(18)), 12)
        0.2
    """
    return 2.0 * float(spacing) / math.pi
