"""Diffuse-specular separation by polarization (Ma et al. 2007; paper §5.1).

Model (capture spec): with an ideal polarizer, ``parallel = D/2 + S`` and ``cross = D/2`` for diffuse ``D``
and specular ``S``.  Hence::

    S = parallel - cross,      D = 2 cross.                                        (pair)

A camera polarizer at angle ``theta`` (0 = parallel, 90 deg = cross) sees, by Malus' law,
``I(theta) = D/2 + S cos^2(theta - phi) = a + b cos 2(theta - phi)`` with ``a = (D + S)/2``, ``b = S/2``
(``phi`` is the polarization angle of the specular reflection, 0 for an ideal parallel set-up).  A series of
>= 3 angles is fitted per pixel by linear least squares in ``(a, p, q)``,
``I = a + p cos 2theta + q sin 2theta``, ``b = sqrt(p^2 + q^2)``, ``phi = atan2(q, p) / 2``; then
``S = 2 b`` and ``D = 2 (a - b)``.  The paper's estimate (max and min over the discrete angles as parallel
and cross) is :func:`separate_max_min`.  An unpolarized capture (``none``) is treated as specular only.

Images are ``(B, ..., H, W)``; the angle axis of a series is ``dim=1``: ``(B, K, ..., H, W)``.

References:
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from ._float64 import Float64Module
from .errors import ShapeError
from .statistics import safe_atan2, safe_sqrt

__all__ = [
    "separate_pair",
    "SeparatePair",
    "fit_polarizer_series",
    "PolarizerSeriesFit",
    "separate_max_min",
]


def separate_pair(parallel: torch.Tensor, cross: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(specular, diffuse) = (parallel - cross, 2 cross)`` for same-shaped tensors.

    Examples:
        >>> # parallel = D/2 + S, cross = D/2
        >>> specular, diffuse = separate_pair(torch.tensor([0.9]), torch.tensor([0.25]))
        >>> specular, diffuse
        (tensor([0.6500]), tensor([0.5000]))
    """
    if parallel.shape != cross.shape:
        raise ShapeError(f"parallel {tuple(parallel.shape)} and cross {tuple(cross.shape)} must have the same shape")
    return parallel - cross, 2.0 * cross


class SeparatePair(nn.Module):
    """Module form of :func:`separate_pair`.

    Examples:
        >>> SeparatePair()(torch.tensor([0.9]), torch.tensor([0.25]))
        (tensor([0.6500]), tensor([0.5000]))
    """

    def forward(self, parallel: torch.Tensor, cross: torch.Tensor):
        return separate_pair(parallel, cross)


def _series_operator(angles_rad: torch.Tensor) -> torch.Tensor:
    X = torch.stack([torch.ones_like(angles_rad), torch.cos(2 * angles_rad), torch.sin(2 * angles_rad)], -1)
    return torch.linalg.pinv(X)  # (3, K)


class PolarizerSeriesFit(Float64Module):
    """Least-squares fit of ``a + b cos 2(theta - phi)`` to a series of polarizer angles (degrees).

    Args:
        angles_deg: the camera polarizer angles, at least 3 distinct modulo 180 degrees.

    ``forward(series (B, K, ...))`` returns a dict with ``specular`` ``2b``, ``diffuse`` ``2(a - b)``,
    ``angle`` ``phi`` in radians folded to (-pi/2, pi/2], and ``residual`` (RMS misfit per pixel).

    Examples:
        >>> fit = PolarizerSeriesFit([0.0, 60.0, 120.0])
        >>> out = fit(torch.full((1, 3, 1, 2, 2), 0.5, dtype=torch.float64))  # unpolarized: no specular
        >>> float(out['specular'].abs().max()), float(out['diffuse'].mean())
        (1.1102230246251565e-16, 0.9999999999999999)
    """

    def __init__(self, angles_deg: Sequence[float]) -> None:
        super().__init__()
        ang = torch.as_tensor([float(a) for a in angles_deg], dtype=torch.float64)
        folded = torch.remainder(ang, 180.0)
        if ang.numel() < 3 or torch.unique(torch.round(folded * 1e6)).numel() < 3:
            raise ShapeError(
                f"polarizer series: expected at least 3 distinct angles modulo 180 degrees, got {list(angles_deg)}"
            )
        rad = ang * (math.pi / 180.0)
        self.register_buffer("operator", _series_operator(rad))
        self.register_buffer(
            "basis", torch.stack([torch.ones_like(rad), torch.cos(2 * rad), torch.sin(2 * rad)], -1)
        )

    def forward(self, series: torch.Tensor) -> dict[str, torch.Tensor]:
        K = self.operator.shape[1]
        if series.dim() < 2 or series.shape[1] != K:
            raise ShapeError(f"polarizer series: expected (B, {K}, ...), got {tuple(series.shape)}")
        op = self.operator.to(series)
        coef = torch.einsum("jk,bk...->bj...", op, series)
        a, p, q = coef[:, 0], coef[:, 1], coef[:, 2]
        b = safe_sqrt(p * p + q * q)
        fit = torch.einsum("kj,bj...->bk...", self.basis.to(series), coef)
        resid = torch.sqrt(((series - fit) ** 2).mean(1))
        return {
            "specular": 2.0 * b,
            "diffuse": 2.0 * (a - b),
            "angle": 0.5 * safe_atan2(q, p),
            "residual": resid,
        }


def fit_polarizer_series(series: torch.Tensor, angles_deg: Sequence[float]) -> dict[str, torch.Tensor]:
    """Function form of :class:`PolarizerSeriesFit`.

    Examples:
        >>> theta = torch.tensor([0.0, 45.0, 90.0, 135.0], dtype=torch.float64)
        >>> D, S = 0.5, 0.3  # I(theta) = D/2 + S cos^2(theta)
        >>> series = (D / 2 + S * torch.cos(torch.deg2rad(theta)) ** 2).reshape(1, 4, 1, 1, 1)
        >>> fit = fit_polarizer_series(series, theta.tolist())
        >>> round(float(fit['specular']), 9), round(float(fit['diffuse']), 9)
        (0.3, 0.5)
    """
    return PolarizerSeriesFit(angles_deg).to(series.device)(series)


def separate_max_min(series: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's separation: max over angles as parallel, min as cross (``dim=1``) -> ``(S, D)``.

    Examples:
        >>> series = torch.tensor([[0.25, 0.4, 0.9, 0.4]]).reshape(1, 4, 1)
        >>> separate_max_min(series)
        (tensor([[0.6500]]), tensor([[0.5000]]))
    """
    hi = series.amax(1)
    lo = series.amin(1)
    return separate_pair(hi, lo)
