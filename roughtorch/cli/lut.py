"""``roughtorch lut``: build a look-up table mapping measured roughness to a BRDF model's parameters.

    roughtorch lut --model ward --out lut_ward.npz                 # continuous emitter
    roughtorch lut --model ward --lights lights.csv --out F.npz    # stage-aware (LED layout)
    roughtorch lut --model ward --lights lights.csv --cache        # into the cache used by fit

The table (``roughtorch.mapping``) tabulates the simulator's exact statistics over roughness, anisotropy,
tangent angle and view angle; its round-trip accuracy on held-out points is printed and stored in it.
"""
from __future__ import annotations

import argparse
import json
import time

from ..errors import RoughtorchError

GRIDS = {
    "default": dict(n_alpha=12, n_q=7, n_phi=10, n_theta=17),
    "fine": dict(n_alpha=16, n_q=9, n_phi=13, n_theta=17),
    "quick": dict(n_alpha=6, n_q=4, n_phi=5, n_theta=7),
}


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``lut`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["--model", "ggx"])
        >>> args.model, args.lights, args.grid, args.accuracy_points
        ('ggx', None, 'default', 200)
    """
    from ..mapping import MAPPED_MODELS

    p = subparsers.add_parser("lut", help="build a roughness -> BRDF-parameter look-up table",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, choices=MAPPED_MODELS, help="BRDF model")
    p.add_argument("--lights", metavar="FILE", help="lights.csv of an LED stage (default: continuous emitter)")
    p.add_argument("--out", metavar="FILE", help="output .npz (required unless --cache)")
    p.add_argument("--cache", action="store_true", help="store in the table cache ($ROUGHTORCH_CACHE or ~/.cache/roughtorch)")
    p.add_argument("--grid", choices=tuple(GRIDS), default="default", help="table resolution (default: default)")
    p.add_argument("--rotations", type=int, default=16, help="stage orientations averaged per node (LED tables)")
    p.add_argument("--accuracy-points", type=int, default=200, help="held-out points for the accuracy report")
    return p


def run(args: argparse.Namespace) -> int:
    from .. import mapping as M

    if not args.out and not args.cache:
        raise RoughtorchError("lut: expected --out FILE or --cache")
    if args.rotations < 1 or args.accuracy_points < 0:
        raise RoughtorchError("lut: --rotations must be >= 1 and --accuracy-points >= 0")
    leds = None
    if args.lights:
        from ..calib.leds import read_lights_csv

        lay = read_lights_csv(args.lights)
        leds = (lay.directions, lay.weights)
    t0 = time.perf_counter()
    table = M.build_table(args.model, leds=leds, grid=M.TableGrid(**GRIDS[args.grid]), n_rot=args.rotations,
                          accuracy_points=args.accuracy_points)
    written = []
    if args.out:
        written.append(str(M.save_table(table, args.out)))
    if args.cache:
        written.append(str(M.save_table(table, M.cache_path(args.model, table.layout))))
    print(json.dumps({"model": table.model, "emitter": table.emitter, "layout": table.layout,
                      "sigma_floor": table.sigma_floor, "version": table.version, "files": written,
                      "seconds": round(time.perf_counter() - t0, 1), "accuracy": table.accuracy}, indent=1))
    return 0
