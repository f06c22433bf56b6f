"""Maps kept on disk during a fit (roughtorch.io.spill): the store round-trips, and a spilled fit writes
the same files as one that keeps its maps in memory."""
from __future__ import annotations

import json

import numpy as np
import pytest

from roughtorch.io import read_image
from roughtorch.io.spill import InMemoryMaps, SpilledMaps
from roughtorch.patterns import SH_9
from roughtorch.pipeline import fit

from ..capture_factory import write_capture


def test_spilled_store_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    store = SpilledMaps(tmp_path, height=5, width=4)
    ref = InMemoryMaps(height=5, width=4)
    for s in (store, ref):
        s.allocate("a", 3, np.float32)
        s.allocate("reason", 1, np.int32)
    a = rng.standard_normal((3, 5, 4)).astype(np.float32)
    for r0, r1 in ((0, 2), (2, 4), (4, 5)):  # bands, each written column range by column range
        for s in (store, ref):
            band = s.band(r0, r1)
            band["a"][:, :, :2] = a[:, r0:r1, :2]
            band["a"][:, :, 2:] = a[:, r0:r1, 2:]
            band["reason"][:] = r0
            s.flush()
    for k in ("a", "reason"):
        np.testing.assert_array_equal(store[k], ref[k])
        assert store[k].dtype == ref[k].dtype
    np.testing.assert_array_equal(store["a"], a)
    store["b"] = a[:1] * 2  # whole-map assignment, then deletion removes the file
    np.testing.assert_array_equal(store["b"], a[:1] * 2)
    del store["b"]
    assert "b" not in store and not (tmp_path / "b.raw").exists()
    assert sorted(store) == ["a", "reason"] and len(store) == 2
    with pytest.raises(ValueError, match="expected"):
        store["c"] = np.zeros((2, 3))
    store["y"] = a[:1]  # a one-channel map read back as 3 equal channels (a luminance fit's albedo)
    store.repeat_channels("y", 3)
    assert store.channels("y") == 3 and store["y"].shape == (3, 5, 4) and not store["y"].flags.writeable
    np.testing.assert_array_equal(store["y"], np.repeat(a[:1], 3, axis=0))
    store["y"] = a[:2]  # assigning a map again stores what is given
    assert store.channels("y") == 2
    np.testing.assert_array_equal(store["y"], a[:2])
    with pytest.raises(ValueError, match="one channel"):
        store.repeat_channels("a", 3)


@pytest.mark.parametrize("channels", [("R", "G", "B"), ("Y",)])
def test_spilled_fit_writes_the_same_files(tmp_path, channels):
    """A masked capture (tiles outside the mask are skipped), tiles that straddle band ends, RGB and Y."""
    write_capture(tmp_path / "cap", SH_9, size=23, anisotropic=True)
    if channels == ("Y",):  # luminance-only: rewrite the images with one channel
        from roughtorch.io import write_exr

        m = json.loads((tmp_path / "cap" / "capture.json").read_text())
        for e in m["images"]:
            p = tmp_path / "cap" / e["file"]
            write_exr(p, read_image(p).data.mean(0, keepdims=True), ("Y",))
    a = fit(tmp_path / "cap", tmp_path / "mem", tile=8, spill=False)
    b = fit(tmp_path / "cap", tmp_path / "disk", tile=8, spill=True)
    assert sorted(a.channels) == sorted(b.channels)
    for stem, names in a.channels.items():
        x = read_image(tmp_path / "mem" / f"{stem}.exr", channels=names).data
        y = read_image(tmp_path / "disk" / f"{stem}.exr", channels=names).data
        np.testing.assert_array_equal(x, y, err_msg=stem)
        np.testing.assert_array_equal(b.maps[stem], x, err_msg=stem)  # the result reads the written files
    ra = json.loads((tmp_path / "mem" / "report.json").read_text())
    rb = json.loads((tmp_path / "disk" / "report.json").read_text())
    for key in ("statistics", "masked_pixels_by_reason", "valid_pixels"):
        assert ra[key] == rb[key], key
    for stem in ("roughness", "mask"):
        assert (tmp_path / "disk" / "previews" / f"{stem}.png").read_bytes() == \
            (tmp_path / "mem" / "previews" / f"{stem}.png").read_bytes()
    assert not list(tmp_path.glob(".roughtorch-maps-*"))  # the spill folder is gone
