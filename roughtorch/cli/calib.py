"""``roughtorch calib camera|leds|lcd|patterns|layout``: geometric calibration of a light stage (paper §5.1).

* ``camera (--opencv FILE [--view N] | --colmap SPARSE_DIR --image NAME) --capture DIR``: import a camera
  into ``DIR/capture.json``'s ``camera`` block (pinhole; atomic rewrite) from an OpenCV calibration
  (FileStorage YAML/XML/JSON) or a COLMAP model (text or binary); the pose comes from the file (OpenCV
  extrinsics of view N, R/T nodes; the COLMAP image), optionally mapped by ``--stage-from-world M``
  (``x_stage = M [x_world; 1]``), else the capture's R, t are kept.  The size must match the capture's images.
* ``leds PHOTOS... --capture DIR (--ball-photo F | --ball U,V,R) --out lights.csv``: LED directions from
  one-light-at-a-time mirror-ball photos (in LED order), weights = spherical-Voronoi solid angle (times
  white-reference intensity with ``--white``), and a report (per-LED residuals, missing and grazing LEDs,
  spacing, resolvable roughness).
* ``lcd PHOTOS... --sequence seq.json --capture DIR (--ball-photo F | --ball U,V,R) --out map.npz``: decode
  structured light on the ball into a per-emitter-pixel direction map (and write ``coverage_deg`` into the
  capture with ``--update-capture``).
* ``patterns``: ``--structured-light W H --out DIR`` writes the emitter images of the Gray code + phase
  sequence (16-bit PNG display values) and ``seq.json``; ``--lights lights.csv --out table.csv|json`` writes
  the LED drive table of the conditions, with the quadrature error and the reference-lobe analysis;
  ``--direction-map map.npz --out DIR`` writes the emitter images of the conditions for an LCD / dome.
* ``layout --count N | --spacing-deg S --out lights.csv``: a geodesic layout with solid-angle weights.

Angles on the command line are in degrees.  Every output is written to a temporary name and renamed.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import torch

from ..errors import CalibrationError, CaptureError
from ..io.atomic import atomic_write
from ..patterns import NAMED_SET_ALIASES, NAMED_SETS
from ._args import parse_floats

__all__ = ["add_parser", "run"]



def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``calib`` subcommand and its ``camera``, ``leds``, ``lcd``, ``patterns`` and ``layout`` parts.

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["layout", "--count", "150", "--out", "lights.csv"])
        >>> args.calib_command, args.count, args.method, args.out
        ('layout', 150, 'fibonacci', 'lights.csv')
    """
    p = subparsers.add_parser("calib", help="calibrate cameras, LEDs, LCD/dome emitters; pattern tables",
                              description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="calib_command", metavar="WHAT")
    sub.required = True

    _add_camera_parser(sub)
    _add_leds_parser(sub)
    _add_emitter_parsers(sub)
    return p


def _add_camera_parser(sub) -> None:
    c = sub.add_parser("camera", help="import a camera (OpenCV calibration or COLMAP model) into capture.json")
    cs = c.add_mutually_exclusive_group(required=True)
    cs.add_argument("--opencv", metavar="FILE", help="OpenCV FileStorage calibration (YAML, XML or JSON)")
    cs.add_argument("--colmap", metavar="SPARSE_DIR", help="COLMAP sparse model folder (cameras/images .bin or .txt)")
    c.add_argument("--image", metavar="NAME", help="--colmap: the image whose camera and pose are imported")
    c.add_argument("--view", type=int, metavar="N", help="--opencv: take the pose of view N (0-based) of "
                   "extrinsic_parameters (the calibration board of that view becomes the world frame)")
    c.add_argument("--stage-from-world", metavar="M", help="4x4 similarity x_stage = M [x_world; 1] applied to the "
                   "imported pose: 16 numbers, row-major, comma/space separated, or a file holding them")
    c.add_argument("--keep-pose", action="store_true", help="keep the capture's R, t even if the file has a pose")
    c.add_argument("--capture", required=True, metavar="DIR", help="capture folder (or its capture.json)")
    c.add_argument("--width", type=int, help="image width, if neither the file nor the images give it")
    c.add_argument("--height", type=int, help="image height, if neither the file nor the images give it")


def _ball_args(q) -> None:
    q.add_argument("--capture", metavar="DIR", help="capture folder whose camera block is used")
    q.add_argument("--camera", metavar="JSON", help="a JSON file holding a camera block (instead of --capture)")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--ball-photo", metavar="FILE", help="photo in which the ball stands out from the background "
                   "(default: look for it in the mean of the photos)")
    g.add_argument("--ball", metavar="U,V,R", help="ball image centre and radius in pixels")
    q.add_argument("--ball-radius", type=float, help="pinhole: ball radius in stage units (default 1)")
    q.add_argument("--dark", metavar="FILE", help="dark frame subtracted from every photo")


def _add_leds_parser(sub) -> None:
    l = sub.add_parser("leds", help="LED directions from mirror-ball photos -> lights.csv")
    l.add_argument("photos", nargs="*", metavar="PHOTO", help="one photo per LED, in LED order")
    _ball_args(l)
    l.add_argument("--out", required=True, metavar="CSV", help="lights.csv to write")
    l.add_argument("--report", metavar="JSON", help="write the full report as JSON")
    l.add_argument("--layout", metavar="CSV", help="approximate layout (lights.csv): residuals, fallback rows, "
                   "and labels for --all-lit")
    l.add_argument("--all-lit", metavar="FILE", help="one photo with every LED lit (needs --layout)")
    l.add_argument("--allow-missing", action="store_true", help="write missing LEDs from --layout instead of failing")
    l.add_argument("--saturation", type=float, help="clipping level of the photos (default: detected)")
    l.add_argument("--second", nargs="+", metavar="PHOTO", help="photos of the ball at a second position (parallax)")
    l.add_argument("--second-ball-photo", metavar="FILE", help="ball photo at the second position")
    l.add_argument("--second-ball", metavar="U,V,R", help="ball circle at the second position")
    l.add_argument("--white", nargs="+", metavar="PHOTO", help="photos of a flat white reference, one per LED")
    l.add_argument("--white-region", metavar="U0,V0,U1,V1", help="pixel box of the white reference")
    l.add_argument("--white-normal", metavar="X,Y,Z", help="normal of the white reference (default: the view axis)")
    l.add_argument("--weights", choices=("voronoi", "uniform"), default="voronoi", help="solid-angle model")


def _add_emitter_parsers(sub) -> None:
    d = sub.add_parser("lcd", help="LCD / dome direction map from structured light on the mirror ball")
    d.add_argument("photos", nargs="+", metavar="PHOTO", help="photos in the order of the sequence's names")
    _ball_args(d)
    d.add_argument("--sequence", required=True, metavar="JSON", help="seq.json written by 'calib patterns'")
    d.add_argument("--out", required=True, metavar="NPZ", help="direction map to write")
    d.add_argument("--geometry", choices=("plane", "sphere", "infinite"), default="plane")
    d.add_argument("--distance", type=float, help="dome radius (geometry sphere), stage units")
    d.add_argument("--update-capture", action="store_true", help="write coverage_deg into capture.json")

    t = sub.add_parser("patterns", help="structured-light images, LED drive tables, emitter images")
    g = t.add_mutually_exclusive_group(required=True)
    g.add_argument("--structured-light", nargs=2, type=int, metavar=("W", "H"), help="emitter size in pixels")
    g.add_argument("--lights", metavar="CSV", help="lights.csv of an LED stage")
    g.add_argument("--direction-map", metavar="NPZ", help="direction map of an LCD / dome")
    t.add_argument("--out", required=True, help="output folder, or the table file (.csv/.json) for --lights")
    t.add_argument("--conditions", default="sh9", help=f"{', '.join(list(NAMED_SETS) + list(NAMED_SET_ALIASES))}, "
                   "or a comma list of presets (default sh9)")
    t.add_argument("--period", type=float, default=32.0, help="structured light: period in emitter pixels")
    t.add_argument("--steps", type=int, default=4, help="structured light: phase steps")
    t.add_argument("--gamma", type=float, default=2.2, help="emitter response exponent")
    t.add_argument("--black", type=float, default=0.0, help="emitter black level (fraction of white)")
    t.add_argument("--no-dark-frame", action="store_true", help="emitter images: captures have no dark frame")
    t.add_argument("--solid-angles", choices=("voronoi", "none"), default="voronoi",
                   help="LED tables: compensate the solid angle in the drive (default voronoi)")
    t.add_argument("--report", metavar="JSON", help="LED tables: write the quadrature analysis as JSON")

    y = sub.add_parser("layout", help="geodesic LED layout with solid-angle weights -> lights.csv")
    gy = y.add_mutually_exclusive_group(required=True)
    gy.add_argument("--count", type=int, help="number of LEDs (icosphere: subdivision frequency)")
    gy.add_argument("--spacing-deg", type=float, help="target spacing in degrees")
    y.add_argument("--method", choices=("fibonacci", "icosphere"), default="fibonacci")
    y.add_argument("--out", required=True, metavar="CSV")


# ------------------------------------------------------------------------------------------------- helpers
def _capture_json(path: str) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "capture.json"
    if not p.is_file():
        raise CaptureError("capture.json not found", file=str(p))
    return p


def _read_json(p: Path) -> dict:
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise CaptureError(f"cannot read: {err.strerror or err}", file=str(p)) from None
    except json.JSONDecodeError as err:
        raise CaptureError(f"invalid JSON at line {err.lineno}: {err.msg}", file=str(p)) from None
    if not isinstance(data, dict):
        raise CaptureError("expected a JSON object", file=str(p))
    return data


def _write_json_atomic(p: Path, data: dict) -> None:
    atomic_write(p, json.dumps(data, indent=2) + "\n")


def _camera(args):
    from ..calib.camera import camera_from_dict

    if args.camera:
        p = Path(args.camera)
        d = _read_json(p)
        return camera_from_dict(d.get("camera", d), file=str(p))
    if args.capture:
        p = _capture_json(args.capture)
        d = _read_json(p)
        if "camera" not in d:
            raise CaptureError("missing required field", file=str(p), field="camera")
        return camera_from_dict(d["camera"], file=str(p))
    raise CalibrationError("give the camera with --capture DIR or --camera JSON")


def _image(path: str):
    from ..calib.mirror_ball import to_gray
    from ..io.images import read_image

    return to_gray(torch.from_numpy(read_image(path).data), path)


def _ball(args, cam, photo_flag: str = "ball_photo", circle_flag: str = "ball", photos=None):
    from ..calib.mirror_ball import MirrorBall, find_ball

    photo, circle = getattr(args, photo_flag, None), getattr(args, circle_flag, None)
    if photo:
        return find_ball(_image(photo), cam, ball_radius=args.ball_radius, name=photo)
    if circle:
        u, v, r = parse_floats(circle, "--" + circle_flag.replace("_", "-"), 3, CalibrationError)
        return MirrorBall.from_image_circle(cam, (u, v), r, ball_radius=args.ball_radius)
    flags = f"--{photo_flag.replace('_', '-')} or --{circle_flag.replace('_', '-')}"
    if not photos:
        raise CalibrationError(f"give the ball with {flags}")
    sizes = {tuple(p.shape) for p in photos}
    if len(sizes) > 1:
        raise CalibrationError(f"photos have inconsistent sizes {sorted(sizes)}")
    try:
        return find_ball(torch.stack(photos).mean(0), cam, ball_radius=args.ball_radius, name="mean of the photos")
    except CalibrationError as err:
        raise CalibrationError(f"{err}; give the ball with {flags}") from None


def _conditions(text: str):
    from ..patterns import PatternSet, parse_pattern_names

    return PatternSet.from_specs(parse_pattern_names(text))


# ---------------------------------------------------------------------------------------------- subcommands
def _matrix4(text: str) -> list[list[float]]:
    """``--stage-from-world``: 16 numbers (row-major, commas/blanks), or a file of them (text or JSON)."""
    src = text
    if os.path.isfile(text):  # False (no OSError) for a matrix too long to be a file name
        try:
            src = Path(text).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise CalibrationError(f"--stage-from-world: cannot read {text}: {err}") from None
        try:
            obj = json.loads(src)
            src = " ".join(str(v) for v in torch.as_tensor(obj, dtype=torch.float64).reshape(-1).tolist())
        except (ValueError, TypeError, RuntimeError):
            pass
    parts = [x for x in src.replace(",", " ").replace("[", " ").replace("]", " ").replace(";", " ").split() if x]
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        vals = []
    if len(vals) != 16 or not all(math.isfinite(v) for v in vals):
        raise CalibrationError(f"--stage-from-world: expected 16 numbers (a 4x4 matrix, row-major), got {text!r}")
    return [vals[4 * r:4 * r + 4] for r in range(4)]


def _capture_image_size(p: Path, data: dict):
    """``(width, height, file)`` of the capture's first image file that exists, else None; and a note."""
    from ..errors import RoughtorchError
    from ..io.images import read_image

    images = data.get("images")
    for k, entry in enumerate(images if isinstance(images, list) else []):
        f = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(f, str):
            continue
        path = p.parent / f
        if not path.is_file():
            continue
        try:
            im = read_image(path, field=f"images[{k}].file")
        except RoughtorchError as err:
            return None, f"could not check the size against the images ({' '.join(str(err).split())})"
        return (im.width, im.height, str(path)), None
    return None, None


def _camera_size(args, cal: dict, src: str, p: Path, data: dict, old: dict):
    """``(width, height, note)`` of the imported camera: the file's size, else ``--width/--height``, checked
    against the capture's images (which win), else the capture's old camera block."""
    for name, a, b in (("width", args.width, cal["width"]), ("height", args.height, cal["height"])):
        if a is not None and b is not None and a != b:
            raise CalibrationError(f"--{name} {a} disagrees with {src}'s image {name} {b}")
    w = cal["width"] if cal["width"] is not None else args.width
    h = cal["height"] if cal["height"] is not None else args.height
    img, note = _capture_image_size(p, data)
    if img is not None:
        iw, ih, f = img
        if (w is not None and w != iw) or (h is not None and h != ih):
            said = f"{w if w is not None else '?'}x{h if h is not None else '?'}"
            given = "--width/--height" if cal["width"] is None and cal["height"] is None else src
            raise CalibrationError(f"{given}: the camera is for {said} images but the capture's images are "
                                   f"{iw}x{ih} ({f}); calibrate at the capture's resolution")
        w, h = iw, ih
    if w is None:
        w = old.get("width")
    if h is None:
        h = old.get("height")
    if w is None or h is None:
        raise CalibrationError(f"{src}: no image size in the file or the capture; pass --width and --height")
    return w, h, note


def _run_camera(args) -> int:
    from ..calib.camera import PinholeCamera
    from ..calib.opencv_calibration import read_opencv_calibration
    from ..calib.poses import pose_in_stage

    if args.colmap is not None:
        from ..calib.colmap import colmap_camera

        if args.image is None:
            raise CalibrationError("--colmap needs --image NAME (the image whose camera and pose are imported)")
        if args.view is not None:
            raise CalibrationError("--view picks a view of an --opencv file; with --colmap pick the image with --image")
        src = args.colmap
        cal = colmap_camera(src, args.image)
    else:
        if args.image is not None:
            raise CalibrationError("--image picks an image of a --colmap model; with --opencv pick a view with --view")
        src = args.opencv
        cal = read_opencv_calibration(src, view=args.view)
    if args.keep_pose and (args.stage_from_world or args.view is not None):
        raise CalibrationError("--keep-pose keeps the capture's pose: it cannot be combined with --view or "
                               "--stage-from-world")
    M = _matrix4(args.stage_from_world) if args.stage_from_world else None
    p = _capture_json(args.capture)
    data = _read_json(p)
    old = data.get("camera") if isinstance(data.get("camera"), dict) else {}
    w, h, note = _camera_size(args, cal, src, p, data, old)
    block = {"model": "pinhole", "width": int(w), "height": int(h), "K": cal["K"]}
    if cal["distortion"] is not None:
        block["distortion"] = cal["distortion"]
    if cal["R"] is not None and not args.keep_pose:
        R, t = cal["R"], cal["t"]
        if M is not None:
            Rs, ts = pose_in_stage(R, t, M)
            R, t = Rs.tolist(), ts.tolist()
        block["R"], block["t"] = R, t
        pose = f"pose from {cal['pose']}" + (" mapped by --stage-from-world" if M is not None else "")
    else:
        if M is not None:
            raise CalibrationError(f"--stage-from-world maps the file's pose, but {src} gives none"
                                   + (f" without --view (it has {cal['views']} views)" if cal.get("views") else ""))
        pose = "no pose"
        if old.get("model") == "pinhole" and ("R" in old or "t" in old):
            for k in ("R", "t"):
                if k in old:
                    block[k] = old[k]
            pose = "kept R, t"
        if cal.get("views") and not args.keep_pose:
            pose += f"; {src} has {cal['views']} views: pass --view N to take the pose of one"
    PinholeCamera(block["width"], block["height"], block["K"], distortion=block.get("distortion"),
                  R=block.get("R"), t=block.get("t"))  # validates (CaptureError naming camera.*)
    cx, cy = block["K"][0][2], block["K"][1][2]
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        extra = f"principal point ({cx:.6g}, {cy:.6g}) lies outside the {w}x{h} image: was the camera calibrated " \
                f"at another resolution?"
        note = f"{note}; {extra}" if note else extra
    data["camera"] = block
    _write_json_atomic(p, data)
    what = f"COLMAP {cal['model']} camera {cal['camera_id']}" if "model" in cal else "OpenCV calibration"
    print(f"{p}: camera set to pinhole {w}x{h} from {what} ({src}), fx={block['K'][0][0]:.6g}, "
          f"fy={block['K'][1][1]:.6g}, {len(block.get('distortion', []))} distortion coefficients; {pose}")
    if note:
        print(f"note: {note}")
    return 0


def _run_leds(args) -> int:
    from ..calib.leds import calibrate_leds, read_lights_csv, write_lights_csv

    cam = _camera(args)
    layout = read_lights_csv(args.layout) if args.layout else None
    photos = all_lit = None
    if args.all_lit:
        if layout is None:
            raise CalibrationError("--all-lit needs --layout (the approximate layout labels the highlights)")
        all_lit = _image(args.all_lit)
        ball = _ball(args, cam, photos=[all_lit])
    else:
        if not args.photos:
            raise CalibrationError("no LED photos given (or use --all-lit with --layout)")
        photos = [_image(f) for f in args.photos]
        ball = _ball(args, cam, photos=photos)
    ball2 = photos2 = None
    if args.second:
        photos2 = [_image(f) for f in args.second]
        ball2 = _ball(args, cam, "second_ball_photo", "second_ball", photos=photos2)
    region = [int(round(x)) for x in parse_floats(args.white_region, "--white-region", 4, CalibrationError)] \
        if args.white_region else None
    normal = parse_floats(args.white_normal, "--white-normal", 3, CalibrationError) if args.white_normal else None
    res = calibrate_leds(ball, photos, names=args.photos, all_lit=all_lit, all_lit_name=args.all_lit or "",
                         layout=layout, saturation=args.saturation, allow_missing=args.allow_missing,
                         dark=_image(args.dark) if args.dark else None, second_ball=ball2, second_photos=photos2,
                         second_names=args.second, white_photos=[_image(f) for f in args.white or []],
                         white_region=region, white_normal=normal, weights=args.weights)
    write_lights_csv(args.out, res.directions, res.weights)
    report = res.report
    if args.report:
        _write_json_atomic(Path(args.report), report)
    nn = report.get("nearest_neighbour_deg", {})
    print(f"{args.out}: {res.directions.shape[0]} LEDs ({len(report['missing'])} missing, {len(report['rim'])} "
          f"grazing beyond {res.calibration.rim_fraction:g} of the ball radius)")
    print(f"ball: centre ({ball.center_px[0]:.2f}, {ball.center_px[1]:.2f}) px, radius {ball.radius_px:.2f} px, "
          f"edge residual {ball.residual_px:.3f} px")
    if nn:
        print(f"spacing: median {nn['median']:.2f} deg (min {nn['min']:.2f}); roughness below "
              f"{report['resolvable_roughness']:.3f} is not resolved (paper 5.3)")
    if "residual_deg" in report:
        print(f"residual to --layout: median {report['residual_deg']['median']:.3f} deg, "
              f"max {report['residual_deg']['max']:.3f} deg (grazing LEDs excluded)")
    for n in report["notes"]:
        print(f"note: {n}")
    return 0


def _run_lcd(args) -> int:
    from ..calib.structured_light import (
        StructuredLightSequence,
        decode,
        direction_map,
        save_direction_map,
    )

    cam = _camera(args)
    seq = StructuredLightSequence.from_dict(_read_json(Path(args.sequence)))
    photos = [_image(f) for f in args.photos]
    ball = _ball(args, cam, photos=photos[:1])  # default: the ball in the all-white frame
    dark = _image(args.dark) if args.dark else None
    q, valid, stats = decode(photos, seq, ball, dark=dark, names=args.photos)
    dm = direction_map(ball, q, valid, (seq.width, seq.height), geometry=args.geometry, distance=args.distance,
                       stats=stats)
    save_direction_map(args.out, dm)
    print(f"{args.out}: {int(dm.valid.sum())} of {seq.width * seq.height} emitter pixels have a direction "
          f"({stats['valid_pixels']} ball pixels decoded); coverage {dm.coverage_sr:.4f} sr, "
          f"cone half-angle {dm.coverage_deg:.2f} deg about the view axis")
    if "plane_residual_deg" in dm.meta:
        r = dm.meta["plane_residual_deg"]
        print(f"plane fit residual: median {r['median']:.4f} deg, max {r['max']:.4f} deg")
    if args.update_capture:
        if not args.capture:
            raise CalibrationError("--update-capture needs --capture DIR")
        p = _capture_json(args.capture)
        data = _read_json(p)
        data["coverage_deg"] = round(dm.coverage_deg, 4)
        _write_json_atomic(p, data)
        print(f"{p}: coverage_deg = {data['coverage_deg']}")
    return 0


def _run_patterns(args) -> int:
    from ..io.png import write_png16

    out = Path(args.out)
    if args.structured_light:
        from ..calib.structured_light import display_values, structured_light_sequence

        W, H = args.structured_light
        seq = structured_light_sequence(W, H, args.period, args.steps)
        out.mkdir(parents=True, exist_ok=True)
        for k, name in enumerate(seq.names):
            d = display_values(seq.image(name), args.gamma, args.black)
            write_png16(out / f"{k:03d}_{name.replace(':', '_')}.png",
                        (d.numpy() * 65535 + 0.5).clip(0, 65535).astype("uint16"))
        _write_json_atomic(out / "seq.json", seq.to_dict())
        print(f"{out}: {len(seq.names)} emitter images ({W}x{H}, period {args.period:g}, {args.steps} steps, "
              f"gamma {args.gamma:g}) and seq.json; photograph them in this order")
        return 0
    ps = _conditions(args.conditions)
    if args.lights:
        from ..calib.leds import read_lights_csv, voronoi_solid_angles
        from ..calib.stage import lobe_resolution, pattern_table, quadrature_error

        L = read_lights_csv(args.lights)
        solid = voronoi_solid_angles(L.directions)
        table = pattern_table(L.directions, L.weights, ps, solid_angles=solid if args.solid_angles == "voronoi"
                              else None)
        table.write(out)
        q = quadrature_error(L.directions, solid, ps)
        lobes = lobe_resolution(L.directions, solid)
        if args.report:
            _write_json_atomic(Path(args.report), {"quadrature": q, "lobes": lobes,
                                                   "gains": dict(zip(table.names, table.gains.tolist()))})
        print(f"{out}: drive table of {len(ps)} conditions for {L.directions.shape[0]} LEDs")
        for row, g in zip(q, table.gains.tolist()):
            print(f"  {row['name']:<10} gain {g:.5g}  quadrature error: int E {row['m0_rel']:.2e} (rel), "
                  f"int E w {row['m1_abs']:.2e}, int E ww^T {row['m2_abs']:.2e}")
        for r in lobes["lobes"]:
            print(f"  lobe sigma {r['sigma']:.2f}: M0 {100 * r['m0_rel_max']:.2f}% max, direction "
                  f"{r['direction_deg_max']:.3f} deg max, sigma {100 * r['sigma_rel_max']:.2f}% max")
        lim = lobes["sigma_min"]
        print(f"  resolvable roughness (sigma within {100 * lobes['tolerance']:.0f}%): "
              f"{'none tested' if lim is None else f'>= {lim:.2f}'}")
        return 0
    from ..calib.structured_light import emitter_image, load_direction_map

    dm = load_direction_map(args.direction_map)
    out.mkdir(parents=True, exist_ok=True)
    gains = {}
    for k, p in enumerate(ps.patterns):
        d, gain, offset = emitter_image(p, dm, args.gamma, args.black, dark_subtracted=not args.no_dark_frame)
        fn = f"{k:02d}_{p.name.replace(':', '_').replace(',', '_')}.png"
        write_png16(out / fn, (d.numpy() * 65535 + 0.5).clip(0, 65535).astype("uint16"))
        gains[fn] = {"pattern": p.name, "gain": gain, "offset": offset}
    _write_json_atomic(out / "emitter_images.json", {"format": "roughtorch.emitter_images/1", "gamma": args.gamma,
                                                     "black": args.black, "images": gains})
    print(f"{out}: {len(gains)} emitter images and emitter_images.json (gain and offset per condition)")
    return 0


def _run_layout(args) -> int:
    from ..calib.leds import (
        geodesic_layout,
        nearest_neighbour_angles,
        resolvable_roughness,
        write_lights_csv,
    )

    arg = args.count if args.count is not None else math.radians(args.spacing_deg)
    L = geodesic_layout(arg, method=args.method)
    write_lights_csv(args.out, L.directions, L.weights)
    nn = float(nearest_neighbour_angles(L.directions).median())
    print(f"{args.out}: {L.directions.shape[0]} LEDs, median spacing {math.degrees(nn):.2f} deg, resolvable "
          f"roughness {resolvable_roughness(nn):.3f}")
    return 0


def run(args) -> int:
    """``roughtorch calib WHAT``: run the chosen calibration (``args.calib_command``).

    Examples:
        >>> import os, tempfile
        >>> from roughtorch.cli import build_parser
        >>> out = os.path.join(tempfile.mkdtemp(), "lights.csv")
        >>> run(build_parser().parse_args(["calib", "layout", "--count", "40", "--out", out]))
        /.../lights.csv: 40 LEDs, median spacing 30.50 deg, resolvable roughness 0.339
        0
    """
    handlers = {"camera": _run_camera, "leds": _run_leds, "lcd": _run_lcd, "patterns": _run_patterns,
                "layout": _run_layout}
    sys.stdout.flush()
    return handlers[args.calib_command](args)
