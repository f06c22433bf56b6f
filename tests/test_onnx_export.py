"""The composed estimator exports to ONNX (dynamo) with dynamic H, W and onnxruntime matches eager."""

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
ort = pytest.importorskip("onnxruntime")

from roughtorch.estimator import Estimator  # noqa: E402
from roughtorch.export import OUTPUT_NAMES, EstimatorGraph, export_estimator  # noqa: E402
from roughtorch.moments import responses_from_moments  # noqa: E402
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9, PatternSet  # noqa: E402


def _inputs(ps, B, H, W, seed=0):
    """Physically plausible responses: random anisotropic lobes around random reflection vectors + Lambert."""
    g = torch.Generator().manual_seed(seed)
    N = B * H * W
    n = torch.randn(N, 3, generator=g, dtype=torch.float64) * torch.tensor([0.3, 0.3, 1.0], dtype=torch.float64)
    n[:, 2] = n[:, 2].abs() + 0.5
    n = n / n.norm(dim=-1, keepdim=True)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    r = 2 * (n @ v)[:, None] * n - v
    t = torch.linalg.cross(r, torch.randn(N, 3, generator=g, dtype=torch.float64))
    t = t / t.norm(dim=-1, keepdim=True)
    bt = torch.linalg.cross(r, t)
    su = 0.05 + 0.3 * torch.rand(N, generator=g, dtype=torch.float64)
    sv = su * (0.2 + 0.8 * torch.rand(N, generator=g, dtype=torch.float64))
    su[:3] = sv[:3]  # a few exactly isotropic lobes
    cov = su[:, None, None] ** 2 * t[:, :, None] * t[:, None, :] + sv[:, None, None] ** 2 * bt[:, :, None] * bt[:, None, :]
    m1 = r * (1 - 0.5 * (su**2 + sv**2))[:, None]
    m2 = cov + m1[:, :, None] * m1[:, None, :]
    m2 = m2 + (1 - m2.diagonal(dim1=1, dim2=2).sum(-1))[:, None, None] * r[:, :, None] * r[:, None, :]
    alb = 0.2 + torch.rand(N, 3, generator=g, dtype=torch.float64)
    spec = responses_from_moments(ps, torch.ones(N, dtype=torch.float64), m1, m2)[:, None, :] * alb[:, :, None]
    ln = n
    diff = responses_from_moments(
        ps, torch.ones(N, dtype=torch.float64), 2 / 3 * ln, (torch.eye(3, dtype=torch.float64) + ln[:, :, None] * ln[:, None, :]) / 4
    )[:, None, :] * alb[:, :, None]
    shape = lambda x: x.reshape(B, H, W, 3, -1).permute(0, 4, 3, 1, 2).float().contiguous()
    view = torch.zeros(B, 3, H, W)
    view[:, 2] = 1
    return shape(spec), shape(diff), view


SETS = {"full": SH_9, "isotropic": PAPER_ISOTROPIC_7, "limited": LIMITED_7}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Export once per method (dynamo export takes ~20 s) and share the files between tests."""
    cache = {}

    def get(method):
        if method not in cache:
            path = tmp_path_factory.mktemp(method) / "est.onnx"
            cache[method] = export_estimator(path, PatternSet.from_specs(SETS[method]), method)
        return cache[method]

    return get


@pytest.mark.parametrize("method", list(SETS))
def test_export_matches_eager(exported, method):
    ps = PatternSet.from_specs(SETS[method])
    path = exported(method)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [o.name for o in sess.get_outputs()] == list(OUTPUT_NAMES)
    graph = EstimatorGraph(Estimator(ps, method).eval())
    for B, H, W in [(1, 5, 7), (2, 12, 3)]:  # dynamic batch, height and width, unlike the example input
        spec, diff, view = _inputs(ps, B, H, W)
        eager = graph(spec, diff, view)
        got = sess.run(None, {"specular": spec.numpy(), "diffuse": diff.numpy(), "view": view.numpy()})
        for name, e, o in zip(OUTPUT_NAMES, eager, got):
            e = e.detach().numpy()
            assert o.shape == e.shape, name
            if name == "tangent":
                # axial: compare modulo pi (up to sign)
                dot = np.abs((o * e).sum(1))
                valid = np.linalg.norm(e, axis=1) > 0.5
                aniso = eager[5][:, 0].numpy() - eager[5][:, 1].numpy() > 1e-3
                assert np.all(dot[valid & aniso] > 1 - 1e-5), name
            elif name == "reason":
                np.testing.assert_array_equal(o, e)
            else:
                np.testing.assert_allclose(o, e, rtol=1e-5, atol=1e-5, err_msg=name)


@pytest.mark.parametrize("method", list(SETS))
def test_export_matches_eager_at_every_scale(exported, method):
    """Responses from 1e-40 to 1e38 (underflowing and overflowing float32 in the statistics), physical and
    random: onnxruntime gives eager's reason and mask at every pixel, and its maps where both are valid.

    This failed before two fixes: onnxscript's no-op rules deleted ``x - 1.4e-14`` and ``x + 1e-19`` (their
    constants match 0 within ``abs_tol=1e-8``), and onnxruntime's ``Clip`` without a maximum turns ``+inf``
    into 3.4e38; the graph then reported non-unit normals as valid (e.g. a diffuse normal of length 13 at
    1e21).  Eager ``step`` had also turned NaN into 0 where the graph keeps NaN."""
    ps = PatternSet.from_specs(SETS[method])
    sess = ort.InferenceSession(str(exported(method)), providers=["CPUExecutionProvider"])
    graph = EstimatorGraph(Estimator(ps, method).eval())
    spec, diff, view = _inputs(ps, 1, 24, 24)
    g = torch.Generator().manual_seed(1)
    scale = torch.logspace(-40, 38, 24 * 24, dtype=torch.float64).reshape(1, 1, 1, 24, 24).float()
    spec = torch.cat([spec * scale, torch.rand(spec.shape, generator=g) * scale])
    diff = torch.cat([diff * scale, torch.rand(diff.shape, generator=g) * scale])
    view = view.expand(2, -1, -1, -1).contiguous()
    with torch.no_grad():
        eager = dict(zip(OUTPUT_NAMES, graph(spec, diff, view)))
    got = dict(zip(OUTPUT_NAMES, sess.run(None, {"specular": spec.numpy(), "diffuse": diff.numpy(),
                                                 "view": view.numpy()})))
    np.testing.assert_array_equal(got["reason"], eager["reason"].numpy())
    np.testing.assert_array_equal(got["mask"], eager["mask"].numpy())
    valid = eager["mask"].numpy() > 0.5
    assert 0.1 < valid.mean() < 0.8  # both ends of the range are masked, the middle is not
    for name in ("reflection", "specular_normal", "diffuse_normal", "roughness", "specular_albedo"):
        e, o = eager[name].numpy(), got[name]
        assert np.isfinite(o).all(), name
        ok = np.broadcast_to(valid, e.shape)
        np.testing.assert_allclose(o[ok], e[ok], rtol=1e-5, atol=1e-6, err_msg=name)
    for name in ("reflection", "specular_normal", "diffuse_normal"):  # valid pixels carry unit vectors
        length = np.linalg.norm(got[name], axis=1)[valid[:, 0]]
        unit = name != "diffuse_normal" or method != "limited"  # the LCD's diffuse normals: ConeDiffuse's
        np.testing.assert_allclose(length, 1.0 if unit else 0.0, atol=1e-5, err_msg=name)


def test_torch_free_runner(tmp_path, exported):
    """onnx/run_onnx.py runs the exported graph with onnxruntime + numpy, with torch made unimportable."""
    import subprocess
    import sys
    from pathlib import Path

    ps = PatternSet.from_specs(SH_9)
    model = exported("full")
    spec, diff, view = _inputs(ps, 1, 4, 6, seed=3)
    np.savez(tmp_path / "in.npz", specular=spec.numpy(), diffuse=diff.numpy(), view=view.numpy())
    runner = Path(__file__).resolve().parents[1] / "onnx" / "run_onnx.py"
    code = (
        "import sys, runpy; sys.modules['torch'] = None; "
        f"sys.argv = ['run_onnx.py', {str(model)!r}, {str(tmp_path / 'in.npz')!r}, {str(tmp_path / 'out.npz')!r}]; "
        f"runpy.run_path({str(runner)!r}, run_name='__main__')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    eager = EstimatorGraph(Estimator(ps, "full").eval())(spec, diff, view)
    with np.load(tmp_path / "out.npz") as out:
        np.testing.assert_allclose(out["roughness"], eager[5].numpy(), rtol=1e-5, atol=1e-5)


def test_export_says_nothing_about_the_exporters_internals():
    """Inputs that share dynamic axes (as the estimator's specular, diffuse and view share batch, height and
    width) made torch's exporter warn that the repeated axis names "will not be used", and a pytree
    deprecation on every export (24 lines of ``scripts/bench_estimator.py --quick --methods full``);
    ``export_onnx`` mutes those and its progress lines, and the graph is unchanged."""
    import warnings

    from roughtorch.onnx_export import export_onnx

    class Add(torch.nn.Module):
        def forward(self, a, b):
            return a + b

    h = torch.export.Dim("height", min=2)
    x = torch.ones(1, 3, 4)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        program = export_onnx(Add().eval(), (x, x), dynamic_shapes=({1: h}, {1: h}), input_names=["a", "b"],
                              output_names=["c"])
    assert [str(w.message)[:80] for w in seen] == []
    assert [n.op_type for n in program.model.graph] == ["Add"]
    sess = ort.InferenceSession(program.model_proto.SerializeToString(), providers=["CPUExecutionProvider"])
    y = np.arange(20, dtype=np.float32).reshape(1, 5, 4)  # another height
    np.testing.assert_array_equal(sess.run(None, {"a": y, "b": y})[0], 2 * y)
