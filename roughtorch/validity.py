"""Validity of a pixel's estimate: the bit flags of the ``reason`` map and the checks that set them.

A pixel is valid (``mask`` 1) when no flag is set.  Every flag is a separate bit, so a pixel can carry
several reasons; :func:`primary_reason` picks the one a person should be told first.  The checks are
branch-free float arithmetic (exportable to ONNX); ``reason`` is int32.
"""
from __future__ import annotations

import enum

import torch
from torch import Tensor

from .statistics import step

__all__ = ["Reason", "REASON_TEXT", "REASON_PRIORITY", "ILL_CONDITIONED_BIT", "flag", "validity_flags", "primary_reason"]


class Reason(enum.IntFlag):
    """Why a pixel is masked (bit flags in the ``reason`` map).

    Examples:
        >>> int(Reason.NO_SIGNAL | Reason.OUTSIDE_MASK), REASON_TEXT[Reason.OUTSIDE_MASK]
        (129, 'outside the object mask')
        >>> [r.name for r in Reason if 136 & r]  # decode a reason map value
        ['NEGATIVE_VARIANCE', 'OUTSIDE_MASK']
    """

    NO_SIGNAL = 1
    NONPOSITIVE_M0 = 2
    BELOW_HORIZON = 4
    NEGATIVE_VARIANCE = 8
    UNRESOLVED_VARIANCE = 16
    ILL_CONDITIONED = 32
    INVALID_INPUT = 64
    OUTSIDE_MASK = 128
    NO_DIFFUSE = 256
    OUTSIDE_COVERAGE = 512


REASON_TEXT = {
    Reason.NO_SIGNAL: "specular albedo below the signal floor",
    Reason.NONPOSITIVE_M0: "specular zeroth moment M0 <= 0",
    Reason.BELOW_HORIZON: "reflection vector below the horizon (grazing: r close to -v)",
    Reason.NEGATIVE_VARIANCE: "negative variance (noise or inconsistent responses)",
    Reason.UNRESOLVED_VARIANCE: "variance not resolved (sigma_v^2 <= the resolvable floor)",
    Reason.ILL_CONDITIONED: "ill-conditioned: mean direction or estimation frame undefined",
    Reason.INVALID_INPUT: "NaN, Inf or negative input pixel",
    Reason.OUTSIDE_MASK: "outside the object mask",
    Reason.NO_DIFFUSE: "no diffuse signal (diffuse albedo or normal undefined)",
    Reason.OUTSIDE_COVERAGE: "lobe extends beyond the emitter's coverage cone",
}

REASON_PRIORITY: tuple[Reason, ...] = (
    Reason.OUTSIDE_MASK,
    Reason.INVALID_INPUT,
    Reason.NONPOSITIVE_M0,
    Reason.NO_SIGNAL,
    Reason.NO_DIFFUSE,
    Reason.BELOW_HORIZON,
    Reason.ILL_CONDITIONED,
    Reason.NEGATIVE_VARIANCE,
    Reason.UNRESOLVED_VARIANCE,
    Reason.OUTSIDE_COVERAGE,
)
"""Order in which a masked pixel's reasons are reported (:func:`primary_reason`): where the data is absent
or unusable first (outside the object, bad input, no signal), then what follows from it."""

ILL_CONDITIONED_BIT = float(int(Reason.ILL_CONDITIONED))
"""``ILL_CONDITIONED`` as a float bit value (:func:`flag`): the flag of statistics that overflowed to NaN."""


def flag(cond: Tensor, reason: Reason) -> Tensor:
    """``reason``'s bit value where ``cond``, else 0.

    ``cond`` is a float 0/1 indicator (:func:`roughtorch.statistics.step`) or a bool tensor; the result is a
    float (of ``cond``'s dtype, float32 for bool), and flags of different bits combine by addition, exact in
    float32 for every sum of :class:`Reason` bits.  Cast the combined flags to int32 once.

    Example:
        >>> flag(torch.tensor([1.0, 0.0]), Reason.NO_SIGNAL) + flag(torch.tensor([1.0, 1.0]), Reason.BELOW_HORIZON)
        tensor([5., 4.])
    """
    return (cond.float() if cond.dtype == torch.bool else cond) * float(int(reason))


def validity_flags(
    m0: Tensor,
    cos_view: Tensor,
    variance_minor: Tensor,
    *,
    min_signal: float,
    min_cos_view: float,
    min_variance: float,
) -> Tensor:
    """The flags every method shares, from luminance ``M0``, ``n_s . v`` and the minor variance (all ``(...)``).

    ``NONPOSITIVE_M0`` (``M0 <= 0``), ``NO_SIGNAL`` (``0 < M0 < min_signal``), ``BELOW_HORIZON``
    (``n_s . v <= min_cos_view``), ``NEGATIVE_VARIANCE`` (``sigma_v^2 < -64 eps``) and
    ``UNRESOLVED_VARIANCE`` (``-64 eps <= sigma_v^2 <= min_variance``); ``eps`` of the input's dtype (the
    round-off of ``Sigma``, whose entries are differences of O(1) moments).  Returns the flags as float bit
    sums in the inputs' dtype (:func:`flag`; the tests are float arithmetic, no bool tensors).

    Example:
        >>> validity_flags(torch.tensor([0.5, 0.0]), torch.tensor([1.0, 1.0]), torch.tensor([0.01, 0.01]),
        ...                min_signal=1e-6, min_cos_view=0.0, min_variance=0.0)
        tensor([0., 2.])
    """
    tol = 64 * torch.finfo(m0.dtype).eps
    positive = step(m0)
    negative_var = step(-tol - variance_minor)
    return (flag(1.0 - positive, Reason.NONPOSITIVE_M0) + flag(positive * step(min_signal - m0), Reason.NO_SIGNAL)
            + flag(1.0 - step(cos_view - min_cos_view), Reason.BELOW_HORIZON)
            + flag(negative_var, Reason.NEGATIVE_VARIANCE)
            + flag((1.0 - negative_var) * (1.0 - step(variance_minor - min_variance)), Reason.UNRESOLVED_VARIANCE))


def primary_reason(reason: Tensor) -> Tensor:
    """The first flag of :data:`REASON_PRIORITY` set in each pixel's ``reason`` (0 where none is set).

    Example:
        >>> primary_reason(torch.tensor([0, 1 | 8, 8 | 128], dtype=torch.int32))
        tensor([  0,   1, 128], dtype=torch.int32)
    """
    out = torch.zeros_like(reason)
    for r in reversed(REASON_PRIORITY):
        out = torch.where((reason & int(r)) != 0, int(r), out).to(reason.dtype)
    return out
