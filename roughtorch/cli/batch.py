"""``roughtorch batch CAPTURE_DIR... --out DIR``: fit many captures as Dask tasks (:mod:`roughtorch.batch`).

Each capture goes through the same code as ``roughtorch fit`` into ``DIR/<capture name>/``; the table of
results is ``DIR/batch.json``.  A local cluster by default (one worker process per core), or
``--scheduler tcp://host:8786`` for a running one.  Exit status: 0 every capture fitted or already
complete, 3 some captures failed (their one-line errors are in the table and on stderr), 2 bad arguments
(nothing written), 1 internal error.  Needs ``pip install 'roughtorch[batch]'``.
"""
from __future__ import annotations

import argparse
import sys

from ..batch import MODELS
from ..estimator import METHODS
from ..io.responses import SERIES_METHODS

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``batch`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["a", "b", "--out", "fits"])
        >>> args.captures, args.out, args.retries, args.workers
        (['a', 'b'], 'fits', 2, None)
    """
    p = subparsers.add_parser(
        "batch",
        help="fit many capture folders as Dask tasks (local cluster or a running scheduler)",
        description="Fit many captures, one Dask task each (the same code as roughtorch fit), into DIR/<capture name>/, "
        "with the table of results in DIR/batch.json.  A capture whose outputs are complete for the same inputs and "
        "options is skipped (--force refits).  Exit status: 0 all fitted or skipped, 3 some failed, 2 bad arguments, "
        "1 internal error.  Needs pip install 'roughtorch[batch]'.",
    )
    p.add_argument("captures", nargs="+", metavar="CAPTURE_DIR", help="capture folders (or capture.json files)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder: one sub-folder per capture + batch.json")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler (e.g. tcp://host:8786, from dask-jobqueue or dask scheduler); "
                   "default: a local cluster on this machine")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--force", action="store_true", help="refit captures whose outputs are already complete")
    p.add_argument("--retries", type=int, default=2, metavar="N",
                   help="re-runs of a capture after an unexpected error or a worker's death (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="auto (default: follows each capture's setup), full, isotropic or limited")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda, on the workers")
    p.add_argument("--tile", type=int, default=256, metavar="PIXELS", help="tile edge in pixels (default 256)")
    p.add_argument("--polarizer-fit", choices=SERIES_METHODS, default="lstsq", dest="series",
                   help="polarizer-angle series: lstsq sinusoid fit (default) or max_min (the paper's)")
    p.add_argument("--no-previews", action="store_true", help="do not write previews/*.png")
    p.add_argument("--model", choices=MODELS,
                   help="also write the model maps of roughtorch fit --model (brdf_<model>.exr, surface_normal.exr, ...)")
    p.add_argument("--refine", action="store_true", help="with --model: refine per pixel (as roughtorch fit --refine)")
    p.add_argument("--refine-iterations", type=int, default=60, metavar="N",
                   help="optimiser iterations of --refine (default 60)")
    return p


def run(args: argparse.Namespace) -> int:
    from ..batch import dashboard_link, fit_many

    quiet = args.quiet

    def started(client) -> None:
        if quiet:
            return
        info = client.scheduler_info()
        link = dashboard_link(client)
        where = args.scheduler or "a local cluster"
        print(f"roughtorch batch: {len(args.captures)} capture(s) on {where} ({info.get('address')}, "
              f"{len(client.nthreads())} worker(s))", file=sys.stdout)
        print(f"  dashboard: {link}" if link else
              "  dashboard: not available (the scheduler needs bokeh>=3.1: pip install 'bokeh>=3.1')", file=sys.stdout)
        sys.stdout.flush()

    rows = fit_many(args.captures, args.out, scheduler=args.scheduler, workers=args.workers, force=args.force,
                    retries=args.retries, progress=not quiet, on_start=started, method=args.method,
                    device=args.device, tile=args.tile, series=args.series, previews=not args.no_previews,
                    model=args.model, refine=args.refine, refine_iterations=args.refine_iterations)
    failed = [r for r in rows if r["status"] != "ok" and r["status"] != "skipped"]
    for r in failed:
        print(f"roughtorch batch: {r['name']}: failed: {r['error']}", file=sys.stderr)
    if not quiet:
        n = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped")}
        print(f"roughtorch batch: {n['ok']} fitted, {n['skipped']} already complete, {len(failed)} failed; "
              f"table in {args.out}/batch.json", file=sys.stdout)
    return 3 if failed else 0
