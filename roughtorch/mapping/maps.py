"""Image-level mapping: the estimator's maps to a BRDF model's parameters, surface normal and tangent.

:func:`measured_covariance` rebuilds the measured 2x2 lobe covariance from ``sigma_u``, ``sigma_v`` and the
``tangent`` (or ``lobe_axis``) map; :func:`map_pixels` inverts it per pixel (flat tensors, exportable);
:func:`apply_mapping` does the same on ``(B, C, H, W)`` maps.  The estimator's default tangent is the lobe's
major axis pulled back through the mirror reflection (:func:`roughtorch.statistics.halfvector_tangent`);
inverting that pull-back has two roots where the lobe's foreshortening rivals its anisotropy.  Both are
inverted and the one whose corrected normal agrees with the diffuse normal (Ma et al. 2007) is kept; a
``lobe_axis`` map (the w-space major axis) removes the ambiguity altogether.  On stage tables a pixel is
*unresolved* (flag, never a confident wrong number) where the measured minor sigma is below what the layout
resolves (paper §5.3) or the orientation spread at the solution exceeds ``max_spread``.

References:
    Ghosh et al. 2009, §5.2-5.3; Ma et al. 2007, "Rapid acquisition of specular and diffuse normal maps from
    polarized spherical gradient illumination".
"""
from __future__ import annotations

import math

import torch

from ..errors import RoughtorchError, ShapeError
from ..statistics import branchless_onb, cross, safe_normalize, sign_normalize_axis
from .build import get_table
from .frames import measured_frame
from .invert import invert
from .table import (
    SCALE_NAMES,
    MappingReason,
    MappingTable,
    check_model,
    model_parameters,
)

__all__ = [
    "apply_mapping",
    "image_to_pixels",
    "map_pixels",
    "measured_covariance",
    "parameter_rows",
    "pixels_to_image",
]


# long: the two tangent conventions of one exportable per-pixel formula; 32-line docstring with an Example
def measured_covariance(
    r: torch.Tensor,
    ns: torch.Tensor,
    v: torch.Tensor,
    tangent: torch.Tensor,
    sigma_u: torch.Tensor,
    sigma_v: torch.Tensor,
    convention: str = "halfvector",
    lobe_axis: torch.Tensor | None = None,
    both: bool = False,
):
    """The w-space 2x2 covariance ``(c_pp, c_ps, c_ss)`` in :func:`measured_frame` from the estimator's maps.

    ``sigma_u, sigma_v`` are its eigenvalues' square roots; its axes come from (in order of preference):

    * ``lobe_axis`` ``(N, 3)``: the w-space major axis itself;
    * ``convention="projection"``: ``tangent`` is that axis projected along ``n_s`` onto the plane
      orthogonal to ``n_s`` (paper §5.2), so the axis is the vector orthogonal to ``r`` projecting onto it;
    * ``convention="halfvector"``: ``tangent`` is the major axis of ``H = L^-1 S L^-T`` with
      ``L u = 2 (v.n_s) u + 2 (v.u) n_s`` (:func:`roughtorch.statistics.halfvector_tangent`).  With
      ``x = L t``, ``y = L (n_s x t)``, ``S = h1 x x^T + h2 y y^T`` and ``tr S``, ``det S`` fixed by the sigmas,
      ``h1`` solves ``X h1^2 - T h1 + D Y / G = 0`` (``X = |x|^2``, ``Y = |y|^2``, ``G = det[x y]^2``,
      ``T = su^2 + sv^2``, ``D = su^2 sv^2``).  The root with ``h1 >= h2`` is taken; where both qualify (the
      lobe's foreshortening rivals its anisotropy) the data are ambiguous: the less anisotropic ``H`` comes
      first, and with ``both=True`` the result is ``(first, second, ambiguous)`` so the caller can decide (in
      :func:`apply_mapping`: the candidate whose corrected normal is closer to the diffuse normal).

    Examples:
        >>> from roughtorch.examples import example_lobe_rows
        >>> r, ns, z, t, su, sv = example_lobe_rows()  # isotropic Ward, alpha 0.2, seen along the normal z
        >>> cpp, cps, css = measured_covariance(r, ns, z, t, su, sv)
        >>> round(float(cpp), 4), abs(round(float(cps), 12)), round(float(css), 4)  # isotropic: sigma^2 twice
        (0.0628, 0.0, 0.0628)
    """
    ep, es = measured_frame(ns, v, r)
    su2, sv2 = sigma_u * sigma_u, sigma_v * sigma_v
    if lobe_axis is not None or convention == "projection":
        if lobe_axis is not None:
            a = lobe_axis
        else:
            nsr = (ns * r).sum(-1, keepdim=True)
            ok = nsr.abs() > 1e-3
            a = tangent - (tangent * r).sum(-1, keepdim=True) / torch.where(ok, nsr, torch.ones_like(nsr)) * ns
        a = a - (a * r).sum(-1, keepdim=True) * r
        a, alen = safe_normalize(a)
        fb, _ = branchless_onb(r)
        a = torch.where((alen > 0)[..., None], a, fb)
        b = cross(r, a)
        ca, cb = (ep * a).sum(-1), (es * a).sum(-1)
        da, db = (ep * b).sum(-1), (es * b).sum(-1)
        c = (su2 * ca * ca + sv2 * da * da, su2 * ca * cb + sv2 * da * db, su2 * cb * cb + sv2 * db * db)
        return (c, c, torch.zeros_like(su2, dtype=torch.bool)) if both else c
    if convention != "halfvector":
        raise RoughtorchError(f"tangent_convention: expected 'halfvector' or 'projection', got {convention!r}")
    t = tangent - (tangent * ns).sum(-1, keepdim=True) * ns
    t, tl = safe_normalize(t)
    fb, _ = branchless_onb(ns)
    t = torch.where((tl > 0)[..., None], t, fb)
    bt = cross(ns, t)
    vn = (v * ns).sum(-1, keepdim=True)
    x = 2 * vn * t + 2 * (v * t).sum(-1, keepdim=True) * ns
    y = 2 * vn * bt + 2 * (v * bt).sum(-1, keepdim=True) * ns
    xp, xs = (x * ep).sum(-1), (x * es).sum(-1)
    yp, ys = (y * ep).sum(-1), (y * es).sum(-1)
    tiny = torch.finfo(x.dtype).tiny
    X = (xp * xp + xs * xs).clamp_min(tiny)
    Y = (yp * yp + ys * ys).clamp_min(tiny)
    G = ((xp * ys - xs * yp) ** 2).clamp_min(tiny)
    T, D = su2 + sv2, su2 * sv2
    disc = (T * T - 4 * X * Y * D / G).clamp_min(0.0)
    sq = torch.sqrt(disc)
    h1p, h1m = (T + sq) / (2 * X), ((T - sq) / (2 * X)).clamp_min(tiny)
    h2p, h2m = (T - h1p * X) / Y, (T - h1m * X) / Y
    okp = (h1p >= h2p) & (h2p >= 0)
    okm = (h1m >= h2m) & (h2m >= 0)
    rp, rm = h2p / h1p.clamp_min(tiny), h2m / h1m.clamp_min(tiny)
    use_m = okm & (~okp | (rm > rp))  # ambiguous: the less anisotropic H first

    def cov(h1, h2):
        h2 = h2.clamp_min(0.0)
        return h1 * xp * xp + h2 * yp * yp, h1 * xp * xs + h2 * yp * ys, h1 * xs * xs + h2 * ys * ys

    first = cov(torch.where(use_m, h1m, h1p), torch.where(use_m, h2m, h2p))
    if not both:
        return first
    return first, cov(torch.where(use_m, h1p, h1m), torch.where(use_m, h2p, h2m)), okp & okm


def _img_vec(x: torch.Tensor) -> torch.Tensor:
    v, _ = safe_normalize(x.permute(0, 2, 3, 1))
    return v


def _select(pick: torch.Tensor, a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per pixel ``b`` where ``pick (N,)`` else ``a`` (dicts of ``(N, ...)`` tensors)."""
    return {k: torch.where(pick.reshape(pick.shape + (1,) * (x.dim() - 1)), b[k], x) for k, x in a.items()}


# long: the table look-up and inversion of one batch of pixels; 33-line docstring with an Example
def map_pixels(
    table: MappingTable,
    r: torch.Tensor,
    ns: torch.Tensor,
    v: torch.Tensor,
    tangent: torch.Tensor,
    sigma_u: torch.Tensor,
    sigma_v: torch.Tensor,
    lobe_axis: torch.Tensor | None = None,
    input_mask: torch.Tensor | None = None,
    diffuse_normal: torch.Tensor | None = None,
    iterations: int = 10,
    max_spread: float = 0.05,
    max_residual: float = 0.02,
    tangent_convention: str = "halfvector",
) -> dict[str, torch.Tensor]:
    """The per-pixel mapping on flat ``(N, ...)`` tensors (the body of :func:`apply_mapping` and
    :class:`MappingModule`; fixed iteration count, no data-dependent control flow).

    Args:
        r, ns, v: ``(N, 3)`` unit reflection vector, specular normal and view vector.
        tangent: ``(N, 3)`` the estimator's tangent (a zero vector: no tangent measured).
        sigma_u, sigma_v: ``(N,)`` measured sigmas.
        lobe_axis: ``(N, 3)`` the w-space major axis (the estimator's ``lobe_axis``); where it is non-zero it
            fixes the covariance's axes exactly, elsewhere ``tangent`` (``tangent_convention``) is used.
        input_mask: ``(N,)`` the estimator's mask (> 0: valid).
        diffuse_normal: ``(N, 3)``, used only where ``tangent`` must be inverted without a lobe axis: it
            breaks the half-vector pull-back's ambiguity (:func:`measured_covariance`).
    Returns:
        ``a_u, a_v (N,)``, ``normal, tangent (N, 3)`` (tangent: the measured one where none was inverted),
        ``reason (N,)`` int32 (:class:`MappingReason`), ``confident (N,)`` bool, ``residual``,
        ``albedo_factor (N,)``.

    Examples:
        >>> from roughtorch.examples import example_lobe_rows
        >>> r, ns, z, t, su, sv = example_lobe_rows()  # isotropic Ward, alpha 0.2, seen along the normal z
        >>> out = map_pixels(get_table("ward"), r, ns, z, t, su, sv)
        >>> round(float(out["a_u"]), 2), round(float(out["a_v"]), 2), bool(out["confident"])
        (0.2, 0.2, True)
    """
    has_t = (tangent * tangent).sum(-1) > 0.25
    tn, _ = safe_normalize(tangent)
    iso = ~has_t
    c1, c2, amb = measured_covariance(r, ns, v, tn, sigma_u, sigma_v, tangent_convention, both=True)
    has_axis = None
    if lobe_axis is not None:
        has_axis = (lobe_axis * lobe_axis).sum(-1) > 0.25
        ca = measured_covariance(r, ns, v, tn, sigma_u, sigma_v, tangent_convention, lobe_axis)
        c1 = tuple(torch.where(has_axis, a, b) for a, b in zip(ca, c1))
        iso = iso & ~has_axis
    out = invert(table, r, ns, c1, v, isotropic=iso, iterations=iterations)
    if tangent_convention == "halfvector" and diffuse_normal is not None and not table.isotropic:
        # Fallback where no lobe axis is given: the pull-back is ambiguous where the lobe's foreshortening
        # rivals its anisotropy and both candidates reproduce the estimator's maps; the candidate whose
        # corrected normal agrees with the diffuse normal (Ma et al. 2007: an independent estimate) wins.
        nd, _ = safe_normalize(diffuse_normal)
        alt = invert(table, r, ns, c2, v, isotropic=iso, iterations=iterations)
        has_d = (nd * nd).sum(-1) > 0.25
        pick = amb & has_d & ((alt["normal"] * nd).sum(-1) > (out["normal"] * nd).sum(-1))
        pick = pick & (alt["residual"] <= max_residual)
        if has_axis is not None:
            pick = pick & ~has_axis
        out = _select(pick, out, alt)
    i32 = torch.int32
    reason = torch.zeros_like(sigma_u, dtype=i32)
    if input_mask is not None:
        reason = reason + (input_mask <= 0).to(i32) * int(MappingReason.INPUT_MASKED)
    amin, amax = float(math.exp(table.axes[0][0])), float(math.exp(table.axes[0][-1]))
    oot = (out["a_u"] > amax * 1.001) | (out["a_v"] < amin * 0.999) | (out["theta"] > float(table.axes[3][-1]))
    if not table.isotropic:
        oot = oot | ((out["q"] < float(table.axes[1][0]) * 0.999) & ~iso)
    reason = reason + oot.to(i32) * int(MappingReason.OUT_OF_TABLE)
    reason = reason + (~(out["residual"] <= max_residual)).to(i32) * int(MappingReason.NOT_CONVERGED)
    if table.emitter == "leds":
        unres = (sigma_v < table.sigma_floor) | (out["spread"] > max_spread)
        reason = reason + unres.to(i32) * int(MappingReason.UNRESOLVED_BY_LAYOUT)
    if not table.isotropic:
        reason = reason + iso.to(i32) * int(MappingReason.NO_TANGENT)
    confident = (reason == 0) | (reason == int(MappingReason.NO_TANGENT))
    tan_out = torch.where(iso[..., None], sign_normalize_axis(tn), out["tangent"])
    return {"a_u": out["a_u"], "a_v": out["a_v"], "normal": out["normal"], "tangent": tan_out, "reason": reason,
            "confident": confident, "residual": out["residual"], "albedo_factor": out["albedo_factor"]}


def pixels_to_image(x: torch.Tensor, B: int, H: int, W: int, dtype: torch.dtype) -> torch.Tensor:
    """Flat ``(B*H*W, K)`` (or ``(B*H*W,)``) per-pixel values to a ``(B, K, H, W)`` image of ``dtype``, with
    non-finite values replaced by 0 (outputs never carry NaN/Inf).

    Examples:
        >>> rows = torch.tensor([[0.0, 3.0], [1.0, float("nan")], [2.0, 5.0]])  # 3 pixels, 2 channels
        >>> pixels_to_image(rows, 1, 1, 3, torch.float32).tolist()
        [[[[0.0, 1.0, 2.0]], [[3.0, 0.0, 5.0]]]]
    """
    x = x.reshape(B * H * W, -1)
    x = torch.where(torch.isfinite(x), x, torch.zeros_like(x))
    return x.reshape(B, H, W, x.shape[-1]).permute(0, 3, 1, 2).to(dtype)


def image_to_pixels(x: torch.Tensor, B: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A ``(B|1, K, H, W)`` image to flat ``(B*H*W, K)`` rows (broadcast over the batch).

    Examples:
        >>> image_to_pixels(torch.arange(6.0).reshape(1, 2, 1, 3), 2).shape  # batch 2: the image broadcast
        torch.Size([6, 2])
    """
    _, K, H, W = x.shape
    x = x if dtype is None else x.to(dtype)
    return x.permute(0, 2, 3, 1).expand(B, H, W, K).reshape(-1, K)


def apply_mapping(
    maps: dict[str, torch.Tensor],
    view: torch.Tensor,
    model: str,
    table: MappingTable | None = None,
    iterations: int = 10,
    max_spread: float = 0.05,
    max_residual: float = 0.02,
    tangent_convention: str = "halfvector",
) -> dict[str, torch.Tensor]:
    """Add model parameters, corrected normals and tangents to the estimator's maps.

    Args:
        maps: the estimator's dict (``reflection``, ``specular_normal``, ``roughness`` (sigma_u, sigma_v),
            ``tangent``, ``mask``, and for the full method ``lobe_axis``; ``(B, C, H, W)``).
        view: ``(B|1, 3, H, W)`` unit vectors toward the camera.
        model: one of :data:`MAPPED_MODELS`.
        table: a :class:`MappingTable` (default: the shipped continuous-emitter table of ``model``).
        tangent_convention: how the estimator's ``tangent`` map was made (see :func:`measured_covariance`):
            ``"halfvector"`` (the estimator's default) or ``"projection"``.  Where a ``lobe_axis`` map is
            present and non-zero it is used instead (exact, no ambiguity); elsewhere the half-vector
            pull-back's ambiguity is broken by ``diffuse_normal`` when present.
    Returns:
        A new dict: the input maps plus ``brdf_<model>`` ``(B, P, H, W)`` (channels
        ``MODELS[model].params``; with a ``specular_albedo (B, C, H, W)`` in ``maps``, ``(B, P + C, H, W)``:
        then the model's specular scale per channel, :func:`specular_scale`, names :func:`brdf_channels`), ``surface_normal`` and ``surface_tangent`` ``(B, 3, H, W)``,
        ``mapping_reason`` ``(B, 1, H, W)`` int32 (:class:`MappingReason`), ``mapping_mask`` ``(B, 1, H, W)``
        (1 where the mapping is confident), ``mapping_residual`` and ``lobe_albedo`` ``(B, 1, H, W)``.
        Unconfident pixels keep finite values.

    Examples:
        >>> from roughtorch.examples import example_lobe_maps
        >>> maps, view = example_lobe_maps()  # isotropic Ward, alpha 0.2, seen along the normal: exact moments
        >>> out = apply_mapping(maps, view, "ward")  # the shipped continuous-emitter table
        >>> [round(v, 2) for v in out["brdf_ward"].flatten().tolist()]  # alpha_u, alpha_v, rho_s (specular scale)
        [0.2, 0.2, 1.0]
        >>> [round(v, 6) + 0.0 for v in out["surface_normal"].flatten().tolist()], out["mapping_mask"].item()
        ([0.0, 0.0, 1.0], 1.0)
    """
    check_model(model)
    if tangent_convention not in ("halfvector", "projection"):
        raise RoughtorchError(f"tangent_convention: expected 'halfvector' or 'projection', got {tangent_convention!r}")
    table = table if table is not None else get_table(model)
    if table.model != model:
        raise RoughtorchError(f"table: built for {table.model!r}, expected {model!r}")
    B, H, W = _check_maps(maps, view)
    rough = maps["roughness"]
    dt = rough.dtype
    work = torch.float64 if dt == torch.float64 else torch.float32
    r = _img_vec(maps["reflection"].to(work)).reshape(-1, 3)
    ns = _img_vec(maps["specular_normal"].to(work)).reshape(-1, 3)
    v = _img_vec(view.to(work)).expand(B, H, W, 3).reshape(-1, 3)
    opt = {k: image_to_pixels(maps[k], B, work) for k in ("lobe_axis", "diffuse_normal") if k in maps}
    out = map_pixels(
        table, r, ns, v, image_to_pixels(maps["tangent"], B, work), rough[:, 0].to(work).reshape(-1),
        rough[:, 1].to(work).reshape(-1), lobe_axis=opt.get("lobe_axis"),
        input_mask=maps["mask"][:, 0].reshape(-1) if "mask" in maps else None,
        diffuse_normal=opt.get("diffuse_normal"), iterations=iterations, max_spread=max_spread,
        max_residual=max_residual, tangent_convention=tangent_convention,
    )
    res = dict(maps)
    res[f"brdf_{model}"] = pixels_to_image(parameter_rows(model, out), B, H, W, dt)
    if "specular_albedo" in maps:
        scale = specular_scale(maps["specular_albedo"], out["albedo_factor"].reshape(B, 1, H, W))
        res[f"brdf_{model}"] = torch.cat([res[f"brdf_{model}"], scale.to(dt)], 1)
    res["surface_normal"] = pixels_to_image(out["normal"], B, H, W, dt)
    res["surface_tangent"] = pixels_to_image(out["tangent"], B, H, W, dt)
    res["mapping_reason"] = out["reason"].reshape(B, 1, H, W)
    res["mapping_mask"] = out["confident"].to(dt).reshape(B, 1, H, W)
    res["mapping_residual"] = pixels_to_image(out["residual"], B, H, W, dt)
    res["lobe_albedo"] = pixels_to_image(out["albedo_factor"], B, H, W, dt)
    return res


def specular_scale(specular_albedo: torch.Tensor, lobe_albedo: torch.Tensor) -> torch.Tensor:
    """The model's specular scale ``rho_s = M0 / a`` (:data:`roughtorch.mapping.SCALE_NAMES`) per channel.

    The estimator's ``specular_albedo`` is the lobe's zeroth moment ``M0 = rho_s a(v, roughness)``, ``a`` the
    model's directional albedo at unit scale (the table's ``albedo`` column: the quadrature for the continuous
    emitter, the stage's own LED sums for a stage table).  Args: ``specular_albedo (B|1, C, H, W)``,
    ``lobe_albedo (B, 1, H, W)``; returns ``(B, C, H, W)``, 0 where ``a`` is 0 or not finite.

    Example:
        >>> import torch
        >>> specular_scale(torch.full((1, 3, 1, 1), 0.375), torch.full((1, 1, 1, 1), 0.5)).flatten().tolist()
        [0.75, 0.75, 0.75]
    """
    tiny = torch.finfo(lobe_albedo.dtype).tiny
    ok = torch.isfinite(lobe_albedo) & (lobe_albedo > tiny)
    a = torch.where(ok, lobe_albedo, torch.ones_like(lobe_albedo))
    x = specular_albedo.to(lobe_albedo) / a
    return torch.where(ok & torch.isfinite(x), x, torch.zeros_like(x))


def parameter_rows(model: str, out: dict[str, torch.Tensor]) -> torch.Tensor:
    """The model's parameters ``(N, P)`` (``MODELS[model].params`` order) from :func:`map_pixels` output.

    Examples:
        >>> parameter_rows("blinn_phong", {"a_u": torch.tensor([0.5]), "a_v": torch.tensor([0.5])})
        tensor([[6.]])
    """
    from ..brdf import MODELS

    prm = model_parameters(model, out["a_u"], out["a_v"])
    return torch.stack([prm[k] for k in MODELS[model].params], -1)


def brdf_channels(model: str, albedo_channels: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """Channel names of ``brdf_<model>``: the model's parameters (``MODELS[model].params``), then, when the
    maps carried a ``specular_albedo`` with channels ``albedo_channels``, the specular scale per channel as
    ``<scale>.<channel>`` (e.g. ``rho_s.R``, ``Rs.Y``; :data:`roughtorch.mapping.SCALE_NAMES`).

    Example:
        >>> brdf_channels("ward", ("R", "G", "B"))
        ('alpha_u', 'alpha_v', 'rho_s.R', 'rho_s.G', 'rho_s.B')
    """
    from ..brdf import MODELS

    check_model(model)
    extra = tuple(f"{SCALE_NAMES[model]}.{c}" for c in albedo_channels) if albedo_channels else ()
    return tuple(MODELS[model].params) + extra


def _check_maps(maps: dict[str, torch.Tensor], view: torch.Tensor) -> tuple[int, int, int]:
    """Validate the estimator's maps and the view for :func:`apply_mapping`; returns ``(B, H, W)``."""
    for k in ("reflection", "specular_normal", "roughness", "tangent"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r} (estimator output)")
    rough = maps["roughness"]
    if rough.dim() != 4 or rough.shape[1] != 2:
        raise ShapeError(f"roughness: expected (B, 2, H, W), got {tuple(rough.shape)}")
    B, _, H, W = rough.shape
    if view.dim() != 4 or view.shape[1] != 3 or view.shape[2:] != (H, W) or view.shape[0] not in (1, B):
        raise ShapeError(f"view: expected ({B} or 1, 3, {H}, {W}), got {tuple(view.shape)}")
    for k in ("lobe_axis", "diffuse_normal"):
        if k in maps and (maps[k].dim() != 4 or maps[k].shape[1] != 3 or maps[k].shape[2:] != (H, W)
                          or maps[k].shape[0] not in (1, B)):
            raise ShapeError(f"{k}: expected ({B} or 1, 3, {H}, {W}), got {tuple(maps[k].shape)}")
    return B, H, W
