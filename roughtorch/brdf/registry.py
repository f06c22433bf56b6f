"""Registry of the BRDF models: names, functions, modules, parameters, ranges, isotropic equivalents.

``MODELS[name]`` is a :class:`ModelInfo`; :func:`evaluate` calls a model by name.  Every model has the
signature ``f(wi, wo, normal, tangent, *params, **options)`` and returns ``f_r`` in ``sr^-1`` without the
cosine factor (see ``roughtorch.brdf``).

``isotropic_equivalents`` maps each parameter to an expression in ``alpha``, the isotropic Beckmann RMS
slope, giving the conventional isotropic counterpart of that lobe (Walter 2007: Blinn-Phong
``n = 2/alpha^2 - 2``; Ward and Beckmann share ``alpha``; GGX uses the same number, a lobe of similar
width but heavier tails).  These are *name* equivalences for initialisation and plots, not fits: the
lobes differ in shape, which is what ``roughtorch.mapping`` look-up tables are for.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
    * E. Heitz. "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs". JCGT 3(2), 2014.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import torch
from torch import nn

from .._checks import validate_choice
from ..errors import RoughtorchError
from .ashikhmin_shirley import AshikhminShirley, ashikhmin_shirley
from .blinn_phong import BlinnPhong, blinn_phong
from .lambert import Lambert, lambert
from .microfacet import GGX, Beckmann, beckmann, ggx
from .ward import Ward, ward

__all__ = ["ModelInfo", "MODELS", "evaluate"]


def _exponent(alpha: torch.Tensor) -> torch.Tensor:
    return (2.0 / (alpha * alpha) - 2.0).clamp(min=0.0)


@dataclass(frozen=True)
class ModelInfo:
    """Description of one BRDF model.

    Attributes:
        name: registry key.
        function: the model function ``f(wi, wo, normal, tangent, **params)``.
        module: the ``nn.Module`` class wrapping ``function``.
        params: required parameter names, in positional order after ``tangent``.
        optional: optional parameter names (default ``None``: no Fresnel), in positional order.
        ranges: documented valid (tested) range ``(lo, hi)`` per parameter name.
        isotropic_equivalents: parameter name -> expression in the Beckmann ``alpha`` (module docstring).
        reference: the publication the formula follows.

    Examples:
        >>> info = MODELS['blinn_phong']
        >>> info.params, info.optional, info.ranges['exponent']
        (('exponent',), (), (0.0, 20000.0))
    """

    name: str
    function: Callable[..., torch.Tensor]
    module: type[nn.Module]
    params: tuple[str, ...]
    optional: tuple[str, ...]
    ranges: Mapping[str, tuple[float, float]]
    isotropic_equivalents: Mapping[str, str]
    reference: str
    _iso: Mapping[str, Callable[[torch.Tensor], torch.Tensor]] = field(default_factory=dict, repr=False)

    def isotropic(self, alpha: torch.Tensor | float) -> dict[str, torch.Tensor]:
        """Evaluate :attr:`isotropic_equivalents` at the Beckmann ``alpha`` (tensor or number)."""
        a = alpha if isinstance(alpha, torch.Tensor) else torch.tensor(float(alpha), dtype=torch.float64)
        return {k: fn(a) for k, fn in self._iso.items()}


_ALPHA = (1e-3, 1.0)
_F0 = (0.0, 1.0)
_IOR = (1.0, 3.0)
_EXP = (0.0, 2.0e4)


def _same(a: torch.Tensor) -> torch.Tensor:
    return a


MODELS: Mapping[str, ModelInfo] = MappingProxyType({
    "lambert": ModelInfo(
        "lambert", lambert, Lambert, (), (), {}, {}, "Lambert 1760; f = 1/pi",
    ),
    "ward": ModelInfo(
        "ward", ward, Ward, ("alpha_u", "alpha_v"), ("f0",),
        {"alpha_u": _ALPHA, "alpha_v": _ALPHA, "f0": _F0},
        {"alpha_u": "alpha", "alpha_v": "alpha"},
        "Ward 1992; Walter 2005, Notes on the Ward BRDF",
        {"alpha_u": _same, "alpha_v": _same},
    ),
    "beckmann": ModelInfo(
        "beckmann", beckmann, Beckmann, ("alpha_u", "alpha_v"), ("f0", "ior"),
        {"alpha_u": _ALPHA, "alpha_v": _ALPHA, "f0": _F0, "ior": _IOR},
        {"alpha_u": "alpha", "alpha_v": "alpha"},
        "Cook & Torrance 1982; Walter et al. 2007; Heitz 2014 (Smith, anisotropic)",
        {"alpha_u": _same, "alpha_v": _same},
    ),
    "ggx": ModelInfo(
        "ggx", ggx, GGX, ("alpha_u", "alpha_v"), ("f0", "ior"),
        {"alpha_u": _ALPHA, "alpha_v": _ALPHA, "f0": _F0, "ior": _IOR},
        {"alpha_u": "alpha", "alpha_v": "alpha"},
        "Walter et al. 2007 (GGX); Heitz 2014 (Smith, anisotropic)",
        {"alpha_u": _same, "alpha_v": _same},
    ),
    "blinn_phong": ModelInfo(
        "blinn_phong", blinn_phong, BlinnPhong, ("exponent",), (),
        {"exponent": _EXP},
        {"exponent": "max(0, 2 / alpha**2 - 2)"},
        "Blinn 1977; (n+8)/(8 pi) normalisation, Akenine-Moeller et al. RTR3 7.6",
        {"exponent": _exponent},
    ),
    "ashikhmin_shirley": ModelInfo(
        "ashikhmin_shirley", ashikhmin_shirley, AshikhminShirley, ("n_u", "n_v"), ("f0",),
        {"n_u": _EXP, "n_v": _EXP, "f0": _F0},
        {"n_u": "max(0, 2 / alpha**2 - 2)", "n_v": "max(0, 2 / alpha**2 - 2)"},
        "Ashikhmin & Shirley 2000, eq. 4",
        {"n_u": _exponent, "n_v": _exponent},
    ),
})


def evaluate(
    model_name: str,
    wi: torch.Tensor,
    wo: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor | None,
    **params,
) -> torch.Tensor:
    """Evaluate the model ``model_name`` (a key of :data:`MODELS`) with keyword parameters.

    Options of a model (``masking=``, ``normalization=``) pass through as keywords too.

    Raises:
        RoughtorchError: unknown model, a required parameter missing, or an unknown parameter.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> round(float(evaluate('ward', wi, wo, n, t, alpha_u=0.2, alpha_v=0.2)), 4)
        2.4868
        >>> MODELS['ggx'].params
        ('alpha_u', 'alpha_v')
    """
    info = MODELS[validate_choice(model_name, tuple(MODELS), "model")]
    options = {"masking"} if model_name in ("beckmann", "ggx") else (
        {"normalization"} if model_name == "blinn_phong" else set())
    missing = [p for p in info.params if p not in params]
    if missing:
        raise RoughtorchError(f"{model_name}: missing parameter(s) {', '.join(missing)}; needs {info.params}")
    unknown = [k for k in params if k not in info.params + info.optional and k not in options]
    if unknown:
        raise RoughtorchError(
            f"{model_name}: unknown parameter(s) {', '.join(unknown)}; accepts {info.params + info.optional}"
        )
    return info.function(wi, wo, normal, tangent, **params)
