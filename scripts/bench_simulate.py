"""Benchmark: simulate a 512x512 Ward sphere, 9 SH conditions x 2 polarizations (continuous emitter).

Moments are computed once per pixel by the quadrature of ``roughtorch.sim.quadrature`` and every pattern
follows linearly, so this measures the quadrature.  Prints the median of ``--repeats`` runs (seconds).
Usage: ``python scripts/bench_simulate.py [--size 512] [--threads 2] [--repeats 3] [--rule 32,48]``.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from roughtorch.sim import Material, QuadratureRule, simulate_capture, sphere_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rule", default="32,48", help="n_radial,n_azimuth")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    nr, na = (int(v) for v in args.rule.split(","))
    rule = QuadratureRule(nr, na)
    scene = sphere_scene(args.size)
    mat = Material(brdf="ward", params={"alpha_u": 0.1, "alpha_v": 0.3})
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = simulate_capture(scene, mat, polarization="cross_parallel", rule=rule)
        imgs = [im for _, im in res.images()]
        times.append(time.perf_counter() - t0)
    px = int(scene.mask.sum())
    print(f"simulate {args.size}x{args.size} sphere ({px} object pixels), {len(imgs)} images, rule {nr}x{na}, "
          f"{args.threads} threads: median {statistics.median(times):.1f} s over {args.repeats} runs "
          f"({[round(t, 1) for t in times]})")


if __name__ == "__main__":
    main()
