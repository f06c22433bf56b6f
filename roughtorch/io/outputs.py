"""Write the fit's outputs (capture spec, "Output of roughtorch fit"): EXR maps, report, previews.

* one float32 EXR per map with the spec's channel names (:data:`roughtorch.estimator.MAP_CHANNELS`),
  ``mask.exr`` (``Y``), all vectors in the stage frame;
* ``report.json`` (any JSON-serialisable dict; NaN/Inf become null);
* ``previews/*.png`` (8-bit, for people): normals and reflection vectors as RGB ``(n + 1) / 2``;
  albedos tone-mapped (99.5th percentile of the object to 1, then ``x^(1/2.2)``); roughness with a
  viridis colour bar labelled in sigma units; tangents as hue (the in-image direction of the tangent modulo
  180 degrees, ``right`` = red, ``up`` = cyan), brightness = its in-image length; the mask in grey;
  ``uncertainty`` (with ``uncertainty.exr``): the relative roughness standard errors ``se / sigma`` of
  ``sigma_u`` and ``sigma_v`` side by side, viridis from 0 to 20 %.
  Previews are reduced by an integer stride to at most :data:`PREVIEW_MAX` pixels on the long side.

Atomic output (:func:`roughtorch.io.atomic.atomic_directory`): everything is written into a hidden, locked
temporary folder beside ``out`` and renamed to ``out`` when complete, so an interrupted or failed run never
leaves a folder that looks finished.  Missing parents of ``out`` are created (like ``mkdir -p``); files get
the umask's mode (typically 0644, folders 0755).  Leftover ``.NAME.tmp-*`` folders of killed runs into the
same parent are removed when older than a day and not locked; the report's ``temporary_folders`` lists
what was removed and what was left.  An existing ``out`` that holds files is refused unless
``overwrite=True`` (:func:`check_output_dir`, called before any work so bad input fails early).
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import CaptureError, validate_choice
from .atomic import atomic_directory, fsync_file
from .exr import MAP_COMPRESSION, MAP_COMPRESSIONS, map_compression, write_exr
from .exr_scanlines import ScanlineLayout
from .png import write_png

__all__ = ["available_cores", "check_output_dir", "write_outputs", "previews", "colormap_viridis", "PREVIEW_MAX"]

PREVIEW_MAX = 1024

# viridis, 9 control points (matplotlib's viridis sampled at 0, 1/8, ..., 1), linearly interpolated
_VIRIDIS = np.array([
    [0.267004, 0.004874, 0.329415],
    [0.278826, 0.175490, 0.483397],
    [0.229739, 0.322361, 0.545706],
    [0.172719, 0.448791, 0.557885],
    [0.127568, 0.566949, 0.550556],
    [0.157851, 0.683765, 0.501686],
    [0.369214, 0.788888, 0.382914],
    [0.678489, 0.863742, 0.189503],
    [0.993248, 0.906157, 0.143936],
], dtype=np.float64)


def check_output_dir(out: str | Path, overwrite: bool = False) -> Path:
    """Refuse an output folder that already holds files (unless ``overwrite``) or is not a folder.

    Raises:
        CaptureError: naming the folder and the ``--out`` option.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> check_output_dir(folder / "new" / "maps") == folder / "new" / "maps"  # created later, with parents
        True
        >>> _ = (folder / "old.txt").write_text("x")
        >>> check_output_dir(folder)
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: ...: --out: output folder already holds files: choose a new or empty folder, or pass --overwrite
    """
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise CaptureError("exists and is not a folder: expected a new or empty output folder", file=str(p), field="--out")
    if p.is_dir() and any(p.iterdir()) and not overwrite:
        raise CaptureError("output folder already holds files: choose a new or empty folder, or pass --overwrite",
                           file=str(p), field="--out")
    parent = p.absolute().parent
    while not parent.exists() and parent != parent.parent:  # missing parents are created (mkdir -p) ...
        parent = parent.parent
    if not parent.is_dir():  # ... unless something on the way is a file
        raise CaptureError(f"{parent} is not a folder: cannot create the output folder inside it",
                           file=str(p), field="--out")
    return p


def colormap_viridis(t: np.ndarray) -> np.ndarray:
    """Viridis colours ``(..., 3)`` in [0, 1] for ``t`` in [0, 1] (clipped).

    Examples:
        >>> colormap_viridis(np.array([0.0, 1.0, 2.0])).round(3).tolist()  # 2 is clipped to 1
        [[0.267, 0.005, 0.329], [0.993, 0.906, 0.144], [0.993, 0.906, 0.144]]
    """
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64), nan=0.0), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(t.astype(np.int64), len(_VIRIDIS) - 2)
    f = (t - i)[..., None]
    return _VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f


def _u8(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float [0, 1] -> (3, H, W) uint8 (NaN -> 0)."""
    x = np.nan_to_num(np.asarray(rgb, dtype=np.float32).transpose(2, 0, 1), nan=0.0)
    np.multiply(x, np.float32(255), out=x)
    np.clip(np.rint(x, out=x), 0, 255, out=x)
    return x.astype(np.uint8)


_LUT_SIZE = 4096
_VIRIDIS_U8 = None  # (LUT_SIZE, 3) uint8, made on first use


def _viridis_u8(t: np.ndarray) -> np.ndarray:
    """Viridis ``(..., 3)`` uint8 for ``t`` in [0, 1] (clipped, NaN as 0), from a table of :data:`_LUT_SIZE`
    levels (each within half a level of :func:`colormap_viridis` rounded: previews are for people)."""
    global _VIRIDIS_U8
    if _VIRIDIS_U8 is None:
        _VIRIDIS_U8 = np.rint(colormap_viridis(np.linspace(0.0, 1.0, _LUT_SIZE)) * 255).astype(np.uint8)
    x = np.nan_to_num(np.asarray(t, dtype=np.float32), nan=0.0)
    np.clip(x, 0, 1, out=x)
    return _VIRIDIS_U8[np.rint(x * np.float32(_LUT_SIZE - 1)).astype(np.intp)]


def _stride(h: int, w: int) -> int:
    return max(1, math.ceil(max(h, w) / PREVIEW_MAX))


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    r = np.choose(i, [v, q, p, p, t, v])
    g = np.choose(i, [t, v, v, q, p, p])
    b = np.choose(i, [p, p, t, v, v, q])
    return np.stack([r, g, b], -1)


def _colour_bar(img: np.ndarray, lo: float, hi: float, label: str) -> np.ndarray:
    """Append a vertical viridis bar with tick labels to an (H, W, 3) uint8 image; (3, H', W') uint8 back."""
    from PIL import Image as PILImage
    from PIL import ImageDraw

    h = max(img.shape[0], 64)
    bar_w, text_w = max(8, h // 24), 64
    canvas = np.full((h, img.shape[1] + 6 + bar_w + text_w, 3), 255, np.uint8)
    canvas[: img.shape[0], : img.shape[1]] = img
    canvas[:, img.shape[1] + 6: img.shape[1] + 6 + bar_w] = _viridis_u8(np.linspace(1.0, 0.0, h))[:, None, :]
    pil = PILImage.fromarray(canvas)
    draw = ImageDraw.Draw(pil)
    x = img.shape[1] + 8 + bar_w
    for frac in (0.0, 0.5, 1.0):
        y = int((h - 12) * (1 - frac))
        draw.text((x, y), f"{lo + frac * (hi - lo):.3g}", fill=(0, 0, 0))
    draw.text((x, int((h - 12) * 0.25)), label, fill=(90, 90, 90))
    return np.ascontiguousarray(np.asarray(pil).transpose(2, 0, 1))


def _panels(values: list[np.ndarray], m: np.ndarray, hi: float) -> np.ndarray:
    """Viridis panels of ``values / hi`` side by side (6 white columns between), white outside ``m``;
    (h, w, 3) uint8."""
    panels = []
    for v in values:
        rgb = _viridis_u8(v / np.float32(hi))
        rgb[~m] = 255
        panels.append(rgb)
    gap = np.full((m.shape[0], 6, 3), 255, np.uint8)
    return np.concatenate([x for p in panels for x in (gap, p)][1:], 1)


def previews(maps: Mapping[str, np.ndarray], right_up: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """8-bit preview images ``(3, h, w)`` uint8 keyed by file stem (module docstring for the colour maps).

    Args:
        maps: ``(C, H, W)`` float maps keyed by the spec's stems, with ``mask`` ``(1, H, W)``.
        right_up: stage directions of image right and up ``((3,), (3,))`` for the tangent hue; default
            x and y.

    Examples:
        >>> maps = {"mask": np.ones((1, 2, 3), np.float32), "specular_normal": np.zeros((3, 2, 3), np.float32)}
        >>> p = previews(maps)
        >>> sorted(p), p["specular_normal"].shape, int(p["specular_normal"][0, 0, 0])  # (n + 1) / 2 = 0.5
        (['mask', 'specular_normal'], (3, 2, 3), 128)
    """
    m, s, keys = _preview_plan(maps)
    return {k: _preview(k, maps, m, s, right_up) for k in keys}


_PREVIEW_ORDER = ("diffuse_normal", "specular_normal", "reflection", "diffuse_albedo", "specular_albedo",
                  "roughness", "tangent", "uncertainty", "mask")


def _preview_plan(maps: Mapping[str, np.ndarray]) -> tuple[np.ndarray, int, list[str]]:
    """The thumbnail mask, the stride and the stems that get a preview (each made by :func:`_preview`, so that
    :func:`write_outputs` builds them as separate jobs; the mask is read once)."""
    mask = np.asarray(maps["mask"][0]) > 0.5
    s = _stride(*mask.shape)
    keys = [k for k in _PREVIEW_ORDER if k == "mask" or (k in maps and (k != "uncertainty" or "roughness" in maps))]
    return mask[::s, ::s], s, keys


def _preview(key: str, maps: Mapping[str, np.ndarray], m: np.ndarray, s: int,
             right_up: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """One preview of :func:`previews` (``m``: the thumbnail mask, ``s``: the stride); float32 arithmetic."""
    f32 = np.float32
    if key in ("diffuse_normal", "specular_normal", "reflection"):
        n = np.asarray(maps[key][:, ::s, ::s], dtype=f32).transpose(1, 2, 0)
        return _u8(np.where(m[..., None], (n + f32(1)) * f32(0.5), f32(0)))
    if key in ("diffuse_albedo", "specular_albedo"):
        a = np.asarray(maps[key][:, ::s, ::s], dtype=f32).transpose(1, 2, 0)
        if a.shape[-1] == 1:
            a = np.repeat(a, 3, -1)
        ref = float(np.percentile(a[m], 99.5)) if m.any() else 1.0
        ref = ref if ref > 0 and math.isfinite(ref) else 1.0
        with np.errstate(over="ignore"):  # a masked pixel's albedo may exceed float32 / ref: it clips to 1, unseen
            x = np.clip(a / f32(ref), 0, 1)
        return _u8(np.where(m[..., None], np.power(x, f32(1 / 2.2), out=x), f32(0)))
    if key == "roughness":
        r = np.asarray(maps["roughness"][:, ::s, ::s], dtype=f32)
        vals = r[:, m]
        hi = float(np.percentile(vals, 99)) if vals.size else 1.0
        hi = hi if hi > 0 and math.isfinite(hi) else 1.0
        return _colour_bar(_panels(list(r), m, hi), 0.0, hi, "sigma")
    if key == "tangent":
        t = np.asarray(maps["tangent"][:, ::s, ::s], dtype=f32)
        right, up = right_up if right_up is not None else (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        tx = np.tensordot(np.asarray(right, f32), t, 1)
        ty = np.tensordot(np.asarray(up, f32), t, 1)
        hue = (np.arctan2(ty, tx) % f32(math.pi)) / f32(math.pi)
        val = np.where(m, np.clip(np.hypot(tx, ty), 0, 1), f32(0))
        return _u8(_hsv_to_rgb(hue, np.ones_like(hue), val))
    if key == "uncertainty":  # uncertainty.exr: channels sigma_u, sigma_v first
        se = np.asarray(maps["uncertainty"][:2, ::s, ::s], dtype=f32)
        rel = se / np.maximum(np.asarray(maps["roughness"][:2, ::s, ::s], dtype=f32), f32(1e-12))
        return _colour_bar(_panels(list(rel), m, 0.2), 0.0, 0.2, "se/sigma")  # relative, 0 to 20 %
    return np.repeat((m * np.uint8(255))[None], 3, 0)  # the mask


def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    if isinstance(x, Path):
        return str(x)
    return x


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1.

    Examples:
        >>> 1 <= available_cores() <= (os.cpu_count() or 1)
        True
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class _Only(Mapping):
    """The entries ``keys`` of ``maps``, fetched on access (``maps`` may read them from disk)."""

    def __init__(self, maps: Mapping, keys: tuple[str, ...]) -> None:
        self._maps, self._keys = maps, tuple(k for k in keys if k in maps)

    def __getitem__(self, key: str):
        if key not in self._keys:
            raise KeyError(key)
        return self._maps[key]

    def __iter__(self):
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


def _link_written(maps: Mapping[str, np.ndarray], stem: str, names: tuple[str, ...], dst: Path) -> bool:
    """Link ``dst`` to the map's file if ``maps`` already holds it as the uncompressed OpenEXR file of
    ``names`` (a spilled fit's store, :meth:`~roughtorch.io.spill.SpilledMaps.exr_file`); False where it does
    not or the link fails (another file system): the map is then encoded.  The caller syncs the link to disk
    like every written file (:func:`~roughtorch.io.atomic.atomic_file`)."""
    src = getattr(maps, "exr_file", None)
    path = src(stem, names) if src is not None else None
    if path is None:
        return False
    try:
        os.link(path, dst)
    except OSError:
        return False
    return True


def _write_map(maps: Mapping[str, np.ndarray], stem: str, names: tuple[str, ...], dst: Path, compression: str) -> bool:
    """Write map ``stem`` as ``dst``; returns whether the caller still has to sync the file.

    Uncompressed (``none``, or ``auto``'s choice), the map is linked where ``maps`` already holds its file
    (:func:`_link_written`), else laid out here (:meth:`~roughtorch.io.exr_scanlines.ScanlineLayout.write_file`:
    OpenEXR's bytes, written past the page cache; inside a fit OpenEXR's own writer took 0.17-0.22 s per
    2064² RGB map, mostly in the kernel; alone 0.06 s against 0.02 s); compressed, OpenEXR encodes it and
    syncs it."""
    data = np.asarray(maps[stem], dtype=np.float32)
    method = map_compression(data) if compression == "auto" else compression
    if method != "none":
        write_exr(dst, data, names, compression=method)
        return False
    if not _link_written(maps, stem, names, dst):
        ScanlineLayout(*data.shape[1:], names).write_file(dst, data)
    return True


# long: the atomic folder, map and preview jobs on the writer pool beside the report, syncs; docstring example
def write_outputs(
    out: str | Path,
    maps: Mapping[str, np.ndarray],
    channels: Mapping[str, tuple[str, ...]],
    report: Mapping | Callable[[], Mapping],
    *,
    overwrite: bool = False,
    with_previews: bool = True,
    right_up: tuple[np.ndarray, np.ndarray] | None = None,
    threads: int | None = None,
    compression: str = MAP_COMPRESSION,
) -> Path:
    """Write ``maps`` (``(C, H, W)`` float32, keyed by stem; only the keys of ``channels``), the report and
    previews into ``out``, atomically (module docstring).  Returns ``out``.

    The EXR files are encoded ``threads`` at a time (default: the cores this process may use; the
    encoder releases the GIL, and OpenEXR's own pool splits each file's line blocks), with ``compression``
    (:data:`~roughtorch.io.exr.MAP_COMPRESSIONS`; default :data:`~roughtorch.io.exr.MAP_COMPRESSION`, ``auto``:
    each map ``rle`` or ``none`` by :func:`~roughtorch.io.exr.map_compression`).

    The written report is ``report`` plus ``temporary_folders`` (earlier runs' leftovers removed/left);
    ``report`` itself is updated with that section too.  ``report`` may be a function returning it: it is
    then called in this thread while the maps and previews are being written (a fit's report statistics
    beside the encoders), and what it returns is written and updated.

    Raises:
        CaptureError: ``out`` holds files and ``overwrite`` is False.

    Examples:
        >>> import tempfile
        >>> from roughtorch.io.exr import read_exr
        >>> out = Path(tempfile.mkdtemp()) / "maps"
        >>> maps = {"mask": np.ones((1, 2, 2), np.float32), "roughness": np.full((2, 2, 2), 0.2, np.float32)}
        >>> _ = write_outputs(out, maps, {"mask": ("Y",), "roughness": ("X", "Y")}, {"method": "full"})
        >>> sorted(p.name for p in out.iterdir()), read_exr(out / "roughness.exr", channels=("X", "Y")).shape
        (['mask.exr', 'previews', 'report.json', 'roughness.exr'], (2, 2, 2))
        >>> sorted(json.loads((out / "report.json").read_text()))
        ['method', 'temporary_folders']
    """
    validate_choice(compression, MAP_COMPRESSIONS, "EXR compression")
    out = check_output_dir(out, overwrite)
    with atomic_directory(out, overwrite=overwrite) as state:
        tmp = state.tmp
        def encode(stem: str) -> None:  # each map is fetched when its file is encoded (maps may be on disk)
            dst = tmp / f"{stem}.exr"
            if _write_map(maps, stem, tuple(channels[stem]), dst, compression):
                syncs.append(sync_pool.submit(fsync_file, dst))  # on disk meanwhile: the other maps go on

        syncs: list = []
        preview_jobs = []
        if with_previews:  # one job per preview (numpy and zlib release the GIL), beside the EXR encodes
            (tmp / "previews").mkdir()
            only = _Only(maps, tuple(channels))
            m, s, keys = _preview_plan(only)

            def preview_file(key: str) -> None:  # zlib level 1: previews are for people; 4x less CPU than 6
                write_png(tmp / "previews" / f"{key}.png", _preview(key, only, m, s, right_up), bit_depth=8, level=1)

            preview_jobs = [lambda k=key: preview_file(k) for key in keys]
        jobs = [lambda s=stem: encode(s) for stem in channels] + preview_jobs
        n = threads or available_cores()
        with ThreadPoolExecutor(1, thread_name_prefix="roughtorch-sync") as sync_pool:  # waits on the disk
            if n > 1 and len(jobs) > 1:
                with ThreadPoolExecutor(min(n, len(jobs)), thread_name_prefix="roughtorch-write") as pool:
                    futures = [pool.submit(job) for job in jobs]  # the EXR files, then the previews' short jobs
                    if callable(report):
                        report = report()
                    for f in futures:
                        f.result()
            else:
                for job in jobs:
                    job()
                if callable(report):
                    report = report()
            for f in syncs:  # every linked file on disk before the folder is renamed into place
                f.result()
        if isinstance(report, dict):
            report["temporary_folders"] = state.report()
        full = {**dict(report), "temporary_folders": state.report()}
        text = json.dumps(_json_safe(full), indent=2, allow_nan=False)
        (tmp / "report.json").write_text(text + "\n", encoding="utf-8")
    return out
