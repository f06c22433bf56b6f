"""Differentiable renderer of reflectance maps: point/directional lights and environments (SH, equirect).

Radiance of a pixel (Ma et al. 2007 hybrid normals: per-channel diffuse normals, one specular normal;
Ghosh et al. 2009 §6 validation renderings)::

    L_c = sum_l E_lc [ rho_dc / pi * max(0, n_dc . l) + rho_sc * f_s(l, v; n_s, t, params) * max(0, n_s . l) ]

with ``rho_s`` the model's specular scale when ``brdf_<model>`` carries it (``roughtorch fit --model``), else
``specular_albedo`` (reported: :func:`specular_scale_from_maps`); :func:`render_inputs` builds these maps
from fitted maps (the mapping's surface normal and tangent, the model's scale)

with ``E_l`` the irradiance of light ``l`` at normal incidence (a directional light's intensity; a point
light's intensity divided by the squared distance, inverse-square falloff), ``f_s`` any specular model of
:mod:`roughtorch.brdf` (``f_r`` without the cosine), ``v`` the per-pixel view vector.

Environments (distant radiance ``L(w)``):

* **SH up to l = 2** (coefficients ``(C, 9)`` of the orthonormal real SH of :func:`roughtorch.patterns.real_sh`).
  Diffuse: Ramamoorthi & Hanrahan 2001 ("An efficient representation for irradiance environment maps"),
  ``E(n) = sum_lm A_l L_lm Y_lm(n)`` with ``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_2 = pi / 4`` (exact for a
  band-limited environment).  Specular: ``int L(w) f_s(w, v) max(0, n_s . w) dw`` by a per-pixel quadrature
  centred on the mirror direction (below).
* **Equirectangular maps** ``(C, He, We)`` (row 0 = +``up`` pole, longitude from ``+x`` toward ``+y`` with
  ``z`` up by default): a stratified grid of directions (texel centres of an ``n_theta x 2 n_theta`` grid
  with exact solid-angle weights) for the diffuse term; the specular term uses the same mirror-centred
  quadrature, the environment being sampled bilinearly (``grid_sample``) at its nodes.

Mirror-centred quadrature (the idea of the simulator's rule, written out here): polar coordinates
``(rho, phi)`` around ``c = 2 (n_s . v) n_s - v``; the visible hemisphere is exactly
``rho < pi/2 + atan2(n_s . d(phi), n_s . c)``; radially ``rho = s (exp(lambda x) - 1)``,
``x = 1 - (1 - u)^2`` with Gauss-Legendre ``u`` (nodes ~``s`` apart at the peak, graded to the horizon);
trapezoid in ``phi``.  ``s`` is the lobe scale from the model parameters.

Conventions: images ``(B, C, H, W)``; per-pixel vectors in the last dim inside; stage frame, directions
pointing away from the surface.  Every op is a tensor op (no Python loop over pixels), differentiable in
every map; device and dtype follow the inputs.  Pixels whose maps are degenerate render finite values.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import nn

from ._checks import validate_choice
from .errors import RoughtorchError, ShapeError
from .patterns import real_sh
from .statistics import branchless_onb, safe_normalize

__all__ = [
    "Lights",
    "directional_lights",
    "point_lights",
    "shade",
    "render_lights",
    "render_sh",
    "render_equirect",
    "sh_irradiance",
    "equirect_directions",
    "mirror_quadrature",
    "Renderer",
    "model_params_from_maps",
    "specular_scale_from_maps",
    "render_inputs",
    "render_conditions",
    "pattern_sh_coefficients",
    "RH_BAND_FACTORS",
]

RH_BAND_FACTORS = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0)
"""Ramamoorthi-Hanrahan clamped-cosine SH band factors ``A_l``, l = 0, 1, 2."""


@dataclass
class Lights:
    """A set of ``L`` lights.

    Attributes:
        kind: ``"directional"`` or ``"point"``.
        vectors: ``(L, 3)`` directions toward the lights (directional) or positions (point), stage frame.
        intensity: ``(L, C)`` or ``(L, 1)``: irradiance at normal incidence (directional) or radiant
            intensity (point; irradiance = intensity / distance^2).

    Examples:
        >>> lights = Lights("directional", torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[1.0]]))
        >>> lights.kind, tuple(lights.vectors.shape), tuple(lights.intensity.shape)
        ('directional', (1, 3), (1, 1))
    """

    kind: str
    vectors: torch.Tensor
    intensity: torch.Tensor

    def __post_init__(self) -> None:
        if self.kind not in ("directional", "point"):
            raise RoughtorchError(f"Lights.kind: expected 'directional' or 'point', got {self.kind!r}")
        v = torch.as_tensor(self.vectors)
        if v.dim() == 1:
            v = v[None]
        if v.dim() != 2 or v.shape[-1] != 3:
            raise ShapeError(f"lights: expected (L, 3) vectors, got {tuple(v.shape)}")
        i = torch.as_tensor(self.intensity)
        if i.dim() == 0:
            i = i.reshape(1, 1).expand(v.shape[0], 1)
        elif i.dim() == 1:
            i = i[:, None] if i.shape[0] == v.shape[0] else i[None].expand(v.shape[0], -1)
        if i.dim() != 2 or i.shape[0] != v.shape[0]:
            raise ShapeError(f"lights: expected intensity (L, C) or (L, 1) for {v.shape[0]} lights, got {tuple(i.shape)}")
        self.vectors, self.intensity = v, i

    def incident(self, points: torch.Tensor | None, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Directions toward the lights ``(B, L, H, W, 3)`` and irradiance ``(B, L, Ci, H, W)``.

        Args:
            points: ``(B, 3, H, W)`` surface positions (required for point lights).
            like: a ``(B, *, H, W)`` tensor giving batch size, size, dtype and device.
        """
        B, _, H, W = like.shape
        vec = self.vectors.to(like)
        inten = self.intensity.to(like)
        if self.kind == "directional":
            d, _ = safe_normalize(vec)
            wi = d[None, :, None, None, :].expand(B, -1, H, W, 3)
            E = inten[None, :, :, None, None].expand(B, -1, -1, H, W)
            return wi, E
        if points is None:
            raise ShapeError("point lights: expected surface positions points (B, 3, H, W), got None")
        if points.dim() != 4 or points.shape[1] != 3 or points.shape[2:] != (H, W):
            raise ShapeError(f"points: expected (B, 3, {H}, {W}), got {tuple(points.shape)}")
        p = points.to(like).permute(0, 2, 3, 1)[:, None]  # (B, 1, H, W, 3)
        delta = vec[None, :, None, None, :] - p
        wi, dist = safe_normalize(delta)
        tiny = torch.finfo(like.dtype).tiny
        inv_d2 = 1.0 / (dist * dist).clamp_min(tiny)  # (B, L, H, W)
        E = inten[None, :, :, None, None] * inv_d2[:, :, None]
        return wi.expand(B, -1, H, W, 3), E.expand(B, -1, -1, H, W)


def directional_lights(directions, intensity=1.0) -> Lights:
    """Directional lights: ``directions`` ``(L, 3)`` toward the lights, irradiance ``(L, C)``/``(L,)``/scalar.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.zeros(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> [round(v, 6) for v in render_lights(maps, n, directional_lights([[0.0, 0.0, 1.0]])).flatten().tolist()]
        [0.159155, 0.159155, 0.159155]
    """
    d = torch.as_tensor(directions, dtype=torch.float64)
    return Lights("directional", d, torch.as_tensor(intensity, dtype=torch.float64))


def point_lights(positions, intensity=1.0) -> Lights:
    """Point lights at ``positions`` ``(L, 3)`` (stage units), radiant intensity ``(L, C)``/``(L,)``/scalar.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.zeros(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> lights = point_lights([[0.0, 0.0, 2.0]], 4.0)  # irradiance 4 / 2^2 = 1 at the origin
        >>> img = render_lights(maps, n, lights, points=torch.zeros(1, 3, 1, 1, dtype=f64))
        >>> [round(v, 6) for v in img.flatten().tolist()]  # rho_d / pi
        [0.159155, 0.159155, 0.159155]
    """
    p = torch.as_tensor(positions, dtype=torch.float64)
    return Lights("point", p, torch.as_tensor(intensity, dtype=torch.float64))


# ------------------------------------------------------------------------------------------ maps/params
def model_params_from_maps(maps: Mapping[str, torch.Tensor], model: str) -> dict[str, torch.Tensor]:
    """Model parameters ``{name: (B, 1, H, W)}`` from ``maps["brdf_<model>"]`` (channels in
    ``MODELS[model].params`` order) or from per-parameter maps ``maps[name]``.

    Examples:
        >>> maps = {"brdf_ward": torch.tensor([0.2, 0.1, 0.7], dtype=torch.float64).reshape(1, 3, 1, 1)}  # + rho_s
        >>> {k: v.flatten().tolist() for k, v in model_params_from_maps(maps, "ward").items()}
        {'alpha_u': [0.2], 'alpha_v': [0.1]}
    """
    from .brdf import MODELS

    info = MODELS.get(model)
    if info is None:
        validate_choice(model, MODELS, "model")
    key = f"brdf_{model}"
    if key in maps:
        t = maps[key]
        if t.dim() != 4 or t.shape[1] < len(info.params):
            raise ShapeError(f"{key}: expected (B, {len(info.params)}, H, W), got {tuple(t.shape)}")
        return {p: t[:, i : i + 1] for i, p in enumerate(info.params)}
    missing = [p for p in info.params if p not in maps]
    if missing:
        raise ShapeError(f"maps: expected {key} (B, {len(info.params)}, H, W) or maps named {info.params}")
    return {p: maps[p] for p in info.params}


def _lobe_scale(model: str, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """A per-pixel angular lobe width ``s`` (radians) for the quadrature, ``(B, 1, H, W)``."""
    vals = list(params.values())
    if model in ("blinn_phong", "ashikhmin_shirley"):
        # exponent n <-> Beckmann alpha = sqrt(2 / (n + 2)) (Walter et al. 2007)
        alphas = [torch.sqrt(2.0 / (v.detach().clamp_min(0.0) + 2.0)) for v in vals]
    elif vals:
        alphas = [v.detach().abs() for v in vals[:2]]
    else:
        return torch.ones(())
    a = alphas[0]
    for b in alphas[1:]:
        a = torch.minimum(a, b)
    return a.clamp(0.005, 1.0)


def _vec(maps_t: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` -> unit ``(B, H, W, 3)``."""
    v, _ = safe_normalize(maps_t.permute(0, 2, 3, 1))
    return v


def _check_img(x: torch.Tensor, name: str, channels: tuple[int, ...] | None = None) -> None:
    if not isinstance(x, torch.Tensor) or x.dim() != 4 or not torch.is_floating_point(x):
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ShapeError(f"{name}: expected a floating (B, C, H, W) tensor, got {got}")
    if channels is not None and x.shape[1] not in channels:
        raise ShapeError(f"{name}: expected {' or '.join(map(str, channels))} channels, got {x.shape[1]}")


def _diffuse_normals(maps: Mapping[str, torch.Tensor], C: int) -> torch.Tensor:
    """Per-channel diffuse normals ``(B, C, H, W, 3)`` from ``diffuse_normals`` (3C) or ``diffuse_normal`` (3)."""
    if "diffuse_normals" in maps and maps["diffuse_normals"].shape[1] == 3 * C:
        t = maps["diffuse_normals"]
        B, _, H, W = t.shape
        n = t.reshape(B, C, 3, H, W).permute(0, 1, 3, 4, 2)
        n, _ = safe_normalize(n)
        return n
    if "diffuse_normal" not in maps:
        raise ShapeError("maps: expected diffuse_normal (B, 3, H, W) or diffuse_normals (B, 3C, H, W)")
    _check_img(maps["diffuse_normal"], "diffuse_normal", (3,))
    return _vec(maps["diffuse_normal"])[:, None]


def specular_scale_from_maps(maps: Mapping[str, torch.Tensor], model: str) -> tuple[torch.Tensor, str]:
    """The specular scale ``rho_s`` the renderer multiplies the model BRDF by, and where it came from.

    ``rho_s`` is the model's own scale when ``brdf_<model>`` carries it (the channels after the parameters,
    written by ``roughtorch fit --model``: :func:`roughtorch.mapping.brdf_channels`); otherwise
    ``specular_albedo``, the lobe's zeroth moment ``M0 = rho_s a(v, roughness)``, which renders the highlight
    too dark by the model's directional albedo ``a`` (``a < 1``) -- the fallback is reported, not silent.

    Returns:
        ``(rho (B, 1|C, H, W), source)`` with ``source`` ``"model"`` or ``"specular_albedo (fallback: no model
        scale in brdf_<model>)"``.

    Examples:
        >>> brdf = torch.tensor([0.2, 0.1, 0.7]).reshape(1, 3, 1, 1)  # alpha_u, alpha_v, then rho_s
        >>> rho, source = specular_scale_from_maps({"brdf_ward": brdf}, "ward")
        >>> round(rho.item(), 6), source
        (0.7, 'model')
        >>> specular_scale_from_maps({"brdf_ward": torch.ones(1, 2, 1, 1), "specular_albedo": torch.ones(1, 1, 1, 1)},
        ...                          "ward")[1]
        'specular_albedo (fallback: no model scale in brdf_ward)'
    """
    from .brdf import MODELS

    key = f"brdf_{model}"
    if model in MODELS and model != "lambert" and key in maps:
        P = len(MODELS[model].params)
        t = maps[key]
        if isinstance(t, torch.Tensor) and t.dim() == 4 and t.shape[1] > P:
            return t[:, P:], "model"
    if "specular_albedo" not in maps:
        raise ShapeError(f"maps: missing 'specular_albedo' (B, C, H, W) and no specular scale in {key}")
    return maps["specular_albedo"], f"specular_albedo (fallback: no model scale in {key})"


def _inputs(maps: Mapping[str, torch.Tensor], view: torch.Tensor, model: str):
    for k in ("diffuse_albedo", "specular_normal"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r} (B, C, H, W)")
    rho_d = maps["diffuse_albedo"]
    rho_s, _ = specular_scale_from_maps(maps, model) if model != "lambert" else (maps.get(
        "specular_albedo", torch.zeros_like(rho_d[:, :1])), "")
    _check_img(rho_d, "diffuse_albedo")
    _check_img(rho_s, "specular scale")
    _check_img(maps["specular_normal"], "specular_normal", (3,))
    _check_img(view, "view", (3,))
    B, C, H, W = rho_d.shape
    if view.shape[2:] != (H, W) or view.shape[0] not in (1, B):
        raise ShapeError(f"view: expected ({B} or 1, 3, {H}, {W}), got {tuple(view.shape)}")
    if rho_s.shape[1] not in (1, C) or rho_s.shape[2:] != (H, W):
        raise ShapeError(f"specular scale: expected (B, 1 or {C}, {H}, {W}), got {tuple(rho_s.shape)}")
    v = _vec(view.to(rho_d)).expand(B, H, W, 3)
    nd = _diffuse_normals(maps, C)
    ns = _vec(maps["specular_normal"])
    t = _vec(maps["tangent"]) if "tangent" in maps and maps["tangent"] is not None else None
    if model == "lambert":
        params: dict[str, torch.Tensor] = {}
    else:
        params = model_params_from_maps(maps, model)
    return rho_d, rho_s, nd, ns, t, v, params


def render_inputs(maps: Mapping, model: str, device=None, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """The renderer's input dict from fitted maps (the one way to get the right specular scale).

    For training pipelines that compare renders with photographs (:class:`roughtorch.loss.ReconstructionLoss`):
    takes the maps of ``roughtorch fit --model M`` (a :class:`roughtorch.pipeline.FitResult`'s ``maps``
    (numpy ``(C, H, W)``) or torch ``(B, C, H, W)`` tensors, e.g. the output of
    :func:`roughtorch.mapping.apply_mapping`) and returns torch ``(B, C, H, W)`` maps for :func:`shade`,
    :func:`render_lights`, :func:`render_sh`, :func:`render_equirect` and :class:`Renderer`:

    * ``specular_normal`` and ``tangent``: the mapping's ``surface_normal`` and ``surface_tangent`` (the
      model's normal and tangent; the estimator's specular normal is the lobe's, tilted at oblique views);
      the estimator's own maps where no mapping was run;
    * ``brdf_<model>``: parameters and the model's specular scale (:func:`specular_scale_from_maps`);
    * ``diffuse_albedo``, ``diffuse_normal`` (or ``diffuse_normals``), ``specular_albedo``, ``mask`` as given.

    Raises:
        ShapeError: ``brdf_<model>`` or the diffuse maps missing.

    Example:
        >>> import torch
        >>> m = {"diffuse_albedo": torch.ones(1, 3, 2, 2), "diffuse_normal": torch.ones(1, 3, 2, 2),
        ...      "specular_normal": torch.ones(1, 3, 2, 2), "brdf_ward": torch.ones(1, 5, 2, 2)}
        >>> sorted(render_inputs(m, "ward"))
        ['brdf_ward', 'diffuse_albedo', 'diffuse_normal', 'specular_normal']
    """
    def tens(x):
        t = torch.as_tensor(x)
        t = t[None] if t.dim() == 3 else t
        return t.to(device=device, dtype=dtype) if torch.is_floating_point(t) else t.to(device=device)

    key = f"brdf_{model}"
    if model != "lambert" and key not in maps:
        raise ShapeError(f"maps: missing {key!r}: run roughtorch fit --model {model} (or roughtorch.mapping.apply_mapping)")
    out = {}
    for k in ("diffuse_albedo", "diffuse_normal", "diffuse_normals", "specular_albedo", "mask", key):
        if k in maps:
            out[k] = tens(maps[k])
    for dst, src in (("specular_normal", "surface_normal"), ("tangent", "surface_tangent")):
        if src in maps:
            out[dst] = tens(maps[src])
        elif dst in maps:
            out[dst] = tens(maps[dst])
    if "diffuse_albedo" not in out or not ({"diffuse_normal", "diffuse_normals"} & set(out)):
        raise ShapeError("maps: expected diffuse_albedo and diffuse_normal (B, 3, H, W) or diffuse_normals")
    if "specular_normal" not in out:
        raise ShapeError("maps: expected surface_normal or specular_normal (B, 3, H, W)")
    return out


def _specular_brdf(model: str, wi, wo, n, t, params, options) -> torch.Tensor:
    """``f_s`` for directions ``wi (B, K, H, W, 3)``; params ``(B, 1, H, W)`` broadcast over K."""
    from .brdf import evaluate

    if t is None:
        # an arbitrary tangent orthogonal to n (isotropic use), branch-free
        t, _ = branchless_onb(n)
    return evaluate(model, wi, wo[:, None], n[:, None], t[:, None], **{k: v[:, 0][:, None] for k, v in params.items()}, **options)


# ------------------------------------------------------------------------------------------ lights
def shade(
    maps: Mapping[str, torch.Tensor],
    view: torch.Tensor,
    wi: torch.Tensor,
    irradiance: torch.Tensor,
    model: str = "ward",
    options: Mapping | None = None,
) -> torch.Tensor:
    """Radiance for explicit per-pixel incident directions (module docstring equation).

    Args:
        maps: ``diffuse_albedo (B, C, H, W)``, ``diffuse_normal (B, 3, H, W)`` or ``diffuse_normals
            (B, 3C, H, W)`` (Ma et al. hybrid normals), ``specular_albedo (B, C|1, H, W)``,
            ``specular_normal (B, 3, H, W)``, optional ``tangent (B, 3, H, W)``, and the model parameters
            (``brdf_<model>`` or one map per parameter, see :func:`model_params_from_maps`).
        view: ``(B|1, 3, H, W)`` unit vectors toward the camera.
        wi: ``(B, L, H, W, 3)`` unit directions toward the lights.
        irradiance: ``(B, L, C|1, H, W)`` irradiance at normal incidence.
    Returns:
        ``(B, C, H, W)`` linear radiance.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.zeros(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> wi = torch.tensor([0.0, 0.6, 0.8], dtype=f64).reshape(1, 1, 1, 1, 3)  # one light, 36.9 deg off
        >>> img = shade(maps, n, wi, torch.ones(1, 1, 1, 1, 1, dtype=f64))
        >>> [round(v, 6) for v in img.flatten().tolist()]  # rho_d / pi * cos
        [0.127324, 0.127324, 0.127324]
    """
    rho_d, rho_s, nd, ns, t, v, params = _inputs(maps, view, model)
    opts = dict(options or {})
    # diffuse: (B, L, C, H, W)
    cos_d = (wi[:, :, None] * nd[:, None]).sum(-1).clamp_min(0.0)
    diff = (rho_d[:, None] / math.pi) * cos_d
    if model == "lambert":
        spec = torch.zeros_like(diff)
    else:
        f = _specular_brdf(model, wi, v, ns, t, params, opts)  # (B, L, H, W)
        cos_s = (wi * ns[:, None]).sum(-1).clamp_min(0.0)
        spec = rho_s[:, None] * (f * cos_s)[:, :, None]
    return (irradiance * (diff + spec)).sum(1)


def render_lights(
    maps: Mapping[str, torch.Tensor],
    view: torch.Tensor,
    lights: Lights,
    model: str = "ward",
    points: torch.Tensor | None = None,
    options: Mapping | None = None,
) -> torch.Tensor:
    """Render under directional or point lights; ``points (B, 3, H, W)`` surface positions for point lights.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.zeros(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> maps["specular_albedo"] = torch.ones(1, 1, 1, 1, dtype=f64)
        >>> img = render_lights(maps, n, directional_lights([[0.0, 0.0, 1.0]], [[1.0, 1.0, 1.0]]), "ward")
        >>> round(img[0, 0].item(), 4)  # rho_d / pi + Ward's peak 1 / (4 pi alpha^2) at normal incidence
        2.1486
    """
    like = maps["diffuse_albedo"]
    _check_img(like, "diffuse_albedo")
    wi, E = lights.incident(points, like)
    return shade(maps, view, wi, E, model, options)


# ------------------------------------------------------------------------------------------ quadrature
@lru_cache(maxsize=16)
def _gl01(n: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    x, w = np.polynomial.legendre.leggauss(n)
    return tuple(((x + 1) / 2).tolist()), tuple((w / 2).tolist())


def mirror_quadrature(
    normal: torch.Tensor, view: torch.Tensor, scale: torch.Tensor, n_radial: int = 24, n_azimuth: int = 32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes and weights over the hemisphere ``n . w > 0``, concentrated at the mirror direction.

    Args:
        normal, view: ``(B, H, W, 3)`` unit vectors; scale: ``(B, H, W)`` lobe width (radians, > 0).
    Returns:
        ``w (B, K, H, W, 3)`` directions and ``weight (B, K, H, W)`` (steradian), ``K = n_radial * n_azimuth``.

    Examples:
        >>> z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 1, 1, 3)
        >>> w, weight = mirror_quadrature(z, z, torch.full((1, 1, 1), 0.2, dtype=torch.float64))
        >>> tuple(w.shape), round(weight.sum().item() / (2 * math.pi), 9)  # the hemisphere's 2 pi
        ((1, 768, 1, 1, 3), 1.0)
    """
    dt, dev = normal.dtype, normal.device
    c = 2.0 * (normal * view).sum(-1, keepdim=True) * normal - view
    c, _ = safe_normalize(c)
    e1, e2 = branchless_onb(c)
    phi = (torch.arange(n_azimuth, dtype=torch.float64, device=dev) + 0.5) * (2 * math.pi / n_azimuth)
    cp, sp = torch.cos(phi).to(dt), torch.sin(phi).to(dt)
    d = cp[:, None, None, None, None] * e1[None] + sp[:, None, None, None, None] * e2[None]  # (A, B, H, W, 3)
    nc = (normal * c).sum(-1)
    nd = (normal[None] * d).sum(-1)  # (A, B, H, W)
    rho_h = math.pi / 2 + torch.atan2(nd, nc.expand_as(nd))
    gx, gw = _gl01(n_radial)
    u = torch.tensor(gx, dtype=torch.float64, device=dev).to(dt)
    wu = torch.tensor(gw, dtype=torch.float64, device=dev).to(dt)
    x = 1 - (1 - u) ** 2
    dxdu = 2 * (1 - u)
    s = scale.to(dt)[None, None]  # (1, 1, B, H, W)
    lam = torch.log1p(rho_h.clamp_min(0.0)[None] / s)  # (1, A, B, H, W)
    ex = torch.exp(lam * x[:, None, None, None, None])  # (R, A, B, H, W)
    rho = s * (ex - 1)
    drho = s * lam * ex * dxdu[:, None, None, None, None]
    weight = wu[:, None, None, None, None] * drho * torch.sin(rho) * (2 * math.pi / n_azimuth)
    w = torch.cos(rho)[..., None] * c[None, None] + torch.sin(rho)[..., None] * d[None]
    R, A = n_radial, n_azimuth
    B, H, W = scale.shape
    w = w.reshape(R * A, B, H, W, 3).transpose(0, 1)
    weight = weight.reshape(R * A, B, H, W).transpose(0, 1)
    return w, weight


def _specular_integral(maps, view, model, radiance_fn, n_radial, n_azimuth, options, lobe_scale=None):
    """``rho_s int L(w) f_s max(0, n_s . w) dw`` with ``radiance_fn(w (B, K, H, W, 3)) -> (B, K, C, H, W)``.

    The node placement uses ``lobe_scale`` (radians; default from the detached model parameters, so the
    nodes do not move with the parameters and the gradient is that of the fixed rule)."""
    rho_d, rho_s, nd, ns, t, v, params = _inputs(maps, view, model)
    if model == "lambert":
        return torch.zeros_like(rho_d)
    scale = _lobe_scale(model, params) if lobe_scale is None else torch.as_tensor(lobe_scale)
    scale = scale.to(rho_d)
    scale = (scale[:, 0] if scale.dim() == 4 else scale).expand(ns.shape[:3])
    w, wt = mirror_quadrature(ns, v, scale, n_radial, n_azimuth)
    f = _specular_brdf(model, w, v, ns, t, params, dict(options or {}))
    cos_s = (w * ns[:, None]).sum(-1).clamp_min(0.0)
    L = radiance_fn(w)
    return rho_s * (L * (f * cos_s * wt)[:, :, None]).sum(1)


# ------------------------------------------------------------------------------------------ SH environment
def sh_irradiance(sh: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """Ramamoorthi-Hanrahan irradiance ``E(n) = sum A_l L_lm Y_lm(n)``; sh ``(C, 9)``, normal ``(..., 3)`` -> ``(..., C)``.

    Examples:
        >>> f64 = torch.float64
        >>> sh = torch.zeros(3, 9, dtype=f64)
        >>> sh[:, 0] = 1 / 0.28209479177387814  # L(w) = 1 everywhere (Y_00 = 1 / sqrt(4 pi))
        >>> [round(v, 6) for v in sh_irradiance(sh, torch.tensor([0.0, 0.0, 1.0], dtype=f64)).tolist()]  # pi
        [3.141593, 3.141593, 3.141593]
    """
    A = torch.tensor([RH_BAND_FACTORS[0]] + [RH_BAND_FACTORS[1]] * 3 + [RH_BAND_FACTORS[2]] * 5, dtype=torch.float64)
    return real_sh(normal, 2) @ (sh * A.to(sh)).transpose(0, 1)


def _check_sh(sh: torch.Tensor, C: int, like: torch.Tensor) -> torch.Tensor:
    sh = torch.as_tensor(sh).to(like)
    if sh.dim() == 1:
        sh = sh[None]
    if sh.dim() != 2 or sh.shape[1] > 9 or sh.shape[1] not in (1, 4, 9) or sh.shape[0] not in (1, C):
        raise ShapeError(f"sh: expected (C or 1, 1|4|9) SH coefficients up to l = 2, got {tuple(sh.shape)}")
    return torch.nn.functional.pad(sh, (0, 9 - sh.shape[1]))


def render_sh(
    maps: Mapping[str, torch.Tensor],
    view: torch.Tensor,
    sh: torch.Tensor,
    model: str = "ward",
    n_radial: int = 24,
    n_azimuth: int = 32,
    options: Mapping | None = None,
    lobe_scale: float | torch.Tensor | None = None,
) -> torch.Tensor:
    """Render under a distant SH environment ``L(w) = sum_lm sh[c, lm] Y_lm(w)`` (l <= 2), ``(B, C, H, W)``.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.zeros(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> sh = torch.zeros(3, 9, dtype=f64)
        >>> sh[:, 0] = 1 / 0.28209479177387814  # L(w) = 1 everywhere (Y_00 = 1 / sqrt(4 pi))
        >>> round(render_sh(maps, n, sh)[0, 0].item(), 6)  # diffuse only: rho_d
        0.5
        >>> maps["specular_albedo"] = torch.ones(1, 1, 1, 1, dtype=f64)
        >>> round(render_sh(maps, n, sh)[0, 0].item(), 4)  # plus Ward's directional albedo (alpha 0.2)
        1.3949
    """
    diffuse, coeff = _sh_diffuse(maps, sh)

    def radiance(w: torch.Tensor) -> torch.Tensor:
        return (real_sh(w, 2) @ coeff.transpose(0, 1)).permute(0, 1, 4, 2, 3)  # (B, K, C, H, W)

    return diffuse + _specular_integral(maps, view, model, radiance, n_radial, n_azimuth, options, lobe_scale)


def _sh_diffuse(maps: Mapping[str, torch.Tensor], sh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The diffuse term of :func:`render_sh` ``(B, C, H, W)`` (Ramamoorthi-Hanrahan) and the ``(C, 9)``
    coefficients."""
    rho_d = maps["diffuse_albedo"]
    _check_img(rho_d, "diffuse_albedo")
    C = rho_d.shape[1]
    coeff = _check_sh(sh, C, rho_d)
    nd = _diffuse_normals(maps, C)  # (B, C|1, H, W, 3)
    coeff = coeff.expand(C, 9)
    E = sh_irradiance(coeff, nd)  # (B, Cn, H, W, C)
    E = E[:, 0].permute(0, 3, 1, 2) if nd.shape[1] == 1 else torch.diagonal(E, dim1=1, dim2=4).permute(0, 3, 1, 2)
    return rho_d / math.pi * E, coeff


def pattern_sh_coefficients(patterns, dtype=torch.float64) -> torch.Tensor:
    """SH coefficients ``(P, 9)`` of illumination patterns of degree <= 2 (every pattern of
    :mod:`roughtorch.patterns` is a quadratic ``w^T A w + b.w + c``, so it lies exactly in SH bands 0-2).

    Projection by Gauss-Legendre (8 nodes in ``cos theta``) x uniform (16 in ``phi``) quadrature, exact for
    polynomials of degree <= 15 on the sphere (the products here have degree <= 4).

    Examples:
        >>> from roughtorch.patterns import PatternSet
        >>> c = pattern_sh_coefficients(PatternSet.from_specs(["sh:0,0", "z"]))
        >>> tuple(c.shape), [round(v, 4) + 0.0 for v in c[1, :3].tolist()]  # (1 + z) / 2: Y_00 and Y_10 only
        ((2, 9), [1.7725, 0.0, 1.0233])
    """
    x, wx = np.polynomial.legendre.leggauss(8)
    ph = (np.arange(16) + 0.5) * 2 * math.pi / 16
    ct, p = np.meshgrid(x, ph, indexing="ij")
    st = np.sqrt(1 - ct ** 2)
    w = torch.as_tensor(np.stack([st * np.cos(p), st * np.sin(p), ct], -1).reshape(-1, 3), dtype=torch.float64)
    wt = torch.as_tensor((wx[:, None] * np.full(16, 2 * math.pi / 16)[None]).reshape(-1), dtype=torch.float64)
    vals = patterns(w)
    vals = vals if vals.shape[0] == len(patterns) else vals.transpose(0, 1)  # (P, N)
    return ((vals * wt) @ real_sh(w)).to(dtype)


def render_conditions(maps: Mapping[str, torch.Tensor], view: torch.Tensor, patterns, model: str,
                      emitter=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-render a capture's conditions: specular and diffuse responses ``(B, P, C, H, W)`` each.

    What a light-stage capture measures under each pattern ``P_k`` after polarization separation: the
    specular part ``int P_k(w) rho_s f_s(w, v) max(0, n_s.w) dw`` and the diffuse part, from the maps
    (:func:`render_inputs`).  Emitters: continuous (``None`` or ``ContinuousEmitter``; the pattern as an SH
    environment, :func:`pattern_sh_coefficients`, :func:`render_sh`) or an LED stage (``LEDEmitter``: one
    directional light per LED of irradiance ``P_k(d) weight``, :func:`render_lights`).  A cross-polarized
    image is the diffuse part, a parallel one diffuse + specular (ideal polarizers).

    Raises:
        RoughtorchError: another emitter (coverage cones are not band-limited: not supported).

    Examples:
        >>> from roughtorch.patterns import PatternSet
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.ones(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> spec, diff = render_conditions(maps, n, PatternSet.from_specs(["sh:0,0", "z"]), "ward")
        >>> tuple(spec.shape), round(spec[0, 0, 0].item(), 4), round(diff[0, 0, 0].item(), 4)  # Ward albedo; rho_d
        ((1, 2, 3, 1, 1), 0.8949, 0.5)
    """
    from .patterns import ContinuousEmitter, LEDEmitter

    like = maps["diffuse_albedo"]
    no_diffuse = dict(maps)
    no_diffuse["diffuse_albedo"] = torch.zeros_like(like)
    if emitter is None or isinstance(emitter, ContinuousEmitter):
        coeff = pattern_sh_coefficients(patterns).to(like)

        def render(mp, k):
            return render_sh(mp, view, coeff[k].reshape(1, 9).expand(like.shape[1], 9), model)

        def diffuse(k):
            return _sh_diffuse(maps, coeff[k].reshape(1, 9).expand(like.shape[1], 9))[0]
    elif isinstance(emitter, LEDEmitter):
        drive = emitter.drive(patterns).to(torch.float64) * emitter.weights.to(torch.float64).reshape(1, -1)

        def render(mp, k):
            return render_lights(mp, view, directional_lights(emitter.directions, drive[k]), model)

        def diffuse(k):
            return render_lights(maps, view, directional_lights(emitter.directions, drive[k]), "lambert")
    else:
        raise RoughtorchError(f"emitter: expected a continuous or LED emitter, got {type(emitter).__name__} "
                              "(coverage cones are not supported by render_conditions)")
    spec, diff = [], []
    for k in range(len(patterns)):  # a handful of conditions, each a full-image render
        spec.append(render(no_diffuse, k))
        diff.append(diffuse(k))
    return torch.stack(spec, 1), torch.stack(diff, 1)


# ------------------------------------------------------------------------------------------ equirect
def equirect_directions(n_theta: int, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Texel-centre directions of an ``n_theta x 2 n_theta`` equirect grid, exact solid angles, and uv.

    Row ``i`` spans polar angle ``[i, i+1] pi / n_theta`` from ``+z``; column ``j`` longitude
    ``[j, j+1] pi / n_theta`` from ``+x`` toward ``+y``.  Returns ``w (N, 3)``, ``dw (N,)`` (sum = 4 pi),
    ``uv (N, 2)`` in ``grid_sample`` coordinates of the map ([-1, 1], x = longitude, y = polar angle).

    Examples:
        >>> w, dw, uv = equirect_directions(8)  # 8 x 16 texels
        >>> tuple(w.shape), round(dw.sum().item() / (4 * math.pi), 12), tuple(uv.shape)
        ((128, 3), 1.0, (128, 2))
    """
    nt, nphi = n_theta, 2 * n_theta
    i = torch.arange(nt, dtype=torch.float64)
    j = torch.arange(nphi, dtype=torch.float64)
    t0, t1 = i * math.pi / nt, (i + 1) * math.pi / nt
    th = 0.5 * (t0 + t1)
    ph = (j + 0.5) * 2 * math.pi / nphi
    dw_row = (torch.cos(t0) - torch.cos(t1)) * (2 * math.pi / nphi)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    w = torch.stack([torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P), torch.cos(T)], -1).reshape(-1, 3)
    dw = dw_row[:, None].expand(nt, nphi).reshape(-1)
    uv = torch.stack([P / math.pi - 1.0, T / (math.pi / 2) - 1.0], -1).reshape(-1, 2)
    return w.to(dtype=dtype, device=device), dw.to(dtype=dtype, device=device), uv.to(dtype=dtype, device=device)


def _sample_equirect(env: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of ``env (C, He, We)`` at directions ``w (..., 3)`` -> ``(..., C)`` (wraps in longitude)."""
    C, He, We = env.shape
    x, y, z = w.unbind(-1)
    phi = torch.remainder(torch.atan2(y, x), 2 * math.pi)
    theta = torch.acos(z.clamp(-1.0, 1.0))
    # pad one column on each side for wrap-around, then align texel centres
    padded = torch.cat([env[:, :, -1:], env, env[:, :, :1]], dim=2)
    gx = ((phi / (2 * math.pi)) * We + 1.0) / (We + 2) * 2 - 1
    gy = (theta / math.pi) * 2 - 1
    grid = torch.stack([gx, gy], -1).reshape(1, -1, 1, 2)
    out = torch.nn.functional.grid_sample(padded[None], grid.to(env), mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, :, 0].transpose(0, 1).reshape(*w.shape[:-1], C)


def render_equirect(
    maps: Mapping[str, torch.Tensor],
    view: torch.Tensor,
    env: torch.Tensor,
    model: str = "ward",
    n_theta: int = 32,
    n_radial: int = 24,
    n_azimuth: int = 32,
    options: Mapping | None = None,
    lobe_scale: float | torch.Tensor | None = None,
) -> torch.Tensor:
    """Render under an equirectangular environment ``env (C|1, He, We)`` (module docstring), ``(B, C, H, W)``.

    Diffuse: stratified ``n_theta x 2 n_theta`` grid (texel centres, exact solid angles).  Specular: the
    mirror-centred quadrature with the map sampled bilinearly at its nodes.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.ones(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> maps["specular_albedo"] = torch.zeros(1, 1, 1, 1, dtype=f64)
        >>> round(render_equirect(maps, n, torch.ones(3, 8, 16, dtype=f64))[0, 0].item(), 3)  # rho_d (coarse env)
        0.501
    """
    rho_d = maps["diffuse_albedo"]
    _check_img(rho_d, "diffuse_albedo")
    if not isinstance(env, torch.Tensor) or env.dim() != 3:
        raise ShapeError(f"env: expected an equirectangular map (C, He, We), got {getattr(env, 'shape', type(env))}")
    B, C, H, W = rho_d.shape
    env = env.to(rho_d)
    if env.shape[0] not in (1, C):
        raise ShapeError(f"env: expected 1 or {C} channels, got {env.shape[0]}")
    env = env.expand(C, -1, -1)
    dirs, dw, _ = equirect_directions(n_theta, rho_d.dtype, rho_d.device)
    Lg = _sample_equirect(env, dirs)  # (N, C)
    nd = _diffuse_normals(maps, C)  # (B, Cn, H, W, 3)
    cos = (nd[..., None, :] * dirs).sum(-1).clamp_min(0.0)  # (B, Cn, H, W, N)
    E = torch.einsum("bchwn,n,nk->bchwk", cos, dw, Lg)  # (B, Cn, H, W, C)
    if nd.shape[1] == 1:
        E = E[:, 0].permute(0, 3, 1, 2)
    else:
        E = torch.diagonal(E, dim1=1, dim2=4).permute(0, 3, 1, 2)
    diffuse = rho_d / math.pi * E

    def radiance(w: torch.Tensor) -> torch.Tensor:
        return _sample_equirect(env, w).permute(0, 1, 4, 2, 3)

    return diffuse + _specular_integral(maps, view, model, radiance, n_radial, n_azimuth, options, lobe_scale)


class Renderer(nn.Module):
    """Module form: ``Renderer(model)(maps, view, lights=..., sh=..., env=..., points=...)`` -> ``(B, C, H, W)``.

    Exactly one of ``lights`` (:class:`Lights`), ``sh`` (``(C, 9)``) or ``env`` (``(C, He, We)``) is given.

    Examples:
        >>> f64 = torch.float64
        >>> n = torch.tensor([0.0, 0.0, 1.0], dtype=f64).reshape(1, 3, 1, 1)  # one pixel facing the camera
        >>> maps = {"diffuse_albedo": torch.full((1, 3, 1, 1), 0.5, dtype=f64), "diffuse_normal": n,
        ...         "specular_normal": n, "specular_albedo": torch.ones(1, 1, 1, 1, dtype=f64),
        ...         "tangent": torch.tensor([1.0, 0.0, 0.0], dtype=f64).reshape(1, 3, 1, 1),
        ...         "brdf_ward": torch.full((1, 2, 1, 1), 0.2, dtype=f64)}
        >>> r = Renderer("ward")
        >>> maps["specular_albedo"] = torch.zeros(1, 1, 1, 1, dtype=f64)
        >>> round(r(maps, n, lights=directional_lights([[0.0, 0.0, 1.0]]))[0, 0].item(), 6)  # rho_d / pi
        0.159155
    """

    def __init__(self, model: str = "ward", n_radial: int = 24, n_azimuth: int = 32, n_theta: int = 32) -> None:
        super().__init__()
        self.model = model
        self.n_radial, self.n_azimuth, self.n_theta = n_radial, n_azimuth, n_theta

    def forward(self, maps, view, lights: Lights | None = None, sh=None, env=None, points=None) -> torch.Tensor:
        given = [x is not None for x in (lights, sh, env)]
        if sum(given) != 1:
            raise RoughtorchError("Renderer: expected exactly one of lights, sh, env")
        if lights is not None:
            return render_lights(maps, view, lights, self.model, points)
        if sh is not None:
            return render_sh(maps, view, sh, self.model, self.n_radial, self.n_azimuth)
        return render_equirect(maps, view, env, self.model, self.n_theta, self.n_radial, self.n_azimuth)
