"""Write a simulated capture in capture format v1, with its ground truth beside it.

Layout of ``out_dir``::

    capture.json          format roughtorch.capture/1 (setup, camera via camera.to_dict(), images, ...)
    img/*.exr | *.png     one image per entry (EXR float32 R,G,B by default; 16-bit PNG = value * 65535,
                          clipped to [0, 1])
    mask.png              8-bit, 255 on the object
    lights.csv            x,y,z,weight (LED setups)
    ground_truth/
      <map>.exr           the spec's output maps from the exact moments (same names and channels as
                          ``roughtorch fit``): diffuse_albedo, diffuse_normal, specular_albedo, reflection,
                          specular_normal, roughness (sigma_u, sigma_v), tangent, mask (Y)
      params/<name>.exr   the model parameter maps (Y), diffuse/specular albedo (R,G,B), tangent_angle, model
      ground_truth.json   scene, material, emitter, quadrature and noise settings

``coverage_deg`` is written for cone emitters (``lcd_panel``/``reflective_dome``).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from .._checks import validate_choice
from ..calib.leds import write_lights_csv
from ..errors import RoughtorchError
from ..estimator import MAP_CHANNELS
from ..io.atomic import atomic_write
from ..io.exr import write_exr
from ..io.png import write_png, write_png16
from ..patterns import ConeEmitter, LEDEmitter
from .reflectance import as_map
from .simulator import SimResult

__all__ = ["write_capture", "MAP_CHANNELS", "IMAGE_FORMATS"]

IMAGE_FORMATS = ("exr", "png16")  # float32 OpenEXR, or 16-bit PNG = value * 65535 clipped to 1

def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float32).numpy()


def _material_json(result: SimResult) -> dict[str, Any]:
    mat = result.material
    def desc(v):
        if isinstance(v, torch.Tensor) and v.numel() > 3:
            return "map"
        if isinstance(v, torch.Tensor):
            return v.tolist()
        return list(v) if isinstance(v, (tuple, list)) else v
    return {
        "brdf": mat.model_names(),
        "params": {k: desc(v) for k, v in mat.params.items()},
        "diffuse_albedo": desc(mat.diffuse_albedo),
        "specular_albedo": desc(mat.specular_albedo),
        "tangent_angle_rad": desc(mat.tangent_angle),
        "polarization_angle_rad": desc(mat.polarization_angle),
        "model_map": None if mat.model_map is None else "params/model.exr",
    }


def write_capture(result: SimResult, out_dir: str | os.PathLike, image_format: str = "exr",
                  ground_truth: bool = True, rule_info: dict | None = None) -> Path:
    """Write ``result`` as a capture in ``out_dir`` (module docstring); returns the path of capture.json.

    Args:
        image_format: ``"exr"`` (float32) or ``"png16"``.
        ground_truth: also write ``ground_truth/``.
        rule_info: extra settings recorded in ground_truth.json (e.g. the quadrature rule).

    Examples:
        >>> import json, tempfile
        >>> from roughtorch.sim import QuadratureRule, plane_scene, simulate_capture
        >>> res = simulate_capture(plane_scene(4), patterns=["sh:0,0"], rule=QuadratureRule(16, 32))
        >>> path = write_capture(res, tempfile.mkdtemp(), ground_truth=False)
        >>> doc = json.loads(path.read_text())
        >>> path.name, doc["setup"], [im["file"] for im in doc["images"]]
        ('capture.json', 'continuous', ['img/00_sh0_0_cross.exr', 'img/00_sh0_0_par.exr'])
    """
    validate_choice(image_format, IMAGE_FORMATS, "image format")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RoughtorchError(f"--out {out}: exists and is not a directory")
    (out / "img").mkdir(parents=True, exist_ok=True)
    scene = result.scene
    entries = []
    for entry, img in result.images():
        e = dict(entry)
        if image_format == "png16":
            e["file"] = e["file"][: -len(".exr")] + ".png"
            q = np.round(np.clip(_np(img), 0.0, 1.0) * 65535.0).astype(np.uint16)
            write_png16(out / e["file"], q)
        else:
            write_exr(out / e["file"], _np(img), ("R", "G", "B"))
        ordered = {"file": e["file"]}
        for k in ("pattern", "light", "polarization", "exposure"):
            if k in e:
                ordered[k] = e[k]
        entries.append(ordered)
    mask8 = (_np(scene.mask[0, 0].float()) * 255).astype(np.uint8)
    write_png(out / "mask.png", mask8, bit_depth=8)
    manifest: dict[str, Any] = {
        "format": "roughtorch.capture/1",
        "setup": result.setup,
        "camera": scene.camera.to_dict(),
    }
    if isinstance(result.emitter, LEDEmitter):
        write_lights_csv(out / "lights.csv", result.emitter.directions, result.emitter.weights)
        manifest["lights"] = "lights.csv"
    if isinstance(result.emitter, ConeEmitter):
        manifest["coverage_deg"] = math.degrees(result.emitter.half_angle)
    manifest["mask"] = "mask.png"
    if result.noise is not None:  # the stored values' noise model (capture spec, noise): drives uncertainty.exr
        manifest["noise"] = result.noise.capture_block(1.0 / 65535.0 if image_format == "png16" else 0.0)
    manifest["images"] = entries
    manifest["simulator"] = {"roughtorch": __version__, "ground_truth": "ground_truth/ground_truth.json"}
    if ground_truth:
        _write_ground_truth(result, out / "ground_truth", rule_info or {})
    atomic_write(out / "capture.json", json.dumps(manifest, indent=2) + "\n")  # last: marks the capture complete
    return out / "capture.json"


def _write_ground_truth(result: SimResult, gt_dir: Path, rule_info: dict) -> None:
    (gt_dir / "params").mkdir(parents=True, exist_ok=True)
    maps = result.ground_truth()
    for name, channels in MAP_CHANNELS.items():
        if name in maps:
            write_exr(gt_dir / f"{name}.exr", _np(maps[name][0]), channels)
    H, W = result.scene.height, result.scene.width
    mat = result.material
    m = result.scene.mask[0].to(torch.float64)
    for k, v in mat.params.items():
        if v is not None:
            write_exr(gt_dir / "params" / f"{k}.exr", _np(as_map(v, k, H, W)[0] * m), ("Y",))
    write_exr(gt_dir / "params" / "diffuse_albedo.exr",
              _np(as_map(mat.diffuse_albedo, "diffuse_albedo", H, W, 3)[0] * m), ("R", "G", "B"))
    write_exr(gt_dir / "params" / "specular_albedo.exr",
              _np(as_map(mat.specular_albedo, "specular_albedo", H, W, 3)[0] * m), ("R", "G", "B"))
    write_exr(gt_dir / "params" / "tangent_angle.exr",
              _np(as_map(mat.tangent_angle, "tangent_angle", H, W)[0] * m), ("Y",))
    write_exr(gt_dir / "params" / "normal.exr", _np(result.scene.normal[0]), ("X", "Y", "Z"))
    write_exr(gt_dir / "params" / "tangent.exr",
              _np(result.scene.with_tangent_angle(mat.tangent_angle).tangent[0]), ("X", "Y", "Z"))
    if mat.model_map is not None:
        mm = torch.as_tensor(mat.model_map).reshape(1, H, W).to(torch.float64)
        write_exr(gt_dir / "params" / "model.exr", _np(mm), ("Y",))
    em = result.emitter
    emitter = {"kind": getattr(em, "kind", "continuous")}
    if isinstance(em, ConeEmitter):
        emitter.update(axis=em.axis.tolist(), half_angle_deg=math.degrees(em.half_angle))
    if isinstance(em, LEDEmitter):
        emitter.update(count=len(em), lights="../lights.csv")
    noise = None
    if result.noise is not None:
        n = result.noise
        noise = {"gain_e_per_unit": n.gain, "full_well_e": n.full_well, "read_noise_e": n.read_noise,
                 "bits": n.bits, "shot": n.shot, "seed": n.seed}
    desc = {
        "format": "roughtorch.sim.ground_truth/1",
        "scene": result.scene.kind,
        "size": [H, W],
        "setup": result.setup,
        "camera": result.scene.camera.to_dict(),
        "material": _material_json(result),
        "emitter": emitter,
        "patterns": result.patterns.names if not result.olat else None,
        "polarizations": result.polarizations,
        "extinction": result.extinction,
        "exposure": result.exposure,
        "noise": noise,
        "olat": result.olat,
        "maps": {k: list(v) for k, v in MAP_CHANNELS.items()},
        "params_dir": "params",
        "moments": "ground-truth maps are roughtorch.estimator.maps_from_moments of the exact simulated moments",
        **rule_info,
    }
    atomic_write(gt_dir / "ground_truth.json", json.dumps(desc, indent=2) + "\n")
