"""write_exr's lossless compressions, and fit --compression."""
from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

from roughtorch.errors import ChoiceError
from roughtorch.io.exr import (
    EXR_COMPRESSIONS,
    MAP_COMPRESSION,
    map_compression,
    read_exr,
    write_exr,
)

OFFERED = [c for c, constant in EXR_COMPRESSIONS.items() if hasattr(OpenEXR, constant)]


@pytest.mark.parametrize("compression", OFFERED)
def test_every_compression_round_trips_float32_bit_exactly(tmp_path, compression):
    rng = np.random.default_rng(3)
    data = rng.normal(size=(3, 37, 53)).astype(np.float32)  # odd sizes: partial line blocks and tiles
    data[0, :5] = 0.0  # a masked-out run
    data[1, 3, 4], data[2, 6, 7] = np.nan, np.inf  # stored as is
    write_exr(tmp_path / "m.exr", data, ("X", "Y", "Z"), compression=compression)
    back = read_exr(tmp_path / "m.exr").data
    assert back.tobytes() == data.tobytes()
    header = OpenEXR.File(str(tmp_path / "m.exr"), header_only=True).header()
    assert str(header["compression"]).upper().endswith(EXR_COMPRESSIONS[compression])


def test_the_binding_offers_the_compressions_every_reader_has():
    assert {"zip", "zips", "piz", "rle", "none"} <= set(OFFERED)


def test_an_unknown_compression_is_refused_before_writing(tmp_path):
    with pytest.raises(ChoiceError, match=r"EXR compression: expected one of 'zip', .* got 'lzw'"):
        write_exr(tmp_path / "m.exr", np.zeros((1, 2, 2), np.float32), ("Y",), compression="lzw")
    assert not list(tmp_path.iterdir())


def _pixels(f) -> np.ndarray:
    """Every channel of an EXR file as ``(C, H, W)``, whatever their names."""
    ch = OpenEXR.File(str(f), separate_channels=True).channels()
    return np.stack([ch[k].pixels for k in sorted(ch)])


def test_fit_compression_none_writes_the_same_maps(tmp_path, capsys):
    from roughtorch.cli import main
    from roughtorch.sim import example_capture

    cap = example_capture(tmp_path / "cap")
    assert main(["fit", str(cap.parent), "--out", str(tmp_path / "zip"), "--quiet", "--no-previews",
                 "--compression", "zip"]) == 0
    assert main(["fit", str(cap.parent), "--out", str(tmp_path / "raw"), "--quiet", "--no-previews",
                 "--compression", "none"]) == 0
    assert main(["fit", str(cap.parent), "--out", str(tmp_path / "default"), "--quiet", "--no-previews"]) == 0
    for name in ("zip", "raw", "default"):  # every map in the chosen compression; the default is per map
        for f in (tmp_path / name).glob("*.exr"):
            choice = map_compression(_pixels(f)) if name == "default" else {"raw": "none"}.get(name, name)
            want = EXR_COMPRESSIONS[choice]
            assert str(OpenEXR.File(str(f), header_only=True).header()["compression"]).upper().endswith(want), f
    assert MAP_COMPRESSION == "auto"
    files = sorted(p.name for p in (tmp_path / "zip").glob("*.exr"))
    assert files == sorted(p.name for p in (tmp_path / "raw").glob("*.exr")) and len(files) == 8
    for name in files:
        a = OpenEXR.File(str(tmp_path / "zip" / name), separate_channels=True).channels()
        b = OpenEXR.File(str(tmp_path / "raw" / name), separate_channels=True).channels()
        assert sorted(a) == sorted(b)
        for ch in a:
            np.testing.assert_array_equal(a[ch].pixels, b[ch].pixels)
    with pytest.raises(SystemExit) as e:  # argparse: the choices listed, exit status 2
        main(["fit", str(cap.parent), "--out", str(tmp_path / "bad"), "--compression", "lzw"])
    assert e.value.code == 2 and "invalid choice: 'lzw'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_auto_compression_codes_runs_of_zero_pixels_only(tmp_path):
    """``auto`` (the maps' default): ``rle`` for a map whose pixels repeat their neighbour over at least a quarter
    of it (0 outside the object, the mask's 0/1), ``none`` for a map of noisy values (float noise does not
    compress); all read back bit-exactly."""
    from roughtorch.io.outputs import write_outputs

    rng = np.random.default_rng(1)
    noisy = rng.random((3, 64, 48), dtype=np.float32)
    masked = noisy.copy()
    masked[:, :, 12:] = 0  # 75 % of the pixels outside the object
    mostly = noisy.copy()
    mostly[:, :, :8] = 0  # 17 %: not worth run-length coding
    mask = (rng.random((1, 64, 48)) < 0.9).astype(np.float32)  # 90 % valid: runs of 1
    maps = {"reflection": noisy, "tangent": masked, "specular_normal": mostly, "mask": mask}
    channels = {**{k: ("X", "Y", "Z") for k in maps}, "mask": ("Y",)}
    out = write_outputs(tmp_path / "maps", maps, channels, {}, with_previews=False)
    for stem, want in (("reflection", "none"), ("tangent", "rle"), ("specular_normal", "none"), ("mask", "rle")):
        f = out / f"{stem}.exr"
        assert str(OpenEXR.File(str(f), header_only=True).header()["compression"]).upper().endswith(
            EXR_COMPRESSIONS[want]), stem
        np.testing.assert_array_equal(read_exr(f).data, maps[stem])
    assert (out / "tangent.exr").stat().st_size < 0.5 * (out / "reflection.exr").stat().st_size
