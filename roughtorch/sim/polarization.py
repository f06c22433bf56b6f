"""Polarization model of the simulated camera (capture spec "Polarization").

With diffuse response ``D`` (depolarised, its full intensity without a camera polarizer) and specular
response ``S`` (keeps the emitter's linear polarization, specular polarization angle ``phi_s``), a linear
polarizer at angle ``theta`` in front of the camera sees (Malus' law; the diffuse half passes any angle)

    I(theta) = D/2 + S (cos^2(theta - phi_s) + sin^2(theta - phi_s) / extinction)

so ``phi_s = 0`` means *parallel* at ``theta = 0`` and *cross* at ``theta = 90 deg``:

    parallel = D/2 + S,   cross = D/2 + S / extinction   (ideal polarizer: extinction = inf, cross = D/2),
    none     = D + S      (no camera polarizer).

``extinction`` is the polarizer's extinction ratio (transmission of the aligned over the crossed state).

References:
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
"""
from __future__ import annotations

import math

import torch

from ..errors import RoughtorchError

__all__ = ["polarized_image"]


def _leak(extinction: float | None) -> float:
    if extinction is None or extinction == math.inf:
        return 0.0
    if not (extinction >= 1.0):
        raise RoughtorchError(f"extinction ratio: expected a number >= 1 (or None for an ideal polarizer), got {extinction!r}")
    return 1.0 / float(extinction)


def polarized_image(
    diffuse: torch.Tensor,
    specular: torch.Tensor,
    polarization: str | float,
    extinction: float | None = None,
    phi_s: float | torch.Tensor = 0.0,
) -> torch.Tensor:
    """Image seen through the camera polarizer (module docstring).

    Args:
        diffuse, specular: ``D`` and ``S``, same shape (e.g. ``(C, H, W)``).
        polarization: ``"cross"``, ``"parallel"``, ``"none"``, or the polarizer angle in **degrees** (0 = parallel).
        extinction: extinction ratio (>= 1) or None for an ideal polarizer.
        phi_s: specular polarization angle in radians (number or tensor broadcasting against the images).

    Examples:
        >>> D, S = torch.tensor([0.4]), torch.tensor([0.3])
        >>> [round(polarized_image(D, S, p).item(), 6) for p in ("parallel", "cross", "none")]  # D/2+S, D/2, D+S
        [0.5, 0.2, 0.7]
        >>> round(polarized_image(D, S, 45.0).item(), 6)  # D/2 + S cos^2(45 deg)
        0.35
        >>> round(polarized_image(D, S, "cross", extinction=100).item(), 6)  # D/2 + S / extinction
        0.203
    """
    leak = _leak(extinction)
    if polarization == "none":
        return diffuse + specular
    if polarization == "parallel" and isinstance(phi_s, (int, float)) and phi_s == 0:
        return 0.5 * diffuse + specular
    if polarization == "cross" and isinstance(phi_s, (int, float)) and phi_s == 0:
        return 0.5 * diffuse + leak * specular
    if polarization == "parallel":
        theta = 0.0
    elif polarization == "cross":
        theta = math.pi / 2
    elif isinstance(polarization, (int, float)) and not isinstance(polarization, bool) and math.isfinite(polarization):
        theta = math.radians(float(polarization))
    else:
        raise RoughtorchError(f"polarization: expected 'cross', 'parallel', 'none' or an angle in degrees, got {polarization!r}")
    phi = torch.as_tensor(phi_s, dtype=specular.dtype, device=specular.device)
    c2 = torch.cos(theta - phi) ** 2
    return 0.5 * diffuse + specular * (c2 + leak * (1 - c2))
