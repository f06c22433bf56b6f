"""write_exr's lossless compressions, and fit --compression."""
from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

from roughtorch.errors import ChoiceError
from roughtorch.io.exr import EXR_COMPRESSIONS, MAP_COMPRESSION, read_exr, write_exr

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


def test_fit_compression_none_writes_the_same_maps(tmp_path, capsys):
    from roughtorch.cli import main
    from roughtorch.sim import example_capture

    cap = example_capture(tmp_path / "cap")
    assert main(["fit", str(cap.parent), "--out", str(tmp_path / "zip"), "--quiet", "--no-previews",
                 "--compression", "zip"]) == 0
    assert main(["fit", str(cap.parent), "--out", str(tmp_path / "raw"), "--quiet", "--no-previews",
                 "--compression", "none"]) == 0
    assert main(["fit", str(cap.parent), "--out", str(tmp_path / "default"), "--quiet", "--no-previews"]) == 0
    for name in ("zip", "raw", "default"):  # every map in the chosen compression; the default is MAP_COMPRESSION
        want = EXR_COMPRESSIONS[{"raw": "none", "default": MAP_COMPRESSION}.get(name, name)]
        for f in (tmp_path / name).glob("*.exr"):
            assert str(OpenEXR.File(str(f), header_only=True).header()["compression"]).upper().endswith(want), f
    assert MAP_COMPRESSION == "rle"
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
