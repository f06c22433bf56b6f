"""Illumination conditions as quadratic polynomials of the direction, and the emitters that show them.

Conventions (capture format v1; its JSON Schema ships as ``roughtorch/data/capture.schema.json``):

* Directions ``w`` are unit 3-vectors in the right-handed stage frame, pointing *away from the object*
  (toward the light).  Per-pixel math keeps vectors in the last dimension, shape ``(..., 3)``.
* A pattern is the radiance the emitter sends toward the object from ``w``; every v1 pattern is
  ``E(w) = w^T A w + b . w + c`` with ``A`` symmetric ``(3, 3)``, ``b`` ``(3,)`` and ``c`` scalar.
* Presets (spec table): ``const`` = 1; ``x``/``y``/``z`` = (1 + w_i)/2; ``-x``/``-y``/``-z`` = (1 - w_i)/2;
  ``xx``/``yy``/``zz`` = w_i^2; ``xy``/``xz``/``yz`` = (1 + 2 w_i w_j)/2;
  ``sh:l,m`` (l <= 2) = (1 + Y_lm(w) / max|Y_lm|)/2 and ``sh:0,0`` = 1.
* Real spherical harmonics in the graphics convention, no Condon-Shortley phase, orthonormal on the
  sphere: Y_00 = 1/(2 sqrt(pi)); Y_1,-1 = c1 y, Y_1,0 = c1 z, Y_1,1 = c1 x with c1 = sqrt(3/(4 pi));
  Y_2,-2 = c2 xy, Y_2,-1 = c2 yz, Y_2,1 = c2 xz with c2 = sqrt(15/(4 pi)); Y_2,0 = c20 (3 z^2 - 1) with
  c20 = sqrt(5/(16 pi)); Y_2,2 = c22 (x^2 - y^2) with c22 = sqrt(15/(16 pi)).  Ordering index
  ``l * (l + 1) + m``.

Pattern coefficients are kept in float64 (they are exact small rationals) and cast to the caller's
dtype and device when used, as e3nn does with its constants.

Emitters (paper §5.1): a continuous sphere (ideal), a cone of given half-angle around an axis (LCD panel,
reflective dome: nothing is emitted outside it), and a discrete list of LEDs with weights (LED ``i``
shines ``E(l_i) * weight_i``; a pattern is then evaluated at each LED).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * R. Ramamoorthi, P. Hanrahan. "An Efficient Representation for Irradiance Environment Maps".
      SIGGRAPH 2001 (real spherical harmonics).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from ._float64 import Float64Module
from .errors import PatternError, ShapeError, validate_choice
from .pattern_specs import (
    GRADIENT_9,
    LIMITED_7,
    NAMED_SET_ALIASES,
    NAMED_SETS,
    PAPER_ISOTROPIC_7,
    PRESET_NAMES,
    SH_9,
    SH_CONSTANTS,
    Pattern,
    evaluate_patterns,
    named_set,
    parse_pattern,
    parse_pattern_names,
    preset,
    sh_pattern,
    sh_polynomial,
)

__all__ = [
    "PRESET_NAMES",
    "Pattern",
    "PatternSet",
    "parse_pattern",
    "preset",
    "sh_pattern",
    "sh_polynomial",
    "real_sh",
    "evaluate_patterns",
    "EvaluatePatterns",
    "Emitter",
    "ContinuousEmitter",
    "ConeEmitter",
    "LEDEmitter",
    "PAPER_ISOTROPIC_7",
    "SH_9",
    "GRADIENT_9",
    "LIMITED_7",
    "NAMED_SETS",
    "NAMED_SET_ALIASES",
    "named_set",
    "parse_pattern_names",
]

class EvaluatePatterns(Float64Module):
    """Module form of :func:`evaluate_patterns` for a fixed :class:`PatternSet` (coefficients are buffers).

    Examples:
        >>> ps = PatternSet.from_specs(SH_9)
        >>> EvaluatePatterns(ps)(torch.zeros(2, 4, 3).float() + torch.tensor([0.0, 0.0, 1.0])).shape
        torch.Size([2, 4, 9])
    """

    def __init__(self, patterns: "PatternSet") -> None:
        super().__init__()
        self.register_buffer("A", patterns.A.clone())
        self.register_buffer("b", patterns.b.clone())
        self.register_buffer("c", patterns.c.clone())

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return evaluate_patterns(self.A, self.b, self.c, w)


@dataclass(frozen=True)
class PatternSet:
    """An ordered set of ``P`` illumination conditions.

    ``A``, ``b``, ``c`` are float64 CPU tensors of shapes ``(P, 3, 3)``, ``(P, 3)``, ``(P,)``.

    Examples:
        >>> ps = PatternSet.from_specs(LIMITED_7)
        >>> len(ps), ps.names[:3], tuple(ps.A.shape)
        (7, ['const', 'x', '-x'], (7, 3, 3))
    """

    patterns: tuple[Pattern, ...]
    A: torch.Tensor = field(init=False, repr=False, compare=False)
    b: torch.Tensor = field(init=False, repr=False, compare=False)
    c: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.patterns) == 0:
            raise PatternError("a pattern set needs at least one condition")
        object.__setattr__(self, "A", torch.tensor([p.A for p in self.patterns], dtype=torch.float64))
        object.__setattr__(self, "b", torch.tensor([p.b for p in self.patterns], dtype=torch.float64))
        object.__setattr__(self, "c", torch.tensor([p.c for p in self.patterns], dtype=torch.float64))

    @classmethod
    def from_specs(cls, specs: Iterable[str | Mapping | Pattern]) -> "PatternSet":
        """From preset names, explicit mappings or patterns, e.g. ``PatternSet.from_specs(SH_9)``."""
        return cls(tuple(parse_pattern(s) for s in specs))

    def __len__(self) -> int:
        return len(self.patterns)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.patterns]

    def __call__(self, w: torch.Tensor) -> torch.Tensor:
        """Evaluate all conditions at ``w`` ``(..., 3)``; returns ``(..., P)``."""
        return evaluate_patterns(self.A, self.b, self.c, w)


def real_sh(w: torch.Tensor, lmax: int = 2) -> torch.Tensor:
    """Orthonormal real spherical harmonics up to ``lmax`` <= 2 (graphics convention, no Condon-Shortley).

    Args:
        w: ``(..., 3)`` unit directions.
    Returns:
        ``(..., (lmax + 1)**2)`` in the order ``l * (l + 1) + m``.

    Examples:
        >>> w = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        >>> [round(v, 6) for v in real_sh(w, lmax=1).tolist()]  # Y_00 = 1/(2 sqrt(pi)), Y_10 = sqrt(3/(4 pi)) z
        [0.282095, 0.0, 0.488603, 0.0]
    """
    validate_choice(lmax, (0, 1, 2), "real_sh lmax")
    x, y, z = w.unbind(-1)
    k = {key: torch.as_tensor(v, dtype=torch.float64).to(w) for key, v in SH_CONSTANTS.items()}
    out = [k[(0, 0)] * torch.ones_like(x)]
    if lmax >= 1:
        out += [k[(1, -1)] * y, k[(1, 0)] * z, k[(1, 1)] * x]
    if lmax >= 2:
        out += [
            k[(2, -2)] * x * y,
            k[(2, -1)] * y * z,
            k[(2, 0)] * (3 * z * z - 1),
            k[(2, 1)] * x * z,
            k[(2, 2)] * (x * x - y * y),
        ]
    return torch.stack(out, dim=-1)


# --------------------------------------------------------------------------------------------- emitters
class Emitter:
    """Where and how an emitter can send light.  ``support(w)`` is the emitted fraction at ``w`` (0 or 1).

    Examples:
        >>> Emitter().support(torch.zeros(2, 3)).tolist()  # the base class emits everywhere
        [1.0, 1.0]
    """

    kind: str = "continuous"

    def support(self, w: torch.Tensor) -> torch.Tensor:
        return torch.ones_like(w[..., 0])


class ContinuousEmitter(Emitter):
    """Ideal emitter over the whole sphere of directions (as in simulation).

    Examples:
        >>> e = ContinuousEmitter()
        >>> e.kind, e.support(torch.tensor([[0.0, 0.0, -1.0]])).tolist()
        ('continuous', [1.0])
    """

    kind = "continuous"


class ConeEmitter(Emitter):
    """Emitter covering a cone of half-angle ``half_angle`` (radians) around ``axis`` (toward the camera).

    Models the LCD panel and the reflective dome of paper §5.1: outside the cone nothing is emitted.

    Examples:
        >>> e = ConeEmitter([0.0, 0.0, 1.0], math.radians(60))
        >>> e.support(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])).tolist()
        [1.0, 0.0]
    """

    kind = "cone"

    def __init__(self, axis: Sequence[float] | torch.Tensor, half_angle: float) -> None:
        a = torch.as_tensor(axis, dtype=torch.float64).reshape(3)
        n = torch.linalg.vector_norm(a)
        if not torch.isfinite(n) or n <= 0:
            raise ShapeError("ConeEmitter: axis must be a finite non-zero 3-vector")
        if not (0 < half_angle <= math.pi):
            raise ShapeError(f"ConeEmitter: half_angle must be in (0, pi] radians, got {half_angle}")
        self.axis = a / n
        self.half_angle = float(half_angle)
        self.cos_half = math.cos(self.half_angle)

    def support(self, w: torch.Tensor) -> torch.Tensor:
        return (w @ self.axis.to(w) >= self.cos_half).to(w.dtype)


class LEDEmitter(Emitter):
    """A discrete LED stage: ``N`` unit directions toward the LEDs and their weights.

    Weight = solid angle times calibrated intensity (spec ``lights.csv``); LED ``i`` shines
    ``E(l_i) * weight_i`` for pattern ``E``.

    Examples:
        >>> e = LEDEmitter(torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]))  # directions are normalised
        >>> len(e), e.directions[0].tolist(), round(float(e.weights.sum()), 6) == round(4 * math.pi, 6)
        (2, [0.0, 0.0, 1.0], True)
        >>> e.drive(PatternSet.from_specs(['const', 'z'])).tolist()
        [[1.0, 1.0], [1.0, 0.5]]
    """

    kind = "leds"

    def __init__(self, directions: torch.Tensor, weights: torch.Tensor | None = None) -> None:
        d = torch.as_tensor(directions, dtype=torch.float64)
        if d.dim() != 2 or d.shape[-1] != 3 or d.shape[0] == 0:
            raise ShapeError(f"LEDEmitter: directions must be (N, 3) with N >= 1, got {tuple(d.shape)}")
        n = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        if not torch.isfinite(d).all() or (n <= 0).any():
            raise ShapeError("LEDEmitter: directions must be finite and non-zero")
        self.directions = d / n
        if weights is None:
            w = torch.full((d.shape[0],), 4 * math.pi / d.shape[0], dtype=torch.float64)
        else:
            w = torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
            if w.shape[0] != d.shape[0]:
                raise ShapeError(f"LEDEmitter: {w.shape[0]} weights for {d.shape[0]} directions")
            if not torch.isfinite(w).all() or (w < 0).any():
                raise ShapeError("LEDEmitter: weights must be finite and non-negative")
        self.weights = w

    def __len__(self) -> int:
        return self.directions.shape[0]

    def drive(self, patterns: PatternSet) -> torch.Tensor:
        """Pattern values at each LED, ``(P, N)`` (before the LED weights)."""
        return patterns(self.directions).transpose(0, 1)

    def support(self, w: torch.Tensor) -> torch.Tensor:  # pragma: no cover - a discrete emitter has no density
        raise TypeError("LEDEmitter is discrete: integrate with its directions and weights, not a support")
