"""The estimator's fast per-pixel path: fused operator, row statistics, blocks on worker threads.

Every check here compares the fast path with an independent computation of the same quantity (einsum
solve, a dense frame, one block on the calling thread): the restructuring for speed must change nothing
but speed.  Tolerances: exact (0) where the same float operations run in another order only across
blocks or threads (the per-pixel chain is identical), 1e-12 in float64 where a different formula is used.
"""
import math
import threading

import pytest
import torch

from roughtorch.errors import ShapeError
from roughtorch.estimator import Estimator
from roughtorch.moments import (
    MomentSolver,
    apply_operator,
    channel_operator,
    responses_from_moments,
)
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9, PatternSet
from roughtorch.statistics import (
    eig2x2_symmetric,
    halfvector_tangent,
    incidence_frame,
    principal_axis_2x2,
    project_2x2,
    surface_tangent,
)
from roughtorch.threads import map_in_workers
from roughtorch.validity import REASON_PRIORITY, Reason, primary_reason, validity_flags

F64 = torch.float64


def _random_lobes(ps: PatternSet, n: int, seed: int = 0, dtype=F64, channels: int = 3):
    """Responses ``(1, P, C, 1, n)`` of random anisotropic lobes + Lambertian diffuse, views ``(1, 3, 1, n)``."""
    g = torch.Generator().manual_seed(seed)
    nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64) * 0.3 + torch.tensor([0, 0, 1.0], dtype=F64), dim=-1)
    view = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64) * 0.2 + torch.tensor([0, 0, 1.0], dtype=F64), dim=-1)
    r = 2 * (nrm * view).sum(-1, keepdim=True) * nrm - view
    a = torch.nn.functional.normalize(torch.linalg.cross(r, torch.randn(n, 3, generator=g, dtype=F64)), dim=-1)
    b = torch.linalg.cross(r, a)
    su2 = 0.005 + 0.05 * torch.rand(n, generator=g, dtype=F64)
    sv2 = su2 * torch.rand(n, generator=g, dtype=F64)
    outer = lambda p, q: p[:, :, None] * q[:, None, :]  # noqa: E731
    k2 = 1 - su2 - sv2
    m2 = su2[:, None, None] * outer(a, a) + sv2[:, None, None] * outer(b, b) + k2[:, None, None] * outer(r, r)
    spec = responses_from_moments(ps, torch.ones(n, dtype=F64), k2.sqrt()[:, None] * r, m2)  # (n, P)
    eye = torch.eye(3, dtype=F64)
    diff = responses_from_moments(ps, torch.ones(n, dtype=F64), 2 / 3 * nrm, 0.25 * (eye + outer(nrm, nrm)))
    gains = torch.tensor([0.9, 0.6, 0.4], dtype=F64)[:channels]
    S = (0.3 * spec.T[:, None, :] * gains[:, None]).reshape(1, len(ps), channels, 1, n).to(dtype)
    D = (0.5 * diff.T[:, None, :] * gains[:, None]).reshape(1, len(ps), channels, 1, n).to(dtype)
    return S, D, view.T.reshape(1, 3, 1, n).to(dtype)


def test_fused_operator_equals_per_channel_solve():
    ps = PatternSet.from_specs(SH_9)
    solver = MomentSolver(ps)
    S, _, _ = _random_lobes(ps, 50)
    x = solver.unknowns(S)  # (1, C, 1, n, 9), the per-channel einsum solve
    w = torch.tensor([0.2126, 0.7152, 0.0722], dtype=F64)
    fused = apply_operator(channel_operator(solver.operator, w.tolist()), S.reshape(1, 27, -1))  # (1, 9, n)
    ref = (x[0, :, 0] * w[:, None, None]).sum(0).T
    torch.testing.assert_close(fused[0], ref, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("names,method", [(SH_9, "full"), (PAPER_ISOTROPIC_7, "isotropic"), (LIMITED_7, "limited")])
def test_blocks_and_worker_threads_change_nothing(names, method):
    ps = PatternSet.from_specs(names)
    S, D, V = _random_lobes(ps, 3000, dtype=torch.float32)
    est = Estimator(ps, method)
    est.block_pixels = 0
    with torch.inference_mode():
        one = est(S, D, V)
        est.block_pixels = 256  # 12 blocks on the worker pool
        torch.set_num_threads(2)
        many = est(S, D, V)
    assert one.keys() == many.keys()
    for k in one:
        assert torch.equal(one[k], many[k]), k


def test_incidence_frame_is_orthonormal_and_orthogonal_to_the_mirror_direction():
    g = torch.Generator().manual_seed(1)
    n = torch.nn.functional.normalize(torch.randn(500, 3, generator=g, dtype=F64) + torch.tensor([0, 0, 2.0], dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(500, 3, generator=g, dtype=F64) + torch.tensor([0, 0, 2.0], dtype=F64), dim=-1)
    v[0] = n[0]  # exactly normal view: the Duff basis stands in
    f = incidence_frame(n, v)
    r = 2 * (v * n).sum(-1, keepdim=True) * n - v
    for a, b in (("p", "q"), ("w1", "q")):
        torch.testing.assert_close((f[a] * f[b]).sum(-1), torch.zeros(500, dtype=F64), atol=1e-14, rtol=0)
    for k in ("p", "q", "w1"):
        torch.testing.assert_close(f[k].norm(dim=-1), torch.ones(500, dtype=F64), atol=1e-14, rtol=0)
    torch.testing.assert_close((f["p"] * n).sum(-1), torch.zeros(500, dtype=F64), atol=1e-14, rtol=0)
    torch.testing.assert_close((f["w1"] * r).sum(-1), torch.zeros(500, dtype=F64), atol=1e-14, rtol=0)
    torch.testing.assert_close((f["q"] * r).sum(-1), torch.zeros(500, dtype=F64), atol=1e-14, rtol=0)


def test_halfvector_tangent_is_the_dense_pullback():
    # independent construction: J maps surface tilts (p, q) to mirror-direction changes, expressed in
    # (w1, q) by explicit dot products; the half-vector covariance is J^-1 S J^-T, eigen-decomposed densely
    g = torch.Generator().manual_seed(2)
    n = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=F64) * 0.3 + torch.tensor([0, 0, 1.0], dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=F64) * 0.5 + torch.tensor([0, 0, 1.0], dtype=F64), dim=-1)
    f = incidence_frame(n, v)
    A = torch.rand(200, 2, 2, generator=g, dtype=F64)
    S = A @ A.transpose(1, 2) + 0.01 * torch.eye(2, dtype=F64)
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    t = halfvector_tangent(a, b, c, f)
    vn = (v * n).sum(-1, keepdim=True)

    def L(u):
        return 2 * vn * u + 2 * (v * u).sum(-1, keepdim=True) * n

    J = torch.stack([torch.stack([(f["w1"] * L(f[i])).sum(-1) for i in ("p", "q")], -1),
                     torch.stack([(f["q"] * L(f[i])).sum(-1) for i in ("p", "q")], -1)], -2)
    Ji = torch.linalg.inv(J)
    Sh = Ji @ S @ Ji.transpose(1, 2)
    _, vec = torch.linalg.eigh(Sh)
    major = vec[:, 0, 1:2] * f["p"] + vec[:, 1, 1:2] * f["q"]
    torch.testing.assert_close((t * major).sum(-1).abs(), torch.ones(200, dtype=F64), atol=1e-10, rtol=0)
    # at normal view the pull-back is the projection of the w-space axis
    f0 = incidence_frame(n, n)
    l1, l2, ct, st = eig2x2_symmetric(a, b, c)
    axis = ct[:, None] * f0["w1"] + st[:, None] * f0["q"]
    proj, _ = surface_tangent(axis, n)
    torch.testing.assert_close((halfvector_tangent(a, b, c, f0) * proj).sum(-1).abs(), torch.ones(200, dtype=F64),
                               atol=1e-12, rtol=0)


def test_principal_axis_matches_the_eigensolve():
    g = torch.Generator().manual_seed(3)
    a, b, c = (torch.randn(300, generator=g, dtype=F64) for _ in range(3))
    _, _, ct, st = eig2x2_symmetric(a, b, c)
    pc, ps_ = principal_axis_2x2(a, b, c)
    assert torch.equal(pc, ct) and torch.equal(ps_, st)


def test_project_2x2_packed_equals_matrix_form():
    g = torch.Generator().manual_seed(4)
    M = torch.randn(100, 3, 3, generator=g, dtype=F64)
    M = M + M.transpose(1, 2)
    e1, e2 = torch.randn(100, 3, generator=g, dtype=F64), torch.randn(100, 3, generator=g, dtype=F64)
    packed = (M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], M[:, 0, 1], M[:, 0, 2], M[:, 1, 2])
    ref = ((e1[:, None] @ M @ e1[:, :, None]).flatten(), (e2[:, None] @ M @ e1[:, :, None]).flatten(),
           (e2[:, None] @ M @ e2[:, :, None]).flatten())
    for got_m, got_p, want in zip(project_2x2(M, e1, e2), project_2x2(packed, tuple(e1.T), tuple(e2.T)), ref):
        torch.testing.assert_close(got_m, want, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(got_p, want, rtol=1e-12, atol=1e-14)


def test_validity_flags_and_primary_reason():
    m0 = torch.tensor([0.5, 0.0, 1e-8, 0.5, 0.5, 0.5])
    cos_view = torch.tensor([1.0, 1.0, 1.0, 0.0, 1.0, 1.0])
    minor = torch.tensor([0.01, 0.01, 0.01, 0.01, -0.1, 0.0])
    f = validity_flags(m0, cos_view, minor, min_signal=1e-6, min_cos_view=math.cos(math.radians(89)), min_variance=0.0)
    assert f.tolist() == [0, Reason.NONPOSITIVE_M0, Reason.NO_SIGNAL, Reason.BELOW_HORIZON,
                          Reason.NEGATIVE_VARIANCE, Reason.UNRESOLVED_VARIANCE]
    every = torch.tensor([sum(int(r) for r in Reason)], dtype=torch.int32)
    assert int(primary_reason(every)) == int(REASON_PRIORITY[0])
    assert set(REASON_PRIORITY) == set(Reason)  # every flag has a place in the order


def test_map_in_workers_keeps_order_mode_and_errors():
    seen = set()

    def f(x):
        seen.add(threading.current_thread().name)
        assert torch.get_num_threads() == 1 or threading.current_thread() is threading.main_thread()
        return x * x, torch.is_inference_mode_enabled()

    torch.set_num_threads(1)
    torch.set_num_threads(2)  # the caller's own setting, which must survive the workers' single thread
    with torch.inference_mode():
        out = map_in_workers(f, range(20), threads=2)
    assert torch.get_num_threads() == 2
    assert [o[0] for o in out] == [x * x for x in range(20)] and all(o[1] for o in out)
    assert any(name.startswith("roughtorch-worker") for name in seen)
    with pytest.raises(ZeroDivisionError):
        map_in_workers(lambda x: 1 / x, [1, 0, 2], threads=2)
    assert map_in_workers(f, [3], threads=1)[0][0] == 9


@pytest.mark.parametrize("names", [SH_9, PAPER_ISOTROPIC_7, LIMITED_7])
def test_non_finite_responses_flag_exactly_their_pixels(names):
    """The finiteness check reads the solved rows (``estimator._all_finite``): a NaN or +-Inf in any one
    response of any pixel, in blocks of the production size and in the single-block path, flags exactly
    those pixels as INVALID_INPUT, and every output stays finite.  (A set without a diffuse solve, LIMITED_7,
    does not read the diffuse responses, so their values do not matter.)"""
    est = Estimator(names)
    P, C, side = len(names), 3, 200  # 40 000 pixels: one full 32k block and a partial one
    g = torch.Generator().manual_seed(3)
    spec = torch.rand(1, P, C, side, side, generator=g) + 0.1
    diff = torch.rand(1, P, C, side, side, generator=g) + 0.1
    view = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, side, side)
    bad = torch.zeros(side * side, dtype=torch.bool)
    idx = torch.randperm(side * side, generator=g)[:60]
    for i, k in enumerate(idx.tolist()):
        which = spec if i % 2 == 0 else diff
        p, c = i % P, (i // P) % C
        which.view(1, P, C, -1)[0, p, c, k] = (float("nan"), float("inf"), -float("inf"))[i % 3]
        bad[k] |= which is spec or est.diffuse_solver is not None  # unused diffuse responses are ignored
    for block in (Estimator(names).block_pixels, 0):
        est.block_pixels = block
        out = est(spec, diff, view)
        flagged = (out["reason"].reshape(-1) & int(Reason.INVALID_INPUT)) != 0
        assert torch.equal(flagged, bad), block
        for k, t in out.items():
            if t.is_floating_point():
                assert torch.isfinite(t).all(), (k, block)


def _small_sphere_inputs(side: int = 40):
    ps = PatternSet.from_specs(SH_9)
    t = torch.linspace(-0.9, 0.9, side, dtype=torch.float64)
    y, x = torch.meshgrid(-t, t, indexing="ij")
    n = torch.stack([x, y, torch.sqrt((1 - x * x - y * y).clamp_min(0.05))], -1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    r = 2 * (n @ v)[..., None] * n - v
    eye = torch.eye(3, dtype=torch.float64)
    a = torch.linalg.cross(r, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(r))
    a = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    b = torch.linalg.cross(r, a)
    outer = lambda p, q: p[..., :, None] * q[..., None, :]  # noqa: E731
    m2 = 0.04 * outer(a, a) + 0.01 * outer(b, b) + 0.95 * outer(r, r)  # anisotropic: the axis is defined
    spec = responses_from_moments(ps, torch.ones_like(x), 0.95 ** 0.5 * r, m2).permute(2, 0, 1)[:, None]
    diff = responses_from_moments(ps, torch.ones_like(x), (2 / 3) * n, 0.25 * (eye + n[..., :, None] * n[..., None, :]))
    diff = diff.permute(2, 0, 1)[:, None]
    gains = torch.tensor([0.9, 0.7, 0.5], dtype=torch.float64)[:, None, None]
    S, D = (0.3 * spec * gains).float()[None], (0.5 * diff * gains).float()[None]
    view = v.float().reshape(1, 3, 1, 1).expand(1, 3, side, side)
    return S, D, view


def test_compiled_blocks_match_eager():
    """Estimator.compile_blocks(): the full-size blocks run through torch.compile (inductor), the last one
    eagerly; the maps agree with eager to float32 round-off of fused multiply-adds (measured <= 3e-6 on
    unit vectors and roughness; 1e-5 is the bound), the flags exactly."""
    S, D, V = _small_sphere_inputs()
    est = Estimator(SH_9)
    est.block_pixels = 512  # 1600 pixels: three compiled blocks and a partial eager one
    ref = est(S, D, V)
    with torch.inference_mode():
        out = est.compile_blocks()(S, D, V)
    assert est._compiled is not None  # it compiled (no fallback)
    for k, t in ref.items():
        if t.is_floating_point():
            torch.testing.assert_close(out[k], t, rtol=1e-5, atol=1e-5, msg=k)
        else:
            assert torch.equal(out[k], t), k
    est.compile_blocks(False)
    assert est._compiled is None


def test_compiled_blocks_compile_once_more_for_other_tile_sizes():
    """A fit's tiles differ in size at the image's edges, and so do the strides of their blocks (slices of
    a tile's rows). Inductor compiles a second time with those strides dynamic, and then never again
    (``dynamic=False`` compiled once per tile size: four times for a 24 MP fit at ``--tile 1024``, 2-17 s
    each). The maps of every size agree with eager to the bound of
    :func:`test_compiled_blocks_match_eager`."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()  # what earlier compiles of the same code learnt about its shapes is forgotten
    S, D, V = _small_sphere_inputs()
    est = Estimator(SH_9)
    est.block_pixels = 256
    est.compile_blocks()
    graphs = []
    with torch.inference_mode():
        for h, w in ((40, 40), (40, 32), (24, 40), (36, 36)):  # 1600, 1280, 960 and 1296 pixels
            s, d, v = (t[..., :h, :w].contiguous() for t in (S, D, V))
            before = counters["frames"]["ok"]
            out = est(s, d, v)
            graphs.append(counters["frames"]["ok"] - before)
            ref = Estimator(SH_9)(s, d, v)
            for k, t in ref.items():
                if t.is_floating_point():
                    torch.testing.assert_close(out[k], t, rtol=1e-5, atol=1e-5, msg=f"{(h, w)} {k}")
                else:
                    assert torch.equal(out[k], t), (h, w, k)
    assert est._compiled is not None and graphs[0] > 0 and graphs[1] > 0 and graphs[2:] == [0, 0], graphs


def test_compiled_blocks_fall_back_to_eager_with_a_warning(no_compiler):
    """A failing compile (no C++ toolchain) warns once and the estimator stays eager, same maps."""
    S, D, V = _small_sphere_inputs(20)
    est = Estimator(SH_9)
    est.block_pixels = 128
    ref = est(S, D, V)
    est.compile_blocks()
    with pytest.warns(RuntimeWarning, match="torch.compile failed .*no compiler.*running eagerly"):
        out = est(S, D, V)
    assert est._compiled is None
    for k, t in ref.items():
        assert torch.equal(out[k], t), k


def test_out_maps_are_filled_and_returned():
    """``forward(out=...)``: the given preallocated maps are filled in place (every block, blocked CPU path
    and the one-block path) with exactly the values of a fresh call, and are the returned tensors."""
    S, D, V = _small_sphere_inputs()
    est = Estimator(SH_9)
    for block in (512, 0):  # blocks of 512 pixels (three full and a partial one), or one block
        est.block_pixels = block
        ref = est(S, D, V)
        out = {k: torch.full_like(ref[k], 7) for k in ("roughness", "reason", "diffuse_normals", "mask")}
        got = est(S, D, V, out=out)
        for k, t in ref.items():
            assert torch.equal(got[k], t), (block, k)
        for k, t in out.items():
            assert got[k] is t and torch.equal(t, ref[k]), (block, k)


def test_out_maps_compiled_blocks():
    """The compiled blocks store straight into given outputs; same maps as eager to the bound of
    :func:`test_compiled_blocks_match_eager` (fused multiply-adds), flags exactly."""
    S, D, V = _small_sphere_inputs()
    est = Estimator(SH_9)
    est.block_pixels = 512
    ref = est(S, D, V)
    out = {k: torch.full_like(t, 7) for k, t in ref.items() if k in ("roughness", "tangent", "reason")}
    with torch.inference_mode():
        got = est.compile_blocks()(S, D, V, out=out)
    assert est._compiled is not None
    for k, t in ref.items():
        if t.is_floating_point():
            torch.testing.assert_close(got[k], t, rtol=1e-5, atol=1e-5, msg=k)
        else:
            assert torch.equal(got[k], t), k
    assert all(got[k] is t for k, t in out.items())


@pytest.mark.parametrize("bad, match", [
    ({"roughness": torch.zeros(1, 3, 40, 40)}, r"out\['roughness'\]: expected a contiguous \(1, 2, 40, 40\) torch.float32"),
    ({"reason": torch.zeros(1, 1, 40, 40)}, r"out\['reason'\]: expected .* torch.int32 .* got \(1, 1, 40, 40\) torch.float32"),
    ({"mask": torch.zeros(1, 1, 40, 80)[..., ::2]}, r"out\['mask'\].*not contiguous"),
    ({"albedo": torch.zeros(1, 3, 40, 40)}, r"out: 'albedo' is not a map of the estimator"),
])
def test_out_maps_are_checked(bad, match):
    S, D, V = _small_sphere_inputs()
    with pytest.raises(ShapeError, match=match):
        Estimator(SH_9)(S, D, V, out=bad)


def test_out_diffuse_maps_without_diffuse_responses_are_zeroed():
    """Without diffuse responses the diffuse maps are 0, also when given as outputs (so that a caller can
    pass every map of one call as ``out`` of the next)."""
    S, _, V = _small_sphere_inputs()
    est = Estimator(SH_9)
    out = {k: torch.full_like(t, 7) for k, t in est(S, None, V).items()}
    got = est(S, None, V, out=out)
    assert got["diffuse_normals"] is out["diffuse_normals"] and not out["diffuse_albedo"].any()


def test_a_fit_does_not_import_torch_onnx():
    """The per-pixel path asks whether it runs under an ONNX export only once ``torch.onnx`` is imported
    (``statistics.exporting``): a fit that exports nothing never imports it (20-80 ms per fit before)."""
    import subprocess
    import sys

    code = ("import sys; from roughtorch.sim import example_capture; from roughtorch.pipeline import fit_capture; "
            "fit_capture(example_capture().parent); print('torch.onnx' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False"


@pytest.mark.parametrize("dynamo", [True, False])  # roughtorch's exports use dynamo=True
def test_exporting_is_seen_inside_an_onnx_export(tmp_path, dynamo):
    """...and under an export it is True (the exported graph takes the export forms of ``step``)."""
    pytest.importorskip("onnx")
    from roughtorch.statistics import exporting

    seen = []

    class Probe(torch.nn.Module):
        def forward(self, x):
            seen.append(exporting())
            return x + 1

    torch.onnx.export(Probe(), (torch.zeros(2),), str(tmp_path / "p.onnx"), dynamo=dynamo)
    assert seen and all(seen) and not exporting()


def test_workspace_buffer_made_in_inference_mode_serves_no_grad_callers():
    """A worker's buffer first taken under ``torch.inference_mode`` (an inference tensor) is replaced when the
    same thread asks for it under ``no_grad`` only, where writing an inference tensor is an error."""
    from roughtorch.threads import Workspace

    work = Workspace()
    like = torch.zeros(1)
    with torch.inference_mode():
        a = work.take("h", (4,), like)
        torch.mul(torch.ones(4), 2.0, out=a)
        assert a.is_inference()
    with torch.no_grad():
        b = work.take("h", (4,), like)
        torch.mul(torch.ones(4), 3.0, out=b)  # raised "Inplace update to inference tensor" before
        assert not b.is_inference() and b.tolist() == [3.0] * 4
        assert work.take("h", (2,), like).data_ptr() == b.data_ptr()  # kept from now on
    with torch.inference_mode():  # a normal tensor may be written in inference mode: kept
        assert work.take("h", (4,), like).data_ptr() == b.data_ptr()


@pytest.mark.parametrize("names,method", [(SH_9, "full"), (PAPER_ISOTROPIC_7, "isotropic"), (LIMITED_7, "limited")])
def test_exposure_scaling_scales_the_albedos_and_changes_nothing_else(names, method):
    """Responses are linear in the images and every statistic is homogeneous of degree 0 in the moments, so
    an exposure of ``2^k`` (exact in binary floating point) must scale the albedo maps by exactly ``2^k`` and
    leave every other map, the mask and every flag bit-identical.  A threshold or guard that mixes an
    absolute constant into scaled quantities would break it.  The range is bounded by the documented
    absolute floors (``min_signal`` 1e-6 and a unit-vector length of float32 epsilon, in image units) and
    by float32's range for the diffuse first moment's squared length (``|M1| < 2^64``); these responses
    (0.1-0.5) stay inside it from ``2^-16`` to ``2^63``.  The cone estimator (LCD, dome), whose diffuse solve
    runs in float64, the same up to ``2^100``."""
    from roughtorch.cone_fit import ConeEstimator

    ps = PatternSet.from_specs(names)
    S, D, V = _random_lobes(ps, 1000, dtype=torch.float32)
    ests = [(Estimator(ps, method), (-16, -8, 8, 30, 63))]
    if method == "limited":
        ests.append((ConeEstimator(names, "limited", (0.0, 0.0, 1.0), math.radians(50.0)), (-16, 30, 63, 100)))
    for est, powers in ests:
        with torch.inference_mode():
            ref = est(S, D, V)
            assert float(ref["mask"].mean()) > 0.4, type(est).__name__  # mostly valid: the test means something
            for k in powers:
                s = 2.0 ** k
                out = est(S * s, D * s, V)
                assert out.keys() == ref.keys()
                for key, t in out.items():
                    want = ref[key] * s if key in ("specular_albedo", "diffuse_albedo") else ref[key]
                    assert torch.equal(t, want), (type(est).__name__, k, key)
