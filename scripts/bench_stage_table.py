"""Benchmark: build the stage-aware look-up table for a 142-LED geodesic layout, as ``fit --model`` does on
first use of a new ``lights.csv`` (default grid, 16 stage orientations, 200 round-trip accuracy points, and
the inverse table the inversion starts from).

Prints the median of ``--repeats`` runs (wall seconds; CPU seconds beside them, since the wall time on a shared
machine depends on the others' load) for the forward table, the inverse table and the total.  ``--baseline``
also times, in the same process, the per-node reference method the fast build replaced
(:func:`roughtorch.mapping.build.stage_moments_per_node`) on ``--baseline-rotations`` of the 16 orientations,
extrapolates it to 16 (the cost is linear in the orientation count), prints the old/new ratio of the forward
build and the largest difference between the two tables.
Usage: ``python scripts/bench_stage_table.py [--model ward] [--threads 2] [--repeats 3] [--baseline]``.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from roughtorch import mapping as M  # noqa: E402
from roughtorch.calib.leds import geodesic_layout  # noqa: E402
from roughtorch.mapping import build as B  # noqa: E402


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="ward", choices=M.MAPPED_MODELS)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", action="store_true")
    ap.add_argument("--baseline-rotations", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    lay = geodesic_layout(142)
    leds = (lay.directions, lay.weights)
    os.environ["ROUGHTORCH_CACHE"] = tempfile.mkdtemp(prefix="bench_stage_")  # never reuse a cached inverse
    d = torch.as_tensor(lay.directions, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    wt = torch.as_tensor(lay.weights, dtype=torch.float64).reshape(-1)
    runs = []
    for _ in range(args.repeats):
        # what build_table(model, leds) does, in two timed halves: the forward table, then the round-trip
        # accuracy (200 points), which builds the inverse table the inversion starts from
        tab, w_fwd, c_fwd = _timed(lambda: M.build_table(args.model, leds=leds, accuracy_points=0))
        acc, w_acc, c_acc = _timed(lambda: M.round_trip_accuracy(tab, 200, leds=(d, wt)))  # noqa: B023
        os.environ["ROUGHTORCH_CACHE"] = tempfile.mkdtemp(prefix="bench_stage_")
        runs.append((w_fwd, c_fwd, w_acc, c_acc))
        print(f"  run: forward {w_fwd:.2f} s wall ({c_fwd:.2f} s CPU); inverse table + accuracy {w_acc:.2f} s wall "
              f"({c_acc:.2f} s CPU); total {w_fwd + w_acc:.2f} s", flush=True)
    med = [statistics.median(r[i] for r in runs) for i in range(4)]
    print(f"stage table ({args.model}, 142 LEDs, grid {tuple(len(a) for a in tab.axes)}, 16 orientations, "
          f"{args.threads} threads): median total {med[0] + med[2]:.2f} s wall ({med[1] + med[3]:.2f} s CPU); "
          f"forward {med[0]:.2f} s, inverse table + accuracy {med[2]:.2f} s")
    print(f"accuracy: alpha {100 * acc['alpha_rel_err_median']:.2f} % median, "
          f"{100 * acc['alpha_rel_err_p95']:.2f} % p95 (resolvable fraction {acc['resolvable_fraction']:.2f})")
    if args.baseline:
        axes = M.TableGrid().axes(args.model in M.ISOTROPIC_MODELS)
        Rs = B._random_rotations(16)[: args.baseline_rotations]
        _, w_old, c_old = _timed(lambda: [B.stage_moments_per_node(args.model, axes, d, wt, R) for R in Rs])
        _, w_new, c_new = _timed(lambda: [B._stage_orientation(args.model, axes, d, wt, R) for R in Rs])
        scale = 16 / len(Rs)
        print(f"baseline (per-node method, {len(Rs)} of 16 orientations, x{scale:g}): forward {w_old * scale:.1f} s "
              f"wall ({c_old * scale:.1f} s CPU) against {w_new * scale:.1f} s ({c_new * scale:.1f} s CPU) for the "
              f"same orientations: ratio {w_old / w_new:.1f}x wall, {c_old / c_new:.1f}x CPU")
        ref = M.build_table(args.model, leds=leds, grid=M.TableGrid(n_alpha=5, n_q=4, n_phi=4, n_theta=6),
                            n_rot=4, accuracy_points=0, per_node=True)
        new = M.build_table(args.model, leds=leds, grid=M.TableGrid(n_alpha=5, n_q=4, n_phi=4, n_theta=6),
                            n_rot=4, accuracy_points=0)
        diff = np.abs(ref.values - new.values).max(axis=(0, 1, 2, 3))
        print("largest |old - new| per column (small grid):", " ".join(f"{x:.1e}" for x in diff))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
