"""Monte Carlo check of the propagated standard errors (:mod:`roughtorch.uncertainty`, ``docs/uncertainty.md``).

Setup: a 16x16 unit sphere (orthographic view along +z) of Ward roughness ``alpha`` with a grey Lambertian
diffuse part (0.5) and a white specular part, 9 SH conditions, an ideal cross/parallel pair per condition;
emitters: the continuous sphere and a 150-LED geodesic stage (~18 deg spacing, pattern mode).  Each of
``--seeds`` noise draws applies :class:`roughtorch.sim.CameraNoise` (Poisson shot noise of ``gain``
electrons per unit, 5 e- read noise, no quantisation, no saturation) to the 18 images in memory, separates
``S = par - cross``, ``D = 2 cross``, runs the ``full`` :class:`~roughtorch.estimator.Estimator` in float64
and predicts the standard errors with :func:`roughtorch.uncertainty.standard_errors` from that draw's
images and the simulator's noise block (:meth:`CameraNoise.capture_block`).

Per pixel valid in every draw: empirical = standard deviation over the draws (albedos: relative, of the
luminance; normals: RMS angle to the mean direction), predicted = RMS over the draws of the prediction
(``ratio_*``) and, beside it, the median over the draws (``ratio_median_*``: the error a typical single
capture predicts; where first order breaks down a few draws predict very large errors and dominate the RMS).
The table gives, per emitter, alpha and SNR (median over object pixels of ``value / std`` of the parallel
images), the median over pixels of each ratio predicted / empirical per channel; the figure plots the RMS
prediction against empirical per pixel for every channel (log-log, the line is equality).

Writes ``uncertainty_mc.png`` and ``uncertainty_mc.csv`` into ``--out`` (default ``figures``; the committed ones are
``docs/figures``, written with ``--out docs/figures``).
Usage: ``python scripts/uncertainty_mc.py [--out DIR] [--quick] [--seeds 64]``.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _figures import parse_args, pyplot, write_csv

from roughtorch.calib.leds import geodesic_layout
from roughtorch.estimator import Estimator
from roughtorch.patterns import SH_9, LEDEmitter
from roughtorch.sim import (
    CameraNoise,
    Material,
    QuadratureRule,
    simulate_capture,
    sphere_scene,
)
from roughtorch.uncertainty import image_variance, monte_carlo_spread

CHANNELS = ("sigma_u", "sigma_v", "specular_normal_deg", "specular_albedo", "diffuse_normal_deg", "diffuse_albedo")


def monte_carlo(alpha: float, gain: float, emitter=None, seeds: int = 64, size: int = 16, read_noise: float = 5.0):
    """Per-pixel predicted and empirical standard errors ``{channel: (pred, emp)}`` (valid pixels), and the SNR."""
    sim = simulate_capture(sphere_scene(size), Material(params={"alpha_u": alpha, "alpha_v": alpha}), SH_9,
                           emitter=emitter, rule=QuadratureRule(24, 48))
    mask = sim.scene.mask.double()
    S0, D0, view = sim.specular.double() * mask[:, None], sim.diffuse.double() * mask[:, None], sim.scene.view.double()
    par0, cr0 = D0 / 2 + S0, D0 / 2
    noise = CameraNoise(gain=gain, full_well=1e15, read_noise=read_noise, bits=None)
    blk = noise.capture_block()
    draws, emp, valid = monte_carlo_spread(Estimator(SH_9), par0, cr0, view, mask, noise, seeds,
                                           torch.Generator().manual_seed(11), per_draw=True)
    out = {k: (draws[k].pow(2).mean(0).sqrt()[valid], emp[k][valid], draws[k].median(0).values[valid])
           for k in CHANNELS}
    sel = mask[0, 0] > 0
    snr = float((par0 / torch.sqrt(image_variance(par0, blk["shot"], blk["read"])))[:, :, :, sel].median())
    return out, snr


def main(argv=None) -> None:
    args = parse_args(__doc__, argv)

    seeds = 16 if args.quick else 64
    alphas = (0.2,) if args.quick else (0.1, 0.2, 0.3, 0.4)
    gains = (2.5e5,) if args.quick else (2.5e4, 2.5e5, 2.5e6)  # parallel-image SNR ~100, ~320, ~1000
    lay = geodesic_layout(150)
    emitters = {"continuous": None} if args.quick else {"continuous": None,
                                                         "led150": LEDEmitter(lay.directions, lay.weights)}
    rows, points = [], {k: ([], [], []) for k in CHANNELS}
    for ename, em in emitters.items():
        for alpha in alphas:
            for gain in gains:
                if em is not None and alpha < 0.2:
                    continue  # an 18 deg LED stage does not resolve alpha 0.1 (Fig. 5)
                res, snr = monte_carlo(alpha, gain, em, seeds)
                row = {"emitter": ename, "alpha": alpha, "gain_e_per_unit": gain, "snr": round(snr, 1),
                       "pixels": int(res["sigma_u"][0].numel())}
                for k in CHANNELS:
                    p, e, pm = res[k]
                    row[f"ratio_{k}"] = round(float((p / e).median()), 3) if p.numel() else float("nan")
                    row[f"ratio_median_{k}"] = round(float((pm / e).median()), 3) if p.numel() else float("nan")
                    row[f"median_pred_{k}"] = float(p.median()) if p.numel() else float("nan")
                    points[k][0].append(e)
                    points[k][1].append(p)
                    points[k][2].append(torch.full_like(p, math.log10(snr)))
                rows.append(row)
                print(" ".join(f"{k}={v}" for k, v in row.items() if not k.startswith("median")), flush=True)
    write_csv(args.out / "uncertainty_mc.csv", rows)
    plt = pyplot()
    from matplotlib.ticker import NullFormatter

    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5))
    for ax, k in zip(axes.ravel(), CHANNELS):
        e, p, s = (torch.cat(v).numpy() for v in points[k])
        sc = ax.scatter(e, p, c=s, s=4, cmap="viridis", alpha=0.6, vmin=1.9, vmax=3.0)
        lo, hi = float(min(e.min(), p.min())), float(max(e.max(), p.max()))
        ax.plot([lo, hi], [lo, hi], "k-", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for a in (ax.xaxis, ax.yaxis):
            a.set_minor_formatter(NullFormatter())
        ax.set_xlabel(f"empirical ({seeds} seeds)")
        ax.set_ylabel("predicted (propagated)")
        ax.set_title(k)
    fig.suptitle("Propagated vs Monte Carlo standard errors: 16x16 Ward sphere (alpha 0.1-0.4), 9 SH, "
                 "continuous and 150-LED stage")
    fig.tight_layout(rect=(0, 0, 0.9, 0.96))
    cax = fig.add_axes((0.92, 0.15, 0.015, 0.7))
    fig.colorbar(sc, cax=cax, label="log10 SNR of the parallel images")
    fig.savefig(args.out / "uncertainty_mc.png", dpi=90)
    plt.close(fig)

if __name__ == "__main__":
    main()
