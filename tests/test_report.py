"""report.build_report: the statistics section, and that computing it on several threads changes nothing."""
from __future__ import annotations

import numpy as np

from roughtorch.report import ReasonTable, build_report


def _report(maps, threads):
    t = ReasonTable(((1, "outside mask"),), ((1, "outside mask"),), 1, "invalid input")
    return build_report(inputs={}, maps=maps, channels={"roughness": ("U", "V"), "specular_albedo": ("R", "G", "B")},
                        object_mask=np.ones(maps["mask"].shape[1:], bool), method="full", why="given", reasons=t,
                        warnings=[], input_counts={}, luminance_only=False, has_diffuse=True, discrete_leds=False,
                        timings={}, device="cpu", tile=256, versions={}, extra={}, threads=threads)


def test_statistics_are_the_masked_values_and_do_not_depend_on_threads():
    rng = np.random.default_rng(5)
    H, W = 61, 47
    valid = rng.random((H, W)) > 0.3
    maps = {"reason": np.where(valid, 0, 1).astype(np.int32)[None], "mask": valid.astype(np.float32)[None],
            "roughness": rng.gamma(2.0, 0.1, (2, H, W)).astype(np.float32),
            "specular_albedo": rng.random((3, H, W)).astype(np.float32)}
    one, two = _report(maps, 1), _report(maps, 4)
    assert one == two
    st = one["statistics"]
    assert list(st) == ["roughness", "specular_albedo"] and list(st["specular_albedo"]) == ["R", "G", "B"]
    v = maps["roughness"][1][valid]  # below STATS_SAMPLE: every valid pixel enters the percentiles
    s = st["roughness"]["V"]
    assert s["count"] == int(valid.sum())
    assert (s["min"], s["max"]) == (float(v.min()), float(v.max()))
    np.testing.assert_allclose(s["mean"], v.astype(np.float64).mean(), rtol=1e-12)
    np.testing.assert_allclose([s["p01"], s["median"], s["p99"]], np.percentile(v.astype(np.float64), [1, 50, 99]),
                               rtol=1e-12)


def test_chunked_statistics_equal_the_whole_gather(monkeypatch):
    """Statistics chunk by chunk (report.STATS_CHUNK) are those of the whole gathered map: the same
    subsample (every step-th valid value across chunk borders), exact min/max, the float64 mean."""
    import roughtorch.report as R

    monkeypatch.setattr(R, "STATS_CHUNK", 1000)  # 61 x 47 = 2867 pixels: 3 chunks, the last one short
    monkeypatch.setattr(R, "STATS_SAMPLE", 300)  # ~2000 valid values: step 7
    rng = np.random.default_rng(7)
    H, W = 61, 47
    valid = rng.random((H, W)) > 0.3
    valid[:, :21] = False  # a run of invalid pixels, so a chunk's first sample is not at its start
    x = rng.gamma(2.0, 0.1, (H, W)).astype(np.float32)
    s = R.map_statistics(x, valid)
    v = x[valid]
    q = v[:: v.size // 300 + 1].astype(np.float64)
    assert s["count"] == v.size and (s["min"], s["max"]) == (float(v.min()), float(v.max()))
    np.testing.assert_allclose(s["mean"], v.astype(np.float64).mean(), rtol=1e-12)
    np.testing.assert_array_equal([s["p01"], s["median"], s["p99"]], np.percentile(q, [1, 50, 99]))
    assert R.map_statistics(x, np.zeros_like(valid)) == {"count": 0}
    maps = {"reason": np.where(valid, 0, 1).astype(np.int32)[None], "mask": valid.astype(np.float32)[None],
            "roughness": np.stack([x, 2 * x]), "specular_albedo": rng.random((3, H, W)).astype(np.float32)}
    one, two = _report(maps, 1), _report(maps, 3)
    assert one == two and one["statistics"]["roughness"]["U"] == s


def test_reason_counts_from_the_histogram_equal_per_pixel_counts():
    """reason_counts counts the distinct reason values (a histogram): the same as testing every pixel."""
    from roughtorch.report import reason_counts

    t = ReasonTable(primary=((4, "c"), (1, "out"), (2, "a"), (8, "d")), every=((1, "out"), (2, "a"), (4, "c"), (8, "d")),
                    outside_mask=1, invalid_input="c")
    rng = np.random.default_rng(3)
    reason = rng.integers(0, 16, (40, 30)).astype(np.int32)
    sel = rng.random((40, 30)) > 0.2
    r = reason[sel]
    primary, every = reason_counts(reason, sel, t)
    want_primary = {}
    for text, bit in (("c", 4), ("a", 2), ("d", 8)):
        prior = [b for b, _ in t.primary[:[b for b, _ in t.primary].index(bit)]]
        n = int(sum(1 for v in r if v & bit and not any(v & b for b in prior)))
        if n:
            want_primary[text] = n
    assert primary == want_primary
    assert every == {text: int(((r & bit) != 0).sum()) for bit, text in t.every if bit != 1}
    big = np.array([[1 << 24, 2]], dtype=np.int64)  # beyond the histogram's range: counted by np.unique
    assert reason_counts(big, np.ones((1, 2), bool), t) == ({"a": 1}, {"a": 1})
