"""Standard errors of the estimator's maps (steps 5-6 of ``docs/uncertainty.md``).

``Var(f) = g^T Cov(x) g`` for the gradient ``g`` (:mod:`.jacobians`) of each output ``f`` with respect to the
unknowns ``x = A+ z``, evaluated without forming ``Cov(x)``: ``h = A+^T g`` (one batched matrix product for all
pixels) and ``Var(f) = sum_p h_p^2 Var(z_p) + (g . A+ 1)^2 Var(common)``.  Pixel rows ``(B, K, N)`` inside,
``(B, C, H, W)`` at the boundaries.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..errors import RoughtorchError, ShapeError
from ..estimator import Estimator, channel_weights, full_statistics, select_weights
from ..moments import channel_operator
from ..statistics import cross, finite_or_zero, safe_normalize
from ..threads import (
    Workspace,
    block_pixels,
    compile_block,
    cpu_inference,
    map_in_workers,
)
from .jacobians import (
    autodiff_jacobian,
    full_gradients,
    isotropic_gradients,
    limited_gradients,
    normal_variance,
)
from .split import rice_factors
from .variances import common_row, covariance_rows

__all__ = ["TANGENT_CAP_DEG", "UNCERTAINTY_CHANNELS", "UNCERTAINTY_UNITS", "StandardErrors", "covariance_from_responses",
           "covariance_operators", "estimate_with_errors", "gradient_variance", "output_names", "quadratic_forms",
           "response_covariance_operators", "standard_errors"]

UNCERTAINTY_CHANNELS: tuple[str, ...] = ("sigma_u", "sigma_v", "specular_normal_deg", "tangent_deg",
                                         "specular_albedo", "diffuse_normal_deg", "diffuse_albedo")
"""Channels of ``uncertainty.exr`` (capture spec), in order."""

UNCERTAINTY_UNITS: dict[str, str] = {"sigma_u": "roughness", "sigma_v": "roughness", "specular_normal_deg": "degrees",
                                     "tangent_deg": "degrees", "specular_albedo": "relative",
                                     "diffuse_normal_deg": "degrees", "diffuse_albedo": "relative"}
"""Units of the channels (the report's ``uncertainty.units``)."""

TANGENT_CAP_DEG = 90.0 / math.sqrt(3.0)
"""Largest reported ``tangent_deg``: the standard deviation of a uniformly random axis angle in (-90, 90]."""

_DEG = 180.0 / math.pi


def gradient_variance(G: Tensor, op: Tensor, var: Tensor, common: Tensor | None,
                      pairs: Sequence[tuple[int, int]] = (), select=None, *,
                      workspace: Workspace | None = None) -> Tensor:
    """``g^T A+ Sigma A+^T g`` per pixel for gradient rows ``G (B, k, K, N)`` (``docs/uncertainty.md``, step 5).

    ``op (K, P)``, or ``(s, K, P)`` with ``select`` mapping the ``s`` per-operator ``h = op^T g`` tensors
    ``(B, k, P, N)`` to each pixel's own (the limited method's sub-solves); ``var (B, P, N)``; ``common (B, N)`` or None.  Returns
    ``(B, k + len(pairs), N)``: the ``k`` variances, then the covariances ``g_i^T Cov g_j`` of the row ``pairs``.
    ``workspace`` (:class:`~roughtorch.threads.Workspace`, eager CPU inference only): the ``(B, k, P, N)``
    temporaries go into its reused buffers instead of fresh memory.

    Examples:
        >>> G = torch.tensor([1.0, 2.0]).reshape(1, 1, 2, 1)  # (B, k=1, K=2, N=1): g = (1, 2)
        >>> op = torch.eye(2)  # A+ = I (K = P = 2)
        >>> var = torch.tensor([0.5, 0.25]).reshape(1, 2, 1)
        >>> gradient_variance(G, op, var, None).flatten().tolist()  # 1 * 0.5 + 4 * 0.25
        [1.5]
        >>> gradient_variance(G, op, var, torch.tensor([[0.1]])).flatten().tolist()  # + (1 + 2)^2 * 0.1
        [2.4000000953674316]
    """
    take = (lambda name, shape: None) if workspace is None else (lambda name, shape: workspace.take(name, shape, G))
    B, k, _, N = G.shape
    if select is None:
        P = op.shape[1]  # (B, k, P, N): one batched product for all pixels
        h = torch.matmul(op.transpose(0, 1), G, out=take("h", (B, k, P, N)))
    else:  # every sub-solve's operator in one product, then each pixel's own rows
        s_, K, P = op.shape
        hs = torch.matmul(op.transpose(1, 2).reshape(s_ * P, K), G, out=take("hs", (B, k, s_ * P, N)))  # (B, k, s P, N)
        h = select(list(hs.unflatten(2, (s_, P)).unbind(2)))
    hv = torch.mul(h, var[:, None], out=take("hv", (B, k, P, N)))
    pair = [(h[:, i] * hv[:, j]).sum(1) for i, j in pairs]  # before hv becomes h * hv
    gc = None if common is None else h.sum(2)  # (B, k, N): g . A+ 1 = sum_p (A+^T g)_p
    out = (hv.mul_(h) if workspace is not None else h * hv).sum(2)
    if pairs:
        out = torch.cat([out, torch.stack(pair, 1)], 1)
    if common is not None:
        gcc = torch.cat([gc, torch.stack([gc[:, j] for _, j in pairs], 1)], 1) if pairs else gc
        gci = torch.cat([gc, torch.stack([gc[:, i] for i, _ in pairs], 1)], 1) if pairs else gc
        out = out + gci * gcc * common[:, None]
    return out


def output_names(method: str, has_diffuse: bool) -> tuple[str, ...]:
    """The uncertainty channels a method estimates (spec: a quantity the method does not estimate is absent).

    Examples:
        >>> output_names("full", True)
        ('sigma_u', 'sigma_v', 'specular_normal_deg', 'tangent_deg', 'specular_albedo', 'diffuse_normal_deg', 'diffuse_albedo')
        >>> output_names("isotropic", False)  # no tangent, no diffuse
        ('sigma_u', 'sigma_v', 'specular_normal_deg', 'specular_albedo')
    """
    names = [c for c in UNCERTAINTY_CHANNELS if (method == "full" or c != "tangent_deg")]
    return tuple(c for c in names if has_diffuse or not c.startswith("diffuse"))


def quadratic_forms(G: Tensor, C: Tensor, K: int, pairs: Sequence[tuple[int, int]] = ()) -> Tensor:
    """``g^T Cov(x) g`` per pixel, ``Cov(x)`` given by its distinct entries (:func:`.covariance_rows` order).

    ``G (B, k, Kg, N)``: gradient rows over the first ``Kg`` of ``K`` unknowns (a row that depends on the
    first ``Kg`` only needs no zeros for the rest); ``C (B, K (K + 1) / 2, N)``.  Returns
    ``(B, k + len(pairs), N)``: the ``k`` variances, then the covariances ``g_i^T Cov g_j`` of the row
    ``pairs``.  ``Cov g`` is accumulated over the ``Kg`` columns (``Kg`` products of ``(B, k, Kg, N)``).

    Examples:
        >>> G = torch.tensor([1.0, 2.0], dtype=torch.float64).reshape(1, 1, 2, 1)  # (B, k=1, Kg=2, N=1): g = (1, 2)
        >>> C = torch.tensor([0.5, 0.1, 0.25], dtype=torch.float64).reshape(1, 3, 1)  # [[0.5, 0.1], [0.1, 0.25]]
        >>> round(quadratic_forms(G, C, 2).item(), 12)  # 0.5 + 2 * 2 * 0.1 + 4 * 0.25
        1.9
    """
    B, _, Kg, N = G.shape
    idx = _full_index(K, Kg, C.device)
    Cf = C.index_select(1, idx).view(B, Kg, Kg, N)
    CG = Cf[:, None, :, 0] * G[:, :, None, 0]
    for j in range(1, Kg):
        CG = CG + Cf[:, None, :, j] * G[:, :, None, j]
    out = (G * CG).sum(2)
    if pairs:
        out = torch.cat([out, torch.stack([(G[:, i] * CG[:, j]).sum(1) for i, j in pairs], 1)], 1)
    return out


def _full_index(K: int, Kg: int, device) -> Tensor:
    """Index of entry ``(i, j)`` (``i, j < Kg``) in the ``K (K + 1) / 2`` upper-triangle entries, row-major."""
    return torch.tensor(_full_index_list(int(K), int(Kg)), device=device)


@functools.cache
def _full_index_list(K: int, Kg: int) -> tuple[int, ...]:
    pos = {}
    pairs = [(a, b) for a in range(K) for b in range(a, K)]  # torch.triu_indices order
    for e, (i, j) in enumerate(pairs):
        pos[(i, j)] = pos[(j, i)] = e
    return tuple(pos[(i, j)] for i in range(Kg) for j in range(Kg))


def _albedo_row(operator: Tensor, mixing: Tensor | None) -> Tensor:
    """Covariance rows of ``M0 = x_3 + x_4 + x_5`` of ``x = A+ W s``: ``(1, L)`` float64 ``f_l^2``."""
    f = operator.to(torch.float64)[3:6].sum(0, keepdim=True)
    return (f if mixing is None else f @ mixing.to(f)) ** 2


def covariance_operators(estimator: Estimator, channels: int, mixing: Tensor | None = None,
                         diffuse: bool = True) -> dict[str, Tensor | None]:
    """The fixed rows that turn source variances into the unknowns' covariance entries (one matrix product).

    With ``L`` sources (``mixing W (P, L)``: OLAT synthesis weights; default the ``P`` responses) and
    per-channel variances laid out ``(B, L * C, N)``, common-mode variances ``(B, C, N)``:

    - ``specular (E, L * C)``: the ``45`` luminance covariance entries of the main solve's unknowns
      (``limited`` with ``gradients="select"``: of each of the 4 sub-solves, ``4 * 45``), then ``Var(M0)``
      of the main solve (the albedo's);
    - ``specular_common (E, C)``: the same for a unit common term (direction ``W 1``);
    - ``diffuse (10, L * C)``, ``diffuse_common (10, C)``: the entries of the diffuse
      ``(M1_x, M1_y, M1_z, M0)`` (None without diffuse moments or ``diffuse=False``).

    Luminance weights ``w_c`` enter squared (channels independent).  float64.

    Examples:
        >>> from roughtorch.patterns import SH_9
        >>> ops = covariance_operators(Estimator(SH_9), 3)
        >>> tuple(ops["specular"].shape), tuple(ops["specular_common"].shape), tuple(ops["diffuse"].shape)
        ((46, 27), (46, 3), (10, 27))
    """
    w2 = [c * c for c in channel_weights(channels)]
    op = estimator.solver.operator.to(torch.float64)
    main = (estimator.select_ops.to(torch.float64)
            if estimator.method == "limited" and estimator.gradients == "select" else op[None])
    L = op.shape[1] if mixing is None else mixing.shape[1]
    mix = None if mixing is None else mixing.to(torch.float64)
    rows = torch.cat([covariance_rows(main, mix).reshape(-1, L), _albedo_row(op, mix)])
    G1 = (main if mix is None else torch.matmul(main, mix)).sum(-1)  # (s, K): A+ W 1
    a0 = (op[3:6].sum(0) if mix is None else op[3:6].sum(0) @ mix).sum()
    i, j = torch.triu_indices(G1.shape[-1], G1.shape[-1])
    crow = torch.cat([(G1[:, i] * G1[:, j]).reshape(-1), (a0 * a0).reshape(1)])
    out: dict[str, Tensor | None] = {"specular": channel_operator(rows, w2),
                                     "specular_common": crow[:, None] * torch.tensor(w2, dtype=torch.float64)}
    out["diffuse"] = out["diffuse_common"] = None
    if diffuse and estimator.diffuse_solver is not None:
        d = estimator.diffuse_solver.operator.to(torch.float64)
        d4 = torch.cat([d[0:3], d[3:6].sum(0, keepdim=True)])  # (4, P): M1_x, M1_y, M1_z, M0
        out["diffuse"] = channel_operator(covariance_rows(d4, mix), w2)
        out["diffuse_common"] = common_row(d4, mix)[:, None] * torch.tensor(w2, dtype=torch.float64)
    return out


def response_covariance_operators(patterns: int, channels: int, mixing: Tensor) -> dict[str, Tensor]:
    """The fixed rows that turn source variances into the luminance responses' covariance entries.

    With the responses ``z = W s`` of ``L`` independent sources (``mixing W (P, L)``, OLAT: the LED images),
    per-channel source variances laid out ``(B, L * C, N)`` and channels independent, the luminance responses
    ``Y_p = sum_c w_c z_pc`` have ``Cov(Y_p, Y_q) = sum_l W_pl W_ql sum_c w_c^2 var_lc``: ``rows (T, L * C)``
    with ``T = P (P + 1) / 2`` entries in :func:`torch.triu_indices` order, and ``common (T, C)`` the same for a
    unit term common to every source (the dark frame: direction ``W 1``).  float64.  What the cone's
    response-space rows (:mod:`.cone`) need of an OLAT capture, where the responses are correlated.

    Example:
        >>> ops = response_covariance_operators(2, 1, torch.tensor([[1.0, 1.0], [0.0, 1.0]]))  # z0 = s0 + s1, z1 = s1
        >>> ops["rows"].tolist()  # Var(z0) = v0 + v1, Cov(z0, z1) = v1, Var(z1) = v1
        [[1.0, 1.0], [0.0, 1.0], [0.0, 1.0]]
    """
    w2 = [c * c for c in channel_weights(channels)]
    eye = torch.eye(int(patterns), dtype=torch.float64)
    mix = mixing.to(torch.float64)
    return {"rows": channel_operator(covariance_rows(eye, mix), w2),
            "common": common_row(eye, mix)[:, None] * torch.tensor(w2, dtype=torch.float64)}


def covariance_from_responses(estimator: Estimator, R: Tensor, diffuse: bool = False) -> Tensor:
    """The unknowns' covariance entries (:func:`covariance_operators` layout, luminance) of the luminance
    responses' covariance entries ``R (B, P (P + 1) / 2, N)`` (:func:`response_covariance_operators` order):
    ``Cov(x) = A+ R A+^T`` of the main solve (``limited`` with ``gradients="select"``: of each of the 4
    sub-solves), then ``Var(M0)``; ``diffuse=True``: ``R`` of the diffuse responses and the 10 entries of the
    diffuse solve's ``(M1_x, M1_y, M1_z, M0)``.  Returns ``(B, E, N)`` in ``R``'s dtype.

    Example:
        >>> from roughtorch.patterns import SH_9
        >>> est = Estimator(SH_9)
        >>> i, j = torch.triu_indices(9, 9)
        >>> R = torch.eye(9, dtype=torch.float64)[i, j][None, :, None]  # independent unit-variance responses
        >>> E = covariance_from_responses(est, R)
        >>> op = est.solver.operator
        >>> E.shape, torch.allclose(E[0, :45, 0], (op @ op.T)[i, j])
        (torch.Size([1, 46, 1]), True)
    """
    B, T, N = R.shape
    if diffuse:
        if estimator.diffuse_solver is None:
            raise RoughtorchError("covariance_from_responses: the estimator has no diffuse solve")
        d = estimator.diffuse_solver.operator.to(R)
        op = main = torch.cat([d[0:3], d[3:6].sum(0, keepdim=True)])[None]  # (1, 4, P): M1_x, M1_y, M1_z, M0
    else:
        op = estimator.solver.operator.to(R)
        main = (estimator.select_ops.to(R) if estimator.method == "limited" and estimator.gradients == "select"
                else op[None])  # (s, K, P)
    P = op.shape[-1]
    if T != P * (P + 1) // 2:
        raise ShapeError(f"response covariance: expected {P * (P + 1) // 2} entries for {P} responses, got {T}")
    Rf = R.index_select(1, _full_index(P, P, R.device)).view(B, P, P, N)
    AR = torch.einsum("skp,bpqn->bskqn", main, Rf)
    C = torch.einsum("bskqn,sjq->bskjn", AR, main)  # (B, s, K, K, N)
    i, j = torch.triu_indices(main.shape[1], main.shape[1], device=R.device)
    if diffuse:
        return C[:, 0, i, j]
    f = op[3:6].sum(0)  # M0 of the main solve
    m0 = torch.einsum("p,bpqn,q->bn", f, Rf, f)
    return torch.cat([C[:, :, i, j].reshape(B, -1, N), m0[:, None]], 1)


# long: shape checks and the block loop over pixel rows; 37-line docstring with an Example
def standard_errors(
    estimator: Estimator,
    specular: Tensor,
    diffuse: Tensor | None,
    view: Tensor,
    var_specular: Tensor | None,
    var_diffuse: Tensor | None = None,
    common_specular: Tensor | None = None,
    common_diffuse: Tensor | None = None,
    *,
    rice: bool = True,
    mixing: Tensor | None = None,
    covariance: tuple[Tensor, Tensor | None] | None = None,
) -> dict[str, Tensor]:
    """Per-pixel standard errors of the estimator's maps (``docs/uncertainty.md``).

    Args:
        estimator: the :class:`~roughtorch.estimator.Estimator` that makes the maps.
        specular, diffuse: responses ``(B, P, C, H, W)`` as given to the estimator (diffuse may be None).
        view: ``(B|1, 3, H, W)`` unit view vectors.
        var_specular, var_diffuse: ``(B, P, C, H, W)`` response variances (:func:`response_variances`); with
            ``mixing`` ``(B, L, C, H, W)`` variances of the ``L`` independent sources.
        common_specular, common_diffuse: ``(B, C, H, W)`` common-mode (dark frame) variances, or None.
        rice: ``full`` method: treat the eigenvalue split as Rice distributed (:mod:`.split`; it matters
            only where the split is within a few noise levels of 0); False gives the plain first order.
        mixing: ``(P, L)`` responses as linear combinations of ``L`` independent sources (OLAT: the LED
            images, :func:`roughtorch.io.responses.synthesis_weights`), so the responses' covariance is
            ``W diag(var) W^T``, correlated across conditions; None: the responses are independent.
        covariance: instead of the variances, ``(cov_specular (B, E, H, W), cov_diffuse (B, 10, H, W) or
            None)``, the unknowns' covariance entries :func:`covariance_operators` makes (what an OLAT
            capture accumulates image by image, :mod:`.olat`).
    Returns:
        ``{channel: (B, 1, H, W)}`` for :func:`output_names` of the method (finite; 0 where undefined).

    On the CPU (without autograd) the pixel rows are processed in blocks of ``estimator.block_pixels`` on
    the estimator's workers (:func:`roughtorch.threads.map_in_workers`), as the estimator does; blocks
    change nothing but speed.

    Examples:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> est, spec, view = example_lobe()  # SH_9; sigma_u = 0.2, sigma_v = 0.1 at normal view; (1, 9, 3, 2, 2)
        >>> se = standard_errors(est, spec, None, view, torch.full_like(spec, 1e-6))
        >>> list(se), se["sigma_u"].shape
        (['sigma_u', 'sigma_v', 'specular_normal_deg', 'tangent_deg', 'specular_albedo'], torch.Size([1, 1, 2, 2]))
        >>> [round(float(se[k][0, 0, 0, 0]), 4) for k in ("specular_normal_deg", "specular_albedo")]
        [0.0715, 0.0007]
        >>> # plain first order (rice=False): 4x the variance gives exactly 2x every error
        >>> se1 = standard_errors(est, spec, None, view, torch.full_like(spec, 1e-6), rice=False)
        >>> se4 = standard_errors(est, spec, None, view, torch.full_like(spec, 4e-6), rice=False)
        >>> all(torch.allclose(se4[k], 2 * se1[k]) for k in se1)
        True
    """
    _check_inputs("standard_errors", estimator, specular, view)
    B, P, C, H, W = specular.shape
    N = H * W
    names, ops, src, S, D = _sources(estimator, specular, diffuse, var_specular, var_diffuse, common_specular,
                                     common_diffuse, mixing, covariance)
    vn, _ = safe_normalize(tuple(view.to(specular).reshape(view.shape[0], 3, N).unbind(1)))
    vn = tuple(c.expand(B, N) for c in vn)
    n = block_pixels(estimator.block_pixels, N, specular, diffuse, view, var_specular, var_diffuse)
    sl = lambda t, a, b: None if t is None else t[..., a:b]

    compiled = _compiled_rows(estimator) if n < N else None

    def rows_of(a: int) -> dict[str, Tensor]:
        b = min(N, a + n)
        args = (estimator, S[..., a:b], sl(D, a, b), tuple(c[..., a:b] for c in vn), [sl(t, a, b) for t in src],
                ops, C, rice)
        if compiled is not None and b - a == n:  # full-size blocks only (one shape), as the estimator
            try:
                return compiled(*args)
            except Exception as e:  # noqa: BLE001 -- no C++ toolchain, or an inductor limitation: warn once, stay eager
                _COMPILED.update(failed=True, fn=None)
                import warnings

                warnings.warn(f"standard_errors: torch.compile failed ({type(e).__name__}); running eagerly",
                              RuntimeWarning, stacklevel=2)
        return _standard_error_rows(*args)

    if n == N:
        out = rows_of(0)
    else:  # cache-sized blocks on the estimator's pool of single-threaded workers (roughtorch.threads)
        out = {k: specular.new_empty(B, N) for k in names}

        def block(a: int) -> None:
            for k, r in rows_of(a).items():
                out[k][:, a:a + r.shape[-1]] = r

        map_in_workers(block, [0])  # alone first (a compiled block compiles once), then the rest in parallel
        map_in_workers(block, range(n, N, n))
    return {k: finite_or_zero(out[k]).reshape(B, 1, H, W) for k in names}


# long: argument checks and the shared block chain; 30-line docstring with an Example
def estimate_with_errors(
    estimator: Estimator,
    specular: Tensor,
    diffuse: Tensor | None,
    view: Tensor,
    var_specular: Tensor | None,
    var_diffuse: Tensor | None = None,
    common_specular: Tensor | None = None,
    common_diffuse: Tensor | None = None,
    mask: Tensor | None = None,
    *,
    rice: bool = True,
    mixing: Tensor | None = None,
    covariance: tuple[Tensor, Tensor | None] | None = None,
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """The estimator's maps and their standard errors in one chain: ``(estimator(specular, diffuse, view,
    mask), standard_errors(estimator, specular, diffuse, view, var_specular, ...))``.

    Arguments as :meth:`Estimator.forward <roughtorch.estimator.Estimator.forward>` and
    :func:`standard_errors`.  Each block of pixel rows is solved once: the standard errors take the
    estimator's unknowns, view rows and lobe statistics of the same block
    (:meth:`~roughtorch.estimator.Estimator.estimate_rows` ``keep``) instead of computing them again (for
    the ``full`` method about 0.3 of the separate standard errors' element passes), so the same pixels give
    the same values to float32 round-off.  A compiled estimator
    (:meth:`~roughtorch.estimator.Estimator.compile_blocks`) runs its compiled blocks and the compiled
    standard errors separately instead.

    Returns:
        ``(maps, errors)``: the estimator's maps, and ``{channel: (B, 1, H, W)}`` for :func:`output_names`
        of the method (finite; 0 where undefined).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> est, spec, view = example_lobe()  # SH_9; sigma_u = 0.2, sigma_v = 0.1 at normal view; (1, 9, 3, 2, 2)
        >>> var = torch.full_like(spec, 1e-6)
        >>> maps, se = estimate_with_errors(est, spec, None, view, var)
        >>> ref = standard_errors(est, spec, None, view, var)
        >>> list(se) == list(ref), all(torch.allclose(se[k], ref[k]) for k in se)
        (True, True)
        >>> torch.equal(maps["roughness"], est(spec, None, view)["roughness"])
        True
    """
    _check_inputs("estimate_with_errors", estimator, specular, view)
    if getattr(estimator, "_compiled", None) is not None:  # compiled blocks do not hand out their statistics
        maps = estimator(specular, diffuse, view, mask)
        return maps, standard_errors(estimator, specular, diffuse, view, var_specular, var_diffuse, common_specular,
                                     common_diffuse, rice=rice, mixing=mixing, covariance=covariance)
    B, C = specular.shape[0], specular.shape[2]
    names, ops, src, _, _ = _sources(estimator, specular, diffuse, var_specular, var_diffuse, common_specular,
                                     common_diffuse, mixing, covariance, responses=False)
    sl = lambda t, a, b: None if t is None else t[..., a:b]

    def errors(s: int, e: int, keep: dict) -> dict[str, Tensor]:
        vn = tuple(c.expand(B, e - s) for c in keep["v"])
        se = _standard_error_rows(estimator, None, None, vn, [sl(t, s, e) for t in src], ops, C, rice,
                                  shared=keep)
        return {_ERROR_KEY + k: se[k][:, None] for k in names}

    out = estimator._estimate(specular, diffuse, view, mask, None, errors)
    return ({k: t for k, t in out.items() if not k.startswith(_ERROR_KEY)},
            {k: out[_ERROR_KEY + k] for k in names})


_ERROR_KEY = "standard_error:"
"""Prefix of the standard errors among the block outputs of :func:`estimate_with_errors`."""


def _check_inputs(name: str, estimator, specular: Tensor, view: Tensor | None) -> None:
    """A plain :class:`Estimator` (a ``ConeEstimator``'s errors are :mod:`.cone`'s, which imports this module)
    and ``(B|1, 3, H, W)`` views of ``(B, P, C, H, W)`` responses, else a one-line error naming ``name``."""
    if not isinstance(estimator, Estimator):
        raise RoughtorchError(f"{name}: expected an Estimator, got {type(estimator).__name__} (a cone "
                              "estimator's errors are roughtorch.uncertainty.cone.cone_standard_errors)")
    if view is None or view.dim() != 4 or view.shape[1] != 3 or specular.dim() != 5 or view.shape[2:] != specular.shape[3:]:
        raise ShapeError(f"view: expected (B or 1, 3, H, W) like the responses, got "
                         f"{None if view is None else tuple(view.shape)}")


def _sources(estimator: Estimator, specular: Tensor, diffuse: Tensor | None, var_specular, var_diffuse,
             common_specular, common_diffuse, mixing, covariance, responses: bool = True
             ) -> tuple[tuple[str, ...], dict | None, list, Tensor | None, Tensor | None]:
    """The checked inputs of :func:`standard_errors` as pixel rows: ``(names, ops, src, S, D)``, the output
    channels (:func:`output_names`), then ``ops`` and ``src`` for :func:`_standard_error_rows` (``ops`` None
    for independent responses, the :func:`covariance_operators` with ``mixing``, empty with ``covariance``)
    and the responses ``(B, P*C, N)`` (``D`` None without diffuse errors; both None with
    ``responses=False``: the estimator's chain has their unknowns, :func:`estimate_with_errors`, and a
    tile's responses are not contiguous rows, so they would be copied for nothing)."""
    B, P, C, H, W = specular.shape
    N = H * W
    dt = specular.dtype
    if covariance is None:
        L = P if mixing is None else mixing.shape[1]
        if mixing is not None and tuple(mixing.shape) != (P, L):
            raise ShapeError(f"mixing: expected ({P}, L), got {tuple(mixing.shape)}")
        want = (B, L, C, H, W)
        if var_specular is None or tuple(var_specular.shape) != want:
            got = None if var_specular is None else tuple(var_specular.shape)
            raise ShapeError(f"var_specular: expected {want}, got {got}")
        if diffuse is not None and var_diffuse is not None and tuple(var_diffuse.shape) != want:
            raise ShapeError(f"var_diffuse: expected {want}, got {tuple(var_diffuse.shape)}")
        with_diffuse = diffuse is not None and var_diffuse is not None and estimator.diffuse_solver is not None
    else:
        with_diffuse = diffuse is not None and covariance[1] is not None and estimator.diffuse_solver is not None
    flat = lambda t: None if t is None else t.to(dt).reshape(B, -1, N)
    if covariance is None:  # mixing: the entries from the sources' variances; else h = A+^T g (independent)
        ops = None if mixing is None else {k: None if v is None else v.to(dt) for k, v in
                                           covariance_operators(estimator, C, mixing, with_diffuse).items()}
        src = [flat(var_specular), flat(common_specular), flat(var_diffuse if with_diffuse else None),
               flat(common_diffuse if with_diffuse else None)]
    else:
        ops = {}
        src = [flat(covariance[0]), None, flat(covariance[1]) if with_diffuse else None, None]
    S = specular.reshape(B, P * C, N) if responses else None
    D = diffuse.reshape(B, P * C, N) if with_diffuse and responses else None
    return output_names(estimator.method, with_diffuse), ops, src, S, D


class _Independent:
    """Independent responses (diagonal covariance plus a common term): ``Var(g . x) = sum_p h_p^2 Var(z_p) +
    (h . 1)^2 Var(common)`` with ``h = A+^T g`` (:func:`gradient_variance`: one batched product, the cheapest
    form for ``P`` about the number of unknowns).  ``V (B, P*C, n)`` per-channel variances, ``c (B, C, n)``."""

    def __init__(self, V: Tensor, c: Tensor | None, w: Sequence[float]) -> None:
        B, _, n = V.shape
        self.V, self.c = _lum_var(V.view(B, -1, len(w), n), w), _lum_common(c, w)

    def quad(self, G: Tensor, op: Tensor, pairs=(), select=None, workspace: Workspace | None = None) -> Tensor:
        return gradient_variance(G, op, self.V, self.c, pairs, select, workspace=workspace)

    def fixed(self, f: Tensor) -> Tensor:
        out = torch.matmul(f * f, self.V)
        return out if self.c is None else out + f.sum() ** 2 * self.c

    def m1_entries(self, op3: Tensor) -> tuple[Tensor, ...]:
        """The 6 entries of ``Cov(op3 z)`` (``op3 (3, P)``, e.g. ``M1``): one ``(6, P)`` product."""
        C = torch.matmul(covariance_rows(op3).to(self.V), self.V)
        if self.c is not None:
            C = C + common_row(op3).to(self.V)[None, :, None] * self.c[:, None]
        return C.unbind(1)


class _Entries:
    """Correlated responses: the unknowns' covariance entries ``C (B, E, n)`` (:func:`covariance_operators`
    layout), given or made from the sources' variances with one matrix product; :func:`quadratic_forms`."""

    def __init__(self, C: Tensor, K: int) -> None:
        self.C, self.K = C, K

    @classmethod
    def make(cls, rows: Tensor | None, common_rows: Tensor | None, V: Tensor, c: Tensor | None, K: int):
        if rows is None:
            return cls(V, K)
        C = torch.matmul(rows, V)
        return cls(C if c is None else C + torch.matmul(common_rows, c), K)

    def quad(self, G: Tensor, pairs=(), C: Tensor | None = None) -> Tensor:
        return quadratic_forms(G, self.C if C is None else C, self.K, pairs)


def _lum_var(var: Tensor, w: Sequence[float]) -> Tensor:
    """``(B, P, C, N)`` per-channel variances -> ``(B, P, N)`` variance of the luminance combination
    ``sum_c w_c^2 Var_c`` (channels independent): one batched ``(1, C) x (C, N)`` product per pattern,
    measured 2x faster than the weighted sum over the strided channel axis and 5x faster than one
    ``(P, P C)`` product with ``I_P (x) w^2`` (which multiplies zeros)."""
    w2 = torch.as_tensor([c * c for c in w], dtype=torch.float64).to(var)
    return torch.matmul(w2[None], var).squeeze(-2)


def _lum_common(common: Tensor | None, w: Sequence[float]) -> Tensor | None:
    if common is None:
        return None
    w2 = torch.as_tensor([c * c for c in w], dtype=torch.float64).to(common)
    return (common * w2[:, None]).sum(1)


_COMPILED: dict = {"fn": None, "failed": False}

_WORK = Workspace()
"""Each thread's buffers for the standard errors' ``(B, k, P, n)`` temporaries (:class:`~roughtorch.threads.Workspace`)."""


def _compiled_rows(estimator: Estimator):
    """The ``torch.compile`` d block function when the estimator's own blocks are compiled
    (:meth:`~roughtorch.estimator.Estimator.compile_blocks`, e.g. ``roughtorch fit --compile``), else None.

    Eager, a block of standard errors costs some 1400 elementwise passes over its rows (the closed-form
    Jacobians and the statistics they are taken at); inductor fuses them into a few loops (about 5x less CPU
    time per pixel; ``scripts/bench_uncertainty.py --compile``).  Compiled once per process (inductor caches
    the code on disk); a failure warns once and stays eager.
    """
    if getattr(estimator, "_compiled", None) is None or _COMPILED["failed"]:  # the estimator's compile switch
        return None
    if _COMPILED["fn"] is None:
        _COMPILED["fn"] = compile_block(_standard_error_rows)
    return _COMPILED["fn"]


def _specular_rows(estimator: Estimator, S: Tensor, xl: Tensor, vn, prop, op: Tensor, w: Sequence[float],
                   rice: bool = True, work: Workspace | None = None, shared: dict | None = None) -> dict[str, Tensor]:
    """``sigma_u``, ``sigma_v``, ``specular_normal_deg`` (and ``tangent_deg``) on pixel rows; ``prop`` an
    :class:`_Independent` or :class:`_Entries` (:func:`covariance_operators` layout) propagator; ``work``
    the thread's :class:`~roughtorch.threads.Workspace` in eager CPU inference, else None; ``shared``: what
    the estimator's chain kept of the same rows (:meth:`~roughtorch.estimator.Estimator.estimate_rows`), or None."""
    eps, tiny = torch.finfo(S.dtype).eps, torch.finfo(S.dtype).tiny
    entries = isinstance(prop, _Entries)
    C9 = prop.C[:, :45] if entries else None
    pick = None
    st = None if shared is None else shared["statistics"]
    if estimator.method == "full":  # the normal rows' summed variance in its trace form (normal_variance)
        G, val = full_gradients(xl, vn, estimator.tangent, normal=False, workspace=work, statistics=st)
        lam = (val["lam1"], val["lam2"])
    elif estimator.method == "isotropic":
        G, val = isotropic_gradients(xl, vn, estimator.iso_axis if estimator.iso_mode == "axis" else None,
                                     normal=False, workspace=work, statistics=st)
        lam = (val["var"],)
    else:
        if estimator.gradients == "select":  # the sub-solve each pixel uses (paper section 5.2)
            sw = select_weights(xl)  # 0/1 weights (B, 1, N), as the estimator's choice (products, not where)
            if shared is None:
                sel = [torch.matmul(channel_operator(s.to(S.dtype), w), S) for s in estimator.select_ops]
                xl = sum(s * c for s, c in zip(sel, sw))
            else:  # the rows the estimator's statistics were taken at
                xl = shared["selected"]
            if entries:
                C9 = sum(c * q for c, q in zip(prop.C[:, :180].unflatten(1, (4, 45)).unbind(1), sw))
            else:
                qw = [q[:, :, None] for q in sw]  # (B, 1, 1, N) for h (B, k, P, N)
                pick = lambda t: t[0] * qw[0] + t[1] * qw[1] + t[2] * qw[2] + t[3] * qw[3]
        G, val = limited_gradients(xl, vn, estimator.has_mz, workspace=work, statistics=st)
        lam = (val["var"],)
    pairs = ((0, 1),) if estimator.method == "full" and rice else ()  # Cov(lam1, lam2): the split's Rice law
    if entries:
        var = prop.quad(G, pairs, C9)
    elif pick is None:
        var = prop.quad(G, op, pairs, workspace=work)
    else:  # the variance through each sub-solve's operator, then the pixel's own
        var = prop.quad(G, estimator.select_ops.to(S.dtype), select=pick, workspace=work)
    k = len(lam)
    vl = (_split_variances(var[:, 0], var[:, 1], var[:, 3], var[:, 4], lam[0], lam[1]) if k == 2 and rice
          else var[:, :k].unbind(1))
    out = {"sigma_u": torch.sqrt(vl[0] / (4.0 * lam[0].clamp_min(0)).clamp_min(eps))}
    out["sigma_v"] = torch.sqrt(vl[1] / (4.0 * lam[1].clamp_min(0)).clamp_min(eps)) if k == 2 else out["sigma_u"]
    if estimator.method == "limited":  # rows 1, 2 (through M0 as well)
        vn2 = var[:, 1] + var[:, 2]
    else:  # Cov(M1): entries (0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)
        c1 = C9[:, [0, 1, 2, 9, 10, 17]].unbind(1) if entries else prop.m1_entries(op[:3])
        st = val["statistics"]
        vn2 = normal_variance(c1, st["reflection"], st["specular_normal"], val["normal_scale"])
    out["specular_normal_deg"] = torch.sqrt(vn2) * _DEG
    if k == 2:
        split = val["split"]
        tan = torch.sqrt(var[:, 2]) / split.abs().clamp_min(tiny) * _DEG
        if estimator.tangent != "halfvector":  # the closed form covers the pull-back; autodiff for "projection"
            st = val["statistics"]
            J = autodiff_jacobian(lambda x: torch.stack(full_statistics(x, vn, tangent=estimator.tangent)["tangent"], 1), xl)
            Gt = (J * torch.stack(cross(st["specular_normal"], st["tangent"]), 1)[:, :, None]).sum(1, keepdim=True)
            tan = torch.sqrt((prop.quad(Gt, (), C9) if entries else prop.quad(Gt, op))[:, 0]) * _DEG
        out["tangent_deg"] = torch.where(split > 0, tan.clamp_max(TANGENT_CAP_DEG), TANGENT_CAP_DEG)
    return out


def _split_variances(v1: Tensor, v2: Tensor, v_off: Tensor, c12: Tensor, lam1: Tensor,
                     lam2: Tensor) -> tuple[Tensor, Tensor]:
    """``Var(lam1)``, ``Var(lam2)`` with the split ``d = (lam1 - lam2) / 2`` Rice distributed (:mod:`.split`).

    ``v1``, ``v2``, ``v_off``: first-order variances of ``lam1``, ``lam2`` and the block's off-diagonal
    (:func:`~.jacobians.full_gradients`), ``c12 = Cov(lam1, lam2)``.  With ``m = (lam1 + lam2) / 2`` and the split's components ``p`` (along the measured
    split) and ``o`` (the off-diagonal): ``Var(m) = Var(lam1 + lam2) / 4``, ``Cov(m, p) = (Var(lam1) -
    Var(lam2)) / 4``, ``Var(p) = (Var(lam1) + Var(lam2)) / 2 - Var(m)``; the noise of the split vector
    ``s^2 = (Var(p) + Var(o)) / 2``, the true split estimated by ``nu^2 = max(d^2 - 2 s^2, 0)``
    (``E d^2 = nu^2 + 2 s^2``), and ``Var(lam_i) = Var(m) + rho Var(p) +- 2 kappa Cov(m, p)``.  For
    ``d >> s`` (``rho, kappa -> 1``) this is the first-order result.
    """
    vm = 0.25 * (v1 + v2 + 2.0 * c12)
    cmp = 0.25 * (v1 - v2)
    vp = (0.5 * (v1 + v2) - vm).clamp_min(0.0)
    s2 = 0.5 * (vp + v_off)
    d = 0.5 * (lam1 - lam2)
    tiny = torch.finfo(v1.dtype).tiny
    x = torch.sqrt((d * d - 2.0 * s2).clamp_min(0.0) / s2.clamp_min(tiny))
    rho, kappa = rice_factors(x)
    base = vm + rho * vp
    return (base + 2.0 * kappa * cmp).clamp_min(0.0), (base - 2.0 * kappa * cmp).clamp_min(0.0)


def _standard_error_rows(estimator: Estimator, S: Tensor | None, D: Tensor | None, vn, src: list, ops: dict | None,
                         C: int, rice: bool = True, shared: dict | None = None) -> dict[str, Tensor]:
    """:func:`standard_errors` on pixel rows: ``S, D (B, P*C, n)``; ``src`` the block's ``[var_specular
    (B, L*C, n), common_specular (B, C, n), var_diffuse, common_diffuse]`` with ``ops`` None (independent
    responses) or the :func:`covariance_operators` (sources mixed), or ``[cov_specular (B, E, n), None,
    cov_diffuse (B, 10, n), None]`` with ``ops`` empty (entries given).  ``shared``: what the estimator's
    chain on the same rows kept (:meth:`~roughtorch.estimator.Estimator.estimate_rows`: its unknowns and
    lobe statistics, :func:`estimate_with_errors`), or None (computed here); then ``S`` and ``D`` are None
    (the kept unknowns stand for them).  The diffuse errors are computed where ``src`` has diffuse sources."""
    if shared is not None:  # the kept unknowns stand for the responses: their dtype, device and autograd
        S, D = shared["xs"], (shared["xd"] or [None])[0]
    dt = S.dtype
    tiny = torch.finfo(dt).tiny
    w = channel_weights(C)
    op = estimator.solver.operator.to(dt)
    xl = torch.matmul(channel_operator(op, w), S) if shared is None else shared["xs"][:, :9]  # (B, 9, n)
    if ops is None:
        ps = _Independent(src[0], src[1], w)
    else:
        ps = _Entries.make(ops.get("specular"), ops.get("specular_common"), src[0], src[1], 9)
    work = _WORK if cpu_inference(S, D, src[0]) else None  # eager CPU: the large temporaries reuse buffers
    out = _specular_rows(estimator, S, xl, vn, ps, op, w, rice, work, shared)
    # specular albedo (luminance M0 of the main solve, as the estimator's albedo; linear), relative
    m0 = xl[:, 3] + xl[:, 4] + xl[:, 5]
    va = ps.C[:, -1].clamp_min(0.0) if ops is not None else ps.fixed(op[3:6].sum(0))
    out["specular_albedo"] = torch.sqrt(va) / m0.abs().clamp_min(tiny)
    if src[2] is not None:  # diffuse sources: with_diffuse of _sources
        d = estimator.diffuse_solver.operator.to(dt)
        d4 = torch.cat([d[0:3], d[3:6].sum(0, keepdim=True)])  # (4, P): M1_x, M1_y, M1_z, M0
        if shared is None:
            xd = torch.matmul(channel_operator(d4, w), D)  # luminance (B, 4, n)
        else:  # the luminance of the estimator's per-channel diffuse rows (linear: the same solve)
            xd = sum(wc * x[:, :4] for wc, x in zip(w, shared["xd"]))
        if ops is None:  # the 10 entries of Cov(M1_x, M1_y, M1_z, M0): one (10, P) product
            pi = _Independent(src[2], src[3], w)
            Cd = torch.matmul(covariance_rows(d4).to(dt), pi.V)
            if pi.c is not None:
                Cd = Cd + common_row(d4).to(dt)[None, :, None] * pi.c[:, None]
        else:
            Cd = _Entries.make(ops.get("diffuse"), ops.get("diffuse_common"), src[2], src[3], 4).C
        nd, ld = safe_normalize(tuple(xd[:, i] for i in range(3)))
        invd = torch.where(ld > tiny, 1.0 / ld.clamp_min(tiny), 0.0)
        # t_1, t_2, n orthonormal: Var(t_1 . dn) + Var(t_2 . dn) = (tr C - n^T C n) / |M1|^2, C = Cov(M1)
        c00, c01, c02, c11, c12, c22 = Cd[:, 0], Cd[:, 1], Cd[:, 2], Cd[:, 4], Cd[:, 5], Cd[:, 7]
        n0, n1, n2 = nd
        ncn = n0 * n0 * c00 + n1 * n1 * c11 + n2 * n2 * c22 + 2.0 * (n0 * n1 * c01 + n0 * n2 * c02 + n1 * n2 * c12)
        out["diffuse_normal_deg"] = torch.sqrt((c00 + c11 + c22 - ncn).clamp_min(0.0)) * invd * _DEG
        out["diffuse_albedo"] = torch.sqrt(Cd[:, 9].clamp_min(0.0)) / xd[:, 3].abs().clamp_min(tiny)
    return out


class StandardErrors(nn.Module):
    """Module form of :func:`standard_errors`: ``forward(...)`` returns ``(B, K, H, W)`` in the order of
    :attr:`names` (set on each call from the method and whether diffuse variances are given).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> est, spec, view = example_lobe()  # SH_9; sigma_u = 0.2, sigma_v = 0.1 at normal view; (1, 9, 3, 2, 2)
        >>> module = StandardErrors(est)
        >>> out = module(spec, None, view, torch.full_like(spec, 1e-6))
        >>> out.shape, module.names[:2]
        (torch.Size([1, 5, 2, 2]), ('sigma_u', 'sigma_v'))
    """

    errors = staticmethod(standard_errors)
    """The function the module wraps (:class:`~roughtorch.uncertainty.cone.ConeStandardErrors` swaps it)."""

    def __init__(self, estimator: Estimator) -> None:
        super().__init__()
        self.estimator = estimator
        self.names: tuple[str, ...] = ()

    def forward(self, specular: Tensor, diffuse: Tensor | None, view: Tensor, var_specular: Tensor,
                var_diffuse: Tensor | None = None, common_specular: Tensor | None = None,
                common_diffuse: Tensor | None = None) -> Tensor:
        se = type(self).errors(self.estimator, specular, diffuse, view, var_specular, var_diffuse,
                               common_specular, common_diffuse)
        self.names = tuple(se)
        return torch.cat([se[k] for k in self.names], 1)
