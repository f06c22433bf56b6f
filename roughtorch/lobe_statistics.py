"""Per-pixel lobe statistics on pixel rows: moments in, reflection, normals, roughness, tangent and flags out.

The pure functions of the estimator's chain (:class:`roughtorch.estimator.Estimator` is a thin module over
them): the method's statistics from the solved luminance unknowns (:func:`full_statistics`,
:func:`isotropic_statistics`, :func:`limited_statistics`), the diffuse albedo and normals
(:func:`diffuse_statistics`), and the spec's maps (:func:`assemble_maps`), also straight from exact
moments (:func:`maps_from_moments`, the simulators' ground truth).  Every input is a ``(B, N)`` row or a
:data:`~roughtorch.statistics.Vec3` of rows; the methods in detail: ``docs/estimator.md``.

References:
    Ghosh et al. (2009): §3 and eq. 8 (full statistics), eq. 9 (limited), §5.2 (tangents).
    Ma et al. (2007): reflection vector, specular and diffuse normals from first moments.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .statistics import (
    REC709_LUMINANCE,
    Vec3,
    at_least,
    blend,
    cross,
    dot,
    eig2x2_symmetric,
    halfvector_tangent,
    incidence_frame,
    luminance,
    mean_and_covariance,
    project_2x2,
    safe_normalize,
    safe_sqrt,
    specular_normal,
    step,
    surface_tangent,
)
from .validity import ILL_CONDITIONED_BIT as _ILL
from .validity import Reason, flag

__all__ = ["channel_weights", "full_statistics", "isotropic_statistics", "limited_statistics", "diffuse_statistics",
           "tangent_on_diffuse_plane", "assemble_maps", "stacked_rows", "maps_from_moments"]


def channel_weights(C: int) -> list[float]:
    """Weights that combine ``C`` channels for geometry (Rec. 709 for RGB, the mean otherwise; as
    :func:`~roughtorch.statistics.luminance`).

    Example:
        >>> channel_weights(3), channel_weights(2)
        ([0.2126, 0.7152, 0.0722], [0.5, 0.5])
    """
    return list(REC709_LUMINANCE) if C == 3 else [1.0 / C] * C


# ----------------------------------------------------------------------------------------- statistics
def _split_unknowns(x: Tensor) -> tuple[Tensor, Vec3, tuple]:
    """``(B, 9, N)`` unknown rows -> ``M0``, ``M1`` components, packed ``M2``."""
    m1x, m1y, m1z, xx, yy, zz, xy, xz, yz = x.unbind(1)
    return xx + yy + zz, (m1x, m1y, m1z), (xx, yy, zz, xy, xz, yz)


def full_statistics(
    x: Tensor, v: Vec3, *, min_mean_length: float = 0.05, tangent: str = "halfvector"
) -> dict:
    """Full second-order statistics of luminance unknowns ``x (B, 9, N)`` (paper §3, eq. 8).

    The covariance's 2x2 block orthogonal to ``r`` (the paper's SH rotation) is taken in the
    :func:`~roughtorch.statistics.incidence_frame` of the specular normal, whose pair ``(w1, q)`` is
    orthogonal to ``r``: its eigenvalues are ``sigma_u^2 >= sigma_v^2`` and its major axis the lobe's axis
    (both independent of the basis), and the same block pulls back to the surface through a diagonal map
    (:func:`~roughtorch.statistics.halfvector_tangent`).

    Args:
        x: rows ``[M1_x, M1_y, M1_z, M2_xx, M2_yy, M2_zz, M2_xy, M2_xz, M2_yz]`` per pixel.
        v: unit view vectors (components ``(B|1, N)``).
        min_mean_length: ``|mu|`` below which the mean direction is ill-conditioned.
        tangent: ``"halfvector"`` pulls the lobe's covariance back through the mirror reflection;
            ``"projection"`` projects the w-space major axis onto the plane orthogonal to the specular
            normal (the paper's mapping).  Both agree at normal view.
    Returns:
        ``reflection``, ``specular_normal``, ``tangent``, ``axis`` (Vec3), ``sigma_u``, ``sigma_v``,
        ``variance_minor`` (rows) and ``reason`` (ILL_CONDITIONED flags as float bit values,
        :func:`roughtorch.validity.flag`); for the Jacobians of :mod:`roughtorch.uncertainty`, the packed
        covariance ``Sigma`` (``covariance``, ``(xx, yy, zz, xy, xz, yz)`` rows) and ``|r + v|``
        (``normal_length``).

    Examples:
        >>> # a lobe with mean (0, 0, 0.95) and covariance diag(0.04, 0.01, .): sigma_u = 0.2 along x, sigma_v = 0.1
        >>> x = torch.tensor([0.0, 0.0, 0.95, 0.04, 0.01, 0.95, 0.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 9, 1)
        >>> z = torch.zeros(1, 1, dtype=torch.float64)
        >>> v = (z, z, z + 1.0)  # view along +z, components (B, N)
        >>> s = full_statistics(x, v)
        >>> round(float(s["sigma_u"]), 9), round(float(s["sigma_v"]), 9), [float(c) for c in s["tangent"]], float(s["reason"])
        (0.2, 0.1, [1.0, 0.0, 0.0], 0.0)
    """
    m0, m1, m2 = _split_unknowns(x)
    mu, cov = mean_and_covariance(m0, m1, m2)
    r, length = safe_normalize(mu)
    ns, lrv = specular_normal(r, v)
    fr = incidence_frame(ns, v)
    a, b, c = project_2x2(cov, fr["w1"], fr["q"])
    lam1, lam2, ct, st = eig2x2_symmetric(a, b, c)
    axis = tuple(ct * p + st * q for p, q in zip(fr["w1"], fr["q"]))
    vn = fr["vn"]
    if tangent == "halfvector":
        t_out = halfvector_tangent(a, b, c, fr)
        tlen2 = ct * ct * vn * vn + st * st  # |axis projected onto the surface plane|^2
    else:
        t_out, tlen = surface_tangent(axis, ns)
        tlen2 = tlen * tlen
    ill = torch.maximum(torch.maximum(step(min_mean_length - length), 1.0 - step(tlen2)),
                        1.0 - step(1.0 + dot(r, v) - 1e-6))
    return {"reflection": r, "specular_normal": ns, "sigma_u": safe_sqrt(lam1), "sigma_v": safe_sqrt(lam2),
            "variance_minor": lam2, "tangent": t_out, "axis": axis, "reason": flag(ill, Reason.ILL_CONDITIONED),
            "covariance": cov, "normal_length": lrv}


def _single_variance(r: Vec3, ns: Vec3, var: Tensor, minor: Tensor, ill: Tensor, lrv: Tensor) -> dict:
    """Statistics of a method that reports one variance (``sigma_u = sigma_v``) and no tangent (``ill``: a
    float 0/1 indicator; ``lrv = |r + v|``)."""
    s = safe_sqrt(var)
    zero = torch.zeros_like(s)
    return {"reflection": r, "specular_normal": ns, "sigma_u": s, "sigma_v": s, "variance_minor": minor,
            "tangent": (zero, zero, zero), "reason": flag(ill, Reason.ILL_CONDITIONED), "normal_length": lrv}


def isotropic_statistics(x: Tensor, v: Vec3, axis: Tensor | None, *, min_mean_length: float = 0.05) -> dict:
    """Isotropic roughness (paper §3, 7 conditions): the variance along ``d = normalize(axis x r)``.

    ``axis`` ``(3,)`` is the direction along which the set leaves ``M2`` undetermined (``y`` for the paper's
    set); ``None`` when the set determines everything: the variance is then the mean of the 2x2 block's
    eigenvalues, ``(tr Sigma - r^T Sigma r) / 2`` (no frame needed).  Keys as :func:`full_statistics` (no
    ``axis``, no ``covariance``).

    Examples:
        >>> # a lobe with mean (0, 0, 0.95) and covariance diag(0.04, 0.01, .): sigma_u = 0.2 along x, sigma_v = 0.1
        >>> x = torch.tensor([0.0, 0.0, 0.95, 0.04, 0.01, 0.95, 0.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 9, 1)
        >>> z = torch.zeros(1, 1, dtype=torch.float64)
        >>> v = (z, z, z + 1.0)  # view along +z, components (B, N)
        >>> s = isotropic_statistics(x, v, torch.tensor([0.0, 1.0, 0.0]))  # M2 undetermined along y
        >>> round(float(s["sigma_u"]), 9)  # the variance along d = y x r = x
        0.2
        >>> round(float(isotropic_statistics(x, v, None)["sigma_u"]) ** 2, 9)  # mean of the 2x2 block: (0.04 + 0.01) / 2
        0.025
    """
    m0, m1, m2 = _split_unknowns(x)
    mu, cov = mean_and_covariance(m0, m1, m2)
    r, length = safe_normalize(mu)
    ns, lrv = specular_normal(r, v)
    if axis is None:
        var = 0.5 * (cov[0] + cov[1] + cov[2] - project_2x2(cov, r, r)[0])
        ill = step(min_mean_length - length)
    else:
        ax = tuple(axis.to(m0).unbind(0))
        d, dl = safe_normalize(cross(ax, r), eps=1e-3)
        var = project_2x2(cov, d, d)[0]
        ill = torch.maximum(step(min_mean_length - length), 1.0 - step(dl))
    return _single_variance(r, ns, var, var, ill, lrv)


def limited_statistics(x: Tensor, v: Vec3, *, has_mz: bool, min_mean_length: float = 0.05) -> dict:
    """Limited-coverage estimate (paper eq. 9) from unknown rows ``x (B, >= 6, N)`` (rows 0, 1, 3-5 used, and row 2
    when ``has_mz``): ``sigma^2 = (sigma_x^2 + sigma_y^2) / 2``; keys as :func:`isotropic_statistics`.

    Examples:
        >>> # a lobe with mean (0, 0, 0.95) and covariance diag(0.04, 0.01, .): sigma_u = 0.2 along x, sigma_v = 0.1
        >>> x = torch.tensor([0.0, 0.0, 0.95, 0.04, 0.01, 0.95, 0.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 9, 1)
        >>> z = torch.zeros(1, 1, dtype=torch.float64)
        >>> v = (z, z, z + 1.0)  # view along +z, components (B, N)
        >>> s = limited_statistics(x, v, has_mz=False)  # eq. 9: (sigma_x^2 + sigma_y^2) / 2
        >>> round(float(s["sigma_u"]) ** 2, 9), [round(float(c), 9) for c in s["reflection"]]
        (0.025, [0.0, 0.0, 1.0])
    """
    m0 = x[:, 3] + x[:, 4] + x[:, 5]
    tiny = torch.finfo(m0.dtype).tiny
    inv = at_least(m0, tiny).reciprocal() * step(m0 - tiny)
    mux, muy = x[:, 0] * inv, x[:, 1] * inv
    mxx, myy = x[:, 3] * inv, x[:, 4] * inv
    mz = x[:, 2] * inv if has_mz else safe_sqrt(1.0 - mxx - myy)
    vx, vy = mxx - mux * mux, myy - muy * muy
    r, length = safe_normalize((mux, muy, mz))
    ns, lrv = specular_normal(r, v)
    return _single_variance(r, ns, 0.5 * (vx + vy), torch.minimum(vx, vy), step(min_mean_length - length), lrv)


def diffuse_statistics(m0: Tensor | Sequence[Tensor], m1: Tensor | Sequence[Vec3], weights: Sequence[float]) -> dict:
    """Diffuse albedo and normals from per-channel first-order moments (Ma et al. 2007).

    For a Lambertian reflectance ``rho/pi max(0, n . w)`` over the whole sphere ``M0 = rho`` and
    ``M1 = (2/3) rho n``: the zeroth moment is the albedo and the normalised first moment the normal, exactly.

    Args:
        m0: ``(B, C, N)`` per-channel ``M0``, or its ``C`` rows; m1: ``(B, C, 3, N)`` per-channel ``M1``, or
            its ``C`` :data:`~roughtorch.statistics.Vec3` of rows; weights: the ``C`` channel weights of the
            luminance normal (Rec. 709 for RGB).
    Returns:
        ``albedo`` (``m0`` as given), ``normal`` (Vec3 rows, luminance), ``normals`` (the ``3 C`` rows of the
        per-channel unit normals, channel-major; they differ for translucent materials, Ma et al.'s hybrid
        normals) and ``valid`` (a float 0/1 indicator: luminance ``M0 > 0`` and a defined normal).

    Example:
        >>> d = diffuse_statistics(torch.tensor([[[0.5]]]), torch.tensor([[[[0.0], [0.0], [1 / 3]]]]), [1.0])
        >>> [float(c) for c in d["normal"]], bool(d["valid"]), len(d["normals"])
        ([0.0, 0.0, 1.0], True, 3)
    """
    w = [float(x) for x in weights]
    rows0 = m0.unbind(1) if isinstance(m0, Tensor) else tuple(m0)
    rows1 = [tuple(m1[:, c].unbind(1)) for c in range(m1.shape[1])] if isinstance(m1, Tensor) else [tuple(r) for r in m1]
    lum0 = sum(wc * r for wc, r in zip(w, rows0))
    lum1 = tuple(sum(wc * r[i] for wc, r in zip(w, rows1)) for i in range(3))
    normal, length = safe_normalize(lum1)
    normals = [t for r in rows1 for t in safe_normalize(r)[0]]  # rows, not a stacked copy: they go to the maps
    return {"albedo": m0, "normal": normal, "normals": normals, "valid": step(lum0) * step(length)}


def tangent_on_diffuse_plane(tangent: Vec3, diffuse: dict) -> Vec3:
    """Re-express ``tangent`` orthogonal to the diffuse normal where that is defined.

    The mean of a rough lobe leans off the surface normal (cosine weighting), which tilts a tangent taken
    orthogonal to the specular normal; the diffuse normal is the unbiased surface normal wherever a diffuse
    signal exists (Ma et al. 2007).  The tangent's azimuth about the normal is unchanged.

    Example:
        >>> t = (torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([0.1]))  # tilted off the z plane
        >>> n = (torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([1.0]))
        >>> out = tangent_on_diffuse_plane(t, {"normal": n, "valid": torch.tensor([1.0])})
        >>> [round(float(c), 4) for c in out]
        [1.0, 0.0, 0.0]
    """
    t_d, t_len = surface_tangent(tangent, diffuse["normal"])
    use = diffuse["valid"] * step(t_len)
    return tuple(blend(use, a, b) for a, b in zip(t_d, tangent))


def assemble_maps(stats: dict, specular_albedo: Sequence[Tensor], reason: Tensor,
                  diffuse: dict | None = None) -> dict[str, list[Tensor] | Tensor]:
    """The output maps, each a list of channel rows or a ``(B, K, N)`` tensor (:data:`roughtorch.estimator.MAP_CHANNELS` plus extras).

    Args:
        stats: a statistics dict (:func:`full_statistics` and siblings).
        specular_albedo: per-channel ``M0`` rows.
        reason: combined flags (all checks applied; float bit sums or integers; written as int32).
        diffuse: :func:`diffuse_statistics` or None (then no diffuse maps).
    Returns:
        ``specular_albedo``, ``reflection``, ``specular_normal``, ``roughness``, ``tangent``, ``lobe_axis``,
        ``anisotropy``, ``mask``, ``reason`` and with ``diffuse`` also ``diffuse_albedo``, ``diffuse_normal``,
        ``diffuse_normals`` (per channel, 3 rows each).

    Examples:
        >>> # a lobe with mean (0, 0, 0.95) and covariance diag(0.04, 0.01, .): sigma_u = 0.2 along x, sigma_v = 0.1
        >>> x = torch.tensor([0.0, 0.0, 0.95, 0.04, 0.01, 0.95, 0.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 9, 1)
        >>> z = torch.zeros(1, 1, dtype=torch.float64)
        >>> v = (z, z, z + 1.0)  # view along +z, components (B, N)
        >>> maps = assemble_maps(full_statistics(x, v), [torch.ones(1, 1, dtype=torch.float64)], torch.zeros(1, 1))
        >>> [round(float(t), 9) for t in maps["roughness"]], round(float(maps["anisotropy"][0]), 9), float(maps["mask"][0])
        ([0.2, 0.1], 0.5, 1.0)
        >>> "diffuse_albedo" in maps, maps["reason"][0].dtype
        (False, torch.int32)
    """
    su, sv = stats["sigma_u"], stats["sigma_v"]
    valid = 1.0 - step(reason.to(su.dtype))  # no flag set
    reason = reason.to(torch.int32)
    maps: dict[str, list[Tensor]] = {
        "specular_albedo": list(specular_albedo),
        "reflection": list(stats["reflection"]),
        "specular_normal": list(stats["specular_normal"]),
        "roughness": [su, sv],
        "tangent": list(stats["tangent"]),
        "lobe_axis": list(stats.get("axis", (torch.zeros_like(su),) * 3)),
        "anisotropy": [(1.0 - sv / at_least(su, torch.finfo(su.dtype).tiny)) * step(su)],
        "mask": [valid],
        "reason": [reason],
    }
    if diffuse is not None:
        albedo = diffuse["albedo"]
        maps["diffuse_albedo"] = albedo if isinstance(albedo, Tensor) else list(albedo)
        maps["diffuse_normal"] = list(diffuse["normal"])
        maps["diffuse_normals"] = list(diffuse["normals"])
    return maps


def stacked_rows(rows: list[Tensor] | Tensor) -> Tensor:
    """A map's channel rows as one ``(B, K, N)`` tensor (a tensor is returned as it is).

    Example:
        >>> stacked_rows([torch.zeros(1, 4), torch.ones(1, 4)]).shape
        torch.Size([1, 2, 4])
    """
    return rows if isinstance(rows, Tensor) else torch.stack(torch.broadcast_tensors(*rows), 1)


def maps_from_moments(
    spec_m0: Tensor,
    spec_m1: Tensor,
    spec_m2: Tensor,
    view: Tensor,
    diff_m0: Tensor | None = None,
    diff_m1: Tensor | None = None,
    tangent: str = "halfvector",
    tangent_plane: str = "auto",
) -> dict[str, Tensor]:
    """The spec's maps computed directly from exact moments (ground truth for simulators).

    The same statistics and :func:`assemble_maps` as :class:`Estimator` (``full`` method), without the
    moment solve; flags: ``ILL_CONDITIONED``, ``NONPOSITIVE_M0`` and, with diffuse moments, ``NO_DIFFUSE``.

    Args:
        spec_m0 ``(B, C, H, W)``, spec_m1 ``(B, C, H, W, 3)``, spec_m2 ``(B, C, H, W, 3, 3)``: specular
            moments per channel; geometry uses their Rec. 709 luminance combination, as the estimator does.
        view ``(B|1, 3, H, W)``; diff_m0, diff_m1: diffuse moments per channel (optional).
        tangent, tangent_plane: as for :class:`Estimator`.
    Returns:
        ``specular_albedo``, ``reflection``, ``specular_normal``, ``roughness``, ``tangent``, ``lobe_axis``,
        ``mask``, ``reason`` and with diffuse moments ``diffuse_albedo`` and ``diffuse_normal``.

    Examples:
        >>> m0 = torch.ones(1, 1, 1, 1, dtype=torch.float64)  # (B, C, H, W)
        >>> m1 = torch.tensor([0.0, 0.0, 0.95], dtype=torch.float64).reshape(1, 1, 1, 1, 3)
        >>> m2 = torch.diag(torch.tensor([0.04, 0.01, 0.95], dtype=torch.float64)).reshape(1, 1, 1, 1, 3, 3)
        >>> view = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 3, 1, 1)
        >>> out = maps_from_moments(m0, m1, m2, view)
        >>> out["roughness"].flatten().round(decimals=9).tolist(), out["tangent"].flatten().tolist(), out["mask"].item()
        ([0.2, 0.1], [1.0, 0.0, 0.0], 1.0)
    """
    B, C, H, W = spec_m0.shape
    N = H * W
    w = channel_weights(C)
    m1 = luminance(spec_m1, 1, w)
    m2 = luminance(spec_m2, 1, w)
    x = torch.stack([m1[..., 0], m1[..., 1], m1[..., 2], m2[..., 0, 0], m2[..., 1, 1], m2[..., 2, 2],
                     m2[..., 0, 1], m2[..., 0, 2], m2[..., 1, 2]], 1).reshape(B, 9, N)
    vn, _ = safe_normalize(tuple(view.to(spec_m0).reshape(view.shape[0], 3, N).unbind(1)))
    st = full_statistics(x, vn, tangent=tangent)
    m0l = luminance(spec_m0, 1, w).reshape(B, N)
    reason = st["reason"] + flag(1.0 - step(m0l), Reason.NONPOSITIVE_M0)
    diffuse = None
    if diff_m0 is not None and diff_m1 is not None:
        diffuse = diffuse_statistics(diff_m0.reshape(B, C, N), diff_m1.reshape(B, C, N, 3).transpose(2, 3), w)
        reason = reason + flag(1.0 - diffuse["valid"], Reason.NO_DIFFUSE)
        if tangent_plane == "auto":
            st["tangent"] = tangent_on_diffuse_plane(st["tangent"], diffuse)
    reason = torch.nan_to_num(reason, nan=_ILL)  # statistics that overflowed
    rows = assemble_maps(st, spec_m0.reshape(B, C, N).unbind(1), reason, diffuse)
    keep = ("specular_albedo", "reflection", "specular_normal", "roughness", "tangent", "lobe_axis", "mask",
            "reason") + (("diffuse_albedo", "diffuse_normal") if diffuse is not None else ())
    return {k: stacked_rows(rows[k]).reshape(B, -1, H, W) for k in keep}
