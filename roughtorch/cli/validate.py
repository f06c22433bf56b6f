"""``roughtorch validate``: render fitted maps, compare with a photograph or re-render a capture; report.

    roughtorch validate OUT_DIR --photo photo.exr --light point:1,2,5:30 --out-dir val/
    roughtorch validate OUT_DIR --capture CAPTURE --out-dir val/        # self-consistency, no photo

With ``--capture`` and no ``--photo`` every condition of the capture is re-rendered from the fitted maps
under the capture's own patterns (continuous emitter) or LEDs (``lights.csv``) and compared with the
capture's separated responses: per condition the relative error of the diffuse part (= the cross-polarized
image), the specular part and their sum (= the parallel-polarized image), over the object mask (the number
of pixels the mapping called confident is reported beside); written to ``val/validate.json`` and
summarised on stdout.

Writes ``val/validate.png`` (render | photo | |difference|, 8-bit, the same exposure for all three: the
photo's 99.5th percentile on the object maps to 1, then gamma 1/2.2) and ``val/validate.json`` with the
relative error ``||r - p|| / ||p||`` and the PSNR (peak = the photo's maximum on the object) over the
mask.  Takes the lighting and camera options of ``roughtorch render``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ..errors import ShapeError
from ..io.atomic import atomic_write
from .render import add_common, render_from_args


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``validate`` subcommand's arguments (the render options, ``--photo``, ``--out-dir``).

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["maps", "--out-dir", "val"])
        >>> args.maps, args.out_dir, args.photo, args.exposure
        ('maps', 'val', None, 1.0)
    """
    p = subparsers.add_parser("validate", help="compare a rendering of fitted maps with a photograph",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common(p)
    p.add_argument("--photo", metavar="IMG", help="linear photograph (EXR, 16-bit PNG/TIFF, RAW); without it, "
                   "--capture CAPTURE re-renders every condition of that capture")
    p.add_argument("--exposure", type=float, default=1.0, help="divide the photo by this (default 1)")
    p.add_argument("--out-dir", required=True, metavar="DIR", help="folder for validate.png and validate.json")
    return p


def _tonemap(x: np.ndarray, scale: float) -> np.ndarray:
    return (np.clip(x / scale, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def _run_capture(args: argparse.Namespace) -> int:
    """``validate MAPS --capture CAPTURE``: re-render the capture's conditions (module docstring)."""
    from .. import render as R
    from ..errors import RoughtorchError
    from ..io.capture import load_capture
    from ..io.responses import load_responses
    from ..loss import relative_error
    from .render import read_maps

    if args.light or args.env or args.sh:
        raise RoughtorchError("validate --capture: the capture's own illumination is used (no --light/--env/--sh)")
    cap = load_capture(args.capture)
    resp = load_responses(cap)
    maps, model = read_maps(args.maps, args.model)
    source = R.specular_scale_from_maps(maps, model)[1] if model != "lambert" else "none (lambert)"
    _, C, H, W = maps["diffuse_albedo"].shape
    if resp.specular.shape[1:] != (C, H, W):
        raise ShapeError(f"--capture: responses {tuple(resp.specular.shape[1:])} (C, H, W), expected {(C, H, W)} like the maps")
    view = cap.camera(dtype=torch.float32)
    emitter = cap.lights
    keep = maps["mask"] > 0
    if resp.mask is not None:
        keep = keep & torch.from_numpy(np.asarray(resp.mask))[None, None]
    if not bool(keep.any()):
        raise RoughtorchError("validate --capture: no object pixel in both the maps' mask and the capture's mask")
    confident = None
    mm = Path(args.maps) / "mapping_mask.exr"
    if mm.is_file():
        from ..io import read_image

        confident = int((keep & (torch.from_numpy(np.asarray(read_image(mm, channels=("Y",)).data))[None] > 0)).sum())
    spec_r, diff_r = [], []
    with torch.no_grad():
        for r0 in range(0, H, 32):  # row bands bound the memory (an LED stage renders one light per LED)
            sl = slice(r0, min(H, r0 + 32))
            band = {k: v[:, :, sl] for k, v in maps.items()}
            s, d = R.render_conditions(band, view[:, :, sl], resp.patterns, model, emitter)
            spec_r.append(s)
            diff_r.append(d)
    spec_r, diff_r = torch.cat(spec_r, 3)[0], torch.cat(diff_r, 3)[0]  # (P, C, H, W)
    ms = torch.from_numpy(np.asarray(resp.specular, np.float32))
    md = torch.from_numpy(np.asarray(resp.diffuse, np.float32)) if resp.diffuse is not None else None
    conds = []
    m = keep.to(torch.float32)
    for k, name in enumerate(resp.patterns.names):
        row = {"condition": name, "specular_rel_err": float(relative_error(spec_r[k][None], ms[k][None], m))}
        if md is not None:
            row["diffuse_rel_err"] = float(relative_error(diff_r[k][None], md[k][None], m))
            row["parallel_rel_err"] = float(relative_error((spec_r[k] + diff_r[k])[None], (ms[k] + md[k])[None], m))
        conds.append(row)
    worst = {k: max(r[k] for r in conds) for k in conds[0] if k != "condition"}
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {"maps": str(args.maps), "capture": str(args.capture), "model": model, "specular_scale": source,
              "emitter": "leds" if emitter is not None else "continuous", "pixels": int(keep.sum()),
              "confident_pixels": confident,
              "conditions": conds, "worst": worst}
    atomic_write(out / "validate.json", json.dumps(report, indent=1) + "\n")
    print(json.dumps({"worst": worst, "specular_scale": source, "conditions": len(conds)}))
    return 0


def run(args: argparse.Namespace) -> int:
    from ..errors import RoughtorchError
    from ..io import read_image, write_png

    if args.photo is None:
        if not args.capture:
            raise RoughtorchError("validate: expected --photo IMG (with --light/--env/--sh) or --capture CAPTURE")
        return _run_capture(args)
    from ..loss import psnr, relative_error

    img, maps, source = render_from_args(args)
    photo_img = read_image(args.photo, channels=("R", "G", "B"), field="--photo")
    photo = torch.from_numpy(np.asarray(photo_img.data, np.float32))[None].to(img.device) / float(args.exposure)
    if photo.shape != img.shape:
        raise ShapeError(f"--photo: expected {tuple(img.shape[1:])} (C, H, W) like the maps, got {tuple(photo.shape[1:])}")
    mask = (maps["mask"] > 0).to(img.dtype)
    rel = float(relative_error(img, photo, mask))
    p = float(psnr(img, photo, mask))
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r, ph = img[0].cpu().numpy(), np.nan_to_num(photo[0].cpu().numpy())
    m = mask[0, 0].cpu().numpy() > 0
    scale = float(np.percentile(ph[:, m], 99.5)) if m.any() else 1.0
    scale = scale if scale > 0 else 1.0
    panel = np.concatenate([_tonemap(r, scale), _tonemap(ph, scale), _tonemap(np.abs(r - ph), scale)], axis=2)
    write_png(out / "validate.png", panel, bit_depth=8)
    report = {"maps": str(args.maps), "photo": str(args.photo), "lights": args.light, "env": args.env, "sh": args.sh,
              "relative_error": rel, "psnr_db": p, "pixels": int(m.sum()), "panel": "render | photo | |difference|",
              "specular_scale": source}
    atomic_write(out / "validate.json", json.dumps(report, indent=1) + "\n")
    print(json.dumps({"relative_error": rel, "psnr_db": p, "specular_scale": source}))
    return 0
