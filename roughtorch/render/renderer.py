"""The renderer as one ``nn.Module``: lights, an SH environment or an equirectangular map."""
from __future__ import annotations

import torch
from torch import nn

from ..errors import RoughtorchError
from .environment import render_equirect, render_sh
from .lights import Lights, render_lights

__all__ = ["Renderer"]


class Renderer(nn.Module):
    """Module form: ``Renderer(model)(maps, view, lights=..., sh=..., env=..., points=...)`` -> ``(B, C, H, W)``.

    Exactly one of ``lights`` (:class:`Lights`), ``sh`` (``(C, 9)``) or ``env`` (``(C, He, We)``) is given.

    Examples:
        >>> from roughtorch.render import directional_lights
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps()  # one pixel facing the camera, rho_d 0.5, no specular
        >>> n = maps["specular_normal"]  # the view: along the normal
        >>> r = Renderer("ward")
        >>> round(r(maps, n, lights=directional_lights([[0.0, 0.0, 1.0]]))[0, 0].item(), 6)  # rho_d / pi
        0.159155
    """

    def __init__(self, model: str = "ward", n_radial: int = 24, n_azimuth: int = 32, n_theta: int = 32) -> None:
        super().__init__()
        self.model = model
        self.n_radial, self.n_azimuth, self.n_theta = n_radial, n_azimuth, n_theta

    def forward(self, maps, view, lights: Lights | None = None, sh=None, env=None, points=None) -> torch.Tensor:
        given = [x is not None for x in (lights, sh, env)]
        if sum(given) != 1:
            raise RoughtorchError("Renderer: expected exactly one of lights, sh, env")
        if lights is not None:
            return render_lights(maps, view, lights, self.model, points)
        if sh is not None:
            return render_sh(maps, view, sh, self.model, self.n_radial, self.n_azimuth)
        return render_equirect(maps, view, env, self.model, self.n_theta, self.n_radial, self.n_azimuth)
