"""Camera RAW on the photometric path: rawpy mosaic -> linear -> exportable demosaic, explicit white balance.

``linear = (mosaic - black) / (white - black)`` per CFA site (:func:`~roughtorch.io.rawfile.linearize`; no
LibRaw post-processing, values unclipped, ``saturation`` at the white level), then :func:`demosaic`
(``"bilinear"``: normalised convolution that keeps every sample; ``"bin2x2"``: one pixel per 2x2 block),
then an explicit :func:`white_balance` (default ``"none"``: the moments do not depend on it, colour albedo
stays in camera RGB).  Truncated, non-mosaic and corrupt files are refused with one-line
:class:`~roughtorch.errors.ImageReadError`; pixels outside a DNG default crop are marked not valid.  The
demosaic is batch-first ``(B, 1, H, W) -> (B, 3, H', W')`` and ONNX-exportable with dynamic H, W.

The decode rules, the checks and the demosaic kernels in detail: ``docs/camera-raw.md``
(checked by ``tests/io/test_raw.py``).

References:
    Capture format v1 ("Pixels": RAW is linear via its black and white levels); Adobe DNG Specification 1.4
    (BlackLevel, WhiteLevel, LinearizationTable, DefaultCrop).
"""
from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .._checks import check_floating, check_shape, validate_choice
from ..errors import ChoiceError, ImageReadError, ShapeError
from .common import Image, select_channels
from .rawfile import MIN_BITS_PER_SITE, RawMosaic, linearize, read_raw  # noqa: F401 (re-exported)

__all__ = [
    "RawMosaic",
    "read_raw",
    "linearize",
    "cfa_from_string",
    "DEMOSAIC_METHODS",
    "demosaic",
    "Demosaic",
    "demosaic_saturation",
    "white_balance_gains",
    "white_balance",
    "WhiteBalance",
    "read_raw_image",
]

# ------------------------------------------------------------------------------------------ demosaic
DEMOSAIC_METHODS = ("bilinear", "bin2x2")
_BAYER = {"RGGB": ((0, 1), (1, 2)), "BGGR": ((2, 1), (1, 0)), "GRBG": ((1, 0), (2, 1)), "GBRG": ((1, 2), (0, 1))}


def cfa_from_string(name: str) -> np.ndarray:
    """``"RGGB"``, ``"BGGR"``, ``"GRBG"`` or ``"GBRG"`` (row-major top-left 2x2 block) -> int ``(2, 2)``.

    Examples:
        >>> cfa_from_string("rggb").tolist()  # 0 = R, 1 = G, 2 = B
        [[0, 1], [1, 2]]
    """
    key = str(name).upper()
    if key not in _BAYER:
        raise ChoiceError(f"cfa: expected one of {sorted(_BAYER)} or a (2, 2) array of 0/1/2, got {name!r}")
    return np.array(_BAYER[key], dtype=np.int64)


def _as_cfa(cfa) -> tuple[tuple[int, int], tuple[int, int]]:
    if isinstance(cfa, str):
        cfa = cfa_from_string(cfa)
    a = np.asarray(cfa.detach().cpu() if isinstance(cfa, torch.Tensor) else cfa)
    if a.shape != (2, 2) or a.dtype.kind not in "iu" or not set(a.ravel().tolist()) == {0, 1, 2}:
        raise ShapeError(f"cfa: expected a (2, 2) integer array using each of 0=R, 1=G, 2=B, got {a.tolist()}")
    return ((int(a[0, 0]), int(a[0, 1])), (int(a[1, 0]), int(a[1, 1])))


def _site_masks(cfa, h: int, w: int, device, dtype) -> torch.Tensor:
    """(3, H, W) masks: 1 where the CFA samples channel c (built from arange: dynamic-shape exportable)."""
    rows = torch.arange(h, device=device) % 2
    cols = torch.arange(w, device=device) % 2
    site = rows[:, None] * 2 + cols[None, :]
    flat = torch.tensor([cfa[0][0], cfa[0][1], cfa[1][0], cfa[1][1]], device=device)
    colour = flat[site]
    return torch.stack([(colour == c) for c in range(3)]).to(dtype)


def _check_mosaic(x: torch.Tensor, name: str = "mosaic") -> None:
    check_shape(x, ("B", 1, "H", "W"), name)
    check_floating(x, name)
    if x.shape[-2] < 2 or x.shape[-1] < 2:
        raise ShapeError(f"{name}: expected H, W >= 2 for a 2x2 CFA, got {tuple(x.shape)}")


def demosaic(mosaic: torch.Tensor, cfa, method: str = "bilinear") -> torch.Tensor:
    """Demosaic a linear CFA mosaic.

    Args:
        mosaic: ``(B, 1, H, W)`` float, linear (see :func:`linearize`).
        cfa: ``(2, 2)`` ints 0=R 1=G 2=B for the top-left block, or ``"RGGB"``-style string.
        method: ``"bilinear"`` -> ``(B, 3, H, W)``; ``"bin2x2"`` -> ``(B, 3, H // 2, W // 2)``.

    Returns:
        ``(B, 3, H', W')`` linear R, G, B on the input's device and dtype.

    Examples:
        >>> grey = torch.full((1, 1, 4, 4), 0.25)  # a uniform mosaic demosaics to uniform R = G = B
        >>> demosaic(grey, "RGGB").shape, bool(torch.allclose(demosaic(grey, "RGGB"), torch.tensor(0.25)))
        (torch.Size([1, 3, 4, 4]), True)
        >>> m = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])  # one RGGB block: R = 1, G = (2 + 3) / 2, B = 4
        >>> demosaic(m, "RGGB", "bin2x2").flatten().tolist()
        [1.0, 2.5, 4.0]
    """
    validate_choice(method, DEMOSAIC_METHODS, "demosaic method")
    pattern = _as_cfa(cfa)
    _check_mosaic(mosaic)
    if method == "bilinear":
        h, w = mosaic.shape[-2:]
        m = _site_masks(pattern, h, w, mosaic.device, mosaic.dtype)[None]  # (1, 3, H, W)
        tent = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]], dtype=torch.float64)
        kernel = (tent / 4.0).to(device=mosaic.device, dtype=mosaic.dtype).expand(3, 1, 3, 3)
        num = F.conv2d(mosaic * m, kernel, padding=1, groups=3)
        den = F.conv2d(m.expand(mosaic.shape[0], 3, h, w), kernel, padding=1, groups=3)
        return torch.where(m > 0, mosaic.expand(-1, 3, -1, -1), num / den)
    # "bin2x2" (the method was validated above)
    h2, w2 = (mosaic.shape[-2] // 2) * 2, (mosaic.shape[-1] // 2) * 2
    blocks = F.pixel_unshuffle(mosaic[..., :h2, :w2], 2)  # (B, 4, H/2, W/2), site order (0,0),(0,1),(1,0),(1,1)
    weights = torch.zeros(3, 4, dtype=torch.float64)
    for k, c in enumerate((pattern[0][0], pattern[0][1], pattern[1][0], pattern[1][1])):
        weights[c, k] = 1.0
    weights = weights / weights.sum(dim=1, keepdim=True)
    weights = weights.to(device=mosaic.device, dtype=mosaic.dtype)
    return F.conv2d(blocks, weights[:, :, None, None])


class Demosaic(nn.Module):
    """:func:`demosaic` as a module: ``(B, 1, H, W) -> (B, 3, H', W')`` for a fixed CFA and method.

    Examples:
        >>> Demosaic("BGGR", "bin2x2")(torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])).flatten().tolist()  # R is site (1, 1)
        [4.0, 2.5, 1.0]
    """

    def __init__(self, cfa, method: str = "bilinear") -> None:
        super().__init__()
        validate_choice(method, DEMOSAIC_METHODS, "Demosaic method")
        self.cfa = _as_cfa(cfa)
        self.method = method

    def forward(self, mosaic: torch.Tensor) -> torch.Tensor:
        return demosaic(mosaic, self.cfa, self.method)

    def extra_repr(self) -> str:
        return f"cfa={self.cfa}, method={self.method!r}"


def demosaic_saturation(saturation: np.ndarray | torch.Tensor, cfa, method: str = "bilinear") -> np.ndarray:
    """Saturation on the demosaiced grid: True where any output channel uses a saturated site.

    ``saturation``: bool ``(H, W)`` on the mosaic.  Both methods use nonnegative weights, so an output is
    contaminated exactly where the demosaic of the indicator is positive.  Returns bool ``(H', W')``.

    Examples:
        >>> sat = np.zeros((4, 4), bool); sat[0, 0] = True  # one saturated R site
        >>> demosaic_saturation(sat, "RGGB").astype(int).tolist()  # bilinear: its 3x3 neighbourhood uses it
        [[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
    """
    s = torch.as_tensor(np.asarray(saturation), dtype=torch.float32)[None, None]
    return (demosaic(s, cfa, method) > 0).any(dim=1)[0].numpy()


# ------------------------------------------------------------------------------------- white balance
def white_balance_gains(raw: RawMosaic | None = None, mode: str | Sequence[float] = "none") -> np.ndarray:
    """R, G, B gains (float64 ``(3,)``, G = 1 for file modes) for ``mode``.

    ``"none"`` -> (1, 1, 1) (default: keeps camera RGB, see ``docs/camera-raw.md``); ``"camera"`` -> the
    file's as-shot gains; ``"daylight"`` -> the file's daylight gains; three positive numbers -> user gains.

    Examples:
        >>> white_balance_gains(mode="none").tolist(), white_balance_gains(mode=[2, 1, 1.5]).tolist()
        ([1.0, 1.0, 1.0], [2.0, 1.0, 1.5])
        >>> white_balance_gains(mode=[2, 0, 1])
        Traceback (most recent call last):
        ...
        roughtorch.errors.ShapeError: white balance gains: expected 3 positive finite numbers, got [2, 0, 1]
    """
    if isinstance(mode, str):
        if mode == "none":
            return np.ones(3)
        if mode in ("camera", "daylight"):
            if raw is None:
                raise ShapeError(f"white balance {mode!r} needs the RawMosaic it comes from")
            g = raw.camera_white_balance if mode == "camera" else raw.daylight_white_balance
            if g is None:
                raise ImageReadError(f"file has no usable {mode} white balance", file=raw.path,
                                     field=f"white_balance={mode}")
            return np.asarray(g, dtype=np.float64)
        raise ChoiceError(f"white balance: expected 'none', 'camera', 'daylight' or 3 gains, got {mode!r}")
    g = np.asarray(mode, dtype=np.float64)
    if g.shape != (3,) or not np.isfinite(g).all() or (g <= 0).any():
        raise ShapeError(f"white balance gains: expected 3 positive finite numbers, got {mode!r}")
    return g


def white_balance(rgb: torch.Tensor, gains) -> torch.Tensor:
    """Multiply ``rgb`` ``(B, 3, H, W)`` by per-channel ``gains`` (3,) (see :func:`white_balance_gains`).

    Examples:
        >>> white_balance(torch.ones(1, 3, 1, 1), [2.0, 1.0, 0.5]).flatten().tolist()
        [2.0, 1.0, 0.5]
    """
    check_shape(rgb, ("B", 3, "H", "W"), "rgb")
    check_floating(rgb, "rgb")
    if isinstance(gains, torch.Tensor):
        g = gains.to(device=rgb.device, dtype=rgb.dtype)
    else:
        g = torch.as_tensor(np.asarray(gains, dtype=np.float64)).to(device=rgb.device, dtype=rgb.dtype)
    if g.shape != (3,):
        raise ShapeError(f"white balance gains: expected shape (3,), got {tuple(g.shape)}")
    return rgb * g[None, :, None, None]


class WhiteBalance(nn.Module):
    """:func:`white_balance` with fixed gains: ``(B, 3, H, W) -> (B, 3, H, W)``.

    Examples:
        >>> WhiteBalance([2.0, 1.0, 4.0])(torch.full((1, 3, 1, 2), 0.5))[0, :, 0, 0].tolist()
        [1.0, 0.5, 2.0]
    """

    def __init__(self, gains) -> None:
        super().__init__()
        g = white_balance_gains(None, gains)
        self.register_buffer("gains", torch.as_tensor(g, dtype=torch.float64), persistent=False)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return white_balance(rgb, self.gains)


# ------------------------------------------------------------------------------------ read_image path
def read_raw_image(path: str | os.PathLike, *, channels: Sequence[str] | None = None, field: str | None = None,
                   method: str = "bilinear", wb: str | Sequence[float] = "none") -> Image:
    """Camera RAW -> linear demosaiced :class:`Image` (R, G, B), as :func:`read_image` returns it.

    linearize -> :func:`demosaic` (``method``, default bilinear) -> :func:`white_balance` (``wb``, default
    none).  ``saturation`` is the mosaic's white-level mask carried to the output grid
    (:func:`demosaic_saturation`; skipped, all False, when no site is saturated).  ``valid`` is False where
    an output pixel uses a site outside the DNG default crop; those pixels are 0.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> p = Path(tempfile.mkdtemp()) / "x.dng"
        >>> _ = p.write_bytes(b"not a camera file" * 8)  # tests/io/test_raw.py reads real and written DNGs
        >>> read_raw_image(p, field="images[0].file")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ImageReadError: ...x.dng: images[0].file: cannot decode camera RAW file with rawpy/LibRaw (...)
    """
    raw = read_raw(path, field=field)
    lin = torch.from_numpy(linearize(raw))[None, None]
    with torch.no_grad():
        rgb = demosaic(lin, raw.cfa, method)
        rgb = white_balance(rgb, white_balance_gains(raw, wb))
    data = rgb[0].numpy().astype(np.float32, copy=False)
    names = ("R", "G", "B")
    sel = select_channels(names, channels, raw.path, field)
    if sel != names:
        data = data[[names.index(c) for c in sel]]
    out_shape = data.shape[1:]
    if raw.saturation.any():
        sat = demosaic_saturation(raw.saturation, raw.cfa, method)
    else:  # nothing saturated: no need for a full-size demosaic of the indicator
        sat = np.zeros(out_shape, dtype=bool)
    if raw.valid.all():
        valid = np.ones(out_shape, dtype=bool)
    else:  # an output pixel is valid when no site it uses lies outside the crop (same rule as saturation)
        valid = ~demosaic_saturation(~raw.valid, raw.cfa, method)
        data = np.where(valid[None], data, np.float32(0))
    return Image(data=np.ascontiguousarray(data), channels=sel, path=raw.path, bit_depth=raw.bit_depth,
                 dtype_on_disk="raw", saturation=sat, warnings=list(raw.warnings), valid=valid)
