"""Shared per-sample geometry of the BRDF models: input checks, local frame, halfway vector, masks.

Conventions (all models):

* ``wi``, ``wo``, ``normal``: unit vectors, shape ``(..., 3)``, pointing *away* from the surface (toward the
  light and toward the camera).  They are used as given (not renormalised).
* ``tangent``: the direction of the first roughness parameter (the ``u`` axis).  It is made orthogonal to
  ``normal`` (Gram-Schmidt) and normalised here, so an approximately tangent vector is fine; it must not be
  parallel to the normal.  Bitangent ``b = cross(normal, t)``, so ``(t, b, n)`` is right-handed.
* Local coordinates of a vector ``v``: ``(v.t, v.b, v.n)``.
* A sample is *valid* iff ``n.wi > 0`` and ``n.wo > 0``; every model returns exactly 0 elsewhere.  Invalid
  samples are evaluated on the benign stand-in ``wi = wo = n`` and then masked (the "double where"
  trick), so neither the value nor the gradient can be NaN/Inf there (``wi == -wo`` included).
* Cosines of valid samples are floored at ``torch.finfo(dtype).eps`` in denominators, so a sample a few
  ulps above the horizon stays finite (the floor changes nothing above ``cos = eps``).
* Parameters are tensors broadcastable to the leading dims, or Python numbers; they are clamped into the
  domain documented by each model (a per-pixel path cannot raise on data).

References:
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
    * E. Heitz. "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs". JCGT 3(2), 2014.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ShapeError
from ..statistics import dot as _dot

__all__ = ["Geometry", "geometry", "as_param", "broadcast_params"]


@dataclass(frozen=True)
class Geometry:
    """Local quantities of a batch of ``(wi, wo)`` pairs; every tensor has the broadcast leading shape.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0])
        >>> g = geometry(torch.tensor([0.6, 0.0, -0.8]), n, n, None)  # light below the horizon
        >>> bool(g.valid), float(g.mask(torch.tensor(5.0)))
        (False, 0.0)
    """

    valid: torch.Tensor  # bool, n.wi > 0 and n.wo > 0
    cos_i: torch.Tensor  # n.wi, floored at eps (stand-in 1 where invalid)
    cos_o: torch.Tensor  # n.wo, floored at eps
    xi: torch.Tensor  # wi.t
    yi: torch.Tensor  # wi.b
    xo: torch.Tensor  # wo.t
    yo: torch.Tensor  # wo.b
    hx: torch.Tensor  # unit halfway vector h = (wi + wo)/|wi + wo|, local coordinates
    hy: torch.Tensor
    hz: torch.Tensor  # floored at eps
    cos_d: torch.Tensor  # wi.h = wo.h = |wi + wo| / 2 (exact for unit inputs), floored at eps
    eps: float
    tiny: float

    def mask(self, value: torch.Tensor) -> torch.Tensor:
        """``value`` where the sample is valid, exactly 0 elsewhere (the gradient is 0 there too)."""
        return torch.where(self.valid, value, torch.zeros((), dtype=value.dtype, device=value.device))


def _check_vector(x: object, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape (..., 3), got {type(x).__name__}")
    if not torch.is_floating_point(x):
        raise ShapeError(f"{name}: expected a floating-point tensor of shape (..., 3), got {x.dtype}")
    if x.dim() < 1 or x.shape[-1] != 3:
        raise ShapeError(f"{name}: expected shape (..., 3), got {tuple(x.shape)}")
    return x


def geometry(
    wi: torch.Tensor, wo: torch.Tensor, normal: torch.Tensor, tangent: torch.Tensor | None
) -> Geometry:
    """Check the direction inputs and compute the local geometry (module docstring for conventions).

    Raises:
        ShapeError: a vector is not a floating tensor of shape ``(..., 3)``, the vectors differ in dtype or
            device, or their leading dims do not broadcast.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> g = geometry(torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8]), n, t)
        >>> bool(g.valid), round(float(g.cos_i), 6), round(float(g.hz), 6), round(float(g.cos_d), 6)
        (True, 0.8, 1.0, 0.8)
    """
    names = ("wi", "wo", "normal", "tangent")
    vecs = [wi, wo, normal] + ([tangent] if tangent is not None else [])
    for v, n in zip(vecs, names):
        _check_vector(v, n)
    for v, n in zip(vecs[1:], names[1:]):
        if v.dtype != wi.dtype or v.device != wi.device:
            raise ShapeError(
                f"{n}: expected dtype {wi.dtype} on {wi.device} like wi, got {v.dtype} on {v.device}"
            )
    try:
        torch.broadcast_shapes(*(v.shape for v in vecs))
    except RuntimeError as err:
        shapes = ", ".join(f"{n}={tuple(v.shape)}" for v, n in zip(vecs, names))
        raise ShapeError(f"direction inputs do not broadcast: {shapes}") from err

    fi = torch.finfo(wi.dtype)
    eps, tiny = float(fi.eps), float(fi.tiny)
    valid = (_dot(wi, normal) > 0) & (_dot(wo, normal) > 0)
    v3 = valid.unsqueeze(-1)
    wi_s = torch.where(v3, wi, normal)
    wo_s = torch.where(v3, wo, normal)

    cos_i = _dot(wi_s, normal).clamp(min=eps)
    cos_o = _dot(wo_s, normal).clamp(min=eps)

    if tangent is None:
        # Any frame will do for isotropic models: build one from the normal without branching.
        helper = torch.where(
            (normal[..., :1].abs() < 0.9), torch.tensor([1.0, 0.0, 0.0], dtype=wi.dtype, device=wi.device),
            torch.tensor([0.0, 1.0, 0.0], dtype=wi.dtype, device=wi.device),
        )
        tangent = helper
    t = tangent - _dot(tangent, normal).unsqueeze(-1) * normal
    t = t * torch.rsqrt(_dot(t, t).clamp(min=tiny)).unsqueeze(-1)
    t, n_b = torch.broadcast_tensors(t, normal)
    b = torch.linalg.cross(n_b, t, dim=-1)

    s = wi_s + wo_s
    s_len = torch.sqrt(_dot(s, s).clamp(min=tiny))
    hx = _dot(s, t) / s_len
    hy = _dot(s, b) / s_len
    hz = ((cos_i + cos_o) / s_len).clamp(min=eps)
    cos_d = (0.5 * s_len).clamp(min=eps, max=1.0)

    shape = torch.broadcast_shapes(valid.shape, hx.shape, cos_i.shape, cos_o.shape)

    def e(x: torch.Tensor) -> torch.Tensor:
        return x.expand(shape)

    return Geometry(
        valid=e(valid), cos_i=e(cos_i), cos_o=e(cos_o),
        xi=e(_dot(wi_s, t)), yi=e(_dot(wi_s, b)), xo=e(_dot(wo_s, t)), yo=e(_dot(wo_s, b)),
        hx=e(hx), hy=e(hy), hz=e(hz), cos_d=e(cos_d), eps=eps, tiny=tiny,
    )


def as_param(
    p: torch.Tensor | float, name: str, like: torch.Tensor, lo: float | None = None, hi: float | None = None
) -> torch.Tensor:
    """A parameter as a tensor on ``like``'s device and dtype, clamped into ``[lo, hi]``.

    Python numbers are converted; tensors must be floating point with ``like``'s dtype and device (no silent
    casts that would cut the autograd graph's precision).

    Raises:
        ShapeError: a tensor parameter of another dtype/device, or not floating point.

    Examples:
        >>> as_param(0.5, 'alpha', torch.zeros(2, 3), lo=1e-3).shape
        torch.Size([])
        >>> round(float(as_param(torch.tensor(-1.0), 'alpha', torch.zeros(()), lo=1e-3)), 6)  # clamped into the domain
        0.001
    """
    if isinstance(p, torch.Tensor):
        if not torch.is_floating_point(p):
            raise ShapeError(f"{name}: expected a floating-point tensor, got {p.dtype}")
        if p.dtype != like.dtype or p.device != like.device:
            raise ShapeError(
                f"{name}: expected dtype {like.dtype} on {like.device} like the directions, "
                f"got {p.dtype} on {p.device}"
            )
        t = p
    elif isinstance(p, (int, float)) and not isinstance(p, bool):
        t = torch.tensor(float(p), dtype=like.dtype, device=like.device)
    else:
        raise ShapeError(f"{name}: expected a tensor or a real number, got {type(p).__name__}")
    if lo is not None or hi is not None:
        t = t.clamp(min=lo, max=hi)
    return t


def broadcast_params(g: Geometry, **params: torch.Tensor) -> None:
    """Raise a one-line :class:`ShapeError` if parameters do not broadcast against the directions.

    Examples:
        >>> n = torch.tensor([0.0, 0.0, 1.0])
        >>> g = geometry(n.expand(4, 3), n.expand(4, 3), n.expand(4, 3), None)
        >>> broadcast_params(g, alpha=torch.ones(4))  # broadcastable: returns None, raises ShapeError otherwise
    """
    try:
        torch.broadcast_shapes(g.valid.shape, *(p.shape for p in params.values()))
    except RuntimeError as err:
        shapes = ", ".join(f"{k}={tuple(v.shape)}" for k, v in params.items())
        raise ShapeError(
            f"parameters do not broadcast against the directions' leading shape {tuple(g.valid.shape)}: {shapes}"
        ) from err
