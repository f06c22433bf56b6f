"""Benchmark: what the per-pixel uncertainty (:mod:`roughtorch.uncertainty`) adds to the estimator's time.

For each method (``full`` with the 9 SH conditions, ``isotropic`` with the paper's 7, ``limited`` with the
LCD set of eq. 9), RGB specular + diffuse responses of a ``--size``² sphere (the exact forward model of
``scripts/bench_estimator.py``) are processed in tiles of ``--tile``² pixels, as ``roughtorch fit`` does:

- ``estimator``: :class:`~roughtorch.estimator.Estimator` on every tile (eager torch, CPU, float32);
- ``uncertainty``: :func:`roughtorch.uncertainty.standard_errors` on the same tiles (the response variances
  given, as the fit computes them once per capture);
- ``variances``: :func:`roughtorch.uncertainty.pair_variances` / ``image_variance`` of the images (numpy;
  the images themselves are made once, outside the timing, as the fit has them decoded),
  the rest of what the fit adds;
- ``one chain``: :func:`roughtorch.uncertainty.estimate_with_errors` on the same tiles, the maps and their
  standard errors together, as ``roughtorch fit`` computes them (the errors take the estimator's unknowns
  and lobe statistics instead of computing them again).

Every figure is the median over ``--repeats`` rounds of the process's CPU time (use ``--threads 1``: then it
is the work done, whatever else runs on the machine), the estimator, the uncertainty and the one chain timed
in turn in each round (the variances in rounds of their own); each ratio is the median of the rounds' ratios: ``ratio`` = (uncertainty + variances) / estimator, and
``ratio_unc`` = uncertainty / estimator (the per-pixel propagation alone), ``added`` = (one chain -
estimator) / estimator: what the standard errors add to the estimator's time when computed with it.
``--compile`` compiles the estimator's blocks (:meth:`~roughtorch.estimator.Estimator.compile_blocks`) and so
the standard errors' (they follow the estimator); the warm-up call compiles (minutes on 2 cores).
``--flush-denormal`` sets :func:`torch.set_flush_denormal` for the run: the bench sphere's float32 rows
produce denormal intermediates (products of nearly orthogonal directions), which cost ~100x per operation on
x86 CPUs in both the estimator and the uncertainty.

    python scripts/bench_uncertainty.py                # 1024², tiles of 256², all methods
    python scripts/bench_uncertainty.py --quick        # 256², 3 repeats
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_estimator import SETS, sphere_responses

from roughtorch import Estimator
from roughtorch.uncertainty import (
    estimate_with_errors,
    image_variance,
    pair_variances,
    standard_errors,
)


def _interleaved(fns, repeats: int) -> list[list[float]]:
    """CPU times of this process (``time.process_time``) of each of ``fns``, called in turn ``repeats``
    times after one warm-up round: with one torch thread the work done, unlike wall time insensitive to other
    jobs on a shared machine; in turn, so that each round's ratios compare the same minutes of the machine."""
    for fn in fns:  # warm-up
        fn()
    ts: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, t in zip(fns, ts):
            t0 = time.process_time()
            fn()
            t.append(time.process_time() - t0)
    return ts


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--methods", default="full,isotropic,limited")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    ap.add_argument("--quick", action="store_true", help="256², 3 repeats")
    ap.add_argument("--compile", action="store_true",
                    help="Estimator.compile_blocks() (torch.compile), which the standard errors' blocks follow")
    ap.add_argument("--flush-denormal", action="store_true",
                    help="torch.set_flush_denormal(True) for this run (float32 denormals slow both paths on x86)")
    args = ap.parse_args(argv)
    if args.quick:
        args.size, args.repeats = 256, 3
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.flush_denormal:
        torch.set_flush_denormal(True)
    print(f"size {args.size}^2, tiles {args.tile}^2, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"flush denormals {args.flush_denormal}, compiled {args.compile}")
    for method in args.methods.split(","):
        _bench(method, args)


def _bench(method: str, args: argparse.Namespace) -> None:
    """Time one method (module docstring) and print one line."""
    est = Estimator(SETS[method], method)
    if args.compile:
        est.compile_blocks()
    spec, diff, view = sphere_responses(est.patterns, args.size)[:3]
    shot, read = 1e-5, 5e-5
    H = W = args.size
    t = args.tile
    tiles = [(r, min(r + t, H), c, min(c + t, W)) for r in range(0, H, t) for c in range(0, W, t)]

    par, cr = (spec + diff / 2).numpy(), (diff / 2).numpy()  # the decoded images, as the fit has them

    def variances():
        return pair_variances(image_variance(par, shot, read), image_variance(cr, shot, read))

    vs, vd, _ = variances()
    vs, vd = torch.from_numpy(vs), torch.from_numpy(vd)

    def run_est():
        with torch.inference_mode():
            for r0, r1, c0, c1 in tiles:
                est(spec[..., r0:r1, c0:c1], diff[..., r0:r1, c0:c1], view[..., r0:r1, c0:c1])

    def run_unc():
        with torch.no_grad():
            for r0, r1, c0, c1 in tiles:
                standard_errors(est, spec[..., r0:r1, c0:c1], diff[..., r0:r1, c0:c1], view[..., r0:r1, c0:c1],
                                vs[..., r0:r1, c0:c1], vd[..., r0:r1, c0:c1])

    def run_both():
        with torch.inference_mode():
            for r0, r1, c0, c1 in tiles:
                estimate_with_errors(est, spec[..., r0:r1, c0:c1], diff[..., r0:r1, c0:c1], view[..., r0:r1, c0:c1],
                                     vs[..., r0:r1, c0:c1], vd[..., r0:r1, c0:c1])

    te, tu, tb = _interleaved((run_est, run_unc, run_both), args.repeats)
    tv = _interleaved((variances,), args.repeats)[0]  # alone: between the others its arrays are faulted in anew
    mpix = H * W / 1e6
    ratio = statistics.median((u + v) / e for e, u, v in zip(te, tu, tv))
    ratio_unc = statistics.median(u / e for e, u in zip(te, tu))
    added = statistics.median((b - e) / e for e, b in zip(te, tb))
    te, tu, tb, tv = (statistics.median(t) for t in (te, tu, tb, tv))
    print(f"{method:10s} estimator {te * 1e3:8.1f} ms ({mpix / te:6.2f} Mpix/s)   uncertainty {tu * 1e3:8.1f} ms   "
          f"one chain {tb * 1e3:8.1f} ms   variances {tv * 1e3:7.1f} ms   "
          f"ratio (uncertainty + variances) / estimator {ratio:5.2f}   ratio_unc {ratio_unc:5.2f}   "
          f"added {added:5.2f}   CPU ns/pixel: estimator {te / (H * W) * 1e9:6.0f} uncertainty "
          f"{tu / (H * W) * 1e9:6.0f} added {(tb - te) / (H * W) * 1e9:6.0f}",
          flush=True)


if __name__ == "__main__":
    main()
