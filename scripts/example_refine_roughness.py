"""Recover roughness maps from photographs by gradient descent through the differentiable renderer.

Pipeline (all in this script, runnable on CPU in well under a minute with ``--quick``):

1. A Ward sphere with spatially varying anisotropic roughness is the ground truth.
2. "Photographs": renderings of it under a few point lights (``roughtorch.render``), as a validation
   stage would take them.
3. The estimator's output: exact reflectance moments of each pixel under a continuous emitter (simulator
   quadrature) reduced by ``roughtorch.estimator.maps_from_moments`` to sigma_u, sigma_v, specular normal
   and tangent, then the paper's single scale factor ``alpha = sigma / sqrt(2)`` as the starting point
   (biased at oblique views: that is what the descent must fix).  ``--start mapping`` starts from
   ``roughtorch.mapping.apply_mapping`` instead (already accurate; the descent then only polishes).
4. Adam on ``log alpha_u, log alpha_v`` per pixel, loss = ``roughtorch.loss.ReconstructionLoss("log")``
   between renderings and photographs over the mask.

Prints the median relative roughness error before and after, and the loss curve.  Measured (CPU, 32x32,
200 steps): from the scale factor 16 % -> 11 % (pixels that no light's highlight reaches keep their start,
and the estimator's uncorrected normals/tangents limit the fit); from the mapping 0.3 % -> 0.3 %.

    python scripts/example_refine_roughness.py [--size 24] [--steps 150] [--start scale|mapping] [--quick]
"""
from __future__ import annotations

import argparse
import math
import time

import torch

from roughtorch import mapping, render
from roughtorch.brdf import evaluate
from roughtorch.estimator import maps_from_moments
from roughtorch.loss import ReconstructionLoss
from roughtorch.sim import integrate_moments


def sphere(size: int):
    s = torch.linspace(-0.92, 0.92, size, dtype=torch.float64)
    y, x = torch.meshgrid(-s, s, indexing="ij")
    r2 = x * x + y * y
    mask = r2 < 0.8  # keep view angles below ~63 degrees
    z = torch.sqrt((1 - r2).clamp_min(1e-6))
    n = torch.stack([x, y, z], 0)[None]
    t = torch.stack([-y, x, torch.zeros_like(x)], 0)[None]  # circumferential tangents
    t = t + torch.tensor([1e-3, 0, 0], dtype=torch.float64).reshape(1, 3, 1, 1)
    t = t - (t * n).sum(1, keepdim=True) * n
    t = t / t.norm(dim=1, keepdim=True)
    au = 0.12 + 0.15 * (x + 1) / 2  # roughness varies across the sphere
    av = au * (0.5 + 0.3 * (y + 1) / 2)
    return n, t, au[None, None], av[None, None], mask[None, None]


def estimator_maps(n, t, au, av, view):
    """Exact moments of every pixel (continuous emitter) -> the estimator's maps."""
    B, _, H, W = n.shape
    nn_, tt, vv = (a.permute(0, 2, 3, 1).reshape(-1, 3) for a in (n, t, view.expand_as(n)))
    a_u, a_v = au.reshape(-1), av.reshape(-1)

    def fn(w, idx):
        f = evaluate("ward", w, vv[idx, None].expand_as(w), nn_[idx, None].expand_as(w), tt[idx, None].expand_as(w),
                     alpha_u=a_u[idx, None], alpha_v=a_v[idx, None])
        return f * (w * nn_[idx, None]).sum(-1).clamp_min(0)

    r0 = 2 * (nn_ * vv).sum(-1, keepdim=True) * nn_ - vv
    m0, m1, m2 = integrate_moments(fn, r0, nn_, (torch.minimum(a_u, a_v) * 0.5).clamp_min(2e-3))
    img = lambda x: x.reshape(B, 1, H, W, *x.shape[1:])  # noqa: E731
    return maps_from_moments(img(m0), img(m1), img(m2), view)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=0.03)
    ap.add_argument("--start", choices=("scale", "mapping"), default="scale")
    ap.add_argument("--quick", action="store_true", help="16x16 pixels, 80 steps")
    args = ap.parse_args()
    if args.quick:
        args.size, args.steps = 16, 80
    t0 = time.perf_counter()
    n, t, au, av, mask = sphere(args.size)
    H = W = args.size
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, H, W)
    truth = {"diffuse_albedo": torch.full((1, 3, H, W), 0.15, dtype=torch.float64), "diffuse_normal": n,
             "specular_albedo": torch.full((1, 3, H, W), 0.8, dtype=torch.float64), "specular_normal": n,
             "tangent": t, "brdf_ward": torch.cat([au, av], 1)}
    points = n.clone()  # unit sphere at the origin
    lights = render.point_lights([[2.0, 1.5, 4.0], [-2.5, 0.5, 3.5], [0.5, -2.5, 3.0], [0.0, 0.0, 5.0]],
                                 [[25.0], [25.0], [20.0], [30.0]])
    photos = [render.render_lights(truth, view, render.Lights(lights.kind, lights.vectors[i:i + 1], lights.intensity[i:i + 1]),
                                   "ward", points=points) for i in range(4)]

    est = estimator_maps(n, t, au, av, view)
    if args.start == "mapping":
        start = mapping.apply_mapping(est, view, "ward")["brdf_ward"]
    else:
        start = est["roughness"] / math.sqrt(2.0)
    m = mask.to(torch.float64)
    log_a = torch.log(start.clamp_min(1e-3)).clone().requires_grad_(True)
    opt = torch.optim.Adam([log_a], lr=args.lr)
    crit = ReconstructionLoss("log")
    # the renderer gets the estimator's geometry (specular normal and tangent of the lobe)
    maps = dict(truth, specular_normal=est["specular_normal"], tangent=est["tangent"])
    if args.start == "mapping":
        mm = mapping.apply_mapping(est, view, "ward")
        maps["specular_normal"], maps["tangent"] = mm["surface_normal"], mm["surface_tangent"]

    def err(a):
        rel = torch.cat([(a[:, 0] / au[:, 0] - 1).abs()[mask[:, 0]], (a[:, 1] / av[:, 0] - 1).abs()[mask[:, 0]]])
        return float(rel.median())

    print(f"start ({args.start}): median |alpha error| = {100 * err(start):.2f} %")
    for step in range(args.steps + 1):
        opt.zero_grad()
        a = torch.exp(log_a)
        # keep alpha_u >= alpha_v ordering implicit: both are free per pixel
        loss = sum(crit(render.render_lights(dict(maps, brdf_ward=a), view,
                                             render.Lights(lights.kind, lights.vectors[i:i + 1], lights.intensity[i:i + 1]),
                                             "ward", points=points), photos[i], m) for i in range(4))
        if step % max(1, args.steps // 5) == 0:
            print(f"step {step:4d}  loss {float(loss.detach()):.3e}  median |alpha error| {100 * err(a.detach()):.2f} %")
        if step < args.steps:
            loss.backward()
            opt.step()
    print(f"done in {time.perf_counter() - t0:.1f} s: median |alpha error| = {100 * err(torch.exp(log_a.detach())):.2f} %")


if __name__ == "__main__":
    main()
