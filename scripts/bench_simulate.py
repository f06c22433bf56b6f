"""Benchmark: simulate a 512x512 Ward sphere, 9 SH conditions x 2 polarizations (continuous emitter).

Moments are computed once per pixel by the quadrature of ``roughtorch.sim.quadrature`` and every pattern
follows linearly, so this measures the quadrature.  Prints the median of ``--repeats`` runs (seconds).
``--baseline`` also times, interleaved in the same process, the same simulation with the model passed as a
callable, which takes the generic :func:`roughtorch.sim.integrate_moments` path (node direction vectors and the
``roughtorch.brdf`` function: the code path before the fused kernel of ``roughtorch.sim.lobe_kernel``), and
prints the largest relative difference of the specular ``M0`` and images between the two.
Usage: ``python scripts/bench_simulate.py [--size 512] [--threads 2] [--repeats 3] [--rule 48,96]
[--brdf ward] [--baseline]``.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from roughtorch import brdf as _brdf  # noqa: E402
from roughtorch.sim import Material, QuadratureRule, simulate_capture, sphere_scene  # noqa: E402


def _run(scene, mat, rule):
    t0 = time.perf_counter()
    res = simulate_capture(scene, mat, polarization="cross_parallel", rule=rule)
    imgs = [im for _, im in res.images()]
    return time.perf_counter() - t0, res, imgs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rule", default="48,96", help="n_radial,n_azimuth")
    ap.add_argument("--brdf", default="ward", choices=("ward", "beckmann", "ggx"))
    ap.add_argument("--baseline", action="store_true", help="also time the generic (pre-fused) path, interleaved")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    nr, na = (int(v) for v in args.rule.split(","))
    rule = QuadratureRule(nr, na)
    scene = sphere_scene(args.size)
    params = {"alpha_u": 0.1, "alpha_v": 0.3}
    mat = Material(brdf=args.brdf, params=params)
    fn = _brdf.MODELS[args.brdf].function
    generic = Material(brdf=lambda *a, **k: fn(*a, **k), params=params)  # a callable: integrate_moments path
    times, base = [], []
    for _ in range(args.repeats):
        t, res, imgs = _run(scene, mat, rule)
        times.append(t)
        if args.baseline:
            tb, ref, ref_imgs = _run(scene, generic, rule)
            base.append(tb)
    px = int(scene.mask.sum())
    print(f"simulate {args.size}x{args.size} {args.brdf} sphere ({px} object pixels), {len(imgs)} images, rule "
          f"{nr}x{na}, {args.threads} threads: median {statistics.median(times):.1f} s over {args.repeats} runs "
          f"({[round(t, 1) for t in times]})")
    if args.baseline:
        m0, r0 = res.moments.spec_m0, ref.moments.spec_m0
        d_m0 = ((m0 - r0).abs() / r0.abs()).max().item()
        d_img = max(((a - b).abs().max() / b.abs().max()).item() for a, b in zip(imgs, ref_imgs))
        print(f"generic integrate_moments path: median {statistics.median(base):.1f} s "
              f"({[round(t, 1) for t in base]}), speed-up {statistics.median(base) / statistics.median(times):.1f}x; "
              f"max rel. difference: specular M0 {d_m0:.1e}, images {d_img:.1e} (of each image's peak)")


if __name__ == "__main__":
    main()
