"""roughtorch.export.MappingModule exports to ONNX (dynamo, dynamic batch/H/W), and onnxruntime matches eager
to 1e-5 (float32, physically consistent estimator maps of random Ward lobes).  How long the export takes is not
asserted here (a timed unit test fails on a loaded machine; it took 62 s of CPU once against ~40 s idle)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
ort = pytest.importorskip("onnxruntime")

from roughtorch import export as X
from roughtorch import mapping as M

from .common import estimator_maps, random_configs

INPUTS = ("reflection", "specular_normal", "roughness", "tangent", "lobe_axis", "view", "mask", "specular_albedo")


def test_export_and_onnxruntime_matches_eager(tmp_path):
    table = M.get_table("ward")
    M.inverse_table(table)  # built or cached before the export
    path = X.export_mapping(tmp_path / "mapping.onnx", "ward", table, albedo_channels=1)
    n, v, t, au, av = random_configs(24, 51, True)
    maps, view = estimator_maps(n, v, t, au, av)
    H, W = 3, 8  # not the export's example size (4, 5): dynamic H and W
    img = lambda x: x.float().reshape(x.shape[0], x.shape[1], H, W).contiguous()
    ins = [img(maps[k]) for k in INPUTS[:5]] + [img(view), img(maps["mask"]), img(maps["specular_albedo"])]
    mod = X.MappingModule("ward", table)
    eager = [x.numpy() for x in mod(*ins)]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(list(X.MAPPING_OUTPUTS), {k: x.numpy() for k, x in zip(INPUTS, ins)})
    for name, a, b in zip(X.MAPPING_OUTPUTS, got, eager):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5, err_msg=name)
    # and the float32 graph is accurate: alpha within 1 % (median) of the truth (measured 0.34 % median,
    # 1.16 % p95 on these 24 lobes; MappingModule's docstring: 0.24 % / 1.2 % on the table's round trip)
    a_uv = torch.as_tensor(got[0][:, :2]).reshape(2, -1).T.double()
    rel = torch.cat([(a_uv[:, 0] / au - 1).abs(), (a_uv[:, 1] / av - 1).abs()])
    assert float(rel.median()) < 0.01 and float(torch.quantile(rel, 0.95)) < 0.025
    assert float(got[3].mean()) > 0.9
