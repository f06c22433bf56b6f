#!/usr/bin/env python3
"""Export roughtorch's composed estimator to ONNX.

    python onnx/export_estimator.py --patterns sh9 --method full --out estimator_sh9.onnx

``--patterns`` takes a named set of ``roughtorch.patterns.NAMED_SETS`` (sh9, gradient9, isotropic7 or its alias
iso7, limited7) or a comma-separated list of presets.
The graph has dynamic batch, height and width; inputs ``specular``, ``diffuse`` ``(B, P, C, H, W)`` and
``view`` ``(B, 3, H, W)`` float32; outputs as in ``roughtorch.export.OUTPUT_NAMES``.
"""
from __future__ import annotations

import argparse
import sys

from roughtorch import patterns as P
from roughtorch.export import export_estimator


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--patterns", default="sh9", help="named set or comma-separated presets (default sh9)")
    ap.add_argument("--method", default="auto", choices=["auto", "full", "isotropic", "limited"])
    ap.add_argument("--channels", type=int, default=3)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    names = P.parse_pattern_names(a.patterns)
    path = export_estimator(a.out, P.PatternSet.from_specs(names), a.method, channels=a.channels)
    print(f"wrote {path} ({len(names)} conditions, method {a.method})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
