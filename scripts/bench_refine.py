"""Benchmark: ``--refine`` throughput, batched Levenberg-Marquardt against the previous Adam path
(``roughtorch.refine_adam``; README, "Refinement (`fit --refine`)").

Fixed problem: simulated Ward pixels under the 9 SH conditions (continuous emitter): random normals up to
40 deg from the view, tangents, ``alpha_u, alpha_v`` in [0.05, 0.5] (``alpha_u`` uniform, anisotropy up to
2:1), albedo 0.25-0.75; the measured responses come from the simulator's fused quadrature
(:func:`roughtorch.sim.lobe_kernel.lobe_moments`, its default 48 x 96 rule, float64) with photo-like noise
(``--noise`` relative Gaussian, default 0.2%), float32 like ``roughtorch fit``.  The start is the truth
perturbed like a mapping output: roughness x U(0.88, 1.12), normal 1.5 deg and tangent 5 deg off
(``--start-noise`` scales these).

Prints, for ``--pixels`` pixels (default 8192) on ``--threads`` worker threads (default 2, as ``roughtorch
fit`` on a 2-core machine) and the median of ``--repeats`` runs (after one warm-up run): the LM's wall-clock
pixels/s and its pixels per CPU-second (``time.process_time`` of the process, all threads; the robust number
when other work shares the cores: wall-clock then measures the neighbours too), and the mean iterations per
pixel.  ``10,000`` pixels/s wall on 2 cores needs ``>= 5,000`` pixels per CPU-second (two workers of
:func:`roughtorch.threads.map_in_workers`, one per core).  In the same run the old path (``method="adam"``,
60 iterations, 24 x 32 mirror-centred nodes) on ``--old-pixels`` pixels and the ratio; for both, the median
data term, roughness error and normal error before/after and whether any pixel got worse.  ``uptime`` load
averages are printed before and after.
Usage: ``python scripts/bench_refine.py [--pixels 8192] [--old-pixels 48] [--threads 2] [--repeats 5]``.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from roughtorch.moments import responses_from_moments  # noqa: E402
from roughtorch.patterns import SH_9, PatternSet  # noqa: E402
from roughtorch.refine import refine_pixels  # noqa: E402
from roughtorch.sim.lobe_kernel import lobe_moments  # noqa: E402


def _scene(N: int, noise: float, start_noise: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=f64)  # noqa: E731
    th, az = torch.deg2rad(40 * rnd(N)), 2 * math.pi * rnd(N)
    n = torch.stack([th.sin() * az.cos(), th.sin() * az.sin(), th.cos()], -1)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=f64).expand(N, 3).clone()
    raw = torch.randn(N, 3, generator=g, dtype=f64)
    t = raw - (raw * n).sum(-1, keepdim=True) * n
    t = t / t.norm(dim=-1, keepdim=True)
    au = 0.05 + 0.45 * rnd(N)
    av = (au * (0.5 + 0.5 * rnd(N))).clamp_min(0.05)
    rho = 0.25 + 0.5 * rnd(N)
    c = 2 * (n * v).sum(-1, keepdim=True) * n - v
    scale = (2 * torch.minimum(au, av) * (n * v).sum(-1)).clamp(2e-3, 1.0)
    P = PatternSet.from_specs(SH_9)
    y = rho[:, None] * responses_from_moments(P, *lobe_moments("ward", c, n, v, t, {"alpha_u": au, "alpha_v": av},
                                                               scale, dtype=f64))
    y = y + noise * y.abs().amax(-1, keepdim=True) * torch.randn(y.shape, generator=g, dtype=f64)
    b = torch.linalg.cross(n, t, dim=-1)
    ang = torch.deg2rad(torch.tensor(1.5 * start_noise, dtype=f64))
    dirn = 2 * math.pi * rnd(N)[:, None]
    n0 = n + torch.tan(ang) * (dirn.cos() * t + dirn.sin() * b)
    n0 = n0 / n0.norm(dim=-1, keepdim=True)
    t0 = t + math.tan(math.radians(5.0 * start_noise)) * b
    k = lambda: 1 + 0.12 * start_noise * (2 * rnd(N) - 1)  # noqa: E731
    start = (n0, t0, au * k(), av * k())
    return P, y.float(), v.float(), (n, t, au, av), tuple(x.float() for x in start)


def _errors(out_n, out_au, out_av, truth):
    n, _, au, av = truth
    a = torch.cat([(out_au.double() / au - 1).abs(), (out_av.double() / av - 1).abs()])
    ang = torch.rad2deg(torch.acos((out_n.double() * n).sum(-1).clamp(-1, 1)))
    return float(a.median()), float(ang.median())


def _run(P, y, v, start, method, iterations, sl=slice(None)):
    n0, t0, au0, av0 = (x[sl] for x in start)
    c0, w0 = time.process_time(), time.perf_counter()
    out, rep = refine_pixels(P, "ward", y[sl], v[sl], n0, t0, au0, av0, iterations=iterations, method=method)
    return time.perf_counter() - w0, time.process_time() - c0, out, rep


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def _compare_old(P, y, v, truth, start, k, iterations, lm_px):
    """The previous path (Adam, 60 iterations) on the first ``k`` pixels, and the LM on the same pixels."""
    sl = slice(0, k)
    w, c, out_o, rep_o = _run(P, y, v, start, "adam", 60, sl)
    old_px = k / w
    _, _, out_l, rep_l = _run(P, y, v, start, "lm", iterations, sl)
    tr = tuple(x[sl] for x in truth)
    eo, el = _errors(out_o["normal"], out_o["a_u"], out_o["a_v"], tr), _errors(out_l["normal"], out_l["a_u"], out_l["a_v"], tr)
    print(f"old  Adam 60 iterations, {k} px: {old_px:,.1f} px/s wall ({k / c:,.1f} px per CPU-second); data term median "
          f"{rep_o.initial_median:.3e} -> {rep_o.final_median:.3e} (LM on the same pixels: {rep_l.final_median:.3e}); "
          f"roughness error {100 * eo[0]:.2f}% (LM {100 * el[0]:.2f}%), normal {eo[1]:.3f} deg (LM {el[1]:.3f})")
    print(f"speed-up LM / old: {lm_px / old_px:,.0f}x (wall, same run)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixels", type=int, default=8192)
    ap.add_argument("--old-pixels", type=int, default=48)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--start-noise", type=float, default=1.0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"load averages (1, 5, 15 min) before: {_load()}  [{os.cpu_count()} CPUs, torch threads {args.threads}]")
    P, y, v, truth, start = _scene(args.pixels, args.noise, args.start_noise)
    N = args.pixels
    _run(P, y, v, start, "lm", args.iterations, slice(0, min(N, 512)))  # warm-up (allocator, kernels, workers)
    walls, cpus = [], []
    for _ in range(args.repeats):
        w, c, out, rep = _run(P, y, v, start, "lm", args.iterations)
        walls.append(w)
        cpus.append(c)
    lm_px = N / statistics.median(walls)
    cpu_px = N / statistics.median(cpus)
    e0 = _errors(start[0], start[2], start[3], truth)
    e1 = _errors(out["normal"], out["a_u"], out["a_v"], truth)
    print(f"LM   {N} px, {args.threads} threads, {args.repeats} runs: median {lm_px:,.0f} px/s wall "
          f"(runs {[round(N / x) for x in walls]}), {cpu_px:,.0f} px per CPU-second "
          f"(runs {[round(N / x) for x in cpus]}); {rep.mean_iterations:.2f} iterations/pixel")
    print(f"     10,000 px/s wall on 2 cores needs >= 5,000 px per CPU-second: "
          f"{'met' if cpu_px >= 5000 else 'NOT met'} ({cpu_px / 5000:.1f}x the bar; on 2 otherwise idle cores "
          f"this is ~{2 * cpu_px:,.0f} px/s wall, an estimate)")
    print(f"     data term median {rep.initial_median:.3e} -> {rep.final_median:.3e}; roughness error median "
          f"{100 * e0[0]:.2f}% -> {100 * e1[0]:.2f}%; normal error median {e0[1]:.3f} -> {e1[1]:.3f} deg; "
          f"pixels worse: {int((rep.final > rep.initial).sum())}")
    if args.old_pixels > 0:
        _compare_old(P, y, v, truth, start, min(args.old_pixels, N), args.iterations, lm_px)
    print(f"load averages after: {_load()}")


if __name__ == "__main__":
    main()
