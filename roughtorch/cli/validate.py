"""``roughtorch validate``: render fitted maps, compare with a photograph, write a picture and a report.

    roughtorch validate OUT_DIR --photo photo.exr --light point:1,2,5:30 --out-dir val/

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
    p = subparsers.add_parser("validate", help="compare a rendering of fitted maps with a photograph",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common(p)
    p.add_argument("--photo", required=True, metavar="IMG", help="linear photograph (EXR, 16-bit PNG/TIFF, RAW)")
    p.add_argument("--exposure", type=float, default=1.0, help="divide the photo by this (default 1)")
    p.add_argument("--out-dir", required=True, metavar="DIR", help="folder for validate.png and validate.json")
    return p


def _tonemap(x: np.ndarray, scale: float) -> np.ndarray:
    return (np.clip(x / scale, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def run(args: argparse.Namespace) -> int:
    from ..io import read_image, write_png
    from ..loss import psnr, relative_error

    img, maps = render_from_args(args)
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
              "relative_error": rel, "psnr_db": p, "pixels": int(m.sum()), "panel": "render | photo | |difference|"}
    atomic_write(out / "validate.json", json.dumps(report, indent=1) + "\n")
    print(json.dumps({"relative_error": rel, "psnr_db": p}))
    return 0
