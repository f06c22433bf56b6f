"""Tests of roughtorch.io.images / roughtorch.io.exr: real EXR files, exact PNG/TIFF decode, bad input, fuzzing.

Every decode of integer data is checked bit-exactly against value / (2**bits - 1) computed in float64 and
cast to float32 (no tolerance: the decode is exact).  EXR half/float values must round-trip exactly.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np
import OpenEXR
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image as PILImage

from roughtorch.errors import ImageReadError, ShapeError
from roughtorch.io import (
    Image,
    read_image,
    write_exr,
    write_png,
    write_png16,
    write_tiff16,
)

EXR_FILES = ["AllHalfValues.exr", "BrightRingsNanInf.exr", "ColorCodedLevels.exr", "Garden.exr",
             "GrayRampsHorizontal.exr", "t08.exr"]


def _binding(path):
    f = OpenEXR.File(str(path), separate_channels=True)
    return f.header(), {k: v.pixels for k, v in f.channels().items()}


def _expected(u, bits):
    return (u.astype(np.float64) / ((1 << bits) - 1)).astype(np.float32)


# ------------------------------------------------------------------------------------------ real EXRs
@pytest.mark.parametrize("name", EXR_FILES)
def test_shared_exr_smoke(shared_data, name):
    im = read_image(shared_data / "exr" / name)
    assert isinstance(im, Image)
    c, h, w = im.data.shape
    assert im.data.dtype == np.float32 and c == len(im.channels)
    assert im.valid.shape == (h, w) and im.finite.shape == (h, w) and im.valid.dtype == bool
    assert im.saturation is None and im.dtype_on_disk == "float16" and im.bit_depth == 16
    assert np.array_equal(im.finite, np.isfinite(im.data).all(axis=0))


@pytest.mark.parametrize("name", ["AllHalfValues.exr", "BrightRingsNanInf.exr", "ColorCodedLevels.exr"])
def test_exr_values_as_stored(shared_data, name):
    path = shared_data / "exr" / name
    im = read_image(path)
    _, pix = _binding(path)
    assert im.channels == ("R", "G", "B")
    for i, ch in enumerate("RGB"):
        ref = pix[ch].astype(np.float32)
        same = (im.data[i] == ref) | (np.isnan(im.data[i]) & np.isnan(ref))
        assert same.all()


def test_all_half_values_nan_inf_marked(shared_data):
    im = read_image(shared_data / "exr" / "AllHalfValues.exr")
    bits = im.data.astype(np.float16).view(np.uint16)
    nonfinite_pattern = (bits & 0x7C00) == 0x7C00  # exponent all ones: Inf or NaN
    assert np.array_equal(~np.isfinite(im.data), nonfinite_pattern)
    assert np.array_equal(im.finite, ~nonfinite_pattern.any(axis=0))
    assert np.isnan(im.data).any() and np.isposinf(im.data).any() and np.isneginf(im.data).any()
    # every finite half value survives exactly (float16 -> float32 is exact)
    fin = im.data[np.isfinite(im.data)]
    assert np.array_equal(fin.astype(np.float16).astype(np.float32), fin)


def test_bright_rings_nan_inf(shared_data):
    im = read_image(shared_data / "exr" / "BrightRingsNanInf.exr")
    bad = ~im.finite
    assert 0 < bad.sum() < bad.size
    assert np.isnan(im.data).any() and np.isinf(im.data).any()
    assert np.isfinite(im.data[:, im.finite]).all()


def test_t08_data_window_in_display_window(shared_data):
    path = shared_data / "exr" / "t08.exr"
    im = read_image(path)
    _, pix = _binding(path)
    assert im.shape == (3, 401, 501)  # display window (0,0)-(500,400) inclusive
    expect_valid = np.zeros((401, 501), bool)
    expect_valid[40:340, 30:430] = True  # data window (30,40)-(429,339): x = columns, y = rows
    assert np.array_equal(im.valid, expect_valid)
    assert (im.data[:, ~im.valid] == 0).all()
    for i, ch in enumerate("RGB"):
        assert np.array_equal(im.data[i, 40:340, 30:430], pix[ch].astype(np.float32))
    assert any("data window" in w for w in im.warnings)


def test_tiled_mipmapped_level0(shared_data):
    path = shared_data / "exr" / "ColorCodedLevels.exr"
    header, _ = _binding(path)
    assert header["type"] == OpenEXR.tiledimage and "MIPMAP" in str(header["tiles"])
    im = read_image(path)
    assert im.shape == (3, 512, 512)  # full resolution, not a smaller level
    im_a = read_image(path, channels=("A",))
    assert im_a.channels == ("A",) and im_a.shape == (1, 512, 512)


def test_luminance_files(shared_data):
    garden = read_image(shared_data / "exr" / "Garden.exr")
    assert garden.channels == ("Y",) and garden.shape == (1, 493, 874)
    assert np.isfinite(garden.data).all() and garden.data.max() > 0
    ramp = read_image(shared_data / "exr" / "GrayRampsHorizontal.exr")
    assert ramp.channels == ("Y",) and ramp.shape == (1, 800, 800)
    assert ramp.data.max() > ramp.data.min()


def test_exr_channel_errors(shared_data, tmp_path):
    path = shared_data / "exr" / "Garden.exr"
    with pytest.raises(ImageReadError, match=r"Garden\.exr.*channel\(s\) R not in the file; it has Y"):
        read_image(path, channels=("R",))
    write_exr(tmp_path / "rough.exr", np.ones((2, 3, 4), np.float32), ("sigma_u", "sigma_v"))
    with pytest.raises(ImageReadError, match="expected channels R,G,B or Y"):
        read_image(tmp_path / "rough.exr")
    im = read_image(tmp_path / "rough.exr", channels=("sigma_v", "sigma_u"))
    assert im.channels == ("sigma_v", "sigma_u")


# ---------------------------------------------------------------------------------------- EXR writing
def test_write_exr_roundtrip_float_and_half(tmp_path):
    rng = np.random.default_rng(1)
    a = (rng.standard_normal((3, 7, 9)) * 100).astype(np.float32)
    a[0, 0, 0], a[1, 0, 0] = np.nan, np.inf
    write_exr(tmp_path / "f.exr", a)
    im = read_image(tmp_path / "f.exr")
    assert im.dtype_on_disk == "float32" and im.channels == ("R", "G", "B")
    assert np.array_equal(im.data, a, equal_nan=True)
    assert not im.finite[0, 0] and im.finite.sum() == 62
    write_exr(tmp_path / "h.exr", a, half=True)
    im = read_image(tmp_path / "h.exr")
    assert im.dtype_on_disk == "float16"
    assert np.array_equal(im.data, a.astype(np.float16).astype(np.float32), equal_nan=True)
    write_exr(tmp_path / "y.exr", a[0], ("Y",))
    assert np.array_equal(read_image(tmp_path / "y.exr").data[0], a[0], equal_nan=True)


def test_uint_exr_as_stored(tmp_path):
    u = np.arange(12, dtype=np.uint32).reshape(3, 4) * 1000
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Y": u}) as f:
        f.write(str(tmp_path / "u.exr"))
    im = read_image(tmp_path / "u.exr")
    assert im.dtype_on_disk == "uint32" and np.array_equal(im.data[0], u.astype(np.float32))


def test_data_window_beyond_display_window_cropped(tmp_path):
    y = np.arange(6 * 8, dtype=np.float32).reshape(6, 8)
    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage,
              "dataWindow": (np.array([-2, -1], np.int32), np.array([5, 4], np.int32)),
              "displayWindow": (np.array([0, 0], np.int32), np.array([3, 2], np.int32))}
    with OpenEXR.File(header, {"Y": y}) as f:
        f.write(str(tmp_path / "big.exr"))
    im = read_image(tmp_path / "big.exr")
    assert im.shape == (1, 3, 4) and im.valid.all()
    assert np.array_equal(im.data[0], y[1:4, 2:6])
    assert any("cropped" in w for w in im.warnings)


def test_write_exr_errors_leave_no_file(tmp_path, monkeypatch):
    with pytest.raises(ShapeError, match="channel names"):
        write_exr(tmp_path / "x.exr", np.zeros((3, 2, 2), np.float32), ("R", "G"))
    with pytest.raises(ShapeError, match="expected"):
        write_exr(tmp_path / "x.exr", np.zeros((2, 2, 2, 2), np.float32))
    with pytest.raises(ShapeError, match="unique"):
        write_exr(tmp_path / "x.exr", np.zeros((2, 2, 2), np.float32), ("R", "R"))

    def broken_write(self, name):
        with open(name, "wb") as fh:
            fh.write(b"\x76\x2f\x31\x01partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(OpenEXR.File, "write", broken_write)
    with pytest.raises(RuntimeError, match="disk full"):
        write_exr(tmp_path / "x.exr", np.zeros((3, 2, 2), np.float32))
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------- PNG
def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _png_filtered(rows: np.ndarray, bpp: int, ftypes, ctype: int, bits: int, w: int, h: int,
                  interlace: int = 0) -> bytes:
    """Independent PNG encoder with explicit per-row filters (straight from the PNG spec, section 9)."""
    out = bytearray()
    prev = [0] * rows.shape[1]
    for r in range(h):
        x = [int(v) for v in rows[r]]
        ft = ftypes[r % len(ftypes)]
        line = []
        for i, v in enumerate(x):
            a = x[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            pred = [0, a, b, (a + b) // 2, _paeth(a, b, c)][ft]
            line.append((v - pred) & 255)
        out += bytes([ft]) + bytes(line)
        prev = x

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, bits, ctype, 0, 0, interlace))
            + chunk(b"IDAT", zlib.compress(bytes(out))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("ctype,channels", [(0, 1), (2, 3), (4, 2), (6, 4)])
@pytest.mark.parametrize("bits", [8, 16])
def test_png_all_filters_exact(tmp_path, ctype, channels, bits):
    h, w = 11, 13
    rng = np.random.default_rng(ctype * 100 + bits)
    top = (1 << bits) - 1
    px = rng.integers(0, top + 1, (h, w, channels)).astype(np.uint16 if bits == 16 else np.uint8)
    px[0, 0] = top  # a saturated pixel
    raw = px.astype(">u2").view(np.uint8).reshape(h, -1) if bits == 16 else px.reshape(h, -1)
    bpp = channels * bits // 8
    path = tmp_path / "f.png"
    path.write_bytes(_png_filtered(raw, bpp, [0, 1, 2, 3, 4, 4, 3, 1, 2, 0, 4], ctype, bits, w, h))
    names = {0: ("Y",), 2: ("R", "G", "B"), 4: ("Y", "A"), 6: ("R", "G", "B", "A")}[ctype]
    im = read_image(path, channels=names)
    assert im.channels == names and im.bit_depth == bits
    assert np.array_equal(im.data, _expected(np.moveaxis(px, -1, 0), bits))
    assert np.array_equal(im.saturation, (px >= top).any(axis=-1))
    default = read_image(path)
    assert default.channels == (("R", "G", "B") if channels >= 3 else ("Y",))
    assert any("8-bit" in x for x in im.warnings) == (bits == 8)


@pytest.mark.parametrize("bits", [1, 2, 4])
def test_png_low_bit_grey(tmp_path, bits):
    h, w = 5, 11
    v = np.random.default_rng(bits).integers(0, 1 << bits, (h, w))
    per = 8 // bits
    stride = (w * bits + 7) // 8
    packed = np.zeros((h, stride), np.uint8)
    for j in range(w):
        packed[:, j // per] |= (v[:, j] << (bits * (per - 1 - j % per))).astype(np.uint8)
    path = tmp_path / "m.png"
    path.write_bytes(_png_filtered(packed, 1, [4, 1, 3], 0, bits, w, h))
    im = read_image(path)
    assert im.channels == ("Y",) and np.array_equal(im.data[0], _expected(v, bits))


def test_png16_rgb_keeps_16_bits_where_pillow_drops(tmp_path):
    rng = np.random.default_rng(2)
    u = rng.integers(0, 65536, (3, 20, 30)).astype(np.uint16)
    u[:, 0, 0] = 65535
    u[:, 0, 1] = 0
    write_png16(tmp_path / "rgb16.png", u)
    with PILImage.open(tmp_path / "rgb16.png") as pil:
        assert np.asarray(pil).dtype == np.uint8  # the reason for our own decoder
    im = read_image(tmp_path / "rgb16.png")
    assert im.channels == ("R", "G", "B") and im.bit_depth == 16 and im.dtype_on_disk == "uint16"
    assert np.array_equal(im.data, _expected(u, 16))
    assert im.saturation[0, 0] and im.saturation.sum() == ((u == 65535).any(axis=0)).sum()
    assert im.warnings == []
    write_png16(tmp_path / "g16.png", u[0])
    assert np.array_equal(read_image(tmp_path / "g16.png").data[0], _expected(u[0], 16))


@pytest.mark.parametrize("mode", ["L", "RGB", "RGBA", "P", "1"])
def test_png_matches_pillow_8bit(tmp_path, mode):
    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 256, (17, 23, 4)).astype(np.uint8)
    pil = PILImage.fromarray(rgba, "RGBA").convert(mode)
    pil.save(tmp_path / "p.png", optimize=False)  # Pillow chooses its own (adaptive) filters
    ref = np.asarray(pil.convert("RGB" if mode in ("RGB", "RGBA", "P") else "L"), dtype=np.float64)
    im = read_image(tmp_path / "p.png")
    ref = ref if ref.ndim == 3 else ref[..., None]
    assert im.bit_depth == (1 if mode == "1" else 8)
    # for mode "1", Pillow's L conversion gives 0/255 and our 1-bit decode value/1 gives 0/1: same formula
    assert np.array_equal(im.data, (np.moveaxis(ref, -1, 0) / 255.0).astype(np.float32))


def test_png8_written_and_warned(tmp_path):
    u = np.arange(256, dtype=np.uint8).reshape(16, 16)
    write_png(tmp_path / "e.png", u, bit_depth=8)
    im = read_image(tmp_path / "e.png")
    assert np.array_equal(im.data[0], _expected(u, 8)) and im.saturation.sum() == 1
    assert len(im.warnings) == 1 and "sRGB" in im.warnings[0]


def test_png_interlaced_refused(tmp_path):
    raw = np.zeros((4, 4), np.uint8)
    path = tmp_path / "i.png"
    path.write_bytes(_png_filtered(raw, 1, [0], 0, 8, 4, 4, interlace=1))
    with pytest.raises(ImageReadError, match=r"i\.png: unsupported PNG: interlaced"):
        read_image(path)


def test_png_writer_shape_errors(tmp_path):
    with pytest.raises(ShapeError, match="dtype uint16"):
        write_png16(tmp_path / "a.png", np.zeros((3, 4, 4), np.float32))
    with pytest.raises(ShapeError, match="C in 1..4"):
        write_png16(tmp_path / "a.png", np.zeros((5, 4, 4), np.uint16))
    assert not (tmp_path / "a.png").exists()


# ---------------------------------------------------------------------------------------------- TIFF
def test_tiff16_roundtrip_and_8bit_and_float(tmp_path):
    import tifffile

    rng = np.random.default_rng(4)
    u = rng.integers(0, 65536, (3, 9, 10)).astype(np.uint16)
    write_tiff16(tmp_path / "rgb.tif", u)
    im = read_image(tmp_path / "rgb.tif")
    assert im.channels == ("R", "G", "B") and np.array_equal(im.data, _expected(u, 16))
    write_tiff16(tmp_path / "g.tiff", u[1])
    im = read_image(tmp_path / "g.tiff")
    assert im.channels == ("Y",) and np.array_equal(im.data[0], _expected(u[1], 16))
    b = rng.integers(0, 256, (9, 10, 3)).astype(np.uint8)
    tifffile.imwrite(tmp_path / "b.tif", b, photometric="rgb", compression="zlib")
    im = read_image(tmp_path / "b.tif")
    assert np.array_equal(im.data, _expected(np.moveaxis(b, -1, 0), 8)) and im.warnings
    f = rng.standard_normal((9, 10)).astype(np.float32)
    tifffile.imwrite(tmp_path / "f.tif", f)
    im = read_image(tmp_path / "f.tif")
    assert im.saturation is None and np.array_equal(im.data[0], f)


# ------------------------------------------------------------------------------------------ bad input
def _assert_one_line(err: ImageReadError, path) -> None:
    msg = str(err)
    assert str(path) in msg and "\n" not in msg and err.file == str(path)


def _valid_png(tmp_path):
    p = tmp_path / "ok.png"
    write_png16(p, np.arange(3 * 6 * 5, dtype=np.uint16).reshape(3, 6, 5) * 700)
    return p.read_bytes()


def _valid_exr(tmp_path):
    p = tmp_path / "ok.exr"
    write_exr(p, np.random.default_rng(0).random((3, 24, 20)).astype(np.float32))
    return p.read_bytes()


def test_missing_empty_directory_unsupported(tmp_path):
    for name in ("nope.exr", "nope.png"):
        with pytest.raises(ImageReadError, match="not found") as e:
            read_image(tmp_path / name)
        _assert_one_line(e.value, tmp_path / name)
    for ext in (".exr", ".png", ".tif", ".dng"):
        p = tmp_path / f"empty{ext}"
        p.write_bytes(b"")
        with pytest.raises(ImageReadError, match="empty") as e:
            read_image(p)
        _assert_one_line(e.value, p)
    (tmp_path / "dir.exr").mkdir()
    with pytest.raises(ImageReadError, match="directory"):
        read_image(tmp_path / "dir.exr")
    p = tmp_path / "a.jpg"
    p.write_bytes(b"\xff\xd8\xff")
    with pytest.raises(ImageReadError, match="unsupported image extension '.jpg'") as e:
        read_image(p)
    _assert_one_line(e.value, p)


def test_field_in_message(tmp_path):
    with pytest.raises(ImageReadError, match=r"x\.exr: images\[3\]\.file: image file not found") as e:
        read_image(tmp_path / "x.exr", field="images[3].file")
    assert e.value.field == "images[3].file"


def test_truncated_exr_and_png(tmp_path, capfd):
    exr = _valid_exr(tmp_path)
    p = tmp_path / "cut.exr"
    p.write_bytes(exr[: len(exr) // 2])
    with pytest.raises(ImageReadError, match="corrupt or truncated OpenEXR") as e:
        read_image(p)
    _assert_one_line(e.value, p)
    assert capfd.readouterr().err == ""  # the library's own diagnostics do not leak to stderr
    png = _valid_png(tmp_path)
    p = tmp_path / "cut.png"
    p.write_bytes(png[: len(png) // 2])
    with pytest.raises(ImageReadError, match="truncated PNG") as e:
        read_image(p)
    _assert_one_line(e.value, p)


def test_damaged_tiff_quiet(tmp_path, capfd):
    write_tiff16(tmp_path / "ok.tif", np.arange(3 * 20 * 30, dtype=np.uint16).reshape(3, 20, 30))
    data = bytearray((tmp_path / "ok.tif").read_bytes())
    p = tmp_path / "bad.tif"
    for cut in (len(data) // 2, 40):
        p.write_bytes(bytes(data[:cut]))
        try:
            im = read_image(p)
        except ImageReadError as e:
            _assert_one_line(e, p)
        else:
            assert any("tifffile" in w for w in im.warnings)
    assert capfd.readouterr().err == ""  # tifffile's log lines are recorded, not printed


@pytest.mark.parametrize("ext", [".exr", ".png", ".tif", ".tiff", ".dng", ".kdc"])
def test_random_bytes(tmp_path, ext):
    p = tmp_path / f"junk{ext}"
    p.write_bytes(np.random.default_rng(5).integers(0, 256, 4096).astype(np.uint8).tobytes())
    with pytest.raises(ImageReadError) as e:
        read_image(p)
    _assert_one_line(e.value, p)


def test_wrong_signature(tmp_path):
    png = _valid_png(tmp_path)
    p = tmp_path / "png_named.exr"
    p.write_bytes(png)
    with pytest.raises(ImageReadError, match="not an OpenEXR file"):
        read_image(p)
    p = tmp_path / "png_named.tif"
    p.write_bytes(png)
    with pytest.raises(ImageReadError, match="not a TIFF file"):
        read_image(p)


FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(data=st.binary(min_size=0, max_size=600), ext=st.sampled_from([".exr", ".png", ".tif", ".dng"]),
       magic=st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\x76\x2f\x31\x01", b"II*\x00"]))
def test_fuzz_random_bytes(tmp_path, data, ext, magic):
    p = tmp_path / f"f{ext}"
    p.write_bytes(magic + data)
    try:
        read_image(p)
    except ImageReadError as e:
        _assert_one_line(e, p)


@pytest.fixture
def valid_files(tmp_path):
    write_tiff16(tmp_path / "ok.tif", np.arange(3 * 6 * 5, dtype=np.uint16).reshape(3, 6, 5) * 700)
    return {".png": _valid_png(tmp_path), ".exr": _valid_exr(tmp_path), ".tif": (tmp_path / "ok.tif").read_bytes()}


@FUZZ
@given(ext=st.sampled_from([".png", ".exr", ".tif"]),
       edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=8),
       cut=st.one_of(st.none(), st.floats(0, 1)))
def test_fuzz_mutations(tmp_path, valid_files, ext, edits, cut):
    b = bytearray(valid_files[ext])
    for pos, val in edits:
        b[int(pos * len(b))] = val
    if cut is not None:
        b = b[: int(cut * len(b))]
    p = tmp_path / f"m{ext}"
    p.write_bytes(bytes(b))
    try:
        im = read_image(p)
    except ImageReadError as e:
        _assert_one_line(e, p)
    else:
        assert im.data.dtype == np.float32 and im.data.ndim == 3


def test_vector_maps_read_as_xyz_by_default(tmp_path):
    # roughtorch's own normal/tangent maps (channels X, Y, Z) must not be read as luminance Y alone
    from roughtorch.io import read_image, write_exr

    data = np.stack([np.full((3, 4), v, np.float32) for v in (0.1, 0.2, 0.97)])
    write_exr(tmp_path / "n.exr", data, channels=("X", "Y", "Z"))
    img = read_image(tmp_path / "n.exr")
    assert img.channels == ("X", "Y", "Z")
    np.testing.assert_array_equal(img.data, data)
