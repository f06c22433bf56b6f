"""Least-squares moment solve: per-pixel responses to P conditions -> (M0, M1, M2).

By linearity of light transport (paper eqs. 4-6) the response of a pixel with reflectance
function ``R(w)`` (BRDF x cosine over incident directions) to ``E(w) = w^T A w + b . w + c`` is::

    I = c M0 + b . M1 + tr(A M2),  M0 = int R,  M1 = int w R,  M2 = int w w^T R,  tr M2 = M0.

On a discrete LED stage the integrals become weighted sums over the LEDs; the algebra is identical.
With ``M0 = tr M2`` eliminated there are 9 unknowns, ordered::

    x = [M1_x, M1_y, M1_z, M2_xx, M2_yy, M2_zz, M2_xy, M2_xz, M2_yz]

and a condition contributes the row ``[b_x, b_y, b_z, A_xx + c, A_yy + c, A_zz + c, 2A_xy, 2A_xz, 2A_yz]``.
The operator is the Moore-Penrose pseudo-inverse of the ``(P, 9)`` design matrix, computed once in float64
when the solver is built.  A linear functional of ``x`` is *determined* by the set iff it lies in the row
space of the design matrix; for those the minimum-norm solution is exact (and least squares when
``P`` exceeds the rank, e.g. forward + reverse gradients).  A solver asked for a quantity that the set does
not determine is refused at construction, naming what is missing.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

from ._checks import check_floating, check_shape
from ._float64 import Float64Module
from .errors import PatternSetError, ShapeError
from .patterns import PatternSet

__all__ = [
    "UNKNOWNS",
    "design_matrix",
    "MomentSolver",
    "solve_moments",
    "moments_from_unknowns",
    "unknowns_from_moments",
    "responses_from_moments",
    "channel_operator",
    "apply_operator",
]

UNKNOWNS: tuple[str, ...] = ("M1_x", "M1_y", "M1_z", "M2_xx", "M2_yy", "M2_zz", "M2_xy", "M2_xz", "M2_yz")

_AX = "xyz"
# index of M2_ij in the unknown vector
_M2_INDEX = {(0, 0): 3, (1, 1): 4, (2, 2): 5, (0, 1): 6, (1, 0): 6, (0, 2): 7, (2, 0): 7, (1, 2): 8, (2, 1): 8}

# Quantities a solver can be asked for, as functionals of the unknowns (float64 rows).
def _functional(name: str) -> torch.Tensor:
    f = torch.zeros(9, dtype=torch.float64)
    if name == "M0":
        f[3:6] = 1.0
    elif name.startswith("M1_"):
        f[_AX.index(name[-1])] = 1.0
    elif name.startswith("M2_"):
        i, j = _AX.index(name[-2]), _AX.index(name[-1])
        f[_M2_INDEX[(i, j)]] = 1.0
    else:  # pragma: no cover - internal names only
        raise KeyError(name)
    return f


def _explain(name: str) -> str:
    if name == "M0":
        return "M0 (no constant-like condition: the total response is not determined)"
    if name.startswith("M1_"):
        return f"{name} (no first-order condition along {name[-1]})"
    i, j = name[-2], name[-1]
    if i == j:
        return f"{name} (no second-order condition along {i})"
    return f"{name} (no second-order condition for {i}{j})"


def design_matrix(patterns: PatternSet) -> torch.Tensor:
    """The ``(P, 9)`` float64 design matrix of a pattern set (module docstring for the row layout).

    Examples:
        >>> D = design_matrix(PatternSet.from_specs(["const", "x", "zz"]))  # (1 + w_x) / 2 -> row b_x = 0.5, M2 diag c
        >>> D.shape, D.dtype, D[1].tolist()
        (torch.Size([3, 9]), torch.float64, [0.5, 0.0, 0.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0])
    """
    A, b, c = patterns.A, patterns.b, patterns.c
    return torch.stack(
        [
            b[:, 0], b[:, 1], b[:, 2],
            A[:, 0, 0] + c, A[:, 1, 1] + c, A[:, 2, 2] + c,
            2 * A[:, 0, 1], 2 * A[:, 0, 2], 2 * A[:, 1, 2],
        ],
        dim=-1,
    )


def moments_from_unknowns(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split ``(..., 9)`` unknowns into ``M0 (...)``, ``M1 (..., 3)``, ``M2 (..., 3, 3)``.

    Examples:
        >>> x = torch.tensor([0.6, 0.0, 0.8, 0.36, 0.0, 0.64, 0.0, 0.48, 0.0])  # a delta lobe at w = (0.6, 0, 0.8)
        >>> m0, m1, m2 = moments_from_unknowns(x)
        >>> round(float(m0), 6), m1.tolist(), m2.shape, round(float(m2[2, 0]), 6)  # M0 = tr M2 = |w|^2 = 1
        (1.0, [0.6000000238418579, 0.0, 0.800000011920929], torch.Size([3, 3]), 0.48)
    """
    m1 = x[..., 0:3]
    xx, yy, zz, xy, xz, yz = x[..., 3:9].unbind(-1)
    m2 = torch.stack(
        [torch.stack([xx, xy, xz], -1), torch.stack([xy, yy, yz], -1), torch.stack([xz, yz, zz], -1)], -2
    )
    return xx + yy + zz, m1, m2


def unknowns_from_moments(m1: torch.Tensor, m2: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`moments_from_unknowns` (``M0`` is ``tr M2``).

    Examples:
        >>> x = torch.arange(9.0)
        >>> torch.equal(unknowns_from_moments(*moments_from_unknowns(x)[1:]), x)  # round trip
        True
    """
    return torch.cat(
        [m1, torch.stack([m2[..., 0, 0], m2[..., 1, 1], m2[..., 2, 2], m2[..., 0, 1], m2[..., 0, 2], m2[..., 1, 2]], -1)],
        -1,
    )


def responses_from_moments(patterns: PatternSet, m0: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor) -> torch.Tensor:
    """Forward model ``I_p = c_p M0 + b_p . M1 + tr(A_p M2)``.

    Args:
        m0: ``(...)``, m1: ``(..., 3)``, m2: ``(..., 3, 3)``.
    Returns:
        ``(..., P)``.

    Examples:
        >>> from roughtorch.patterns import SH_9
        >>> w = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)  # a delta lobe: I_p = pattern value at w
        >>> I = responses_from_moments(PatternSet.from_specs(SH_9), torch.tensor(1.0, dtype=torch.float64), w, torch.outer(w, w))
        >>> [round(v, 4) for v in I.tolist()]  # sh:1,0 = (1 + z) / 2 = 0.9
        [1.0, 0.5, 0.9, 0.8, 0.5, 0.5, 0.73, 0.98, 0.68]
    """
    A, b, c = patterns.A.to(m1), patterns.b.to(m1), patterns.c.to(m1)
    return m0[..., None] * c + m1 @ b.transpose(0, 1) + torch.einsum("pij,...ij->...p", A, m2)


def channel_operator(operator: torch.Tensor, weights: Sequence[float] | torch.Tensor) -> torch.Tensor:
    """Fold per-channel weights into an operator: ``(K, P)`` and ``(C,)`` -> ``(K, P * C)``.

    Applied to responses laid out as ``(B, P * C, N)`` (a view of ``(B, P, C, H, W)``), the result is
    ``sum_c weights[c] * (operator @ responses[:, :, c])``: e.g. the luminance unknowns with the Rec. 709
    weights, or one channel's unknowns with a one-hot ``weights``.  Built in the operator's dtype.

    Example:
        >>> channel_operator(torch.tensor([[1.0, 2.0]]), [0.5, 0.25])
        tensor([[0.5000, 0.2500, 1.0000, 0.5000]])
    """
    w = torch.as_tensor(weights, dtype=operator.dtype, device=operator.device)
    return (operator[:, :, None] * w).reshape(operator.shape[0], -1)


def apply_operator(operator: torch.Tensor, responses: torch.Tensor) -> torch.Tensor:
    """One fixed linear operator for every pixel: ``(K, Q)`` applied to ``(B, Q, N)`` -> ``(B, K, N)``.

    A single matrix product over contiguous pixel rows (the estimator's moment solve); the operator is cast
    to the responses' dtype and device.

    Examples:
        >>> op = torch.tensor([[1.0, -1.0]], dtype=torch.float64)  # (K=1, Q=2): difference of two responses
        >>> apply_operator(op, torch.tensor([[[3.0, 5.0], [1.0, 1.5]]])).tolist()  # (B=1, Q=2, N=2), float32 kept
        [[[2.0, 3.5]]]
    """
    return torch.matmul(operator.to(responses), responses)


class MomentSolver(Float64Module):
    """Fixed least-squares operator from the ``P`` responses of each pixel to its moments.

    Args:
        patterns: the conditions, in the order of the responses.
        require: quantities that must be determined, any of ``"M0"``, ``"M1_x"`` .. ``"M1_z"``,
            ``"M2_xx"`` .. ``"M2_yz"``; default all nine unknowns (full second-order solve).
        rcond: relative singular-value cutoff of the pseudo-inverse (float64).

    Raises:
        PatternSetError: when the set does not determine a required quantity; the message lists each
            missing one with the condition that would supply it.

    Shapes (``forward``):
        responses ``(B, P, C, H, W)`` -> ``M0 (B, C, H, W)``, ``M1 (B, C, H, W, 3)``, ``M2 (B, C, H, W, 3, 3)``.
        Undetermined unknowns come out as their minimum-norm value 0; ``determined`` says which are valid.

    Examples:
        >>> from roughtorch.patterns import LIMITED_7, SH_9
        >>> ps = PatternSet.from_specs(SH_9)
        >>> w = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)
        >>> I = responses_from_moments(ps, torch.tensor(1.0, dtype=torch.float64), w, torch.outer(w, w))
        >>> solver = MomentSolver(ps)
        >>> m0, m1, m2 = solver(I.reshape(1, 9, 1, 1, 1))  # (B, P, C, H, W) -> the delta lobe's moments back
        >>> solver.rank, round(float(m0), 9), [round(v, 9) + 0.0 for v in m1.flatten().tolist()]
        (9, 1.0, [0.6, 0.0, 0.8])
        >>> MomentSolver(PatternSet.from_specs(LIMITED_7))
        Traceback (most recent call last):
        ...
        roughtorch.errors.PatternSetError: pattern set ['const', 'x', '-x', 'y', '-y', 'xx', 'yy'] cannot determine: M1_z (no first-order condition along z); ...
    """

    def __init__(self, patterns: PatternSet, require: Iterable[str] | None = None, rcond: float = 1e-10) -> None:
        super().__init__()
        if not isinstance(patterns, PatternSet):
            patterns = PatternSet.from_specs(patterns)  # type: ignore[arg-type]
        self.patterns = patterns
        D = design_matrix(patterns)
        U, S, Vh = torch.linalg.svd(D, full_matrices=True)
        smax = S.max() if S.numel() else torch.tensor(0.0, dtype=torch.float64)
        rank = int((S > rcond * smax).sum()) if smax > 0 else 0
        self.rank = rank
        self.condition_number = float(S[0] / S[rank - 1]) if rank > 0 else float("inf")
        null = Vh[rank:]  # (9 - rank, 9) basis of the null space
        self.register_buffer("null_space", null.clone(), persistent=False)
        self._null64 = null.clone()
        pinv = torch.linalg.pinv(D, rtol=rcond)  # (9, P)
        self.register_buffer("operator", pinv.clone())
        self.determined = {n: self.is_determined(_functional(n)) for n in ("M0",) + UNKNOWNS}
        req = ["M0", *UNKNOWNS] if require is None else list(require)
        unknown = [r for r in req if r not in self.determined]
        if unknown:
            raise PatternSetError(f"unknown quantities {unknown}: expected names from {('M0',) + UNKNOWNS}")
        missing = [r for r in req if not self.determined[r]]
        if missing:
            raise PatternSetError(
                f"pattern set {patterns.names} cannot determine: " + "; ".join(_explain(m) for m in missing)
            )
        # Noise gain of each unknown for unit i.i.d. response noise: sqrt(diag(D+ D+^T)).
        self.noise_gain = dict(zip(UNKNOWNS, torch.sqrt((pinv**2).sum(-1)).tolist()))

    @property
    def null_space64(self) -> torch.Tensor:
        """``(9 - rank, 9)`` float64 basis of the unknowns the conditions leave undetermined (kept in float64
        when the module is cast; :attr:`null_space` follows the module's dtype).

        Example:
            >>> from roughtorch.patterns import PAPER_ISOTROPIC_7
            >>> MomentSolver(PAPER_ISOTROPIC_7, require=()).null_space64.shape
            torch.Size([2, 9])
        """
        return self._null64

    def is_determined(self, functional: torch.Tensor, tol: float = 1e-9) -> bool:
        """Whether the linear functional ``f . x`` (``(9,)`` float64) is fixed by the conditions."""
        f = torch.as_tensor(functional, dtype=torch.float64).reshape(9)
        if self._null64.numel() == 0:
            return True
        return bool((self._null64 @ f).abs().max() <= tol * max(1.0, float(f.abs().max())))

    def unknowns(self, responses: torch.Tensor) -> torch.Tensor:
        """``(B, P, C, H, W)`` responses -> ``(B, C, H, W, 9)`` unknowns."""
        check_shape(responses, ("B", len(self.patterns), "C", "H", "W"), "responses")
        check_floating(responses, "responses")
        op = self.operator.to(responses)
        return torch.einsum("kp,bpchw->bchwk", op, responses)

    def forward(self, responses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return moments_from_unknowns(self.unknowns(responses))


def solve_moments(
    responses: torch.Tensor, patterns: PatternSet | Sequence, require: Iterable[str] | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Function form of :class:`MomentSolver` (builds the operator on every call).

    Examples:
        >>> from roughtorch.patterns import SH_9
        >>> z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # a delta lobe along +z at every pixel
        >>> one = responses_from_moments(PatternSet.from_specs(SH_9), torch.tensor(1.0, dtype=torch.float64), z, torch.outer(z, z))
        >>> I = one.reshape(1, 9, 1, 1, 1).expand(2, 9, 3, 4, 5)  # (B, P, C, H, W)
        >>> m0, m1, m2 = solve_moments(I, SH_9)
        >>> m0.shape, m1.shape, m2.shape
        (torch.Size([2, 3, 4, 5]), torch.Size([2, 3, 4, 5, 3]), torch.Size([2, 3, 4, 5, 3, 3]))
        >>> torch.allclose(m1, z), torch.allclose(m0, torch.ones((), dtype=torch.float64))
        (True, True)
    """
    if responses.dim() != 5:
        raise ShapeError(f"responses: expected (B, P, C, H, W), got {tuple(responses.shape)}")
    ps = patterns if isinstance(patterns, PatternSet) else PatternSet.from_specs(patterns)
    return MomentSolver(ps, require).to(responses.device)(responses)
