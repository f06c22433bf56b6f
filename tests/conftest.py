"""Shared fixtures: devices and dtypes (kornia ``conftest.py`` style) and per-dtype tolerances.

CPU by default; CUDA is added when available, or forced off with ``ROUGHTORCH_TEST_DEVICES=cpu``.
Tolerances per dtype: float64 checks exact identities (algebra only, ~1e-10); float32 is the working
precision (relative ~1e-5 for linear algebra on O(1) values).
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SHARED_DATA = SHARED / "data"


def _devices() -> list[str]:
    env = os.environ.get("ROUGHTORCH_TEST_DEVICES")
    if env:
        return [d.strip() for d in env.split(",") if d.strip()]
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


@pytest.fixture(params=_devices())
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


TOLERANCES = {
    torch.float64: {"rtol": 1e-9, "atol": 1e-10},
    torch.float32: {"rtol": 1e-4, "atol": 1e-5},
}


def tol(dtype: torch.dtype) -> dict:
    """``assert_close`` tolerances for exact identities evaluated at ``dtype``."""
    return TOLERANCES[dtype]


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"shared test data not found at {SHARED_DATA} (CI lays shared/ beside the checkout)")
    return SHARED_DATA


@pytest.fixture
def no_compiler(monkeypatch):
    """``torch.compile`` whose compiled function fails when it runs, as on a machine without a C++ toolchain."""

    def broken(fn, **kw):
        def run(*a, **k):
            raise RuntimeError("no compiler")
        return run

    monkeypatch.setattr(torch, "compile", broken)
