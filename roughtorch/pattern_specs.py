"""Illumination conditions as exact polynomials of the direction: the capture spec's presets, explicit
patterns and the named condition sets (conventions in :mod:`roughtorch.patterns`, which re-exports every
name here).

Torch-free: the capture manifest's parser reads patterns before torch is imported (so ``roughtorch fit``
starts decoding images while torch loads, :mod:`roughtorch.io.prefetch`); a :class:`Pattern` makes its
tensors and evaluates itself with torch when asked.
"""
from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .errors import PatternError, validate_choice

if TYPE_CHECKING:
    from torch import Tensor

__all__ = ["PRESET_NAMES", "SH_CONSTANTS", "Pattern", "evaluate_patterns", "parse_pattern", "preset", "sh_pattern", "sh_polynomial",
           "PAPER_ISOTROPIC_7", "SH_9", "GRADIENT_9", "LIMITED_7", "NAMED_SETS", "NAMED_SET_ALIASES", "named_set",
           "parse_pattern_names"]

_AXES = {"x": 0, "y": 1, "z": 2}

# (l, m) -> (A, b, c) of the *unnormalised* real SH polynomial P_lm with Y_lm = k_lm * P_lm, and max|P_lm|
# over the unit sphere.  Exact rationals; the orthonormalisation constants k_lm are in SH_CONSTANTS.
_SH_POLY: dict[tuple[int, int], tuple[list[list[float]], list[float], float, float]] = {
    (0, 0): ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], [0, 0, 0], 1.0, 1.0),
    (1, -1): ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], [0, 1, 0], 0.0, 1.0),
    (1, 0): ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], [0, 0, 1], 0.0, 1.0),
    (1, 1): ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], [1, 0, 0], 0.0, 1.0),
    (2, -2): ([[0, 0.5, 0], [0.5, 0, 0], [0, 0, 0]], [0, 0, 0], 0.0, 0.5),  # xy
    (2, -1): ([[0, 0, 0], [0, 0, 0.5], [0, 0.5, 0]], [0, 0, 0], 0.0, 0.5),  # yz
    (2, 0): ([[0, 0, 0], [0, 0, 0], [0, 0, 3]], [0, 0, 0], -1.0, 2.0),  # 3z^2 - 1
    (2, 1): ([[0, 0, 0.5], [0, 0, 0], [0.5, 0, 0]], [0, 0, 0], 0.0, 0.5),  # xz
    (2, 2): ([[1, 0, 0], [0, -1, 0], [0, 0, 0]], [0, 0, 0], 0.0, 1.0),  # x^2 - y^2
}
SH_CONSTANTS: dict[tuple[int, int], float] = {
    (0, 0): 0.5 / math.sqrt(math.pi),
    (1, -1): math.sqrt(3 / (4 * math.pi)),
    (1, 0): math.sqrt(3 / (4 * math.pi)),
    (1, 1): math.sqrt(3 / (4 * math.pi)),
    (2, -2): math.sqrt(15 / (4 * math.pi)),
    (2, -1): math.sqrt(15 / (4 * math.pi)),
    (2, 0): math.sqrt(5 / (16 * math.pi)),
    (2, 1): math.sqrt(15 / (4 * math.pi)),
    (2, 2): math.sqrt(15 / (16 * math.pi)),
}
"""Orthonormalisation constants ``k_lm`` of the real spherical harmonics, ``Y_lm = k_lm P_lm`` (l <= 2)."""

PRESET_NAMES: tuple[str, ...] = (
    ("const", "x", "y", "z", "-x", "-y", "-z", "xx", "yy", "zz", "xy", "xz", "yz")
    + tuple(f"sh:{l},{m}" for l in range(3) for m in range(-l, l + 1))
)

_SH_RE = re.compile(r"^sh:\s*(-?\d+)\s*,\s*(-?\d+)$")


@dataclass(frozen=True)
class Pattern:
    """One illumination condition ``E(w) = w^T A w + b . w + c`` (float64, exact).

    Attributes:
        A: symmetric 3x3 as nested tuples.
        b: 3-tuple.
        c: scalar.
        name: preset name or ``"custom"``.

    Examples:
        >>> import torch
        >>> p = preset('xy')  # (1 + 2 w_x w_y) / 2
        >>> float(p(torch.tensor([math.sqrt(0.5), math.sqrt(0.5), 0.0], dtype=torch.float64)))
        1.0
        >>> p.scaled(2.0).name
        'xy*2'
    """

    A: tuple[tuple[float, float, float], ...]
    b: tuple[float, float, float]
    c: float
    name: str = "custom"

    def scaled(self, gain: float) -> "Pattern":
        g = float(gain)
        return Pattern(
            tuple(tuple(g * a for a in row) for row in self.A),  # type: ignore[arg-type]
            tuple(g * v for v in self.b),  # type: ignore[arg-type]
            g * self.c,
            self.name if g == 1.0 else f"{self.name}*{g:g}",
        )

    def tensors(self, dtype=None, device=None) -> tuple[Tensor, Tensor, Tensor]:
        """``(A (3, 3), b (3,), c ())`` tensors (default float64)."""
        import torch

        dtype = torch.float64 if dtype is None else dtype
        return (
            torch.tensor(self.A, dtype=dtype, device=device),
            torch.tensor(self.b, dtype=dtype, device=device),
            torch.tensor(self.c, dtype=dtype, device=device),
        )

    def __call__(self, w: Tensor) -> Tensor:
        """Evaluate at directions ``w`` of shape ``(..., 3)``; returns ``(...)``."""
        A, b, c = self.tensors(w.dtype, w.device)
        return evaluate_patterns(A[None], b[None], c[None], w)[..., 0]


def evaluate_patterns(A: Tensor, b: Tensor, c: Tensor, w: Tensor) -> Tensor:
    """Evaluate ``P`` polynomials at directions.

    Args:
        A: ``(P, 3, 3)``, b: ``(P, 3)``, c: ``(P,)``.
        w: ``(..., 3)`` directions.

    Returns:
        ``(..., P)``: ``E_p(w) = w^T A_p w + b_p . w + c_p``.

    Examples:
        >>> import torch
        >>> from roughtorch.patterns import PatternSet
        >>> ps = PatternSet.from_specs(['const', 'z', 'zz'])
        >>> evaluate_patterns(ps.A, ps.b, ps.c, torch.tensor([[0.0, 0.6, 0.8]], dtype=torch.float64))
        tensor([[1.0000, 0.9000, 0.6400]], dtype=torch.float64)
    """
    import torch

    quad = torch.einsum("...i,pij,...j->...p", w, A.to(w), w)
    return quad + w @ b.to(w).transpose(0, 1) + c.to(w)


def _make(A, b, c, name) -> Pattern:
    return Pattern(
        tuple(tuple(float(v) for v in row) for row in A),  # type: ignore[arg-type]
        tuple(float(v) for v in b),  # type: ignore[arg-type]
        float(c),
        name,
    )


def sh_polynomial(l: int, m: int) -> Pattern:
    """The real SH ``Y_lm`` itself (with its orthonormalisation constant) as an exact polynomial.

    Examples:
        >>> import torch
        >>> from roughtorch.patterns import real_sh
        >>> w = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> torch.allclose(sh_polynomial(2, 1)(w), real_sh(w)[:, 7])  # the same Y_2,1 as real_sh, index l(l+1)+m
        True
    """
    if (l, m) not in _SH_POLY:
        raise PatternError(f"spherical harmonic (l={l}, m={m}) is not available: expected 0 <= l <= 2, |m| <= l")
    A, b, c, _ = _SH_POLY[(l, m)]
    k = SH_CONSTANTS[(l, m)]
    return _make([[k * v for v in row] for row in A], [k * v for v in b], k * c, f"Y{l},{m}")


def sh_pattern(l: int, m: int) -> Pattern:
    """The spec's non-negative SH preset ``sh:l,m`` = (1 + Y_lm / max|Y_lm|) / 2, and ``sh:0,0`` = 1.

    Examples:
        >>> p = sh_pattern(1, 0)  # (1 + Y_10 / max|Y_10|) / 2 = (1 + z) / 2
        >>> p.b, p.c
        ((0.0, 0.0, 0.5), 0.5)
    """
    if (l, m) not in _SH_POLY:
        raise PatternError(f"unknown preset 'sh:{l},{m}': expected 0 <= l <= 2 and -l <= m <= l")
    name = f"sh:{l},{m}"
    if l == 0:
        return _make([[0] * 3] * 3, [0, 0, 0], 1.0, name)
    A, b, c, mx = _SH_POLY[(l, m)]
    s = 0.5 / mx
    return _make([[s * v for v in row] for row in A], [s * v for v in b], 0.5 + s * c, name)


def preset(name: str) -> Pattern:
    """The polynomial of a preset of the capture spec (see the module docstring for the table).

    Examples:
        >>> p = preset('x')  # (1 + w_x) / 2
        >>> p.b, p.c
        ((0.5, 0.0, 0.0), 0.5)
        >>> import torch
        >>> [round(float(v), 6) for v in p(torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]]))]
        [1.0, 0.0, 0.5]
    """
    if not isinstance(name, str):
        raise PatternError(f"pattern preset must be a string, got {type(name).__name__}")
    key = name.strip()
    zero = [[0.0] * 3 for _ in range(3)]
    if key == "const":
        return _make(zero, [0, 0, 0], 1.0, key)
    if key in _AXES or (key.startswith("-") and key[1:] in _AXES):
        sign = -1.0 if key.startswith("-") else 1.0
        b = [0.0, 0.0, 0.0]
        b[_AXES[key.lstrip("-")]] = 0.5 * sign
        return _make(zero, b, 0.5, key)
    if len(key) == 2 and key[0] in _AXES and key[1] in _AXES:
        i, j = _AXES[key[0]], _AXES[key[1]]
        A = [[0.0] * 3 for _ in range(3)]
        if i == j:
            A[i][i] = 1.0
            return _make(A, [0, 0, 0], 0.0, key)
        if i < j:
            A[i][j] = A[j][i] = 0.5  # (1 + 2 w_i w_j)/2 = 1/2 + w_i w_j
            return _make(A, [0, 0, 0], 0.5, key)
    m = _SH_RE.match(key)
    if m:
        return sh_pattern(int(m.group(1)), int(m.group(2)))
    raise PatternError(f"unknown pattern preset {name!r}: expected one of {', '.join(PRESET_NAMES)}")


def _as_matrix(value, what: str) -> list[list[float]]:
    try:
        rows = [[float(v) for v in row] for row in value]
    except (TypeError, ValueError):
        raise PatternError(f"{what}: expected a 3x3 array of numbers") from None
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        raise PatternError(f"{what}: expected a 3x3 array of numbers")
    return rows


def parse_pattern(spec: str | Mapping | Pattern, gain: float | None = None) -> Pattern:
    """A pattern from a preset name, an explicit ``{"A", "b", "c"}`` mapping (optional ``"gain"``) or a Pattern.

    An explicit ``A`` must be symmetric (to 1e-12 relative); ``b`` defaults to zero and ``c`` to zero.
    The gain multiplies the whole polynomial.

    Examples:
        >>> parse_pattern({'A': [[0, 0, 0], [0, 0, 0], [0, 0, 1]], 'c': 0.5, 'gain': 2}).c  # gain scales the polynomial
        1.0
        >>> parse_pattern('zz', gain=0.5).A[2][2]
        0.5
    """
    if isinstance(spec, Pattern):
        pat = spec
    elif isinstance(spec, str):
        pat = preset(spec)
    elif isinstance(spec, Mapping):
        unknown = set(spec) - {"A", "b", "c", "gain", "name"}
        if unknown:
            raise PatternError(f"explicit pattern: unknown field(s) {sorted(unknown)}: expected A, b, c, gain")
        if "A" not in spec and "b" not in spec and "c" not in spec:
            raise PatternError("explicit pattern: expected at least one of A, b, c")
        A = _as_matrix(spec.get("A", [[0] * 3] * 3), "explicit pattern A")
        for i in range(3):
            for j in range(i + 1, 3):
                if abs(A[i][j] - A[j][i]) > 1e-12 * max(1.0, abs(A[i][j]), abs(A[j][i])):
                    raise PatternError(f"explicit pattern A: expected a symmetric matrix, A[{i}][{j}] != A[{j}][{i}]")
        try:
            b = [float(v) for v in spec.get("b", [0, 0, 0])]
            c = float(spec.get("c", 0.0))
        except (TypeError, ValueError):
            raise PatternError("explicit pattern: b must be 3 numbers and c a number") from None
        if len(b) != 3:
            raise PatternError("explicit pattern b: expected 3 numbers")
        vals = [v for row in A for v in row] + b + [c]
        if not all(math.isfinite(v) for v in vals):
            raise PatternError("explicit pattern: coefficients must be finite")
        pat = _make(A, b, c, str(spec.get("name", "custom")))
        if "gain" in spec:
            g = spec["gain"]
            if not isinstance(g, (int, float)) or isinstance(g, bool) or not math.isfinite(g) or g <= 0:
                raise PatternError(f"pattern gain: expected a positive finite number, got {g!r}")
            pat = pat.scaled(float(g))
    else:
        raise PatternError(f"pattern: expected a preset string or an object with A, b, c; got {type(spec).__name__}")
    if gain is not None:
        if not math.isfinite(gain) or gain <= 0:
            raise PatternError(f"pattern gain: expected a positive finite number, got {gain!r}")
        pat = pat.scaled(gain)
    return pat


# Named sets used throughout (paper §3, §5.1, §5.2).
SH_9: tuple[str, ...] = tuple(f"sh:{l},{m}" for l in range(3) for m in range(-l, l + 1))
"""The 9 real SH conditions up to l = 2 (anisotropic capture, paper §3 and §6)."""
GRADIENT_9: tuple[str, ...] = ("const", "x", "y", "z", "xx", "yy", "xy", "xz", "yz")
"""Constant, 3 linear and 5 second-order gradients (zz follows from tr M2 = M0)."""
PAPER_ISOTROPIC_7: tuple[str, ...] = ("const", "x", "y", "z", "sh:2,0", "sh:2,1", "sh:2,2")
"""The paper's 7 isotropic conditions: constant, 3 linear and Z^2, XZ, X^2 - Y^2 (paper §3)."""
LIMITED_7: tuple[str, ...] = ("const", "x", "-x", "y", "-y", "xx", "yy")
"""Limited-coverage set (LCD panel / reflective dome): forward and reverse gradients, xx, yy (eq. 9)."""

NAMED_SETS: dict[str, tuple[str, ...]] = {
    "sh9": SH_9,
    "gradient9": GRADIENT_9,
    "isotropic7": PAPER_ISOTROPIC_7,
    "limited7": LIMITED_7,
}
"""The one registry of named condition sets (command lines, ONNX export): name -> preset names."""
NAMED_SET_ALIASES: dict[str, str] = {"iso7": "isotropic7"}
"""Other accepted spellings of a :data:`NAMED_SETS` key."""


def named_set(name: str) -> tuple[str, ...]:
    """The preset names of a named set of :data:`NAMED_SETS` (or an alias of one), case-insensitive.

    Raises:
        ChoiceError: ``name`` is neither a key of :data:`NAMED_SETS` nor of :data:`NAMED_SET_ALIASES`.

    Examples:
        >>> named_set("iso7") == named_set("isotropic7") == PAPER_ISOTROPIC_7
        True
        >>> len(named_set("SH9"))
        9
    """
    key = str(name).strip().lower()
    key = NAMED_SET_ALIASES.get(key, key)
    return NAMED_SETS[validate_choice(key, tuple(NAMED_SETS) + tuple(NAMED_SET_ALIASES), "named pattern set")]


def parse_pattern_names(text: str) -> tuple[str, ...]:
    """Condition specs from a command-line string: a named set, or a list of presets.

    The list is separated by ``;`` when the text holds a ``;`` or an ``sh:l,m`` preset (whose own comma
    would split it), else by ``,``.  The presets themselves are checked when the set is built
    (:meth:`PatternSet.from_specs`).

    Raises:
        PatternError: the text names no condition.

    Examples:
        >>> parse_pattern_names("limited7") == LIMITED_7
        True
        >>> parse_pattern_names("const, x,y")
        ('const', 'x', 'y')
        >>> parse_pattern_names("const;sh:2,1")
        ('const', 'sh:2,1')
    """
    key = str(text).strip()
    canonical = NAMED_SET_ALIASES.get(key.lower(), key.lower())
    if canonical in NAMED_SETS:
        return NAMED_SETS[canonical]
    sep = ";" if (";" in key or "sh:" in key) else ","
    specs = tuple(s.strip() for s in key.split(sep) if s.strip())
    if not specs:
        raise PatternError(f"conditions: expected a named set ({', '.join(NAMED_SETS)}) or a list of presets, "
                           f"got {text!r}")
    return specs
