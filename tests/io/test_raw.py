"""Tests of roughtorch.io.raw: a real camera RAW, DNGs written here with tifffile, demosaic, white balance.

Linearisation is checked bit-exactly at CFA sites (bilinear keeps samples; both sides are the same float64
expression cast to float32).  Interpolated values of a linear ramp are exact in real arithmetic; in float32
they are checked to 1e-6 relative (a few ulps from the 3x3 normalised convolution), in float64 to 1e-12.
"""
from __future__ import annotations

import numpy as np
import pytest
import rawpy
import tifffile
import torch

from roughtorch.errors import ChoiceError, ImageReadError, ShapeError
from roughtorch.io import (
    Demosaic,
    WhiteBalance,
    demosaic,
    demosaic_saturation,
    linearize,
    read_image,
    read_raw,
    read_raw_image,
    white_balance,
    white_balance_gains,
)
from roughtorch.io.raw import cfa_from_string

LAYOUTS = ["RGGB", "BGGR", "GRBG", "GBRG"]
_LETTER = {"R": 0, "G": 1, "B": 2}


def _rat(values, den=10000):
    out = []
    for v in values:
        out += [int(round(v * den)), den]
    return out


def write_dng(path, mosaic: np.ndarray, layout: str = "GRBG", black=(64, 64, 64, 64), white=4095,
              neutral=(0.5, 1.0, 0.6), extra=()) -> None:
    """Minimal uncompressed CFA DNG (the tags LibRaw needs); ``black`` per site of the 2x2 block, row-major;
    ``extra``: more tags as tifffile ``extratags`` tuples."""
    cfa = tuple(_LETTER[c] for c in layout)
    identity = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    tags = [
        (271, 2, 0, "roughtorch", True),                # Make
        (33421, 3, 2, (2, 2), True),                    # CFARepeatPatternDim
        (33422, 1, 4, cfa, True),                       # CFAPattern
        (50706, 1, 4, (1, 4, 0, 0), True),              # DNGVersion
        (50707, 1, 4, (1, 1, 0, 0), True),              # DNGBackwardVersion
        (50708, 2, 0, "roughtorch test camera", True),  # UniqueCameraModel
        (50710, 1, 3, (0, 1, 2), True),                 # CFAPlaneColor
        (50711, 3, 1, 1, True),                         # CFALayout: rectangular
        (50713, 3, 2, (2, 2), True),                    # BlackLevelRepeatDim
        (50714, 3, 4, tuple(int(b) for b in black), True),  # BlackLevel
        (50717, 3, 1, int(white), True),                # WhiteLevel
        (50721, 10, 9, _rat(identity), True),           # ColorMatrix1
        (50778, 3, 1, 21, True),                        # CalibrationIlluminant1: D65
        (50728, 5, 3, _rat(neutral), True),             # AsShotNeutral
    ] + list(extra)
    tifffile.imwrite(path, mosaic.astype(np.uint16), photometric=32803, compression=None, subfiletype=0,
                     extratags=tags)


# ------------------------------------------------------------------------------------ real camera RAW
@pytest.fixture
def kdc(shared_data):
    return shared_data / "raw" / "RAW_KODAK_DC50.KDC"


def test_kdc_metadata(kdc):
    raw = read_raw(kdc)
    assert raw.mosaic.shape == (512, 768) and raw.mosaic.dtype == np.float32
    assert raw.white_level == 16383 and raw.color_desc == "RGBG"
    assert raw.raw_pattern.tolist() == [[1, 0], [2, 3]]
    assert raw.cfa.tolist() == [[1, 0], [2, 1]]  # RGBG indices 1 and 3 are both green
    assert raw.black_level.shape == (2, 2)
    with rawpy.imread(str(kdc)) as r:
        ref = r.raw_image_visible.copy()
    assert np.array_equal(raw.mosaic, ref.astype(np.float32))
    assert np.array_equal(raw.saturation, ref >= 16383) and raw.saturation.any()


def test_kdc_read_image_linear_at_cfa_sites(kdc):
    raw = read_raw(kdc)
    lin = linearize(raw)
    black = np.tile(raw.black_level, (256, 384))
    assert np.array_equal(lin, ((raw.mosaic.astype(np.float64) - black) / (16383.0 - black)).astype(np.float32))
    im = read_image(kdc)
    assert im.shape == (3, 512, 768) and im.channels == ("R", "G", "B") and im.dtype_on_disk == "raw"
    for i in range(2):
        for j in range(2):
            c = raw.cfa[i, j]
            assert np.array_equal(im.data[c, i::2, j::2], lin[i::2, j::2])
    assert np.array_equal(im.saturation, demosaic_saturation(raw.saturation, raw.cfa))
    assert im.saturation[raw.saturation].all()  # every saturated site is flagged on the output grid
    g = read_image(kdc, channels=("G",))
    assert g.channels == ("G",) and np.array_equal(g.data[0], im.data[1])


# ------------------------------------------------------------------------------------------ DNG files
@pytest.mark.parametrize("layout", LAYOUTS)
def test_dng_roundtrip_exact(tmp_path, layout):
    rng = np.random.default_rng(7)
    mosaic = rng.integers(0, 4096, (32, 48)).astype(np.uint16)
    black = (60, 61, 62, 63)
    write_dng(tmp_path / "m.dng", mosaic, layout, black=black)
    with rawpy.imread(str(tmp_path / "m.dng")) as r:
        assert np.array_equal(r.raw_image_visible, mosaic)  # rawpy reads back exactly what we wrote
    raw = read_raw(tmp_path / "m.dng")
    assert np.array_equal(raw.cfa, cfa_from_string(layout))
    assert raw.black_level.tolist() == [[60, 61], [62, 63]]
    assert raw.white_level == 4095
    np.testing.assert_allclose(raw.camera_white_balance, [2.0, 1.0, 1 / 0.6], rtol=1e-6)  # 1 / AsShotNeutral
    lin = linearize(raw)
    black_map = np.tile(np.array(black, float).reshape(2, 2), (16, 24))
    assert np.array_equal(lin, ((mosaic - black_map) / (4095.0 - black_map)).astype(np.float32))


def test_dng_read_image_recovers_linear_ramp(tmp_path):
    h, w = 40, 56
    i, j = np.mgrid[0:h, 0:w]
    ramp = 3 * i + 5 * j + 10  # code values above black, all channels on the same ramp
    write_dng(tmp_path / "ramp.dng", ramp + 64, "RGGB", black=(64,) * 4, white=1023)
    im = read_image(tmp_path / "ramp.dng")
    expect = ramp / (1023.0 - 64.0)
    for c in range(3):
        np.testing.assert_allclose(im.data[c, 1:-1, 1:-1], expect[1:-1, 1:-1], rtol=1e-6, atol=0)
    assert not im.saturation.any()


def test_dng_saturation_propagates(tmp_path):
    mosaic = np.full((24, 24), 500, np.uint16)
    mosaic[10, 10] = 1023  # one saturated site
    write_dng(tmp_path / "s.dng", mosaic, "RGGB", white=1023)
    im = read_image(tmp_path / "s.dng")
    expect = np.zeros((24, 24), bool)
    expect[9:12, 9:12] = True  # the 3x3 neighbourhood that interpolates from it
    assert np.array_equal(im.saturation, expect)
    assert read_raw(tmp_path / "s.dng").saturation.sum() == 1


def test_raw_bad_input(tmp_path):
    mosaic = np.full((32, 32), 100, np.uint16)
    write_dng(tmp_path / "ok.dng", mosaic)
    data = (tmp_path / "ok.dng").read_bytes()
    for frac in (0.1, 0.5, 0.95):
        p = tmp_path / f"cut{frac}.dng"
        p.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(ImageReadError, match="cannot decode camera RAW") as e:
            read_image(p)
        assert str(p) in str(e.value) and "\n" not in str(e.value)
    p = tmp_path / "junk.nef"
    p.write_bytes(b"not a raw file" * 50)
    with pytest.raises(ImageReadError, match=r"junk\.nef: cannot decode camera RAW"):
        read_raw(p)
    with pytest.raises(ImageReadError, match="not found"):
        read_raw(tmp_path / "missing.dng")


def test_truncated_kdc(tmp_path, kdc, capfd):
    data = kdc.read_bytes()
    p = tmp_path / "cut.kdc"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="Unexpected end of file"):
        read_image(p)
    assert capfd.readouterr().err == ""


# ------------------------------------------------------------------------------------------- demosaic
def _mosaic_of(rgb: torch.Tensor, layout: str) -> torch.Tensor:
    """Sample an RGB (B, 3, H, W) image through the CFA -> (B, 1, H, W)."""
    cfa = cfa_from_string(layout)
    h, w = rgb.shape[-2:]
    idx = torch.as_tensor(np.tile(cfa, ((h + 1) // 2, (w + 1) // 2))[:h, :w])
    return rgb.gather(1, idx.expand(rgb.shape[0], 1, h, w).to(rgb.device))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_constant_colour_exact(layout, device, dtype):
    colour = torch.tensor([0.25, 0.5, 0.125], device=device, dtype=dtype)
    rgb = colour[None, :, None, None].expand(2, 3, 7, 9)
    out = demosaic(_mosaic_of(rgb, layout), layout)
    assert out.shape == (2, 3, 7, 9) and out.dtype == dtype and out.device == device
    assert torch.equal(out, rgb)  # exact everywhere, borders included (dyadic values)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_bilinear_linear_ramp_interior(layout, device, dtype):
    h, w = 10, 12
    i = torch.arange(h, device=device, dtype=dtype)[:, None]
    j = torch.arange(w, device=device, dtype=dtype)[None, :]
    rgb = torch.stack([0.1 + 0.03 * i + 0.02 * j, 0.2 - 0.01 * i + 0.04 * j, 0.05 * i - 0.03 * j + 1.0])[None]
    out = demosaic(_mosaic_of(rgb, layout), layout, "bilinear")
    tols = {torch.float32: 1e-6, torch.float64: 1e-12}[dtype]
    torch.testing.assert_close(out[..., 1:-1, 1:-1], rgb[..., 1:-1, 1:-1], rtol=tols, atol=tols)
    mosaic = _mosaic_of(rgb, layout)
    m = torch.as_tensor(np.tile(cfa_from_string(layout), (h // 2, w // 2)), device=device)
    for c in range(3):
        assert torch.equal(out[0, c][m == c], mosaic[0, 0][m == c])  # samples kept bit-exactly


def test_bin2x2(device, dtype):
    x = torch.arange(2 * 1 * 6 * 8, device=device, dtype=dtype).reshape(2, 1, 6, 8)
    out = demosaic(x, "GRBG", "bin2x2")
    assert out.shape == (2, 3, 3, 4)
    blk = x[0, 0, 0:2, 0:2]  # G R / B G
    torch.testing.assert_close(out[0, :, 0, 0], torch.stack([blk[0, 1], (blk[0, 0] + blk[1, 1]) / 2, blk[1, 0]]))
    odd = demosaic(torch.ones(1, 1, 7, 9, device=device, dtype=dtype), "RGGB", "bin2x2")
    assert odd.shape == (1, 3, 3, 4) and torch.equal(odd, torch.ones_like(odd))


@pytest.mark.parametrize("method", ["bilinear", "bin2x2"])
def test_module_equals_function(method):
    x = torch.rand(2, 1, 8, 10)
    mod = Demosaic([[1, 0], [2, 1]], method)
    assert torch.equal(mod(x), demosaic(x, np.array([[1, 0], [2, 1]]), method))
    assert "method" in repr(mod)


def test_demosaic_gradcheck():
    x = torch.rand(1, 1, 5, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: demosaic(t, "RGGB"), (x,))
    assert torch.autograd.gradcheck(lambda t: demosaic(t, "BGGR", "bin2x2"), (x,))


def test_demosaic_errors():
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(ChoiceError, match="cfa"):  # an option string: a choice, not a shape
        demosaic(x, "RGBW")
    with pytest.raises(ShapeError, match="cfa"):
        demosaic(x, [[0, 0], [0, 1]])
    with pytest.raises(ChoiceError, match="method"):
        demosaic(x, "RGGB", "ahd")
    with pytest.raises(ChoiceError, match="method"):
        Demosaic("RGGB", "vng")
    with pytest.raises(ShapeError, match=r"\(B, 1, H, W\)|shape"):
        demosaic(torch.rand(1, 3, 4, 4), "RGGB")
    with pytest.raises(ShapeError, match="floating"):
        demosaic(torch.ones(1, 1, 4, 4, dtype=torch.int32), "RGGB")
    with pytest.raises(ShapeError, match=">= 2"):
        demosaic(torch.rand(1, 1, 1, 4), "RGGB")


def test_demosaic_onnx_export(tmp_path):
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    mod = Demosaic("GRBG").eval()
    x = torch.rand(1, 1, 16, 20)
    path = tmp_path / "demosaic.onnx"
    torch.onnx.export(mod, (x,), str(path), dynamo=True, input_names=["mosaic"], output_names=["rgb"])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"mosaic": x.numpy()})[0]
    np.testing.assert_allclose(got, mod(x).numpy(), rtol=1e-6, atol=1e-7)


# -------------------------------------------------------------------------------------- white balance
def test_white_balance_modes(tmp_path):
    write_dng(tmp_path / "wb.dng", np.full((32, 32), 1000, np.uint16), neutral=(0.5, 1.0, 0.25))
    raw = read_raw(tmp_path / "wb.dng")
    assert np.array_equal(white_balance_gains(raw, "none"), np.ones(3))
    np.testing.assert_allclose(white_balance_gains(raw, "camera"), [2.0, 1.0, 4.0], rtol=1e-6)
    assert white_balance_gains(raw, "daylight").shape == (3,)
    assert np.array_equal(white_balance_gains(None, (1.5, 1.0, 2.0)), [1.5, 1.0, 2.0])
    with pytest.raises(ShapeError, match="positive"):
        white_balance_gains(None, (1.0, -1.0, 1.0))
    with pytest.raises(ChoiceError, match="expected"):
        white_balance_gains(raw, "auto")
    with pytest.raises(ShapeError, match="needs the RawMosaic"):
        white_balance_gains(None, "camera")
    im = read_image(tmp_path / "wb.dng")  # default: no white balance
    assert np.allclose(im.data, (1000 - 64) / (4095 - 64))


def test_white_balance_cancels_in_ratios(dtype):
    a = torch.rand(1, 3, 4, 5, dtype=dtype) + 0.1
    b = torch.rand(1, 3, 4, 5, dtype=dtype) + 0.1
    gains = (2.0, 1.0, 1.7)
    wa, wb = white_balance(a, gains), white_balance(b, gains)
    torch.testing.assert_close(wa / wb, a / b)  # moment ratios do not see white balance
    torch.testing.assert_close(wa[:, 0], 2.0 * a[:, 0])  # colour albedo does
    assert torch.equal(WhiteBalance(gains)(a), wa)


def test_corrupt_kdc_does_not_exhaust_memory(tmp_path, kdc):
    # Found by fuzzing: this one-byte change makes LibRaw try to allocate ~19 GiB while unpacking.
    data = bytearray(kdc.read_bytes())
    data[71238] = 189
    p = tmp_path / "bomb.kdc"
    p.write_bytes(bytes(data))
    import resource

    before = resource.getrlimit(resource.RLIMIT_AS)
    with pytest.raises(ImageReadError, match=r"bomb\.kdc: cannot decode camera RAW"):
        read_image(p)
    assert resource.getrlimit(resource.RLIMIT_AS) == before  # the temporary cap is lifted again


# ------------------------------------------------------------------ RAW edge cases (seen in real files)
def test_linearization_table_below_white_level_clips(tmp_path):
    """A DNG LinearizationTable that tops out below WhiteLevel (a Blackmagic DNG: 65472 < 65535): LibRaw
    applies the table while unpacking, so clipped highlights read the table's top; they must come out as
    exactly 1 and saturated."""
    top = 4000
    table = tuple(min(i, top) for i in range(4096))
    mosaic = np.full((32, 32), 1320, np.uint16)
    mosaic[4, 6] = 4095  # clipped highlight (an R site): the table maps it to 4000
    mosaic[20, 20] = 4001
    write_dng(tmp_path / "lin.dng", mosaic, "RGGB", black=(64,) * 4, white=4095,
              extra=[(50712, 3, len(table), table, True)])  # LinearizationTable
    with rawpy.imread(str(tmp_path / "lin.dng")) as r:
        assert r.white_level == 4095 and int(r.tone_curve.max()) == top  # what LibRaw reports
        assert r.raw_image_visible[4, 6] == top
    raw = read_raw(tmp_path / "lin.dng")
    assert raw.white_level == top and raw.file_white_level == 4095
    assert any("linearisation curve tops out at 4000" in w for w in raw.warnings)
    assert raw.saturation.sum() == 2 and raw.saturation[4, 6] and raw.saturation[20, 20]
    lin = linearize(raw)
    assert lin[4, 6] == 1.0 and lin[20, 20] == 1.0
    assert lin[0, 0] == np.float32((1320 - 64) / (top - 64.0))
    im = read_image(tmp_path / "lin.dng")
    assert im.saturation[3:6, 5:8].all() and im.saturation[19:22, 19:22].all()
    assert im.saturation.sum() == 18  # the two 3x3 neighbourhoods that interpolate from R sites


def test_no_linearization_table_keeps_white_level(tmp_path):
    write_dng(tmp_path / "plain.dng", np.full((32, 32), 4095, np.uint16), white=4095)
    raw = read_raw(tmp_path / "plain.dng")
    assert raw.white_level == 4095 and raw.saturation.all() and not raw.warnings


def test_default_crop_masks_the_border(tmp_path):
    """DNG ActiveArea (top 2, left 4) and DefaultCrop (origin (2, 6) in the active area, 20 x 18): the
    columns outside the crop hold code 0 (below black: negative if decoded); they must not be valid."""
    h, w = 30, 28  # the active area
    mosaic = np.zeros((32, 32), np.uint16)
    rng = np.random.default_rng(3)
    mosaic[2:, 4:] = 0
    x0, y0, cw, ch = 2, 6, 20, 18
    mosaic[2 + y0:2 + y0 + ch, 4 + x0:4 + x0 + cw] = rng.integers(200, 3000, (ch, cw))
    write_dng(tmp_path / "crop.dng", mosaic, "RGGB", black=(64,) * 4,
              extra=[(50829, 4, 4, (2, 4, 32, 32), True),   # ActiveArea top, left, bottom, right
                     (50719, 4, 2, (x0, y0), True),          # DefaultCropOrigin
                     (50720, 4, 2, (cw, ch), True)])         # DefaultCropSize
    raw = read_raw(tmp_path / "crop.dng")
    assert raw.mosaic.shape == (h, w)
    expect = np.zeros((h, w), bool)
    expect[y0:y0 + ch, x0:x0 + cw] = True
    assert np.array_equal(raw.valid, expect)
    assert any("default crop (2, 6, 20, 18)" in m for m in raw.warnings)
    im = read_image(tmp_path / "crop.dng")
    inner = np.zeros((h, w), bool)
    inner[y0 + 1:y0 + ch - 1, x0 + 1:x0 + cw - 1] = True  # bilinear uses the 3x3 neighbourhood
    assert np.array_equal(im.valid, inner)
    assert (im.data[:, ~inner] == 0).all() and (im.data[:, inner] > 0).all()
    lin = linearize(raw)
    for i in range(2):
        for j in range(2):
            c = raw.cfa[i, j]
            sl = (slice(i, None, 2), slice(j, None, 2))
            assert np.array_equal(im.data[c][sl][inner[sl]], lin[sl][inner[sl]])
    binned = read_raw_image(tmp_path / "crop.dng", method="bin2x2")
    assert np.array_equal(binned.valid, expect.reshape(h // 2, 2, w // 2, 2).all(axis=(1, 3)))


def test_crop_of_the_whole_image_is_no_crop(tmp_path):
    write_dng(tmp_path / "full.dng", np.full((32, 32), 500, np.uint16),
              extra=[(50719, 4, 2, (0, 0), True), (50720, 4, 2, (32, 32), True)])
    raw = read_raw(tmp_path / "full.dng")
    assert raw.valid.all() and not raw.warnings
    assert read_image(tmp_path / "full.dng").valid.all()


def _linear_dng(path):
    """A LinearRaw (demosaiced) DNG: rawpy reports RawType.Stack."""
    data = np.random.default_rng(0).integers(0, 4000, (32, 32, 3)).astype(np.uint16)
    tags = [(271, 2, 0, "roughtorch", True), (50706, 1, 4, (1, 4, 0, 0), True), (50707, 1, 4, (1, 1, 0, 0), True),
            (50708, 2, 0, "roughtorch test camera", True), (50717, 3, 1, 4095, True),
            (50721, 10, 9, _rat([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]), True), (50778, 3, 1, 21, True)]
    tifffile.imwrite(path, data, photometric=34892, compression=None, subfiletype=0, extratags=tags)


def test_non_mosaic_raw_says_so(tmp_path):
    _linear_dng(tmp_path / "linear.dng")
    with rawpy.imread(str(tmp_path / "linear.dng")) as r:
        assert r.raw_type == rawpy.RawType.Stack
    with pytest.raises(ImageReadError, match="not a colour-filter-array mosaic .rawpy raw type Stack") as e:
        read_image(tmp_path / "linear.dng")
    assert "not flat" not in str(e.value) and "\n" not in str(e.value)


def test_truncated_real_raw_refused_everywhere(tmp_path, kdc):
    """The real KDC cut at many lengths: never read as valid data."""
    data = kdc.read_bytes()
    for n in (64, 2000, 6000, 20000, len(data) // 2, len(data) - 1):
        p = tmp_path / f"cut{n}.kdc"
        p.write_bytes(data[:n])
        with pytest.raises(ImageReadError, match=f"cut{n}.kdc: (cannot decode|truncated)"):
            read_raw(p)


def test_all_zero_mosaic_refused(tmp_path):
    write_dng(tmp_path / "zero.dng", np.zeros((32, 32), np.uint16), black=(0,) * 4)
    with pytest.raises(ImageReadError, match="every site of the mosaic is 0"):
        read_raw(tmp_path / "zero.dng")


class _RawPyWith:
    """A real rawpy object with some attributes replaced (what LibRaw hands back for a corrupt file)."""

    def __init__(self, real, **override):
        self._real, self._override = real, override

    def __getattr__(self, name):
        return self._override[name] if name in self._override else getattr(self._real, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._real.close()


def test_mosaic_beyond_white_level_refused(tmp_path, monkeypatch):
    """Uninitialised memory from LibRaw (a truncated Blackmagic DNG read values up to 14x the white level):
    the real file's mosaic replaced by such garbage is refused."""
    write_dng(tmp_path / "g.dng", np.full((32, 32), 700, np.uint16), white=4095)
    garbage = np.random.default_rng(1).integers(0, 60000, (32, 32)).astype(np.uint16)
    real_imread = rawpy.imread
    monkeypatch.setattr(rawpy, "imread", lambda f: _RawPyWith(real_imread(f), raw_image_visible=garbage))
    with pytest.raises(ImageReadError, match=r"g\.dng: truncated or corrupt RAW: mosaic holds code \d+, beyond "
                                             r"the 4095 that white level 4095 allows"):
        read_raw(tmp_path / "g.dng")
    monkeypatch.setattr(rawpy, "imread", real_imread)
    assert read_raw(tmp_path / "g.dng").mosaic.max() == 700  # the file itself is fine


def test_saturation_demosaic_skipped_when_nothing_saturated(tmp_path, monkeypatch, kdc):
    import roughtorch.io.raw as raw_module

    calls = []
    real = raw_module.demosaic_saturation
    monkeypatch.setattr(raw_module, "demosaic_saturation", lambda *a, **k: calls.append(1) or real(*a, **k))
    write_dng(tmp_path / "dim.dng", np.full((32, 32), 700, np.uint16))
    im = read_image(tmp_path / "dim.dng")
    assert calls == [] and im.saturation.shape == (32, 32) and not im.saturation.any()
    im = read_image(kdc)  # the real file has saturated sites: the demosaic of the indicator runs
    assert calls == [1] and im.saturation.any()


def test_header_only_frame_refused_by_file_size(tmp_path, monkeypatch):
    """The case seen: a 13.6 KB DNG whose header declares a 2314 x 3474 frame, which LibRaw 'reads' into
    uninitialised memory.  Here a real 14 KB DNG whose header rawpy reports with that frame size."""
    write_dng(tmp_path / "h.dng", np.full((64, 96), 700, np.uint16))
    assert (tmp_path / "h.dng").stat().st_size < 14_000
    real_imread = rawpy.imread

    def imread(f):
        real = real_imread(f)
        sizes = real.sizes._replace(raw_height=3474, raw_width=2314, height=3474, width=2314)
        return _RawPyWith(real, sizes=sizes)

    monkeypatch.setattr(rawpy, "imread", imread)
    with pytest.raises(ImageReadError, match=r"h\.dng: images\[0\]\.file: truncated or header-only RAW: \d+ bytes "
                                             r"cannot hold a 2314x3474 frame \(0\.0\d+ bit/site") as e:
        read_image(tmp_path / "h.dng", field="images[0].file")
    assert "\n" not in str(e.value)
    monkeypatch.setattr(rawpy, "imread", real_imread)
    assert read_raw(tmp_path / "h.dng").mosaic.shape == (64, 96)  # the real header: small enough file is fine
