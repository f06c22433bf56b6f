"""Modules whose float64 constants stay float64 under ``.to(dtype)`` / ``.float()`` / ``.half()``.

Pattern coefficients, pseudo-inverse operators and frame axes are computed once in float64 (e3nn
``_wigner.py`` style) and cast to the input's dtype where they are used.  A plain ``nn.Module`` would round
its float64 buffers on ``.to(torch.float32)`` and keep the rounded values after moving back to float64;
these modules move such buffers between devices but never change their dtype.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["Float64Module"]


class Float64Module(nn.Module):
    """``nn.Module`` whose float64 buffers and parameters keep their dtype (only the device follows).

    Examples:
        >>> m = Float64Module()
        >>> m.register_buffer("c", torch.tensor([1 / 3], dtype=torch.float64))
        >>> m.float().c.dtype, m.c.item() == 1 / 3  # not rounded to float32
        (torch.float64, True)
    """

    def _apply(self, fn, recurse: bool = True):
        def keep64(t: torch.Tensor) -> torch.Tensor:
            out = fn(t)
            if t.dtype == torch.float64 and out.dtype != torch.float64:
                return t.to(device=out.device)
            return out

        return super()._apply(keep64, recurse)
