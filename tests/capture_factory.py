"""Tiny capture-format-v1 captures written from analytic moments, for the capture/pipeline/CLI tests.

Scene: a sphere cap seen by an orthographic camera (view +z, up +y, so image right = +x), normals
``n = (x, y, sqrt(1 - x^2 - y^2))`` inside the disc where ``n_z >= NZ_MIN``.  Per pixel:

* diffuse: Lambertian, exact moments ``M0 = rho``, ``M1 = 2/3 rho n``, ``M2 = rho/4 (I + n n^T)``;
* specular: a lobe around the mirror direction ``r = 2 (n.v) n - v`` with principal axes ``e_u`` (the
  material tangent ``t`` projected orthogonal to ``r``) and ``e_v = r x e_u``, spatially varying
  ``sigma_u >= sigma_v`` (isotropic: equal), a small variance ``SIGMA_R2`` along ``r``, and
  ``mu = k r`` with ``k^2 = 1 - sigma_u^2 - sigma_v^2 - SIGMA_R2`` so that ``tr(M2) = M0``;
  ``M2 = rho_s (Sigma + mu mu^T)``.

Responses to each pattern are exact (:func:`roughtorch.moments.responses_from_moments`); images are
``parallel = D/2 + S``, ``cross = D/2`` (capture spec), or ``D/2 + S cos^2(theta)`` for a polarizer series.
Ground truth maps come from :func:`roughtorch.estimator.maps_from_moments` of the same moments.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from roughtorch.estimator import maps_from_moments
from roughtorch.io import write_exr, write_png
from roughtorch.moments import responses_from_moments
from roughtorch.patterns import PatternSet

NZ_MIN = 0.35
SIGMA_R2 = 1e-3
RHO_D = (0.5, 0.4, 0.3)
RHO_S = 0.25

BARREL_BEYOND_ITS_RANGE = {"model": "pinhole", "width": 8, "height": 8, "K": [[4.0, 0, 3.5], [0, 4.0, 3.5], [0, 0, 1]],
                           "distortion": [-0.3, 0, 0, 0], "t": [0, 0, 5]}
"""An 8x8 pinhole camera whose lens model cannot be inverted at the image's corners: a barrel k1 = -0.3 with
a wide field of view (f = 4 px) peaks at a distorted radius of 0.70, the corners sit at 1.24; pixels within
2 of the centre (distorted radius <= 0.53) are invertible (``roughtorch.calib.camera.check_inversion``)."""


def write_invertible_centre_mask(path: Path) -> None:
    """An 8-bit PNG mask for :data:`BARREL_BEYOND_ITS_RANGE`: the 4x4 centre (distorted radius <= 0.53, where
    the model is invertible), leaving out the corners (1.24, beyond its peak at 0.70)."""
    from roughtorch.io import write_png

    centre = np.zeros((8, 8), np.uint8)
    centre[2:6, 2:6] = 255
    write_png(path, centre, bit_depth=8)


def sphere_geometry(size: int):
    """-> normals (H, W, 3) float64, object mask (H, W) bool."""
    H = W = size
    j = np.arange(W)
    i = np.arange(H)
    x = (j[None, :] - (W - 1) / 2) / (W / 2)
    y = -(i[:, None] - (H - 1) / 2) / (H / 2)
    x, y = np.broadcast_arrays(x, y)
    r2 = x * x + y * y
    z = np.sqrt(np.clip(1 - r2, 0, None))
    n = np.stack([x, y, z], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True).clip(1e-12)
    mask = (r2 < 1) & (z >= NZ_MIN)
    n[~mask] = [0, 0, 1]
    return n, mask


def moments(size: int, *, anisotropic: bool = True, flat: bool = False):
    """Per-pixel diffuse and specular moments (torch float64, (1, C, H, W[, 3[, 3]])) and the mask."""
    n, mask = sphere_geometry(size)
    if flat:  # near-flat sample: normals within ~8 degrees of the view
        n = n.copy()
        n[..., :2] *= 0.14
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n = torch.from_numpy(n)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    r = 2 * (n @ v)[..., None] * n - v
    t = torch.tensor([1.0, 0.3, 0.0], dtype=torch.float64)
    eu = t - (r @ t)[..., None] * r
    eu = eu / torch.linalg.vector_norm(eu, dim=-1, keepdim=True)
    ev = torch.linalg.cross(r, eu, dim=-1)
    H = W = size
    xs = torch.linspace(-1, 1, W, dtype=torch.float64)[None, :].expand(H, W)
    su = 0.16 + 0.06 * xs
    sv = 0.55 * su if anisotropic else su
    if flat:
        su = 0.08 + 0.03 * xs
        sv = su.clone()
    k = torch.sqrt(1 - su ** 2 - sv ** 2 - SIGMA_R2)
    outer = lambda a, b: a[..., :, None] * b[..., None, :]  # noqa: E731
    cov = su[..., None, None] ** 2 * outer(eu, eu) + sv[..., None, None] ** 2 * outer(ev, ev) + SIGMA_R2 * outer(r, r)
    mu = k[..., None] * r
    e2 = cov + outer(mu, mu)
    C = 3
    rho_s = torch.full((C,), RHO_S, dtype=torch.float64)
    rho_d = torch.tensor(RHO_D, dtype=torch.float64)
    s_m0 = rho_s[:, None, None].expand(C, H, W)[None].clone()
    s_m1 = (rho_s[:, None, None, None] * mu[None])[None]
    s_m2 = (rho_s[:, None, None, None, None] * e2[None])[None]
    d_m0 = rho_d[:, None, None].expand(C, H, W)[None].clone()
    d_m1 = (rho_d[:, None, None, None] * (2 / 3) * n[None])[None]
    d_m2 = (rho_d[:, None, None, None, None] * 0.25 * (torch.eye(3, dtype=torch.float64) + outer(n, n))[None])[None]
    return {"spec": (s_m0, s_m1, s_m2), "diff": (d_m0, d_m1, d_m2), "mask": mask, "normal": n,
            "sigma": (su, sv)}


def truth(mom) -> dict[str, np.ndarray]:
    s_m0, s_m1, s_m2 = mom["spec"]
    d_m0, d_m1, _ = mom["diff"]
    H, W = s_m0.shape[-2:]
    view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)[None, :, None, None].expand(1, 3, H, W)
    maps = maps_from_moments(s_m0, s_m1, s_m2, view, d_m0, d_m1)
    return {k: v[0].numpy() for k, v in maps.items()}


def responses(patterns, mom) -> tuple[np.ndarray, np.ndarray]:
    """-> specular, diffuse responses (P, C, H, W) float64."""
    ps = PatternSet.from_specs(patterns)
    S = responses_from_moments(ps, *mom["spec"])[0].permute(3, 0, 1, 2).numpy()
    D = responses_from_moments(ps, *mom["diff"])[0].permute(3, 0, 1, 2).numpy()
    return S, D


def _write(path: Path, img: np.ndarray, fmt: str, exposure: float = 1.0) -> None:
    if fmt == "exr":
        write_exr(path, img.astype(np.float32), ("R", "G", "B"))
    elif fmt == "png16":
        q = np.clip(np.round(img * exposure * 65535), 0, 65535).astype(np.uint16)
        write_png(path, q, bit_depth=16)
    else:
        raise ValueError(fmt)


def write_capture(root: Path, patterns, *, size: int = 20, anisotropic: bool = True, flat: bool = False,
                  setup: str = "continuous", fmt: str = "exr", polarization: str = "pair",
                  angles=(0, 45, 90, 135), exposures=(1.0,), scale: float = 1.0, coverage_deg=None,
                  extra: dict | None = None, mask: bool = True) -> dict:
    """Write capture.json + images into ``root``; returns {"truth", "mask", "moments", "manifest"}."""
    root = Path(root)
    (root / "img").mkdir(parents=True, exist_ok=True)
    mom = moments(size, anisotropic=anisotropic, flat=flat)
    S, D = responses(patterns, mom)
    S, D = S * scale, D * scale
    ext = "exr" if fmt == "exr" else "png"
    images = []
    for p, pat in enumerate(patterns):
        if polarization == "pair":
            views = [("parallel", D[p] / 2 + S[p]), ("cross", D[p] / 2)]
        elif polarization == "series":
            views = [(float(a), D[p] / 2 + S[p] * math.cos(math.radians(a)) ** 2) for a in angles]
        else:
            views = [("none", S[p])]
        for pol, img in views:
            for e in exposures:
                name = f"img/p{p:02d}_{pol}_e{e:g}.{ext}"
                _write(root / name, img, fmt, e)
                entry = {"file": name, "pattern": pat, "polarization": pol}
                if e != 1.0:
                    entry["exposure"] = e
                images.append(entry)
    manifest = {
        "format": "roughtorch.capture/1",
        "setup": setup,
        "camera": {"model": "orthographic", "width": size, "height": size, "view": [0, 0, 1], "up": [0, 1, 0]},
        "images": images,
    }
    if coverage_deg is not None:
        manifest["coverage_deg"] = coverage_deg
    if mask:
        write_png(root / "mask.png", (mom["mask"] * 255).astype(np.uint8), bit_depth=8)
        manifest["mask"] = "mask.png"
    if extra:
        manifest.update(extra)
    (root / "capture.json").write_text(json.dumps(manifest, indent=1))
    return {"truth": truth(mom), "mask": mom["mask"], "moments": mom, "manifest": manifest}
