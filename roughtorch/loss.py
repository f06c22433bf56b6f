"""Reconstruction loss between renderings and photographs (masked, per-channel weighted).

For rendering ``x`` and photograph ``y`` ``(B, C, H, W)``, mask ``m`` ``(B|1, 1|C, H, W)`` (0/1 or soft
weights) and per-channel weights ``w_c``, the loss is the weighted mean of a per-pixel penalty::

    loss = sum_{b,c,h,w} m w_c rho(x, y) / sum_{b,c,h,w} m w_c

with ``rho``:

=============  ==========================================================  ===============================
kind           rho(x, y)                                                   use
=============  ==========================================================  ===============================
``l1``         ``|x - y|``                                                 robust, linear HDR values
``l2``         ``(x - y)^2``                                               Gaussian noise
``log``        ``|log1p(max(x, 0)) - log1p(max(y, 0))|``                   HDR: highlights do not dominate
``relative``   ``(x - y)^2 / (y^2 + delta^2)``                             scale-free (``delta`` floors it)
=============  ==========================================================  ===============================

Non-finite photograph pixels are excluded (weight 0), so a photograph with NaN/Inf cannot poison the
gradient.  An all-zero mask gives a loss of 0 (not NaN).  ``reduction="none"`` returns the per-pixel
weighted penalty ``(B, C, H, W)``.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .errors import RoughtorchError, ShapeError

__all__ = ["reconstruction_loss", "ReconstructionLoss", "KINDS", "psnr", "relative_error"]

KINDS = ("l1", "l2", "log", "relative")


def _penalty(x: torch.Tensor, y: torch.Tensor, kind: str, delta: float) -> torch.Tensor:
    if kind == "l1":
        return (x - y).abs()
    if kind == "l2":
        return (x - y) ** 2
    if kind == "log":
        return (torch.log1p(x.clamp_min(0.0)) - torch.log1p(y.clamp_min(0.0))).abs()
    if kind == "relative":
        return (x - y) ** 2 / (y * y + delta * delta)
    raise RoughtorchError(f"loss kind: expected one of {KINDS}, got {kind!r}")


def reconstruction_loss(
    rendering: torch.Tensor,
    photo: torch.Tensor,
    mask: torch.Tensor | None = None,
    kind: str = "l1",
    channel_weights: Sequence[float] | torch.Tensor | None = None,
    delta: float = 1e-2,
    reduction: str = "mean",
) -> torch.Tensor:
    """Masked, channel-weighted reconstruction loss (module docstring).

    Args:
        rendering, photo: ``(B, C, H, W)`` linear images.
        mask: ``(B|1, 1|C, H, W)`` weights (non-negative), or ``None`` (all pixels).
        kind: ``"l1"``, ``"l2"``, ``"log"`` or ``"relative"``.
        channel_weights: ``C`` non-negative weights (default 1).
        delta: floor of the relative penalty's denominator (image units).
        reduction: ``"mean"`` (weighted mean, scalar), ``"sum"`` or ``"none"`` (``(B, C, H, W)``).

    Examples:
        >>> x, y = torch.full((1, 3, 2, 2), 0.5), torch.full((1, 3, 2, 2), 0.25)
        >>> reconstruction_loss(x, y).item(), reconstruction_loss(x, y, kind="l2").item()
        (0.25, 0.0625)
        >>> mask = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])  # one pixel counts
        >>> reconstruction_loss(x, y, mask, channel_weights=[1.0, 0.0, 0.0], reduction="sum").item()
        0.25
    """
    if kind not in KINDS:
        raise RoughtorchError(f"loss kind: expected one of {KINDS}, got {kind!r}")
    if reduction not in ("mean", "sum", "none"):
        raise RoughtorchError(f"reduction: expected 'mean', 'sum' or 'none', got {reduction!r}")
    for t, n in ((rendering, "rendering"), (photo, "photo")):
        if not isinstance(t, torch.Tensor) or t.dim() != 4 or not torch.is_floating_point(t):
            raise ShapeError(f"{n}: expected a floating (B, C, H, W) tensor, got {getattr(t, 'shape', type(t).__name__)}")
    if rendering.shape != photo.shape:
        raise ShapeError(f"photo: expected shape {tuple(rendering.shape)} like the rendering, got {tuple(photo.shape)}")
    B, C, H, W = rendering.shape
    y = photo.to(rendering)
    finite = torch.isfinite(y)
    y = torch.where(finite, y, torch.zeros_like(y))
    weight = finite.to(rendering.dtype)
    if mask is not None:
        m = mask.to(rendering)
        if m.dim() != 4 or m.shape[0] not in (1, B) or m.shape[1] not in (1, C) or m.shape[2:] != (H, W):
            raise ShapeError(f"mask: expected ({B} or 1, 1 or {C}, {H}, {W}), got {tuple(m.shape)}")
        weight = weight * torch.where(torch.isfinite(m), m.clamp_min(0.0), torch.zeros_like(m))
    if channel_weights is not None:
        cw = torch.as_tensor(channel_weights, dtype=torch.float64).to(rendering).reshape(-1)
        if cw.shape[0] != C or bool((cw < 0).any()):
            raise ShapeError(f"channel_weights: expected {C} non-negative numbers, got {tuple(cw.tolist())}")
        weight = weight * cw.reshape(1, C, 1, 1)
    per = _penalty(rendering, y, kind, delta) * weight
    if reduction == "none":
        return per
    if reduction == "sum":
        return per.sum()
    den = weight.expand_as(per).sum()
    return per.sum() / den.clamp_min(torch.finfo(rendering.dtype).tiny)


class ReconstructionLoss(nn.Module):
    """Module form of :func:`reconstruction_loss`; ``forward(rendering, photo, mask=None)``.

    Channel weights are a buffer (they follow ``.to(device)``).

    Examples:
        >>> loss = ReconstructionLoss("l1", channel_weights=[1.0, 1.0, 2.0])
        >>> x = torch.zeros(1, 3, 2, 2, requires_grad=True)
        >>> value = loss(x, torch.ones(1, 3, 2, 2))
        >>> value.item(), tuple(torch.autograd.grad(value, x)[0][0, :, 0, 0].tolist())  # weighted mean, gradient
        (1.0, (-0.0625, -0.0625, -0.125))
    """

    def __init__(self, kind: str = "l1", channel_weights: Sequence[float] | None = None, delta: float = 1e-2,
                 reduction: str = "mean") -> None:
        super().__init__()
        if kind not in KINDS:
            raise RoughtorchError(f"loss kind: expected one of {KINDS}, got {kind!r}")
        self.kind, self.delta, self.reduction = kind, float(delta), reduction
        if channel_weights is not None:
            self.register_buffer("channel_weights", torch.as_tensor(channel_weights, dtype=torch.float64))
        else:
            self.channel_weights = None

    def forward(self, rendering: torch.Tensor, photo: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return reconstruction_loss(rendering, photo, mask, self.kind, self.channel_weights, self.delta, self.reduction)


def relative_error(rendering: torch.Tensor, photo: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``||m (x - y)||_2 / ||m y||_2`` over the masked pixels (0 when the photo is 0 there).

    Examples:
        >>> y = torch.ones(1, 1, 2, 2)
        >>> round(relative_error(1.1 * y, y).item(), 6)  # a 10 % brighter rendering
        0.1
    """
    num = reconstruction_loss(rendering, photo, mask, "l2", reduction="sum")
    den = reconstruction_loss(torch.zeros_like(photo), photo, mask, "l2", reduction="sum")
    return torch.sqrt(num / den.clamp_min(torch.finfo(rendering.dtype).tiny))


def psnr(rendering: torch.Tensor, photo: torch.Tensor, mask: torch.Tensor | None = None, peak: float | None = None) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB over masked pixels (float64, no gradient); ``peak`` defaults to the
    photo's masked maximum; identical images give the finite cap ``-20 log10(eps)`` of the input dtype.

    Examples:
        >>> y = torch.ones(1, 1, 4, 4)
        >>> round(psnr(y + 0.01, y).item(), 4)  # peak 1, RMS error 0.01 (float32 round-off in the 6th digit)
        40.0
        >>> round(psnr(y, y).item(), 2)  # identical float32 images: the cap -20 log10(eps)
        138.47
    """
    mse = reconstruction_loss(rendering, photo, mask, "l2").detach().to(torch.float64)
    if peak is None:
        y = torch.where(torch.isfinite(photo), photo, torch.zeros_like(photo)).detach().to(torch.float64)
        if mask is not None:
            y = y * (mask.to(y) > 0)
        peak_t = y.max().clamp_min(torch.finfo(torch.float64).tiny)
    else:
        peak_t = torch.as_tensor(peak, dtype=torch.float64)
    # identical images: capped at 10 log10(peak^2 / (eps peak)^2) (finite, JSON-safe), in float64
    floor = (torch.finfo(rendering.dtype).eps * peak_t) ** 2
    return 10.0 * torch.log10(peak_t**2 / torch.maximum(mse, floor))
