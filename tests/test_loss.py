"""Tests of roughtorch.loss: hand values per kind, masking, weights, NaN photos, gradcheck, module == function."""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.errors import RoughtorchError, ShapeError
from roughtorch.loss import (
    KINDS,
    ReconstructionLoss,
    psnr,
    reconstruction_loss,
    relative_error,
)


def _pair(dtype=torch.float64):
    x = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=dtype).reshape(1, 1, 2, 2)
    y = torch.tensor([1.5, 2.0, 2.0, 8.0], dtype=dtype).reshape(1, 1, 2, 2)
    return x, y


def test_hand_values(dtype):
    x, y = _pair(dtype)
    assert float(reconstruction_loss(x, y, kind="l1")) == pytest.approx((0.5 + 0 + 1 + 4) / 4, rel=1e-6)
    assert float(reconstruction_loss(x, y, kind="l2")) == pytest.approx((0.25 + 0 + 1 + 16) / 4, rel=1e-6)
    lg = sum(abs(math.log1p(a) - math.log1p(b)) for a, b in [(1, 1.5), (2, 2), (3, 2), (4, 8)]) / 4
    assert float(reconstruction_loss(x, y, kind="log")) == pytest.approx(lg, rel=1e-6)
    rel = sum((a - b) ** 2 / (b * b + 1e-4) for a, b in [(1, 1.5), (2, 2), (3, 2), (4, 8)]) / 4
    assert float(reconstruction_loss(x, y, kind="relative")) == pytest.approx(rel, rel=1e-6)


def test_mask_weights_and_nan_photo():
    x, y = _pair()
    m = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 1, 2, 2)
    assert float(reconstruction_loss(x, y, m, "l1")) == pytest.approx((0.5 + 4) / 2)
    y2 = y.clone()
    y2[0, 0, 1, 1] = float("nan")
    val = reconstruction_loss(x, y2, None, "l2")
    assert float(val) == pytest.approx((0.25 + 0 + 1) / 3)
    assert float(reconstruction_loss(x, y, torch.zeros_like(m))) == 0.0
    x3 = torch.cat([x, 2 * x], 1)
    y3 = torch.cat([y, 2 * x], 1)
    # the second channel is perfect; with weights (1, 3) the mean is diluted by the weight sum
    v = reconstruction_loss(x3, y3, None, "l1", channel_weights=[1.0, 3.0])
    assert float(v) == pytest.approx((0.5 + 0 + 1 + 4) / 16)
    none = reconstruction_loss(x3, y3, None, "l1", channel_weights=[1.0, 3.0], reduction="none")
    assert none.shape == x3.shape and float(none.sum()) == pytest.approx(5.5)


def test_module_equals_function():
    x, y = _pair(torch.float32)
    for k in KINDS:
        mod = ReconstructionLoss(k, channel_weights=[2.0])
        torch.testing.assert_close(mod(x, y), reconstruction_loss(x, y, None, k, [2.0]))


def test_gradcheck_all_kinds():
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(2, 3, 3, 3, generator=g, dtype=torch.float64) + 0.1).requires_grad_(True)
    y = torch.rand(2, 3, 3, 3, generator=g, dtype=torch.float64) + 0.1
    m = (torch.rand(2, 1, 3, 3, generator=g, dtype=torch.float64) > 0.3).to(torch.float64)
    for k in KINDS:
        assert torch.autograd.gradcheck(lambda a: reconstruction_loss(a, y, m, k, [1.0, 2.0, 0.5]), (x,))


def test_training_loop_decreases():
    y = torch.full((1, 3, 4, 4), 0.7)
    p = torch.zeros(1, 3, 4, 4, requires_grad=True)
    opt = torch.optim.Adam([p], lr=0.1)
    crit = ReconstructionLoss("l2")
    first = None
    for _ in range(30):
        opt.zero_grad()
        loss = crit(torch.sigmoid(p), y)
        first = float(loss.detach()) if first is None else first
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.1 * first


def test_metrics():
    x, y = _pair()
    assert float(relative_error(y, y)) == 0.0
    r = relative_error(x, y)
    assert float(r) == pytest.approx(math.sqrt((0.25 + 1 + 16) / (2.25 + 4 + 4 + 64)))
    p = psnr(x, y, peak=8.0)
    assert float(p) == pytest.approx(10 * math.log10(64 / ((0.25 + 1 + 16) / 4)))


def test_errors():
    x, y = _pair()
    with pytest.raises(RoughtorchError):
        reconstruction_loss(x, y, kind="huber")
    with pytest.raises(ShapeError):
        reconstruction_loss(x, y[:, :, :1])
    with pytest.raises(ShapeError):
        reconstruction_loss(x, y, torch.ones(1, 2, 2, 2))
    with pytest.raises(ShapeError):
        reconstruction_loss(x, y, channel_weights=[1.0, 2.0])
    with pytest.raises(RoughtorchError):
        ReconstructionLoss("nope")
