"""Fig. 5: spatial variation and bias of the roughness estimate vs roughness, discrete LED spheres and noise.

Setup (paper §5.3): a unit sphere of uniform isotropic Ward roughness ``alpha``, orthographic view along +z,
9 SH conditions, specular part only, ``full`` estimator.  Emitters:

* the ideal continuous sphere (reference: exact moments);
* geodesic LED spheres (:func:`roughtorch.calib.leds.geodesic_layout`, Fibonacci directions, exact
  spherical-Voronoi solid-angle weights, point LEDs) with 18 deg spacing (~150 LEDs, the paper's stage),
  9 deg (~600) and 4.5 deg (~2400);
* the continuous sphere with photon (shot) noise, :class:`roughtorch.sim.CameraNoise` applied to every
  pattern image, at ``SNR = sqrt(electrons)`` of the full-on (constant pattern) specular response of the
  brightest pixel: 1000, 300 and 100 (no read noise, no quantisation).  For these curves ``cv_predicted``
  is the same spatial variation predicted from the propagated standard errors (:mod:`roughtorch.uncertainty`):
  ``sqrt(cv_continuous^2 + mean((se / sigma_true)^2))`` over the same pixels, and ``noise_z_std`` the standard
  deviation over those pixels of ``(estimate - truth) / se`` (1 when the propagated errors are right).

Per pixel the estimate is compared with the continuous-emitter truth of the same pixel (the exact moments,
which vary with the view angle, Fig. 3), using the isotropic summary ``sigma = sqrt((sigma_u^2 + sigma_v^2)/2)``.
Over the pixels whose normal is within 60 deg of the view: ``cv`` = std/mean of estimate/truth (the
spatial variation), ``bias`` = mean(estimate/truth) - 1, ``rms`` = RMS relative error, and the fraction of
pixels the estimator keeps (mask).  ``sigma_true`` is the continuous-emitter sigma at the centre pixel.

Nyquist argument (§5.3, :func:`roughtorch.calib.leds.resolvable_roughness`): a ring of ``2 pi / spacing``
LEDs resolves SH order ``pi / spacing``, half that over the BRDF's hemisphere, and ``sigma ~ 1/F``, so
``sigma_min ~ 2 spacing / pi`` (0.2 at 18 deg).  The CSV ``fig5_thresholds.csv`` lists, per curve, the
sigma below which ``cv`` exceeds 1%, 5% and 10% (log interpolation) next to that prediction.

Writes ``fig5_led_resolution.png``, ``fig5_led_resolution.csv`` and ``fig5_thresholds.csv``.
Usage: ``python scripts/fig5_led_resolution.py [--out DIR] [--quick]``.
"""
from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch
from _figures import estimate, log_ticks, parse_args, pyplot, rms_sigma, save, write_csv

from roughtorch.calib.leds import (
    geodesic_layout,
    nearest_neighbour_angles,
    resolvable_roughness,
)
from roughtorch.estimator import channel_weights
from roughtorch.moments import channel_operator
from roughtorch.patterns import SH_9, LEDEmitter
from roughtorch.sim import (
    CameraNoise,
    Material,
    apply_noise,
    simulate_capture,
    sphere_scene,
)
from roughtorch.statistics import safe_normalize
from roughtorch.uncertainty import full_gradients, gradient_variance, image_variance

REGION_DEG = 60.0
THRESHOLDS = (0.01, 0.05, 0.10)


def _stats(est_sigma: torch.Tensor, true_sigma: torch.Tensor, keep: torch.Tensor, region: torch.Tensor) -> dict:
    ok = keep & region
    ratio = (est_sigma / true_sigma)[ok]
    if ratio.numel() < 2:
        return {"valid_fraction": float(ok.sum()) / float(region.sum()), "cv": float("inf"), "bias": float("nan"),
                "rms": float("inf")}
    return {"valid_fraction": float(ok.sum()) / float(region.sum()),
            "cv": float(ratio.std() / ratio.mean()), "bias": float(ratio.mean() - 1.0),
            "rms": float(torch.sqrt(((ratio - 1.0) ** 2).mean()))}


def propagated_sigma_error(specular: torch.Tensor, view: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """Propagated standard error ``(H, W)`` of the isotropic summary ``sigma = sqrt((sigma_u^2 + sigma_v^2) / 2)``.

    ``sigma^2 = (lam1 + lam2) / 2`` is smooth (no eigenvalue split), so its first-order variance is
    ``Var(lam1 + lam2) / 4`` through the rows of :func:`roughtorch.uncertainty.full_gradients`, and
    ``Var(sigma) = Var(sigma^2) / (4 sigma^2)``.  ``specular, var`` ``(1, 9, C, H, W)`` float64.
    """
    from roughtorch.estimator import Estimator

    est = Estimator(SH_9, method="full")
    _, P, C, H, W = specular.shape
    w = channel_weights(C)
    op = est.solver.operator.to(specular.dtype)
    x = torch.matmul(channel_operator(op, w), specular.reshape(1, P * C, H * W))
    v, _ = safe_normalize(tuple(view.to(specular).reshape(1, 3, H * W).unbind(1)))
    G, val = full_gradients(x, v)
    w2 = torch.tensor([c * c for c in w], dtype=specular.dtype)
    vl = (var.reshape(1, P, C, H * W) * w2[:, None]).sum(2)
    var_m = gradient_variance(0.5 * (G[:, :1] + G[:, 1:2]), op, vl, None)[0, 0]  # Var((lam1 + lam2) / 2)
    m = (0.5 * (val["lam1"] + val["lam2"]))[0].clamp_min(1e-30)
    return torch.sqrt(var_m / (4.0 * m)).reshape(H, W)


def _threshold(sig: np.ndarray, cv: np.ndarray, level: float) -> float:
    """Smallest sigma above which every cv <= level (log interpolation at the crossing); nan if never."""
    order = np.argsort(sig)
    s, c = sig[order], cv[order]
    bad = np.nonzero(~(c <= level))[0]
    if bad.size == 0:
        return float(s[0])  # resolved over the whole range: an upper bound
    k = bad[-1]
    if k == len(s) - 1:
        return float("nan")
    c0, c1 = max(c[k], 1e-12), max(c[k + 1], 1e-12)
    if not np.isfinite(c0):
        return float(s[k + 1])
    t = (math.log(level) - math.log(c0)) / (math.log(c1) - math.log(c0))
    return float(math.exp(math.log(s[k]) + t * (math.log(s[k + 1]) - math.log(s[k]))))


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(__doc__, argv)
    t0 = time.perf_counter()
    if args.quick:
        size, alphas, spacings, snrs = 20, [0.05, 0.12, 0.35], (18.0, 9.0), (300.0,)
    else:
        size, alphas, spacings, snrs = 56, list(np.geomspace(0.04, 0.4, 11)), (18.0, 9.0, 4.5), (1000.0, 300.0, 100.0)
    scene = sphere_scene(size, min_cos_view=0.2)
    cosv = (scene.normal * scene.view).sum(1)[0]
    region = scene.mask[0, 0] & (cosv >= math.cos(math.radians(REGION_DEG)))
    centre = (size // 2, size // 2)
    layouts = {}
    for sp in spacings:
        lay = geodesic_layout(math.radians(sp))
        nn = float(nearest_neighbour_angles(lay.directions).median())
        layouts[f"LED {sp:g} deg ({len(lay.directions)} LEDs)"] = (LEDEmitter(lay.directions, lay.weights), sp, nn)
    rows = []
    for al in alphas:
        mat = Material("ward", {"alpha_u": float(al), "alpha_v": float(al)}, diffuse_albedo=(0.0, 0.0, 0.0))
        ref = simulate_capture(scene, mat, SH_9, "none")
        truth = rms_sigma(ref.ground_truth()["roughness"])[0]
        sig_true = float(truth[centre])
        base = {"alpha": float(al), "sigma_true": sig_true}

        def add(curve, kind, spacing, nn, snr, maps):
            st = _stats(rms_sigma(maps["roughness"])[0], truth, maps["mask"][0, 0] > 0, region)
            rows.append({"curve": curve, "kind": kind, "spacing_deg": spacing, "nn_spacing_deg": nn, "snr": snr,
                         **base, **st, "cv_predicted": "", "noise_z_std": ""})

        add("continuous", "continuous", "", "", "", estimate(ref.specular, scene.view))
        for name, (em, sp, nn) in layouts.items():
            sim = simulate_capture(scene, mat, SH_9, "none", emitter=em)
            add(name, "leds", sp, math.degrees(nn), "", estimate(sim.specular, scene.view))
        peak = float(ref.specular[0, 0].max())  # constant pattern (sh:0,0), brightest pixel
        for k, snr in enumerate(snrs):
            gain = snr * snr / peak
            noise = CameraNoise(gain=gain, full_well=1e6 * snr * snr, read_noise=0.0, bits=None, shot=True, seed=k + 1)
            noisy = apply_noise(ref.specular, noise)
            maps = estimate(noisy, scene.view)
            add(f"continuous + shot noise SNR {snr:g}", "noise", "", "", snr, maps)
            # the propagated errors (roughtorch.uncertainty) predict this curve: the noise adds its mean relative
            # variance over the region's pixels to the noise-free spatial variation
            blk = noise.capture_block()
            se = propagated_sigma_error(noisy.double(), scene.view.double(),
                                        image_variance(noisy.double(), blk["shot"], blk["read"]))
            ok = (maps["mask"][0, 0] > 0) & region
            cv0 = next(r["cv"] for r in rows if r["curve"] == "continuous" and r["alpha"] == float(al))
            rows[-1]["cv_predicted"] = float(math.sqrt(cv0 ** 2 + float(((se / truth) ** 2)[ok].mean())))
            z = ((rms_sigma(maps["roughness"])[0] - truth) / se.clamp_min(1e-30))[ok]
            rows[-1]["noise_z_std"] = float(z.std()) if z.numel() > 1 else float("nan")
    csv_path = write_csv(args.out / "fig5_led_resolution.csv", rows)
    curves = list(dict.fromkeys(r["curve"] for r in rows))
    thr_rows = []
    for c in curves:
        r = [x for x in rows if x["curve"] == c]
        sig = np.array([x["sigma_true"] for x in r])
        cv = np.array([x["cv"] for x in r])
        row = {"curve": c, "kind": r[0]["kind"], "spacing_deg": r[0]["spacing_deg"], "snr": r[0]["snr"]}
        for lev in THRESHOLDS:
            row[f"sigma_at_cv_{lev:g}"] = _threshold(sig, cv, lev)
        row["nyquist_sigma_min"] = (resolvable_roughness(math.radians(r[0]["nn_spacing_deg"]))
                                    if r[0]["kind"] == "leds" else "")
        row["nyquist_sigma_min_nominal"] = (resolvable_roughness(math.radians(r[0]["spacing_deg"]))
                                            if r[0]["kind"] == "leds" else "")
        thr_rows.append(row)
    thr_path = write_csv(args.out / "fig5_thresholds.csv", thr_rows)
    png_path = args.out / "fig5_led_resolution.png"
    _plot(rows, curves, thr_rows, png_path)
    summary = {f"{r['curve']}: sigma at cv 5%": r["sigma_at_cv_0.05"] for r in thr_rows}
    summary["seconds"] = time.perf_counter() - t0
    for k, v in summary.items():
        print(f"{k}: {v:.4g}")
    print(f"wrote {csv_path}, {thr_path} and {png_path}")
    return summary


def _plot(rows, curves, thr_rows, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.8))
    styles = {}
    leds = [c for c in curves if c.startswith("LED")]
    noises = [c for c in curves if "noise" in c]
    for i, c in enumerate(leds):
        styles[c] = dict(color=plt.cm.plasma(0.1 + 0.35 * i), ls="-", marker="o")
    for i, c in enumerate(noises):
        styles[c] = dict(color=plt.cm.Greens(0.9 - 0.25 * i), ls="--", marker="s")
    styles["continuous"] = dict(color="k", ls=":", marker=".")
    panels = (("cv", "spatial variation std/mean of estimate/truth", True),
              ("bias", "bias mean(estimate/truth) - 1", False),
              ("valid_fraction", "fraction of pixels kept (mask)", False))
    for a, (key, label, logy) in zip(ax, panels):
        for c in curves:
            r = [x for x in rows if x["curve"] == c]
            s = np.array([x["sigma_true"] for x in r])
            y = np.array([x[key] for x in r], dtype=float)
            if logy:
                y = np.clip(y, 1e-5, 10.0)
            a.plot(s, y, ms=4, label=c, **styles[c])
        log_ticks(a, (0.05, 0.1, 0.2, 0.3, 0.5))
        a.set_xlabel("true roughness sigma at normal incidence [rad] (Ward alpha ~ sigma / 1.4)")
        a.set_ylabel(label + " [dimensionless]")
        if logy:
            a.set_yscale("log")
            for lev in (0.01, 0.05):
                a.axhline(lev, color="0.5", lw=0.8, ls="-.")
        elif key == "bias":
            a.set_yscale("symlog", linthresh=1e-3)
        for t in thr_rows:
            if t["kind"] == "leds":
                a.axvline(t["nyquist_sigma_min_nominal"], color=styles[t["curve"]]["color"], lw=0.8, ls=":")
    ax[0].set_title(f"(a) spatial variation over the sphere (normals within {REGION_DEG:g} deg of view)")
    ax[1].set_title("(b) bias of the mean")
    ax[2].set_title("(c) valid pixels; dotted verticals: Nyquist 2 spacing / pi")
    ax[0].legend(loc="upper right")
    fig.suptitle("Fig. 5 - LED-sphere resolution and noise: where the roughness estimate holds (Ward sphere, 9 SH)")
    save(fig, path)


if __name__ == "__main__":
    main(sys.argv[1:])
