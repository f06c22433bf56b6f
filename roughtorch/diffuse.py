"""Diffuse albedo and normals from first-order moments (Ma et al. 2007).

For a Lambertian reflectance ``rho/pi max(0, n . w)`` over the whole sphere, ``M0 = rho``,
``M1 = (2/3) rho n`` and ``M2 = (rho/4)(I + n n^T)``: the zeroth moment is the albedo and the
normalised first moment is the normal, exactly.  Per-channel normals differ for translucent materials
(Ma et al.'s hybrid normals); the luminance normal uses Rec. 709 weights of the channel moments.
"""
from __future__ import annotations

import torch
from torch import nn

from .statistics import luminance, safe_normalize

__all__ = ["diffuse_maps", "DiffuseMaps"]


def diffuse_maps(m0: torch.Tensor, m1: torch.Tensor) -> dict[str, torch.Tensor]:
    """Diffuse maps from channel moments.

    Args:
        m0: ``(B, C, H, W)`` zeroth moments of the diffuse responses.
        m1: ``(B, C, H, W, 3)`` first moments.

    Returns:
        ``albedo (B, C, H, W)``, ``normal (B, H, W, 3)`` (luminance), ``normals (B, C, H, W, 3)`` (per
        channel), ``valid (B, H, W)`` (luminance ``M0 > 0`` and a defined normal).
    """
    lum0 = luminance(m0, 1)
    lum1 = luminance(m1, 1)
    normal, length = safe_normalize(lum1)
    normals, _ = safe_normalize(m1)
    valid = (lum0 > 0) & (length > 0)
    return {"albedo": m0, "normal": normal, "normals": normals, "valid": valid}


class DiffuseMaps(nn.Module):
    """Module form of :func:`diffuse_maps`."""

    def forward(self, m0: torch.Tensor, m1: torch.Tensor):
        return diffuse_maps(m0, m1)
