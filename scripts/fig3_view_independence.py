"""Fig. 3: view independence of the estimate on a glossy sphere (Ward and Ashikhmin-Shirley, F0 = 0.1).

Setup: a unit sphere seen by an orthographic camera along +z (so the angle between normal and view,
``theta_v = acos(n.v)``, runs over 0-80 deg across the image), ideal continuous emitter, 9 SH conditions,
specular part only, fitted with the ``full`` estimator.  Materials: Ward ``alpha = 0.1`` and
Ashikhmin-Shirley with the equivalent exponent ``n = 2/alpha^2 - 2 = 198``, each with Schlick Fresnel
``F0 = 0.1`` and, as the reference, without Fresnel (``F = 1``).

Per ``theta_v`` bin the CSV gives the medians of the specular albedo and of ``sigma_u`` (major axis, across
the plane of incidence) and ``sigma_v`` (in the plane of incidence), normalised by the first bin, and the
per-pixel ratios ``F0=0.1 / F=1`` of albedo and sigma.  The albedo follows Fresnel (it rises toward grazing
view); the roughness ratio stays ~1 because the estimator divides by the zeroth moment (paper §3, §4):
what remains is the variation of Fresnel *across* the lobe.  ``sigma_v`` shrinks like ``cos(theta_v)``
with or without Fresnel: the reflected lobe is foreshortened in the plane of incidence (a property of the
reflectance function, not an error of the method), while ``sigma_u`` is view independent.

Writes ``fig3_view_independence.png`` and ``fig3_view_independence.csv``.
Usage: ``python scripts/fig3_view_independence.py [--out DIR] [--quick]``.
"""
from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch
from _figures import estimate, exponent_of_alpha, parse_args, pyplot, save, write_csv

from roughtorch.patterns import SH_9
from roughtorch.sim import Material, simulate_capture, sphere_scene

ALPHA = 0.1
F0 = 0.1


def _material(model: str, f0: float | None) -> Material:
    if model == "ward":
        p = {"alpha_u": ALPHA, "alpha_v": ALPHA}
    else:
        n = exponent_of_alpha(ALPHA)
        p = {"n_u": n, "n_v": n}
    if f0 is not None:
        p["f0"] = f0
    return Material(model, p, diffuse_albedo=(0.0, 0.0, 0.0))


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(__doc__, argv)
    t0 = time.perf_counter()
    size, step = (24, 10.0) if args.quick else (160, 5.0)
    scene = sphere_scene(size, min_cos_view=math.cos(math.radians(82.0)))
    theta = torch.rad2deg(torch.acos((scene.normal * scene.view).sum(1)[0].clamp(-1, 1)))
    obj = scene.mask[0, 0]
    edges = np.arange(0.0, 80.0 + 1e-9, step)
    rows, curves = [], {}
    for model in ("ward", "ashikhmin_shirley"):
        maps = {}
        for f0 in (F0, None):
            sim = simulate_capture(scene, _material(model, f0), SH_9, "none")
            maps[f0] = estimate(sim.specular, scene.view)
        m, r = maps[F0], maps[None]
        valid = obj & (m["mask"][0, 0] > 0) & (r["mask"][0, 0] > 0)
        alb = m["specular_albedo"][0, 0].double()
        su, sv = m["roughness"][0, 0].double(), m["roughness"][0, 1].double()
        ratio_alb = alb / r["specular_albedo"][0, 0].double()
        ratio_su = su / r["roughness"][0, 0].double()
        ratio_sv = sv / r["roughness"][0, 1].double()
        base = None
        cur = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = valid & (theta >= lo) & (theta < hi)
            if int(sel.sum()) == 0:
                continue
            med = {k: float(x[sel].median()) for k, x in (("albedo", alb), ("sigma_u", su), ("sigma_v", sv),
                                                           ("ratio_albedo", ratio_alb), ("ratio_sigma_u", ratio_su),
                                                           ("ratio_sigma_v", ratio_sv))}
            if base is None:
                base = med
            row = {"model": model, "f0": F0, "alpha": ALPHA,
                   "exponent": exponent_of_alpha(ALPHA) if model != "ward" else "",
                   "theta_lo_deg": float(lo), "theta_hi_deg": float(hi), "theta_mid_deg": float(0.5 * (lo + hi)),
                   "pixels": int(sel.sum()),
                   "albedo_median": med["albedo"], "sigma_u_median": med["sigma_u"], "sigma_v_median": med["sigma_v"],
                   "albedo_rel": med["albedo"] / base["albedo"], "sigma_u_rel": med["sigma_u"] / base["sigma_u"],
                   "sigma_v_rel": med["sigma_v"] / base["sigma_v"],
                   "sigma_v_rel_over_cos": med["sigma_v"] / base["sigma_v"] / math.cos(math.radians(0.5 * (lo + hi))),
                   "fresnel_albedo_ratio": med["ratio_albedo"], "fresnel_sigma_u_ratio": med["ratio_sigma_u"],
                   "fresnel_sigma_v_ratio": med["ratio_sigma_v"]}
            rows.append(row)
            cur.append(row)
        curves[model] = cur
    csv_path = write_csv(args.out / "fig3_view_independence.csv", rows)
    png_path = args.out / "fig3_view_independence.png"
    _plot(curves, png_path)
    summary = {}
    for model, cur in curves.items():
        summary[f"{model}_albedo_rel_max"] = max(x["albedo_rel"] for x in cur)
        summary[f"{model}_sigma_u_rel_maxdev"] = max(abs(x["sigma_u_rel"] - 1) for x in cur)
        summary[f"{model}_fresnel_sigma_ratio_maxdev"] = max(
            max(abs(x["fresnel_sigma_u_ratio"] - 1), abs(x["fresnel_sigma_v_ratio"] - 1)) for x in cur)
        summary[f"{model}_fresnel_albedo_ratio_range"] = (min(x["fresnel_albedo_ratio"] for x in cur),
                                                          max(x["fresnel_albedo_ratio"] for x in cur))
    summary["seconds"] = time.perf_counter() - t0
    for k, v in summary.items():
        print(f"{k}: {v}")
    print(f"wrote {csv_path} and {png_path}")
    return summary


def _plot(curves, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    names = {"ward": "Ward", "ashikhmin_shirley": "Ashikhmin-Shirley"}
    for k, (model, cur) in enumerate(curves.items()):
        a = ax[k]
        t = np.array([x["theta_mid_deg"] for x in cur])
        a.plot(t, [x["albedo_rel"] for x in cur], "-o", ms=3, color="C3", label="specular albedo / albedo(0)")
        a.plot(t, [x["fresnel_albedo_ratio"] / F0 for x in cur], "--", color="C3",
               label="albedo(F0=0.1) / albedo(F=1) / F0 (Fresnel alone)")
        a.plot(t, [x["sigma_u_rel"] for x in cur], "-o", ms=3, color="C0", label="sigma_u / sigma_u(0)")
        a.plot(t, [x["sigma_v_rel"] for x in cur], "-s", ms=3, color="C2", label="sigma_v / sigma_v(0)")
        a.plot(t, np.cos(np.radians(t)), ":", color="C2", label="cos(theta_v) (in-plane foreshortening)")
        a.plot(t, [x["fresnel_sigma_u_ratio"] for x in cur], "--", color="C0",
               label="sigma_u(F0=0.1) / sigma_u(F=1)")
        a.plot(t, [x["fresnel_sigma_v_ratio"] for x in cur], "--", color="C2",
               label="sigma_v(F0=0.1) / sigma_v(F=1)")
        a.set_xlabel("angle between normal and view theta_v [deg]")
        a.set_ylabel("ratio [dimensionless]")
        a.set_xlim(0, 80)
        a.set_title(f"{names[model]}, alpha = {ALPHA:g}, F0 = {F0:g}: medians per {t[1] - t[0]:g} deg bin")
        a.legend(loc="upper left")
    fig.suptitle("Fig. 3 - view independence on a glossy sphere (continuous emitter, 9 SH, albedo division)")
    save(fig, path)


if __name__ == "__main__":
    main(sys.argv[1:])
