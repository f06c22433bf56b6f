"""Per-pixel refinement of model parameters, normal and tangent against the measured responses.

The paper's future work (§7: "the obtained roughness estimates can serve as the starting point for any
off-line numerical optimization").  Forward model per pixel (paper eqs. 4-6)::

    R(w) = f(w, v; n, t, a_u, a_v) max(0, n.w),  M_k = int R w^(k)  (or LED sums),
    I_p = rho (c_p M0 + b_p . M1 + tr(A_p M2))                                   (responses_from_moments)

Unknowns per pixel: ``log a_u, log a_v``, the normal's tilts toward the tangent ``t`` and the bitangent
``b = n x t``, and the tangent's rotation about the normal (5 parameters, a local chart re-centred at every
accepted step); the albedo ``rho`` is the closed-form least-squares scale (variable projection).  Data term:
``sum_p (I_p - rho I^_p)^2 / sum_p I_p^2`` (luminance).

**Optimiser** (``method="lm"``, the default): Levenberg-Marquardt (Marquardt 1963, diagonal scaling ``D =
diag(J^T J)``), all pixels of a batch at once: residual Jacobians ``(N, P, 5)``, the ``5 x 5`` damped normal
equations solved batched, per-pixel damping (``lambda / 3`` on an accepted step, ``x 5`` on a rejected one).
A step is kept only if it lowers the pixel's data term, so the current iterate is always the pixel's best and
no pixel ends worse than its start.  A pixel stops when the Gauss-Newton model predicts a gain below ``1e-4``
of its data term (far below the noise: measured on 0.2% noise, the result does not change from ``1e-6`` to
``1e-3``), after 3 consecutive rejected steps, or at ``iterations``; finished pixels leave the batch.  Steps are
capped at 0.5 (log roughness, radians).  Pixels are split over ``torch.get_num_threads()`` worker threads
(single-threaded workers, :func:`_parallel`).
``method="adam"`` is the previous first-order optimiser (Adam on the autograd gradient over the
mirror-centred rule of :func:`roughtorch.render.mirror_quadrature`), kept for comparison
(``scripts/bench_refine.py``).

**Forward model and Jacobian.**  Continuous and cone emitters: a per-pixel *lobe-adapted* quadrature.  Polar
coordinates ``(rho, phi)`` about the mirror direction ``c`` as in :mod:`roughtorch.sim.quadrature` (exact
horizon ``rho_h(phi) = pi/2 + atan2(n.d, n.c)`` and exact cone edges as interval endpoints, radial map
``rho = lo + s (e^(lambda x) - 1)``, Gauss-Legendre in ``u``), but adapted to the lobe's shape:

* ``s1 >= s2`` and the axes ``(e1, e2)`` are the lobe's w-space widths and principal axes in the plane of
  ``c``: the half-vector slope covariance ``diag(a_u^2, a_v^2) / 2`` (Ward) mapped by the mirror map's
  Jacobian ``dw = (2 dh_p, 2 (n.v) dh_s)`` (``p`` in the plane of incidence; the grazing compression);
* the azimuth is the eccentric anomaly ``psi`` (trapezoid) of an ellipse with axis ratio
  ``(s2 / s1)^0.75``: ``(cos phi, sin phi) ~ (s1 cos psi, a2 sin psi)``, ``dphi/dpsi = s1 a2 / r_a^2`` (nodes
  concentrate where an elongated lobe is; the power 0.75 was the best measured for rough lobes);
* radially, ``s = 2 r(phi)`` with ``r(phi)`` the lobe ellipse's radius along the ray; Gaussian-tailed lobes
  (every model but GGX) end at ``8 r(phi)`` (``exp(-32)`` of the peak); where the lobe is negligible at an
  interval's end (beyond ``5 r``) ``x = u``, else ``x = 1 - (1 - u)^2`` (the ``sqrt(n.w)`` horizon endpoint).

Dot products with the nodes are two fused multiply-adds on ``m = sin^2(rho/2)``, ``p = sin(rho/2)
cos(rho/2)`` (as in :mod:`roughtorch.sim.lobe_kernel`); the moments of the 6 node-value sets (value and 5
derivatives) are one batched product per pixel with the local monomials of ``w``, rotated in float64.  LED
stages: the sums over the LEDs (same as the simulator).

Measured accuracy of the responses (float64, against the simulator's fused kernel with 96 x 192 nodes, twice
its default; ``tests/test_refine.py``): Ward and Beckmann, ``alpha`` 0.03-0.3, anisotropy up to 2:1, views
up to 50 deg: the default 12 x 16 rule (192 nodes) max 3.0e-6, median 7.8e-7 (12 x 12: 1.2e-5; 10 x 12:
6.7e-5).  On a grid of 180 lobes (``alpha`` 0.03-0.5, anisotropy 1:1-4:1, views 0-75 deg, 4 tangent angles)
at 12 x 16: <= 3.8e-5 for ``alpha <= 0.3``, 2:1, <= 50 deg; <= 7.8e-3 for ``alpha <= 0.3``, 4:1, <= 65 deg;
median 4.4e-6; worst 0.1 (``alpha_u`` 0.5 at 4:1 and 75 deg: a lobe mostly cut by the horizon); the
mirror-centred rule with the previous path's 24 x 32 nodes and scale: median 1.6e-5, worst 0.16.  GGX (no truncation):
max 1.1e-3, median 7.6e-6.  Cone emitters: lobes inside the cone 1e-6; lobes cut by the cone's edge
converge only algebraically (the kink moves through the azimuths; 1e-3 to 0.2 at 12 x 16, as for the
simulator's rule; the previous node mask gave 4e-4 to 0.7 at 96 x 192 on the same pixels).  LED sums agree
with the previous path to 1e-15.

Ward (Walter 2005 form): with ``X = s.t / a_u``, ``Y = s.b / a_v``, ``Z = s.n`` (``s = w + v``),
``E = (X^2 + Y^2) / Z^2``, the node value is ``q = exp(-E) sqrt(n.w) x weight`` times the per-pixel
``1 / (4 pi a_u a_v sqrt(n.v))``, and the parameter derivatives are analytic at each node (fixed nodes)::

    d log q / d log a_u = 2 (X/Z)^2 - 1,      d log q / d log a_v = 2 (Y/Z)^2 - 1,
    tilt to t:  2 (X/Z) (1/a_u + E a_u) + (w.t) / (2 n.w) - (v.t) / (2 n.v)       (dn = t, dt = -n)
    tilt to b:  2 (Y/Z) (1/a_v + E a_v) + (w.b) / (2 n.w) - (v.b) / (2 n.v)       (dn = b, db = -n)
    rotation:   2 (X/Z) (Y/Z) (a_u/a_v - a_v/a_u)                                  (dt = b, db = -t)

(the moving horizon adds no term: ``q`` vanishes there).  The other models (Beckmann, GGX, Blinn-Phong,
Ashikhmin-Shirley) use the same rule and LM with forward differences of :func:`roughtorch.brdf.evaluate`
(step ``1e-6``, float64) on the same nodes.

Precision: per-pixel quantities in float64; node arithmetic in the dtype of ``measured`` (float32 in
``roughtorch fit``).  This path is not exported to ONNX (``torch.linalg.solve_ex`` and data-dependent batch
shrinking are used).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ._checks import validate_choice
from .errors import ShapeError
from .mapping import MAPPED_MODELS, model_parameters
from .moments import responses_from_moments
from .patterns import PatternSet
from .render import mirror_quadrature
from .sim.quadrature import gauss_legendre01
from .statistics import branchless_onb, cross, dot, luminance, safe_normalize
from .threads import map_in_workers

__all__ = ["DEFAULT_N_AZIMUTH", "DEFAULT_N_RADIAL", "RefineReport", "forward_responses", "refine", "refine_pixels"]

DEFAULT_N_RADIAL = 12
DEFAULT_N_AZIMUTH = 16
"""Default node counts of the lobe-adapted rule (``12 x 16 = 192`` nodes per pixel; accuracy in the module
docstring)."""

ALPHA_RANGE = (1e-3, 1.0)
_TRUNC = 8.0
_HEAVY_TAILS = frozenset({"ggx"})  # lobes with algebraic tails: no truncation
_AZ_POWER = 0.75
_SMOOTH_END = 5.0
_GAIN_TOL = 1e-4  # a pixel stops when the Gauss-Newton model predicts less relative gain
_MAX_REJECTS = 3  # ... or after this many rejected steps in a row
_KAPPA = 2.0
_LM_BLOCK = 4096  # the most pixels per LM worker task (fewer, larger ops: per-op dispatch dominates small ones)
_BLOCK = 1024  # pixels per evaluation block (node arrays 1024 x 192 x 6 values)


@dataclass
class RefineReport:
    """Convergence report: data term at the start and the end (medians over pixels), the fraction of pixels
    improved, the number of iterations, and the per-pixel final/initial loss ``(N,)``.  ``mean_iterations``:
    optimiser iterations actually run per pixel (LM stops converged pixels early)."""

    iterations: int
    initial_median: float
    final_median: float
    improved_fraction: float
    initial: torch.Tensor
    final: torch.Tensor
    mean_iterations: float = 0.0

    def as_dict(self) -> dict:
        return {"iterations": self.iterations, "initial_median": self.initial_median,
                "final_median": self.final_median, "improved_fraction": self.improved_fraction}


# ------------------------------------------------------------------------------------------ lobe-adapted rule
@dataclass
class _Rule:
    """Per-pixel nodes: frame ``F (N, 3, 3)`` (columns ``e1, e2, c``), azimuth cos/sin ``(N, A)`` (float64),
    ``m, p, wt`` ``(N, A, K)`` in the working dtype (``K = I x n_radial``)."""

    F: torch.Tensor
    cphi: torch.Tensor
    sphi: torch.Tensor
    m: torch.Tensor
    p: torch.Tensor
    wt: torch.Tensor


def _lobe_rule(n, v, t, au, av, n_radial, n_azimuth, cone, dtype, truncate: bool = True) -> _Rule:
    """The lobe-adapted rule of the module docstring (all inputs float64, ``(N, 3)`` / ``(N,)``);
    ``truncate``: end each interval at :data:`_TRUNC` ellipse radii (Gaussian-tailed lobes only)."""
    f64 = torch.float64
    dev = n.device
    cos_o = dot(n, v)
    c, _ = safe_normalize(2.0 * cos_o.clamp_min(0.0)[:, None] * n - v)
    c = torch.where((cos_o > 0)[:, None], c, n)  # invalid pixels (n.v <= 0, responses 0): a centre in the hemisphere
    pv = v - cos_o[:, None] * n
    pdir, _ = safe_normalize(torch.where(((pv * pv).sum(-1) > 1e-14)[:, None], pv, t))
    sdir = cross(n, pdir)
    q1, _ = safe_normalize(pdir - dot(pdir, c)[:, None] * c)
    q1 = torch.where((dot(q1, q1) > 0.5)[:, None], q1, branchless_onb(c)[0])
    q2 = cross(c, q1)
    sgn = torch.where(dot(sdir, q2) >= 0, 1.0, -1.0).to(f64)
    tp, ts = dot(t, pdir), dot(t, sdir)
    au2, av2 = au * au, av * av
    co = cos_o.clamp(0.05, 1.0)
    a = 2.0 * (au2 * tp * tp + av2 * ts * ts)  # 4 x slope covariance, mapped by dw = (2 dh_p, 2 cos_o dh_s)
    d = 2.0 * co * co * (au2 * ts * ts + av2 * tp * tp)
    b = 2.0 * co * sgn * (au2 - av2) * tp * ts
    mid, half = 0.5 * (a + d), torch.sqrt((0.5 * (a - d)) ** 2 + b * b)
    l1 = mid + half
    l2 = torch.maximum(mid - half, 1e-4 * l1)
    beta = 0.5 * torch.atan2(2.0 * b, a - d)
    cb, sb = torch.cos(beta)[:, None], torch.sin(beta)[:, None]
    e1 = cb * q1 + sb * q2
    e2 = cb * q2 - sb * q1
    s1, s2 = torch.sqrt(l1)[:, None], torch.sqrt(l2)[:, None]
    psi = (torch.arange(n_azimuth, dtype=f64, device=dev) + 0.5) * (2 * math.pi / n_azimuth)
    # azimuth: eccentric anomaly of an ellipse with axis ratio (s2 / s1)^_AZ_POWER; radial scale: the lobe
    # ellipse's radius along each node azimuth
    a2 = s1 * (s2 / s1) ** _AZ_POWER
    ra = torch.sqrt((s1 * torch.cos(psi)) ** 2 + (a2 * torch.sin(psi)) ** 2)  # (N, A)
    cphi, sphi = s1 * torch.cos(psi) / ra, a2 * torch.sin(psi) / ra
    dphi = s1 * a2 / (ra * ra)
    r = torch.rsqrt((cphi / s1) ** 2 + (sphi / s2) ** 2)
    nc = dot(n, c)[:, None]
    nd = dot(n, e1)[:, None] * cphi + dot(n, e2)[:, None] * sphi  # n.d(phi), d = cos phi e1 + sin phi e2
    rho_h = math.pi / 2 + torch.atan2(nd, nc.expand_as(nd))
    if cone is None:
        lo, hi = torch.zeros_like(rho_h)[..., None], rho_h[..., None]  # (N, A, 1)
    else:  # the cone v.w >= cos(beta) cuts each great circle in one arc (roughtorch.sim.quadrature)
        ax = cone.axis.to(n)
        pa = dot(ax, c)[:, None].expand_as(nd)
        qa = dot(ax, e1)[:, None] * cphi + dot(ax, e2)[:, None] * sphi
        rr = torch.sqrt(pa * pa + qa * qa).clamp_min(torch.finfo(f64).tiny)
        delta = torch.atan2(qa, pa)
        gamma = torch.acos((cone.cos_half / rr).clamp(-1.0, 1.0))
        a0 = torch.remainder(delta - gamma, 2 * math.pi)
        end = a0 + 2 * gamma
        lo = torch.stack([a0, torch.zeros_like(a0)], -1)
        hi = torch.stack([torch.maximum(torch.minimum(end, rho_h), a0),
                          torch.minimum(end - 2 * math.pi, rho_h).clamp_min(0.0)], -1)
    # a Gaussian-tailed lobe beyond _TRUNC ellipse radii is below exp(-_TRUNC^2 / 2) of its peak: intervals
    # end there; where the lobe is negligible at an interval's end, the plain map x = u is used
    s = r.clamp(2e-3, 1.0)[..., None]  # (N, A, 1): radial scale along each azimuth
    if truncate:
        cut = _TRUNC * s
        trunc = (hi > _SMOOTH_END * s)[..., None]  # (N, A, I, 1)
        lo, hi = torch.minimum(lo, cut), torch.minimum(hi, cut)
    else:
        trunc = torch.zeros_like(hi, dtype=torch.bool)[..., None]
    s = _KAPPA * s[..., None]
    gx, gw = gauss_legendre01(n_radial)
    u = torch.tensor(gx, dtype=f64, device=dev)
    wu = torch.tensor(gw, dtype=f64, device=dev)
    # x = 1 - (1 - u)^2 at a horizon end (sqrt(n.w) endpoint behaviour), x = u at a truncation
    lam = torch.log1p((hi - lo).clamp_min(0.0)[..., None] / s)  # (N, A, I, 1)
    tau = (~trunc).to(dtype)  # 1 - (1 - u)^2 = u + (u - u^2); its dx/du = 1 + (1 - 2 u)
    lam32 = lam.to(dtype)
    u32, wu32 = u.to(dtype), wu.to(dtype)
    g = torch.addcmul(wu32, tau, wu32 * (1 - 2 * u32))  # w_u dx/du, (N, A, I, R)
    # node arithmetic in the working dtype: rho / 2 = (lo - s) / 2 + (s / 2) e^(lam x)
    ex = torch.addcmul(lam32 * u32, tau * lam32, u32 - u32 * u32).exp_()
    h = torch.addcmul((0.5 * (lo[..., None] - s)).to(dtype), (0.5 * s).to(dtype), ex)
    sh = torch.sin(h)
    p = h.cos_().mul_(sh)
    wt = ex.mul_(g).mul_(p).mul_((((4.0 * math.pi / n_azimuth) * dphi)[..., None, None] * s * lam).to(dtype))
    N = n.shape[0]
    flat = lambda z: z.reshape(N, n_azimuth, -1)  # noqa: E731
    return _Rule(torch.stack([e1, e2, c], -1), cphi, sphi, flat(sh.square_()), flat(p), flat(wt))


def _coef(a, rule: _Rule, const=None, scale=None):
    """``a.w = k + cm m + cp p`` on the rule's nodes (``k`` replaced by ``const`` where given, all times
    ``scale``): ``k, cm (N, 1, 1)``, ``cp (N, A, 1)`` float64."""
    F = rule.F
    ac = dot(a, F[..., 2])
    ad = dot(a, F[..., 0])[:, None] * rule.cphi + dot(a, F[..., 1])[:, None] * rule.sphi
    k = ac if const is None else const
    f = 1.0 if scale is None else scale
    fa = f if scale is None else f[:, None]
    return (k * f)[:, None, None], (-2.0 * ac * f)[:, None, None], (2.0 * ad * fa)[..., None]


def _lin(coef, rule: _Rule) -> torch.Tensor:
    k, cm, cp = (z.to(rule.m.dtype) for z in coef)
    return torch.addcmul(k, cm, rule.m).addcmul_(cp, rule.p)


def _ward_nodes(wn, X, Y, wt, cos_o, au, av, vt, vb, jac: bool) -> torch.Tensor:
    """Ward node values and their parameter derivatives (module docstring).

    ``wn = n.w``, ``X = s.t / a_u``, ``Y = s.b / a_v`` and the weights ``wt`` are node arrays ``(N, A, K)``
    (consumed); ``cos_o, au, av, vt = v.t, vb = v.b`` per pixel, broadcasting.  Returns ``(N, J, A, K)``:
    ``J = 1`` (value) or 6 (value and the node-dependent parts of the 5 derivatives times the value; the
    per-pixel parts are added on the moments), written into one buffer (no stacking copies).
    """
    shape = torch.broadcast_shapes(wn.shape, X.shape, Y.shape)
    Q = torch.empty((shape[0], 6 if jac else 1) + tuple(shape[1:]), dtype=wn.dtype, device=wn.device)
    iz = torch.add(wn, cos_o).clamp_min_(1e-6).reciprocal_()  # 1 / s.n (s.n > 0 on a valid pixel's nodes)
    xs, ys = X * iz, Y * iz
    xs2 = torch.mul(xs, xs, out=Q[:, 1]) if jac else xs * xs
    ys2 = torch.mul(ys, ys, out=Q[:, 2]) if jac else ys * ys
    E = xs2 + ys2
    q = torch.clamp_max(E, 40.0, out=Q[:, 0]).neg_().exp_().mul_(wn.clamp_min(0.0).sqrt_()).mul_(wt)
    if not jac:
        return Q
    iw = wn.clamp_min_(1e-12).reciprocal_().mul_(0.5)  # 1 / (2 n.w)
    # tilts: 2 (X/Z) (1/a + E a) + (w.t) / (2 n.w), w.t = a_u X - v.t (per-pixel parts added on the moments)
    torch.mul(E, 2.0 * au, out=Q[:, 3]).add_(2.0 / au).mul_(xs).add_(X.mul_(au).sub_(vt).mul_(iw)).mul_(q)
    torch.mul(E, 2.0 * av, out=Q[:, 4]).add_(2.0 / av).mul_(ys).add_(Y.mul_(av).sub_(vb).mul_(iw)).mul_(q)
    torch.mul(xs, ys, out=Q[:, 5]).mul_(2.0 * (au / av - av / au)).mul_(q)
    xs2.mul_(2.0).mul_(q)
    ys2.mul_(2.0).mul_(q)
    return Q


def _rule_moments(Q: torch.Tensor, rule: _Rule):
    """Stage-frame moments ``M0 (N, J)``, ``M1 (N, J, 3)``, ``M2 (N, J, 3, 3)`` (float64) of node values
    ``Q (N, J, A, K)`` on the rule: one batched product per pixel with the local-frame monomials
    ``(x, y, z, xx, xy, xz, yy, yz, zz)`` of ``w = (2 p cos phi, 2 p sin phi, 1 - 2 m)``, rotated in float64;
    ``M0 = tr M2`` (unit directions; as :func:`roughtorch.sim.quadrature.integrate_moments`)."""
    N, J, A, K = Q.shape
    dt = Q.dtype  # the generic path's float64 differences on a float32 rule
    m, p = rule.m.to(dt), rule.p.to(dt)
    Phi = torch.empty(9, N, A, K, dtype=dt, device=m.device)  # monomial-major: contiguous slices
    x = torch.mul(p, (2.0 * rule.cphi).to(dt)[..., None], out=Phi[0])
    y = torch.mul(p, (2.0 * rule.sphi).to(dt)[..., None], out=Phi[1])
    z = torch.mul(m, -2.0, out=Phi[2]).add_(1.0)
    for i, (u, w) in enumerate(((x, x), (x, y), (x, z), (y, y), (y, z), (z, z))):
        torch.mul(u, w, out=Phi[3 + i])
    L = torch.bmm(Q.reshape(N, J, A * K), Phi.reshape(9, N, A * K).permute(1, 2, 0)).to(torch.float64)
    return _local_to_stage(L, rule.F)


def _local_to_stage(L: torch.Tensor, F: torch.Tensor):
    """Local monomial sums ``L (N, J, 9)`` (x, y, z, xx, xy, xz, yy, yz, zz) -> stage ``M0, M1, M2`` with the
    frame ``F (N, 3, 3)`` (columns ``f1, f2, f3 = e1, e2, c``): ``M1 = F l1``, ``M2 = sum_ab l_ab f_a f_b^T``
    (elementwise)."""
    f = F.unbind(-1)
    outer = lambda a, b: a[:, :, None] * b[:, None, :]  # noqa: E731
    sym = lambda a, b: outer(f[a], f[b]) + outer(f[b], f[a])  # noqa: E731
    O = (outer(f[0], f[0]), sym(0, 1), sym(0, 2), outer(f[1], f[1]), sym(1, 2), outer(f[2], f[2]))
    M2 = L[..., 3, None, None] * O[0][:, None]
    for k in range(1, 6):  # unrolled: batched 3 x 3 products are slow on CPU
        M2.addcmul_(L[..., 3 + k, None, None], O[k][:, None])
    M1 = L[..., 0, None] * f[0][:, None]
    for k in (1, 2):
        M1.addcmul_(L[..., k, None], f[k][:, None])
    return L[..., 3] + L[..., 6] + L[..., 8], M1, M2


def _led_moments(Q: torch.Tensor, dirs: torch.Tensor):
    """Moments (float64) of LED-node values ``Q (N, J, 1, L)`` at ``dirs (L, 3)`` (weights inside ``Q``)."""
    Q = Q[:, :, 0].to(torch.float64)
    d = dirs.to(Q)
    M0 = Q.sum(-1)
    M1 = Q @ d
    M2 = torch.einsum("njl,li,lk->njik", Q, d, d)
    return M0, M1, M2


def _retract(n, t, au, av, delta):
    """Apply a step ``delta (N, 5)`` of the local chart (log a_u, log a_v, tilt to t, tilt to b, rotation about
    n): roughness scaled by ``exp``, ``(n, t)`` rotated by ``exp([w]x)``, ``w = d_t b - d_b t + d_r n``."""
    b = cross(n, t)
    w = delta[:, 2:3] * b - delta[:, 3:4] * t + delta[:, 4:5] * n
    th = torch.sqrt((w * w).sum(-1, keepdim=True))
    k = w / th.clamp_min(1e-300)
    ct, st = torch.cos(th), torch.sin(th)

    def rot(x):
        return x * ct + cross(k, x) * st + k * dot(k, x, keepdim=True) * (1.0 - ct)

    n2, _ = safe_normalize(rot(n))
    t2 = rot(t)
    t2, _ = safe_normalize(t2 - dot(t2, n2, keepdim=True) * n2)
    lo, hi = ALPHA_RANGE
    return n2, t2, (au * torch.exp(delta[:, 0])).clamp(lo, hi), (av * torch.exp(delta[:, 1])).clamp(lo, hi)


def _evaluate_block(model, patterns, n, v, t, au, av, leds, cone, n_radial, n_azimuth, dtype, jac):
    """Unit-albedo responses ``f (N, P)`` and, with ``jac``, ``df/dtheta (N, P, 5)`` (float64) of one block."""
    f64 = torch.float64
    cos_o = dot(n, v)
    valid = (cos_o > 0).to(f64)
    rule = None if leds is not None else _lobe_rule(n, v, t, au, av, n_radial, n_azimuth, cone, dtype,
                                                    truncate=model not in _HEAVY_TAILS)
    if model == "ward":
        b = cross(n, t)
        vt, vb = dot(v, t), dot(v, b)
        co = cos_o.clamp_min(1e-6)
        px = lambda z: z.to(dtype)[:, None, None]  # noqa: E731
        if rule is None:
            dirs, wts = leds[0].to(n), leds[1].to(n)
            D = torch.stack([n, t, b], 1) @ dirs.T  # (N, 3, L): n.w, t.w, b.w
            wn = D[:, None, 0].to(dtype)
            X = ((D[:, 1] + vt[:, None]) / au[:, None]).to(dtype)[:, None]
            Y = ((D[:, 2] + vb[:, None]) / av[:, None]).to(dtype)[:, None]
            wt = wts.to(dtype)
        else:
            wn = _lin(_coef(n, rule), rule)
            X = _lin(_coef(t, rule, dot(t, rule.F[..., 2]) + vt, 1.0 / au), rule)
            Y = _lin(_coef(b, rule, dot(b, rule.F[..., 2]) + vb, 1.0 / av), rule)
            wt = rule.wt
        Q = _ward_nodes(wn, X, Y, wt, px(co), px(au), px(av), px(vt), px(vb), jac)
        M0, M1, M2 = _led_moments(Q, leds[0]) if rule is None else _rule_moments(Q, rule)
        if jac:  # per-pixel parts of d log q: -1 (1 / a_u a_v), -(v.t) / (2 n.v), -(v.b) / (2 n.v)
            gc = torch.stack([-torch.ones_like(co), -torch.ones_like(co), -0.5 * vt / co, -0.5 * vb / co,
                              torch.zeros_like(co)], -1)  # (N, 5)
            M0 = torch.cat([M0[:, :1], M0[:, 1:] + gc * M0[:, :1]], 1)
            M1 = torch.cat([M1[:, :1], M1[:, 1:] + gc[..., None] * M1[:, :1]], 1)
            M2 = torch.cat([M2[:, :1], M2[:, 1:] + gc[..., None, None] * M2[:, :1]], 1)
        k = valid / (4.0 * math.pi * au * av * torch.sqrt(co))
    else:
        M0, M1, M2 = _generic_moments(model, n, v, t, au, av, leds, rule, jac)
        k = valid
    f = responses_from_moments(patterns, M0 * k[:, None], M1 * k[:, None, None], M2 * k[:, None, None, None])
    return f[:, 0], (f[:, 1:].transpose(1, 2) if jac else None)


_FD_STEP = 1e-6


def _generic_moments(model, n, v, t, au, av, leds, rule, jac):
    """Moments of ``f_r max(0, n.w)`` by :func:`roughtorch.brdf.evaluate` on the nodes (float64), and with
    ``jac`` their forward differences for the 5 chart parameters (step :data:`_FD_STEP`)."""
    from .brdf import evaluate

    f64 = torch.float64
    if rule is None:
        w = leds[0].to(n)[None, None]  # (1, 1, L, 3)
        wt = leds[1].to(n)[None, None]
    else:
        F = rule.F
        d = rule.cphi[..., None] * F[:, None, :, 0] + rule.sphi[..., None] * F[:, None, :, 1]  # (N, A, 3)
        cr = 1.0 - 2.0 * rule.m.to(f64)
        sr = 2.0 * rule.p.to(f64)
        w = cr[..., None] * F[:, None, None, :, 2] + sr[..., None] * d[:, :, None]  # (N, A, K, 3)
        wt = rule.wt.to(f64)
    states = [(n, t, au, av)]
    if jac:
        for j in range(5):
            e = torch.zeros(n.shape[0], 5, dtype=f64, device=n.device)
            e[:, j] = _FD_STEP
            states.append(_retract(n, t, au, av, e))
    vals = []
    for nn, tt, a, bb in states:
        prm = {k: p[:, None, None] for k, p in model_parameters(model, a, bb).items()}
        shp = torch.broadcast_shapes(w.shape, (n.shape[0], 1, 1, 3))
        we = w.expand(shp)
        f = evaluate(model, we, v[:, None, None].expand(shp), nn[:, None, None].expand(shp),
                     tt[:, None, None].expand(shp), **prm)
        vals.append(f * (we * nn[:, None, None]).sum(-1).clamp_min(0.0) * wt)
    Q = torch.stack(vals, 1)  # (N, J, A, K)
    if jac:
        Q = torch.cat([Q[:, :1], (Q[:, 1:] - Q[:, :1]) / _FD_STEP], 1)
    if rule is None:
        return _led_moments(Q, leds[0])
    return _rule_moments(Q, rule)


def _evaluate(model, patterns, n, v, t, au, av, leds, cone, n_radial, n_azimuth, dtype, jac):
    """:func:`_evaluate_block` over blocks of :data:`_BLOCK` pixels (bounds the node arrays)."""
    N = n.shape[0]
    parts = [_evaluate_block(model, patterns, n[s:s + _BLOCK], v[s:s + _BLOCK], t[s:s + _BLOCK], au[s:s + _BLOCK],
                             av[s:s + _BLOCK], leds, cone, n_radial, n_azimuth, dtype, jac) for s in range(0, N, _BLOCK)]
    if not parts:
        P = len(patterns)
        z = torch.zeros(0, P, dtype=torch.float64, device=n.device)
        return z, (torch.zeros(0, P, 5, dtype=torch.float64, device=n.device) if jac else None)
    if len(parts) == 1:
        return parts[0]
    f = torch.cat([p[0] for p in parts])
    return f, (torch.cat([p[1] for p in parts]) if jac else None)


def _parallel(fn, n_items: int, block: int, device: torch.device):
    """``fn(slice)`` over blocks of ``block`` items on single-threaded torch workers
    (:func:`roughtorch.threads.map_in_workers`; torch releases the GIL inside kernels).  One fork/join per
    elementwise op on these small per-pixel arrays costs more than the arithmetic, and far more on a loaded
    machine (measured on 2 shared cores: a 4096-pixel retraction 9.6 ms median single-threaded, 143 ms with 2
    intra-op threads).  Results do not depend on the thread count."""
    slices = [slice(s, min(n_items, s + block)) for s in range(0, n_items, block)]
    return map_in_workers(fn, slices, None if device.type == "cpu" else 1)


def _projected(f, Jf, y, ynorm):
    """Variable projection of the albedo: ``rho = f.y / f.f``, data term ``|rho f - y|^2 / |y|^2`` and the
    residual and its Jacobian ``(N, P)``, ``(N, P, 5)`` (scaled by ``1 / |y|``)."""
    tiny = torch.finfo(torch.float64).tiny
    ff = (f * f).sum(-1).clamp_min(tiny)
    rho = (f * y).sum(-1) / ff
    r = rho[:, None] * f - y
    loss = (r * r).sum(-1) / ynorm
    if Jf is None:
        return rho, loss, None, None
    drho = (Jf * (y - 2.0 * rho[:, None] * f)[..., None]).sum(1) / ff[:, None]  # (J^T y - 2 rho J^T f) / f.f
    Jr = rho[:, None, None] * Jf + f[..., None] * drho[:, None, :]
    s = torch.rsqrt(ynorm)
    return rho, loss, r * s[:, None], Jr * s[:, None, None]


def forward_responses(patterns: PatternSet, model, n, v, t, au, av, leds=None, n_radial=DEFAULT_N_RADIAL,
                      n_azimuth=DEFAULT_N_AZIMUTH, cone=None):
    """Unit-albedo responses ``(N, P)`` of per-pixel lobes (module docstring): the lobe-adapted rule with
    ``n_radial x n_azimuth`` nodes (``cone`` a :class:`~roughtorch.patterns.ConeEmitter` for limited
    coverage), or for a stage ``leds = (dirs (L, 3), weights (L,))`` the LED sums.  Float64 per pixel; the
    node arithmetic follows ``n``'s dtype.  Returns float64."""
    f64 = torch.float64
    n64, _ = safe_normalize(n.detach().to(f64))
    v64, t64 = v.detach().to(f64), t.detach().to(f64)
    t64, _ = safe_normalize(t64 - dot(t64, n64, keepdim=True) * n64)
    lo, hi = ALPHA_RANGE
    f, _ = _evaluate(model, patterns, n64, v64, t64, au.detach().to(f64).clamp(lo, hi), av.detach().to(f64).clamp(lo, hi),
                     leds, cone, n_radial, n_azimuth, n.dtype, False)
    return f


def _refine_lm(patterns, model, y, v, n, t, au, av, leds, cone, iterations, n_radial, n_azimuth, dtype):
    """Batched Levenberg-Marquardt (module docstring); all inputs float64.  Returns the final state, albedo,
    initial and final data terms and the iterations run per pixel."""
    f64 = torch.float64
    N = y.shape[0]
    ynorm = (y * y).sum(-1).clamp_min(torch.finfo(f64).tiny)
    ev = lambda idx, nn, tt, a, b: _evaluate(model, patterns, nn, v.index_select(0, idx), tt, a, b, leds, cone,  # noqa: E731
                                             n_radial, n_azimuth, dtype, True)
    allidx = torch.arange(N, device=y.device)
    f, Jf = ev(allidx, n, t, au, av)
    rho, loss, r, Jr = _projected(f, Jf, y, ynorm)
    l_init = loss.clone()
    n, t, au, av = n.clone(), t.clone(), au.clone(), av.clone()
    used = torch.zeros(N, dtype=torch.long, device=y.device)
    active = allidx
    lam = torch.full((N,), 1e-3, dtype=f64, device=y.device)
    rejects = torch.zeros(N, dtype=torch.long, device=y.device)
    eye = torch.eye(5, dtype=f64, device=y.device)
    # per-active-pixel working copies of r, Jr
    ra, Ja = r, Jr
    for _ in range(iterations):
        if active.numel() == 0:
            break
        A = Ja[:, 0, :, None] * Ja[:, 0, None, :]  # J^T J (n, 5, 5), unrolled over the P responses
        for q in range(1, Ja.shape[1]):  # (batched 5 x 5 products are slow on CPU)
            A.addcmul_(Ja[:, q, :, None], Ja[:, q, None, :])
        g = (Ja * ra[..., None]).sum(1)  # J^T r
        dg = A.diagonal(dim1=-2, dim2=-1)
        D = dg + 1e-9 * dg.amax(-1, keepdim=True) + 1e-30
        take = lambda x: x.index_select(0, active)  # noqa: E731
        la = take(lam)
        delta, info = torch.linalg.solve_ex(A + la[:, None, None] * D[:, :, None] * eye, -g)
        delta = torch.where((info == 0)[:, None] & torch.isfinite(delta).all(-1, keepdim=True), delta, 0.0)
        big = delta.abs().amax(-1, keepdim=True)
        delta = delta * (0.5 / big.clamp_min(0.5))  # at most 0.5 (log roughness, radians) per step
        pred = -(g * delta).sum(-1) - 0.5 * (A * delta[:, :, None] * delta[:, None, :]).sum((1, 2))  # GN model gain
        la_loss = take(loss)
        n2, t2, au2, av2 = _retract(take(n), take(t), take(au), take(av), delta)
        f2, J2 = ev(active, n2, t2, au2, av2)
        rho2, loss2, r2, Jr2 = _projected(f2, J2, take(y), take(ynorm))
        ok = torch.isfinite(loss2) & (loss2 < la_loss)
        used[active] += 1
        idx = active[ok]
        n[idx], t[idx], au[idx], av[idx] = n2[ok], t2[ok], au2[ok], av2[ok]
        loss[idx], rho[idx] = loss2[ok], rho2[ok]
        lam[active] = torch.where(ok, (la / 3.0).clamp_min(1e-12), la * 5.0)
        rejects[active] = torch.where(ok, 0, rejects[active] + 1)
        ra = torch.where(ok[:, None], r2, ra)
        Ja = torch.where(ok[:, None, None], Jr2, Ja)
        # converged: the (mildly damped) Gauss-Newton model promised almost nothing, or steps keep failing
        small = ok & (pred <= _GAIN_TOL * la_loss) & (la <= 1.0)
        done = (rejects[active] >= _MAX_REJECTS) | small | (loss[active] <= 1e-28)
        keep = ~done
        ki = torch.nonzero(keep)[:, 0]
        active, ra, Ja = active.index_select(0, ki), ra.index_select(0, ki), Ja.index_select(0, ki)
    return n, t, au, av, rho, l_init, loss, used


def refine_pixels(
    patterns: PatternSet,
    model: str,
    measured: torch.Tensor,
    view: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    a_u: torch.Tensor,
    a_v: torch.Tensor,
    leds: tuple[torch.Tensor, torch.Tensor] | None = None,
    iterations: int = 60,
    lr: float = 0.01,
    n_radial: int | None = None,
    n_azimuth: int | None = None,
    cone=None,
    method: str = "lm",
) -> tuple[dict[str, torch.Tensor], RefineReport]:
    """Refine ``N`` pixels.

    Args:
        measured: ``(N, P)`` specular responses (luminance); view, normal, tangent ``(N, 3)``; a_u, a_v ``(N,)``
            start values (e.g. from :func:`roughtorch.mapping.apply_mapping`).
        iterations: the most optimiser iterations per pixel (LM: one forward model and Jacobian each).
        lr: Adam's step (``method="adam"`` only).
        n_radial, n_azimuth: rule nodes (default :data:`DEFAULT_N_RADIAL` x :data:`DEFAULT_N_AZIMUTH` for LM,
            24 x 32 mirror-centred nodes for Adam).
        method: ``"lm"`` (batched Levenberg-Marquardt, module docstring) or ``"adam"`` (the previous
            first-order optimiser).
    Returns:
        ``({"a_u", "a_v", "normal", "tangent", "albedo", "loss"}, report)`` with the best iterate per pixel
        (``a_u >= a_v``; the tangent is the ``a_u`` direction).
    """
    validate_choice(model, MAPPED_MODELS, "model")
    if measured.dim() != 2 or measured.shape[1] != len(patterns):
        raise ShapeError(f"measured: expected (N, {len(patterns)}), got {tuple(measured.shape)}")
    N = measured.shape[0]
    for name, x, shp in (("view", view, (N, 3)), ("normal", normal, (N, 3)), ("tangent", tangent, (N, 3)),
                         ("a_u", a_u, (N,)), ("a_v", a_v, (N,))):
        if tuple(x.shape) != shp:
            raise ShapeError(f"{name}: expected {shp}, got {tuple(x.shape)}")
    if method == "adam":
        return _refine_adam(patterns, model, measured, view, normal, tangent, a_u, a_v, leds, iterations, lr,
                            24 if n_radial is None else n_radial, 32 if n_azimuth is None else n_azimuth, cone)
    if method != "lm":
        raise ShapeError(f"method: expected 'lm' or 'adam', got {method!r}")
    f64 = torch.float64
    nr = DEFAULT_N_RADIAL if n_radial is None else int(n_radial)
    na = DEFAULT_N_AZIMUTH if n_azimuth is None else int(n_azimuth)
    y = torch.nan_to_num(measured.detach().to(f64))
    v64, _ = safe_normalize(view.detach().to(f64))
    n0, _ = safe_normalize(normal.detach().to(f64))
    t0 = tangent.detach().to(f64)
    t0 = t0 - dot(t0, n0, keepdim=True) * n0
    t0, tl = safe_normalize(t0)
    t0 = torch.where((tl > 1e-6)[:, None], t0, branchless_onb(n0)[0])  # a tangent parallel to n: any
    lo, hi = ALPHA_RANGE
    au0 = torch.nan_to_num(a_u.detach().to(f64), nan=0.1).clamp(lo, hi)
    av0 = torch.nan_to_num(a_v.detach().to(f64), nan=0.1).clamp(lo, hi)
    if model == "blinn_phong":
        av0 = au0
    dtype = measured.dtype if measured.dtype in (torch.float32, torch.float64) else f64

    def run(sl):
        return _refine_lm(patterns, model, y[sl], v64[sl], n0[sl], t0[sl], au0[sl], av0[sl], leds, cone,
                          int(iterations), nr, na, dtype)

    threads = max(1, torch.get_num_threads())
    parts = _parallel(run, N, max(64, min(_LM_BLOCK, -(-N // threads))), y.device)
    if parts:
        n, t, au, av, rho, l_init, loss, used = (torch.cat(z) for z in zip(*parts))
    else:
        n, t, au, av, rho, l_init, loss, used = n0, t0, au0, av0, au0 * 0, au0 * 0, au0 * 0, au0.long()
    if model == "blinn_phong":
        av = au
    report = RefineReport(int(iterations), float(l_init.median()) if N else float("nan"),
                          float(loss.median()) if N else float("nan"),
                          float((loss < l_init).to(f64).mean()) if N else 0.0, l_init, loss,
                          float(used.to(f64).mean()) if N else 0.0)
    dt = measured.dtype if measured.is_floating_point() else f64
    out = {"a_u": torch.maximum(au, av).to(dt), "a_v": torch.minimum(au, av).to(dt), "normal": n.to(dt),
           "tangent": torch.where((au >= av)[:, None], t, cross(n, t)).to(dt), "albedo": rho.to(dt),
           "loss": loss.to(dt)}
    return out, report


def refine(
    maps: dict[str, torch.Tensor],
    specular: torch.Tensor,
    patterns: PatternSet,
    view: torch.Tensor,
    model: str,
    leds: tuple[torch.Tensor, torch.Tensor] | None = None,
    iterations: int = 60,
    lr: float = 0.01,
    cone=None,
    method: str = "lm",
) -> tuple[dict[str, torch.Tensor], RefineReport]:
    """Refine the output of :func:`roughtorch.mapping.apply_mapping` against specular responses ``(B, P, C, H, W)``.

    Only pixels with ``mapping_mask > 0`` (or all, without it) are refined; returns a new maps dict with
    ``brdf_<model>``, ``surface_normal``, ``surface_tangent`` updated and ``refine_loss`` ``(B, 1, H, W)``.
    ``method``: as :func:`refine_pixels`.
    """
    from .brdf import MODELS

    key = f"brdf_{model}"
    for k in (key, "surface_normal", "surface_tangent"):
        if k not in maps:
            raise ShapeError(f"maps: missing {k!r}: run roughtorch.mapping.apply_mapping first")
    if specular.dim() != 5:
        raise ShapeError(f"specular: expected (B, P, C, H, W), got {tuple(specular.shape)}")
    B, P, _, H, W = specular.shape
    if P != len(patterns):
        raise ShapeError(f"specular: expected {len(patterns)} responses, got {P}")
    lum = luminance(specular, 2).permute(0, 2, 3, 1).reshape(-1, P)
    v = view.to(lum).expand(B, 3, H, W).permute(0, 2, 3, 1).reshape(-1, 3)
    vec = lambda k: maps[k].to(lum).permute(0, 2, 3, 1).reshape(-1, 3)  # noqa: E731
    prm = maps[key].to(lum).permute(0, 2, 3, 1).reshape(-1, maps[key].shape[1])
    names = MODELS[model].params
    if model in ("ward", "beckmann", "ggx"):
        au, av = prm[:, 0], prm[:, 1]
    elif model == "blinn_phong":
        au = av = torch.sqrt(2.0 / (prm[:, 0].clamp_min(0.0) + 2.0))
    else:
        au, av = (torch.sqrt(2.0 / (prm[:, i].clamp_min(0.0) + 2.0)) for i in range(2))
    sel = (maps["mapping_mask"].reshape(-1) > 0) if "mapping_mask" in maps else torch.ones_like(au, dtype=torch.bool)
    idx = torch.nonzero(sel)[:, 0]
    out, report = refine_pixels(patterns, model, lum[idx], v[idx], vec("surface_normal")[idx], vec("surface_tangent")[idx],
                                au[idx], av[idx], leds, iterations, lr, cone=cone, method=method)
    res = dict(maps)
    new_prm = prm.clone()
    p2 = model_parameters(model, out["a_u"], out["a_v"])
    new_prm[idx] = torch.stack([p2[k] for k in names], -1).to(new_prm)
    nn_, tt_ = vec("surface_normal").clone(), vec("surface_tangent").clone()
    nn_[idx], tt_[idx] = out["normal"].to(nn_), out["tangent"].to(tt_)
    loss = torch.zeros_like(au)
    loss[idx] = out["loss"].to(loss)
    img = lambda x, k: x.reshape(B, H, W, k).permute(0, 3, 1, 2).to(maps[key].dtype)  # noqa: E731
    res[key] = img(new_prm, len(names))
    res["surface_normal"] = img(nn_, 3)
    res["surface_tangent"] = img(tt_, 3)
    res["refine_loss"] = img(loss, 1)
    return res, report


# ------------------------------------------------------------------------------------------ previous optimiser
def _moments_mirror(model, n, v, t, au, av, leds, n_radial, n_azimuth, cone=None):
    """Unit-albedo moments ``M0 (N,)``, ``M1 (N, 3)``, ``M2 (N, 3, 3)`` of the lobe (times a cone emitter's
    support ``cone.support(w)`` where given)."""
    from .brdf import evaluate

    prm = model_parameters(model, au, av)
    if leds is None:
        scale = (torch.minimum(au, av).detach() * (n * v).sum(-1).detach().clamp(0.1, 1.0)).clamp(2e-3, 1.0)
        w, wt = mirror_quadrature(n[:, None, None], v[:, None, None], scale[:, None, None], n_radial, n_azimuth)
        w, wt = w[:, :, 0, 0], wt[:, :, 0, 0]  # (N, K, 3), (N, K)
    else:
        dirs, wts = leds
        w = dirs.to(n)[None].expand(n.shape[0], -1, -1)
        wt = wts.to(n)[None].expand(n.shape[0], -1)
    f = evaluate(model, w, v[:, None].expand_as(w), n[:, None].expand_as(w), t[:, None].expand_as(w),
                 **{k: p[:, None] for k, p in prm.items()})
    R = f * (w * n[:, None]).sum(-1).clamp_min(0.0) * wt
    if cone is not None:
        R = R * cone.support(w).to(R)
    return R.sum(-1), torch.einsum("nk,nki->ni", R, w), torch.einsum("nk,nki,nkj->nij", R, w, w)


def _forward_mirror(patterns: PatternSet, model, n, v, t, au, av, leds=None, n_radial=24, n_azimuth=32, cone=None):
    """The previous forward model: unit-albedo responses ``(N, P)`` by the mirror-centred rule of
    :func:`roughtorch.render.mirror_quadrature` (cone emitters as a node mask) or the LED sums."""
    m0, m1, m2 = _moments_mirror(model, n, v, t, au, av, leds, n_radial, n_azimuth, cone)
    return responses_from_moments(patterns, m0, m1, m2)


def _refine_adam(patterns, model, measured, view, normal, tangent, a_u, a_v, leds, iterations, lr, n_radial,
                 n_azimuth, cone):
    """The previous optimiser: Adam on the autograd gradient, best iterate per pixel (module docstring)."""
    y = measured.detach()
    n0, _ = safe_normalize(normal.detach())
    e1, e2 = branchless_onb(n0)
    t0 = tangent.detach()
    iso = model == "blinn_phong"
    x = torch.stack([torch.log(a_u.detach().clamp_min(1e-3)), torch.log(a_v.detach().clamp_min(1e-3)),
                     torch.zeros_like(a_u), torch.zeros_like(a_u), torch.zeros_like(a_u)], -1).requires_grad_(True)
    ynorm = (y * y).sum(-1).clamp_min(torch.finfo(y.dtype).tiny)

    def unpack(x):
        n, _ = safe_normalize(n0 + x[:, 2:3] * e1 + x[:, 3:4] * e2)
        c, s = torch.cos(x[:, 4:5]), torch.sin(x[:, 4:5])
        tt = c * t0 + s * torch.cross(n0, t0, dim=-1)
        tt = tt - (tt * n).sum(-1, keepdim=True) * n
        tt, _ = safe_normalize(tt)
        au = torch.exp(x[:, 0])
        av = au if iso else torch.exp(x[:, 1])
        return n, tt, au, av

    def loss_fn(x):
        n, tt, au, av = unpack(x)
        pred = _forward_mirror(patterns, model, n, view, tt, au, av, leds, n_radial, n_azimuth, cone)
        rho = (pred * y).sum(-1) / (pred * pred).sum(-1).clamp_min(torch.finfo(y.dtype).tiny)
        return ((rho[:, None] * pred - y) ** 2).sum(-1) / ynorm, rho

    opt = torch.optim.Adam([x], lr=lr)
    with torch.no_grad():
        l_init, rho_best = loss_fn(x)
    best_x = x.detach().clone()
    best_l = l_init.clone()
    for _ in range(iterations):
        opt.zero_grad()
        l, rho = loss_fn(x)
        with torch.no_grad():  # keep the best iterate per pixel (evaluated before this step)
            better = l < best_l
            best_l = torch.where(better, l, best_l)
            best_x = torch.where(better[:, None], x.detach(), best_x)
            rho_best = torch.where(better, rho, rho_best)
        l.sum().backward()
        opt.step()
    with torch.no_grad():
        l, rho = loss_fn(x)
        better = l < best_l
        best_l = torch.where(better, l, best_l)
        best_x = torch.where(better[:, None], x.detach(), best_x)
        rho_best = torch.where(better, rho, rho_best)
        n, tt, au, av = unpack(best_x)
    report = RefineReport(iterations, float(l_init.median()), float(best_l.median()),
                          float((best_l < l_init).to(torch.float64).mean()), l_init, best_l, float(iterations))
    out = {"a_u": torch.maximum(au, av), "a_v": torch.minimum(au, av), "normal": n,
           "tangent": torch.where((au >= av)[:, None], tt, torch.cross(n, tt, dim=-1)), "albedo": rho_best, "loss": best_l}
    return out, report
