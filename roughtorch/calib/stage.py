"""Pattern tables for LED stages, and how well a discrete stage integrates (paper §5.1, §5.3).

**Drive tables.**  LED ``i`` driven at ``d`` in [0, 1] emits ``d`` times its own output.  The capture spec's
model is that in pattern mode LED ``i`` shines ``E(l_i) * weight_i`` (``weight`` = solid angle times relative
intensity, ``lights.csv``).  Its own output supplies the intensity factor, so the drive must supply the
solid-angle factor: ``d_pi = g_p * E_p(l_i) * s_i`` with ``s_i`` the LED's solid angle (``solid_angles``; when
``None``, ``s_i = 1``, right when the weights are pure intensities or the cells are equal) and one gain per
condition ``g_p = 1 / max_i E_p(l_i) s_i`` so that the brightest LED is at full drive.  The photo of condition
``p`` then shows the pattern scaled by ``g_p`` (relative to a full-drive LED of solid angle 1 sr): record it as
the capture's ``"gain"`` of that image.  Patterns that are negative at some LED cannot be shown (the spec's
encodings, e.g. ``(1 + w_i) / 2``, are non-negative by construction).

**Quadrature error.**  For each condition, the LED sums ``sum_i s_i E(l_i) {1, l_i, l_i l_i^T}`` against the
exact integrals over the sphere ``{4 pi c + 4 pi tr(A) / 3, 4 pi b / 3, 4 pi (c I + (2 A + tr(A) I) / 5) / 3}``
(moments of the uniform measure: ``int w_i w_j = 4 pi / 3 delta_ij``, ``int w_i w_j w_k w_l = 4 pi / 15 (delta
delta + ...)``), with ``s`` the solid angles normalised to sum 4 pi.

**Reference lobes.**  The resolution analysis (paper Fig. 5) uses an analytic isotropic lobe, the von
Mises-Fisher density ``R(w) = exp(kappa (w . r - 1))`` about a reflection direction ``r``, whose exact moments
are ``M0 = 2 pi (1 - exp(-2 kappa)) / kappa``, ``M1 = A(kappa) M0 r``,
``M2 = M0 [(A / kappa) I + (1 - 3 A / kappa) r r^T]`` with ``A(kappa) = coth(kappa) - 1 / kappa``; its
model-independent roughness (spec: square root of the covariance eigenvalue orthogonal to the mean) is
``sigma = sqrt(A / kappa)``, about ``1 / sqrt(kappa)``.  The stage's sums over LEDs replace the integrals; we
report for each sigma, over many lobe directions, the relative error of M0, the angle of the mean direction,
and the relative error of the recovered sigma.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * R. A. Fisher. "Dispersion on a Sphere". Proc. Royal Society A 217, 1953 (the von Mises-Fisher lobe).
"""
from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import CalibrationError
from ..io.atomic import atomic_write
from ..patterns import Pattern, PatternSet, parse_pattern
from .angles import angle_between
from .leds import fibonacci_directions

__all__ = [
    "PatternTable",
    "pattern_table",
    "quadrature_error",
    "vmf_kappa",
    "vmf_moments",
    "lobe_resolution",
]


def _as_patterns(patterns) -> PatternSet:
    if isinstance(patterns, PatternSet):
        return patterns
    if isinstance(patterns, (str, Pattern)) or isinstance(patterns, dict):
        patterns = [patterns]
    return PatternSet(tuple(parse_pattern(p) for p in patterns))


def _dirs(directions) -> torch.Tensor:
    d = torch.as_tensor(directions, dtype=torch.float64)
    if d.dim() != 2 or d.shape[-1] != 3 or d.shape[0] == 0 or not torch.isfinite(d).all():
        raise CalibrationError(f"LED directions must be a finite (N, 3) array, got shape {tuple(d.shape)}")
    n = d.norm(dim=-1, keepdim=True)
    if (n <= 0).any():
        raise CalibrationError("LED directions must be non-zero")
    return d / n


def _vec(x, n: int, what: str) -> torch.Tensor:
    v = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
    if v.shape[0] != n or not torch.isfinite(v).all() or (v < 0).any():
        raise CalibrationError(f"{what} must be {n} finite non-negative values, got shape {tuple(v.shape)}")
    return v


@dataclass
class PatternTable:
    """Drive values per LED and condition.

    Attributes:
        names: condition names ``(P,)``; patterns: the conditions.
        drive: ``(P, N)`` float64 in [0, 1].
        gains: ``(P,)`` the factor by which each condition's photo shows its pattern (capture ``"gain"``).
        directions: ``(N, 3)``; weights: ``(N,)`` (lights.csv).

    Examples:
        >>> from roughtorch.calib.leds import geodesic_layout
        >>> lay = geodesic_layout(60)
        >>> table = pattern_table(lay.directions, lay.weights, ['const', '-z'])
        >>> bool(table.drive.max() <= 1.0), bool(table.drive.min() >= 0.0), len(table.gains)
        (True, True, 2)
    """

    names: list[str]
    patterns: PatternSet
    drive: torch.Tensor
    gains: torch.Tensor
    directions: torch.Tensor
    weights: torch.Tensor

    def to_dict(self) -> dict:
        conds = []
        for k, p in enumerate(self.patterns.patterns):
            conds.append({"name": self.names[k], "pattern": {"A": [list(r) for r in p.A], "b": list(p.b), "c": p.c},
                          "gain": float(self.gains[k]), "drive": [float(x) for x in self.drive[k]]})
        return {"format": "roughtorch.pattern_table/1", "leds": int(self.drive.shape[1]), "conditions": conds}

    def to_csv(self) -> str:
        """CSV: header ``led,dir_x,dir_y,dir_z,<condition names>``, one row per LED with its drive values, then a final row
        ``gain,,,,<gains>``."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["led", "dir_x", "dir_y", "dir_z", *self.names])
        for i in range(self.drive.shape[1]):
            w.writerow([i, *(f"{float(x):.9g}" for x in self.directions[i]),
                        *(f"{float(x):.9g}" for x in self.drive[:, i])])
        w.writerow(["gain", "", "", "", *(f"{float(g):.9g}" for g in self.gains)])
        return buf.getvalue()

    def write(self, path) -> None:
        """Write ``.csv`` or ``.json`` (by suffix), atomically."""
        p = Path(path)
        if p.suffix.lower() == ".csv":
            atomic_write(p, self.to_csv())
        elif p.suffix.lower() == ".json":
            atomic_write(p, json.dumps(self.to_dict(), indent=1) + "\n")
        else:
            raise CalibrationError(f"{p}: pattern table must be written as .csv or .json")


def pattern_table(directions, weights, patterns, solid_angles=None) -> PatternTable:
    """Drive table for an LED stage (see the module notes).

    Args:
        directions: ``(N, 3)`` LED directions; weights: ``(N,)`` lights.csv weights.
        patterns: a :class:`PatternSet`, or preset strings / ``{"A", "b", "c"}`` mappings.
        solid_angles: ``(N,)`` LED solid angles (the drive's compensation), or ``None``.

    Raises:
        CalibrationError: shapes, a pattern negative at some LED, or zero at every LED.

    Examples:
        >>> from roughtorch.calib.leds import geodesic_layout
        >>> lay = geodesic_layout(150)
        >>> table = pattern_table(lay.directions, lay.weights, ['const', 'x'])
        >>> table.names, tuple(table.drive.shape)
        (['const', 'x'], (2, 150))
    """
    d = _dirs(directions)
    N = d.shape[0]
    w = _vec(weights, N, "weights")
    s = torch.ones(N, dtype=torch.float64) if solid_angles is None else _vec(solid_angles, N, "solid_angles")
    ps = _as_patterns(patterns)
    E = ps(d).T  # (P, N)
    eps = 64 * torch.finfo(torch.float64).eps
    for k in range(E.shape[0]):
        if float(E[k].min()) < -eps:
            i = int(E[k].argmin())
            raise CalibrationError(f"condition {ps.names[k]!r} is negative at LED {i} (E = {float(E[k, i]):.4g}); "
                                   f"an LED cannot emit it, add an offset (c) to the pattern")
    req = E.clamp_min(0) * s
    peak = req.max(dim=1).values
    if (peak <= 0).any():
        k = int(torch.nonzero(peak <= 0)[0])
        raise CalibrationError(f"condition {ps.names[k]!r} is zero at every LED")
    gains = 1.0 / peak
    drive = (req * gains[:, None]).clamp(0.0, 1.0)
    return PatternTable(list(ps.names), ps, drive, gains, d, w)


def _uniform_moments(ps: PatternSet) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact integrals over the sphere of E, E w, E w w^T for every condition: (P,), (P, 3), (P, 3, 3)."""
    A, b, c = ps.A, ps.b, ps.c
    I = torch.eye(3, dtype=torch.float64)
    trA = A.diagonal(dim1=-2, dim2=-1).sum(-1)
    m0 = 4 * math.pi * c + 4 * math.pi / 3 * trA
    m1 = 4 * math.pi / 3 * b
    m2 = 4 * math.pi / 3 * c[:, None, None] * I + 4 * math.pi / 15 * (2 * A + trA[:, None, None] * I)
    return m0, m1, m2


def quadrature_error(directions, solid_angles, patterns) -> list[dict]:
    """How far the stage's LED sums are from the continuous integrals, per condition.

    Args:
        directions: ``(N, 3)``; solid_angles: ``(N,)`` quadrature weights (normalised here to 4 pi).

    Returns:
        one dict per condition: ``name``, ``integral`` (exact ``int E``), ``m0_rel`` (relative error of
        ``int E``), ``m1_abs`` and ``m2_abs`` (largest absolute error of ``int E w`` and ``int E w w^T``,
        divided by ``int E``).

    Examples:
        >>> from roughtorch.calib.leds import geodesic_layout
        >>> lay = geodesic_layout(150)
        >>> rows = quadrature_error(lay.directions, lay.weights, ['const', 'z'])
        >>> [r['name'] for r in rows], rows[0]['m0_rel'] < 1e-12  # the Voronoi cells sum to 4 pi
        (['const', 'z'], True)
    """
    d = _dirs(directions)
    s = _vec(solid_angles, d.shape[0], "solid_angles")
    if float(s.sum()) <= 0:
        raise CalibrationError("solid angles sum to zero")
    s = s * (4 * math.pi / s.sum())
    ps = _as_patterns(patterns)
    E = ps(d).T  # (P, N)
    m0, m1, m2 = _uniform_moments(ps)
    q0 = (E * s).sum(-1)
    q1 = (E * s) @ d
    q2 = torch.einsum("pn,ni,nj->pij", E * s, d, d)
    out = []
    for k in range(len(ps)):
        scale = max(abs(float(m0[k])), 1e-300)
        out.append({"name": ps.names[k], "integral": float(m0[k]),
                    "m0_rel": float((q0[k] - m0[k]).abs()) / scale,
                    "m1_abs": float((q1[k] - m1[k]).abs().max()) / scale,
                    "m2_abs": float((q2[k] - m2[k]).abs().max()) / scale})
    return out


def _A(kappa: torch.Tensor) -> torch.Tensor:
    # coth(k) - 1/k, stable: for small k use the series k/3 - k^3/45
    k = kappa
    big = 1.0 / torch.tanh(k.clamp_min(1e-3)) - 1.0 / k.clamp_min(1e-3)
    small = k / 3 - k**3 / 45
    return torch.where(k > 1e-3, big, small)


def vmf_kappa(sigma: float) -> float:
    """Concentration ``kappa`` of the vMF lobe whose model-independent roughness ``sqrt(A(kappa) / kappa)``
    equals ``sigma`` (bisection in float64 on log kappa; ``0 < sigma < 1 / sqrt(3)``).

    Examples:
        >>> k = vmf_kappa(0.2)
        >>> round(k, 3), round(float((1 / math.tanh(k) - 1 / k) / k) ** 0.5, 9)  # sqrt(A(kappa) / kappa) = sigma
        (23.956, 0.2)
    """
    if not (0 < sigma < 1 / math.sqrt(3)):
        raise CalibrationError(f"reference roughness must be in (0, 1/sqrt(3)), got {sigma}")
    lo, hi = math.log(1e-6), math.log(1e9)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        k = torch.tensor(math.exp(mid), dtype=torch.float64)
        s = math.sqrt(float(_A(k)) / float(k))
        if s > sigma:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def vmf_moments(kappa: float, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact moments of ``exp(kappa (w . r - 1))`` over the sphere for unit ``r (..., 3)``:
    ``M0 (...)``, ``M1 (..., 3)``, ``M2 (..., 3, 3)`` (float64).

    Examples:
        >>> m0, m1, m2 = vmf_moments(10.0, torch.tensor([0.0, 0.0, 1.0]))
        >>> round(float(m0), 6), round(2 * math.pi * (1 - math.exp(-20)) / 10, 6)  # 2 pi (1 - e^(-2 kappa)) / kappa
        (0.628319, 0.628319)
        >>> bool(torch.allclose(m2.diagonal().sum(), m0))  # tr M2 = M0 for unit directions
        True
    """
    r = torch.as_tensor(r, dtype=torch.float64)
    k = torch.tensor(float(kappa), dtype=torch.float64)
    m0 = 2 * math.pi * (-torch.expm1(-2 * k)) / k * torch.ones(r.shape[:-1], dtype=torch.float64)
    a = _A(k)
    m1 = (a * m0)[..., None] * r
    I = torch.eye(3, dtype=torch.float64)
    m2 = m0[..., None, None] * ((a / k) * I + (1 - 3 * a / k) * r[..., :, None] * r[..., None, :])
    return m0, m1, m2


def _sigma_from_moments(m0, m1, m2):
    mu = m1 / m0[..., None]
    n = mu / mu.norm(dim=-1, keepdim=True)
    cov = m2 / m0[..., None, None] - mu[..., :, None] * mu[..., None, :]
    # basis orthogonal to n
    helper = torch.where((n[..., 0].abs() < 0.9)[..., None], torch.tensor([1.0, 0, 0], dtype=torch.float64),
                         torch.tensor([0, 1.0, 0], dtype=torch.float64))
    t1 = torch.linalg.cross(n, helper, dim=-1)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(n, t1, dim=-1)
    a = torch.einsum("...i,...ij,...j->...", t1, cov, t1)
    c = torch.einsum("...i,...ij,...j->...", t2, cov, t2)
    b = torch.einsum("...i,...ij,...j->...", t1, cov, t2)
    tr, det = a + c, a * c - b * b
    disc = torch.sqrt(((tr / 2) ** 2 - det).clamp_min(0))
    l1, l2 = tr / 2 + disc, tr / 2 - disc
    return n, torch.sqrt(l1.clamp_min(0)), torch.sqrt(l2.clamp_min(0))


def lobe_resolution(directions, solid_angles, sigmas: Sequence[float] = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4),
                    n_lobes: int = 500, tolerance: float = 0.1) -> dict:
    """Moments of reference vMF lobes of several roughness values on the discrete stage (module notes).

    Args:
        directions, solid_angles: the stage (solid angles normalised to 4 pi).
        sigmas: model-independent roughness values.
        n_lobes: lobe directions (Fibonacci sphere) per roughness.
        tolerance: relative sigma error defining the resolvable limit.

    Returns:
        ``{"lobes": [{"sigma", "kappa", "m0_rel_median", "m0_rel_max", "direction_deg_median",
        "direction_deg_max", "sigma_rel_median", "sigma_rel_max", "anisotropy_max"}...],
        "sigma_min": smallest sigma whose worst relative sigma error is below tolerance (None if none)}``.

    Examples:
        >>> from roughtorch.calib.leds import fibonacci_directions
        >>> res = lobe_resolution(fibonacci_directions(300), torch.ones(300), sigmas=(0.05, 0.3), n_lobes=20)
        >>> res["sigma_min"], res["lobes"][0]["sigma_rel_max"] > 0.1, res["lobes"][1]["sigma_rel_max"] < 0.01
        (0.3, True, True)
    """
    d = _dirs(directions)
    s = _vec(solid_angles, d.shape[0], "solid_angles")
    s = s * (4 * math.pi / s.sum())
    R = fibonacci_directions(int(n_lobes))
    rows = []
    for sig in sigmas:
        k = vmf_kappa(float(sig))
        e0, _, _ = vmf_moments(k, R)
        val = torch.exp(k * (R @ d.T - 1)) * s  # (L, N)
        q0 = val.sum(-1)
        q1 = val @ d
        q2 = torch.einsum("ln,ni,nj->lij", val, d, d)
        n, su, sv = _sigma_from_moments(q0, q1, q2)
        ang = torch.rad2deg(angle_between(n, R))
        sig_est = torch.sqrt((su**2 + sv**2) / 2)
        rel = (sig_est / sig - 1).abs()
        m0r = (q0 / e0 - 1).abs()
        rows.append({"sigma": float(sig), "kappa": k, "m0_rel_median": float(m0r.median()),
                     "m0_rel_max": float(m0r.max()), "direction_deg_median": float(ang.median()),
                     "direction_deg_max": float(ang.max()), "sigma_rel_median": float(rel.median()),
                     "sigma_rel_max": float(rel.max()),
                     "anisotropy_max": float((su / sv.clamp_min(1e-300)).max())})
    # the limit is the smallest sigma from which every larger tested sigma is also resolved
    srt = sorted(rows, key=lambda r: r["sigma"])
    lim = None
    for i in range(len(srt)):
        if all(r["sigma_rel_max"] < tolerance for r in srt[i:]):
            lim = srt[i]["sigma"]
            break
    return {"lobes": rows, "sigma_min": lim, "tolerance": tolerance}
