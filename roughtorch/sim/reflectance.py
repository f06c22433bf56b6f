"""Materials and the exact per-pixel reflectance moments of a scene under an emitter.

For a pixel with normal ``n``, tangent ``t`` and view ``v`` the reflectance functions over incident
directions ``w`` (stage frame, away from the surface) are

    R_s(w) = f_spec(w, v) max(0, n.w)        (specular, times the specular albedo RGB)
    R_d(w) = max(0, n.w) / pi                (Lambertian, times the diffuse albedo RGB)

and their moments ``M0 = int R``, ``M1 = int w R``, ``M2 = int w w^T R`` (paper eqs. 4-6)
are taken over the emitter's support:

* continuous sphere: the specular part by the quadrature of :mod:`.quadrature` around the mirror
  direction ``r = 2 (n.v) n - v`` (for the registry models ``ward``, ``beckmann`` and ``ggx`` the same rule
  through the fused local-frame kernel of :mod:`.lobe_kernel`, ~10x faster; other models and callables through
  :func:`~.quadrature.integrate_moments`); the diffuse part analytically, ``M0 = 1``, ``M1 = 2/3 n``,
  ``M2 = (I + n n^T)/4``;
* cone (LCD panel, reflective dome): both parts by the quadrature with the cone cut as an interval end;
* discrete LEDs (directions ``l_i``, weights ``W_i``): ``M0 = sum_i W_i Rbar_i``, ``M1 = sum_i W_i Rbar_i l_i``,
  ``M2 = sum_i W_i Rbar_i l_i l_i^T`` where ``Rbar_i`` is ``R(l_i)`` for point LEDs, or the mean of ``R`` over a
  disk of angular radius ``led_radius`` around ``l_i`` (Gauss-Legendre in ``cos`` x trapezoid in azimuth).
  The LED's drive is ``E(l_i)`` at its centre, so ``I_p = sum_i W_i E_p(l_i) Rbar_i = c M0 + b.M1 + tr(A M2)``
  holds exactly.

Per-pixel work runs on the masked pixels only, vectorised over pixels and nodes (chunks bound memory).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * T. Duff, J. Burgess, P. Christensen, C. Hery, A. Kensler, M. Liani, R. Villemin. "Building an
      Orthonormal Basis, Revisited". JCGT 6(1), 2017.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch

from .._checks import validate_choice
from ..errors import RoughtorchError, ShapeError
from ..patterns import ConeEmitter, ContinuousEmitter, Emitter, LEDEmitter
from ..statistics import branchless_onb
from .lobe_kernel import fused_supported, lobe_moments
from .quadrature import DEFAULT_RULE, QuadratureRule, integrate_moments
from .scenes import Scene

__all__ = [
    "Material",
    "as_map",
    "PixelMoments",
    "resolve_brdf",
    "lobe_scale",
    "reflectance_moments",
    "disk_rule",
]

BRDFFunction = Callable[..., torch.Tensor]


def resolve_brdf(model: str | BRDFFunction) -> tuple[BRDFFunction, tuple[str, ...] | None, str]:
    """``(function, accepted parameter names or None for any, name)`` of a registry name or a callable.

    Examples:
        >>> fn, names, name = resolve_brdf("ward")
        >>> names, name
        (('alpha_u', 'alpha_v', 'f0'), 'ward')
        >>> def white(wi, wo, normal, tangent):  # a custom callable takes any parameters
        ...     return torch.full_like(wi[..., 0], 1 / math.pi)
        >>> resolve_brdf(white)[1:]
        (None, 'white')
    """
    if callable(model):
        return model, None, getattr(model, "__name__", "custom")
    from .. import brdf as _brdf

    validate_choice(model, sorted(_brdf.MODELS), "brdf model")
    entry = _brdf.MODELS[model]
    names = tuple(entry.params) + tuple(getattr(entry, "optional", ()))
    return entry.function, names, model


def _required(model: str | BRDFFunction) -> tuple[str, ...]:
    if callable(model):
        return ()
    from .. import brdf as _brdf

    return tuple(_brdf.MODELS[model].params)


def as_map(value, name: str, H: int, W: int, channels: int = 1) -> torch.Tensor:
    """A scalar/RGB constant or a map -> float64 ``(1, channels, H, W)`` (materials and camera settings).

    Examples:
        >>> as_map(0.5, "albedo", 2, 3).shape
        torch.Size([1, 1, 2, 3])
    """
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.dim() == 0 or (t.dim() == 1 and t.shape[0] == channels):
        return t.reshape(1, -1, 1, 1).expand(1, channels, H, W)
    if t.dim() == 2 and channels == 1:
        t = t[None, None]
    elif t.dim() == 3 and t.shape[0] == channels:
        t = t[None]
    if t.shape != (1, channels, H, W):
        raise ShapeError(f"{name}: expected a number{' or RGB triple' if channels == 3 else ''} or a map "
                         f"(1, {channels}, {H}, {W}), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise RoughtorchError(f"{name}: values must be finite")
    return t


@dataclass
class Material:
    """Spatially varying reflectance parameters.

    Attributes:
        brdf: a model name of :data:`roughtorch.brdf.MODELS`, a callable ``f(wi, wo, normal, tangent, **params)``
            (sr^-1, no cosine), or a sequence of those selected per pixel by ``model_map``.
        params: model parameters, each a number, an ``(H, W)`` or ``(1, 1, H, W)`` map (e.g. ``alpha_u``,
            ``alpha_v``); a named model receives only the parameters it declares.
        diffuse_albedo: RGB triple or ``(1, 3, H, W)`` map (Lambertian albedo, the diffuse ``M0``).
        specular_albedo: RGB triple or ``(1, 3, H, W)`` map (scales ``R_s``).
        tangent_angle: radians, number or map; rotates the scene tangent about the normal.
        model_map: ``(H, W)`` integer map indexing ``brdf`` (a sequence), or None.
        polarization_angle: specular polarization angle ``phi_s`` (radians, number or map) for
            polarizer-angle series (:mod:`.polarization`).

    Examples:
        >>> Material().model_names(), Material(["ward", "ggx"], model_map=torch.zeros(2, 2, dtype=torch.long)).models()
        (['ward'], ['ward', 'ggx'])
    """

    brdf: str | BRDFFunction | Sequence[str | BRDFFunction] = "ward"
    params: Mapping[str, float | torch.Tensor] = field(default_factory=lambda: {"alpha_u": 0.2, "alpha_v": 0.2})
    diffuse_albedo: Sequence[float] | torch.Tensor = (0.5, 0.5, 0.5)
    specular_albedo: Sequence[float] | torch.Tensor = (1.0, 1.0, 1.0)
    tangent_angle: float | torch.Tensor = 0.0
    model_map: torch.Tensor | None = None
    polarization_angle: float | torch.Tensor = 0.0

    def models(self) -> list[str | BRDFFunction]:
        if isinstance(self.brdf, (str,)) or callable(self.brdf):
            return [self.brdf]
        out = list(self.brdf)
        if not out:
            raise RoughtorchError("brdf: expected a model name, a callable or a non-empty sequence of them")
        return out

    def model_names(self) -> list[str]:
        return [resolve_brdf(m)[2] for m in self.models()]


_SCALE_KEYS_ALPHA = ("alpha_u", "alpha_v", "alpha")
_SCALE_KEYS_EXP = ("exponent", "n", "nu", "nv", "n_u", "n_v")


def lobe_scale(params: Mapping[str, torch.Tensor], cos_view: torch.Tensor) -> torch.Tensor:
    """Radial scale ``s`` of the quadrature (radians) per pixel: ``2 alpha_min max(n.v, 0.1)``.

    ``alpha_min`` is the smallest of the roughness parameters present (``alpha_u``, ``alpha_v``, ``alpha``; a
    Phong-type exponent ``e`` counts as ``sqrt(2 / (e + 2))``); 0.02 when the model has none.  The
    ``n.v`` factor follows the lobe's compression at grazing view.  Clamped to ``[2e-3, 1]``.

    Examples:
        >>> lobe_scale({"alpha_u": torch.tensor([0.2]), "alpha_v": torch.tensor([0.1])}, torch.tensor([0.5]))
        tensor([0.1000])
    """
    s = None
    for k in _SCALE_KEYS_ALPHA:
        if k in params:
            a = params[k].abs()
            s = a if s is None else torch.minimum(s, a)
    for k in _SCALE_KEYS_EXP:
        if k in params:
            a = torch.sqrt(2.0 / (params[k].clamp_min(0.0) + 2.0))
            s = a if s is None else torch.minimum(s, a)
    if s is None:
        s = torch.full_like(cos_view, 0.02)
    s = s.expand_as(cos_view)
    return (2.0 * s * cos_view.clamp(0.1, 1.0)).clamp(2e-3, 1.0)


@lru_cache(maxsize=16)
def _disk_rule_cached(radius: float, n_ring: int, n_az: int):
    x, wgl = np.polynomial.legendre.leggauss(n_ring)
    cmin = math.cos(radius)
    cos_t = cmin + (1 - cmin) * (x + 1) / 2
    wr = wgl / 2
    phi = (np.arange(n_az) + 0.5) * 2 * math.pi / n_az
    st = np.sqrt(np.clip(1 - cos_t**2, 0, None))
    loc = np.stack(
        [np.outer(st, np.cos(phi)), np.outer(st, np.sin(phi)), np.outer(cos_t, np.ones_like(phi))], -1
    ).reshape(-1, 3)
    w = np.outer(wr, np.full(n_az, 1.0 / n_az)).reshape(-1)
    return loc, w


def disk_rule(radius: float, n_ring: int = 3, n_az: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Sub-sample rule of a spherical cap of angular radius ``radius`` about ``+z``: local directions
    ``(K, 3)`` and weights ``(K,)`` summing to 1 (uniform in solid angle: Gauss-Legendre in ``cos``).

    Examples:
        >>> loc, w = disk_rule(0.1)  # 3 rings x 8 azimuths
        >>> tuple(loc.shape), round(w.sum().item(), 12), bool((loc[:, 2] >= math.cos(0.1)).all())
        ((24, 3), 1.0, True)
    """
    loc, w = _disk_rule_cached(float(radius), int(n_ring), int(n_az))
    return torch.from_numpy(loc.copy()), torch.from_numpy(w.copy())


@dataclass
class PixelMoments:
    """Scalar (colourless) moments on the masked pixels ``index`` (flat indices into ``H * W``), float64.

    ``spec_m0 (Np,)``, ``spec_m1 (Np, 3)``, ``spec_m2 (Np, 3, 3)``, and the same for the diffuse part;
    ``spec_led``/``diff_led`` ``(Np, N)``: ``Rbar`` at the LEDs (LED emitters only, else None).

    Examples:
        >>> from roughtorch.sim.scenes import plane_scene
        >>> from roughtorch.sim.quadrature import QuadratureRule
        >>> pm = reflectance_moments(plane_scene(2), Material(), rule=QuadratureRule(16, 32))
        >>> pm.index.tolist(), tuple(pm.spec_m2.shape), pm.spec_led is None
        ([0, 1, 2, 3], (4, 3, 3), True)
    """

    index: torch.Tensor
    spec_m0: torch.Tensor
    spec_m1: torch.Tensor
    spec_m2: torch.Tensor
    diff_m0: torch.Tensor
    diff_m1: torch.Tensor
    diff_m2: torch.Tensor
    spec_led: torch.Tensor | None = None
    diff_led: torch.Tensor | None = None


def _flat(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``(1, C, H, W)`` -> ``(Np, C)`` on the masked pixels."""
    return x.reshape(x.shape[1], -1).transpose(0, 1)[index]


def _pixel_params(material: Material, scene: Scene, index: torch.Tensor) -> dict[str, torch.Tensor]:
    H, W = scene.height, scene.width
    out = {}
    for k, v in material.params.items():
        if v is None:
            continue
        out[k] = _flat(as_map(v, f"params[{k!r}]", H, W), index)[:, 0]
    return out


def _model_labels(material: Material, scene: Scene, index: torch.Tensor, n_models: int) -> torch.Tensor:
    if material.model_map is None:
        if n_models != 1:
            raise RoughtorchError("brdf: a sequence of models needs a model_map choosing one per pixel")
        return torch.zeros(index.shape[0], dtype=torch.long)
    mm = torch.as_tensor(material.model_map)
    if mm.dim() == 4:
        mm = mm[0, 0]
    if mm.shape != (scene.height, scene.width) or mm.is_floating_point():
        raise ShapeError(f"model_map: expected an integer (H, W) = ({scene.height}, {scene.width}) map, "
                         f"got {tuple(mm.shape)} {mm.dtype}")
    lab = mm.reshape(-1)[index].to(torch.long)
    if lab.numel() and (lab.min() < 0 or lab.max() >= n_models):
        raise RoughtorchError(f"model_map: labels must index the {n_models} model(s), got {lab.min()}..{lab.max()}")
    return lab


def _planar(x: torch.Tensor) -> torch.Tensor:
    """``(Np, 3)`` with component-planar memory (see :func:`~roughtorch.sim.quadrature.lobe_nodes`)."""
    return x.transpose(0, 1).contiguous().transpose(0, 1)


def _diffuse_analytic(n: torch.Tensor):
    m0 = torch.ones(n.shape[0], dtype=torch.float64)
    m1 = (2.0 / 3.0) * n
    m2 = 0.25 * (torch.eye(3, dtype=torch.float64) + n[:, :, None] * n[:, None, :])
    return m0, m1, m2


def _led_sum(R: torch.Tensor, dirs: torch.Tensor, weights: torch.Tensor):
    """``R (Np, N)`` at LEDs -> moments."""
    wR = R * weights
    return wR.sum(-1), wR @ dirs, torch.einsum("pn,ni,nj->pij", wR, dirs, dirs)


def _led_samples(emitter: LEDEmitter, led_radius: float, n: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sample directions ``(N * K, 3)`` over the ``N`` LEDs' disks (``K`` per LED; the LED itself for point
    LEDs, ``led_radius = 0``), the ``K`` sample weights of one disk (both in ``n``'s dtype), and the Lambertian
    response ``(Np, N)`` float64 of the pixels with normals ``n (Np, 3)`` to each LED."""
    dirs64 = emitter.directions
    dtype = n.dtype
    if led_radius > 0:
        loc, sw = disk_rule(led_radius)
        e1, e2 = branchless_onb(dirs64)
        sub = loc[None, :, 0:1] * e1[:, None] + loc[None, :, 1:2] * e2[:, None] + loc[None, :, 2:3] * dirs64[:, None]
    else:
        sub, sw = dirs64[:, None, :], torch.ones(1, dtype=torch.float64)
    sub_d, sw_d = sub.reshape(-1, 3).to(dtype), sw.to(dtype)
    cosl = (n @ sub_d.T).clamp_min(0.0)  # (Np, N*K)
    diff_led = ((cosl / math.pi).reshape(n.shape[0], dirs64.shape[0], -1) * sw_d).sum(-1).to(torch.float64)
    return sub_d, sw_d, diff_led


def _led_responses(R: Callable, rows: int, sub_d: torch.Tensor, sw_d: torch.Tensor, N: int,
                   rule: QuadratureRule) -> torch.Tensor:
    """``(rows, N)`` float64 cosine-weighted reflectance ``R`` averaged over each LED's disk samples, in chunks
    of about as many BRDF evaluations as one chunk of the continuous rule."""
    K = sw_d.shape[0]
    chunk = max(1, rule.chunk * rule.n_radial * rule.n_azimuth // max(1, N * K))
    out = torch.zeros(rows, N, dtype=torch.float64)
    for s0 in range(0, rows, chunk):
        idx = torch.arange(s0, min(s0 + chunk, rows))
        vals = R(sub_d[None].expand(idx.shape[0], -1, -1), idx)
        out[idx] = (vals.reshape(-1, N, K) * sw_d).sum(-1).to(torch.float64)
    return out


def _diffuse_moments(emitter: Emitter, n: torch.Tensor, n64: torch.Tensor, rule: QuadratureRule):
    """Lambertian ``(M0, M1, M2)`` of every pixel: closed form over the sphere, quadrature under a cone."""
    if isinstance(emitter, ConeEmitter):
        npix = n.shape[0]
        axis = emitter.axis.to(n.dtype)[None].expand(npix, 3)

        def Rd(w: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            return (w * n[idx][:, None, :]).sum(-1).clamp_min(0.0) / math.pi

        return integrate_moments(Rd, n, n, torch.ones(npix, dtype=n.dtype), rule, axis, emitter.cos_half)
    if isinstance(emitter, ContinuousEmitter) or type(emitter) is Emitter:
        return _diffuse_analytic(n64)
    raise RoughtorchError(f"emitter: expected a ContinuousEmitter, ConeEmitter or LEDEmitter, got "
                          f"{type(emitter).__name__}")


def _cosine_weighted(fn: Callable, ns: torch.Tensor, vs: torch.Tensor, ts: torch.Tensor,
                     pk: Mapping[str, torch.Tensor]) -> Callable:
    """``R(w, idx)``: the BRDF ``fn`` times ``max(0, n . w)`` at directions ``w (len(idx), M, 3)`` of the pixel
    rows ``idx`` (normals ``ns``, views ``vs``, tangents ``ts``, parameters ``pk``, all per row)."""

    def R(w: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        nn_ = ns[idx][:, None, :]
        f = fn(w, vs[idx][:, None, :], nn_, ts[idx][:, None, :], **{q: p[idx][:, None] for q, p in pk.items()})
        return f * (w * nn_).sum(-1).clamp_min(0.0)

    return R


def _pixel_frames(scene: Scene, material: Material):
    """Masked pixels: flat ``index (Np,)``; float64 normal, view, tangent (rotated by the material's
    ``tangent_angle``) ``(Np, 3)``; ``cos_v = n . v (Np,)``; the unit mirror direction ``r (Np, 3)``."""
    index = torch.nonzero(scene.mask.reshape(-1), as_tuple=False)[:, 0]
    n64, v64, t64 = (_flat(x, index) for x in (scene.normal, scene.view,
                                                 scene.with_tangent_angle(material.tangent_angle).tangent))
    cos_v = (n64 * v64).sum(-1)
    r64 = 2 * cos_v[:, None] * n64 - v64
    r64 = r64 / torch.linalg.vector_norm(r64, dim=-1, keepdim=True)
    return index, n64, v64, t64, cos_v, r64


# The loop over BRDF models shares a dozen per-pixel arrays between its three paths (fused kernel, LED sums,
# generic quadrature), which read best side by side; the steps that stand alone are the helpers above.
# long: one loop over the material's BRDF models, each routed to its integrator; docstring with an Example
def reflectance_moments(
    scene: Scene,
    material: Material,
    emitter: Emitter | None = None,
    rule: QuadratureRule = DEFAULT_RULE,
    dtype: torch.dtype = torch.float32,
    led_radius: float = 0.0,
    keep_led: bool = False,
) -> PixelMoments:
    """Exact specular and diffuse moments of every masked pixel (module docstring).

    Args:
        scene: geometry (float64 maps).
        material: reflectance parameters; its ``tangent_angle`` rotates the scene tangents.
        emitter: :class:`~roughtorch.patterns.ContinuousEmitter` (default), ``ConeEmitter`` or ``LEDEmitter``.
        rule: quadrature node counts (continuous and cone emitters).
        dtype: working precision of the BRDF evaluation (float32 fast; float64 for reference checks).
            Sums are accumulated in the lobe's local frame and rotated in float64.
        led_radius: angular radius (radians) of each LED's disk; 0 = point LEDs.
        keep_led: keep ``Rbar`` at the LEDs (needed for OLAT images).

    Examples:
        >>> from roughtorch.sim.scenes import plane_scene
        >>> from roughtorch.sim.quadrature import QuadratureRule
        >>> m = Material("ward", {"alpha_u": 0.2, "alpha_v": 0.2})
        >>> pm = reflectance_moments(plane_scene(2), m, rule=QuadratureRule(16, 32))  # normal incidence
        >>> round(pm.spec_m0[0].item(), 3), round(pm.diff_m0[0].item(), 12)  # Ward albedo ~1 - 3 alpha^2; Lambert 1
        (0.895, 1.0)
    """
    emitter = ContinuousEmitter() if emitter is None else emitter
    if not (0.0 <= led_radius < math.pi / 2):
        raise RoughtorchError(f"led_radius: expected radians in [0, pi/2), got {led_radius!r}")
    index, n64, v64, t64, cos_v, r64 = _pixel_frames(scene, material)
    models = material.models()
    labels = _model_labels(material, scene, index, len(models))
    params64 = _pixel_params(material, scene, index)
    npix = index.shape[0]
    n, v, t = n64.to(dtype), v64.to(dtype), t64.to(dtype)
    params = {k: p.to(dtype) for k, p in params64.items()}

    spec = [torch.zeros(npix, dtype=torch.float64), torch.zeros(npix, 3, dtype=torch.float64),
            torch.zeros(npix, 3, 3, dtype=torch.float64)]
    is_led = isinstance(emitter, LEDEmitter)
    spec_led = diff_led = None
    if is_led:
        sub_d, sw_d, diff_led = _led_samples(emitter, led_radius, n)
        N = emitter.directions.shape[0]
        spec_led = torch.zeros(npix, N, dtype=torch.float64)

    for k, model in enumerate(models):
        fn, accepted, name = resolve_brdf(model)
        sel = torch.nonzero(labels == k, as_tuple=False)[:, 0]
        if sel.numel() == 0:
            continue
        missing = [a for a in _required(model) if a not in params] if accepted is not None else []
        if missing:
            raise RoughtorchError(f"brdf {name!r}: missing parameter(s) {missing} in params")
        everywhere = sel.shape[0] == npix

        def rows(x: torch.Tensor, sel=sel, everywhere=everywhere) -> torch.Tensor:
            return x if everywhere else x[sel]

        pk64 = {key: rows(p) for key, p in params64.items() if accepted is None or key in accepted}
        cone = isinstance(emitter, ConeEmitter)
        axis = emitter.axis.to(torch.float64)[None].expand(sel.shape[0], 3) if cone else None
        cos_half = emitter.cos_half if cone else None
        if not is_led and fused_supported(model, pk64):  # Ward / Beckmann / GGX: local-frame kernel
            spec[0][sel], spec[1][sel], spec[2][sel] = lobe_moments(
                model, rows(r64), rows(n64), rows(v64), rows(t64), pk64, lobe_scale(pk64, rows(cos_v)), rule, dtype,
                axis, cos_half)
            continue
        pk = {key: p[sel] for key, p in params.items() if accepted is None or key in accepted}
        ns = _planar(n[sel])
        R = _cosine_weighted(fn, ns, _planar(v[sel]), _planar(t[sel]), pk)
        if is_led:
            spec_led[sel] = _led_responses(R, sel.shape[0], sub_d, sw_d, N, rule)
            continue
        scale = lobe_scale(pk64, rows(cos_v)).to(dtype)
        m0, m1, m2 = integrate_moments(R, r64[sel].to(dtype), ns, scale, rule,
                                       None if axis is None else axis.to(dtype), cos_half)
        spec[0][sel], spec[1][sel], spec[2][sel] = m0, m1, m2

    if is_led:
        spec = list(_led_sum(spec_led, emitter.directions, emitter.weights))
        diff = _led_sum(diff_led, emitter.directions, emitter.weights)
    else:
        diff = _diffuse_moments(emitter, n, n64, rule)
    return PixelMoments(index, spec[0], spec[1], spec[2], diff[0], diff[1], diff[2],
                        spec_led if keep_led else None, diff_led if keep_led else None)
