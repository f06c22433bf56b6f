"""Truncated specular lobes under a cone emitter: a simulator-built correction of the eq. 9 estimate.

Under an LCD panel or a reflective dome (capture spec ``coverage_deg``, cone of half-angle ``gamma`` around
the camera axis) a lobe that reaches past the cone's edge is measured truncated: its variance and albedo
come out too small.  Paper §5.1 restricts the estimate to lobes entirely inside the cone, which masks about
half of a near-flat sample under a 50 deg cone (``tests/test_coverage.py``).  The truncation is a
deterministic function of the lobe (its sigma, its mirror direction's angle to the cone axis) and of
``gamma``, so it is corrected: isotropic Ward lobes are integrated under the cone and over the sphere
(:func:`forward_grid`), the table is inverted on the measured coordinates ``(s, p)`` of
:func:`measured_coordinates` (:func:`build_table`, a :class:`CoverageTable` of the factors ``k_sigma``,
``k_albedo`` and a validity flag), and per pixel :func:`lookup` / :class:`TruncationCorrection` apply it
(ONNX-exportable ops).  A pixel is masked (``OUTSIDE_COVERAGE``) only where it is out of the table's range
*and* the estimator's rule says its lobe leaves the cone.  Exact for isotropic Ward lobes, approximate for
longer-tailed models (GGX); the view is along the cone axis (the setting of eq. 9).  Tables are versioned
(:data:`TABLE_VERSION`) and cached per cone angle under ``coverage/`` of ``$ROUGHTORCH_CACHE`` or
``~/.cache/roughtorch`` (:func:`get_table`, :func:`save_table`, :func:`load_table`).

The construction (coordinates, forward and inverse tables, validity rules) and the measured accuracy
(``tests/test_coverage.py``) are in ``docs/coverage-correction.md``.

References:
    Ghosh, A., Chen, T., Peers, P., Wilson, C. A., Debevec, P. (2009). Estimating Specular Roughness and
    Anisotropy from Second Order Spherical Gradient Illumination. Computer Graphics Forum 28(4), §5.1-5.2
    (limited coverage, eq. 9).
    Ma, W.-C., Hawkins, T., Peers, P., Chabert, C.-F., Weiss, M., Debevec, P. (2007). Rapid Acquisition of
    Specular and Diffuse Normal Maps from Polarized Spherical Gradient Illumination. EGSR (the spherical
    gradient moments the limited set extends).
    Ward, G. J. (1992). Measuring and Modeling Anisotropic Reflection. SIGGRAPH '92, Computer Graphics 26(2)
    (the lobes of the table).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ._float64 import Float64Module
from .errors import RoughtorchError
from .io.atomic import atomic_file
from .statistics import clamp_nan

__all__ = [
    "MAX_ALBEDO_FACTOR",
    "MAX_GAIN",
    "TABLE_VERSION",
    "CoverageTable",
    "TruncationCorrection",
    "build_table",
    "forward_grid",
    "get_table",
    "load_table",
    "lookup",
    "lookup_gradients",
    "measured_coordinates",
    "round_trip_accuracy",
    "save_table",
]

TABLE_VERSION = 3
MAX_ALBEDO_FACTOR = 2.5
"""Largest albedo correction (sphere M0 / cone M0) the table accepts: at least 40 % of the lobe inside."""

_ALPHA = (0.01, 0.9, 56)  # Ward alpha: log grid (min, max, nodes)
_PSI_NODES = 48  # mirror angle: [0, gamma], quadratic spacing (dense at the edge)
_LOG_S = (math.log(0.008), math.log(0.75), 128)  # inverse grid: log s
_P_NODES = 128  # inverse grid: p in [0, sin(gamma)]
_PROBES = 96  # held-out lobes of the accuracy check
MAX_GAIN = 8.0
"""Largest ``d log(alpha) / d log(s)`` accepted (the noise gain of the inversion): where truncation saturates
the measured sigma, an error of 1 % in it becomes up to 8 % in the corrected roughness (Ward alpha 0.4 under
a 50 deg cone with the mirror direction 20-28 deg off the axis has a gain of 5-8)."""


@dataclass
class CoverageTable:
    """The inverse table of one cone angle.

    Attributes:
        half_angle: the cone's half-angle (radians).
        log_s: ``(Ns,)`` nodes of ``log s``; p: ``(Np,)`` nodes of ``p``.
        values: ``(Ns, Np, 3)`` float64: ``k_sigma``, ``k_albedo``, valid (1/0).
        info: build settings and the forward grid's ranges (reported).

    Examples:
        A hand-made 2 x 2 table of constant factors (a real one comes from :func:`build_table`):

        >>> g = math.radians(50)
        >>> const = np.stack([np.full((2, 2), 1.1), np.full((2, 2), 1.3), np.ones((2, 2))], -1)
        >>> t = CoverageTable(g, np.log([0.02, 0.2]), np.array([0.0, math.sin(g)]), const)  # a 2 x 2 table
        >>> t.key(), t.values.shape
        ('cone-50.000000deg-v3', (2, 2, 3))
    """

    half_angle: float
    log_s: np.ndarray
    p: np.ndarray
    values: np.ndarray
    info: dict = field(default_factory=dict)
    version: int = TABLE_VERSION

    def key(self) -> str:
        return f"cone-{math.degrees(self.half_angle):.6f}deg-v{self.version}"


def measured_coordinates(m0: Tensor, m1x: Tensor, m1y: Tensor, m2xx: Tensor, m2yy: Tensor) -> tuple[Tensor, Tensor]:
    """``(s, p)`` from moments (any matching shapes; 0 where ``M0 <= 0``): ``mu = M1/M0``,
    ``s = sqrt((M2_xx/M0 - mu_x^2 + M2_yy/M0 - mu_y^2) / 2)`` (the estimator's limited sigma) and
    ``p = |(mu_x, mu_y)|`` (the mean's offset from the axis), ``docs/coverage-correction.md``.

    Examples:
        A lobe of energy 2 with mean ``(0.1, 0)`` and variance ``0.0025`` on both axes, and an empty pixel:

        >>> f = lambda *v: torch.tensor(v, dtype=torch.float64)
        >>> s, p = measured_coordinates(f(2.0, 0.0), f(0.2, 0.0), f(0.0, 0.0), f(0.025, 0.0), f(0.005, 0.0))
        >>> s.round(decimals=6).tolist(), p.round(decimals=6).tolist()
        ([0.05, 0.0], [0.1, 0.0])
    """
    ok = m0 > 0
    inv = torch.where(ok, 1.0 / torch.where(ok, m0, 1.0), 0.0)
    mx, my = m1x * inv, m1y * inv
    var = 0.5 * (m2xx * inv - mx * mx + m2yy * inv - my * my)
    return torch.sqrt(var.clamp_min(0.0)), torch.sqrt(mx * mx + my * my)


def _moments(half_angle: float | None, alpha: np.ndarray, psi: np.ndarray, rule) -> tuple[Tensor, ...]:
    """Ward moments of the configurations ``(alpha[i], psi[i])`` under the cone (or the sphere: None)."""
    from .sim.lobe_kernel import lobe_moments
    from .sim.reflectance import lobe_scale

    a = torch.from_numpy(np.asarray(alpha, dtype=np.float64).reshape(-1))
    beta = torch.from_numpy(np.asarray(psi, dtype=np.float64).reshape(-1) / 2)
    N = a.shape[0]
    n = torch.stack([torch.sin(beta), torch.zeros_like(beta), torch.cos(beta)], 1)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(N, 3).contiguous()
    r = 2 * (n * v).sum(1, keepdim=True) * n - v
    t = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand(N, 3).contiguous()
    params = {"alpha_u": a, "alpha_v": a.clone()}
    axis = None if half_angle is None else v.clone()
    cos_half = None if half_angle is None else math.cos(half_angle)
    return lobe_moments("ward", r, n, v, t, params, lobe_scale(params, n[:, 2]), rule, torch.float64, axis,
                        cos_half)


def forward_grid(half_angle: float, rule=None, probes: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> dict[str, np.ndarray]:
    """The forward table (``docs/coverage-correction.md``): axes ``log_alpha (Na,)``, ``psi (Npsi,)`` and
    ``(Na, Npsi)`` arrays ``s_cone``, ``p_cone``, ``m0_cone``, ``s_sphere``, ``p_sphere``, ``m0_sphere`` (float64).

    ``probes = (alpha (K,), psi (K,))``: extra configurations integrated in the same pass (one simulator
    call per emitter), returned as ``probe_s_cone`` etc. ``(K,)``.

    Not run as a doctest: one call integrates 56 x 48 lobes twice with the simulator (seconds);
    ``tests/test_coverage.py`` runs it through :func:`build_table`.
    """
    from .sim.quadrature import DEFAULT_RULE

    rule = DEFAULT_RULE if rule is None else rule
    la = np.linspace(math.log(_ALPHA[0]), math.log(_ALPHA[1]), _ALPHA[2])
    u = np.linspace(0.0, 1.0, _PSI_NODES)
    psi = half_angle * (1.0 - (1.0 - u) ** 2)  # dense toward the cone's edge, where truncation changes fast
    out: dict[str, np.ndarray] = {"log_alpha": la, "psi": psi}
    shape = (la.size, psi.size)
    A, P = np.meshgrid(np.exp(la), psi, indexing="ij")
    A, P = A.reshape(-1), P.reshape(-1)
    G = A.size
    if probes is not None:
        A, P = np.concatenate([A, probes[0]]), np.concatenate([P, probes[1]])
    for name, g in (("cone", half_angle), ("sphere", None)):
        m0, m1, m2 = _moments(g, A, P, rule)
        s, p = measured_coordinates(m0, m1[:, 0], m1[:, 1], m2[:, 0, 0], m2[:, 1, 1])
        for key, x in (("s", s), ("p", p), ("m0", m0)):
            out[f"{key}_{name}"] = x[:G].numpy().reshape(shape)
            if probes is not None:
                out[f"probe_{key}_{name}"] = x[G:].numpy()
    return out


def _bilinear(grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``grid (Nx, Ny)`` at fractional indices ``x, y`` (clamped)."""
    nx, ny = grid.shape
    x = np.clip(x, 0, nx - 1 - 1e-9)
    y = np.clip(y, 0, ny - 1 - 1e-9)
    i, j = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - i, y - j
    return ((1 - fx) * (1 - fy) * grid[i, j] + fx * (1 - fy) * grid[i + 1, j] + (1 - fx) * fy * grid[i, j + 1]
            + fx * fy * grid[i + 1, j + 1])


def build_table(half_angle: float, rule=None, iterations: int = 40) -> CoverageTable:
    """Forward grid -> inverse table by Newton on the forward interpolant (``docs/coverage-correction.md``;
    float64).  A build takes about 5 s on one free core (``tests/test_coverage.py``, ``test_build_and_cache``),
    too long for a doctest; that test runs it and checks the held-out accuracy in ``info["accuracy"]``."""
    if not (0.0 < half_angle < math.pi / 2):
        raise RoughtorchError(f"coverage correction: cone half-angle must be in (0, 90) deg, got "
                              f"{math.degrees(half_angle):g}")
    rng = np.random.default_rng(1)  # held-out lobes for the table's own accuracy (round_trip_accuracy)
    probes = (np.exp(rng.uniform(math.log(0.03), math.log(0.6), _PROBES)), rng.uniform(0.0, half_angle, _PROBES))
    fw = forward_grid(half_angle, rule, probes)
    ls_f = np.log(np.maximum(fw["s_cone"], 1e-300))
    pf = fw["p_cone"]
    na, npsi = ls_f.shape
    log_s = np.linspace(*_LOG_S[:2], _LOG_S[2])
    pn = np.linspace(0.0, math.sin(half_angle), _P_NODES)
    T_ls, T_p = np.meshgrid(log_s, pn, indexing="ij")
    T_ls, T_p = T_ls.reshape(-1), T_p.reshape(-1)
    # start: alpha index from the psi = 0 column (monotone in alpha), psi from p ~ sin(psi)
    x = np.interp(T_ls, ls_f[:, 0], np.arange(na, dtype=np.float64))
    y = np.interp(np.arcsin(np.clip(T_p, 0, 1)), fw["psi"], np.arange(npsi, dtype=np.float64))
    h = 1e-4
    for _ in range(iterations):
        f1, f2 = _bilinear(ls_f, x, y) - T_ls, _bilinear(pf, x, y) - T_p
        j11 = (_bilinear(ls_f, x + h, y) - _bilinear(ls_f, x - h, y)) / (2 * h)
        j12 = (_bilinear(ls_f, x, y + h) - _bilinear(ls_f, x, y - h)) / (2 * h)
        j21 = (_bilinear(pf, x + h, y) - _bilinear(pf, x - h, y)) / (2 * h)
        j22 = (_bilinear(pf, x, y + h) - _bilinear(pf, x, y - h)) / (2 * h)
        det = j11 * j22 - j12 * j21
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        dx = -(j22 * f1 - j12 * f2) / det
        dy = -(j11 * f2 - j21 * f1) / det
        step = np.maximum(1.0, np.hypot(dx, dy) / 2.0)  # at most 2 cells per step
        x = np.clip(x + dx / step, 0, na - 1)
        y = np.clip(y + dy / step, 0, npsi - 1)
    res = np.maximum(np.abs(_bilinear(ls_f, x, y) - T_ls), np.abs(_bilinear(pf, x, y) - T_p))
    k_sigma = _bilinear(fw["s_sphere"], x, y) / np.maximum(_bilinear(fw["s_cone"], x, y), 1e-300)
    k_albedo = _bilinear(fw["m0_sphere"], x, y) / np.maximum(_bilinear(fw["m0_cone"], x, y), 1e-300)
    inside = (x > 0) & (x < na - 1) & (y < npsi - 1)  # psi = 0 (y = 0) is a genuine boundary, not a clamp
    j11 = (_bilinear(ls_f, x + h, y) - _bilinear(ls_f, x - h, y)) / (2 * h)
    j12 = (_bilinear(ls_f, x, y + h) - _bilinear(ls_f, x, y - h)) / (2 * h)
    j21 = (_bilinear(pf, x + h, y) - _bilinear(pf, x - h, y)) / (2 * h)
    j22 = (_bilinear(pf, x, y + h) - _bilinear(pf, x, y - h)) / (2 * h)
    det = j11 * j22 - j12 * j21
    gain = np.abs(j22 / np.where(np.abs(det) > 1e-300, det, 1e-300)) * (fw["log_alpha"][1] - fw["log_alpha"][0])
    valid = ((res < 1e-7) & inside & (k_albedo <= MAX_ALBEDO_FACTOR) & (k_sigma >= 1.0 - 1e-6) & (k_sigma < 3.0)
             & (gain <= MAX_GAIN))
    k_sigma = np.where(valid, k_sigma, 1.0)
    k_albedo = np.where(valid, k_albedo, 1.0)
    shape = (log_s.size, pn.size)
    values = np.stack([k_sigma.reshape(shape), k_albedo.reshape(shape), valid.reshape(shape).astype(np.float64)], -1)
    info = {"model": "ward (isotropic)", "alpha_range": [_ALPHA[0], _ALPHA[1]], "alpha_nodes": _ALPHA[2],
            "psi_nodes": _PSI_NODES, "max_albedo_factor": MAX_ALBEDO_FACTOR, "max_gain": MAX_GAIN,
            "valid_fraction": float(valid.mean())}
    table = CoverageTable(float(half_angle), log_s, pn, values, info)
    table.info["accuracy"] = round_trip_accuracy(table, {k[6:]: torch.from_numpy(v) for k, v in fw.items()
                                                         if k.startswith("probe_")})
    return table


def round_trip_accuracy(table: CoverageTable, probe: dict[str, Tensor]) -> dict:
    """Relative errors of the looked-up factors against the simulator at held-out lobes (``probe``: the
    ``s_cone``, ``p_cone``, ``m0_cone``, ``s_sphere``, ``m0_sphere`` of Ward lobes with alpha in
    [0.03, 0.6] and mirror angles in [0, gamma]) that the table accepts: median, max and how many.

    Examples:
        A constant table (``k_sigma = 1.1``, ``k_albedo = 1.3``) against two probes whose true factors are
        1.21 and 1.3; the second probe's mean (``p = 0.9 > sin(50 deg)``) is outside the table:

        >>> g = math.radians(50)
        >>> const = np.stack([np.full((2, 2), 1.1), np.full((2, 2), 1.3), np.ones((2, 2))], -1)
        >>> t = CoverageTable(g, np.log([0.02, 0.2]), np.array([0.0, math.sin(g)]), const)  # a 2 x 2 table
        >>> f = lambda *v: torch.tensor(v, dtype=torch.float64)
        >>> probe = {"s_cone": f(0.05, 0.05), "p_cone": f(0.1, 0.9), "m0_cone": f(2.0, 2.0),
        ...          "s_sphere": f(0.0605, 0.0605), "m0_sphere": f(2.6, 2.6)}
        >>> {k: round(v, 4) for k, v in round_trip_accuracy(t, probe).items()}  # 1.1 / 1.21 - 1 = -0.0909
        {'points': 1, 'of': 2, 'k_sigma_median': 0.0909, 'k_sigma_max': 0.0909, 'k_albedo_median': 0.0,
         'k_albedo_max': 0.0}
    """
    sc, pc, c0 = probe["s_cone"], probe["p_cone"], probe["m0_cone"]
    ss, s0 = probe["s_sphere"], probe["m0_sphere"]
    points = int(sc.numel())
    v = torch.from_numpy(table.values)
    ks, ka, ok = lookup(v, float(table.log_s[0]), float(table.log_s[1] - table.log_s[0]),
                        float(table.p[1] - table.p[0]), sc, pc)
    es = (ks / (ss / sc) - 1).abs()[ok].numpy()
    ea = (ka / (s0 / c0) - 1).abs()[ok].numpy()
    if es.size == 0:
        return {"points": 0}
    return {"points": int(es.size), "of": points, "k_sigma_median": float(np.median(es)),
            "k_sigma_max": float(es.max()),
            "k_albedo_median": float(np.median(ea)), "k_albedo_max": float(ea.max())}


# ------------------------------------------------------------------------------------------ persistence
def save_table(table: CoverageTable, path) -> Path:
    """Write ``table`` as ``.npz`` atomically; returns the path.

    Examples:
        >>> g = math.radians(50)
        >>> const = np.stack([np.full((2, 2), 1.1), np.full((2, 2), 1.3), np.ones((2, 2))], -1)
        >>> t = CoverageTable(g, np.log([0.02, 0.2]), np.array([0.0, math.sin(g)]), const)  # a 2 x 2 table
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     back = load_table(save_table(t, Path(d) / "t.npz"))
        >>> back.key(), np.array_equal(back.values, t.values)
        ('cone-50.000000deg-v3', True)
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"half_angle": table.half_angle, "version": table.version, "info": table.info}
    with atomic_file(p, suffix=".npz") as tmp:
        np.savez_compressed(tmp, log_s=table.log_s, p=table.p, values=table.values, meta=np.array(json.dumps(meta)))
    return p


def load_table(path) -> CoverageTable:
    """Read a table of :func:`save_table`; refuses another version or another file (RoughtorchError).

    Examples:
        (:func:`save_table` shows a round trip.)

        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = (Path(d) / "t.npz").write_text("not a table")
        ...     load_table(Path(d) / "t.npz")
        Traceback (most recent call last):
        ...
        roughtorch.errors.RoughtorchError: ...t.npz: not a roughtorch coverage table (...)
    """
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        t = CoverageTable(float(meta["half_angle"]), z["log_s"], z["p"], z["values"], meta.get("info", {}),
                          int(meta["version"]))
    except (OSError, KeyError, ValueError, TypeError) as err:
        raise RoughtorchError(f"{p}: not a roughtorch coverage table ({err})") from None
    if t.version != TABLE_VERSION or t.values.shape != (t.log_s.size, t.p.size, 3):
        raise RoughtorchError(f"{p}: coverage table version {t.version}, expected {TABLE_VERSION}")
    return t


def _cache_dir() -> Path:
    env = os.environ.get("ROUGHTORCH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "roughtorch"


_MEMO: dict[str, CoverageTable] = {}


def get_table(half_angle: float) -> CoverageTable:
    """The table of a cone angle: from memory, the cache (``coverage/``), or built now and cached
    (:func:`build_table`, seconds; ``tests/test_coverage.py`` runs the build and the cache round trip).
    ``info["source"]`` says which: ``"cache"``, ``"built"`` or built but not cached."""
    key = CoverageTable(float(half_angle), np.zeros(0), np.zeros(0), np.zeros((0, 0, 3))).key()
    if key in _MEMO:
        return _MEMO[key]
    path = _cache_dir() / "coverage" / f"{key}.npz"
    t = None
    if path.is_file():
        with contextlib.suppress(RoughtorchError):  # a damaged cache entry is rebuilt
            t = load_table(path)
            source = "cache"
    if t is None:
        t = build_table(half_angle)
        source = "built"
        try:
            save_table(t, path)
        except OSError:
            source = "built (not cached: the cache folder is not writable)"
    t.info = dict(t.info, source=source, path=str(path))
    _MEMO[key] = t
    return t


# ------------------------------------------------------------------------------------------ per pixel
def lookup(values: Tensor, log_s0: float, dlog_s: float, dp: float, s: Tensor, p: Tensor) -> tuple[Tensor, ...]:
    """Bilinear look-up of ``values (Ns, Np, 3)`` at measured ``s, p`` (any shape, same dtype).

    Returns ``k_sigma``, ``k_albedo`` and ``in_range`` (bool: inside the grid and all four corners valid).

    Examples:
        A 2 x 2 grid (``log s`` nodes ``log 0.05, log 0.1``; ``p`` nodes ``0, 0.1``) whose ``k_sigma`` grows
        along both axes: the cell's centre is the corners' mean; ``p = 0.2`` lies outside the grid:

        >>> v = torch.zeros(2, 2, 3, dtype=torch.float64)
        >>> v[..., 0] = torch.tensor([[1.0, 1.2], [1.4, 1.6]]); v[..., 1] = 1.5; v[..., 2] = 1.0
        >>> s = torch.full((2,), 0.05 * math.sqrt(2), dtype=torch.float64)
        >>> p = torch.tensor([0.05, 0.2], dtype=torch.float64)
        >>> ks, ka, ok = lookup(v, math.log(0.05), math.log(2.0), 0.1, s, p)
        >>> round(float(ks[0]), 6), round(float(ka[0]), 6), ok.tolist()
        (1.3, 1.5, [True, False])
    """
    Ns, Np = int(values.shape[0]), int(values.shape[1])  # static table size (ints, not traced shapes)
    ls = torch.log(s.clamp_min(1e-30))
    x = (ls - log_s0) / dlog_s
    y = p / dp
    in_grid = (x >= 0) & (x <= Ns - 1) & (y >= 0) & (y <= Np - 1)  # False for NaN
    x = clamp_nan(x, 0.0, float(Ns - 1))  # float bounds: the exporter's clamp takes one kind
    y = clamp_nan(y, 0.0, float(Np - 1))
    i, j = torch.floor(x).clamp(max=float(Ns - 2)), torch.floor(y).clamp(max=float(Np - 2))  # the last cell includes its end
    fx, fy = x - i, y - j
    i, j = i.to(torch.long), j.to(torch.long)
    flat = values.reshape(Ns * Np, 3)
    base = (i * Np + j).reshape(-1)
    c00 = flat.index_select(0, base)
    c10 = flat.index_select(0, base + Np)
    c01 = flat.index_select(0, base + 1)
    c11 = flat.index_select(0, base + Np + 1)
    fx, fy = fx.reshape(-1, 1), fy.reshape(-1, 1)
    v = (1 - fx) * (1 - fy) * c00 + fx * (1 - fy) * c10 + (1 - fx) * fy * c01 + fx * fy * c11
    allv = torch.minimum(torch.minimum(c00[:, 2], c10[:, 2]), torch.minimum(c01[:, 2], c11[:, 2]))
    shape = s.shape
    return v[:, 0].reshape(shape), v[:, 1].reshape(shape), in_grid & (allv.reshape(shape) > 0.5)


def lookup_gradients(values: Tensor, log_s0: float, dlog_s: float, dp: float, s: Tensor,
                     p: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Derivatives of :func:`lookup`'s factors with respect to the measured ``s`` and ``p`` (any shape).

    The exact derivatives of the bilinear interpolant inside the cell that :func:`lookup` reads (what
    forward-mode autodiff of :func:`lookup` gives, in closed form: the same gathers, so ONNX-exportable):
    ``dv/dx = (1 - fy)(c10 - c00) + fy (c11 - c01)``, ``dv/dy = (1 - fx)(c01 - c00) + fx (c11 - c10)``, with
    ``dx/ds = 1 / (s dlog_s)`` and ``dy/dp = 1 / dp``.  Returns ``(dk_sigma/ds, dk_sigma/dp, dk_albedo/ds,
    dk_albedo/dp)``, 0 where ``lookup`` is not ``in_range`` (the factors are then 1, constants).  Used by the
    standard errors of the corrected estimate (:mod:`roughtorch.uncertainty.cone`).

    Examples:
        The grid of :func:`lookup`'s example: ``k_sigma`` grows by 0.4 per ``log 2`` of ``s`` and by 0.2 per
        0.1 of ``p``; ``k_albedo`` is constant:

        >>> v = torch.zeros(2, 2, 3, dtype=torch.float64)
        >>> v[..., 0] = torch.tensor([[1.0, 1.2], [1.4, 1.6]]); v[..., 1] = 1.5; v[..., 2] = 1.0
        >>> s = torch.full((1,), 0.05 * math.sqrt(2), dtype=torch.float64)
        >>> g = lookup_gradients(v, math.log(0.05), math.log(2.0), 0.1, s, torch.tensor([0.05], dtype=torch.float64))
        >>> round(float(g[0][0] * s[0]), 6), round(float(g[1][0]), 6), float(g[2][0]), float(g[3][0])
        (0.577078, 2.0, 0.0, 0.0)
    """
    Ns, Np = int(values.shape[0]), int(values.shape[1])
    ls = torch.log(s.clamp_min(1e-30))
    x = (ls - log_s0) / dlog_s
    y = p / dp
    in_grid = (x >= 0) & (x <= Ns - 1) & (y >= 0) & (y <= Np - 1)
    x = clamp_nan(x, 0.0, float(Ns - 1))
    y = clamp_nan(y, 0.0, float(Np - 1))
    i, j = torch.floor(x).clamp(max=float(Ns - 2)), torch.floor(y).clamp(max=float(Np - 2))
    fx, fy = (x - i).reshape(-1, 1), (y - j).reshape(-1, 1)
    base = (i.to(torch.long) * Np + j.to(torch.long)).reshape(-1)
    flat = values.reshape(Ns * Np, 3)
    c00, c10 = flat.index_select(0, base), flat.index_select(0, base + Np)
    c01, c11 = flat.index_select(0, base + 1), flat.index_select(0, base + Np + 1)
    dx = (1 - fy) * (c10 - c00) + fy * (c11 - c01)
    dy = (1 - fx) * (c01 - c00) + fx * (c11 - c10)
    allv = torch.minimum(torch.minimum(c00[:, 2], c10[:, 2]), torch.minimum(c01[:, 2], c11[:, 2]))
    shape = s.shape
    ok = in_grid & (allv.reshape(shape) > 0.5)
    okf = ok & (s > 0)
    ds = torch.where(okf, 1.0 / (torch.where(okf, s, 1.0) * dlog_s), 0.0)
    dpp = torch.where(ok, 1.0 / dp, 0.0)
    return (dx[:, 0].reshape(shape) * ds, dy[:, 0].reshape(shape) * dpp, dx[:, 1].reshape(shape) * ds,
            dy[:, 1].reshape(shape) * dpp)


class TruncationCorrection(Float64Module):
    """Per-pixel truncation correction of the limited estimate under a cone (``docs/coverage-correction.md``,
    *Per pixel*).

    Args:
        half_angle: the cone's half-angle (radians, below 90 deg); table: a :class:`CoverageTable` (default
            :func:`get_table`).

    Forward:
        ``m0, m1x, m1y, m2xx, m2yy`` luminance moment rows (any matching shape) -> ``k_sigma``, ``k_albedo``,
        ``in_range`` (bool), ``s`` (the measured limited sigma), ``p``.

    Examples:
        With a hand-made constant table (the default is the simulator-built one of :func:`get_table`): a
        lobe near the axis is corrected, one whose mean direction is outside the cone (``p = 0.9 >
        sin(50 deg)``) is out of range:

        >>> g = math.radians(50)
        >>> const = np.stack([np.full((2, 2), 1.1), np.full((2, 2), 1.3), np.ones((2, 2))], -1)
        >>> t = CoverageTable(g, np.log([0.02, 0.2]), np.array([0.0, math.sin(g)]), const)  # a 2 x 2 table
        >>> tc = TruncationCorrection(g, t)
        >>> f = lambda *v: torch.tensor(v, dtype=torch.float64)
        >>> out = tc(f(2.0, 2.0), f(0.2, 1.8), f(0.0, 0.0), f(0.025, 1.625), f(0.005, 0.005))
        >>> out["s"].round(decimals=6).tolist(), out["p"].round(decimals=6).tolist(), out["in_range"].tolist()
        ([0.05, 0.05], [0.1, 0.9], [True, False])
        >>> round(float(out["k_sigma"][0]), 6), round(float(out["k_albedo"][0]), 6)
        (1.1, 1.3)
    """

    def __init__(self, half_angle: float, table: CoverageTable | None = None) -> None:
        super().__init__()
        self.table_info = None
        t = get_table(half_angle) if table is None else table
        self.table_info = dict(t.info, half_angle_deg=math.degrees(t.half_angle), version=t.version)
        self.register_buffer("values", torch.from_numpy(np.ascontiguousarray(t.values, dtype=np.float64)))
        self.log_s0 = float(t.log_s[0])
        self.dlog_s = float(t.log_s[1] - t.log_s[0])
        self.dp = float(t.p[1] - t.p[0])

    def forward(self, m0: Tensor, m1x: Tensor, m1y: Tensor, m2xx: Tensor, m2yy: Tensor) -> dict[str, Tensor]:
        s, p = measured_coordinates(m0, m1x, m1y, m2xx, m2yy)
        ks, ka, ok = lookup(self.values.to(s), self.log_s0, self.dlog_s, self.dp, s, p)
        return {"k_sigma": ks, "k_albedo": ka, "in_range": ok, "s": s, "p": p}

    def gradients(self, s: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:func:`lookup_gradients` of this table at measured ``s``, ``p`` (``forward``'s ``s`` and ``p``)."""
        return lookup_gradients(self.values.to(s), self.log_s0, self.dlog_s, self.dp, s, p)
