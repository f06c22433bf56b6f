"""Benchmark ``roughtorch batch``: captures per minute on a local Dask cluster against a serial loop of ``fit``.

Simulates one capture (:mod:`roughtorch.sim`: an anisotropic Ward sphere under the 9 SH conditions, cross /
parallel pairs, float32 EXR) and copies it ``--captures`` times, then, in the same run and on the same
inputs, ``--repeats`` times each:

* serial: :func:`roughtorch.pipeline.fit` on every capture in turn, in this process (torch with its default
  threads: the cheapest possible loop, without the per-capture start-up of a shell loop over
  ``roughtorch fit``);
* batch: :func:`roughtorch.batch.fit_many` on a ``LocalCluster`` of ``--workers`` single-threaded worker
  processes (started once, before the repeats; its start-up time is printed apart), into a new folder.

Both are warmed up first (one untimed serial fit, one untimed batch of ``--workers`` captures), and the
two alternate within each repeat, so that load from other processes affects both alike.

Prints the median captures/minute of each and their ratio, and checks that the batch's EXR maps are
byte-identical to the serial ones.  Not run by the tests::

    python scripts/bench_batch.py                       # 8 captures of 128 x 128, 2 workers, 5 repeats
    python scripts/bench_batch.py --captures 16 --size 256 --workers 4 --model ward
    python scripts/bench_batch.py --serial-threads 1     # the serial loop with the workers' torch threads
"""
from __future__ import annotations

import argparse
import math
import shutil
import statistics
import sys
import time
from pathlib import Path


def make_captures(work: Path, n: int, size: int) -> list[Path]:
    from roughtorch.patterns import SH_9
    from roughtorch.sim import Material, simulate_capture, sphere_scene
    from roughtorch.sim.capture_writer import write_capture

    first = work / "caps" / "cap00"
    res = simulate_capture(sphere_scene(size, view_angle=math.radians(20.0)),
                           Material("ward", {"alpha_u": 0.25, "alpha_v": 0.12}), SH_9)
    write_capture(res, first, ground_truth=False)
    paths = [first]
    for i in range(1, n):
        paths.append(shutil.copytree(first, work / "caps" / f"cap{i:02d}"))
    return paths


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--captures", type=int, default=8)
    ap.add_argument("--size", type=int, default=128, help="image edge in pixels (default 128)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--serial-threads", type=int, default=None,
                    help="torch threads of the serial loop (default: torch's default, usually the cores)")
    ap.add_argument("--model", default=None, help="also run the --model postprocess (e.g. ward)")
    ap.add_argument("--work", type=Path, default=Path("bench_batch_work"))
    ap.add_argument("--keep", action="store_true", help="keep the captures and outputs")
    args = ap.parse_args()

    import torch
    from distributed import Client

    from roughtorch.batch import default_workers, fit_many, local_cluster
    from roughtorch.cli.fit import _add_model_maps
    from roughtorch.pipeline import fit

    if args.serial_threads:
        torch.set_num_threads(args.serial_threads)
    shutil.rmtree(args.work, ignore_errors=True)
    t = time.perf_counter()
    paths = make_captures(args.work, args.captures, args.size)
    print(f"{args.captures} captures of {args.size}x{args.size} (18 images each) written in "
          f"{time.perf_counter() - t:.1f} s; {default_workers()} core(s), torch {torch.get_num_threads()} thread(s) "
          "in this process", flush=True)
    post = None
    if args.model:
        post = _add_model_maps(argparse.Namespace(model=args.model, device="cpu", refine=False, refine_iterations=1))

    t = time.perf_counter()
    cluster = local_cluster(args.workers)
    client = Client(cluster)
    startup = time.perf_counter() - t
    per_worker = max(1, default_workers() // args.workers)
    print(f"LocalCluster of {args.workers} worker process(es) x 1 thread (torch {per_worker} thread(s) each) "
          f"started in {startup:.1f} s", flush=True)

    serial, batch = [], []
    try:  # warm-up, not timed: first-use imports and allocations in this process and in every worker
        fit(paths[0], args.work / "warm_serial", quiet=True, postprocess=post)
        fit_many(paths[: args.workers], args.work / "warm_batch", client, torch_threads=per_worker, model=args.model)
        for r in range(args.repeats):
            (args.work / f"serial{r}").mkdir()
            t = time.perf_counter()
            for p in paths:
                fit(p, args.work / f"serial{r}" / p.name, quiet=True, postprocess=post)
            serial.append(time.perf_counter() - t)
            t = time.perf_counter()
            rows = fit_many(paths, args.work / f"batch{r}", client, torch_threads=per_worker, model=args.model)
            batch.append(time.perf_counter() - t)
            bad = [x for x in rows if x["status"] != "ok"]
            if bad:
                print(f"batch failed: {bad[0]['name']}: {bad[0]['error']}")
                return 1
            print(f"  repeat {r + 1}/{args.repeats}: serial {serial[-1]:.2f} s, batch {batch[-1]:.2f} s", flush=True)
    finally:
        client.close()
        cluster.close()

    same = all((args.work / "batch0" / p.name / f.name).read_bytes() == f.read_bytes()
               for p in paths for f in (args.work / "serial0" / p.name).glob("*.exr"))
    n = len(paths)
    s_rate = 60 * n / statistics.median(serial)
    b_rate = 60 * n / statistics.median(batch)
    print(f"serial loop of fit:          {s_rate:8.1f} captures/min  (median of {args.repeats}: "
          f"{statistics.median(serial):.2f} s for {n})")
    print(f"batch, {args.workers} local workers:     {b_rate:8.1f} captures/min  (median of {args.repeats}: "
          f"{statistics.median(batch):.2f} s for {n}; cluster start-up {startup:.1f} s not included)")
    print(f"ratio batch / serial:        {b_rate / s_rate:8.2f}")
    print(f"batch maps byte-identical to the serial fits: {'yes' if same else 'NO'}")
    if not args.keep:
        shutil.rmtree(args.work, ignore_errors=True)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
