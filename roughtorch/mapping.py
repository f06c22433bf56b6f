"""From model-independent roughness to BRDF-model parameters: view- and stage-aware look-up tables.

The paper (§5.2) maps its roughness to a model by "a scale factor or a look-up table".  A single scale is
not enough: the measured lobe of an isotropic Ward material foreshortens at oblique view (sigma_v/sigma_u
down to ~0.5 at 60 deg), the projected tangent drifts and the lobe's mean (hence the specular normal)
leaves the true normal.  This module tabulates the *forward* map with the simulator's quadrature and
inverts it per pixel.

**Forward table** (one per model and emitter).  Local frame: normal ``n = z``, view ``v = (sin th, 0, cos th)``
(plane of incidence = xz), tangent ``t = (cos ph, sin ph, 0)``; model parameters from the equivalent
roughness pair ``a_u >= a_v`` (Ward/Beckmann/GGX: ``alpha_u, alpha_v``; Blinn-Phong and Ashikhmin-Shirley:
exponents ``2 / a^2 - 2``, Walter et al. 2007).  The reflectance ``R(w) = f(w, v) max(0, n.w)`` is integrated
(:func:`roughtorch.sim.integrate_moments`, or LED sums for a stage) to ``M0, M1, M2``; from them, exactly as
the estimator does: ``mu = M1/M0``, ``Sigma = M2/M0 - mu mu^T``, ``r = mu/|mu|``, ``n_s = normalize(r + v)``.
Stored per node (axes ``log a_u`` x ``q = (a_v/a_u)^2`` x ``ph in [0, pi/2]`` x ``th``):

    0-2  ``(c_pp, c_ps, c_ss) / a_u^2``: the 2x2 covariance in the *measured frame* (below), which is
         nearly linear in ``(a_u^2, a_v^2)``, hence the ``q`` axis;
    3-4  ``(n_s . p, n_s . s) / a_u^2``: the specular normal's offset in the true frame ``(p, s, n)``;
    5    ``M0``: the lobe's albedo (divides the measured specular albedo);
    6    (stage tables) the spread across stage orientations of ``log sigma_v`` (0 for continuous).

Measured frame (computable from the estimator's maps alone): ``p' = normalize(v - (v.n_s) n_s)`` (the
branchless ONB of ``n_s`` where ``v = n_s``), ``s' = n_s x p'``, ``e_s = normalize(s' - (s'.r) r)``,
``e_p = e_s x r``.  Mirror symmetry ``y -> -y`` maps ``ph -> -ph`` and flips ``c_ps`` and the ``s`` offset,
so ``ph`` in ``[0, pi/2]`` with ``a_u >= a_v`` covers every case.

**Inverse** (per pixel, fixed iteration count, no data-dependent control flow, exportable): unknowns the
true normal ``n`` and the tangent-plane tensor ``Q = R(ph) diag(a_u^2, a_v^2) R(ph)^T`` in the frame
``(p, s)`` of ``n`` (smooth through isotropy, where ``ph`` is undefined).  Each iteration: one Newton step
for ``Q`` on the three covariance equations (Jacobian by finite differences of the interpolated table,
3x3 solved by the adjugate), then the normal is rotated by the minimal rotation taking the predicted
specular normal to the measured one.  Multilinear interpolation is an explicit 16-corner gather.

**From the estimator's maps** (:func:`measured_covariance`): the covariance is rebuilt from ``sigma_u``,
``sigma_v`` and the ``tangent`` map.  The estimator's default tangent is the major axis of the lobe pulled
back through the mirror reflection (:func:`roughtorch.statistics.halfvector_tangent`); inverting that
pull-back has two roots where the lobe's foreshortening rivals its anisotropy (oblique views of mildly
anisotropic or isotropic lobes).  Both candidates are inverted and the one whose corrected normal agrees
with the diffuse normal (an independent estimate, Ma et al. 2007) is kept; a ``lobe_axis`` map (the w-space
major axis), when given, removes the ambiguity altogether.

**Stage tables**: the same built with the LED sums of a ``lights.csv`` layout, the measured statistics
taken as the median over random orientations of the local frame (the stage is not rotation invariant) and
their spread stored; a pixel is *unresolved* (flag, never a confident wrong number) where the measured
minor sigma is below what the layout resolves (``roughtorch.calib.leds.resolvable_roughness`` of its
nearest-neighbour spacing, paper §5.3) or the orientation spread at the solution exceeds ``max_spread``.

Tables are versioned (:data:`TABLE_VERSION`), cached (``$ROUGHTORCH_CACHE`` or ``~/.cache/roughtorch``, keyed
by model + layout hash + version), shipped for the continuous emitter in ``roughtorch/data/lut_<model>.npz``
and built by ``roughtorch lut``; each carries its own round-trip accuracy on held-out off-grid points.
"""
from __future__ import annotations

import contextlib
import enum
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import RoughtorchError, ShapeError
from .io.atomic import atomic_file
from .statistics import (
    branchless_onb,
    cross,
    dot,
    eig2x2_symmetric,
    rotate_minimal,
    safe_normalize,
    sign_normalize_axis,
)

__all__ = [
    "TABLE_VERSION",
    "MAPPED_MODELS",
    "MappingReason",
    "MAPPING_REASON_TEXT",
    "MappingTable",
    "TableGrid",
    "build_table",
    "load_table",
    "save_table",
    "get_table",
    "shipped_table_path",
    "forward_lookup",
    "invert",
    "apply_mapping",
    "Mapping",
    "MappingModule",
    "MAPPING_OUTPUTS",
    "map_pixels",
    "export_mapping",
    "model_parameters",
    "measured_frame",
    "layout_hash",
    "add_model_maps",
    "measured_covariance",
    "round_trip_accuracy",
]

TABLE_VERSION = 1
MAPPED_MODELS = ("ward", "beckmann", "ggx", "blinn_phong", "ashikhmin_shirley")
_ISOTROPIC = {"blinn_phong"}
_EXPONENT = {"blinn_phong", "ashikhmin_shirley"}
_DATA = Path(__file__).resolve().parent / "data"


class MappingReason(enum.IntFlag):
    """Bit flags of the ``mapping_reason`` map."""

    INPUT_MASKED = 1
    OUT_OF_TABLE = 2
    NOT_CONVERGED = 4
    UNRESOLVED_BY_LAYOUT = 8
    NO_TANGENT = 16


MAPPING_REASON_TEXT = {
    MappingReason.INPUT_MASKED: "masked by the estimator (see reason)",
    MappingReason.OUT_OF_TABLE: "solution outside the table (roughness, anisotropy or view angle range)",
    MappingReason.NOT_CONVERGED: "inversion residual above tolerance (inconsistent statistics)",
    MappingReason.UNRESOLVED_BY_LAYOUT: "lobe narrower than the LED layout resolves (stage bias not correctable)",
    MappingReason.NO_TANGENT: "no tangent measured: isotropic inversion (mean variance)",
}


@dataclass(frozen=True)
class TableGrid:
    """Axes of a table: ``alpha`` (log-spaced, ``n_alpha`` from ``alpha_min`` to ``alpha_max``), ``q`` =
    ``(a_v / a_u)^2`` (``n_q`` uniform from ``q_min`` to 1; 1 node for isotropic models), ``phi``
    (``n_phi`` uniform on ``[0, pi/2]``), ``theta`` (``n_theta`` uniform on ``[0, theta_max]``)."""

    alpha_min: float = 0.02
    alpha_max: float = 0.6
    n_alpha: int = 14
    q_min: float = 0.04
    n_q: int = 9
    n_phi: int = 13
    theta_max_deg: float = 80.0
    n_theta: int = 17

    def axes(self, isotropic: bool = False) -> list[np.ndarray]:
        la = np.linspace(math.log(self.alpha_min), math.log(self.alpha_max), self.n_alpha)
        q = np.ones(1) if isotropic else np.linspace(self.q_min, 1.0, self.n_q)
        ph = np.zeros(1) if isotropic else np.linspace(0.0, math.pi / 2, self.n_phi)
        th = np.linspace(0.0, math.radians(self.theta_max_deg), self.n_theta)
        return [la, q, ph, th]


@dataclass
class MappingTable:
    """A forward table (module docstring) with its metadata.

    Attributes:
        model: BRDF model name.
        axes: 4 float64 arrays (log a_u, q, phi, theta).
        values: ``(Na, Nq, Np, Nt, 7)`` float32 table.
        emitter: ``"continuous"`` or ``"leds"``.
        layout: hash of the LED layout ('' for continuous).
        sigma_floor: measured sigma below which a stage does not resolve the lobe (0 for continuous).
        accuracy: round-trip report (dict).
        version: :data:`TABLE_VERSION` at build time.
    """

    model: str
    axes: list[np.ndarray]
    values: np.ndarray
    emitter: str = "continuous"
    layout: str = ""
    sigma_floor: float = 0.0
    accuracy: dict = field(default_factory=dict)
    version: int = TABLE_VERSION

    @property
    def isotropic(self) -> bool:
        return len(self.axes[1]) == 1

    def key(self) -> str:
        return f"{self.model}-{self.emitter}-{self.layout or 'none'}-v{self.version}"


# ------------------------------------------------------------------------------------------ model params
def model_parameters(model: str, a_u: torch.Tensor, a_v: torch.Tensor) -> dict[str, torch.Tensor]:
    """The model's parameters (``MODELS[model].params`` names) from the equivalent roughness pair."""
    if model not in MAPPED_MODELS:
        raise RoughtorchError(f"model: expected one of {MAPPED_MODELS}, got {model!r}")
    if model in ("ward", "beckmann", "ggx"):
        return {"alpha_u": a_u, "alpha_v": a_v}
    if model == "blinn_phong":
        return {"exponent": 2.0 / (a_u * a_u) - 2.0}
    return {"n_u": 2.0 / (a_u * a_u) - 2.0, "n_v": 2.0 / (a_v * a_v) - 2.0}


# ------------------------------------------------------------------------------------------ frames
def _plane_frame(n: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``p = normalize(v - (v.n) n)`` (ONB fallback where ``v ~ n``) and ``s = n x p``."""
    p0 = v - dot(v, n, keepdim=True) * n
    ok = (p0 * p0).sum(-1, keepdim=True) > 1e-14
    p, _ = safe_normalize(torch.where(ok, p0, torch.ones_like(p0)))
    fb, _ = branchless_onb(n)
    p = torch.where(ok, p, fb)
    return p, cross(n, p)


def measured_frame(ns: torch.Tensor, v: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The measured frame ``(e_p, e_s)`` orthogonal to ``r`` (module docstring), ``(..., 3)`` each."""
    _, s1 = _plane_frame(ns, v)
    es, _ = safe_normalize(s1 - dot(s1, r, keepdim=True) * r)
    return cross(es, r), es


def _cov_entries(cov, ep, es):
    sp = (cov @ ep[..., None])[..., 0]
    ss = (cov @ es[..., None])[..., 0]
    return (ep * sp).sum(-1), (es * sp).sum(-1), (es * ss).sum(-1)


def _stats(m0, m1, m2, v):
    """Measured ``(r, n_s, c_pp, c_ps, c_ss, M0)`` from moments (float64)."""
    mu = m1 / m0[..., None]
    cov = m2 / m0[..., None, None] - mu[..., :, None] * mu[..., None, :]
    r, _ = safe_normalize(mu)
    ns, _ = safe_normalize(r + v)
    ep, es = measured_frame(ns, v, r)
    return r, ns, _cov_entries(cov, ep, es)


# ------------------------------------------------------------------------------------------ building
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


def _reflectance(model, w, v, n, t, au, av):
    """``R(w) = f(w, v) max(0, n.w)`` for nodes ``w (N, K, 3)``; per-config vectors ``(N, 3)``."""
    from .brdf import evaluate

    prm = {k: p[:, None] for k, p in model_parameters(model, au, av).items()}
    f = evaluate(model, w, v[:, None].expand_as(w), n[:, None].expand_as(w), t[:, None].expand_as(w), **prm)
    return f * (w * n[:, None]).sum(-1).clamp_min(0.0)


def _pack(au, v, n, r, ns, c, m0, spread):
    p, s = _plane_frame(n, v)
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


def _forward_exact(model, au, av, n, v, t, leds=None, n_rot=16, rule=None):
    """Exact measured quantities ``(N, 7)`` for explicit local configurations (float64)."""
    from .sim import DEFAULT_RULE, integrate_moments

    rule = rule or DEFAULT_RULE
    if leds is None:
        r0 = 2 * dot(n, v, keepdim=True) * n - v
        scale = (torch.minimum(au, av) * dot(n, v, keepdim=True)[..., 0].clamp(0.1, 1.0)).clamp(2e-3, 1.0)

        def fn(w, idx):
            return _reflectance(model, w, v[idx], n[idx], t[idx], au[idx], av[idx])

        m0, m1, m2 = integrate_moments(fn, r0, n, scale, rule)
        r, ns, c = _stats(m0, m1, m2, v)
        return _pack(au, v, n, r, ns, c, m0, torch.zeros_like(m0))
    dirs, wts = leds
    Rs = _random_rotations(n_rot)
    outs = []
    for R in Rs:  # a fixed number of stage orientations (build time only)
        nr, vr, tr = n @ R.T, v @ R.T, t @ R.T
        chunk = 4096
        parts = []
        for i in range(0, nr.shape[0], chunk):
            sl = slice(i, i + chunk)
            w = dirs[None].expand(nr[sl].shape[0], -1, -1)
            Rv = _reflectance(model, w, vr[sl], nr[sl], tr[sl], au[sl], av[sl]) * wts
            m0 = Rv.sum(-1)
            m1 = Rv @ dirs
            m2 = torch.einsum("nk,ki,kj->nij", Rv, dirs, dirs)
            m0c = m0.clamp_min(torch.finfo(m0.dtype).tiny)
            r, ns, c = _stats(m0c, m1 @ R, R.T @ m2 @ R, v[sl])  # back to the local frame
            parts.append(torch.stack([*c, m0, *(ns - 0).unbind(-1)], -1))
        outs.append(torch.cat(parts))
    o = torch.stack(outs)  # (rot, N, 7): c_pp, c_ps, c_ss, m0, ns xyz
    med = o.median(0).values
    lam_minor = 0.5 * (o[..., 0] + o[..., 2]) - torch.sqrt((0.5 * (o[..., 0] - o[..., 2])) ** 2 + o[..., 1] ** 2)
    spread = 0.5 * torch.log(lam_minor.clamp_min(1e-12)).std(0)
    ns, _ = safe_normalize(med[:, 4:7])
    c = (med[:, 0], med[:, 1], med[:, 2])
    return _pack(au, v, n, None, ns, c, med[:, 3], spread)


def build_table(
    model: str,
    leds: tuple[torch.Tensor, torch.Tensor] | None = None,
    grid: TableGrid | None = None,
    n_rot: int = 16,
    accuracy_points: int = 200,
    rule=None,
) -> MappingTable:
    """Build the forward table of ``model`` for the continuous emitter or an LED layout ``(dirs (N,3), weights (N,))``.

    ``accuracy_points`` held-out random off-grid configurations are inverted to fill ``table.accuracy``
    (0 to skip).
    """
    if model not in MAPPED_MODELS:
        raise RoughtorchError(f"model: expected one of {MAPPED_MODELS}, got {model!r}")
    grid = grid or TableGrid()
    axes = grid.axes(model in _ISOTROPIC)
    au, av, n, v, t = _local_configs(axes)
    led64 = None
    floor = 0.0
    lay = ""
    if leds is not None:
        d = torch.as_tensor(leds[0], dtype=torch.float64)
        d = d / d.norm(dim=-1, keepdim=True)
        wt = torch.as_tensor(leds[1], dtype=torch.float64).reshape(-1)
        led64 = (d, wt)
        from .calib.leds import nearest_neighbour_angles, resolvable_roughness

        floor = resolvable_roughness(float(nearest_neighbour_angles(d).median()))
        lay = layout_hash(d, wt)
    vals = _forward_exact(model, au, av, n, v, t, led64, n_rot, rule)
    shape = [len(a) for a in axes] + [vals.shape[-1]]
    table = MappingTable(
        model, axes, vals.reshape(shape).to(torch.float32).numpy(), "leds" if leds is not None else "continuous",
        lay, floor,
    )
    if accuracy_points:
        table.accuracy = round_trip_accuracy(table, accuracy_points, leds=led64, n_rot=n_rot, rule=rule)
    return table


def layout_hash(directions: torch.Tensor, weights: torch.Tensor) -> str:
    """A short stable hash of an LED layout (rounded to 1e-9)."""
    a = np.round(np.concatenate([np.asarray(directions, np.float64).ravel(), np.asarray(weights, np.float64).ravel()]), 9)
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------ persistence
def save_table(table: MappingTable, path) -> Path:
    """Write a table as ``.npz`` (atomically: temporary name, then rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"model": table.model, "emitter": table.emitter, "layout": table.layout, "version": table.version,
            "sigma_floor": table.sigma_floor, "accuracy": table.accuracy}
    with atomic_file(p, suffix=".npz") as tmp:  # a unique temporary name: concurrent savers do not collide
        np.savez_compressed(tmp, values=table.values, a0=table.axes[0], a1=table.axes[1], a2=table.axes[2],
                            a3=table.axes[3], meta=np.array(json.dumps(meta)))
    return p


def load_table(path) -> MappingTable:
    """Read a table written by :func:`save_table`; refuses other versions."""
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        axes = [z[f"a{i}"] for i in range(4)]
        values = z["values"]
    except (OSError, KeyError, ValueError) as err:
        raise RoughtorchError(f"{p}: not a roughtorch look-up table ({err})") from None
    if meta.get("version") != TABLE_VERSION:
        raise RoughtorchError(f"{p}: table version {meta.get('version')}, expected {TABLE_VERSION}: rebuild with roughtorch lut")
    return MappingTable(meta["model"], axes, values, meta["emitter"], meta["layout"], float(meta["sigma_floor"]),
                        meta.get("accuracy", {}), meta["version"])


def shipped_table_path(model: str) -> Path:
    return _DATA / f"lut_{model}.npz"


def _cache_dir() -> Path:
    env = os.environ.get("ROUGHTORCH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "roughtorch"


_MEMO: dict[str, MappingTable] = {}


def get_table(model: str, leds: tuple[torch.Tensor, torch.Tensor] | None = None, build: bool = True) -> MappingTable:
    """The table for ``model`` and an emitter: shipped (continuous), cached, or built and cached (stages).

    Raises:
        RoughtorchError: unknown model, or no table and ``build=False``.
    """
    if model not in MAPPED_MODELS:
        raise RoughtorchError(f"model: expected one of {MAPPED_MODELS}, got {model!r}")
    lay = "" if leds is None else layout_hash(*leds)
    key = f"{model}-{lay or 'continuous'}-v{TABLE_VERSION}"
    if key in _MEMO:
        return _MEMO[key]
    if leds is None and shipped_table_path(model).is_file():
        path = shipped_table_path(model)
        t, source = load_table(path), "shipped"
    else:
        path = _cache_dir() / "lut" / f"{key}.npz"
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
    t.__dict__["source"] = source  # where this process got it (report); not part of the table
    t.__dict__["path"] = str(path)
    _MEMO[key] = t
    return t


# ------------------------------------------------------------------------------------------ interpolation
class _Interp:
    """Multilinear interpolation of a table on a regular grid, clamped to the grid.

    Vectorised for export: the ``2^D`` corners (``D`` = axes with more than one node) are one constant
    offset vector added to the base index, gathered with a single ``index_select`` and weighted by
    ``prod_d (bit_d ? f_d : 1 - f_d)``; no Python loop runs per call beyond building that graph.
    """

    def __init__(self, table: MappingTable, like: torch.Tensor) -> None:
        vals = torch.as_tensor(table.values).to(like)
        self.shape = tuple(vals.shape[:4])
        self.K = vals.shape[4]
        self.flat = vals.reshape(-1, self.K)
        self.active = [d for d in range(4) if self.shape[d] > 1]
        strides = [int(np.prod(self.shape[d + 1:])) for d in range(4)]
        axes = table.axes
        f64 = {"dtype": torch.float64}
        self.lo = torch.tensor([float(axes[d][0]) for d in self.active], **f64).to(like)
        self.inv_step = torch.tensor([1.0 / float(axes[d][1] - axes[d][0]) for d in self.active], **f64).to(like)
        self.umax = torch.tensor([self.shape[d] - 1.0 for d in self.active], **f64).to(like)
        self.imax = torch.tensor([self.shape[d] - 2.0 for d in self.active], **f64).to(like)
        self.strides = torch.tensor([strides[d] for d in self.active], dtype=torch.long, device=like.device)
        D = len(self.active)
        bits = torch.tensor([[(c >> k) & 1 for k in range(D)] for c in range(2 ** D)], dtype=torch.long,
                            device=like.device)
        self.offsets = (bits * self.strides).sum(-1)  # (2^D,)
        self.bits = bits.to(torch.bool)

    def __call__(self, coords: list[torch.Tensor]) -> torch.Tensor:
        """``coords``: 4 tensors of one shape ``(...)`` (log a_u, q, phi, theta) -> ``(..., K)``."""
        if not self.active:
            return self.flat[0].expand(*coords[0].shape, self.K)
        x = torch.stack([coords[d] for d in self.active], -1)  # (..., D)
        u = torch.minimum(torch.maximum((x - self.lo) * self.inv_step, torch.zeros_like(x)), self.umax)
        i0 = torch.minimum(torch.floor(u), self.imax)
        f = u - i0
        base = (i0.to(torch.long) * self.strides).sum(-1)  # (...)
        lin = base[..., None] + self.offsets  # (..., 2^D)
        w = torch.where(self.bits, f[..., None, :], 1.0 - f[..., None, :]).prod(-1)  # (..., 2^D)
        vals = torch.index_select(self.flat, 0, lin.reshape(-1)).reshape(*lin.shape, self.K)
        return (w[..., None] * vals).sum(-2)


def _q_to_params(Q):
    """``Q = (qpp, qps, qss)`` -> ``a_u^2 >= a_v^2``, ``cos/sin`` of the major axis in ``(p, s)``."""
    l1, l2, ct, st = eig2x2_symmetric(Q[..., 0], Q[..., 1], Q[..., 2])
    return l1, l2, ct, st


def forward_lookup(interp: _Interp, Q: torch.Tensor, theta: torch.Tensor, alpha_min: float) -> torch.Tensor:
    """Interpolated forward map at tangent-plane tensors ``Q (..., 3)`` and view angles ``theta (...)``.

    Returns ``(..., 7)``: predicted ``c_pp, c_ps, c_ss`` (absolute), ``n_s . p, n_s . s`` (absolute), ``M0``, spread.
    """
    l1, l2, ct, st = _q_to_params(Q)
    tiny = alpha_min * alpha_min * 1e-2
    l1c = l1.clamp_min(tiny)
    q = (l2.clamp_min(0.0) / l1c).clamp(0.0, 1.0)
    phi = torch.atan2(st, ct)  # (-pi/2, pi/2]
    sgn = torch.where(phi < 0, -1.0, 1.0).to(phi.dtype)
    out = interp([0.5 * torch.log(l1c), q, phi.abs(), theta])
    flip_mask = torch.tensor([False, True, False, False, True, False, False], device=Q.device)
    scale_mask = torch.tensor([True, True, True, True, True, False, False], device=Q.device)
    flip = torch.where(flip_mask, sgn[..., None], 1.0)
    scale = torch.where(scale_mask, l1c[..., None], 1.0)
    return out * flip * scale


def _solve3(J: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``J x = b`` for ``(..., 3, 3)`` by the adjugate (0 where singular)."""
    a, bb, c = J[..., 0, 0], J[..., 0, 1], J[..., 0, 2]
    d, e, f = J[..., 1, 0], J[..., 1, 1], J[..., 1, 2]
    g, h, i = J[..., 2, 0], J[..., 2, 1], J[..., 2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + bb * B + c * C
    adj = torch.stack([
        torch.stack([A, -(bb * i - c * h), bb * f - c * e], -1),
        torch.stack([B, a * i - c * g, -(a * f - c * d)], -1),
        torch.stack([C, -(a * h - bb * g), a * e - bb * d], -1),
    ], -2)
    ok = det.abs() > torch.finfo(J.dtype).tiny * 1e6
    inv_det = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
    return (adj @ b[..., None])[..., 0] * inv_det[..., None]


def _project_pd(Q, lo2, hi2):
    l1, l2, ct, st = _q_to_params(Q)
    l1 = l1.clamp(lo2, hi2)
    l2 = l2.clamp(lo2, hi2)
    c2, s2, cs = ct * ct, st * st, ct * st
    return torch.stack([l1 * c2 + l2 * s2, (l1 - l2) * cs, l1 * s2 + l2 * c2], -1)


def invert(
    table: MappingTable,
    r: torch.Tensor,
    ns: torch.Tensor,
    cov: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    v: torch.Tensor,
    isotropic: torch.Tensor | None = None,
    iterations: int = 10,
    start: bool = True,
) -> dict[str, torch.Tensor]:
    """Per-pixel inversion (module docstring).

    ``start=True`` starts the Newton iterations from one lookup in the resampled inverse table
    (:func:`inverse_table`), so a few iterations suffice (the exported graph stays small); ``False`` from
    ``n = n_s``, ``Q = C / 2``.

    Args:
        r, ns, v: ``(N, 3)`` measured reflection vector, specular normal and view vector.
        cov: measured ``(c_pp, c_ps, c_ss)`` ``(N,)`` each, in :func:`measured_frame`.
        isotropic: ``(N,)`` bool, pixels to invert with ``a_u = a_v`` on the trace only.
    Returns:
        dict of ``a_u, a_v (N,)``, ``normal, tangent (N, 3)``, ``theta (N,)``, ``residual (N,)`` (relative),
        ``albedo_factor (N,)`` (the lobe's ``M0``) and ``spread (N,)``.
    """
    interp = _Interp(table, r)
    amin, amax = float(math.exp(table.axes[0][0])), float(math.exp(table.axes[0][-1]))
    lo2, hi2 = (0.5 * amin) ** 2, (1.5 * amax) ** 2
    C = torch.stack(cov, -1)
    trace = (C[..., 0] + C[..., 2]).clamp_min(torch.finfo(C.dtype).tiny)
    iso = torch.zeros_like(trace, dtype=torch.bool) if isotropic is None else isotropic
    if table.isotropic:
        iso = torch.ones_like(iso)
    # start: n = n_s and Q = C / 2 (the measured frame is close to (p, s) carried onto the plane orthogonal
    # to r, and Ward's sigma ~ sqrt(2) alpha near normal view)
    n = ns
    Q = _project_pd(0.5 * C, lo2, hi2)
    Qiso = 0.25 * trace
    if start:
        # the inverse table's start where it explains the measurement better than the crude start (it
        # can be poor for measurements outside its range, e.g. a wrong root of the tangent pull-back)
        n_i, Q_i = _inverse_start(table, r, ns, C, v)
        Q_i = _project_pd(Q_i, lo2, hi2)

        def misfit(nn, QQ):
            F = forward_lookup(interp, QQ, torch.acos(dot(nn, v, keepdim=True)[..., 0].clamp(-1.0, 1.0)), amin)
            p, s = _plane_frame(nn, v)
            zs = torch.sqrt((1 - F[..., 3:4] ** 2 - F[..., 4:5] ** 2).clamp_min(0.0))
            ns_pred, _ = safe_normalize(F[..., 3:4] * p + F[..., 4:5] * s + zs * nn)
            return (C - F[..., :3]).abs().sum(-1) / trace + (ns_pred - ns).abs().sum(-1)

        use = misfit(n_i, Q_i) < misfit(n, Q)
        n = torch.where(use[..., None], n_i, n)
        Q = torch.where(use[..., None], Q_i, Q)
        Qiso = torch.where(use, (0.5 * (Q_i[..., 0] + Q_i[..., 2])).clamp(lo2, hi2), Qiso)
    eye_iso = torch.stack([torch.ones_like(trace), torch.zeros_like(trace), torch.ones_like(trace)], -1)
    eye3 = torch.eye(3, dtype=C.dtype, device=C.device)
    for _ in range(iterations):  # a fixed number of steps (exportable, no data-dependent control flow)
        cosv = dot(n, v, keepdim=True)[..., 0].clamp(-1.0, 1.0)
        theta = torch.acos(cosv)
        # one batched lookup: Q, Q + h e_k (finite-difference Jacobian), the isotropic trace and trace + h
        h = 1e-3 * (Q[..., 0] + Q[..., 2]).clamp_min(lo2)
        hi = 1e-3 * Qiso.clamp_min(lo2)
        Qs = torch.cat([Q[..., None, :], Q[..., None, :] + h[..., None, None] * eye3,
                        Qiso[..., None, None] * eye_iso[..., None, :],
                        (Qiso + hi)[..., None, None] * eye_iso[..., None, :]], -2)  # (N, 6, 3)
        Fs = forward_lookup(interp, Qs, theta[..., None].expand(Qs.shape[:-1]), amin)
        F0 = Fs[..., 0, :]
        J = ((Fs[..., 1:4, :3] - F0[..., None, :3]) / h[..., None, None]).transpose(-1, -2)
        step = _solve3(J, C - F0[..., :3])
        Qn = _project_pd(Q + step, lo2, hi2)
        # isotropic scalar Newton step on the trace
        ti, ti2 = Fs[..., 4, 0] + Fs[..., 4, 2], Fs[..., 5, 0] + Fs[..., 5, 2]
        slope = (ti2 - ti) / hi
        ok = slope.abs() > 0
        Qiso = (Qiso + torch.where(ok, (trace - ti) / torch.where(ok, slope, torch.ones_like(slope)), torch.zeros_like(slope))).clamp(lo2, hi2)
        Q = torch.where(iso[..., None], Qiso[..., None] * eye_iso, Qn)
        # normal update: rotate n by the rotation taking the predicted specular normal to the measured one
        F = forward_lookup(interp, Q, theta, amin)
        p, s = _plane_frame(n, v)
        xs, ys = F[..., 3:4], F[..., 4:5]
        zs = torch.sqrt((1 - xs * xs - ys * ys).clamp_min(0.0))
        ns_pred, _ = safe_normalize(xs * p + ys * s + zs * n)
        n, _ = safe_normalize(rotate_minimal(n, ns_pred, ns))
    cosv = dot(n, v, keepdim=True)[..., 0].clamp(-1.0, 1.0)
    theta = torch.acos(cosv)
    F = forward_lookup(interp, Q, theta, amin)
    res = (C - F[..., :3]).abs().sum(-1) / trace
    res = torch.where(iso, ((F[..., 0] + F[..., 2]) - trace).abs() / trace, res)
    l1, l2, ct, st = _q_to_params(Q)
    p, s = _plane_frame(n, v)
    t = ct[..., None] * p + st[..., None] * s
    return {
        "a_u": torch.sqrt(l1.clamp_min(0.0)),
        "a_v": torch.sqrt(l2.clamp_min(0.0)),
        "normal": n,
        "tangent": sign_normalize_axis(t),
        "theta": theta,
        "residual": res,
        "albedo_factor": F[..., 5],
        "spread": F[..., 6],
        "q": (l2 / l1.clamp_min(lo2)),
    }


def _inverse_axes(table: MappingTable) -> list[np.ndarray]:
    """Axes of the inverse table: ``0.5 log lambda1`` of the measured covariance, ``rho = sqrt(lambda2/lambda1)``,
    the measured major axis angle ``phi_m in [0, pi/2]`` in :func:`measured_frame`, and ``theta_s`` (specular
    normal to view)."""
    la, q, ph, th = table.axes
    lo, hi = math.log(0.5 * math.exp(la[0])), math.log(2.0 * math.exp(la[-1]))
    la_m = np.linspace(lo, hi, len(la))
    if table.isotropic:
        return [la_m, np.ones(1), np.zeros(1), th.copy()]
    rho = np.linspace(0.1, 1.0, len(q) + 1)
    return [la_m, rho, ph.copy(), th.copy()]


def inverse_table(table: MappingTable, iterations: int = 10) -> MappingTable:
    """The forward table resampled as an inverse table (memoised on ``table``).

    Each node is a measured lobe (axes of :func:`_inverse_axes`) in a canonical configuration
    (``n_s = z``, ``v`` in the xz plane); it is inverted with ``iterations`` Newton steps from the crude
    start and stored as ``(n . p_s, n . s_s, Q_pp, Q_ps, Q_ss)`` with ``Q`` divided by ``lambda1`` (``p_s, s_s``
    the plane frame of ``n_s``; ``Q`` in the plane frame of the true normal).  Used only as a start: the
    Newton iterations on the forward table that follow make the result independent of its resolution.
    """
    memo = table.__dict__.get("_inverse")
    if memo is not None:
        return memo
    digest = hashlib.sha256(np.ascontiguousarray(table.values, np.float32).tobytes()).hexdigest()[:16]
    path = _cache_dir() / "lut" / f"inverse-{table.key()}-{digest}-{iterations}.npz"
    if path.is_file():
        with contextlib.suppress(RoughtorchError):  # a damaged cache entry is rebuilt below
            inv = load_table(path)
            table.__dict__["_inverse"] = inv
            return inv
    axes = _inverse_axes(table)
    g = [torch.as_tensor(a, dtype=torch.float32) for a in axes]  # the table's precision
    L, Rh, P, T = (x.reshape(-1) for x in torch.meshgrid(*g, indexing="ij"))
    z = torch.zeros_like(T)
    ns = torch.stack([z, z, torch.ones_like(z)], -1)
    v = torch.stack([torch.sin(T), z, torch.cos(T)], -1)
    r = 2 * dot(ns, v, keepdim=True) * ns - v
    l1 = torch.exp(2 * L)
    l2 = l1 * Rh * Rh
    c, s_ = torch.cos(P), torch.sin(P)
    cov = (l1 * c * c + l2 * s_ * s_, (l1 - l2) * c * s_, l1 * s_ * s_ + l2 * c * c)  # in (e_p, e_s)
    iso = torch.ones_like(T, dtype=torch.bool) if table.isotropic else None
    out = invert(table, r, ns, cov, v, isotropic=iso, iterations=iterations, start=False)
    n = out["normal"]
    p_s, s_s = _plane_frame(ns, v)
    pt, st_ = _plane_frame(n, v)
    tt = out["tangent"]
    ct, sn = (tt * pt).sum(-1), (tt * st_).sum(-1)
    a2, b2 = out["a_u"] ** 2, out["a_v"] ** 2
    Q = torch.stack([a2 * ct * ct + b2 * sn * sn, (a2 - b2) * ct * sn, a2 * sn * sn + b2 * ct * ct], -1) / l1[:, None]
    vals = torch.cat([(n * p_s).sum(-1, keepdim=True), (n * s_s).sum(-1, keepdim=True), Q, torch.zeros_like(Q[:, :2])], -1)
    shape = [len(a) for a in axes] + [vals.shape[-1]]
    inv = MappingTable(table.model, axes, vals.reshape(shape).to(torch.float32).numpy(), table.emitter, table.layout)
    table.__dict__["_inverse"] = inv
    with contextlib.suppress(OSError):  # a read-only cache is not an error: the table stays in memory
        save_table(inv, path)
    return inv


def _inverse_start(table: MappingTable, r, ns, C, v):
    """Start ``(n (N, 3), Q (N, 3))`` of the inversion: one lookup in :func:`inverse_table`."""
    inv = inverse_table(table)
    interp = _Interp(inv, r)
    l1, l2, ct, st = eig2x2_symmetric(C[..., 0], C[..., 1], C[..., 2])
    l1c = l1.clamp_min(torch.finfo(C.dtype).tiny)
    rho = torch.sqrt((l2.clamp_min(0.0) / l1c).clamp(0.0, 1.0))
    phi = torch.atan2(st, ct)
    sgn = torch.where(phi < 0, -1.0, 1.0).to(phi.dtype)
    theta_s = torch.acos(dot(ns, v, keepdim=True)[..., 0].clamp(-1.0, 1.0))
    F = interp([0.5 * torch.log(l1c), rho, phi.abs(), theta_s])
    p_s, s_s = _plane_frame(ns, v)
    x, y = F[..., 0:1], sgn[..., None] * F[..., 1:2]
    zc = torch.sqrt((1 - x * x - y * y).clamp_min(0.0))
    n, _ = safe_normalize(x * p_s + y * s_s + zc * ns)
    Q = torch.stack([F[..., 2], sgn * F[..., 3], F[..., 4]], -1) * l1c[..., None]
    return n, Q


# ------------------------------------------------------------------------------------------ accuracy
def _angle(a, b, axial=False):
    c = (a * b).sum(-1)
    if axial:
        c = c.abs()
    return torch.acos(c.clamp(-1.0, 1.0))


def round_trip_accuracy(table: MappingTable, points: int = 200, seed: int = 1, leds=None, n_rot: int = 16,
                        rule=None, theta_max_deg: float = 60.0) -> dict:
    """Invert exact measurements of random off-grid configurations (view <= ``theta_max_deg``).

    Returns medians and 95th percentiles of the relative roughness error (both axes, in the equivalent
    ``alpha``: an exponent's relative error is about twice it), normal error and (anisotropic lobes,
    ``a_v/a_u < 0.8``) tangent error in degrees.  For stage tables the statistics cover the points the
    mapping calls resolvable (``resolvable_fraction`` of them), measured at one fixed stage orientation
    not among the build orientations.
    """
    g = np.random.default_rng(seed)
    la0, la1 = table.axes[0][0], table.axes[0][-1]
    au = np.exp(g.uniform(la0 + 0.1, la1 - 0.1, points))
    q = np.ones(points) if table.isotropic else g.uniform(max(table.axes[1][0], 0.1), 1.0, points)
    av = au * np.sqrt(q)
    th = np.radians(g.uniform(0.0, theta_max_deg, points))
    ph = g.uniform(0, math.pi, points)
    t64 = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    au_t, av_t, th_t, ph_t = t64(au), t64(av), t64(th), t64(ph)
    z = torch.zeros_like(th_t)
    n = torch.stack([z, z, torch.ones_like(z)], -1)
    v = torch.stack([torch.sin(th_t), z, torch.cos(th_t)], -1)
    t = torch.stack([torch.cos(ph_t), torch.sin(ph_t), z], -1)
    m = _measure(table.model, au_t, av_t, n, v, t, leds, n_rot, rule)
    out = invert(table, m["r"], m["ns"], m["cov"], v)
    keep = torch.ones_like(au_t, dtype=torch.bool)
    if table.emitter == "leds":  # report on the pixels the mapping would call resolvable
        c = m["cov"]
        sv_meas = torch.sqrt((0.5 * (c[0] + c[2]) - torch.sqrt((0.5 * (c[0] - c[2])) ** 2 + c[1] ** 2)).clamp_min(0.0))
        keep = (sv_meas >= table.sigma_floor) & (out["spread"] <= 0.05)
    eu = (out["a_u"] / au_t - 1).abs()[keep]
    ev = (out["a_v"] / av_t - 1).abs()[keep]
    en = torch.rad2deg(_angle(out["normal"], n))[keep]
    et = torch.rad2deg(_angle(out["tangent"], t, axial=True))[torch.as_tensor(q < 0.64) & keep]
    e_ns = torch.rad2deg(_angle(m["ns"], n))[keep]
    pct = lambda x, p: float(np.percentile(x.numpy(), p)) if x.numel() else 0.0  # noqa: E731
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


def _measure(model, au, av, n, v, t, leds=None, n_rot=16, rule=None, rotation=None):
    """Exact measured ``r, n_s, cov`` (measured frame) for configurations (continuous or one stage orientation)."""
    from .sim import DEFAULT_RULE, integrate_moments

    if leds is None:
        r0 = 2 * dot(n, v, keepdim=True) * n - v
        scale = (torch.minimum(au, av) * dot(n, v, keepdim=True)[..., 0].clamp(0.1, 1.0)).clamp(2e-3, 1.0)

        def fn(w, idx):
            return _reflectance(model, w, v[idx], n[idx], t[idx], au[idx], av[idx])

        m0, m1, m2 = integrate_moments(fn, r0, n, scale, rule or DEFAULT_RULE)
    else:
        dirs, wts = leds
        R = _random_rotations(1, seed=12345)[0] if rotation is None else rotation
        nr, vr, tr = n @ R.T, v @ R.T, t @ R.T
        w = dirs[None].expand(n.shape[0], -1, -1)
        Rv = _reflectance(model, w, vr, nr, tr, au, av) * wts
        m0 = Rv.sum(-1).clamp_min(1e-300)
        m1 = (Rv @ dirs) @ R
        m2 = R.T @ torch.einsum("nk,ki,kj->nij", Rv, dirs, dirs) @ R
    r, ns, c = _stats(m0, m1, m2, v)
    return {"r": r, "ns": ns, "cov": c, "m0": m0}


# ------------------------------------------------------------------------------------------ maps
def measured_covariance(
    r: torch.Tensor,
    ns: torch.Tensor,
    v: torch.Tensor,
    tangent: torch.Tensor,
    sigma_u: torch.Tensor,
    sigma_v: torch.Tensor,
    convention: str = "halfvector",
    lobe_axis: torch.Tensor | None = None,
    both: bool = False,
):
    """The w-space 2x2 covariance ``(c_pp, c_ps, c_ss)`` in :func:`measured_frame` from the estimator's maps.

    ``sigma_u, sigma_v`` are its eigenvalues' square roots; its axes come from (in order of preference):

    * ``lobe_axis`` ``(N, 3)``: the w-space major axis itself;
    * ``convention="projection"``: ``tangent`` is that axis projected along ``n_s`` onto the plane
      orthogonal to ``n_s`` (paper §5.2), so the axis is the vector orthogonal to ``r`` projecting onto it;
    * ``convention="halfvector"``: ``tangent`` is the major axis of ``H = L^-1 S L^-T`` with
      ``L u = 2 (v.n_s) u + 2 (v.u) n_s`` (:func:`roughtorch.statistics.halfvector_tangent`).  With
      ``x = L t``, ``y = L (n_s x t)``, ``S = h1 x x^T + h2 y y^T`` and ``tr S``, ``det S`` fixed by the sigmas,
      ``h1`` solves ``X h1^2 - T h1 + D Y / G = 0`` (``X = |x|^2``, ``Y = |y|^2``, ``G = det[x y]^2``,
      ``T = su^2 + sv^2``, ``D = su^2 sv^2``).  The root with ``h1 >= h2`` is taken; where both qualify (the
      lobe's foreshortening rivals its anisotropy) the data are ambiguous: the less anisotropic ``H`` comes
      first, and with ``both=True`` the result is ``(first, second, ambiguous)`` so the caller can decide (in
      :func:`apply_mapping`: the candidate whose corrected normal is closer to the diffuse normal).
    """
    ep, es = measured_frame(ns, v, r)
    su2, sv2 = sigma_u * sigma_u, sigma_v * sigma_v
    if lobe_axis is not None or convention == "projection":
        if lobe_axis is not None:
            a = lobe_axis
        else:
            nsr = (ns * r).sum(-1, keepdim=True)
            ok = nsr.abs() > 1e-3
            a = tangent - (tangent * r).sum(-1, keepdim=True) / torch.where(ok, nsr, torch.ones_like(nsr)) * ns
        a = a - (a * r).sum(-1, keepdim=True) * r
        a, alen = safe_normalize(a)
        fb, _ = branchless_onb(r)
        a = torch.where((alen > 0)[..., None], a, fb)
        b = cross(r, a)
        ca, cb = (ep * a).sum(-1), (es * a).sum(-1)
        da, db = (ep * b).sum(-1), (es * b).sum(-1)
        c = (su2 * ca * ca + sv2 * da * da, su2 * ca * cb + sv2 * da * db, su2 * cb * cb + sv2 * db * db)
        return (c, c, torch.zeros_like(su2, dtype=torch.bool)) if both else c
    if convention != "halfvector":
        raise RoughtorchError(f"tangent_convention: expected 'halfvector' or 'projection', got {convention!r}")
    t = tangent - (tangent * ns).sum(-1, keepdim=True) * ns
    t, tl = safe_normalize(t)
    fb, _ = branchless_onb(ns)
    t = torch.where((tl > 0)[..., None], t, fb)
    bt = cross(ns, t)
    vn = (v * ns).sum(-1, keepdim=True)
    x = 2 * vn * t + 2 * (v * t).sum(-1, keepdim=True) * ns
    y = 2 * vn * bt + 2 * (v * bt).sum(-1, keepdim=True) * ns
    xp, xs = (x * ep).sum(-1), (x * es).sum(-1)
    yp, ys = (y * ep).sum(-1), (y * es).sum(-1)
    tiny = torch.finfo(x.dtype).tiny
    X = (xp * xp + xs * xs).clamp_min(tiny)
    Y = (yp * yp + ys * ys).clamp_min(tiny)
    G = ((xp * ys - xs * yp) ** 2).clamp_min(tiny)
    T, D = su2 + sv2, su2 * sv2
    disc = (T * T - 4 * X * Y * D / G).clamp_min(0.0)
    sq = torch.sqrt(disc)
    h1p, h1m = (T + sq) / (2 * X), ((T - sq) / (2 * X)).clamp_min(tiny)
    h2p, h2m = (T - h1p * X) / Y, (T - h1m * X) / Y
    okp = (h1p >= h2p) & (h2p >= 0)
    okm = (h1m >= h2m) & (h2m >= 0)
    rp, rm = h2p / h1p.clamp_min(tiny), h2m / h1m.clamp_min(tiny)
    use_m = okm & (~okp | (rm > rp))  # ambiguous: the less anisotropic H first

    def cov(h1, h2):
        h2 = h2.clamp_min(0.0)
        return h1 * xp * xp + h2 * yp * yp, h1 * xp * xs + h2 * yp * ys, h1 * xs * xs + h2 * ys * ys

    first = cov(torch.where(use_m, h1m, h1p), torch.where(use_m, h2m, h2p))
    if not both:
        return first
    return first, cov(torch.where(use_m, h1p, h1m), torch.where(use_m, h2p, h2m)), okp & okm

def _img_vec(x: torch.Tensor) -> torch.Tensor:
    v, _ = safe_normalize(x.permute(0, 2, 3, 1))
    return v


def _select(pick: torch.Tensor, a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per pixel ``b`` where ``pick (N,)`` else ``a`` (dicts of ``(N, ...)`` tensors)."""
    return {k: torch.where(pick.reshape(pick.shape + (1,) * (x.dim() - 1)), b[k], x) for k, x in a.items()}


def map_pixels(
    table: MappingTable,
    r: torch.Tensor,
    ns: torch.Tensor,
    v: torch.Tensor,
    tangent: torch.Tensor,
    sigma_u: torch.Tensor,
    sigma_v: torch.Tensor,
    lobe_axis: torch.Tensor | None = None,
    input_mask: torch.Tensor | None = None,
    diffuse_normal: torch.Tensor | None = None,
    iterations: int = 10,
    max_spread: float = 0.05,
    max_residual: float = 0.02,
    tangent_convention: str = "halfvector",
) -> dict[str, torch.Tensor]:
    """The per-pixel mapping on flat ``(N, ...)`` tensors (the body of :func:`apply_mapping` and
    :class:`MappingModule`; fixed iteration count, no data-dependent control flow).

    Args:
        r, ns, v: ``(N, 3)`` unit reflection vector, specular normal and view vector.
        tangent: ``(N, 3)`` the estimator's tangent (a zero vector: no tangent measured).
        sigma_u, sigma_v: ``(N,)`` measured sigmas.
        lobe_axis: ``(N, 3)`` the w-space major axis (the estimator's ``lobe_axis``); where it is non-zero it
            fixes the covariance's axes exactly, elsewhere ``tangent`` (``tangent_convention``) is used.
        input_mask: ``(N,)`` the estimator's mask (> 0: valid).
        diffuse_normal: ``(N, 3)``, used only where ``tangent`` must be inverted without a lobe axis: it
            breaks the half-vector pull-back's ambiguity (:func:`measured_covariance`).
    Returns:
        ``a_u, a_v (N,)``, ``normal, tangent (N, 3)`` (tangent: the measured one where none was inverted),
        ``reason (N,)`` int32 (:class:`MappingReason`), ``confident (N,)`` bool, ``residual``,
        ``albedo_factor (N,)``.
    """
    has_t = (tangent * tangent).sum(-1) > 0.25
    tn, _ = safe_normalize(tangent)
    iso = ~has_t
    c1, c2, amb = measured_covariance(r, ns, v, tn, sigma_u, sigma_v, tangent_convention, both=True)
    has_axis = None
    if lobe_axis is not None:
        has_axis = (lobe_axis * lobe_axis).sum(-1) > 0.25
        ca = measured_covariance(r, ns, v, tn, sigma_u, sigma_v, tangent_convention, lobe_axis)
        c1 = tuple(torch.where(has_axis, a, b) for a, b in zip(ca, c1))
        iso = iso & ~has_axis
    out = invert(table, r, ns, c1, v, isotropic=iso, iterations=iterations)
    if tangent_convention == "halfvector" and diffuse_normal is not None and not table.isotropic:
        # Fallback where no lobe axis is given: the pull-back is ambiguous where the lobe's foreshortening
        # rivals its anisotropy and both candidates reproduce the estimator's maps; the candidate whose
        # corrected normal agrees with the diffuse normal (Ma et al. 2007: an independent estimate) wins.
        nd, _ = safe_normalize(diffuse_normal)
        alt = invert(table, r, ns, c2, v, isotropic=iso, iterations=iterations)
        has_d = (nd * nd).sum(-1) > 0.25
        pick = amb & has_d & ((alt["normal"] * nd).sum(-1) > (out["normal"] * nd).sum(-1))
        pick = pick & (alt["residual"] <= max_residual)
        if has_axis is not None:
            pick = pick & ~has_axis
        out = _select(pick, out, alt)
    i32 = torch.int32
    reason = torch.zeros_like(sigma_u, dtype=i32)
    if input_mask is not None:
        reason = reason + (input_mask <= 0).to(i32) * int(MappingReason.INPUT_MASKED)
    amin, amax = float(math.exp(table.axes[0][0])), float(math.exp(table.axes[0][-1]))
    oot = (out["a_u"] > amax * 1.001) | (out["a_v"] < amin * 0.999) | (out["theta"] > float(table.axes[3][-1]))
    if not table.isotropic:
        oot = oot | ((out["q"] < float(table.axes[1][0]) * 0.999) & ~iso)
    reason = reason + oot.to(i32) * int(MappingReason.OUT_OF_TABLE)
    reason = reason + (~(out["residual"] <= max_residual)).to(i32) * int(MappingReason.NOT_CONVERGED)
    if table.emitter == "leds":
        unres = (sigma_v < table.sigma_floor) | (out["spread"] > max_spread)
        reason = reason + unres.to(i32) * int(MappingReason.UNRESOLVED_BY_LAYOUT)
    if not table.isotropic:
        reason = reason + iso.to(i32) * int(MappingReason.NO_TANGENT)
    confident = (reason == 0) | (reason == int(MappingReason.NO_TANGENT))
    tan_out = torch.where(iso[..., None], sign_normalize_axis(tn), out["tangent"])
    return {"a_u": out["a_u"], "a_v": out["a_v"], "normal": out["normal"], "tangent": tan_out, "reason": reason,
            "confident": confident, "residual": out["residual"], "albedo_factor": out["albedo_factor"]}


def _finite(x: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x))


def apply_mapping(
    maps: dict[str, torch.Tensor],
    view: torch.Tensor,
    model: str,
    table: MappingTable | None = None,
    iterations: int = 10,
    max_spread: float = 0.05,
    max_residual: float = 0.02,
    tangent_convention: str = "halfvector",
) -> dict[str, torch.Tensor]:
    """Add model parameters, corrected normals and tangents to the estimator's maps.

    Args:
        maps: the estimator's dict (``reflection``, ``specular_normal``, ``roughness`` (sigma_u, sigma_v),
            ``tangent``, ``mask``, and for the full method ``lobe_axis``; ``(B, C, H, W)``).
        view: ``(B|1, 3, H, W)`` unit vectors toward the camera.
        model: one of :data:`MAPPED_MODELS`.
        table: a :class:`MappingTable` (default: the shipped continuous-emitter table of ``model``).
        tangent_convention: how the estimator's ``tangent`` map was made (see :func:`measured_covariance`):
            ``"halfvector"`` (the estimator's default) or ``"projection"``.  Where a ``lobe_axis`` map is
            present and non-zero it is used instead (exact, no ambiguity); elsewhere the half-vector
            pull-back's ambiguity is broken by ``diffuse_normal`` when present.
    Returns:
        A new dict: the input maps plus ``brdf_<model>`` ``(B, P, H, W)`` (channels
        ``MODELS[model].params``), ``surface_normal`` and ``surface_tangent`` ``(B, 3, H, W)``,
        ``mapping_reason`` ``(B, 1, H, W)`` int32 (:class:`MappingReason`), ``mapping_mask`` ``(B, 1, H, W)``
        (1 where the mapping is confident), ``mapping_residual`` and ``lobe_albedo`` ``(B, 1, H, W)``.
        Unconfident pixels keep finite values.
    """
    if model not in MAPPED_MODELS:
        raise RoughtorchError(f"model: expected one of {MAPPED_MODELS}, got {model!r}")
    if tangent_convention not in ("halfvector", "projection"):
        raise RoughtorchError(f"tangent_convention: expected 'halfvector' or 'projection', got {tangent_convention!r}")
    table = table if table is not None else get_table(model)
    if table.model != model:
        raise RoughtorchError(f"table: built for {table.model!r}, expected {model!r}")
    for k in ("reflection", "specular_normal", "roughness", "tangent"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r} (estimator output)")
    rough = maps["roughness"]
    if rough.dim() != 4 or rough.shape[1] != 2:
        raise ShapeError(f"roughness: expected (B, 2, H, W), got {tuple(rough.shape)}")
    B, _, H, W = rough.shape
    if view.dim() != 4 or view.shape[1] != 3 or view.shape[2:] != (H, W) or view.shape[0] not in (1, B):
        raise ShapeError(f"view: expected ({B} or 1, 3, {H}, {W}), got {tuple(view.shape)}")
    for k in ("lobe_axis", "diffuse_normal"):
        if k in maps and (maps[k].dim() != 4 or maps[k].shape[1] != 3 or maps[k].shape[2:] != (H, W)
                          or maps[k].shape[0] not in (1, B)):
            raise ShapeError(f"{k}: expected ({B} or 1, 3, {H}, {W}), got {tuple(maps[k].shape)}")
    dt = rough.dtype
    work = torch.float64 if dt == torch.float64 else torch.float32

    def flat(x, k):
        return x.to(work).permute(0, 2, 3, 1).expand(B, H, W, k).reshape(-1, k)

    r = _img_vec(maps["reflection"].to(work)).reshape(-1, 3)
    ns = _img_vec(maps["specular_normal"].to(work)).reshape(-1, 3)
    v = _img_vec(view.to(work)).expand(B, H, W, 3).reshape(-1, 3)
    out = map_pixels(
        table, r, ns, v, flat(maps["tangent"], 3), rough[:, 0].to(work).reshape(-1), rough[:, 1].to(work).reshape(-1),
        lobe_axis=flat(maps["lobe_axis"], 3) if "lobe_axis" in maps else None,
        input_mask=maps["mask"][:, 0].reshape(-1) if "mask" in maps else None,
        diffuse_normal=flat(maps["diffuse_normal"], 3) if "diffuse_normal" in maps else None,
        iterations=iterations, max_spread=max_spread, max_residual=max_residual,
        tangent_convention=tangent_convention,
    )
    from .brdf import MODELS

    prm = model_parameters(model, out["a_u"], out["a_v"])
    chans = [prm[k] for k in MODELS[model].params]
    res = dict(maps)

    def img(x, k):
        return _finite(x).reshape(B, H, W, k).permute(0, 3, 1, 2).to(dt)

    res[f"brdf_{model}"] = img(torch.stack(chans, -1), len(chans))
    res["surface_normal"] = img(out["normal"], 3)
    res["surface_tangent"] = img(out["tangent"], 3)
    res["mapping_reason"] = out["reason"].reshape(B, 1, H, W)
    res["mapping_mask"] = out["confident"].to(dt).reshape(B, 1, H, W)
    res["mapping_residual"] = img(out["residual"], 1)
    res["lobe_albedo"] = img(out["albedo_factor"], 1)
    return res


class Mapping(nn.Module):
    """Module form of :func:`apply_mapping` for a fixed model and table (dict in, dict out)."""

    def __init__(self, model: str, table: MappingTable | None = None, iterations: int = 10) -> None:
        super().__init__()
        self.model = model
        self.table = table if table is not None else get_table(model)
        self.iterations = iterations

    def forward(self, maps: dict[str, torch.Tensor], view: torch.Tensor) -> dict[str, torch.Tensor]:
        return apply_mapping(maps, view, self.model, self.table, self.iterations)


MAPPING_OUTPUTS = ("params", "surface_normal", "surface_tangent", "mapping_mask", "mapping_reason")
"""Output order of :class:`MappingModule`."""


class MappingModule(nn.Module):
    """The exportable mapping (tensors in, tensors out) for the full method's maps.

    ``forward(reflection, specular_normal, roughness, tangent, lobe_axis, view, mask)`` with
    ``(B, 3, H, W)`` vectors, ``roughness (B, 2, H, W)``, ``mask (B, 1, H, W)`` returns the tuple
    :data:`MAPPING_OUTPUTS`: ``params (B, P, H, W)`` (``MODELS[model].params``), ``surface_normal``,
    ``surface_tangent (B, 3, H, W)``, ``mapping_mask (B, 1, H, W)`` (1: confident) and ``mapping_reason``
    ``(B, 1, H, W)`` int32.  Equal to :func:`apply_mapping` without a diffuse normal (the lobe axis makes it
    unnecessary); the tables are graph constants; the graph is one inverse-table lookup (the start) then
    ``iterations`` Newton steps of 2 single-gather lookups each.  On the shipped Ward table's round trip
    (200 points, view <= 60 deg) 2 steps give alpha error 0.24 % median / 1.2 % p95 and tangent 0.7 deg p95,
    10 steps 0.23 % / 1.06 % and 0.37 deg (apply_mapping's default).
    """

    def __init__(self, model: str, table: MappingTable | None = None, iterations: int = 2,
                 max_spread: float = 0.05, max_residual: float = 0.02) -> None:
        super().__init__()
        if model not in MAPPED_MODELS:
            raise RoughtorchError(f"model: expected one of {MAPPED_MODELS}, got {model!r}")
        self.model = model
        self.table = table if table is not None else get_table(model)
        if self.table.model != model:
            raise RoughtorchError(f"table: built for {self.table.model!r}, expected {model!r}")
        self.iterations = int(iterations)
        self.max_spread, self.max_residual = float(max_spread), float(max_residual)
        inverse_table(self.table)  # built (or read from the cache) now, not while tracing

    def forward(self, reflection, specular_normal, roughness, tangent, lobe_axis, view, mask):
        from .brdf import MODELS

        B, _, H, W = roughness.shape
        dt = roughness.dtype

        def flat(x, k):
            return x.permute(0, 2, 3, 1).reshape(-1, k)

        r, _ = safe_normalize(flat(reflection, 3))
        ns, _ = safe_normalize(flat(specular_normal, 3))
        v, _ = safe_normalize(flat(view.expand(B, 3, H, W), 3))
        out = map_pixels(self.table, r, ns, v, flat(tangent, 3), flat(roughness[:, 0:1], 1)[:, 0],
                         flat(roughness[:, 1:2], 1)[:, 0], lobe_axis=flat(lobe_axis, 3),
                         input_mask=flat(mask, 1)[:, 0], iterations=self.iterations,
                         max_spread=self.max_spread, max_residual=self.max_residual)
        prm = model_parameters(self.model, out["a_u"], out["a_v"])
        chans = torch.stack([prm[k] for k in MODELS[self.model].params], -1)

        def img(x):
            return _finite(x).reshape(B, H, W, x.shape[-1]).permute(0, 3, 1, 2).to(dt)

        return (img(chans), img(out["normal"]), img(out["tangent"]), img(out["confident"].to(dt)[:, None]),
                out["reason"].reshape(B, H, W, 1).permute(0, 3, 1, 2))


def export_mapping(path, model: str, table: MappingTable | None = None, iterations: int = 2,
                   example_size: tuple[int, int] = (4, 5)) -> Path:
    """Export :class:`MappingModule` to ONNX (``torch.onnx.export(dynamo=True)``, dynamic batch, H and W)."""
    mod = MappingModule(model, table, iterations).eval()
    H, W = example_size
    g = torch.Generator().manual_seed(0)
    vec = lambda: torch.nn.functional.normalize(torch.randn(2, 3, H, W, generator=g), dim=1)  # noqa: E731
    ex = (vec(), vec(), torch.rand(2, 2, H, W, generator=g), vec(), vec(), vec(), torch.ones(2, 1, H, W))
    dim = torch.export.Dim
    b, h, w = dim("batch", min=1), dim("height", min=1), dim("width", min=1)
    dyn = tuple({0: b, 2: h, 3: w} for _ in ex)
    program = torch.onnx.export(mod, ex, dynamo=True, dynamic_shapes=dyn,
                                input_names=["reflection", "specular_normal", "roughness", "tangent", "lobe_axis",
                                             "view", "mask"], output_names=list(MAPPING_OUTPUTS))
    path = Path(path)
    program.save(str(path))
    return path


def add_model_maps(
    maps: dict[str, np.ndarray],
    channels: dict[str, tuple[str, ...]],
    capture,
    model: str,
    device: str | torch.device = "cpu",
    rows_per_chunk: int = 128,
) -> dict:
    """Integration with ``roughtorch fit --model``: add the model maps to a fit's numpy maps in place.

    Args:
        maps: the fit's maps, float32 ``(C, H, W)`` numpy keyed by stem (``reflection``, ``specular_normal``,
            ``roughness``, ``tangent``, ``mask``), as in ``roughtorch.pipeline.FitResult.maps``.
        channels: the fit's stem -> channel names (what gets written); extended here.
        capture: the :class:`roughtorch.io.capture.Capture` (its ``camera`` gives the view vectors and its
            ``lights`` (an LEDEmitter or None) picks the stage-aware table).
        model: one of :data:`MAPPED_MODELS`.
    Adds ``brdf_<model>`` (the model's parameter names), ``surface_normal``, ``surface_tangent`` (X, Y, Z)
    and ``mapping_mask`` (Y: 1 where the mapping is confident); returns a JSON-able report section.
    """
    from .brdf import MODELS

    leds = None
    if getattr(capture, "lights", None) is not None:
        leds = (capture.lights.directions, capture.lights.weights)
    table = get_table(model, leds)
    dev = torch.device(device)
    view = capture.camera(dtype=torch.float32).to(dev)
    H, W = maps["roughness"].shape[1:]
    keys = ("reflection", "specular_normal", "roughness", "tangent", "mask", "diffuse_normal", "lobe_axis")
    parts: dict[str, list[np.ndarray]] = {}
    for r0 in range(0, H, rows_per_chunk):  # bounded memory: a fixed number of row bands
        sl = slice(r0, min(H, r0 + rows_per_chunk))
        m = {k: torch.from_numpy(np.ascontiguousarray(maps[k][:, sl])).to(dev)[None] for k in keys if k in maps}
        out = apply_mapping(m, view[:, :, sl], model, table)
        for k in (f"brdf_{model}", "surface_normal", "surface_tangent", "mapping_mask", "mapping_reason"):
            parts.setdefault(k, []).append(out[k][0].cpu().numpy())
    for k, v in parts.items():
        maps[k] = np.concatenate(v, axis=1).astype(np.int32 if k == "mapping_reason" else np.float32)
    channels[f"brdf_{model}"] = tuple(MODELS[model].params)
    channels["surface_normal"] = ("X", "Y", "Z")
    channels["surface_tangent"] = ("X", "Y", "Z")
    channels["mapping_mask"] = ("Y",)
    reason = maps["mapping_reason"][0]
    obj = maps["mask"][0] > 0 if "mask" in maps else np.ones((H, W), bool)
    counts = {MAPPING_REASON_TEXT[f]: int(((reason & int(f)) > 0)[obj].sum()) for f in MappingReason}
    stats = {}
    conf = (maps["mapping_mask"][0] > 0) & obj
    for i, name in enumerate(channels[f"brdf_{model}"]):
        vals = maps[f"brdf_{model}"][i][conf]
        stats[name] = {"median": float(np.median(vals)) if vals.size else None,
                       "p05": float(np.percentile(vals, 5)) if vals.size else None,
                       "p95": float(np.percentile(vals, 95)) if vals.size else None}
    note = None
    if getattr(capture, "coverage_deg", None) is not None and leds is None:
        note = "coverage cone: the continuous-emitter table is used (no cone-specific table)"
    lights = getattr(capture, "lights_file", None)
    return {"model": model, "table": table.key(), "emitter": table.emitter, "sigma_floor": table.sigma_floor,
            "table_source": table.__dict__.get("source", "given"), "table_file": table.__dict__.get("path"),
            "lights_file": None if lights is None or leds is None else str(lights),
            "table_accuracy": table.accuracy, "refinement": "off", "confident_pixels": int(conf.sum()),
            "object_pixels": int(obj.sum()), "flags": counts, "parameters": stats, "note": note}
