"""Maps kept on disk during a fit (roughtorch.io.spill): the store round-trips, and a spilled fit writes
the same files as one that keeps its maps in memory."""
from __future__ import annotations

import json

import numpy as np
import pytest

from roughtorch.io import read_image
from roughtorch.io.spill import InMemoryMaps, ReusedMaps, SpilledMaps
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


def test_spilled_maps_as_their_exr_files(tmp_path):
    """A float32 map allocated with its channel names is stored as that uncompressed OpenEXR file, offered to
    the encoder only once every row is written, with its channels as given (R, G, B stored B, G, R)."""
    rng = np.random.default_rng(1)
    store = SpilledMaps(tmp_path, height=5, width=4)
    store.allocate("albedo", 3, np.float32, names=("R", "G", "B"))
    store.allocate("reason", 1, np.int32, names=("Y",))  # not float32: a raw file
    store.allocate("odd", 3, np.float32, names=("G", "R", "B"))  # no strided view of that order: a raw file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["albedo.exr", "odd.raw", "reason.raw"]
    a = rng.standard_normal((3, 5, 4)).astype(np.float32)
    for r0, r1 in ((0, 2), (2, 4)):
        store.band(r0, r1)["albedo"][:] = a[:, r0:r1]
        store.flush()
        assert store.exr_file("albedo", ("R", "G", "B")) is None  # row 4 not written yet
    store.band(4, 5)["albedo"][:] = a[:, 4:]
    store.flush()
    path = store.exr_file("albedo", ("R", "G", "B"))
    assert path == tmp_path / "albedo.exr"
    assert store.exr_file("albedo", ("X", "Y", "Z")) is None and store.exr_file("reason", ("Y",)) is None
    np.testing.assert_array_equal(read_image(path, channels=("R", "G", "B")).data, a)
    np.testing.assert_array_equal(store["albedo"], a)
    assert store["albedo"].flags.c_contiguous and store["albedo"].flags.writeable  # a fresh copy
    np.testing.assert_array_equal(store.views()["albedo"], a)
    store["albedo"] = a * 2  # assigned whole: still its OpenEXR file
    assert store.exr_file("albedo", ("R", "G", "B")) == path
    np.testing.assert_array_equal(read_image(path, channels=("R", "G", "B")).data, a * 2)
    store["albedo"] = a[:1]  # another shape: a raw file, no longer offered
    assert store.exr_file("albedo", ("R", "G", "B")) is None and not path.exists()
    np.testing.assert_array_equal(store["albedo"], a[:1])


def test_one_plane_stored_as_every_channel(tmp_path):
    """A one-channel map allocated with three names (a luminance fit's albedo): its band buffers have one
    plane, its file is the R, G, B output with that plane in each, and it reads back as a broadcast."""
    rng = np.random.default_rng(2)
    store = SpilledMaps(tmp_path, height=3, width=4)
    store.allocate("albedo", 1, np.float32, names=("R", "G", "B"))
    y = rng.random((1, 3, 4), dtype=np.float32)
    band = store.band(0, 3)
    assert band["albedo"].shape == (1, 3, 4)
    band["albedo"][:] = y
    store.flush()
    store.repeat_channels("albedo", 3)  # already stored as three channels: nothing changes
    assert store.channels("albedo") == 3
    np.testing.assert_array_equal(read_image(store.exr_file("albedo", ("R", "G", "B")), channels=("R", "G", "B")).data,
                                  np.repeat(y, 3, axis=0))
    back = store["albedo"]
    assert back.shape == (3, 3, 4) and back.strides[0] == 0 and not back.flags.writeable
    np.testing.assert_array_equal(back, np.repeat(y, 3, axis=0))
    assert store.views()["albedo"].strides[0] == 0  # the report counts its channels once


def test_band_buffers_are_reused_and_zeroed(tmp_path):
    """Two sets of band buffers serve the bands in turn; a reused buffer starts at zero again."""
    store = SpilledMaps(tmp_path, height=7, width=3)
    store.allocate("m", 2, np.float32, names=("sigma_u", "sigma_v"))
    seen = []
    for r0 in range(0, 7, 3):
        b = store.band(r0, min(r0 + 3, 7))["m"]
        assert not b.any()  # zero, whatever the buffer held before
        seen.append(b.base if b.base is not None else b)
        b[:, :, 1] = r0 + 1
        store.flush()
    assert seen[2] is seen[0] and seen[1] is not seen[0]
    expect = np.zeros((2, 7, 3), np.float32)
    for r0 in range(0, 7, 3):
        expect[:, r0:r0 + 3, 1] = r0 + 1
    np.testing.assert_array_equal(store["m"], expect)


@pytest.mark.parametrize("channels", [("R", "G", "B"), ("Y",)])
def test_spilled_fit_writes_the_same_files(tmp_path, channels, monkeypatch):
    """A masked capture (tiles outside the mask are skipped), tiles that straddle band ends, RGB and Y: the
    fit whose maps overwrite its responses (:class:`ReusedMaps`, every map in their planes), the spilled fit
    and the fit with fresh zeroed maps (a ``postprocess`` keeps them) write the same files and report."""
    import roughtorch.pipeline as pipeline

    write_capture(tmp_path / "cap", SH_9, size=23, anisotropic=True)
    if channels == ("Y",):  # luminance-only: rewrite the images with one channel
        from roughtorch.io import write_exr

        m = json.loads((tmp_path / "cap" / "capture.json").read_text())
        for e in m["images"]:
            p = tmp_path / "cap" / e["file"]
            write_exr(p, read_image(p).data.mean(0, keepdims=True), ("Y",))
    stores = []

    class Recorded(ReusedMaps):
        def __init__(self, *args) -> None:
            super().__init__(*args)
            stores.append(self)

    monkeypatch.setattr(pipeline, "ReusedMaps", Recorded)
    mask = read_image(tmp_path / "cap" / "mask.png").data[0] > 0
    assert not mask[:5, 20:].any() and mask[:5].any()  # 5-pixel tiles: a corner tile is skipped, its band is not
    a = fit(tmp_path / "cap", tmp_path / "mem", tile=5, spill=False)
    assert len(stores) == 1 and all(np.shares_memory(stores[0][k], stores[0]._pools[0][0]) or
                                    np.shares_memory(stores[0][k], stores[0]._pools[1][0]) for k in stores[0])
    b = fit(tmp_path / "cap", tmp_path / "disk", tile=5, spill=True)
    c = fit(tmp_path / "cap", tmp_path / "fresh", tile=5, spill=False, postprocess=lambda res: None)
    assert len(stores) == 1  # neither the spilled fit nor the one with a postprocess reuses its responses
    assert sorted(a.channels) == sorted(b.channels) == sorted(c.channels)
    for stem, names in a.channels.items():
        x = read_image(tmp_path / "mem" / f"{stem}.exr", channels=names).data
        for other in ("disk", "fresh"):
            y = read_image(tmp_path / other / f"{stem}.exr", channels=names).data
            np.testing.assert_array_equal(x, y, err_msg=f"{stem} {other}")
        np.testing.assert_array_equal(b.maps[stem], x, err_msg=stem)  # the result reads the written files
        np.testing.assert_array_equal(a.maps[stem], x, err_msg=stem)
    ra = json.loads((tmp_path / "mem" / "report.json").read_text())
    for other in ("disk", "fresh"):
        rb = json.loads((tmp_path / other / "report.json").read_text())
        for key in ("statistics", "masked_pixels_by_reason", "valid_pixels"):
            assert ra[key] == rb[key], (key, other)
        for stem in ("roughness", "mask"):
            assert (tmp_path / other / "previews" / f"{stem}.png").read_bytes() == \
                (tmp_path / "mem" / "previews" / f"{stem}.png").read_bytes()
    assert not list(tmp_path.glob(".roughtorch-maps-*"))  # the spill folder is gone


@pytest.mark.parametrize("channels", [("R", "G", "B"), ("Y",)])
def test_spilled_fit_links_its_uncompressed_maps(tmp_path, channels, monkeypatch):
    """With uncompressed output, a spilled fit's float32 maps are already their output files (a luminance
    fit's albedo too, its plane written as R, G and B) and an in-memory fit lays its maps out itself
    (``ScanlineLayout.write_file``): OpenEXR encodes nothing, and every file is the one OpenEXR writes from
    the in-memory fit's maps, byte for byte."""
    import roughtorch.io.outputs as outputs

    write_capture(tmp_path / "cap", SH_9, size=23, anisotropic=True)
    if channels == ("Y",):
        from roughtorch.io import write_exr

        m = json.loads((tmp_path / "cap" / "capture.json").read_text())
        for e in m["images"]:
            p = tmp_path / "cap" / e["file"]
            write_exr(p, read_image(p).data.mean(0, keepdims=True), ("Y",))
    encoded, laid_out = [], []
    real, layout_write = outputs.write_exr, outputs.ScanlineLayout.write_file
    monkeypatch.setattr(outputs, "write_exr", lambda path, *a, **k: (encoded.append(path.stem), real(path, *a, **k)))
    monkeypatch.setattr(outputs.ScanlineLayout, "write_file",
                        lambda self, path, data: (laid_out.append(path.stem), layout_write(self, path, data)))
    a = fit(tmp_path / "cap", tmp_path / "mem", tile=8, spill=False, compression="none")
    assert encoded == [] and sorted(laid_out) == sorted(a.channels)  # in memory: laid out, not encoded
    laid_out.clear()
    fit(tmp_path / "cap", tmp_path / "disk", tile=8, spill=True, compression="none")
    assert encoded == [] and laid_out == []  # spilled: every map already is its file
    (tmp_path / "ref").mkdir()
    for stem in a.channels:
        ref = tmp_path / "ref" / f"{stem}.exr"  # the file OpenEXR writes from the in-memory fit's map
        real(ref, a.maps[stem], a.channels[stem], compression="none")
        assert (tmp_path / "mem" / f"{stem}.exr").read_bytes() == ref.read_bytes()
        assert (tmp_path / "disk" / f"{stem}.exr").read_bytes() == ref.read_bytes()
        assert (tmp_path / "disk" / f"{stem}.exr").stat().st_nlink == 1  # the spill folder's name is gone
