"""What every image format module of :mod:`roughtorch.io` shares: :class:`Image`, the one-line errors, the checks.

The format modules (:mod:`~roughtorch.io.png`, :mod:`~roughtorch.io.tiff`, :mod:`~roughtorch.io.exr`,
:mod:`~roughtorch.io.rawfile`, :mod:`~roughtorch.io.raw`) import this module and nothing of each other; the
dispatcher :func:`roughtorch.io.images.read_image` imports the format modules.  So the dependencies run one
way (like ``pytorch3d/io``: format modules on shared utilities, one dispatcher on them all)::

    common  <-  png, tiff, exr, rawfile  <-  raw  <-  images (read_image)

Contents:

* :class:`Image`, the decoded image every reader returns (float32 ``(C, H, W)``, linear);
* :func:`one_line` and :func:`image_error`, the :class:`~roughtorch.errors.ImageReadError` of one line that
  names the file and the manifest field; :func:`check_file` and :func:`read_bytes`, the checks every reader
  runs before decoding;
* :func:`select_channels` (the default channel choice), :func:`integer_image` (``value / (2**bits - 1)`` and
  the saturation mask of 8/16-bit data), :func:`as_planes` (the shape/dtype check of the integer writers);
* :func:`captured_output` and :func:`library_reason`: OpenEXR and LibRaw print their diagnostics to the
  process's stdout/stderr instead of raising; the readers capture those lines (they would break the command
  line's one-line error contract) and put the library's reason into the error;
* :func:`zeros` and :func:`empty`, re-exported from :mod:`roughtorch.io.memory` (large arrays on their own mappings,
  recycled inside :func:`~roughtorch.io.memory.recycling`);
* :func:`atomic_write` / :func:`atomic_file`, re-exported from :mod:`roughtorch.io.atomic`, the one writer
  every file roughtorch writes goes through.

numpy and the standard library only: importable without torch.
"""
from __future__ import annotations

import ctypes
import math
import os
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ImageReadError, ShapeError
from .atomic import atomic_file, atomic_write
from .memory import empty, zeros

__all__ = [
    "Image",
    "MAX_PIXELS",
    "one_line",
    "output_lock",
    "image_error",
    "check_file",
    "read_bytes",
    "select_channels",
    "integer_image",
    "as_planes",
    "captured_output",
    "library_reason",
    "atomic_file",
    "zeros",
    "empty",
    "atomic_write",
]

#: Refuse images with more pixels than this (decompression bombs, corrupt headers).
MAX_PIXELS = 1 << 30


@dataclass
class Image:
    """A decoded image, linear after the documented decode.

    Attributes:
        data: float32 ``(C, H, W)``, linear values.  NaN/Inf (possible in EXR only) are kept as stored;
            ``finite`` marks them so callers mask them with a reason.
        channels: channel names, ``len(channels) == C``, e.g. ``("R", "G", "B")`` or ``("Y",)``.
        path: the file read.
        bit_depth: bits per sample on disk (16 for half EXR, 32 for float/uint EXR, RAW: bits of the
            white level).
        dtype_on_disk: ``"uint8"``, ``"uint16"``, ``"float16"``, ``"float32"``, ``"uint32"``, or
            ``"raw"`` (camera mosaic).
        saturation: bool ``(H, W)``, True where any returned channel is at/above the file's maximum
            code (255, 65535, the RAW white level); None for float data, which has no maximum.
        warnings: human-readable notes about the decode (8-bit sRGB caveat, cropped data window, ...).
        valid: bool ``(H, W)``, False for pixels that hold no data (EXR display-window pixels outside
            the data window, filled with 0).
        finite: bool ``(H, W)``, False where any returned channel is NaN or +-Inf (a property, computed on
            first use: a loader that finds the image :meth:`clean` never builds it).

    Examples:
        >>> im = Image(np.zeros((3, 2, 4), np.float32), ("R", "G", "B"), "a.exr", 32, "float32", None)
        >>> im.shape, im.height, im.width, bool(im.valid.all()), bool(im.finite.all())
        ((3, 2, 4), 2, 4, True, True)
    """

    data: np.ndarray
    channels: tuple[str, ...]
    path: str
    bit_depth: int
    dtype_on_disk: str
    saturation: np.ndarray | None
    warnings: list[str] = field(default_factory=list)
    valid: np.ndarray | None = None
    _finite: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        h, w = self.data.shape[1:]
        if self.valid is None:
            self.valid = np.ones((h, w), dtype=bool)

    @property
    def finite(self) -> np.ndarray:
        """bool ``(H, W)``: True where every returned channel is finite (computed once, on first use)."""
        if self._finite is None:
            self._finite = np.isfinite(self.data).all(axis=0)
        return self._finite

    def clean(self) -> float | None:
        """The largest value if every pixel holds data and every value is finite and ``>= 0``, else None.

        Two reductions over the data (``min`` and ``max``: NaN propagates into both, ``-inf`` makes the
        minimum negative, ``+inf`` the maximum infinite) instead of the per-pixel masks, which a clean image,
        the common case, does not need.

        Example:
            >>> im = Image(np.array([[[0.0, 2.5]]], np.float32), ("Y",), "a.exr", 32, "float32", None)
            >>> im.clean(), Image(np.array([[[np.nan, 1.0]]], np.float32), ("Y",), "a.exr", 32, "float32", None).clean()
            (2.5, None)
        """
        if self.data.size == 0:
            return None
        lo, hi = float(np.min(self.data)), float(np.max(self.data))
        if not (lo >= 0.0 and hi < math.inf) or not self.valid.all():
            return None
        return hi

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)``."""
        return tuple(self.data.shape)  # type: ignore[return-value]

    @property
    def height(self) -> int:
        return int(self.data.shape[1])

    @property
    def width(self) -> int:
        return int(self.data.shape[2])


# ---------------------------------------------------------------------------------------------- errors
def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space.

    Example:
        >>> one_line("corrupt\\n  chunk")
        'corrupt chunk'
    """
    return " ".join(str(text).split())


def image_error(path: str | os.PathLike, message: str, field: str | None = None) -> ImageReadError:
    """The :class:`~roughtorch.errors.ImageReadError` (not raised) for ``path``: ``message`` on one line, the
    manifest ``field`` (e.g. ``images[3].file``) when known.

    Example:
        >>> str(image_error("a.png", "not a PNG file", "mask"))
        'a.png: mask: not a PNG file'
    """
    return ImageReadError(one_line(message), file=str(path), field=field)


def check_file(path: Path, field: str | None) -> None:
    """Refuse a missing, non-regular, empty or unreadable image file (:class:`ImageReadError`).

    Examples:
        >>> empty = Path(tempfile.mkdtemp()) / "a.png"
        >>> _ = empty.write_bytes(b"")
        >>> check_file(empty, "images[0].file")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ImageReadError: ...a.png: images[0].file: image file is empty (0 bytes)
    """
    if not path.exists():
        raise image_error(path, "image file not found", field)
    if not path.is_file():
        raise image_error(path, "expected an image file, found a directory or special file", field)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise image_error(path, f"cannot stat image file ({e.strerror})", field) from None
    if size == 0:
        raise image_error(path, "image file is empty (0 bytes)", field)
    if not os.access(path, os.R_OK):
        raise image_error(path, "image file is not readable (permission denied)", field)


def read_bytes(path: Path, field: str | None, size: int = -1) -> bytes:
    """The file's bytes (the first ``size`` when ``size >= 0``); an OS error becomes :class:`ImageReadError`.

    Examples:
        >>> p = Path(tempfile.mkdtemp()) / "a.bin"
        >>> _ = p.write_bytes(b"PNG rest")
        >>> read_bytes(p, None, 4), len(read_bytes(p, None))
        (b'PNG ', 8)
    """
    try:
        with open(path, "rb") as fh:
            return fh.read(size)
    except OSError as e:
        raise image_error(path, f"cannot read image file ({e.strerror or e})", field) from None


# -------------------------------------------------------------------------------------------- channels
def select_channels(
    names: Sequence[str], requested: Sequence[str] | None, path: str | os.PathLike, field: str | None = None
) -> tuple[str, ...]:
    """Channels to return: ``requested`` verbatim (each must exist), else R,G,B when present, else X,Y,Z
    (the vector maps roughtorch writes: normals, reflection, tangents), else Y.

    Files with none of these and no ``requested`` are refused (the caller must name channels).

    Example:
        >>> select_channels(("Y", "A"), None, "m.png")
        ('Y',)
    """
    names = list(names)
    if requested is not None:
        if isinstance(requested, str):
            requested = (requested,)
        req = tuple(requested)
        if not req:
            raise image_error(path, "channels=() is empty: name at least one channel", field)
        missing = [c for c in req if c not in names]
        if missing:
            raise image_error(path, f"channel(s) {', '.join(missing)} not in the file; it has "
                                    f"{', '.join(names) or 'none'}", field)
        return req
    if all(c in names for c in ("R", "G", "B")):
        return ("R", "G", "B")
    if all(c in names for c in ("X", "Y", "Z")):
        return ("X", "Y", "Z")
    if "Y" in names:
        return ("Y",)
    raise image_error(path, f"expected channels R,G,B or Y, the file has {', '.join(names) or 'none'}; "
                            "pass channels= to pick named channels", field)


def integer_image(path: Path, planes: np.ndarray, names: tuple[str, ...], bits: int, requested,
                  field: str | None, extra_warnings: Sequence[str] = ()) -> Image:
    """planes: integer ``(C, H, W)`` -> :class:`Image` with ``value / (2**bits - 1)`` (computed in float64,
    stored as float32) and the saturation mask (any returned channel at ``2**bits - 1``).

    Examples:
        >>> planes = np.array([[[0, 65535], [32768, 1]]], dtype=np.uint16)  # (1, 2, 2) grey
        >>> im = integer_image(Path("g.png"), planes, ("Y",), 16, None, None)
        >>> im.channels, im.data.round(4).tolist(), im.saturation.tolist()
        (('Y',), [[[0.0, 1.0], [0.5, 0.0]]], [[False, True], [False, False]])
    """
    sel = select_channels(names, requested, path, field)
    idx = [names.index(c) for c in sel]
    raw = planes[idx]
    top = (1 << bits) - 1
    data = (raw.astype(np.float64) / top).astype(np.float32)
    sat = (raw >= top).any(axis=0)
    warnings = list(extra_warnings)
    if bits == 8:
        warnings.append(f"{path.name}: 8-bit image decoded as linear value/255 without sRGB decode; "
                        "8-bit files are usually sRGB-encoded and then not linear in radiance")
    dtype = {8: "uint8", 16: "uint16"}.get(bits, f"uint{bits}")
    return Image(data=data, channels=sel, path=str(path), bit_depth=bits, dtype_on_disk=dtype,
                 saturation=sat, warnings=warnings)


def as_planes(data, name: str, dtype) -> np.ndarray:
    """``data`` as ``(C, H, W)`` with C in 1..4 and exactly ``dtype`` (``(H, W)`` gets C = 1), else ShapeError.

    Examples:
        >>> as_planes(np.zeros((2, 3), np.uint16), "mask", np.uint16).shape
        (1, 2, 3)
        >>> as_planes(np.zeros((2, 3)), "mask", np.uint16)
        Traceback (most recent call last):
        ...
        roughtorch.errors.ShapeError: mask: expected dtype uint16, got float64
    """
    a = np.asarray(data)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[0] not in (1, 2, 3, 4) or a.shape[1] == 0 or a.shape[2] == 0:
        raise ShapeError(f"{name}: expected (H, W) or (C, H, W) with C in 1..4, got shape {a.shape}")
    if a.dtype != dtype:
        raise ShapeError(f"{name}: expected dtype {np.dtype(dtype).name}, got {a.dtype}")
    return a


# ------------------------------------------------------------------------------ library diagnostics
_FD_LOCK = threading.Lock()


@contextmanager
def output_lock() -> Iterator[None]:
    """Hold off :func:`captured_output` in other threads while this one writes to stdout/stderr.

    A decoder that runs in another thread (:mod:`roughtorch.io.prefetch`) captures the process's output file
    descriptors; text written meanwhile would land in its capture.  Writers that may run beside a prefetcher
    (the loader's progress bar) take this lock.

    Example:
        >>> with output_lock():
        ...     print("progress")
        progress
    """
    with _FD_LOCK:
        yield


@contextmanager
def captured_output() -> Iterator[list[str]]:
    """Redirect the process's stdout/stderr file descriptors into a buffer while a C library runs.

    Yields a list that receives the captured text (one string) on exit.  Serialised by a lock: the file
    descriptors are process-wide.

    Examples:
        >>> with captured_output() as out:
        ...     _ = os.write(2, b"libfoo: bad chunk\\n")
        >>> out
        ['libfoo: bad chunk\\n']
    """
    out: list[str] = []
    with _FD_LOCK:
        for s in (sys.stdout, sys.stderr):
            try:
                s.flush()
            except Exception:  # a closed or replaced stream: nothing to flush
                pass
        try:
            saved = [os.dup(1), os.dup(2)]
        except OSError:  # no usable descriptors (embedded interpreter): run without capturing
            yield out
            return
        with tempfile.TemporaryFile(mode="w+b") as sink:
            try:
                os.dup2(sink.fileno(), 1)
                os.dup2(sink.fileno(), 2)
                yield out
            finally:
                try:
                    ctypes.CDLL(None).fflush(None)
                except Exception:  # libc not reachable: buffered C output may appear later
                    pass
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
                os.close(saved[0])
                os.close(saved[1])
                sink.seek(0)
                out.append(sink.read().decode("utf-8", "replace"))


def library_reason(text: str, path: Path) -> str:
    """The library's reason in captured diagnostics ``text``, on one line without the file name: the first line
    naming an ``EXR_ERR`` code, else the last line ("" when nothing was printed).

    Example:
        >>> library_reason("reading a.exr\\na.exr: EXR_ERR_CORRUPT_CHUNK bad offset\\n", Path("a.exr"))
        'EXR_ERR_CORRUPT_CHUNK bad offset'
    """
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return ""
    reason = lines[-1]
    for ln in lines:
        if "EXR_ERR" in ln:
            reason = ln
            break
    return one_line(reason.replace(str(path), "").lstrip(": "))
