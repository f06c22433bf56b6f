"""ONNX export of the standard errors (:mod:`roughtorch.uncertainty.export`): onnxruntime against eager."""
from __future__ import annotations

import numpy as np
import pytest

from roughtorch.estimator import Estimator
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9
from roughtorch.uncertainty import (
    image_variance,
    output_names,
    pair_variances,
)

from .sphere import sphere


@pytest.mark.slow
@pytest.mark.parametrize("patterns, method", [(SH_9, "full"), (PAPER_ISOTROPIC_7, "isotropic"),
                                              (LIMITED_7, "limited")])
def test_onnx_export_matches_eager(tmp_path, patterns, method):
    """Every method's standard errors export to ONNX (dynamic H, W) and onnxruntime matches eager (float32):
    1e-3 relative + 1e-6 absolute (float32 kernels of the two runtimes differ by a few ulp per op; the
    chain has ~200 ops, measured max ~1e-5 relative)."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    ort = pytest.importorskip("onnxruntime")
    from roughtorch.uncertainty import (
        SpecularErrorsGraph,
        StandardErrorsGraph,
        export_standard_errors,
    )

    path = export_standard_errors(tmp_path / "se.onnx", patterns, method)
    S, D, view, _ = (t.float() for t in sphere(patterns, size=7, view_angle=20.0))
    VS, VD, _ = pair_variances(image_variance(S + D / 2, 1e-5, 1e-4), image_variance(D / 2, 1e-5, 1e-4))
    est = Estimator(patterns, method)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    v = view.expand(1, 3, 7, 7).contiguous().numpy()
    if est.diffuse_solver is not None:
        feed = {"specular": S.numpy(), "diffuse": D.numpy(), "view": v, "var_specular": VS.numpy(),
                "var_diffuse": VD.numpy()}
        want = StandardErrorsGraph(est)(S, D, view, VS, VD).numpy()
    else:
        feed = {"specular": S.numpy(), "view": v, "var_specular": VS.numpy()}
        want = SpecularErrorsGraph(est)(S, view, VS).numpy()
    got = sess.run(None, feed)[0]
    assert got.shape == (1, len(output_names(method, est.diffuse_solver is not None)), 7, 7)
    assert np.isfinite(got).all()
    assert np.allclose(got, want, rtol=1e-3, atol=1e-6), float(np.abs(got - want).max())
