"""``roughtorch export CAPTURE --out DIR``: the capture's whole pipeline as one ONNX graph.

Writes ``DIR/pipeline.onnx`` (decoded image planes of a tile -> maps; :mod:`roughtorch.export_pipeline`),
``DIR/camera.onnx`` (pixel coordinates -> view vectors) and ``DIR/pipeline.json`` (inputs, outputs,
channels, pattern set, method, tile and halo, opset, versions).  Run it without torch with
``python onnx/run_capture.py CAPTURE --graph DIR --out MAPS``.  A capture that cannot be exported (OLAT)
is refused with a one-line reason, exit status 2.
"""
from __future__ import annotations

import argparse
import sys

__all__ = ["add_parser", "run"]

MODELS = ("ward", "beckmann", "ggx", "blinn_phong", "ashikhmin_shirley")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``export`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["cap", "--out", "onnx"])
        >>> args.out, args.method, args.model, args.tile
        ('onnx', 'auto', None, 256)
    """
    p = subparsers.add_parser(
        "export",
        help="export a capture's whole pipeline (decode, HDR, separation, estimator, mapping) to ONNX",
        description="Export the pipeline of a capture's configuration (patterns, setup, polarization, exposures, "
        "dark frames, RAW layout) as DIR/pipeline.onnx + DIR/camera.onnx + DIR/pipeline.json, for "
        "onnx/run_capture.py (onnxruntime, no torch).  Exit status: 0 success, 2 bad input or a capture that "
        "cannot be exported, 1 internal error.",
    )
    p.add_argument("capture", metavar="CAPTURE_DIR", help="folder holding capture.json (or the capture.json file)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must be new or empty unless --overwrite)")
    p.add_argument("--method", choices=("auto", "full", "isotropic", "limited"), default="auto",
                   help="estimator method, as for roughtorch fit (default auto)")
    p.add_argument("--model", choices=MODELS, help="also map to the BRDF model's parameters, surface normal and tangent")
    p.add_argument("--polarizer-fit", choices=("lstsq", "max_min"), default="lstsq", dest="series",
                   help="polarizer-angle series separation (default lstsq)")
    p.add_argument("--tile", type=int, default=256, metavar="PIXELS", help="tile edge the runner uses (even; default 256)")
    p.add_argument("--overwrite", action="store_true", help="replace an output folder that already holds files")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    return p


def run(args: argparse.Namespace) -> int:
    from ..errors import RoughtorchError
    from ..io.capture import load_capture
    from ..io.outputs import check_output_dir

    try:
        import onnxscript  # noqa: F401

        import onnx  # noqa: F401
    except ImportError as e:
        raise RoughtorchError(f"export needs the onnx and onnxscript packages ({e.name} is missing): "
                              "pip install onnx onnxscript") from None
    from ..export_pipeline import export_pipeline

    check_output_dir(args.out, args.overwrite)
    cap = load_capture(args.capture)
    spec = export_pipeline(cap, args.out, method=args.method, series=args.series, model=args.model, tile=args.tile)
    if not args.quiet:
        print(f"roughtorch export: method {spec['config']['method']}; {len(spec['config']['exposures'])} image planes "
              f"({spec['config']['kind']}); wrote {args.out}/pipeline.onnx, camera.onnx, pipeline.json", file=sys.stdout)
    return 0
