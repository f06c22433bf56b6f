"""roughtorch.mapping.MappingModule exports to ONNX (dynamo, dynamic batch/H/W) fast, and onnxruntime
matches eager to 1e-5 (float32, physically consistent estimator maps of random Ward lobes)."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
ort = pytest.importorskip("onnxruntime")

from roughtorch import mapping as M  # noqa: E402

from .test_mapping import _random_configs, estimator_maps  # noqa: E402

INPUTS = ("reflection", "specular_normal", "roughness", "tangent", "lobe_axis", "view", "mask")


def test_export_and_onnxruntime_matches_eager(tmp_path):
    table = M.get_table("ward")
    M.inverse_table(table)  # built or cached before timing the export itself
    t0 = time.perf_counter()
    path = M.export_mapping(tmp_path / "mapping.onnx", "ward", table)
    export_s = time.perf_counter() - t0
    assert export_s < 60.0, export_s  # the issue: the exportable path must be quick to export
    n, v, t, au, av = _random_configs(24, 51, True)
    maps, view = estimator_maps(n, v, t, au, av)
    H, W = 3, 8  # not the export's example size (4, 5): dynamic H and W
    img = lambda x: x.float().reshape(x.shape[0], x.shape[1], H, W).contiguous()  # noqa: E731
    ins = [img(maps[k]) for k in INPUTS[:5]] + [img(view), img(maps["mask"])]
    mod = M.MappingModule("ward", table)
    eager = [x.numpy() for x in mod(*ins)]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(list(M.MAPPING_OUTPUTS), {k: x.numpy() for k, x in zip(INPUTS, ins)})
    for name, a, b in zip(M.MAPPING_OUTPUTS, got, eager):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5, err_msg=name)
    # and the float32 graph is accurate: alpha within 3 % (median) of the truth
    a_uv = torch.as_tensor(got[0]).reshape(2, -1).T.double()
    rel = torch.cat([(a_uv[:, 0] / au - 1).abs(), (a_uv[:, 1] / av - 1).abs()])
    assert float(rel.median()) < 0.03
    assert float(got[3].mean()) > 0.9
