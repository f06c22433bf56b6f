"""Diffuse albedo and normals under a cone emitter (LCD panel and reflective dome;
README, "LCD panel and reflective dome captures").

* The clipped-cosine table against an independent brute-force quadrature (midpoint rule on a 700 x 700
  grid over the cone, error ~1e-6 absolute) and against the closed form of the unclipped regime
  (``theta <= pi/2 - gamma``: ``m0 = cos(theta) sin^2(gamma)``, ``m1 = K n / pi`` with ``K`` the cone's
  second-moment matrix), both to 1e-5.
* Fits on simulated ``lcd_panel`` (50 deg, the limited 7 conditions) and ``reflective_dome`` (70 deg)
  captures: albedo within 1 % and normals within 0.5 deg where the normal is at least 10 deg inside the cone
  (the target; measured: < 0.001 deg and < 1e-5 on these).
* The Gauss-Newton fit recovers normals of the clipped regime from exact model responses; the module
  exports to ONNX and ONNX Runtime matches (normals on both sides of 90 deg from the axis).
* The solver's parts: the analytic directional derivatives of the basis against central differences
  (1e-7 step, float64: agreement to ~1e-9), the start table (exact to its interpolation, 1e-5 rad, for the
  limited set), the iteration count chosen per pattern set and cone (2 for the limited set, 6 for SH 9
  under a hemisphere) recovering random normals to 1e-6 deg, and on noisy responses the fixed step
  count staying within 0.1 % of the noise error of the converged least-squares normal.
* Through ``fit_capture``: the maps are written and match; a capture whose patterns cannot determine them
  does not write them and says why (capture spec: never a map of zeros).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from roughtorch.cone_diffuse import (
    ConeDiffuse,
    cone_basis_table,
    cone_moments_numpy,
    linear_operator,
)
from roughtorch.patterns import LIMITED_7, SH_9, ConeEmitter, PatternSet
from roughtorch.sim.capture_writer import write_capture
from roughtorch.sim.reflectance import Material
from roughtorch.sim.scenes import sphere_scene
from roughtorch.sim.simulator import simulate_capture

RHO = (0.5, 0.4, 0.3)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b, axis=0), axis=0), (a * b).sum(0)))


def _brute(theta: float, gamma: float, n: int = 700) -> np.ndarray:
    al = (np.arange(n) + 0.5) * gamma / n
    be = (np.arange(n) + 0.5) * 2 * np.pi / n
    A, B = np.meshgrid(al, be, indexing="ij")
    w = np.stack([np.sin(A) * np.cos(B), np.sin(A) * np.sin(B), np.cos(A)], -1)
    dw = np.sin(A) * (gamma / n) * (2 * np.pi / n)
    c = np.clip(w @ np.array([np.sin(theta), 0.0, np.cos(theta)]), 0, None) * dw / np.pi
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    return np.array([c.sum(), (c * x).sum(), (c * z).sum(), (c * x * x).sum(), (c * y * y).sum(), (c * z * z).sum(),
                     (c * x * z).sum()])


@pytest.mark.parametrize("gamma_deg", [50.0, 120.0])
def test_table_against_brute_force(gamma_deg):
    g = math.radians(gamma_deg)
    th = np.radians([0.0, 39.0, 41.0, 75.0, 135.0, 160.0])
    m = cone_moments_numpy(th, g)
    ref = np.stack([_brute(t, g) for t in th])
    np.testing.assert_allclose(m, ref, atol=1e-5)
    # the cached table of the reduced moments (functions of cos(theta)) interpolates the same moments
    from roughtorch.cone_diffuse import _lookup

    (m0, g1, m13, al, de, m33, ga), _ = _lookup(cone_basis_table(g), torch.from_numpy(np.cos(th)))
    s = torch.from_numpy(np.sin(th))
    rebuilt = torch.stack([m0, g1 * s, m13, al + de * s * s, al, m33, ga * s], 1).numpy()
    np.testing.assert_allclose(rebuilt, m, atol=1e-6)


def test_unclipped_regime_closed_form():
    g = math.radians(50)
    cg = math.cos(g)
    k_par = 2 * math.pi * (1 - cg ** 3) / 3  # int_K w_z^2 dw
    k_perp = math.pi * ((1 - cg) - (1 - cg ** 3) / 3)  # int_K w_x^2 dw
    th = np.radians([0.0, 10.0, 25.0, 39.9])
    m = cone_moments_numpy(th, g)
    np.testing.assert_allclose(m[:, 0], np.cos(th) * math.sin(g) ** 2, atol=1e-12)
    np.testing.assert_allclose(m[:, 1], k_perp * np.sin(th) / math.pi, atol=1e-12)
    np.testing.assert_allclose(m[:, 2], k_par * np.cos(th) / math.pi, atol=1e-12)
    # the linear operator: y = rho G n for the limited set in the unclipped regime
    G = linear_operator(PatternSet.from_specs(LIMITED_7), torch.tensor([0.0, 0.0, 1.0]), g).numpy()
    n = np.array([math.sin(0.3), 0.0, math.cos(0.3)])
    ps = PatternSet.from_specs(LIMITED_7)
    mm = cone_moments_numpy(np.array([0.3]), g)[0]
    m1 = np.array([mm[1], 0.0, mm[2]])
    m2 = np.array([[mm[3], 0, mm[6]], [0, mm[4], 0], [mm[6], 0, mm[5]]])
    y = ps.c.numpy() * mm[0] + ps.b.numpy() @ m1 + np.einsum("pij,ij->p", ps.A.numpy(), m2)
    np.testing.assert_allclose(G @ n, y, atol=1e-12)


@pytest.fixture(scope="module")
def cone_captures():
    out = {}
    for setup, deg in (("lcd_panel", 50.0), ("reflective_dome", 70.0)):
        scene = sphere_scene(32)
        cone = ConeEmitter(scene.camera.view, math.radians(deg))
        mat = Material(params={"alpha_u": 0.1, "alpha_v": 0.1}, diffuse_albedo=RHO)
        out[setup] = (deg, scene, simulate_capture(scene, mat, LIMITED_7, emitter=cone, setup=setup))
    return out


@pytest.mark.parametrize("setup", ["lcd_panel", "reflective_dome"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fit_on_simulated_cone_capture(cone_captures, setup, dtype):
    deg, scene, res = cone_captures[setup]
    cd = ConeDiffuse(LIMITED_7, scene.camera.view, math.radians(deg))
    assert cd.determined and cd.why is None
    out = cd(res.diffuse.to(dtype))
    n = scene.normal[0].numpy()
    m = scene.mask[0, 0].numpy()
    inside = m & (np.degrees(np.arccos(np.clip(n[2], -1, 1))) <= deg - 10)
    assert inside.sum() > 250
    err = _angle_deg(out["diffuse_normal"][0].double().numpy(), n)
    assert err[inside].max() < 0.5
    rel = np.abs(out["diffuse_albedo"][0].double().numpy() / np.array(RHO)[:, None, None] - 1)
    assert rel[:, inside].max() < 0.01
    assert out["valid"][0, 0].numpy()[inside].all()
    for v in out.values():
        assert torch.isfinite(v.double()).all() if v.is_floating_point() else True


def test_undetermined_pattern_set_says_why():
    cd = ConeDiffuse(("const", "x", "-x", "xx"), torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
    assert not cd.determined
    assert "2 of the 3" in cd.why


def test_fit_capture_writes_cone_diffuse_maps(cone_captures, tmp_path):
    from roughtorch.pipeline import fit

    deg, scene, res = cone_captures["lcd_panel"]
    write_capture(res, tmp_path / "cap", ground_truth=False)
    out = fit(tmp_path / "cap", tmp_path / "out", quiet=True, previews=False)
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["diffuse"]["written"] and "cone" in rep["diffuse"]["model"]
    assert (tmp_path / "out" / "diffuse_albedo.exr").is_file() and (tmp_path / "out" / "diffuse_normal.exr").is_file()
    n = scene.normal[0].numpy()
    m = scene.mask[0, 0].numpy() & (np.degrees(np.arccos(np.clip(n[2], -1, 1))) <= deg - 10)
    assert _angle_deg(out.maps["diffuse_normal"].astype(np.float64), n)[m].max() < 0.5
    np.testing.assert_allclose(out.maps["diffuse_albedo"][:, m], np.broadcast_to(np.array(RHO)[:, None], (3, m.sum())),
                               rtol=0.01)


def test_undetermined_diffuse_maps_not_written(tmp_path):
    """Over the whole sphere the limited set leaves M1_z undetermined: no diffuse maps (they were zeros)."""
    from roughtorch.pipeline import fit

    from .capture_factory import write_capture as write_analytic

    write_analytic(tmp_path / "cap", LIMITED_7, size=10, flat=True, setup="continuous")
    out = fit(tmp_path / "cap", tmp_path / "out", quiet=True, previews=False)
    assert out.method == "limited"
    assert not (tmp_path / "out" / "diffuse_albedo.exr").exists()
    assert not (tmp_path / "out" / "diffuse_normal.exr").exists()
    assert (tmp_path / "out" / "roughness.exr").is_file()
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["diffuse"]["written"] is False and "M1_z" in rep["diffuse"]["why_not"]
    assert "diffuse_albedo" not in rep["outputs"] and "diffuse_albedo" not in rep["statistics"]
    assert any("diffuse_albedo.exr and diffuse_normal.exr not written" in w for w in rep["warnings"])
    assert "diffuse_albedo" not in out.channels


def test_normals_facing_away_and_float32_ends():
    """Normals at theta = pi (float32 index at the table's end) and a zero response: finite, invalid, 0."""
    cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
    y = torch.zeros(1, 7, 3, 1, 2)
    out = cd(y)
    assert not out["valid"].any()
    assert all(torch.isfinite(v).all() for k, v in out.items() if k != "valid")
    assert float(out["diffuse_albedo"].abs().max()) == 0.0
    from roughtorch.cone_diffuse import _lookup

    tab = cone_basis_table(math.radians(50)).float()
    v, _ = _lookup(tab, torch.tensor([-1.0, 1.0], dtype=torch.float32))  # the table's ends (theta = pi, 0)
    torch.testing.assert_close(v[:, 0], tab[:7, 0])
    torch.testing.assert_close(v[:, 1], tab[:7, -1] + tab[7:, -1])


def _model_responses(gamma: float, thetas_deg, rho: float = 0.6):
    """Exact responses of the tabulated model at normals tilted by ``thetas_deg`` (azimuths spread), and the
    normals ``(3, 1, N)``."""
    from roughtorch.cone_diffuse import _model, pattern_coefficients

    cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), gamma)
    th = torch.tensor(thetas_deg, dtype=torch.float64).deg2rad()
    ph = torch.linspace(0.3, 5.9, th.numel(), dtype=torch.float64)
    n = torch.stack([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()])[None]  # (1, 3, N)
    F = _model(n, cd.table, cd.frame, pattern_coefficients(cd.patterns, cd.frame))  # (1, P, N)
    y = (rho * F)[:, :, None, None, :].expand(1, 7, 3, 1, -1).contiguous()
    return cd, y, n[0]


def test_round_trip_in_the_clipped_regime():
    """Normals past the unclipped regime (up to 25 deg outside a 50 deg cone): Gauss-Newton recovers them."""
    thetas = [0.0, 10.0, 35.0, 45.0, 55.0, 65.0, 75.0]
    cd, y, n = _model_responses(math.radians(50), thetas)
    out = cd(y)
    assert out["valid"].all()
    err = _angle_deg(out["diffuse_normal"][0, :, 0].numpy(), n.numpy())
    assert err.max() < 1e-4, err
    np.testing.assert_allclose(out["diffuse_albedo"][0, :, 0].numpy(), 0.6, rtol=1e-6)


class _Maps(torch.nn.Module):
    """``ConeDiffuse`` with its maps as a tuple (albedo, normal, valid): the form the ONNX exporters take."""

    def __init__(self, cd: ConeDiffuse):
        super().__init__()
        self.cd = cd

    def forward(self, d):
        o = self.cd(d)
        return o["diffuse_albedo"], o["diffuse_normal"], o["valid"]


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_onnx_export_matches():
    """Exportable ops only: ONNX Runtime gives the same maps (normals on both sides of 90 deg from the axis)."""
    import io

    ort = pytest.importorskip("onnxruntime")

    cd, y, _ = _model_responses(math.radians(70), [5.0, 40.0, 80.0, 95.0, 110.0, 130.0])
    y = y.float()

    f = io.BytesIO()
    torch.onnx.export(_Maps(cd), (y,), f, opset_version=17, dynamo=False)
    sess = ort.InferenceSession(f.getvalue())
    got = sess.run(None, {sess.get_inputs()[0].name: y.numpy()})
    ref = _Maps(cd)(y)
    np.testing.assert_array_equal(got[2], ref[2].numpy())
    # the solve is float64 with no float32-only kernel (no atan): measured bit-identical; one float32 ulp allowed
    np.testing.assert_allclose(got[0], ref[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(got[1], ref[1].numpy(), atol=1e-6)


def test_maps_finite_at_every_scale():
    """Responses from 1e-40 up to 1e38 (float32's largest is 3.4e38): every map value is finite, in eager torch
    and in the exported graph (:func:`roughtorch.onnx_export.export_onnx`, as the pipeline export), and both
    agree on validity at every pixel.  Their maps agree within 1e-3 relative on the albedo and 1e-5 on the
    normals (measured 5.9e-5 and 4.2e-7): these responses are off the cone model, where the fixed two
    Gauss-Newton steps are not converged, so float32 rounding differences of the two runtimes move the
    iterate (on the model's own responses they agree bit for bit, :func:`test_onnx_export_matches`).

    The responses are full-sphere Lambertian ones (Ma et al.'s moments, albedo 0.6, normals 0-80 deg), which
    the cone model fits with an albedo up to ~3x theirs: near float32's largest value that albedo overflows
    float32 while the float64 solve does not.  Such a pixel is not valid now; before, it was valid with an
    infinite albedo (this test fails at a75de3b).  The pixels valid in the float64 solve whose albedo fits
    float32 stay valid (more than 95 %; measured all)."""
    import contextlib
    import io

    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from roughtorch.moments import responses_from_moments
    from roughtorch.onnx_export import export_onnx

    N = 512
    cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
    n = _random_normals(N, 80.0, seed=4)[0].T  # (N, 3)
    outer = n[:, :, None] * n[:, None, :]
    y = responses_from_moments(cd.patterns, torch.full((N,), 0.6, dtype=torch.float64), 0.4 * n,
                               0.15 * (torch.eye(3, dtype=torch.float64) + outer))  # (N, P)
    scale = torch.logspace(-40, 38, N, dtype=torch.float64)
    y32 = (y.T[None, :, None, None, :] * scale).expand(1, 7, 3, 1, N).float().contiguous()

    with torch.no_grad():
        eager = [t.numpy() for t in _Maps(cd)(y32)]
        ref = cd(y32.double())  # the same solve, its albedo in float64
    for t in eager[:2]:
        assert np.isfinite(t).all()
    valid, ref_valid = eager[2][0, 0, 0], ref["valid"][0, 0, 0].numpy()
    ref_albedo = ref["diffuse_albedo"][0, :, 0].numpy()
    beyond = (ref_albedo > np.finfo(np.float32).max).any(0)
    assert beyond.any() and not valid[beyond].any()  # an albedo beyond float32 is not a valid value
    assert valid[ref_valid & ~beyond].mean() > 0.95  # the rest stay valid (measured: all)
    with contextlib.redirect_stdout(io.StringIO()):  # the exporter's progress lines
        program = export_onnx(_Maps(cd).eval(), (y32,), input_names=["responses"])
    sess = ort.InferenceSession(program.model_proto.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"responses": y32.numpy()})
    np.testing.assert_array_equal(got[2], eager[2])
    assert np.isfinite(got[0]).all() and np.isfinite(got[1]).all()
    np.testing.assert_allclose(got[0], eager[0], rtol=1e-3, atol=0)
    np.testing.assert_allclose(got[1], eager[1], rtol=0, atol=1e-5)


def _random_normals(n: int, max_theta_deg: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    th = torch.rand(n, generator=g, dtype=torch.float64) * math.radians(max_theta_deg)
    ph = torch.rand(n, generator=g, dtype=torch.float64) * (2 * math.pi)
    return torch.stack([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()])[None]  # (1, 3, N)


def _angle_t(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle (radians) between unit vectors along dim 1 (atan2: accurate near 0, unlike acos)."""
    return torch.atan2(torch.linalg.vector_norm(torch.linalg.cross(a, b, dim=1), dim=1), (a * b).sum(1))


def test_basis_derivatives_against_finite_differences():
    """The analytic tangent derivatives of the ten basis functions = central differences on the sphere.

    The model is the linear interpolant of the table (piecewise polynomial), so probes within 1 % of a cell
    width of a node are left out (the one-sided slopes differ there); h = 1e-7 gives ~1e-9 (round-off / h).
    """
    from roughtorch.cone_diffuse import _basis, _tangents, _unit

    cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
    n = _random_normals(400, 150.0, seed=3)
    t1, t2 = _tangents(n)
    torch.testing.assert_close((t1 * n).sum(1), torch.zeros(1, 400, dtype=torch.float64), atol=1e-15, rtol=0)
    torch.testing.assert_close((t2 * t1).sum(1), torch.zeros(1, 400, dtype=torch.float64), atol=1e-15, rtol=0)
    _, d1, d2 = _basis(n, cd.table, (t1, t2))
    u = (n[0, 2] + 1) * cd.table.shape[1] / 2
    far = (u - u.round()).abs() > 0.01
    assert far.sum() > 380
    h = 1e-7
    for t, d in ((t1, d1), (t2, d2)):
        fd = (_basis(_unit(n + h * t), cd.table)[0] - _basis(_unit(n - h * t), cd.table)[0]) / (2 * h)
        err = (fd - d).abs().amax(1)[0]
        assert float(err[far].max()) < 1e-7 * float(d.abs().max()) * 10, float(err[far].max())


def test_start_table_exact_for_the_limited_set():
    """For the limited set ``x0 = G^+ F(n)`` keeps the azimuth and its polar angle depends on theta only: the
    start is the normal to the start table's interpolation (1025 nodes; measured 1.0e-5 rad up to 95 deg)."""
    from roughtorch.cone_diffuse import _model, _start

    cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
    n = _random_normals(2000, 95.0)
    y = _model(n, cd.table, cd.frame, cd.K)
    s = _start(torch.einsum("kp,bpn->bkn", cd.frame @ cd.G_pinv, y), cd.start)
    assert float(_angle_t(s, n).max()) < 3e-5


@pytest.mark.parametrize("patterns,deg,iterations", [(LIMITED_7, 50.0, 2), (LIMITED_7, 70.0, 2), (SH_9, 90.0, 6)])
def test_iteration_count_recovers_random_normals(patterns, deg, iterations):
    """The count chosen on the probe grid also recovers random normals (other than the probes) up to 100 deg,
    from exact model responses, to 1e-6 deg (measured ~1e-10 deg)."""
    from roughtorch.cone_diffuse import _model

    cd = ConeDiffuse(patterns, torch.tensor([0.0, 0.0, 1.0]), math.radians(deg))
    assert cd.iterations == iterations
    n = _random_normals(5000, 100.0, seed=1)
    y = (0.6 * _model(n, cd.table, cd.frame, cd.K))[:, :, None, None, :]
    out = cd(y)
    assert out["valid"].all()
    err = _angle_t(out["diffuse_normal"][:, :, 0], n)
    assert float(err.max()) < math.radians(1e-6), math.degrees(float(err.max()))
    torch.testing.assert_close(out["diffuse_albedo"][0, 0, 0], torch.full((5000,), 0.6, dtype=torch.float64),
                               rtol=1e-9, atol=0)


def test_fixed_steps_on_noisy_responses():
    """With 0.5 % noise the normal after the fixed steps is within 0.1 % of the noise error of the converged
    least-squares normal (30 steps); measured: 3e-4 deg against a median noise error of 0.8 deg."""
    from roughtorch.cone_diffuse import _model, fit_cone_diffuse

    cd = ConeDiffuse(LIMITED_7, torch.tensor([0.0, 0.0, 1.0]), math.radians(50))
    n = _random_normals(5000, 90.0, seed=2)
    F = _model(n, cd.table, cd.frame, cd.K)
    g = torch.Generator().manual_seed(5)
    y = 0.6 * F * (1 + 0.005 * torch.randn(F.shape, generator=g, dtype=torch.float64))
    args = (y, cd.table, cd.frame, cd.K, cd.G_pinv, cd.start)
    ref = fit_cone_diffuse(*args, iterations=30)
    got = fit_cone_diffuse(*args, iterations=cd.iterations)
    assert torch.equal(ref["valid"], got["valid"])
    v = ref["valid"][0]
    noise = _angle_t(ref["normal"], n)[0][v].median()
    assert float(_angle_t(got["normal"], ref["normal"])[0][v].max()) < 1e-3 * float(noise)


def test_cpu_blocks_change_nothing(monkeypatch):
    """The CPU path's cache-sized blocks of pixels (``BLOCK_PIXELS``) give the bits of one block, including a
    partial last block, NaN/Inf pixels and normals past the horizon."""
    import roughtorch.cone_diffuse as cdm

    rng = np.random.default_rng(11)
    thetas = rng.uniform(0.0, 130.0, 37).tolist()
    cd, y, _ = _model_responses(math.radians(60), thetas)
    y = (y * torch.from_numpy(rng.uniform(0.5, 1.5, (1, 1, 3, 1, 37)))).float()
    y[0, 2, 1, 0, 5], y[0, 4, 0, 0, 9] = float("nan"), float("inf")
    monkeypatch.setattr(cdm, "BLOCK_PIXELS", 1 << 30)
    whole = cd(y)
    monkeypatch.setattr(cdm, "BLOCK_PIXELS", 8)  # 4 full blocks and one of 5
    blocks = cd(y)
    assert not whole["valid"][0, 0, 0, [5, 9]].any() and whole["valid"].any()
    for k in whole:
        assert torch.equal(whole[k], blocks[k]), k


def _compile_case(monkeypatch):
    import roughtorch.cone_diffuse as cdm

    rng = np.random.default_rng(12)
    cd, y, _ = _model_responses(math.radians(60), rng.uniform(0.0, 130.0, 37).tolist())
    monkeypatch.setattr(cdm, "BLOCK_PIXELS", 16)  # two full-size blocks and a partial one
    return cd, y.float()


def test_compiled_blocks_match_eager(monkeypatch):
    """ConeDiffuse.compile_blocks(): full-size blocks through torch.compile, the last one eagerly; the maps
    agree with eager to float64 round-off of fused multiply-adds cast to float32 (one float32 ulp at most),
    the flags exactly."""
    cd, y = _compile_case(monkeypatch)
    ref = cd(y)
    with torch.inference_mode():
        out = cd.compile_blocks()(y)
    assert cd._compiled is not None and torch.equal(out["valid"], ref["valid"]) and ref["valid"].any()
    for k in ("diffuse_albedo", "diffuse_normal", "diffuse_normals"):  # float32 maps
        torch.testing.assert_close(out[k], ref[k], rtol=2e-7, atol=2e-7, msg=k)
    assert cd.compile_blocks(False)._compiled is None


def test_compiled_blocks_fall_back_to_eager_with_a_warning(monkeypatch, no_compiler):
    """A failing compile warns once and the solve stays eager, with the eager bits."""
    cd, y = _compile_case(monkeypatch)
    ref = cd(y)
    cd.compile_blocks()
    with pytest.warns(RuntimeWarning, match="torch.compile failed .*no compiler.*running eagerly"):
        again = cd(y)
    assert cd._compiled is None
    for k, t in ref.items():
        assert torch.equal(again[k], t), k
