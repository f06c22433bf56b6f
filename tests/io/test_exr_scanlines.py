"""roughtorch.io.exr_scanlines: uncompressed scanline OpenEXR files written row band by row band in place.

The reference is OpenEXR itself: a file laid out here must be, byte for byte, the file OpenEXR's writer
produces with ``compression="none"`` for the same pixels, and OpenEXR must read it back exactly.
"""
from __future__ import annotations

import numpy as np
import pytest

from roughtorch.errors import ShapeError
from roughtorch.io import exr_scanlines
from roughtorch.io.exr import read_exr, write_exr
from roughtorch.io.exr_scanlines import ScanlineLayout

CHANNELS = [("R", "G", "B"), ("X", "Y", "Z"), ("sigma_u", "sigma_v"), ("Y",),
            ("a_channel_name_longer_than_31_bytes", "b")]  # the last sets OpenEXR's long-names flag


@pytest.mark.parametrize("channels", CHANNELS)
def test_bytes_equal_openexr_uncompressed(tmp_path, channels, monkeypatch):
    """Bands written out of order, across the writer's chunk size, give OpenEXR's own file."""
    monkeypatch.setattr(exr_scanlines, "WRITE_BYTES", 3 * (8 + 4 * len(channels) * 7))  # 3 rows per write
    rng = np.random.default_rng(len(channels))
    data = rng.standard_normal((len(channels), 11, 7)).astype(np.float32)
    data[0, 2, 3], data[-1, 5, 0] = np.nan, np.inf  # stored as they are, like OpenEXR stores them
    write_exr(tmp_path / "ref.exr", data, channels, compression="none")
    layout = ScanlineLayout(11, 7, channels)
    layout.create(tmp_path / "ours.exr")
    for r0, r1 in ((6, 11), (0, 2), (2, 6)):
        layout.write_rows(tmp_path / "ours.exr", r0, data[:, r0:r1])
    ours = (tmp_path / "ours.exr").read_bytes()
    assert ours == (tmp_path / "ref.exr").read_bytes()
    assert len(ours) == layout.file_size
    back = read_exr(tmp_path / "ours.exr", channels=channels).data
    np.testing.assert_array_equal(back, data)
    if layout.viewable:
        view = layout.view(tmp_path / "ours.exr")
        assert view.shape == data.shape and not view.flags.writeable
        np.testing.assert_array_equal(view, data)


@pytest.mark.parametrize("channels", CHANNELS)
@pytest.mark.parametrize("direct", [True, False])
def test_whole_file_equals_openexr_uncompressed(tmp_path, channels, direct, monkeypatch):
    """:meth:`ScanlineLayout.write_file` (the output writer of an uncompressed map): OpenEXR's file, byte for
    byte, past the page cache or through it, with chunks and buffers that split rows and blocks."""
    from roughtorch.io import direct_write

    monkeypatch.setattr(exr_scanlines, "WRITE_BYTES", 3 * (8 + 4 * len(channels) * 7))
    monkeypatch.setattr(direct_write, "BUFFER_BYTES", 8192)  # a multiple of the block, smaller than the file
    real = direct_write.DirectFile
    monkeypatch.setattr(exr_scanlines, "DirectFile", lambda path: real(path, direct=direct))
    data = np.random.default_rng(7).standard_normal((len(channels), 97, 7)).astype(np.float32)
    data[0, 2, 3] = np.nan
    write_exr(tmp_path / "ref.exr", data, channels, compression="none")
    layout = ScanlineLayout(97, 7, channels)
    layout.write_file(tmp_path / "ours.exr", data)
    assert (tmp_path / "ours.exr").read_bytes() == (tmp_path / "ref.exr").read_bytes()
    with pytest.raises(ShapeError, match="expected"):
        layout.write_file(tmp_path / "bad.exr", data[:, :5])


def test_channel_order_and_view_limits(tmp_path):
    assert ScanlineLayout(1, 1, ("R", "G", "B")).file_order == (2, 1, 0)  # stored B, G, R
    assert ScanlineLayout(1, 1, ("X", "Y", "Z")).viewable
    odd = ScanlineLayout(2, 2, ("G", "R", "B"))  # stored B, G, R: (2, 0, 1) is no single stride
    assert odd.file_order == (2, 0, 1) and not odd.viewable
    odd.create(tmp_path / "odd.exr")
    data = np.arange(12, dtype=np.float32).reshape(3, 2, 2)
    odd.write_rows(tmp_path / "odd.exr", 0, data)
    np.testing.assert_array_equal(read_exr(tmp_path / "odd.exr", channels=("G", "R", "B")).data, data)
    with pytest.raises(ShapeError, match="strided view"):
        odd.view(tmp_path / "odd.exr")


def test_bad_shapes_and_names(tmp_path):
    layout = ScanlineLayout(4, 3, ("R", "G", "B"))
    layout.create(tmp_path / "m.exr")
    with pytest.raises(ShapeError, match=r"expected \(3, h, 3\) within 4 rows"):
        layout.write_rows(tmp_path / "m.exr", 2, np.zeros((3, 3, 3), np.float32))  # rows 2..5 of 4
    with pytest.raises(ShapeError, match="expected"):
        layout.write_rows(tmp_path / "m.exr", 0, np.zeros((2, 1, 3), np.float32))
    with pytest.raises(ShapeError, match="unique"):
        ScanlineLayout(1, 1, ("R", "R"))
    with pytest.raises(ShapeError, match="non-empty image"):
        ScanlineLayout(0, 3, ("Y",))
