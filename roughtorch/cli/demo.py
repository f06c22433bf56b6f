"""``roughtorch demo [--out DIR]``: simulate a built-in object, fit it, compare with the ground truth.

The object is a sphere (orthographic camera, view +z) with spatially varying materials (Ward BRDF):
the left half isotropic (``alpha = 0.12``), the right half anisotropic (``alpha_u = 0.24``,
``alpha_v = 0.09``), a colour gradient in the diffuse albedo.  It is captured twice with the 9 SH conditions
as cross/parallel pairs (:mod:`roughtorch.sim`): under an LED sphere (``--leds`` LEDs on a Fibonacci
spiral, ``led_sphere`` setup), under an ideal continuous emitter (``continuous``) and, unless
``--no-noise``, under the LED sphere again with sensor noise (shot, read, 16-bit quantisation).  Without
noise the fit is exact up to float32 (the simulator's ground truth comes from the same exact moments).  Each capture is
written in capture format v1 with its ground truth, fitted with the same code path as ``roughtorch fit``,
and a table of errors against the ground truth is printed.

Layout of ``--out``::

    <run>/capture/        the simulated capture (capture.json, img/, mask.png, ground_truth/)
    <run>/maps/             the fit: the spec's EXR maps, mask.exr, report.json, previews/*.png
    errors.json             the printed table

Everything is written into a temporary folder and renamed to ``--out`` when complete
(:func:`roughtorch.io.atomic.atomic_directory`); the reports name the final paths under ``--out``, not the
temporary folder.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "run", "demo"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``demo`` subcommand's arguments.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["--size", "64"])
        >>> args.out, args.size, args.leds, args.no_noise
        ('roughtorch_demo', 64, 1200, False)
    """
    p = subparsers.add_parser(
        "demo",
        help="simulate a built-in object, fit it and print errors against the ground truth",
        description="Simulate a sphere with isotropic and anisotropic materials under an LED sphere and a "
        "continuous emitter (9 SH conditions, cross/parallel), fit both captures, write the maps and previews "
        "into --out and print a table of errors against the ground truth.",
    )
    p.add_argument("--out", default="roughtorch_demo", metavar="DIR",
                   help="output folder (default ./roughtorch_demo; must be new or empty unless --overwrite)")
    p.add_argument("--size", type=int, default=64, metavar="PIXELS", help="image size (default 64)")
    p.add_argument("--leds", type=int, default=1200, help="LEDs of the simulated LED sphere (default 1200)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--overwrite", action="store_true", help="replace an output folder that already holds files")
    p.add_argument("--no-noise", action="store_true",
                   help="skip the third capture (LED sphere with shot, read and 16-bit quantisation noise)")
    p.add_argument("--quiet", action="store_true", help="print only the error table")
    return p


def _material(size: int):
    import torch

    from ..sim import Material

    x = torch.linspace(-1, 1, size, dtype=torch.float64)[None, :].expand(size, size)
    y = torch.linspace(1, -1, size, dtype=torch.float64)[:, None].expand(size, size)
    aniso = x > 0
    alpha_u = torch.where(aniso, torch.full_like(x, 0.24), torch.full_like(x, 0.12))
    alpha_v = torch.where(aniso, torch.full_like(x, 0.09), torch.full_like(x, 0.12))
    diffuse = torch.stack([0.45 + 0.2 * y, 0.35 + 0.0 * y, 0.3 - 0.15 * y])[None]
    return Material(brdf="ward", params={"alpha_u": alpha_u, "alpha_v": alpha_v}, diffuse_albedo=diffuse,
                    specular_albedo=(0.25, 0.25, 0.25)), aniso.numpy()


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between ``(3, H, W)`` vector maps."""
    import torch

    from ..calib.angles import angle_between

    ta, tb = (torch.from_numpy(np.asarray(x, dtype=np.float64)) for x in (a, b))
    return np.degrees(angle_between(ta, tb, dim=0).numpy())


def _errors(maps: dict, gt: dict, obj: np.ndarray, aniso: np.ndarray, view: np.ndarray) -> dict:
    valid = (maps["mask"][0] > 0.5) & obj & (gt["mask"][0] > 0.5)
    rel = np.abs(maps["roughness"] - gt["roughness"]) / np.maximum(gt["roughness"], 1e-12)
    sn = _angle(maps["specular_normal"], gt["specular_normal"])
    dn = _angle(maps["diffuse_normal"], gt["diffuse_normal"])
    t = _angle(maps["tangent"], gt["tangent"])
    t = np.minimum(t, 180 - t)
    n = gt["specular_normal"]
    near = valid & aniso & ((n * view).sum(0) >= math.cos(math.radians(15)))
    med = lambda x, m: float(np.median(x[m])) if m.any() else float("nan")  # noqa: E731
    p99 = lambda x, m: float(np.percentile(x[m], 99)) if m.any() else float("nan")  # noqa: E731
    return {
        "valid_%": 100.0 * valid.sum() / max(1, obj.sum()),
        "sigma_u_med_%": 100 * med(rel[0], valid), "sigma_v_med_%": 100 * med(rel[1], valid),
        "sigma_u_p99_%": 100 * p99(rel[0], valid),
        "spec_normal_med_deg": med(sn, valid), "spec_normal_p99_deg": p99(sn, valid),
        "diff_normal_med_deg": med(dn, valid),
        "tangent_med_deg": med(t, near),
    }


def demo(out: str | Path, *, size: int = 64, leds: int = 1200, device: str = "cpu", overwrite: bool = False,
         quiet: bool = False, noise: bool = True) -> dict:
    """Run the demo (module docstring); returns ``{setup: errors}``."""
    import torch

    from ..calib.leds import fibonacci_directions
    from ..errors import RoughtorchError
    from ..io.atomic import atomic_directory
    from ..io.outputs import check_output_dir
    from ..patterns import SH_9, ContinuousEmitter, LEDEmitter
    from ..pipeline import fit
    from ..sim import CameraNoise, simulate_capture, sphere_scene
    from ..sim.capture_writer import write_capture

    if size < 8 or size > 1024:
        raise RoughtorchError(f"--size: expected 8..1024 pixels, got {size}")
    if leds < 50:
        raise RoughtorchError(f"--leds: expected at least 50 LEDs, got {leds}")
    out = check_output_dir(out, overwrite)
    scene = sphere_scene(size, min_cos_view=0.2)
    material, aniso = _material(size)
    led = LEDEmitter(fibonacci_directions(leds), torch.full((leds,), 4 * math.pi / leds, dtype=torch.float64))
    runs = {"led_sphere": ("led_sphere", led, None), "continuous": ("continuous", ContinuousEmitter(), None)}
    if noise:  # 1e6 e- per unit (e.g. many averaged frames), 2 units full scale, 16-bit ADC
        runs["led_sphere+noise"] = ("led_sphere", led, CameraNoise(gain=1e6, full_well=2e6, read_noise=5.0,
                                                                 bits=16, seed=1))
    results = {}
    with atomic_directory(out, overwrite=overwrite) as state:
        tmp = state.tmp
        final = str(out.absolute())
        for name, (setup, em, nz) in runs.items():
            t0 = time.perf_counter()
            sim = simulate_capture(scene, material, SH_9, "cross_parallel", em, setup=setup, noise=nz)
            write_capture(sim, tmp / name / "capture")
            t1 = time.perf_counter()
            res = fit(tmp / name / "capture", tmp / name / "maps", device=device, quiet=True,
                      postprocess=lambda r: r.report.update(_relocated(r.report, tmp, final)))
            t2 = time.perf_counter()
            gt = {k: v[0].numpy() for k, v in sim.ground_truth().items()}
            obj = scene.mask[0, 0].numpy()
            err = _errors(res.maps, gt, obj, aniso, scene.view[0].numpy())
            err["simulate_s"], err["fit_s"] = t1 - t0, t2 - t1
            results[name] = err
            if not quiet:
                print(f"{name}: simulated in {t1 - t0:.1f} s, fitted ({res.method}) in {t2 - t1:.1f} s", file=sys.stderr)
        (tmp / "errors.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def _relocated(obj, tmp: Path, final: str):
    """``obj`` (JSON-like) with every path string under the temporary folder ``tmp`` moved to ``final``."""
    if isinstance(obj, str):
        for t in {str(tmp), str(tmp.resolve())}:
            obj = obj.replace(t, final)
        return obj
    if isinstance(obj, dict):
        return {k: _relocated(v, tmp, final) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_relocated(v, tmp, final) for v in obj]
    return obj


def _table(results: dict) -> str:
    cols = [("valid_%", "valid %", ".1f"), ("sigma_u_med_%", "sigma_u err % (med)", ".2g"),
            ("sigma_v_med_%", "sigma_v err % (med)", ".2g"), ("sigma_u_p99_%", "sigma_u err % (p99)", ".2g"),
            ("spec_normal_med_deg", "spec normal deg (med)", ".2g"),
            ("spec_normal_p99_deg", "spec normal deg (p99)", ".2g"),
            ("diff_normal_med_deg", "diff normal deg (med)", ".2g"), ("tangent_med_deg", "tangent deg (med)", ".2g")]
    head = ["setup"] + [c[1] for c in cols]
    rows = [[k] + [format(v[c[0]], c[2]) for c in cols] for k, v in results.items()]
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "  ".join(s.rjust(w) if i else s.ljust(w) for i, (s, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows])


def run(args: argparse.Namespace) -> int:
    results = demo(args.out, size=args.size, leds=args.leds, device=args.device, overwrite=args.overwrite,
                   quiet=args.quiet, noise=not args.no_noise)
    print("errors against the ground truth (object pixels the fit keeps; tangent: anisotropic half, view within "
          "15 deg of the normal)")
    print(_table(results))
    if not args.quiet:
        print(f"maps, previews and reports in {args.out}/<run>/maps; simulated captures in {args.out}/<run>/capture")
    return 0
