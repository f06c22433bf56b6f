"""Input checks that raise typed errors (kornia ``core/check.py`` style, surviving ``python -O``)."""
from __future__ import annotations

from collections.abc import Sequence

import torch

from .errors import ShapeError

__all__ = ["check_shape", "check_same_device_dtype", "check_floating"]


def check_shape(x: torch.Tensor, shape: Sequence[str | int], name: str = "input") -> None:
    """Check ``x.shape`` against a pattern such as ``("B", 3, "H", "W")``; ``"*"`` matches any leading dims.

    Strings are free names (any size), integers must match exactly.
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    pat = list(shape)
    if pat and pat[0] == "*":
        pat = pat[1:]
        if x.dim() < len(pat):
            raise ShapeError(f"{name}: expected at least {len(pat)} dims {tuple(shape)}, got {tuple(x.shape)}")
        dims = x.shape[x.dim() - len(pat):]
    else:
        if x.dim() != len(pat):
            raise ShapeError(f"{name}: expected shape {tuple(shape)}, got {tuple(x.shape)}")
        dims = x.shape
    for want, got in zip(pat, dims):
        if isinstance(want, int) and want != got:
            raise ShapeError(f"{name}: expected shape {tuple(shape)}, got {tuple(x.shape)}")


def check_floating(x: torch.Tensor, name: str = "input") -> None:
    if not torch.is_floating_point(x):
        raise ShapeError(f"{name}: expected a floating-point tensor, got {x.dtype}")


def check_same_device_dtype(*xs: torch.Tensor, names: Sequence[str] | None = None) -> None:
    ref = xs[0]
    for i, x in enumerate(xs[1:], 1):
        if x.device != ref.device or x.dtype != ref.dtype:
            n = names[i] if names else f"argument {i}"
            raise ShapeError(
                f"{n}: expected device {ref.device} and dtype {ref.dtype}, got {x.device} and {x.dtype}"
            )
