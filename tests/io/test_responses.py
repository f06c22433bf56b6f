"""io.responses: the capture-wide tally of merged groups (invalid pixels, largest valid value)."""
from __future__ import annotations

import numpy as np
import pytest

from roughtorch.io.responses import _Tally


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
