"""Example data for the package's docstring examples, one line each instead of a recipe written out in every
docstring: a one-pixel set of renderer maps, a capture manifest, the example capture read back, one pixel's
estimator maps from exact moments (as maps and as pixel rows), a one-pixel lobe-adapted quadrature rule, the
refinement's forward responses of one pixel, and the fitted maps of the example capture.

The simulated capture itself is :func:`roughtorch.sim.example_capture`.  Nothing in the package imports this
module (it builds on the whole package; only the examples use it).

References:
    Ghosh et al. (2009), §3: the 9 SH conditions; Ward (1992): the example material.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from .brdf import evaluate
from .estimator import maps_from_moments
from .io.capture import Capture, load_capture
from .lobe_rule import LobeRule, lobe_rule
from .patterns import SH_9, PatternSet
from .pipeline import fit, model_maps_postprocess
from .refine import forward_responses
from .sim import QuadratureRule, example_capture, integrate_moments

__all__ = ["example_fitted_maps", "example_lobe_maps", "example_lobe_rows", "example_lobe_rule", "example_manifest",
           "example_maps", "example_ward_responses", "load_example_capture"]


def example_maps(specular_albedo: float = 0.0, alpha: float = 0.2) -> dict[str, torch.Tensor]:
    """One pixel of renderer input maps, float64 ``(1, C, 1, 1)``: a surface facing the camera (every normal
    ``+z``, tangent ``+x``), grey diffuse albedo 0.5, isotropic Ward lobe ``brdf_ward = (alpha, alpha)`` of
    specular albedo ``specular_albedo`` (the renderer's fallback scale: no scale channel in ``brdf_ward``).

    Example:
        >>> maps = example_maps(specular_albedo=1.0)
        >>> sorted(maps)
        ['brdf_ward', 'diffuse_albedo', 'diffuse_normal', 'specular_albedo', 'specular_normal', 'tangent']
        >>> maps["diffuse_albedo"].flatten().tolist(), maps["specular_normal"].flatten().tolist()
        ([0.5, 0.5, 0.5], [0.0, 0.0, 1.0])
    """
    f64 = torch.float64
    n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)
    return {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n.clone(),
            "specular_normal": n.clone(), "specular_albedo": torch.full((1, 1, 1, 1), float(specular_albedo), dtype=f64),
            "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
            "brdf_ward": torch.full((1, 2, 1, 1), float(alpha), dtype=f64)}


def example_manifest() -> dict:
    """A parsed ``capture.json`` (format v1, no files behind it) of a 4x2 orthographic LED-sphere capture with
    two conditions: ``const`` as a cross/parallel pair (the parallel image at exposure 0.5) and ``z`` as a
    series of three polarizer angles (0, 60, 120 degrees).

    Example:
        >>> m = example_manifest()
        >>> m["setup"], [(e["pattern"], e["polarization"]) for e in m["images"]][:3]
        ('led_sphere', [('const', 'cross'), ('const', 'parallel'), ('z', 0)])
    """
    return {"format": "roughtorch.capture/1", "setup": "led_sphere",
            "camera": {"model": "orthographic", "width": 4, "height": 2, "view": [0, 0, 1], "up": [0, 1, 0]},
            "images": [{"file": "c.exr", "pattern": "const", "polarization": "cross"},
                       {"file": "p.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
                       {"file": "z0.exr", "pattern": "z", "polarization": 0},
                       {"file": "z60.exr", "pattern": "z", "polarization": 60},
                       {"file": "z120.exr", "pattern": "z", "polarization": 120}]}


def load_example_capture(folder: str | os.PathLike | None = None) -> Capture:
    """:func:`roughtorch.sim.example_capture` written and read back: the validated :class:`~roughtorch.io.capture.Capture`
    (its folder is ``capture.root``).

    Example:
        >>> cap = load_example_capture()  # 9 SH conditions, cross and parallel, a Ward plane seen along its normal
        >>> cap.setup, (cap.width, cap.height), len(cap.conditions), cap.polarization_modes
        ('continuous', (2, 2), 9, ['pair'])
    """
    return load_capture(example_capture(folder))


def example_lobe_maps(alpha: float = 0.2) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The estimator's maps of one pixel from exact moments: an isotropic Ward lobe (``alpha``, unit scale)
    on a surface seen along its normal (normal = view = ``+z``, tangent ``+x``), integrated with a 24 x 48
    lobe quadrature, and a white Lambertian diffuse part.

    Returns:
        ``(maps, view)``: :func:`roughtorch.estimator.maps_from_moments`'s maps ``(1, C, 1, 1)`` and the view
        ``(1, 3, 1, 1)``.

    Example:
        >>> maps, view = example_lobe_maps()
        >>> [round(v, 4) for v in maps["roughness"].flatten().tolist()], round(maps["specular_albedo"].item(), 4)
        ([0.2507, 0.2507], 0.8949)
    """
    f64 = torch.float64
    z, x = torch.eye(3, dtype=f64)[[2, 0]][:, None]
    a = torch.tensor([alpha], dtype=f64)

    def ward(w, index):  # R(w) = f_r(w, v) max(0, n.w)
        n, t = z[index, None].expand_as(w), x[index, None].expand_as(w)
        return evaluate("ward", w, n, n, t, alpha_u=a[index, None], alpha_v=a[index, None]) * w[..., 2].clamp_min(0.0)

    m0, m1, m2 = integrate_moments(ward, z, z, 2 * a, QuadratureRule(24, 48))
    img = lambda t: t.reshape(1, 1, 1, 1, *t.shape[1:])  # noqa: E731  (N, ...) -> (B, C, H, W, ...)
    view = z.T.reshape(1, 3, 1, 1)
    return maps_from_moments(img(m0), img(m1), img(m2), view, img(torch.ones_like(m0)), img(2 / 3 * z)), view


def example_lobe_rows(alpha: float = 0.2) -> tuple[torch.Tensor, ...]:
    """:func:`example_lobe_maps` as pixel rows, the arguments of the mapping's per-pixel functions
    (:func:`roughtorch.mapping.map_pixels`): ``r, n_s, v, t (1, 3)`` (reflection, specular normal, view,
    tangent) and ``sigma_u, sigma_v (1,)``.

    Example:
        >>> r, ns, v, t, su, sv = example_lobe_rows()
        >>> v.tolist(), round(float(su), 4), round(float(sv), 4)
        ([[0.0, 0.0, 1.0]], 0.2507, 0.2507)
    """
    maps, view = example_lobe_maps(alpha)
    r, ns, t = (maps[k][0, :, 0].T for k in ("reflection", "specular_normal", "tangent"))
    su, sv = maps["roughness"][0, :, 0]
    return r, ns, view[0, :, 0].T, t, su, sv


def example_lobe_rule(alpha: float = 0.3, truncate: bool = False) -> LobeRule:
    """The lobe-adapted quadrature rule (:func:`roughtorch.lobe_rule.lobe_rule`, 12 x 16 nodes, float64) of one
    pixel seen along its normal (normal = view = mirror direction ``+z``, tangent ``+x``) for an isotropic lobe
    of roughness ``alpha``; untruncated by default, so it covers the hemisphere about ``+z``.

    Example:
        >>> rule = example_lobe_rule()
        >>> rule.F[0, :, 2].tolist(), round(float(rule.nodes(slice(None))[2].sum()), 6)  # c; the hemisphere's 2 pi
        ([0.0, 0.0, 1.0], 6.283185)
    """
    f64 = torch.float64
    n, t = torch.tensor([[0.0, 0.0, 1.0]], dtype=f64), torch.tensor([[1.0, 0.0, 0.0]], dtype=f64)
    a = torch.tensor([alpha], dtype=f64)
    return lobe_rule(n, n, t, a, a, 12, 16, None, f64, truncate=truncate)


def example_ward_responses(alpha_u: float = 0.2, alpha_v: float = 0.1) -> tuple:
    """The 9 SH responses of one pixel of a unit-albedo anisotropic Ward lobe seen along its normal (normal =
    view = ``+z``, tangent ``+x``), by the refinement's forward model
    (:func:`roughtorch.refine.forward_responses`).

    Returns:
        ``(patterns, responses (1, 9), normal (1, 3), tangent (1, 3))``, float64.

    Example:
        >>> ps, measured, n, t = example_ward_responses()
        >>> len(ps), round(float(measured[0, 0]), 3), n.tolist(), t.tolist()
        (9, 0.932, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    """
    f64 = torch.float64
    ps = PatternSet.from_specs(SH_9)
    n, t = torch.tensor([[0.0, 0.0, 1.0]], dtype=f64), torch.tensor([[1.0, 0.0, 0.0]], dtype=f64)
    au, av = torch.tensor([alpha_u], dtype=f64), torch.tensor([alpha_v], dtype=f64)
    return ps, forward_responses(ps, "ward", n, n, t, au, av), n, t


def example_fitted_maps(folder: str | os.PathLike | None = None, model: str = "ward") -> Path:
    """Fit :func:`roughtorch.sim.example_capture` (written to ``folder/cap``) with ``--model model`` and write
    its maps to ``folder/maps`` (no previews); returns the maps folder (default ``folder``: a new temporary one).

    Example:
        >>> out = example_fitted_maps()
        >>> out.name, (out / "brdf_ward.exr").is_file(), (out / "report.json").is_file()
        ('maps', True, True)
    """
    root = Path(tempfile.mkdtemp() if folder is None else folder)
    cap = example_capture(root / "cap")
    fit(cap.parent, root / "maps", previews=False, postprocess=model_maps_postprocess(model))
    return root / "maps"
