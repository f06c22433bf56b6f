"""``roughtorch simulate``: write a simulated capture (format v1) with ground truth."""
from __future__ import annotations

import argparse
import math
import time

from .._checks import validate_choice
from ..errors import RoughtorchError
from ..io.capture_types import SETUPS
from ..patterns import NAMED_SET_ALIASES, NAMED_SETS
from ..sim.capture_writer import IMAGE_FORMATS
from ._args import parse_floats

__all__ = ["add_parser", "run"]

_EPILOG = """\
examples:
  roughtorch simulate --scene sphere --brdf ward --alpha 0.1,0.3 --size 256 --out sim/sphere
  roughtorch simulate --setup led_sphere --geodesic 150 --olat --size 64 --out sim/olat
  roughtorch simulate --setup lcd_panel --coverage 60 --patterns limited7 --out sim/lcd
  roughtorch simulate --polarization angles:0,45,90,135 --noise 1000,20000,3,12 --out sim/noisy

Images are linear radiance (EXR float32, or 16-bit PNG = value*65535 clipped to 1) times the exposure;
ground_truth/ holds the spec's output maps computed from the exact simulated moments, the parameter maps
and ground_truth.json.  Polarization model: I(theta) = D/2 + S (cos^2(theta) + sin^2(theta)/extinction),
parallel = theta 0, cross = theta 90, none = D + S.
With --noise, capture.json carries the matching noise model ("noise": {"shot": 1/GAIN, "read": ...}, the
read term including the quantisation), so `roughtorch fit` writes uncertainty.exr for it.
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``simulate`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["--out", "cap", "--scene", "plane", "--alpha", "0.3,0.1"])
        >>> args.out, args.scene, args.brdf, args.alpha, args.patterns, args.polarization
        ('cap', 'plane', 'ward', '0.3,0.1', 'sh9', 'cross_parallel')
    """
    p = subparsers.add_parser(
        "simulate",
        help="simulate a light-stage capture (format v1) with ground truth",
        description="Simulate a capture of a sphere or plane under polarized gradient / SH illumination (or one "
        "LED at a time) with exact per-pixel reflectance moments, and write it in capture format v1 with the "
        "ground-truth maps beside it.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scene", choices=("sphere", "plane"), default="sphere", help="object (default sphere)")
    p.add_argument("--brdf", default="ward",
                   help="specular model: lambert, ward, beckmann, ggx, blinn_phong, ashikhmin_shirley (default ward)")
    p.add_argument("--alpha", default="0.2", metavar="AU[,AV]",
                   help="roughness alpha_u[,alpha_v] (default 0.2; isotropic when one value)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="other model parameter, e.g. f0=0.04 or exponent=100 (repeatable)")
    p.add_argument("--tangent-angle", type=float, default=0.0, metavar="DEG",
                   help="rotation of the tangent about the normal, degrees (default 0)")
    p.add_argument("--diffuse", default="0.5,0.5,0.5", metavar="R,G,B", help="diffuse albedo (default 0.5 grey)")
    p.add_argument("--specular", default="1,1,1", metavar="R,G,B", help="specular albedo (default 1)")
    p.add_argument("--size", type=int, default=256, help="image width and height in pixels (default 256)")
    p.add_argument("--view-angle", type=float, default=0.0, metavar="DEG",
                   help="camera direction from +z toward +x, degrees (default 0)")
    p.add_argument("--setup", choices=SETUPS,
                   default=None, help="emitter (default continuous, or led_sphere with --lights/--geodesic)")
    p.add_argument("--coverage", type=float, default=60.0, metavar="DEG",
                   help="cone half-angle for lcd_panel/reflective_dome, degrees (default 60)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lights", metavar="FILE", help="lights.csv (x,y,z,weight) for led_sphere")
    g.add_argument("--geodesic", type=int, metavar="N", help="generated layout of N LEDs (e.g. 150 ~ 18 deg)")
    p.add_argument("--led-size", type=float, default=0.0, metavar="DEG",
                   help="angular radius of each LED's disk, degrees (default 0: point LEDs)")
    p.add_argument("--patterns", default="sh9",
                   help=f"{', '.join(list(NAMED_SETS) + list(NAMED_SET_ALIASES))} or a comma list of presets, "
                   "e.g. const,x,y,z (default sh9)")
    p.add_argument("--polarization", default="cross_parallel",
                   help="cross_parallel, none, or angles:DEG,DEG,... (default cross_parallel)")
    p.add_argument("--extinction", type=float, default=None, help="polarizer extinction ratio (default ideal)")
    p.add_argument("--olat", action="store_true", help="one image per LED instead of patterns (LED setups)")
    p.add_argument("--exposure", type=float, default=1.0, help="relative exposure (default 1)")
    p.add_argument("--noise", default=None, metavar="GAIN,FULLWELL,READ,BITS",
                   help="sensor noise: electrons per unit, full well (e-), read noise (e-), ADC bits "
                   "(default: noiseless); capture.json then carries the matching \"noise\" block")
    p.add_argument("--seed", type=int, default=0, help="noise RNG seed (default 0)")
    p.add_argument("--format", choices=IMAGE_FORMATS, default="exr", help="image files (default exr)")
    p.add_argument("--quadrature", default=None, metavar="NR,NA",
                   help="radial,azimuthal nodes of the per-pixel rule (default 48,96)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    return p


def _material(args: argparse.Namespace):
    """The :class:`~roughtorch.sim.Material` of ``--brdf``, ``--alpha``, ``--param``, ``--diffuse``..."""
    from ..brdf import MODELS
    from ..sim import Material

    alpha = parse_floats(args.alpha, "--alpha", (1, 2))
    if any(a <= 0 for a in alpha):
        raise RoughtorchError(f"--alpha {args.alpha!r}: expected positive roughness")
    au, av = alpha[0], alpha[-1]
    params: dict[str, float] = {}
    validate_choice(args.brdf, sorted(MODELS), "--brdf")
    if "alpha_u" in MODELS[args.brdf].params:
        params.update(alpha_u=au, alpha_v=av)
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise RoughtorchError(f"--param {item!r}: expected NAME=NUMBER")
    known = set(MODELS[args.brdf].params) | set(MODELS[args.brdf].optional)
    unknown = sorted(set(params) - known)
    if unknown:
        raise RoughtorchError(f"--param: {args.brdf} has no parameter(s) {unknown}: expected {sorted(known)}")
    missing = sorted(set(MODELS[args.brdf].params) - set(params))
    if missing:
        raise RoughtorchError(f"--brdf {args.brdf}: missing parameter(s) {missing}: give --param NAME=VALUE")
    return Material(brdf=args.brdf, params=params,
                    diffuse_albedo=parse_floats(args.diffuse, "--diffuse", (3,)),
                    specular_albedo=parse_floats(args.specular, "--specular", (3,)),
                    tangent_angle=math.radians(args.tangent_angle))


def run(args: argparse.Namespace) -> int:
    """``roughtorch simulate``: simulate a capture as the options say and write it to ``args.out``.

    Examples:
        >>> import os, tempfile
        >>> from roughtorch.cli import build_parser
        >>> out = os.path.join(tempfile.mkdtemp(), "sim")
        >>> args = build_parser().parse_args(["simulate", "--out", out, "--size", "4", "--scene", "plane",
        ...                                   "--quadrature", "16,32"])
        >>> run(args)
        wrote .../sim/capture.json (18 images, 16 object pixels, ... s)
        0
    """
    from .. import patterns as P
    from ..calib.leds import geodesic_layout
    from ..io.capture import load_led_emitter
    from ..sim import (
        CameraNoise,
        QuadratureRule,
        plane_scene,
        simulate_capture,
        sphere_scene,
    )
    from ..sim.capture_writer import write_capture

    t0 = time.perf_counter()
    if args.size < 1 or args.size > 8192:
        raise RoughtorchError(f"--size {args.size}: expected 1..8192 pixels")
    material = _material(args)
    if not -89.0 <= args.view_angle <= 89.0:
        raise RoughtorchError(f"--view-angle {args.view_angle}: expected degrees in [-89, 89]")
    va = math.radians(args.view_angle)
    scene = (sphere_scene if args.scene == "sphere" else plane_scene)(args.size, view_angle=va)
    setup = args.setup or ("led_sphere" if (args.lights or args.geodesic) else "continuous")
    if setup == "led_sphere":
        if args.lights:
            emitter = load_led_emitter(args.lights)
        else:
            n = 150 if args.geodesic is None else args.geodesic
            if n < 4:
                raise RoughtorchError(f"--geodesic {n}: expected at least 4 LEDs")
            lay = geodesic_layout(int(n))
            emitter = P.LEDEmitter(lay.directions, lay.weights)
    else:
        if args.lights or args.geodesic:
            raise RoughtorchError(f"--lights/--geodesic: only for --setup led_sphere, got --setup {setup}")
        if setup == "continuous":
            emitter = P.ContinuousEmitter()
        else:
            if not 0 < args.coverage <= 180:
                raise RoughtorchError(f"--coverage {args.coverage}: expected degrees in (0, 180]")
            emitter = P.ConeEmitter(scene.camera.view, math.radians(args.coverage))
    pats = P.parse_pattern_names(args.patterns)
    noise = None
    if args.noise:
        g, fw, rn, bits = parse_floats(args.noise, "--noise", (4,))
        if bits != int(bits):
            raise RoughtorchError(f"--noise {args.noise!r}: BITS must be an integer")
        noise = CameraNoise(gain=g, full_well=fw, read_noise=rn, bits=int(bits), seed=args.seed)
    rule = QuadratureRule()
    if args.quadrature:
        nr, na = parse_floats(args.quadrature, "--quadrature", (2,))
        rule = QuadratureRule(int(nr), int(na))
    if args.led_size < 0 or args.led_size >= 45:
        raise RoughtorchError(f"--led-size {args.led_size}: expected degrees in [0, 45)")
    result = simulate_capture(scene, material, pats, args.polarization, emitter, setup, noise, args.exposure,
                              args.extinction, args.olat, math.radians(args.led_size), rule)
    path = write_capture(result, args.out, args.format,
                         rule_info={"quadrature": {"n_radial": rule.n_radial, "n_azimuth": rule.n_azimuth}})
    print(f"wrote {path} ({len(result.entries)} images, {int(scene.mask.sum())} object pixels, "
          f"{time.perf_counter() - t0:.1f} s)")
    return 0
