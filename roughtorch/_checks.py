"""Input checks that raise typed errors (kornia ``core/check.py`` style, surviving ``python -O``)."""
from __future__ import annotations

from collections.abc import Sequence

import torch

from .errors import RoughtorchError, ShapeError, validate_choice

__all__ = ["check_shape", "check_floating", "validate_choice", "resolve_device"]


def check_shape(x: torch.Tensor, shape: Sequence[str | int], name: str = "input") -> None:
    """Check ``x.shape`` against a pattern such as ``("B", 3, "H", "W")``; ``"*"`` matches any leading dims.

    Strings are free names (any size), integers must match exactly.

    Examples:
        >>> check_shape(torch.zeros(2, 3, 4, 5), ("B", 3, "H", "W"))  # passes silently
        >>> check_shape(torch.zeros(2, 1, 4, 5), ("B", 3, "H", "W"), "responses")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ShapeError: responses: expected shape ('B', 3, 'H', 'W'), got (2, 1, 4, 5)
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
    """Raise :class:`~roughtorch.errors.ShapeError` unless ``x`` is a floating-point tensor.

    Examples:
        >>> check_floating(torch.zeros(2))  # float32 passes
        >>> check_floating(torch.zeros(2, dtype=torch.int64), "mask")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ShapeError: mask: expected a floating-point tensor, got torch.int64
    """
    if not torch.is_floating_point(x):
        raise ShapeError(f"{name}: expected a floating-point tensor, got {x.dtype}")




def resolve_device(device: str | torch.device) -> torch.device:
    """``cpu``/``cuda``/``cuda:N`` -> device; refuses CUDA when it is not available (RoughtorchError).

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise RoughtorchError(f"--device: expected cpu or cuda, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RoughtorchError("--device cuda: CUDA is not available on this machine (use --device cpu)")
    if dev.type not in ("cpu", "cuda"):
        raise RoughtorchError(f"--device: expected cpu or cuda, got {device!r}")
    return dev
