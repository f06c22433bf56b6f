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


def cone_sample(size=8, alpha=(0.08, 0.3), deg=50.0, tilt=12.0, patterns=None, method="limited"):
    """A near-flat Ward sample (normals within ``tilt`` deg of the view, alpha varying across the columns)
    under an LCD-panel cone of half-angle ``deg``: ``(ConeEstimator, S, D, view, mask)`` float64."""
    from roughtorch.calib.camera import OrthographicCamera
    from roughtorch.cone_fit import ConeEstimator
    from roughtorch.patterns import LIMITED_7, ConeEmitter
    from roughtorch.sim.scenes import maps_scene

    patterns = LIMITED_7 if patterns is None else patterns
    i, j = torch.meshgrid(torch.linspace(-1, 1, size, dtype=torch.float64),
                          torch.linspace(-1, 1, size, dtype=torch.float64), indexing="ij")
    k = math.tan(math.radians(tilt)) / math.sqrt(2)
    n = torch.stack([j * k, -i * k, torch.ones_like(i)], 0)[None]
    n = n / torch.linalg.vector_norm(n, dim=1, keepdim=True)
    tan = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, size, size)
    scene = maps_scene(n, tan, OrthographicCamera(size, size))
    a = (alpha[0] + (alpha[1] - alpha[0]) * (j + 1) / 2)[None, None]
    mat = Material("ward", {"alpha_u": a, "alpha_v": a}, diffuse_albedo=(0.5, 0.4, 0.3),
                   specular_albedo=(0.3, 0.3, 0.3))
    g = math.radians(deg)
    sim = simulate_capture(scene, mat, patterns, emitter=ConeEmitter((0, 0, 1), g), setup="lcd_panel", rule=RULE)
    m = sim.scene.mask.double()
    est = ConeEstimator(patterns, method, (0.0, 0.0, 1.0), g)
    return est, sim.specular.double() * m[:, None], sim.diffuse.double() * m[:, None], sim.scene.view.double(), m


def cone_monte_carlo(gain, *, seeds=64, size=10, read_noise=5.0, sources=0, **sample):
    """:func:`monte_carlo` of a :func:`cone_sample` (predicted / empirical per channel, valid pixels, SNR).

    ``sources > 0``: the responses are synthesized from ``P + sources`` independent images (one light at a
    time), ``W = [I, B]`` with a random ``B >= 0``: the noise of the extra images reaches several conditions
    (correlated responses); the SNR is then that of the synthesized parallel responses."""
    est, S0, D0, view, mask = cone_sample(size, **sample)
    par0, cr0 = D0 / 2 + S0, D0 / 2
    mixing = None
    if sources:
        P = par0.shape[1]
        g = torch.Generator().manual_seed(11)
        B = 0.3 * torch.rand(P, sources, generator=g, dtype=torch.float64)
        mixing = torch.cat([torch.eye(P, dtype=torch.float64), B], 1)

        def split(x):  # L images whose synthesis is x: the extra ones small, the first P what is left
            t = 0.05 * x.amin(1, keepdim=True).expand(-1, sources, -1, -1, -1)
            return torch.cat([x - torch.einsum("pl,blchw->bpchw", B, t), t], 1)

        par0, cr0 = split(par0), split(cr0)
    noise = CameraNoise(gain=gain, full_well=1e15, read_noise=read_noise, bits=None)
    blk = noise.capture_block()
    pred, emp, valid = monte_carlo_spread(est, par0, cr0, view, mask, noise, seeds, torch.Generator().manual_seed(7),
                                          mixing=mixing)
    ratios = {k: float((pred[k] / e)[valid].median()) for k, e in emp.items()}
    var = image_variance(par0, blk["shot"], blk["read"])
    if mixing is not None:  # the synthesized parallel responses and their variances
        par0, var = (torch.einsum("pl,blchw->bpchw", w, x) for w, x in ((mixing, par0), (mixing ** 2, var)))
    snr = float((par0 / torch.sqrt(var))[:, :, :, mask[0, 0] > 0].median())
    return ratios, int(valid.sum()), snr


def angle_rows(n, n0, basis):
    """The perturbation ``n - n0`` of unit normals along the two vectors of ``basis`` (radians, rows)."""
    return [((n - n0) * torch.stack(t, 0)).sum(0) for t in basis]


def finite_difference_variances(est, feats, S, D, VS, VD, view, mask, keys, h=1e-6):
    """``sum_p (df/dy_p)^2 Var(y_p)`` per output of ``feats(est(S, D, view, mask))`` (dict of row lists),
    by central differences in every specular and diffuse response (float64)."""
    P, C = S.shape[1:3]
    var = {k: 0.0 for k in keys}
    for which, X, V in (("s", S, VS), ("d", D, VD)):
        for p in range(P):
            for c in range(C):
                Xp, Xm = X.clone(), X.clone()
                Xp[0, p, c] += h
                Xm[0, p, c] -= h
                args_p = (Xp, D) if which == "s" else (S, Xp)
                args_m = (Xm, D) if which == "s" else (S, Xm)
                fp, fm = feats(est(*args_p, view, mask)), feats(est(*args_m, view, mask))
                for k in keys:
                    for a, b in zip(fp[k], fm[k]):
                        var[k] = var[k] + ((a - b) / (2 * h)) ** 2 * V[0, p, c]
    return var
