"""Building forward tables with the simulator: continuous quadrature or the LED sums of a stage.

Per table node (local frame: normal ``n = z``, view ``v = (sin th, 0, cos th)``, tangent ``t = (cos ph, sin ph,
0)``; model parameters from ``a_u >= a_v``, :func:`roughtorch.mapping.model_parameters`) the reflectance
``R(w) = f(w, v) max(0, n.w)`` is integrated to ``M0, M1, M2`` (:func:`roughtorch.sim.integrate_moments`, or
LED sums for a stage) and reduced exactly as the estimator does (:func:`roughtorch.mapping.lobe_statistics`).
Stage tables take the median over random orientations of the local frame (the stage is not rotation
invariant) and store the spread of ``log sigma_v`` across them.

References:
    Ghosh et al. 2009, §5.2-5.3 (look-up table; LED resolution).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..calib.angles import angle_between
from ..errors import RoughtorchError
from ..statistics import dot, safe_normalize
from .frames import lobe_statistics, lobe_statistics_rows, plane_frame
from .invert import invert
from .table import (
    ISOTROPIC_MODELS,
    TABLE_VERSION,
    MappingTable,
    TableGrid,
    cache_path,
    check_model,
    layout_hash,
    load_table,
    model_parameters,
    save_table,
    shipped_table_path,
)

__all__ = ["build_table", "exact_measurements", "get_table", "model_reflectance", "round_trip_accuracy"]


def _local_configs(axes: list[np.ndarray]):
    la, q, ph, th = (torch.as_tensor(a, dtype=torch.float64) for a in axes)
    A, Qg, P, T = torch.meshgrid(la, q, ph, th, indexing="ij")
    au = torch.exp(A).reshape(-1)
    av = au * torch.sqrt(Qg.reshape(-1))
    phi, theta = P.reshape(-1), T.reshape(-1)
    z = torch.zeros_like(theta)
    n = torch.stack([z, z, torch.ones_like(z)], -1)
    v = torch.stack([torch.sin(theta), z, torch.cos(theta)], -1)
    t = torch.stack([torch.cos(phi), torch.sin(phi), z], -1)
    return au, av, n, v, t


def model_reflectance(model, w, v, n, t, au, av):
    """``R(w) = f(w, v) max(0, n.w)`` for nodes ``w (N, K, 3)``; per-config vectors ``(N, 3)``.

    Examples:
        >>> z, x = torch.eye(3, dtype=torch.float64)[[2, 0]][:, None]  # normal = view = z, tangent x
        >>> a = torch.tensor([0.2], dtype=torch.float64)
        >>> round(model_reflectance("ward", z[:, None], z, z, x, a, a).item(), 4)  # Ward's peak 1 / (4 pi alpha^2)
        1.9894
    """
    from ..brdf import evaluate

    prm = {k: p[:, None] for k, p in model_parameters(model, au, av).items()}
    f = evaluate(model, w, v[:, None].expand_as(w), n[:, None].expand_as(w), t[:, None].expand_as(w), **prm)
    return f * (w * n[:, None]).sum(-1).clamp_min(0.0)


def _pack(au, v, n, r, ns, c, m0, spread):
    p, s = plane_frame(n, v)
    a2 = au * au
    cols = [c[0] / a2, c[1] / a2, c[2] / a2, (ns * p).sum(-1) / a2, (ns * s).sum(-1) / a2, m0, spread]
    return torch.stack(cols, -1)


def _random_rotations(k: int, seed: int = 0) -> torch.Tensor:
    """``k`` rotation matrices from uniformly random unit quaternions (fixed seed), ``(k, 3, 3)`` float64."""
    g = np.random.default_rng(seed)
    qv = g.normal(size=(k, 4))
    qv /= np.linalg.norm(qv, axis=1, keepdims=True)
    w, x, y, z = qv.T
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    return torch.as_tensor(R, dtype=torch.float64)


def _continuous_forward(model, au, av, n, v, t, rule=None):
    """Exact measured quantities ``(N, 7)`` of explicit local configurations under the continuous emitter
    (the simulator's adaptive quadrature per configuration, float64)."""
    from ..sim import DEFAULT_RULE, integrate_moments

    r0 = 2 * dot(n, v, keepdim=True) * n - v
    scale = (torch.minimum(au, av) * dot(n, v, keepdim=True)[..., 0].clamp(0.1, 1.0)).clamp(2e-3, 1.0)

    def fn(w, idx):
        return model_reflectance(model, w, v[idx], n[idx], t[idx], au[idx], av[idx])

    m0, m1, m2 = integrate_moments(fn, r0, n, scale, rule or DEFAULT_RULE)
    r, ns, c = lobe_statistics(m0, m1, m2, v)
    return _pack(au, v, n, r, ns, c, m0, torch.zeros_like(m0))


def _stage_orientation(model, axes, dirs, wts, R, alpha_chunk=7):
    """LED sums of every table node at one stage orientation ``R (3, 3)``: ``(N, 13)`` moments ``(M0, M1,
    M2 row-major)`` in the local frame, ``N`` in the grid's ``(a, q, phi, theta)`` order.

    The BRDF is rotation invariant, so instead of rotating every node's frame into the stage the LEDs are
    rotated into the local frame once (``w_loc = R^T w``).  The grid is then a product: the direction
    geometry (half vector in the tangent frame, cosines) depends on ``(phi, theta, LED)`` only and the lobe
    on ``(a_u, q)`` only, so :func:`roughtorch.brdf.evaluate` runs on broadcast shapes ``(A, Q, 1, 1, 1)``
    (parameters) x ``(1, 1, P, T, K)`` (directions) and the geometry is computed once per ``alpha_chunk``
    roughness rows instead of once per node (~30 MB of temporaries per row at the default grid, 142 LEDs).
    """
    from ..brdf import evaluate

    la, q, ph, th = (torch.as_tensor(a, dtype=torch.float64) for a in axes)
    P, T, K = len(ph), len(th), dirs.shape[0]
    wl = dirs @ R
    w = wl.reshape(1, 1, 1, 1, K, 3)
    z = torch.zeros_like(th)
    v = torch.stack([torch.sin(th), z, torch.cos(th)], -1).reshape(1, 1, 1, T, 1, 3)
    t = torch.stack([torch.cos(ph), torch.sin(ph), torch.zeros_like(ph)], -1).reshape(1, 1, P, 1, 1, 3)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).reshape(1, 1, 1, 1, 1, 3)
    cos_w = wl[:, 2].clamp_min(0.0) * wts  # max(0, n.w) times the LED weight, (K,)
    basis = torch.cat([torch.ones(K, 1, dtype=torch.float64), wl, (wl[:, :, None] * wl[:, None, :]).reshape(K, 9)], 1)
    parts = []
    for i in range(0, len(la), alpha_chunk):
        au = torch.exp(la[i:i + alpha_chunk]).reshape(-1, 1, 1, 1, 1)
        av = au * torch.sqrt(q).reshape(1, -1, 1, 1, 1)
        f = evaluate(model, w, v, n, t, **model_parameters(model, au, av))
        parts.append(f.reshape(-1, K) @ (cos_w[:, None] * basis))  # (rows, 13): M0, M1, M2
    return torch.cat(parts)


def stage_moments_per_node(model, axes, dirs, wts, R, chunk=4096):
    """Reference for :func:`_stage_orientation` (the straightforward method it replaces): every node's
    frame rotated into the stage (``n R^T`` ...), the BRDF evaluated node by node at every LED, the moments
    rotated back.  Same ``(N, 13)`` output; ~10-20x slower.  Kept for the equivalence test and
    ``scripts/bench_stage_table.py``.

    Examples:
        >>> from roughtorch.calib.leds import geodesic_layout
        >>> lay = geodesic_layout(40)
        >>> axes = TableGrid(n_alpha=3, n_q=2, n_phi=2, n_theta=3).axes()
        >>> m = stage_moments_per_node("ward", axes, lay.directions, lay.weights, torch.eye(3, dtype=torch.float64))
        >>> tuple(m.shape)  # 3 x 2 x 2 x 3 nodes; M0, M1 xyz, M2 row-major
        (36, 13)
    """
    au, av, n, v, t = _local_configs(axes)
    nr, vr, tr = n @ R.T, v @ R.T, t @ R.T
    parts = []
    for i in range(0, nr.shape[0], chunk):
        sl = slice(i, i + chunk)
        w = dirs[None].expand(nr[sl].shape[0], -1, -1)
        Rv = model_reflectance(model, w, vr[sl], nr[sl], tr[sl], au[sl], av[sl]) * wts
        m1 = (Rv @ dirs) @ R
        m2 = R.T @ torch.einsum("nk,ki,kj->nij", Rv, dirs, dirs) @ R
        parts.append(torch.cat([Rv.sum(-1, keepdim=True), m1, m2.reshape(-1, 9)], -1))
    return torch.cat(parts)


def _stage_forward(model, axes, leds, n_rot=16, per_node=False):
    """Exact measured quantities ``(N, 7)`` of every node for an LED layout ``(dirs (K, 3), weights (K,))``:
    the median over ``n_rot`` fixed random stage orientations, and the spread of ``log sigma_v`` across them
    (``per_node=True``: with the reference :func:`stage_moments_per_node`)."""
    dirs, wts = leds
    au, _, n, v, _ = _local_configs(axes)
    moments = stage_moments_per_node if per_node else _stage_orientation
    m = torch.stack([moments(model, axes, dirs, wts, R) for R in _random_rotations(n_rot)])
    m0 = m[..., :1].clone()  # stored as is; clamped only for the statistics
    m[..., 0] = m[..., 0].clamp_min(torch.finfo(m.dtype).tiny)
    st = lobe_statistics_rows(m.reshape(-1, 13), v.repeat(n_rot, 1)).reshape(n_rot, -1, 6)
    o = torch.cat([st[..., :3], m0, st[..., 3:]], -1)  # (rot, N, 7): c_pp, c_ps, c_ss, m0, ns xyz
    med = o.median(0).values
    lam_minor = 0.5 * (o[..., 0] + o[..., 2]) - torch.sqrt((0.5 * (o[..., 0] - o[..., 2])) ** 2 + o[..., 1] ** 2)
    spread = 0.5 * torch.log(lam_minor.clamp_min(1e-12)).std(0)
    ns, _ = safe_normalize(med[:, 4:7])
    return _pack(au, v, n, None, ns, (med[:, 0], med[:, 1], med[:, 2]), med[:, 3], spread)


def build_table(
    model: str,
    leds: tuple[torch.Tensor, torch.Tensor] | None = None,
    grid: TableGrid | None = None,
    n_rot: int = 16,
    accuracy_points: int = 200,
    rule=None,
    per_node: bool = False,
) -> MappingTable:
    """Build the forward table of ``model`` for the continuous emitter or an LED layout ``(dirs (N,3), weights (N,))``.

    ``accuracy_points`` held-out random off-grid configurations are inverted to fill ``table.accuracy``
    (0 to skip).  ``per_node=True`` builds a stage table with the slow reference method
    (:func:`stage_moments_per_node`; for tests and benchmarks).

    Examples:
        >>> from roughtorch.sim import QuadratureRule
        >>> g = TableGrid(n_alpha=3, n_q=2, n_phi=2, n_theta=3, alpha_min=0.05, alpha_max=0.4, theta_max_deg=40)
        >>> t = build_table("ward", grid=g, accuracy_points=0, rule=QuadratureRule(12, 24))  # a tiny table
        >>> t.values.shape, t.emitter, t.isotropic
        ((3, 2, 2, 3, 7), 'continuous', False)
    """
    check_model(model)
    grid = grid or TableGrid()
    axes = grid.axes(model in ISOTROPIC_MODELS)
    au, av, n, v, t = _local_configs(axes)
    led64 = None
    floor = 0.0
    lay = ""
    if leds is not None:
        d = torch.as_tensor(leds[0], dtype=torch.float64)
        d = d / d.norm(dim=-1, keepdim=True)
        wt = torch.as_tensor(leds[1], dtype=torch.float64).reshape(-1)
        led64 = (d, wt)
        from ..calib.leds import nearest_neighbour_angles, resolvable_roughness

        floor = resolvable_roughness(float(nearest_neighbour_angles(d).median()))
        lay = layout_hash(d, wt)
    if led64 is None:
        vals = _continuous_forward(model, au, av, n, v, t, rule)
    else:
        vals = _stage_forward(model, axes, led64, n_rot, per_node)
    shape = [len(a) for a in axes] + [vals.shape[-1]]
    table = MappingTable(
        model, axes, vals.reshape(shape).to(torch.float32).numpy(), "leds" if leds is not None else "continuous",
        lay, floor,
    )
    if accuracy_points:
        table.accuracy = round_trip_accuracy(table, accuracy_points, leds=led64, n_rot=n_rot, rule=rule)
    return table

_MEMO: dict[str, MappingTable] = {}


def get_table(model: str, leds: tuple[torch.Tensor, torch.Tensor] | None = None, build: bool = True) -> MappingTable:
    """The table for ``model`` and an emitter: shipped (continuous), cached, or built and cached (stages).

    Raises:
        RoughtorchError: unknown model, or no table and ``build=False``.

    Examples:
        >>> t = get_table("ward")  # the continuous-emitter table shipped in roughtorch/data
        >>> t.source, t.emitter, t.model
        ('shipped', 'continuous', 'ward')
    """
    check_model(model)
    lay = "" if leds is None else layout_hash(*leds)
    key = f"{model}-{lay or 'continuous'}-v{TABLE_VERSION}"
    if key in _MEMO:
        return _MEMO[key]
    if leds is None and shipped_table_path(model).is_file():
        path = shipped_table_path(model)
        t, source = load_table(path), "shipped"
    else:
        path = cache_path(model, lay)
        if path.is_file():
            t, source = load_table(path), "cache"
        elif not build:
            raise RoughtorchError(f"no look-up table for {model} ({'continuous' if leds is None else 'layout ' + lay}): run roughtorch lut")
        else:
            t, source = build_table(model, leds), "built"
            try:
                save_table(t, path)
            except OSError:
                source = "built (not cached: the cache folder is read-only)"
    t.source, t.path = source, str(path)  # where this process got it (report); not written to the file
    _MEMO[key] = t
    return t



# ------------------------------------------------------------------------------------------ accuracy
def round_trip_accuracy(table: MappingTable, points: int = 200, seed: int = 1, leds=None, n_rot: int = 16,
                        rule=None, theta_max_deg: float = 60.0) -> dict:
    """Invert exact measurements of random off-grid configurations (view <= ``theta_max_deg``).

    Returns medians and 95th percentiles of the relative roughness error (both axes, in the equivalent
    ``alpha``: an exponent's relative error is about twice it), normal error and (anisotropic lobes,
    ``a_v/a_u < 0.8``) tangent error in degrees.  For stage tables the statistics cover the points the
    mapping calls resolvable (``resolvable_fraction`` of them), measured at one fixed stage orientation
    not among the build orientations.

    Examples:
        >>> from roughtorch.sim import QuadratureRule
        >>> acc = round_trip_accuracy(get_table("ward"), points=4, rule=QuadratureRule(16, 32))
        >>> acc["points"], acc["alpha_rel_err_median"] < 0.01, acc["normal_err_deg_median"] < 0.1
        (4, True, True)
    """
    g = np.random.default_rng(seed)
    la0, la1 = table.axes[0][0], table.axes[0][-1]
    au = np.exp(g.uniform(la0 + 0.1, la1 - 0.1, points))
    q = np.ones(points) if table.isotropic else g.uniform(max(table.axes[1][0], 0.1), 1.0, points)
    av = au * np.sqrt(q)
    th = np.radians(g.uniform(0.0, theta_max_deg, points))
    ph = g.uniform(0, math.pi, points)
    t64 = lambda x: torch.as_tensor(x, dtype=torch.float64)
    au_t, av_t, th_t, ph_t = t64(au), t64(av), t64(th), t64(ph)
    z = torch.zeros_like(th_t)
    n = torch.stack([z, z, torch.ones_like(z)], -1)
    v = torch.stack([torch.sin(th_t), z, torch.cos(th_t)], -1)
    t = torch.stack([torch.cos(ph_t), torch.sin(ph_t), z], -1)
    m = exact_measurements(table.model, au_t, av_t, n, v, t, leds, n_rot, rule)
    out = invert(table, m["r"], m["ns"], m["cov"], v)
    keep = torch.ones_like(au_t, dtype=torch.bool)
    if table.emitter == "leds":  # report on the pixels the mapping would call resolvable
        c = m["cov"]
        sv_meas = torch.sqrt((0.5 * (c[0] + c[2]) - torch.sqrt((0.5 * (c[0] - c[2])) ** 2 + c[1] ** 2)).clamp_min(0.0))
        keep = (sv_meas >= table.sigma_floor) & (out["spread"] <= 0.05)
    eu = (out["a_u"] / au_t - 1).abs()[keep]
    ev = (out["a_v"] / av_t - 1).abs()[keep]
    en = torch.rad2deg(angle_between(out["normal"], n))[keep]
    et = torch.rad2deg(angle_between(out["tangent"], t))
    et = torch.minimum(et, 180.0 - et)[torch.as_tensor(q < 0.64) & keep]  # axial: t and -t are one tangent
    e_ns = torch.rad2deg(angle_between(m["ns"], n))[keep]
    pct = lambda x, p: float(np.percentile(x.numpy(), p)) if x.numel() else 0.0
    return {
        "points": points,
        "resolvable_fraction": float(keep.to(torch.float64).mean()),
        "theta_max_deg": theta_max_deg,
        "alpha_rel_err_median": pct(torch.cat([eu, ev]), 50),
        "alpha_rel_err_p95": pct(torch.cat([eu, ev]), 95),
        "normal_err_deg_median": pct(en, 50),
        "normal_err_deg_p95": pct(en, 95),
        "uncorrected_normal_err_deg_median": pct(e_ns, 50),
        "tangent_err_deg_median": pct(et, 50),
        "tangent_err_deg_p95": pct(et, 95),
    }


def exact_measurements(model, au, av, n, v, t, leds=None, n_rot=16, rule=None, rotation=None):
    """Exact measured ``r, n_s, cov`` (measured frame) for configurations (continuous or one stage orientation).

    Examples:
        >>> from roughtorch.sim import QuadratureRule
        >>> z, x = torch.eye(3, dtype=torch.float64)[[2, 0]][:, None]  # normal = view = z, tangent x
        >>> a = torch.tensor([0.2], dtype=torch.float64)
        >>> m = exact_measurements("ward", a, a, z, z, x, rule=QuadratureRule(24, 48))
        >>> [round(float(c), 5) + 0.0 for c in m["cov"]], round(float(m["m0"]), 4)  # sigma^2 per axis; the albedo (+ 0.0: no -0.0)
        ([0.06284, 0.0, 0.06284], 0.8949)
    """
    from ..sim import DEFAULT_RULE, integrate_moments

    if leds is None:
        r0 = 2 * dot(n, v, keepdim=True) * n - v
        scale = (torch.minimum(au, av) * dot(n, v, keepdim=True)[..., 0].clamp(0.1, 1.0)).clamp(2e-3, 1.0)

        def fn(w, idx):
            return model_reflectance(model, w, v[idx], n[idx], t[idx], au[idx], av[idx])

        m0, m1, m2 = integrate_moments(fn, r0, n, scale, rule or DEFAULT_RULE)
    else:
        dirs, wts = leds
        R = _random_rotations(1, seed=12345)[0] if rotation is None else rotation
        nr, vr, tr = n @ R.T, v @ R.T, t @ R.T
        w = dirs[None].expand(n.shape[0], -1, -1)
        Rv = model_reflectance(model, w, vr, nr, tr, au, av) * wts
        m0 = Rv.sum(-1).clamp_min(1e-300)
        m1 = (Rv @ dirs) @ R
        m2 = R.T @ torch.einsum("nk,ki,kj->nij", Rv, dirs, dirs) @ R
    r, ns, c = lobe_statistics(m0, m1, m2, v)
    return {"r": r, "ns": ns, "cov": c, "m0": m0}

