"""ONNX export of the standard errors (:mod:`roughtorch.uncertainty.export`): onnxruntime against eager."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from roughtorch.estimator import Estimator
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9
from roughtorch.uncertainty import (
    image_variance,
    output_names,
    pair_variances,
)

from .sphere import sphere


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``exported(patterns, method)``: the path of the method's standard-error graph, exported once per module."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    from roughtorch.uncertainty import export_standard_errors

    paths: dict = {}

    def get(patterns, method):
        if method not in paths:
            paths[method] = export_standard_errors(tmp_path_factory.mktemp("se") / "se.onnx", patterns, method)
        return paths[method]

    return get


def _run_both(path, patterns, method, S, D, view, VS, VD):
    """``(onnxruntime, eager)`` standard errors ``(1, K, H, W)`` of the graph at ``path``, and the estimator."""
    ort = pytest.importorskip("onnxruntime")
    from roughtorch.uncertainty import SpecularErrorsGraph, StandardErrorsGraph

    est = Estimator(patterns, method)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    H, W = S.shape[-2:]
    v = view.expand(1, 3, H, W).contiguous()
    if est.diffuse_solver is not None:
        feed = {"specular": S.numpy(), "diffuse": D.numpy(), "view": v.numpy(), "var_specular": VS.numpy(),
                "var_diffuse": VD.numpy()}
        want = StandardErrorsGraph(est)(S, D, v, VS, VD).numpy()
    else:
        feed = {"specular": S.numpy(), "view": v.numpy(), "var_specular": VS.numpy()}
        want = SpecularErrorsGraph(est)(S, v, VS).numpy()
    return sess.run(None, feed)[0], want, est


_METHODS = [(SH_9, "full"), (PAPER_ISOTROPIC_7, "isotropic"), (LIMITED_7, "limited")]


@pytest.mark.slow
@pytest.mark.parametrize("patterns, method", _METHODS)
def test_onnx_export_matches_eager(exported, patterns, method):
    """Every method's standard errors export to ONNX (dynamic H, W) and onnxruntime matches eager (float32):
    1e-3 relative + 1e-6 absolute (float32 kernels of the two runtimes differ by a few ulp per op; the
    chain has ~200 ops, measured max ~1e-5 relative)."""
    S, D, view, _ = (t.float() for t in sphere(patterns, size=7, view_angle=20.0))
    VS, VD, _ = pair_variances(image_variance(S + D / 2, 1e-5, 1e-4), image_variance(D / 2, 1e-5, 1e-4))
    got, want, est = _run_both(exported(patterns, method), patterns, method, S, D, view, VS, VD)
    assert got.shape == (1, len(output_names(method, est.diffuse_solver is not None)), 7, 7)
    assert np.isfinite(got).all()
    assert np.allclose(got, want, rtol=1e-3, atol=1e-6), float(np.abs(got - want).max())


@pytest.mark.slow
@pytest.mark.parametrize("patterns, method", _METHODS)
def test_onnx_export_matches_eager_at_every_scale(exported, patterns, method):
    """Responses (and so variances) from 1e-40 to 1e38, underflowing and overflowing float32 in the
    propagation: onnxruntime gives eager's standard errors at every pixel, valid or masked, within the
    tolerance above (measured 4.9e-6 relative for full, 1.4e-7 isotropic, 3.8e-7 limited), every value
    finite; the estimator finds valid pixels from about 1e-6 to 1e19 (1e36 limited), so both ends of the
    range are masked and the middle is not.  The estimator graphs have the same test
    (tests/test_onnx_export.py); the pitfalls it guards against are onnxscript's tolerant no-op rules and
    onnxruntime's ``Clip`` without a maximum (:func:`roughtorch.statistics.at_least`)."""
    S, D, view, _ = (t.float() for t in sphere(patterns, size=24, view_angle=20.0))
    scale = torch.logspace(-40, 38, 24 * 24, dtype=torch.float64).reshape(1, 1, 1, 24, 24).float()
    S, D = S * scale, D * scale
    VS, VD, _ = pair_variances(image_variance(S + D / 2, 1e-5, 1e-4), image_variance(D / 2, 1e-5, 1e-4))
    got, want, est = _run_both(exported(patterns, method), patterns, method, S, D, view, VS, VD)
    with torch.no_grad():
        valid = est(S, D, view.expand(1, 3, 24, 24))["mask"].numpy()[0, 0] > 0.5
    assert 0.2 < valid.mean() < 0.6
    assert np.isfinite(got).all() and np.isfinite(want).all()
    assert np.allclose(got, want, rtol=1e-3, atol=1e-6), float((np.abs(got - want) / (np.abs(want) + 1e-6)).max())
