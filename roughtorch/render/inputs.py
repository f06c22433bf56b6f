"""Renderer inputs from reflectance maps: model parameters, the specular scale, checked per-pixel vectors.

:func:`render_inputs` turns fitted maps (``roughtorch fit --model``) into the renderer's maps;
:func:`shading_inputs` reads those into the per-pixel quantities every illumination is rendered from
(albedos, Ma et al. 2007 hybrid normals -- per-channel diffuse normals and one specular normal --, tangent,
view, model parameters).  Images ``(B, C, H, W)``; the per-pixel vectors it returns have their 3 last.

References:
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch

from .._checks import validate_choice
from ..errors import ShapeError
from ..statistics import safe_normalize

__all__ = ["model_params_from_maps", "specular_scale_from_maps", "render_inputs", "check_image", "diffuse_normals",
           "shading_inputs"]


def model_params_from_maps(maps: Mapping[str, torch.Tensor], model: str) -> dict[str, torch.Tensor]:
    """Model parameters ``{name: (B, 1, H, W)}`` from ``maps["brdf_<model>"]`` (channels in
    ``MODELS[model].params`` order) or from per-parameter maps ``maps[name]``.

    Examples:
        >>> maps = {"brdf_ward": torch.tensor([0.2, 0.1, 0.7], dtype=torch.float64).reshape(1, 3, 1, 1)}  # + rho_s
        >>> {k: v.flatten().tolist() for k, v in model_params_from_maps(maps, "ward").items()}
        {'alpha_u': [0.2], 'alpha_v': [0.1]}
    """
    from ..brdf import MODELS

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
    from ..brdf import MODELS

    key = f"brdf_{model}"
    if model in MODELS and model != "lambert" and key in maps:
        P = len(MODELS[model].params)
        t = maps[key]
        if isinstance(t, torch.Tensor) and t.dim() == 4 and t.shape[1] > P:
            return t[:, P:], "model"
    if "specular_albedo" not in maps:
        raise ShapeError(f"maps: missing 'specular_albedo' (B, C, H, W) and no specular scale in {key}")
    return maps["specular_albedo"], f"specular_albedo (fallback: no model scale in {key})"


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


def _vec(maps_t: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` -> unit ``(B, H, W, 3)``."""
    v, _ = safe_normalize(maps_t.permute(0, 2, 3, 1))
    return v


def check_image(x: torch.Tensor, name: str, channels: tuple[int, ...] | None = None) -> None:
    """Check that map ``name`` is a floating ``(B, C, H, W)`` tensor with ``C`` in ``channels`` (any if None).

    Raises:
        ShapeError: naming the map and what was expected.

    Examples:
        >>> check_image(torch.zeros(1, 3, 2, 2), "diffuse_normal", (3,))  # passes
        >>> check_image(torch.zeros(1, 2, 2, 2), "diffuse_normal", (3,))
        Traceback (most recent call last):
        ...
        roughtorch.errors.ShapeError: diffuse_normal: expected 3 channels, got 2
    """
    if not isinstance(x, torch.Tensor) or x.dim() != 4 or not torch.is_floating_point(x):
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ShapeError(f"{name}: expected a floating (B, C, H, W) tensor, got {got}")
    if channels is not None and x.shape[1] not in channels:
        raise ShapeError(f"{name}: expected {' or '.join(map(str, channels))} channels, got {x.shape[1]}")


def diffuse_normals(maps: Mapping[str, torch.Tensor], C: int) -> torch.Tensor:
    """Unit diffuse normals, per-pixel vectors last: ``(B, C, H, W, 3)`` from ``diffuse_normals`` ``(B, 3C, H, W)``
    (one normal per colour channel, Ma et al. 2007 hybrid normals) or ``(B, 1, H, W, 3)`` from
    ``diffuse_normal`` ``(B, 3, H, W)``.

    Examples:
        >>> n = diffuse_normals({"diffuse_normal": torch.tensor([0.0, 0.0, 2.0]).reshape(1, 3, 1, 1)}, 3)
        >>> tuple(n.shape), n.flatten().tolist()
        ((1, 1, 1, 1, 3), [0.0, 0.0, 1.0])
    """
    if "diffuse_normals" in maps and maps["diffuse_normals"].shape[1] == 3 * C:
        t = maps["diffuse_normals"]
        B, _, H, W = t.shape
        n = t.reshape(B, C, 3, H, W).permute(0, 1, 3, 4, 2)
        n, _ = safe_normalize(n)
        return n
    if "diffuse_normal" not in maps:
        raise ShapeError("maps: expected diffuse_normal (B, 3, H, W) or diffuse_normals (B, 3C, H, W)")
    check_image(maps["diffuse_normal"], "diffuse_normal", (3,))
    return _vec(maps["diffuse_normal"])[:, None]


def shading_inputs(maps: Mapping[str, torch.Tensor], view: torch.Tensor, model: str) -> tuple:
    """The checked per-pixel quantities every illumination is rendered from.

    Args:
        maps: renderer maps (:func:`roughtorch.render.shade` lists them).
        view: ``(B|1, 3, H, W)`` vectors toward the camera.
        model: a :data:`roughtorch.brdf.MODELS` name (``"lambert"``: no specular term).
    Returns:
        ``(rho_d (B, C, H, W), rho_s (B, 1|C, H, W), nd (B, C|1, H, W, 3), ns (B, H, W, 3), t (B, H, W, 3) or
        None, v (B, H, W, 3), params {name: (B, 1, H, W)})``: albedos, unit diffuse and specular normals,
        tangent, view, model parameters (:func:`model_params_from_maps`).

    Raises:
        ShapeError: a map missing or of the wrong shape.

    Examples:
        >>> from roughtorch.examples import example_maps
        >>> maps = example_maps(specular_albedo=1.0)
        >>> rho_d, rho_s, nd, ns, t, v, params = shading_inputs(maps, maps["specular_normal"], "ward")
        >>> tuple(nd.shape), tuple(ns.shape), sorted(params)
        ((1, 1, 1, 1, 3), (1, 1, 1, 3), ['alpha_u', 'alpha_v'])
    """
    for k in ("diffuse_albedo", "specular_normal"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r} (B, C, H, W)")
    rho_d = maps["diffuse_albedo"]
    rho_s, _ = specular_scale_from_maps(maps, model) if model != "lambert" else (maps.get(
        "specular_albedo", torch.zeros_like(rho_d[:, :1])), "")
    check_image(rho_d, "diffuse_albedo")
    check_image(rho_s, "specular scale")
    check_image(maps["specular_normal"], "specular_normal", (3,))
    check_image(view, "view", (3,))
    B, C, H, W = rho_d.shape
    if view.shape[2:] != (H, W) or view.shape[0] not in (1, B):
        raise ShapeError(f"view: expected ({B} or 1, 3, {H}, {W}), got {tuple(view.shape)}")
    if rho_s.shape[1] not in (1, C) or rho_s.shape[2:] != (H, W):
        raise ShapeError(f"specular scale: expected (B, 1 or {C}, {H}, {W}), got {tuple(rho_s.shape)}")
    v = _vec(view.to(rho_d)).expand(B, H, W, 3)
    nd = diffuse_normals(maps, C)
    ns = _vec(maps["specular_normal"])
    t = _vec(maps["tangent"]) if "tangent" in maps and maps["tangent"] is not None else None
    if model == "lambert":
        params: dict[str, torch.Tensor] = {}
    else:
        params = model_params_from_maps(maps, model)
    return rho_d, rho_s, nd, ns, t, v, params
