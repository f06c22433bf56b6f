"""Fig. 4: tangent recovery on a flat anisotropic disk with a rotating tangent frame.

Setup: the plane z = 0 (normal +z), a disk of radius 1 stage unit, anisotropic Ward with the paper's
parameters used *directly* as the model's ``alpha_u = 0.3`` (along the tangent) and ``alpha_v = 0.1``
(the measured model-independent sigmas are then ~sqrt(2) alpha; the CSV reports them).  The tangent turns
with position, ``angle = atan2(y, x)`` (tangents along the radius, the frame rotates once around the
centre), applied as the material's per-pixel ``tangent_angle`` about the normal from the base tangent +x.
Ideal continuous emitter, 9 SH conditions, specular part only, ``full`` estimator; orthographic cameras
along the normal and tilted by ``--tilt`` degrees (default 45) about the stage y axis.

Errors, per pixel on the disk: the *azimuth* error, the axial angle (modulo 180 deg) between the estimated
tangent projected into the true surface plane and the true tangent (what a tangent map is used for), and
the 3D axial angle, which also contains the tilt of the estimated specular normal (at oblique view the
mean of the reflected lobe is off the mirror direction, so the half vector of mean and view is not the
normal; its error is reported as ``specular_normal_err_*``).  The CSV has one row per view with the median, 95th percentile and maximum error and the
median estimated sigmas; the PNG shows the error maps (image space) and histograms.

Writes ``fig4_tangent_recovery.png`` and ``fig4_tangent_recovery.csv``.
Usage: ``python scripts/fig4_tangent_recovery.py [--out DIR] [--quick]``.
"""
from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch
from _figures import angle_deg, estimate, parse_args, pyplot, save, write_csv

from roughtorch.calib.camera import OrthographicCamera
from roughtorch.patterns import SH_9
from roughtorch.sim import Material, plane_scene, simulate_capture
from roughtorch.sim.scenes import rotate_tangent

ALPHA_U, ALPHA_V = 0.3, 0.1


def _view(size: int, tilt_deg: float) -> dict:
    a = math.radians(tilt_deg)
    cam = OrthographicCamera(size, size, view=(math.sin(a), 0.0, math.cos(a)), up=(0.0, 1.0, 0.0),
                             pixel_size=2.2 / size)
    scene = plane_scene(camera=cam)
    o, d = cam.rays(torch.float64)
    p = o - (o[:, 2:3] / d[:, 2:3]) * d  # ray / plane z = 0 intersection, (1, 3, H, W)
    x, y = p[0, 0], p[0, 1]
    angle = torch.atan2(y, x)
    disk = (x * x + y * y <= 1.0) & scene.mask[0, 0]
    mat = Material("ward", {"alpha_u": ALPHA_U, "alpha_v": ALPHA_V}, diffuse_albedo=(0.0, 0.0, 0.0),
                   tangent_angle=angle)
    sim = simulate_capture(scene, mat, SH_9, "none")
    maps = estimate(sim.specular, scene.view)
    true_t = rotate_tangent(scene.normal, scene.tangent, angle)
    est_t = maps["tangent"].to(torch.float64)
    err3d = angle_deg(est_t, true_t, axial=True)[0]
    in_plane = est_t - (est_t * scene.normal).sum(1, keepdim=True) * scene.normal
    err = angle_deg(in_plane, true_t, axial=True)[0]
    nerr = angle_deg(maps["specular_normal"], scene.normal)[0]
    valid = disk & (maps["mask"][0, 0] > 0)
    return {"err": err, "err3d": err3d, "nerr": nerr, "valid": valid, "disk": disk, "maps": maps}


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(__doc__, argv)
    t0 = time.perf_counter()
    size = 40 if args.quick else 200
    tilt = 45.0
    rows, results = [], {}
    for vd in (0.0, tilt):
        res = _view(size, vd)
        e = res["err"][res["valid"]].numpy()
        e3 = res["err3d"][res["valid"]].numpy()
        ne = res["nerr"][res["valid"]].numpy()
        su = res["maps"]["roughness"][0, 0][res["valid"]].double()
        sv = res["maps"]["roughness"][0, 1][res["valid"]].double()
        rows.append({"view_deg": vd, "alpha_u": ALPHA_U, "alpha_v": ALPHA_V,
                     "disk_pixels": int(res["disk"].sum()), "valid_pixels": int(res["valid"].sum()),
                     "err_median_deg": float(np.median(e)), "err_p95_deg": float(np.percentile(e, 95)),
                     "err_max_deg": float(e.max()), "err_mean_deg": float(e.mean()),
                     "err3d_median_deg": float(np.median(e3)), "err3d_p95_deg": float(np.percentile(e3, 95)),
                     "specular_normal_err_median_deg": float(np.median(ne)),
                     "specular_normal_err_max_deg": float(ne.max()),
                     "sigma_u_median": float(su.median()), "sigma_v_median": float(sv.median()),
                     "sigma_u_over_alpha_u": float(su.median()) / ALPHA_U,
                     "sigma_v_over_alpha_v": float(sv.median()) / ALPHA_V})
        results[vd] = res
    csv_path = write_csv(args.out / "fig4_tangent_recovery.csv", rows)
    png_path = args.out / "fig4_tangent_recovery.png"
    _plot(results, rows, png_path)
    summary = {f"view{r['view_deg']:g}_{k}": r[k] for r in rows for k in ("err_median_deg", "err_p95_deg", "err_max_deg")}
    summary["seconds"] = time.perf_counter() - t0
    for k, v in summary.items():
        print(f"{k}: {v:.4g}")
    print(f"wrote {csv_path} and {png_path}")
    return summary


def _plot(results, rows, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(2, 3, figsize=(13, 8))
    for k, (vd, res) in enumerate(results.items()):
        row = rows[k]
        t = res["maps"]["tangent"][0].double()
        ang = torch.rad2deg(torch.atan2(t[1], t[0])).remainder(180.0)
        ang = torch.where(res["valid"], ang, torch.full_like(ang, float("nan"))).numpy()
        a = ax[k, 0]
        im = a.imshow(ang, cmap="twilight", vmin=0, vmax=180)
        a.set_title(f"view {vd:g} deg: estimated tangent direction (stage x-y azimuth)")
        a.set_xlabel("image column [px]"), a.set_ylabel("image row [px]")
        fig.colorbar(im, ax=a, label="azimuth mod 180 [deg]")
        err = torch.where(res["valid"], res["err"], torch.full_like(res["err"], float("nan"))).numpy()
        a = ax[k, 1]
        im = a.imshow(err, cmap="magma", vmin=0, vmax=max(1e-3, float(np.nanpercentile(err, 99.5))))
        a.set_title(f"view {vd:g} deg: tangent azimuth error (in the surface plane)")
        a.set_xlabel("image column [px]"), a.set_ylabel("image row [px]")
        fig.colorbar(im, ax=a, label="error [deg]")
        a = ax[k, 2]
        e = err[np.isfinite(err)]
        e3 = res["err3d"][res["valid"]].numpy()
        a.hist(e, bins=60, color="C0", alpha=0.8, label="azimuth in the surface plane")
        a.hist(e3, bins=60, color="C1", alpha=0.5, label="3D angle (incl. specular-normal tilt)")
        a.axvline(row["err_median_deg"], color="k", ls="--", label=f"median {row['err_median_deg']:.3g} deg")
        a.axvline(row["err_p95_deg"], color="C3", ls=":", label=f"95th pct {row['err_p95_deg']:.3g} deg")
        a.set_yscale("log")
        a.set_xlabel("tangent angular error [deg]"), a.set_ylabel("pixels")
        a.set_title(f"view {vd:g} deg: histogram ({row['valid_pixels']} disk pixels)")
        a.legend()
    fig.suptitle(f"Fig. 4 - tangent recovery, flat disk, Ward alpha_u = {ALPHA_U:g}, alpha_v = {ALPHA_V:g}, "
                 "tangent angle = atan2(y, x), continuous emitter, 9 SH")
    save(fig, path, dpi=85)


if __name__ == "__main__":
    main(sys.argv[1:])
