"""Bad input through ``roughtorch fit``: one clear line on stderr naming file and field, exit 2, and no
output that looks complete (the output folder is not created; no temporary folder is left behind)."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from roughtorch.cli import main
from roughtorch.errors import RoughtorchError
from roughtorch.io import write_exr, write_png
from roughtorch.patterns import PAPER_ISOTROPIC_7, SH_9

from .capture_factory import (
    BARREL_BEYOND_ITS_RANGE,
    write_capture,
    write_invertible_centre_mask,
)


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tpl") / "cap"
    write_capture(root, SH_9, size=8)
    return root


@pytest.fixture
def cap(template, tmp_path) -> Path:
    dst = tmp_path / "cap"
    shutil.copytree(template, dst)
    return dst


def manifest(cap: Path) -> dict:
    return json.loads((cap / "capture.json").read_text())


def save(cap: Path, m: dict) -> None:
    (cap / "capture.json").write_text(json.dumps(m))


def run_fit(cap: Path, capsys, *extra) -> tuple[int, str]:
    out = cap.parent / "out"
    rc = main(["fit", str(cap), "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err
    return rc, err


def check_refused(cap: Path, capsys, *needles: str, extra=()) -> str:
    rc, err = run_fit(cap, capsys, *extra)
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("roughtorch fit: error: ")
    for n in needles:
        assert n in line, (n, line)
    out = cap.parent / "out"
    assert not out.exists() or not any(out.iterdir()) or (out / "keep.txt").exists()
    assert not [p for p in cap.parent.iterdir() if p.name.startswith(".out.")], "temporary output left behind"
    return line


def test_malformed_json(cap, capsys):
    (cap / "capture.json").write_text('{"format": "roughtorch.capture/1", "setup": ')
    check_refused(cap, capsys, "capture.json", "malformed JSON", "line 1")


def test_wrong_format(cap, capsys):
    m = manifest(cap)
    m["format"] = "roughtorch.capture/2"
    save(cap, m)
    check_refused(cap, capsys, "capture.json", "format", "roughtorch.capture/1")


def test_unknown_field_in_image_entry(cap, capsys):
    m = manifest(cap)
    m["images"][3]["expsure"] = 2
    save(cap, m)
    check_refused(cap, capsys, "capture.json", "images[3]", "expsure")


@pytest.mark.parametrize("exposure", [0, -2, 1e-320, 2e-39])
def test_exposure_without_a_float32_reciprocal_is_refused(cap, capsys, exposure):
    """Values are divided by the exposure in float32: zero, negative and exposures whose reciprocal is no
    float32 (below 3e-39; 1e-320 once made every value infinite and the capture "dark") are refused."""
    m = manifest(cap)
    m["images"][3]["exposure"] = exposure
    save(cap, m)
    check_refused(cap, capsys, "capture.json", "images[3].exposure", "at least 3e-39", f"got {json.dumps(exposure)}")


def test_lens_distortion_that_does_not_cover_the_object_is_refused(cap, capsys):
    """A barrel k1 = -0.3 with a wide field of view (f = 4 px on 8x8) peaks before the image's edge: those
    pixels have no undistorted ray and would be fitted with wrong view vectors.  Refused, naming
    camera.distortion, when object pixels are affected; fitted when the mask leaves them out."""
    m = manifest(cap)
    m["camera"] = BARREL_BEYOND_ITS_RANGE
    save(cap, m)
    check_refused(cap, capsys, "capture.json", "camera.distortion", "cannot be inverted", "object pixels")
    write_invertible_centre_mask(cap / "mask.png")
    rc, err = run_fit(cap, capsys)
    assert rc == 0, err


def test_bad_polarization_names_path(cap, capsys):
    m = manifest(cap)
    m["images"][3]["polarization"] = "diagonal"
    save(cap, m)
    check_refused(cap, capsys, "images[3].polarization", "cross")


def test_missing_image(cap, capsys):
    m = manifest(cap)
    (cap / m["images"][5]["file"]).unlink()
    check_refused(cap, capsys, "images[5].file", "not found")


def test_unreadable_image(cap, capsys):
    m = manifest(cap)
    p = cap / m["images"][2]["file"]
    p.write_bytes(b"this is not an EXR file at all")
    check_refused(cap, capsys, str(p), "images[2].file")


def test_truncated_exr(cap, capsys):
    m = manifest(cap)
    p = cap / m["images"][4]["file"]
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    check_refused(cap, capsys, str(p), "images[4].file")


def test_corrupt_png(tmp_path, capsys):
    write_capture(tmp_path / "cap", SH_9, size=8, fmt="png16", scale=0.9)
    cap = tmp_path / "cap"
    m = manifest(cap)
    p = cap / m["images"][1]["file"]
    data = bytearray(p.read_bytes())
    data[60] ^= 0xFF  # inside IDAT: CRC mismatch
    p.write_bytes(bytes(data))
    check_refused(cap, capsys, str(p), "images[1].file", "PNG")


def test_truncated_png(tmp_path, capsys):
    write_capture(tmp_path / "cap", SH_9, size=8, fmt="png16", scale=0.9)
    cap = tmp_path / "cap"
    m = manifest(cap)
    p = cap / m["images"][6]["file"]
    p.write_bytes(p.read_bytes()[:-20])
    check_refused(cap, capsys, str(p), "images[6].file", "truncated")


def test_corrupt_raw(cap, capsys, shared_data):
    m = manifest(cap)
    raw = (shared_data / "raw" / "RAW_KODAK_DC50.KDC").read_bytes()
    (cap / "img" / "bad.kdc").write_bytes(raw[: len(raw) // 3])
    m["images"][0]["file"] = "img/bad.kdc"
    save(cap, m)
    check_refused(cap, capsys, "bad.kdc", "images[0].file")


def test_non_mosaic_and_all_zero_raw(cap, capsys, tmp_path):
    """RAW files LibRaw opens but that hold no usable mosaic: exit 2, one line naming the file and field."""
    from .io.test_raw import _linear_dng, write_dng

    _linear_dng(cap / "img" / "scan.dng")
    m = manifest(cap)
    m["images"][1]["file"] = "img/scan.dng"
    save(cap, m)
    check_refused(cap, capsys, "scan.dng", "images[1].file", "not a colour-filter-array mosaic")
    write_dng(cap / "img" / "zero.dng", np.zeros((32, 32), np.uint16), black=(0,) * 4)
    m["images"][1]["file"] = "img/zero.dng"
    save(cap, m)
    check_refused(cap, capsys, "zero.dng", "images[1].file", "every site of the mosaic is 0")


def test_images_of_different_sizes(cap, capsys):
    m = manifest(cap)
    write_exr(cap / m["images"][7]["file"], np.full((3, 8, 9), 0.1, np.float32))
    check_refused(cap, capsys, "images[7].file", "9x8", "8x8")


def test_unknown_preset(cap, capsys):
    m = manifest(cap)
    m["images"][0]["pattern"] = "sh:3,1"
    save(cap, m)
    check_refused(cap, capsys, "images[0].pattern", "sh:3,1")


def test_pattern_set_cannot_determine_method(tmp_path, capsys):
    write_capture(tmp_path / "cap", PAPER_ISOTROPIC_7, size=8, anisotropic=False)
    line = check_refused(tmp_path / "cap", capsys, "capture.json", "images[].pattern", "full", extra=("--method", "full"))
    assert "M2_" in line  # the PatternSetError names what is missing


def test_missing_cross_half(cap, capsys):
    m = manifest(cap)
    m["images"] = [e for e in m["images"] if not (e["pattern"] == "sh:2,1" and e["polarization"] == "cross")]
    save(cap, m)
    check_refused(cap, capsys, "polarization", "sh:2,1", "no cross image")


def test_missing_parallel_half(cap, capsys):
    m = manifest(cap)
    m["images"] = [e for e in m["images"] if not (e["pattern"] == "sh:0,0" and e["polarization"] == "parallel")]
    save(cap, m)
    check_refused(cap, capsys, "polarization", "sh:0,0", "no parallel image")


def test_empty_mask(cap, capsys):
    write_png(cap / "mask.png", np.zeros((8, 8), np.uint8), bit_depth=8)
    check_refused(cap, capsys, "mask.png", "mask", "empty")


def test_all_dark_images(cap, capsys):
    m = manifest(cap)
    for e in m["images"]:
        write_exr(cap / e["file"], np.zeros((3, 8, 8), np.float32))
    check_refused(cap, capsys, "capture.json", "images", "dark")


def test_images_dark_but_for_invalid_pixels_say_so(cap, capsys):
    """The only bright pixels overflowed to infinity (a capture scaled past float32's range) or are NaN: the
    images are dark among the valid pixels, and the error says which pixels were masked, and why."""
    m = manifest(cap)
    for e in m["images"]:
        img = np.zeros((3, 8, 8), np.float32)
        img[:, 2:4, 2:5] = np.inf
        img[0, 6, 6] = np.nan
        write_exr(cap / e["file"], img)
    n = len(m["images"])
    line = check_refused(cap, capsys, "capture.json", "images", "dark (no positive value among the valid pixels",
                         f"masked: {n * 7} pixel(s) with non-finite (NaN/Inf) input)")  # 7 per image
    assert "negative" not in line


def test_a_dark_frame_without_finite_values_is_named(cap, capsys):
    """A dark frame of NaN masks every pixel of the images it is subtracted from: the error names the frame
    and its pixel count instead of calling the images dark without a reason."""
    write_exr(cap / "dark.exr", np.full((3, 8, 8), np.nan, np.float32))
    m = manifest(cap)
    m["dark"] = "dark.exr"
    save(cap, m)
    check_refused(cap, capsys, "capture.json", "images", "among the valid pixels",
                  "masked: 64 pixel(s) with a non-finite or missing value in the dark frame dark.exr")


def test_output_folder_with_other_files(cap, capsys):
    out = cap.parent / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    check_refused(cap, capsys, str(out), "--out", "--overwrite")
    assert sorted(os.listdir(out)) == ["keep.txt"]
    rc, _ = run_fit(cap, capsys, "--overwrite")
    assert rc == 0 and (out / "report.json").exists() and not (out / "keep.txt").exists()


def test_nan_inf_negative_pixels_are_masked(cap, capsys):
    """Not an error: bad pixels are masked with the INVALID_INPUT reason and counted in the report."""
    m = manifest(cap)
    from roughtorch.io import read_image

    p = cap / m["images"][0]["file"]
    im = read_image(p).data.copy()
    im[0, 3, 3] = np.nan
    im[1, 4, 4] = np.inf
    im[2, 5, 4] = -0.5
    write_exr(p, im)
    rc, err = run_fit(cap, capsys)
    assert rc == 0, err
    from roughtorch.estimator import REASON_TEXT, Reason

    report = json.loads((cap.parent / "out" / "report.json").read_text())
    assert report["masked_pixels_by_reason"][REASON_TEXT[Reason.INVALID_INPUT]] == 3
    mask = read_image(cap.parent / "out" / "mask.exr", channels=("Y",)).data[0]
    assert mask[3, 3] == mask[4, 4] == mask[5, 4] == 0
    for f in (cap.parent / "out").glob("*.exr"):
        assert np.isfinite(_read_any(f)).all(), f.name


def _read_any(path: Path) -> np.ndarray:
    from roughtorch.io import read_exr

    for ch in (("R", "G", "B"), ("X", "Y", "Z"), ("sigma_u", "sigma_v"), ("Y",)):
        try:
            return read_exr(path, channels=ch).data
        except RoughtorchError:
            continue
    raise AssertionError(f"cannot read {path}")


def test_cuda_unavailable_is_bad_input(cap, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here: --device cuda is valid input")
    check_refused(cap, capsys, "--device cuda", extra=("--device", "cuda"))


def test_output_folder_is_the_capture(cap, capsys):
    rc = main(["fit", str(cap), "--out", str(cap), "--quiet", "--overwrite"])
    assert rc == 2 and "--out" in capsys.readouterr().err
    assert (cap / "capture.json").exists()
    rc = main(["fit", str(cap), "--out", str(cap.parent), "--quiet", "--overwrite"])
    assert rc == 2 and (cap / "capture.json").exists()
