"""Re-rendering a capture's conditions (its patterns or LEDs) from reflectance maps.

References:
    * A. Ghosh et al. "Estimating Specular Roughness and Anisotropy from Second Order Spherical Gradient
      Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §3 (the patterns), §6 (validation renderings).
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch

from ..errors import RoughtorchError
from ..patterns import real_sh
from .environment import render_sh, sh_diffuse
from .lights import directional_lights, render_lights

__all__ = ["pattern_sh_coefficients", "render_conditions"]


def pattern_sh_coefficients(patterns, dtype=torch.float64) -> torch.Tensor:
    """SH coefficients ``(P, 9)`` of illumination patterns of degree <= 2 (every pattern of
    :mod:`roughtorch.patterns` is a quadratic ``w^T A w + b.w + c``, so it lies exactly in SH bands 0-2).

    Projection by Gauss-Legendre (8 nodes in ``cos theta``) x uniform (16 in ``phi``) quadrature, exact for
    polynomials of degree <= 15 on the sphere (the products here have degree <= 4).

    Examples:
        >>> from roughtorch.patterns import PatternSet
        >>> c = pattern_sh_coefficients(PatternSet.from_specs(["sh:0,0", "z"]))
        >>> tuple(c.shape), [round(v, 4) + 0.0 for v in c[1, :3].tolist()]  # (1 + z) / 2: Y_00 and Y_10 only
        ((2, 9), [1.7725, 0.0, 1.0233])
    """
    x, wx = np.polynomial.legendre.leggauss(8)
    ph = (np.arange(16) + 0.5) * 2 * math.pi / 16
    ct, p = np.meshgrid(x, ph, indexing="ij")
    st = np.sqrt(1 - ct ** 2)
    w = torch.as_tensor(np.stack([st * np.cos(p), st * np.sin(p), ct], -1).reshape(-1, 3), dtype=torch.float64)
    wt = torch.as_tensor((wx[:, None] * np.full(16, 2 * math.pi / 16)[None]).reshape(-1), dtype=torch.float64)
    vals = patterns(w)
    vals = vals if vals.shape[0] == len(patterns) else vals.transpose(0, 1)  # (P, N)
    return ((vals * wt) @ real_sh(w)).to(dtype)


def render_conditions(maps: Mapping[str, torch.Tensor], view: torch.Tensor, patterns, model: str,
                      emitter=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-render a capture's conditions: specular and diffuse responses ``(B, P, C, H, W)`` each.

    What a light-stage capture measures under each pattern ``P_k`` after polarization separation: the
    specular part ``int P_k(w) rho_s f_s(w, v) max(0, n_s.w) dw`` and the diffuse part, from the maps
    (:func:`render_inputs`).  Emitters: continuous (``None`` or ``ContinuousEmitter``; the pattern as an SH
    environment, :func:`pattern_sh_coefficients`, :func:`render_sh`) or an LED stage (``LEDEmitter``: one
    directional light per LED of irradiance ``P_k(d) weight``, :func:`render_lights`).  A cross-polarized
    image is the diffuse part, a parallel one diffuse + specular (ideal polarizers).

    Raises:
        RoughtorchError: another emitter (coverage cones are not band-limited: not supported).

    Examples:
        >>> from roughtorch.patterns import PatternSet
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps(specular_albedo=1.0)  # one pixel facing the camera, rho_d 0.5
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> spec, diff = render_conditions(maps, n, PatternSet.from_specs(["sh:0,0", "z"]), "ward")
        >>> tuple(spec.shape), round(spec[0, 0, 0].item(), 4), round(diff[0, 0, 0].item(), 4)  # Ward albedo; rho_d
        ((1, 2, 3, 1, 1), 0.8949, 0.5)
    """
    from ..patterns import ContinuousEmitter, LEDEmitter

    like = maps["diffuse_albedo"]
    no_diffuse = dict(maps)
    no_diffuse["diffuse_albedo"] = torch.zeros_like(like)
    if emitter is None or isinstance(emitter, ContinuousEmitter):
        coeff = pattern_sh_coefficients(patterns).to(like)

        def render(mp, k):
            return render_sh(mp, view, coeff[k].reshape(1, 9).expand(like.shape[1], 9), model)

        def diffuse(k):
            return sh_diffuse(maps, coeff[k].reshape(1, 9).expand(like.shape[1], 9))[0]
    elif isinstance(emitter, LEDEmitter):
        drive = emitter.drive(patterns).to(torch.float64) * emitter.weights.to(torch.float64).reshape(1, -1)

        def render(mp, k):
            return render_lights(mp, view, directional_lights(emitter.directions, drive[k]), model)

        def diffuse(k):
            return render_lights(maps, view, directional_lights(emitter.directions, drive[k]), "lambert")
    else:
        raise RoughtorchError(f"emitter: expected a continuous or LED emitter, got {type(emitter).__name__} "
                              "(coverage cones are not supported by render_conditions)")
    spec, diff = [], []
    for k in range(len(patterns)):  # a handful of conditions, each a full-image render
        spec.append(render(no_diffuse, k))
        diff.append(diffuse(k))
    return torch.stack(spec, 1), torch.stack(diff, 1)
