"""write_outputs (roughtorch.io.outputs): a report built while the maps are written."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from roughtorch.io.exr import read_exr
from roughtorch.io.outputs import write_outputs


def _maps():
    rng = np.random.default_rng(0)
    return ({"mask": np.ones((1, 16, 12), np.float32), "roughness": rng.random((2, 16, 12), dtype=np.float32)},
            {"mask": ("Y",), "roughness": ("sigma_u", "sigma_v")})


def test_report_function_runs_beside_the_encoders(tmp_path):
    """A report given as a function is called once, in the calling thread, after the map and preview jobs
    were handed to the writers; what it returns is written (with ``temporary_folders``)."""
    maps, channels = _maps()
    calls = []

    def report():
        calls.append(threading.current_thread() is threading.main_thread())
        return {"method": "full", "statistics": {"roughness": {"sigma_u": {"median": 0.5}}}}

    out = write_outputs(tmp_path / "out", maps, channels, report, threads=2)
    assert calls == [True]
    written = json.loads((out / "report.json").read_text())
    assert written["method"] == "full" and written["statistics"]["roughness"]["sigma_u"]["median"] == 0.5
    assert "temporary_folders" in written
    np.testing.assert_array_equal(read_exr(out / "roughness.exr", channels=channels["roughness"]).data,
                                  maps["roughness"])
    out1 = write_outputs(tmp_path / "one", maps, channels, report, threads=1)  # one writer: the same files
    assert calls == [True, True] and json.loads((out1 / "report.json").read_text())["method"] == "full"


def test_report_function_that_fails_leaves_nothing(tmp_path):
    """A failing report function: its error comes out after the writers stop, and nothing is left under the
    output's name."""
    maps, channels = _maps()

    def report():
        raise ValueError("report: bad statistics")

    with pytest.raises(ValueError, match="bad statistics"):
        write_outputs(tmp_path / "out", maps, channels, report, threads=2)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_albedo_preview_of_a_masked_huge_value_warns_nothing():
    """A masked pixel may hold an albedo near float32's largest value (responses that overflowed; the pixel is
    flagged, the map finite): its preview pixel is black, and the scaling by the valid pixels' 99.5th
    percentile must not print numpy's overflow warning on the command line's stderr."""
    import warnings

    from roughtorch.io.outputs import previews

    mask = np.ones((1, 4, 4), np.float32)
    mask[0, 1, 2] = 0.0
    albedo = np.full((3, 4, 4), 0.25, np.float32)
    albedo[:, 1, 2] = 3e38
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = previews({"mask": mask, "diffuse_albedo": albedo})
    assert int(p["diffuse_albedo"][:, 1, 2].max()) == 0 and int(p["diffuse_albedo"][:, 0, 0].min()) == 255
