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
