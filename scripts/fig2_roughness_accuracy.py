"""Fig. 2: estimated vs true roughness for Ward and Ashikhmin-Shirley (F0 = 0.1), continuous emitter, 9 SH.

Setup: a flat patch (normal +z) seen by an orthographic camera at view angles theta_v (one pixel per
roughness value), lit by the ideal continuous emitter with the 9 SH conditions (paper §3), specular part only.
The responses are fitted with the ``full`` estimator and compared with

* the exact second moments of the simulated lobe (``maps_from_moments`` of the simulator's moments):
  the *method error*; with a float64 simulation it is rounding only (~1e-12), with the default float32
  simulation it is the float32 rounding of the simulated moments;
* the simulator's quadrature against a 4x/2.7x denser rule (accuracy of the "true" moments);
* the model parameter: Ward ``alpha``; Ashikhmin-Shirley exponent ``n`` through its equivalent
  ``alpha = sqrt(2 / (n + 2))``: the *model mapping* ``sigma / alpha``.  For narrow lobes at normal view
  ``sigma = sqrt(2) alpha`` (the mirror direction turns twice as fast as the half vector, whose per-axis
  slope std is ``alpha / sqrt(2)``); the in-plane axis shrinks like ``cos(theta_v)`` at oblique view; both
  fall below that for rough lobes (horizon clipping, cosine and normalisation factors).

Ashikhmin-Shirley is also simulated without Fresnel (F = 1): ``sigma(F0=0.1) / sigma(F=1)`` shows that the
division by the zeroth moment removes Fresnel from the roughness.

Writes ``fig2_roughness_accuracy.png`` and ``fig2_roughness_accuracy.csv`` (one row per model, view, alpha).
Usage: ``python scripts/fig2_roughness_accuracy.py [--out DIR] [--quick]``.
"""
from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch
from _figures import (
    alpha_of_exponent,
    estimate,
    exponent_of_alpha,
    log_ticks,
    parse_args,
    pyplot,
    save,
    write_csv,
)

from roughtorch.calib.camera import OrthographicCamera
from roughtorch.estimator import maps_from_moments
from roughtorch.patterns import SH_9
from roughtorch.sim import DEFAULT_RULE, Material, plane_scene, simulate_capture

MODELS = (("ward", None), ("ashikhmin_shirley", 0.1))
TICKS = (0.02, 0.05, 0.1, 0.2, 0.5)


def _params(model: str, alpha: torch.Tensor, f0: float | None) -> dict:
    if model == "ward":
        p = {"alpha_u": alpha, "alpha_v": alpha}
    else:
        n = exponent_of_alpha(alpha)
        p = {"n_u": n, "n_v": n}
    if f0 is not None:
        p["f0"] = f0
    return p


def _run(model: str, f0: float | None, view_deg: float, alphas: torch.Tensor, dtype: torch.dtype, rule=DEFAULT_RULE):
    a = math.radians(view_deg)
    cam = OrthographicCamera(len(alphas), 1, view=(math.sin(a), 0.0, math.cos(a)), up=(0.0, 1.0, 0.0))
    scene = plane_scene(camera=cam)
    mat = Material(model, _params(model, alphas[None, :], f0), diffuse_albedo=(0.0, 0.0, 0.0))
    sim = simulate_capture(scene, mat, SH_9, "none", rule=rule, dtype=dtype)
    truth = maps_from_moments(sim.spec_m0, sim.spec_m1, sim.spec_m2, scene.view)
    est = estimate(sim.specular, scene.view, torch.float64)
    return est, truth


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(__doc__, argv)
    t0 = time.perf_counter()
    if args.quick:
        views, alphas = (0.0, 60.0), torch.tensor([0.02, 0.1, 0.3], dtype=torch.float64)
    else:
        views = (0.0, 30.0, 45.0, 60.0, 75.0)
        alphas = torch.from_numpy(np.geomspace(0.02, 0.5, 17))
    fine_rule = DEFAULT_RULE.refined()
    rows = []
    for model, f0 in MODELS:
        for vd in views:
            est, truth = _run(model, f0, vd, alphas, torch.float64)
            est32, truth32 = _run(model, f0, vd, alphas, torch.float32)
            _, fine = _run(model, f0, vd, alphas, torch.float64, fine_rule)
            nof = None
            if f0 is not None:
                nof, _ = _run(model, None, vd, alphas, torch.float64)
            for i, al in enumerate(alphas.tolist()):
                su, sv = (float(est["roughness"][0, k, 0, i]) for k in (0, 1))
                tu, tv = (float(truth["roughness"][0, k, 0, i]) for k in (0, 1))
                fu, fv = (float(fine["roughness"][0, k, 0, i]) for k in (0, 1))
                e32 = max(abs(float(est32["roughness"][0, k, 0, i]) / float(truth32["roughness"][0, k, 0, i]) - 1)
                          for k in (0, 1))
                row = {
                    "model": model, "f0": "none" if f0 is None else f0, "view_deg": vd, "alpha": al,
                    "exponent": exponent_of_alpha(al) if model != "ward" else "",
                    "sigma_u_est": su, "sigma_v_est": sv, "sigma_u_moments": tu, "sigma_v_moments": tv,
                    "scale_u": su / al, "scale_v": sv / al,
                    "method_rel_err_f64": max(abs(su / tu - 1), abs(sv / tv - 1)),
                    "method_rel_err_f32": e32,
                    "quadrature_rel_err": max(abs(tu / fu - 1), abs(tv / fv - 1)),
                    "specular_albedo": float(est["specular_albedo"][0, 0, 0, i]),
                    "fresnel_sigma_ratio": (float(est["roughness"][0, 0, 0, i]) / float(nof["roughness"][0, 0, 0, i])
                                            if nof is not None else ""),
                    "fresnel_sigma_v_ratio": (float(est["roughness"][0, 1, 0, i]) / float(nof["roughness"][0, 1, 0, i])
                                              if nof is not None else ""),
                    "fresnel_albedo_ratio": (float(est["specular_albedo"][0, 0, 0, i])
                                             / float(nof["specular_albedo"][0, 0, 0, i]) if nof is not None else ""),
                }
                rows.append(row)
    csv_path = write_csv(args.out / "fig2_roughness_accuracy.csv", rows)
    png_path = args.out / "fig2_roughness_accuracy.png"
    _plot(rows, views, png_path)
    summary = _summary(rows)
    summary["seconds"] = time.perf_counter() - t0
    for k, v in summary.items():
        print(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    print(f"wrote {csv_path} and {png_path}")
    return summary


def _sel(rows, model, vd):
    r = [x for x in rows if x["model"] == model and x["view_deg"] == vd]
    return (np.array([x["alpha"] for x in r]), np.array([x["sigma_u_est"] for x in r]),
            np.array([x["sigma_v_est"] for x in r]), r)


def _plot(rows, views, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(2, 2, figsize=(11, 8.5))
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(views)))
    titles = {"ward": "(a) Ward (F = 1)", "ashikhmin_shirley": "(b) Ashikhmin-Shirley, F0 = 0.1"}
    for k, (model, _) in enumerate(MODELS):
        a = ax[0, k]
        for vd, c in zip(views, colours):
            al, su, sv, _ = _sel(rows, model, vd)
            a.plot(al, su, "-o", ms=3, color=c, label=f"view {vd:g} deg")
            a.plot(al, sv, "--s", ms=3, color=c)
        al = np.geomspace(al.min(), al.max(), 50)
        a.plot(al, math.sqrt(2) * al, "k:", lw=1.2, label="sqrt(2) alpha (narrow-lobe limit)")
        a.plot(al, al, color="0.6", lw=1, label="sigma = alpha")
        a.plot([], [], "k-o", ms=3, label="solid: sigma_u (across plane of incidence)")
        a.plot([], [], "k--s", ms=3, label="dashed: sigma_v (in plane of incidence)")
        log_ticks(a, TICKS)
        log_ticks(a, (0.01, 0.02, 0.05, 0.1, 0.2, 0.5), "y")
        xl = "Ward alpha (RMS slope)" if model == "ward" else "equivalent alpha = sqrt(2/(n+2)) of exponent n"
        a.set_xlabel(xl + " [dimensionless]")
        a.set_ylabel("estimated sigma [rad]")
        a.set_title(titles[model] + ": estimate vs model parameter")
        if model != "ward":
            sec = a.secondary_xaxis("top", functions=(exponent_of_alpha, alpha_of_exponent))
            sec.set_xlabel("AS exponent n")
        a.legend(loc="upper left")
    a = ax[1, 0]
    for k, (model, _) in enumerate(MODELS):
        for vd, c in zip(views, colours):
            al, su, sv, _ = _sel(rows, model, vd)
            ls = "-" if model == "ward" else "-."
            a.plot(al, su / al, ls, color=c, label=f"{'Ward' if k == 0 else 'AS'} u, {vd:g} deg")
            a.plot(al, sv / al, ls, color=c, alpha=0.5, lw=2.5)
    a.axhline(math.sqrt(2), color="k", ls=":", lw=1)
    log_ticks(a, TICKS)
    a.set_xlabel("alpha (Ward) / equivalent alpha (AS) [dimensionless]")
    a.set_ylabel("scale factor sigma / alpha")
    a.set_title("(c) model mapping: thin = sigma_u, thick = sigma_v (~sqrt(2) cos theta_v)")
    a.legend(ncol=2)
    a = ax[1, 1]
    for model, mk in (("ward", "o"), ("ashikhmin_shirley", "s")):
        r = [x for x in rows if x["model"] == model]
        name = "Ward" if model == "ward" else "AS"
        al = np.array([x["alpha"] for x in r])
        a.scatter(al, [max(x["method_rel_err_f64"], 1e-16) for x in r], marker=mk, s=12, color="C0",
                  label=f"{name}: estimate vs exact moments (float64 sim)")
        a.scatter(al, [max(x["method_rel_err_f32"], 1e-16) for x in r], marker=mk, s=12, color="C1",
                  label=f"{name}: same, float32 sim (default)")
        a.scatter(al, [max(x["quadrature_rel_err"], 1e-16) for x in r], marker=mk, s=12, color="C2",
                  label=f"{name}: quadrature vs 4x denser rule")
    a.set_yscale("log")
    log_ticks(a, TICKS)
    a.set_xlabel("alpha [dimensionless] (all view angles)")
    a.set_ylabel("relative error of sigma")
    a.set_title("(d) method error (moments are exact) and simulator accuracy")
    a.legend()
    fig.suptitle("Fig. 2 - roughness from 9 SH conditions, continuous emitter, exact integration")
    save(fig, path)


def _summary(rows) -> dict:
    w0 = [x for x in rows if x["model"] == "ward" and x["view_deg"] == 0.0]
    as_ = [x for x in rows if x["model"] == "ashikhmin_shirley"]
    return {
        "max_method_rel_err_f64": max(x["method_rel_err_f64"] for x in rows),
        "max_method_rel_err_f32": max(x["method_rel_err_f32"] for x in rows),
        "max_quadrature_rel_err": max(x["quadrature_rel_err"] for x in rows),
        "ward_scale_normal_alpha_min": w0[0]["scale_u"],
        "ward_scale_normal_alpha_max": w0[-1]["scale_u"],
        "as_fresnel_sigma_ratio_maxdev": max(abs(x["fresnel_sigma_ratio"] - 1) for x in as_),
        "as_fresnel_albedo_ratio_min": min(x["fresnel_albedo_ratio"] for x in as_),
        "as_fresnel_albedo_ratio_max": max(x["fresnel_albedo_ratio"] for x in as_),
    }


if __name__ == "__main__":
    main(sys.argv[1:])
