"""Response variances in the exported graph (:mod:`roughtorch.uncertainty.graph`) against the numpy
formulas of ``roughtorch fit`` (:func:`merged_variance`, :func:`pair_variances`, :func:`series_variances`).

Tolerance 1e-6 relative: the same float32 operations in torch instead of numpy (the whole-capture comparison
through onnxruntime is in ``tests/test_export_pipeline.py``).
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from roughtorch.uncertainty import merged_variance, pair_variances, series_variances
from roughtorch.uncertainty.graph import ResponseVariancesGraph

NOISE = {"shot": 1e-3, "read": 2e-3}


def _cfg(groups, conditions, exposures, saturation, dark_of, series="lstsq"):
    n = len(exposures)
    return SimpleNamespace(groups=groups, conditions=conditions, exposures=exposures, dark_of=dark_of,
                           series=series, noise={"shot": [NOISE["shot"]] * n, "read": [NOISE["read"]] * n,
                                                 "saturation": saturation, "dark": dict(NOISE)})


def _close(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert np.allclose(a, b, rtol=1e-6, atol=1e-12 * np.abs(b).max()), float(np.abs(a - b).max())


def test_hdr_merge_with_saturation_and_pair_darks():
    """Two exposures (1, 4) of 16-bit images (saturation 1) with values on both sides of the long exposure's
    clip, a dark frame per polarization: Var(S), Var(D) and the common terms as response_variances."""
    rng = np.random.default_rng(0)
    x_par = rng.uniform(0.0, 0.5, (1, 3, 4, 5)).astype(np.float32)  # 4 * x saturates above 0.25
    x_cross = rng.uniform(0.0, 0.3, (1, 3, 4, 5)).astype(np.float32)
    dark = np.stack([np.full((3, 4, 5), 0.01, np.float32), np.full((3, 4, 5), 0.02, np.float32)])[None]
    cfg = _cfg([[0, 1], [2, 3]], [{"mode": "pair", "groups": [0, 1]}], [1.0, 4.0, 1.0, 4.0], [1.0] * 4,
               [0, 0, 1, 1])
    graph = ResponseVariancesGraph(cfg)
    S, D = torch.from_numpy(x_par - x_cross)[:, None], torch.from_numpy(2 * x_cross)[:, None]
    vs, vd, cs, cd = graph([torch.from_numpy(x_par), torch.from_numpy(x_cross)], torch.from_numpy(dark), S, D, [None])
    mv = lambda x, d: merged_variance(x, [1.0, 4.0], [NOISE["shot"]] * 2, [NOISE["read"]] * 2, [1.0, 1.0], d)
    v_par, v_cross = mv(x_par[0], dark[0, 0]), mv(x_cross[0], dark[0, 1])
    assert (4 * (x_par[0] + 0.01) >= 1).any() and (4 * (x_par[0] + 0.01) < 1).any()  # both HDR branches
    want_s, want_d, _ = pair_variances(v_par, v_cross)
    _close(vs[0, 0], want_s)
    _close(vd[0, 0], want_d)
    var_dark = lambda d: NOISE["shot"] * d + NOISE["read"] ** 2
    _close(cd[0], 4 * var_dark(dark[0, 1]))
    _close(cs[0], var_dark(dark[0, 0]) + var_dark(dark[0, 1]))  # two darks: -d_par + d_cross in S


@pytest.mark.parametrize("series", ["lstsq", "max_min"])
def test_series_as_series_variances(series):
    angles = [0.0, 45.0, 90.0, 135.0]
    rng = np.random.default_rng(1)
    S = rng.uniform(0.05, 0.4, (3, 4, 5)).astype(np.float32)
    D = rng.uniform(0.05, 0.4, (3, 4, 5)).astype(np.float32)
    phi = rng.uniform(-math.pi / 2, math.pi / 2, (3, 4, 5)).astype(np.float32)
    cfg = _cfg([[0], [1], [2], [3]], [{"mode": "series", "groups": [0, 1, 2, 3], "angles": angles}],
               [1.0] * 4, [math.inf] * 4, [-1] * 4, series)
    graph = ResponseVariancesGraph(cfg)
    t = lambda a: torch.from_numpy(a)[None]
    vs, vd, cs, cd = graph([None] * 4, None, t(S)[:, None], t(D)[:, None], [t(phi)])
    var_of = lambda k, x: merged_variance(x, [1.0], [NOISE["shot"]], [NOISE["read"]], [math.inf])
    ws, wd, _ = series_variances(angles, S, D, phi, var_of, series)
    _close(vs[0, 0], ws)
    _close(vd[0, 0], wd)
    assert cs is None and cd is None
