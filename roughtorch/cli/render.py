"""``roughtorch render``: render fitted maps under lights or an environment (linear EXR).

    roughtorch render OUT_DIR --light dir:0.3,0.2,1 --out img.exr
    roughtorch render OUT_DIR --light point:1,2,5:30 --light dir:0,0,1:0.5 --model ward --out img.exr
    roughtorch render OUT_DIR --env garden.exr --out img.exr
    roughtorch render OUT_DIR --sh sh.json --out img.exr        # {"R": [9 numbers], "G": [...], "B": [...]}

MAPS is the output folder of ``roughtorch fit --model M`` (``diffuse_albedo``, ``diffuse_normal``,
``specular_albedo``, ``surface_normal`` (else ``specular_normal``), ``surface_tangent`` (else ``tangent``),
``brdf_<M>``, ``mask``).  ``--light KIND:X,Y,Z[:INTENSITY]``: ``dir`` (direction toward the light) or
``point`` (position, stage units, inverse-square falloff; surface points are taken on the orthographic
camera's origin plane, or the sphere given by ``--sphere``).  The camera is orthographic (``--view``,
``--up``) or read from ``--capture capture.json``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .._checks import validate_choice
from ..errors import CaptureError, RoughtorchError
from ._args import parse_floats

_VEC = {"diffuse_normal": ("X", "Y", "Z"), "specular_normal": ("X", "Y", "Z"), "surface_normal": ("X", "Y", "Z"),
        "tangent": ("X", "Y", "Z"), "surface_tangent": ("X", "Y", "Z")}


def parse_light(text: str):
    """``dir:x,y,z[:I]`` or ``point:x,y,z[:I]`` -> (kind, vector, intensity).

    Examples:
        >>> parse_light("point:0,0,2:4"), parse_light("dir:0,0,1")
        (('point', [0.0, 0.0, 2.0], [4.0]), ('directional', [0.0, 0.0, 1.0], [1.0]))
    """
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in ("dir", "point"):
        raise RoughtorchError(f"--light: expected dir:X,Y,Z[:INTENSITY] or point:X,Y,Z[:INTENSITY], got {text!r}")
    vec = parse_floats(parts[1], "--light", 3)
    inten = parse_floats(parts[2], "--light intensity") if len(parts) == 3 else [1.0]
    return ("directional" if parts[0] == "dir" else "point"), vec, inten


def add_common(p: argparse.ArgumentParser) -> None:
    """The options ``render`` and ``validate`` share: the maps folder, lights or an environment, the model, the camera.

    Examples:
        >>> p = argparse.ArgumentParser()
        >>> add_common(p)
        >>> args = p.parse_args(["maps", "--light", "dir:0,0,1", "--light", "point:0,0,2:4", "--sphere"])
        >>> args.light, args.sphere, args.model
        (['dir:0,0,1', 'point:0,0,2:4'], True, None)
    """
    p.add_argument("maps", metavar="MAPS", help="folder of fitted maps (roughtorch fit --model ...)")
    p.add_argument("--light", action="append", default=[], metavar="KIND:X,Y,Z[:I]", help="a light (repeatable)")
    p.add_argument("--env", metavar="EXR", help="equirectangular environment map (z up, row 0 = +z)")
    p.add_argument("--sh", metavar="JSON", help="SH environment: {channel: 9 coefficients} or a list of 9")
    p.add_argument("--model", help="BRDF model (default: the brdf_<model>.exr in MAPS)")
    p.add_argument("--capture", metavar="JSON", help="capture.json whose camera gives the view vectors")
    p.add_argument("--view", default="0,0,1", help="orthographic view vector (default 0,0,1)")
    p.add_argument("--up", default="0,1,0", help="orthographic up vector (default 0,1,0)")
    p.add_argument("--sphere", action="store_true", help="point lights: surface points on the unit sphere seen by the camera")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``render`` subcommand's arguments (:func:`add_common` and ``--out``).

    Examples:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="roughtorch").add_subparsers(dest="command")
        >>> args = add_parser(sub).parse_args(["maps", "--light", "dir:0,0,1", "--out", "img.exr"])
        >>> args.maps, args.light, args.view, args.out
        ('maps', ['dir:0,0,1'], '0,0,1', 'img.exr')
    """
    p = subparsers.add_parser("render", help="render fitted maps under lights or an environment",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common(p)
    p.add_argument("--out", required=True, metavar="IMG.exr", help="output linear EXR (R, G, B)")
    return p


def read_maps(folder: str, model: str | None) -> tuple[dict[str, torch.Tensor], str]:
    """The fitted maps of ``folder`` as ``(1, C, H, W)`` tensors and the model (default: the folder's
    ``brdf_<model>.exr``).

    Examples:
        >>> from roughtorch.examples import example_fitted_maps
        >>> maps, model = read_maps(example_fitted_maps(), None)  # the example capture fitted with --model ward
        >>> model, tuple(maps["brdf_ward"].shape)  # alpha_u, alpha_v, rho_s R G B
        ('ward', (1, 5, 2, 2))
    """
    from ..brdf import MODELS
    from ..io import read_image

    d = Path(folder)
    if not d.is_dir():
        raise CaptureError("expected a folder of fitted maps", file=str(d))
    if model is None:
        found = sorted(p.stem[5:] for p in d.glob("brdf_*.exr") if p.stem[5:] in MODELS)
        if len(found) != 1:
            raise CaptureError(f"expected exactly one brdf_<model>.exr (found {found}); pass --model", file=str(d))
        model = found[0]
    validate_choice(model, tuple(MODELS), "--model")
    maps: dict[str, torch.Tensor] = {}

    def load(stem, channels):
        img = read_image(d / f"{stem}.exr", channels=channels, field=stem)
        return torch.from_numpy(np.nan_to_num(np.asarray(img.data, np.float32)))[None]

    for stem in ("diffuse_albedo", "specular_albedo"):
        maps[stem] = load(stem, ("R", "G", "B"))
    maps["diffuse_normal"] = load("diffuse_normal", _VEC["diffuse_normal"])
    maps["specular_normal"] = load("surface_normal" if (d / "surface_normal.exr").is_file() else "specular_normal", ("X", "Y", "Z"))
    tan = "surface_tangent" if (d / "surface_tangent.exr").is_file() else "tangent"
    if (d / f"{tan}.exr").is_file():
        maps["tangent"] = load(tan, ("X", "Y", "Z"))
    if model != "lambert":
        maps[f"brdf_{model}"] = _load_brdf(load, model)
    maps["mask"] = load("mask", ("Y",)) if (d / "mask.exr").is_file() else torch.ones_like(maps["diffuse_albedo"][:, :1])
    return maps, model


def _load_brdf(load, model: str) -> torch.Tensor:
    """``brdf_<model>``: the parameters and, when the file has them (``fit --model`` writes them), the
    model's specular scale per channel (``rho_s.R`` ...; :func:`roughtorch.mapping.brdf_channels`)."""
    from ..brdf import MODELS
    from ..errors import ImageReadError
    from ..mapping import MAPPED_MODELS, brdf_channels

    stem = f"brdf_{model}"
    if model in MAPPED_MODELS:
        for chans in (("R", "G", "B"), ("Y",)):
            try:
                return load(stem, brdf_channels(model, chans))
            except ImageReadError:
                continue
    return load(stem, MODELS[model].params)


def view_and_points(args, H: int, W: int, dtype=torch.float32, mask=None):
    """View vectors and surface points ``(1, 3, H, W)`` of the options' camera (``--capture`` or
    ``--view``/``--up``; ``--sphere``: the unit sphere).  A ``--capture`` camera whose lens distortion cannot
    be inverted at the pixels of ``mask`` (bool ``(H, W)``, the pixels rendered; None: all) is refused, naming
    ``camera.distortion`` (:func:`~roughtorch.calib.camera.check_inversion`): their view vectors would be wrong.

    Examples:
        >>> p = argparse.ArgumentParser()
        >>> add_common(p)
        >>> view, points = view_and_points(p.parse_args(["maps", "--sphere"]), 2, 2)
        >>> tuple(view.shape), view[0, :, 0, 0].tolist(), round(points.norm(dim=1).max().item(), 6)
        ((1, 3, 2, 2), [0.0, 0.0, 1.0], 1.0)
    """
    from ..calib.camera import OrthographicCamera, camera_from_dict, check_inversion

    if args.capture:
        try:
            cam_d = json.loads(Path(args.capture).read_text())["camera"]
        except (OSError, ValueError, KeyError) as err:
            raise CaptureError(f"expected a readable capture.json with a camera block ({err})", file=args.capture) from None
        cam = camera_from_dict(cam_d, file=args.capture)
        if (cam.height, cam.width) != (H, W):
            raise CaptureError(f"camera is {cam.width}x{cam.height} pixels, the maps {W}x{H}: expected the capture "
                               "the maps were fitted from", file=args.capture, field="camera")
        check_inversion(cam, mask, file=args.capture)
    else:
        cam = OrthographicCamera(W, H, parse_floats(args.view, "--view", 3), parse_floats(args.up, "--up", 3))
    view = cam(dtype=dtype)
    origins, dirs = cam.rays(dtype=dtype)
    if args.sphere:  # intersect the rays with the unit sphere (nearest hit; misses keep the origin)
        b = (origins * dirs).sum(1, keepdim=True)
        c = (origins * origins).sum(1, keepdim=True) - 1
        disc = b * b - c
        s = -b - torch.sqrt(disc.clamp_min(0))
        origins = torch.where(disc >= 0, origins + s * dirs, origins)
    return view, origins


def render_from_args(args) -> tuple[torch.Tensor, dict[str, torch.Tensor], str]:
    """Render the maps of ``args.maps`` as the options say; returns the image ``(1, 3, H, W)``, the maps and
    where the specular scale came from (:func:`roughtorch.render.specular_scale_from_maps`).

    Examples:
        >>> from roughtorch.cli import build_parser
        >>> from roughtorch.examples import example_fitted_maps
        >>> maps = example_fitted_maps()  # the example capture fitted with --model ward
        >>> args = build_parser().parse_args(["render", str(maps), "--light", "dir:0,0,1", "--out", str(maps.parent / "img.exr")])
        >>> img, maps, source = render_from_args(args)
        >>> tuple(img.shape), round(img[0, 0, 0, 0].item(), 2), source  # rho_d / pi + rho_s Ward peak
        ((1, 3, 2, 2), 2.14, 'model')
    """
    from .. import render as R

    maps, model = read_maps(args.maps, args.model)
    dev = torch.device(args.device)
    maps = {k: v.to(dev) for k, v in maps.items()}
    _, C, H, W = maps["diffuse_albedo"].shape
    view, points = view_and_points(args, H, W, mask=maps["mask"][0, 0].cpu() > 0)  # the pixels rendered
    view, points = view.to(dev), points.to(dev)
    given = [bool(args.light), bool(args.env), bool(args.sh)]
    if sum(given) != 1:
        raise RoughtorchError("render: expected --light (repeatable), --env or --sh (exactly one kind)")
    with torch.no_grad():
        if args.light:
            img = torch.zeros_like(maps["diffuse_albedo"])
            for text in args.light:
                kind, vec, inten = parse_light(text)
                L = R.Lights(kind, torch.tensor([vec], dtype=torch.float64), torch.tensor([inten], dtype=torch.float64))
                img = img + R.render_lights(maps, view, L, model, points=points if kind == "point" else None)
        elif args.env:
            from ..io import read_image

            env = torch.from_numpy(np.asarray(read_image(args.env, field="--env").data, np.float32)).to(dev)
            img = R.render_equirect(maps, view, env, model)
        else:
            try:
                sh = json.loads(Path(args.sh).read_text())
            except (OSError, ValueError) as err:
                raise CaptureError(f"expected JSON SH coefficients ({err})", file=args.sh) from None
            coeff = torch.tensor([sh[c] for c in ("R", "G", "B")] if isinstance(sh, dict) else [sh], dtype=torch.float32)
            img = R.render_sh(maps, view, coeff, model)
    img = img * (maps["mask"] > 0)
    source = R.specular_scale_from_maps(maps, model)[1] if model != "lambert" else "none (lambert)"
    return img, maps, source


def run(args: argparse.Namespace) -> int:
    """``roughtorch render``: write the rendering of ``args.maps`` to ``args.out`` (linear EXR).

    Examples:
        >>> from roughtorch.cli import build_parser
        >>> from roughtorch.examples import example_fitted_maps
        >>> maps = example_fitted_maps()  # the example capture fitted with --model ward
        >>> args = build_parser().parse_args(["render", str(maps), "--light", "dir:0,0,1", "--out", str(maps.parent / "img.exr")])
        >>> run(args)
        wrote .../img.exr (specular scale: model)
        0
        >>> (maps.parent / "img.exr").is_file()
        True
    """
    from ..io import write_exr

    img, _, source = render_from_args(args)
    write_exr(args.out, img[0].cpu().numpy().astype(np.float32), ("R", "G", "B"))
    print(f"wrote {args.out} (specular scale: {source})")
    return 0
