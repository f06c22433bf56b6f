"""``roughtorch fit CAPTURE_DIR --out DIR``: fit a capture (format v1) and write the spec's maps.

Outputs (capture spec, "Output of roughtorch fit"): one float32 EXR per map, ``mask.exr``,
``report.json`` and ``previews/*.png``, written to a temporary folder and renamed when complete.
"""
from __future__ import annotations

import argparse
import sys

from ..estimator import METHODS
from ..io.exr import MAP_COMPRESSION, MAP_COMPRESSIONS
from ..io.responses import SERIES_METHODS

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``fit`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["cap", "--out", "maps", "--model", "ward"])
        >>> args.capture, args.out, args.method, args.model, args.refine
        ('cap', 'maps', 'auto', 'ward', False)
    """
    p = subparsers.add_parser(
        "fit",
        help="fit a capture folder and write reflectance maps",
        description="Fit a capture (capture.json format v1 + images) and write diffuse/specular albedo, normals, "
        "reflection vectors, roughness (sigma_u, sigma_v), tangents (full method), mask.exr, report.json and "
        "previews/*.png into --out.  Exit status: 0 success, 2 bad input, 1 internal error.",
    )
    p.add_argument("capture", metavar="CAPTURE_DIR", help="folder holding capture.json (or the capture.json file)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must be new or empty unless --overwrite)")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="auto (default: follows the capture's setup), full, isotropic or limited (paper eq. 9)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary line")
    p.add_argument("--overwrite", action="store_true", help="replace an output folder that already holds files")
    p.add_argument("--tile", type=int, default=256, metavar="PIXELS",
                   help="tile edge in pixels for bounded memory (default 256)")
    p.add_argument("--polarizer-fit", choices=SERIES_METHODS, default="lstsq", dest="series",
                   help="polarizer-angle series: lstsq sinusoid fit (default) or max_min (the paper's)")
    p.add_argument("--no-previews", action="store_true", help="do not write previews/*.png")
    p.add_argument("--compression", choices=MAP_COMPRESSIONS, default=MAP_COMPRESSION,
                   help="lossless EXR compression of the maps: auto (default: rle for a map with runs of equal "
                        "pixels, such as masked-out ones or the mask, none for the others), rle, none (fastest to write), "
                        "zip or zips (files ~10%% smaller, 5-10x the encoding time), piz (smaller still, slower) "
                        "or zstd (fast and small; OpenEXR 3.4+ readers only)")
    p.add_argument("--compile", action="store_true",
                   help="CPU: run the estimator's pixel blocks of 131072 pixels (the cone solve's of 32768) "
                        "through torch.compile (Estimator.compile_blocks: fused kernels, about half the CPU per "
                        "pixel). Setting it up costs ~7 s per process even with inductor's cache warm (10-40 s "
                        "cold), more than a 24 MP fit's whole eager estimate (~2.5 s), so a single fit does not "
                        "gain; tiles smaller than a block (the default --tile 256) run eagerly")
    p.add_argument("--estimate-noise", action="store_true",
                   help="estimate the camera noise model from repeated frames (images of one pattern, polarization "
                        "and exposure: the photon transfer curve) and, where capture.json gives none, write "
                        "uncertainty.exr with it; report.json gives the estimate")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="cores to use for decoding, the estimator and encoding (default: all this process may use)")
    p.add_argument("--model", choices=("ward", "beckmann", "ggx", "blinn_phong", "ashikhmin_shirley"),
                   help="also write brdf_<model>.exr (the model's parameters), surface_normal.exr, surface_tangent.exr "
                   "and mapping_mask.exr from view- and stage-aware look-up tables (roughtorch.mapping)")
    p.add_argument("--refine", action="store_true",
                   help="with --model: refine the mapped parameters, normal and tangent per pixel against the measured "
                   "specular responses (roughtorch.refine; off by default; no pixel ends worse on the data term)")
    p.add_argument("--refine-iterations", type=int, default=60, metavar="N",
                   help="optimiser iterations of --refine (default 60)")
    return p


def _add_model_maps(args: argparse.Namespace):
    """A :func:`roughtorch.pipeline.fit` postprocess for ``--model`` (:func:`roughtorch.pipeline.model_maps_postprocess`)."""
    from ..pipeline import model_maps_postprocess

    return model_maps_postprocess(args.model, device=args.device, refine=getattr(args, "refine", False),
                                  refine_iterations=getattr(args, "refine_iterations", 60))


def run(args: argparse.Namespace) -> int:
    """``roughtorch fit``: fit ``args.capture`` into ``args.out`` (with ``--model``/``--refine``: the model maps too).

    Examples:
        >>> import os, tempfile
        >>> from roughtorch.cli import build_parser
        >>> from roughtorch.sim import example_capture
        >>> out = os.path.join(tempfile.mkdtemp(), "maps")
        >>> args = build_parser().parse_args(["fit", str(example_capture().parent), "--out", out, "--no-previews"])
        >>> run(args)  # (warnings go to stderr)
        roughtorch fit: method full; 4 of 4 object pixels valid (100.0%); wrote 8 maps to .../maps
        0
    """
    from ..errors import RoughtorchError
    from ..pipeline import fit

    if getattr(args, "refine", False) and not getattr(args, "model", None):
        raise RoughtorchError("--refine: needs --model (it refines the model's parameters)")
    if getattr(args, "refine_iterations", 1) < 1:
        raise RoughtorchError(f"--refine-iterations: expected a positive integer, got {args.refine_iterations}")
    from ..pipeline import set_threads

    set_threads(getattr(args, "threads", None))
    post = _add_model_maps(args) if getattr(args, "model", None) else None
    res = fit(args.capture, args.out, method=args.method, device=args.device, quiet=args.quiet,
              overwrite=args.overwrite, tile=args.tile, series=args.series, previews=not args.no_previews,
              postprocess=post, compile=getattr(args, "compile", False),
              compression=getattr(args, "compression", MAP_COMPRESSION),
              estimate_noise=getattr(args, "estimate_noise", False))
    if not args.quiet:
        r = res.report
        print(f"roughtorch fit: method {res.method}; {r['valid_pixels']} of {r['object_pixels']} object pixels valid "
              f"({100 * r['valid_fraction']:.1f}%); wrote {len(res.channels)} maps to {args.out}", file=sys.stdout)
        for w in r["warnings"]:
            print(f"  warning: {w}", file=sys.stderr)
    return 0
