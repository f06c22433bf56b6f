"""Shared simulated inputs of the uncertainty tests: a Ward sphere's responses and the Monte Carlo ratio."""
from __future__ import annotations

import math

import torch

from roughtorch.estimator import Estimator
from roughtorch.sim import (
    CameraNoise,
    Material,
    QuadratureRule,
    simulate_capture,
    sphere_scene,
)
from roughtorch.uncertainty import (
    image_variance,
    monte_carlo_spread,
)

RULE = QuadratureRule(24, 48)


def sphere(patterns, alpha=(0.25, 0.15), size=8, emitter=None, view_angle=0.0, tangent=20.0):
    sim = simulate_capture(sphere_scene(size, view_angle=math.radians(view_angle)),
                           Material(params={"alpha_u": alpha[0], "alpha_v": alpha[1]},
                                    tangent_angle=math.radians(tangent)),
                           patterns, emitter=emitter, rule=RULE)
    m = sim.scene.mask.double()
    return sim.specular.double() * m[:, None], sim.diffuse.double() * m[:, None], sim.scene.view.double(), m


def monte_carlo(patterns, alpha, gain, *, seeds=64, size=16, emitter=None, read_noise=5.0, tangent=0.0):
    """Predicted / empirical standard deviation per channel (median over pixels valid in every seed)."""
    S0, D0, view, mask = sphere(patterns, alpha, size, emitter, tangent=tangent)
    par0, cr0 = D0 / 2 + S0, D0 / 2
    noise = CameraNoise(gain=gain, full_well=1e15, read_noise=read_noise, bits=None)
    blk = noise.capture_block()
    pred, emp, valid = monte_carlo_spread(Estimator(patterns), par0, cr0, view, mask, noise, seeds,
                                          torch.Generator().manual_seed(7))
    ratios = {k: float((pred[k] / e)[valid].median()) for k, e in emp.items()}
    snr = float((par0 / torch.sqrt(image_variance(par0, blk["shot"], blk["read"])))[:, :, :, mask[0, 0] > 0].median())
    return ratios, int(valid.sum()), snr
