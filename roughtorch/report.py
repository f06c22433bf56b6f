"""``report.json`` of a fit (capture spec, "Output of roughtorch fit"): counts, statistics and warnings.

Shared by ``roughtorch fit`` (:func:`roughtorch.pipeline.fit`) and the torch-free onnxruntime path
(``onnx/run_capture.py``): numpy only, so it imports without torch.  The reason bits are passed in as a
:class:`ReasonTable` (``roughtorch.validity.Reason`` in the torch path, ``pipeline.json`` in a deployment).
"""
from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

__all__ = ["ReasonTable", "map_statistics", "reason_counts", "build_report", "STATS_SAMPLE", "STATS_CHUNK"]

STATS_SAMPLE = 1_000_000
"""Most values a map's percentiles are taken over (a regular subsample of the valid pixels beyond it)."""

STATS_CHUNK = 1 << 20
"""Pixels per chunk of the report's statistics (:func:`map_statistics`): a chunk's values stay in cache."""


@dataclass(frozen=True)
class ReasonTable:
    """The ``reason`` map's bits for the report.

    Attributes:
        primary: ``(bit, text)`` in the order a masked pixel is counted under its first flag
            (``roughtorch.pipeline.PRIMARY_REASON_ORDER``); ``outside_mask`` is never counted inside the object.
        every: ``(bit, text)`` of every flag, in flag order (the ``masked_pixels_by_flag`` section).
        outside_mask: the bit of "outside the object mask".
        invalid_input: the text of the invalid-input flag (named in the input warnings).

    Examples:
        >>> t = ReasonTable(primary=((2, "saturated"), (1, "outside mask")), every=((1, "outside mask"),
        ...                 (2, "saturated")), outside_mask=1, invalid_input="invalid input")
        >>> ReasonTable.from_json(t.to_json()) == t  # stored in report.json / pipeline.json
        True
    """

    primary: tuple[tuple[int, str], ...]
    every: tuple[tuple[int, str], ...]
    outside_mask: int
    invalid_input: str

    def to_json(self) -> dict:
        return {"primary": [list(x) for x in self.primary], "every": [list(x) for x in self.every],
                "outside_mask": self.outside_mask, "invalid_input": self.invalid_input}

    @classmethod
    def from_json(cls, d: Mapping) -> ReasonTable:
        return cls(tuple((int(b), str(t)) for b, t in d["primary"]), tuple((int(b), str(t)) for b, t in d["every"]),
                   int(d["outside_mask"]), str(d["invalid_input"]))


def map_statistics(x: np.ndarray, sel: np.ndarray) -> dict:
    """min, max, mean (exact) and median, 1st/99th percentiles (over a regular subsample of at most
    :data:`STATS_SAMPLE` pixels for large maps) of ``x`` where ``sel``.

    Examples:
        >>> x = np.arange(5, dtype=np.float32)
        >>> s = map_statistics(x, x > 0)
        >>> s["count"], s["min"], s["max"], s["mean"], s["median"]
        (4, 1.0, 4.0, 2.5, 2.5)
    """
    chunks = _Chunks(sel)
    return chunks.finish([chunks.part(x, i) for i in range(len(chunks))])


_SCRATCH = threading.local()


def _scratch(name: str, n: int, dtype) -> np.ndarray:
    """``n`` elements of this thread's reusable buffer ``name`` (grown as needed; contents undefined)."""
    buf = getattr(_SCRATCH, name, None)
    if buf is None or buf.dtype != dtype or buf.size < n:
        buf = np.empty(max(n, 1), dtype)
        setattr(_SCRATCH, name, buf)
    return buf[:n]


class _Chunks:
    """``sel`` cut into runs of about :data:`STATS_CHUNK` pixels (whole rows of a 2-D ``sel``), for statistics
    computed chunk by chunk.

    A chunk's valid values are gathered in cache (a whole-map boolean gather of a 24 MP map took 66 ms and a
    96 MB copy); min, max and the float64 sum merge exactly, and the subsample is the one of the gathered
    whole: every ``step``-th valid value, ``step = count // STATS_SAMPLE + 1``, the chunk's first one found
    from the valid count before it.  The result does not depend on how the chunks are shared out.
    """

    def __init__(self, sel: np.ndarray) -> None:
        sel = np.asarray(sel, dtype=bool)
        self.width = int(sel.shape[-1]) if sel.ndim >= 2 and sel.shape[-1] > 0 else 1
        self.sel = sel.reshape(-1)
        n = self.sel.size
        step = max(1, STATS_CHUNK // self.width) * self.width  # whole rows of a 2-D selection
        self.bounds = [(a, min(a + step, n)) for a in range(0, n, step)] or [(0, 0)]
        self.counts = [int(np.count_nonzero(self.sel[a:b])) for a, b in self.bounds]
        self.before = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64).tolist()
        self.count = int(sum(self.counts))
        self.step = self.count // STATS_SAMPLE + 1

    def __len__(self) -> int:
        return len(self.bounds)

    def values(self, x: np.ndarray, i: int) -> np.ndarray:
        """The selected values of chunk ``i`` of ``x`` (any shape of ``sel``'s size), in this thread's scratch
        buffer: valid until its next call (copy what is kept).  A chunk is whole rows of a 2-D selection, cut
        from ``x`` before it is flattened: a strided ``x`` (a spilled fit's OpenEXR file,
        :class:`~roughtorch.io.spill.SpilledMaps`) is copied chunk by chunk, into the same buffer each time
        (fresh chunk-sized copies cost a 24 MP report ~150k page faults)."""
        a, b = self.bounds[i]
        rows = np.asarray(x).reshape(-1, self.width)[a // self.width:-(-b // self.width)]
        if not rows.flags.c_contiguous:
            flat = _scratch("rows", rows.size, rows.dtype)
            np.copyto(flat.reshape(rows.shape), rows)
            rows = flat
        return np.compress(self.sel[a:b], rows.reshape(-1), out=_scratch("values", self.counts[i], rows.dtype))

    def part(self, x: np.ndarray, i: int):
        """``(min, max, float64 sum, subsample)`` of chunk ``i`` of ``x`` (any shape of ``sel``'s size), or None."""
        v = self.values(x, i)
        if v.size == 0:
            return None
        return v.min(), v.max(), v.sum(dtype=np.float64), v[(-self.before[i]) % self.step::self.step].copy()

    def finish(self, parts: list) -> dict:
        """The statistics from the chunks' :meth:`part` s, in chunk order."""
        parts = [p for p in parts if p is not None]
        if not parts:
            return {"count": 0}
        q = np.concatenate([p[3] for p in parts]).astype(np.float64)
        p01, med, p99 = np.percentile(q, [1, 50, 99])
        total = 0.0
        for p in parts:
            total += float(p[2])
        return {"count": self.count, "min": float(min(p[0] for p in parts)), "max": float(max(p[1] for p in parts)),
                "mean": total / self.count, "median": float(med), "p01": float(p01), "p99": float(p99)}


def reason_counts(reason: np.ndarray, sel: np.ndarray, table: ReasonTable) -> tuple[dict[str, int], dict[str, int]]:
    """Masked pixels of ``sel`` by primary reason (each pixel counted once, under its first flag in
    ``table.primary``) and by every flag it carries (a pixel counted under each of its flags).

    Examples:
        >>> t = ReasonTable(primary=((2, "saturated"), (4, "too dark"), (1, "outside mask")),
        ...                 every=((1, "outside mask"), (2, "saturated"), (4, "too dark")), outside_mask=1,
        ...                 invalid_input="invalid input")
        >>> reason = np.array([0, 2, 6, 4, 1])  # 6 = saturated and too dark
        >>> reason_counts(reason, np.ones(5, dtype=bool), t)
        ({'saturated': 2, 'too dark': 1}, {'saturated': 2, 'too dark': 2})
    """
    chunks = _Chunks(sel)
    hist = np.zeros(0, np.int64)
    rest = []  # values beyond the histogram's range (not reason bits of this package)
    for i in range(len(chunks)):  # a histogram of the few distinct values, chunk by chunk in cache
        r = chunks.values(reason, i)
        if r.size == 0:
            continue
        if int(r.min()) < 0 or int(r.max()) >= 1 << 20:
            rest.append(r.copy())
            continue
        h = np.bincount(r)
        hist = np.pad(hist, (0, max(0, h.size - hist.size)))
        hist[:h.size] += h
    values = np.flatnonzero(hist)
    counts = hist[values]
    if rest:
        v, c = np.unique(np.concatenate(rest), return_counts=True)
        values, counts = np.concatenate([values, v]), np.concatenate([counts, c])
    primary: dict[str, int] = {}
    left = values != 0
    for bit, text in table.primary:
        hit = left & ((values & bit) != 0)
        left &= ~hit
        if bit != table.outside_mask and hit.any():
            primary[text] = int(counts[hit].sum())
    every = {text: int(counts[(values & bit) != 0].sum()) for bit, text in table.every
             if bit != table.outside_mask and ((values & bit) != 0).any()}
    return primary, every


def _channel_statistics(x: np.ndarray, chunks: _Chunks, pool: ThreadPoolExecutor | None) -> list[dict]:
    """:func:`map_statistics` of every channel of ``x (C, H, W)``, chunk by chunk on ``pool`` when given; the
    channels of a broadcast (a luminance fit's albedo read back as R, G, B) are one plane, counted once."""
    if x.shape[0] > 1 and x.strides[0] == 0:
        one = _channel_statistics(x[:1], chunks, pool)[0]
        return [dict(one) for _ in range(x.shape[0])]
    tasks = [(c, i) for c in range(x.shape[0]) for i in range(len(chunks))]
    run = (lambda t: chunks.part(x[t[0]], t[1]))
    parts = list(map(run, tasks) if pool is None else pool.map(run, tasks))
    n = len(chunks)
    finish = (lambda c: chunks.finish(parts[c * n:(c + 1) * n]))
    return list(map(finish, range(x.shape[0])) if pool is None else pool.map(finish, range(x.shape[0])))


# long: the report's warnings and sections built in the spec's order; docstring with an Example
def build_report(
    *,
    inputs: dict,
    maps: Mapping[str, np.ndarray],
    channels: Mapping[str, Sequence[str]],
    object_mask: np.ndarray,
    method: str,
    why: str,
    reasons: ReasonTable,
    warnings: Sequence[str],
    input_counts: Mapping[str, int],
    luminance_only: bool,
    has_diffuse: bool,
    discrete_leds: bool,
    timings: Mapping[str, float],
    device: str,
    tile: int,
    versions: dict,
    extra: dict,
    threads: int = 1,
) -> dict:
    """The report dict (``format`` ``roughtorch.report/1``).

    Args:
        inputs: the ``inputs`` section (capture, setup, camera, size, channels, conditions, ...).
        maps: float32 ``(C, H, W)`` maps with ``reason`` int32 ``(1, H, W)`` and ``mask``.
        channels: the written maps' stem -> channel names (``statistics`` covers them, ``mask`` aside).
        object_mask: bool ``(H, W)`` object pixels (all True without a capture mask).
        warnings: manifest and decode notes, in order; input_counts: pixel counts per kind of invalid input.
        luminance_only / has_diffuse / discrete_leds: facts that add the corresponding warnings.
        threads: threads for the statistics: each map's channels go in chunks of :data:`STATS_CHUNK` pixels
            (numpy releases the GIL in the masking and the reductions; a chunk's values stay in cache), then
            the channels' percentiles; one map is read at a time (a spilled fit's maps come back from disk,
            so the peak memory holds one map and the chunks); the result does not depend on it.

    Examples:
        >>> t = ReasonTable(((1, "outside mask"),), ((1, "outside mask"),), 1, "invalid input")
        >>> maps = {"reason": np.zeros((1, 2, 2), np.int32), "mask": np.ones((1, 2, 2), np.float32),
        ...         "roughness": np.full((2, 2, 2), 0.1, np.float32)}
        >>> rep = build_report(inputs={}, maps=maps, channels={"roughness": ("U", "V")},
        ...                    object_mask=np.ones((2, 2), bool), method="full", why="given", reasons=t,
        ...                    warnings=[], input_counts={}, luminance_only=False, has_diffuse=True,
        ...                    discrete_leds=False, timings={"fit_s": 0.5}, device="cpu", tile=256, versions={},
        ...                    extra={})
        >>> rep["format"], rep["valid_fraction"], round(rep["statistics"]["roughness"]["U"]["median"], 4)
        ('roughtorch.report/1', 1.0, 0.1)
    """
    obj = object_mask
    reason = maps["reason"][0]
    valid = maps["mask"][0] > 0.5
    n_obj = int(obj.sum())
    masked, masked_all_flags = reason_counts(reason, obj, reasons)
    warn = list(warnings)
    for text, n in input_counts.items():
        warn.append(f"{n} pixel(s) with {text} masked (reason: {reasons.invalid_input})")
    n_valid = int((valid & obj).sum())
    if n_obj and n_valid < n_obj:
        warn.append(f"{n_obj - n_valid} of {n_obj} object pixels masked; by primary reason: "
                    + "; ".join(f"{k}: {v}" for k, v in masked.items()))
    if n_valid == 0:
        warn.append("no valid pixel: every map is masked")
    if luminance_only:
        warn.append("single-channel (Y) images: albedo maps repeat Y in R, G and B")
    if not has_diffuse:
        warn.append("unpolarized capture: treated as specular only; no diffuse maps written")
    if method != "full":
        warn.append(f"method {method!r} does not estimate a tangent: tangent.exr not written")
    if discrete_leds:
        warn.append("discrete LED stage: pattern polynomials used unchanged (moment sums over the LEDs)")
    stats: dict[str, dict] = {}
    chunks = _Chunks(valid)
    pool = ThreadPoolExecutor(threads, thread_name_prefix="roughtorch-report") if threads > 1 else None
    try:
        for stem, names in channels.items():
            if stem == "mask":
                continue
            # each map fetched once (a spilled fit's as a memory map of its file), its chunks on the threads
            stats[stem] = dict(zip(names, _channel_statistics(maps[stem], chunks, pool)))
    finally:
        if pool is not None:
            pool.shutdown()
    return {
        "format": "roughtorch.report/1",
        "inputs": inputs,
        "method": {"name": method, "why": why},
        "outputs": {stem: list(names) for stem, names in channels.items()},
        "object_pixels": n_obj,
        "valid_pixels": n_valid,
        "valid_fraction": (n_valid / n_obj) if n_obj else 0.0,
        "masked_pixels_by_reason": masked,
        "masked_pixels_by_flag": masked_all_flags,
        "statistics": stats,
        "warnings": warn,
        "timings": {k: round(v, 4) for k, v in timings.items()},
        "device": device,
        "tile": tile,
        "versions": versions,
        "capture_extra_fields": extra,
    }
