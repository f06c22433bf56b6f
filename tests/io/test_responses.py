"""io.responses: the capture-wide tally of merged groups (invalid pixels, largest valid value) and the reader's
bad-pixel masks."""
from __future__ import annotations

import numpy as np
import pytest

from roughtorch.io.common import Image
from roughtorch.io.responses import _no_bad_pixels, _Reader, _Tally


@pytest.mark.parametrize("with_mask", [False, True])
@pytest.mark.parametrize("sign", [1.0, -1.0])  # dark-subtracted groups can be negative at valid pixels
def test_peak_is_the_largest_valid_object_value(with_mask, sign):
    rng = np.random.default_rng(2)
    x = (sign * rng.random((3, 40, 50))).astype(np.float32)
    bad = rng.random((40, 50)) < 0.2
    x[:, bad] = 0  # what the loader's merged groups hold at invalid pixels
    mask = rng.random((40, 50)) < 0.7 if with_mask else None
    if with_mask:
        x[:, ~mask & ~bad] = 5.0  # larger than any object value: must not count
    t = _Tally((40, 50), mask)
    t.add(x, bad)
    sel = ~bad if mask is None else ~bad & mask
    assert t.peak == float(x[:, sel].max()) and t.invalid.sum() == bad.sum()
    none = _Tally((40, 50), mask)
    none.add(np.zeros_like(x), np.ones_like(bad))  # no valid pixel
    assert none.peak == -np.inf


def _reference_bad(im: Image) -> tuple[np.ndarray, dict]:
    """The bad pixels and counts from the full per-pixel masks (what the reader computed for every image
    before the clean-image shortcut)."""
    finite = np.isfinite(im.data).all(axis=0)
    with np.errstate(invalid="ignore"):
        neg = (im.data.min(axis=0) < 0) & finite
    counts = {"non-finite (NaN/Inf) input": int((~finite).sum()), "negative input": int(neg.sum()),
              "outside the EXR data window": int((~im.valid & finite).sum())}
    return ~finite | ~im.valid | neg, counts


@pytest.mark.parametrize("defect", ["none", "nan", "+inf", "-inf", "negative", "outside", "-0.0"])
@pytest.mark.parametrize("channels", [1, 3])
def test_bad_pixels_of_clean_and_defective_images(defect, channels):
    """A clean image takes two reductions and the shared all-False mask; any defect the full masks, with the
    same pixels and counts as computing the masks for every image."""
    rng = np.random.default_rng(5)
    data = rng.random((channels, 6, 7)).astype(np.float32)
    valid = np.ones((6, 7), bool)
    value = {"nan": np.nan, "+inf": np.inf, "-inf": -np.inf, "negative": -1e-30, "-0.0": -0.0}.get(defect)
    if value is not None:
        data[channels - 1, 2, 3] = value
    if defect == "outside":
        valid[4, :] = False
    im = Image(data, ("Y",) if channels == 1 else ("R", "G", "B"), "a.exr", 32, "float32", None, valid=valid)
    reader = _Reader.__new__(_Reader)
    reader.counts = {"non-finite (NaN/Inf) input": 0, "negative input": 0, "outside the EXR data window": 0}
    bad = reader.bad(im)
    ref, counts = _reference_bad(im)
    assert np.array_equal(bad, ref) and reader.counts == counts
    clean = defect in ("none", "-0.0")  # -0.0 >= 0: not negative
    assert (bad is _no_bad_pixels((6, 7))) == clean and (im.clean() is not None) == clean
    if clean:
        assert im.clean() == float(data.max()) and not bad.flags.writeable
        t = _Tally((6, 7), None)
        t.add(data, bad)  # the shared mask is read, never written
        assert not t.invalid.any() and t.peak == float(data.max())
