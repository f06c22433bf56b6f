"""The eigenvalue split near isotropy: the Rice distribution of a 2-D Gaussian vector's length.

The two eigenvalues of the lobe's 2x2 covariance block are ``lam = m +- d`` with ``d = |s|`` the length of
``s = ((a - c) / 2, b)``.  First-order propagation treats ``d`` as linear in the noise along the measured
split direction, which holds when the true split ``nu`` is large against the noise ``sigma`` of ``s``; for
near-isotropic lobes at low SNR (``nu ~ sigma``) ``d`` is the length of a Gaussian vector, Rice distributed
(Rice 1944), with a smaller spread: ``Var(d) = sigma^2 (2 + x^2 - mu(x)^2)`` for ``x = nu / sigma`` and
``mu(x) = E d / sigma = sqrt(pi / 2) L_1/2(-x^2 / 2) = sqrt(pi / 2) ((1 + 2z) I0e(z) + 2z I1e(z))``,
``z = x^2 / 4`` (``2 - pi / 2`` of the first-order value at ``x = 0``, ``1 - 1 / (2 x^2)`` for large
``x``).  By Stein's lemma a Gaussian ``m`` correlated with ``s`` has
``Cov(m, d) = Cov(m, s_par) E[cos phi] = Cov(m, s_par) kappa(x)``,
``kappa(x) = d mu / dx = sqrt(pi / 8) x (I0e(z) + I1e(z))``.

``I0e``, ``I1e`` (exponentially scaled modified Bessel functions) are the polynomial approximations of
Abramowitz & Stegun 9.8.1-9.8.4 (relative error < 2e-7); above ``x = 8`` the asymptotic forms
``1 - 1 / (2 x^2)`` replace both factors (error < 3e-4).  They fill a table at import; per pixel
:func:`rice_factors` interpolates it.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..statistics import clamp_nan

__all__ = ["rice_factors"]

_I0_SMALL = (1.0, 3.5156229, 3.0899424, 1.2067492, 0.2659732, 0.0360768, 0.0045813)
_I1_SMALL = (0.5, 0.87890594, 0.51498869, 0.15084934, 0.02658733, 0.00301532, 0.00032411)
_I0_LARGE = (0.39894228, 0.01328592, 0.00225319, -0.00157565, 0.00916281, -0.02057706, 0.02635537,
             -0.01647633, 0.00392377)
_I1_LARGE = (0.39894228, -0.03988024, -0.00362018, 0.00163801, -0.01031555, 0.02282967, -0.02895312,
             0.01787654, -0.00420059)
_X_ASYMPTOTIC = 8.0


def _poly(t: Tensor, c: tuple[float, ...]) -> Tensor:
    out = torch.full_like(t, c[-1])
    for a in reversed(c[:-1]):
        out = out * t + a
    return out


def _bessel_scaled(z: Tensor) -> tuple[Tensor, Tensor]:
    """``(I0e(z), I1e(z))`` for ``z >= 0`` (A&S 9.8.1-9.8.4)."""
    small = z <= 3.75
    t2 = (z / 3.75) ** 2
    e = torch.exp(-torch.where(small, z, 0.0))
    i0s, i1s = _poly(t2, _I0_SMALL) * e, _poly(t2, _I1_SMALL) * z * e
    zl = torch.where(small, 3.75, z)
    u = 3.75 / zl
    rs = torch.rsqrt(zl)
    return torch.where(small, i0s, _poly(u, _I0_LARGE) * rs), torch.where(small, i1s, _poly(u, _I1_LARGE) * rs)


def _rice_exact(x: Tensor) -> tuple[Tensor, Tensor]:
    """``(Var(d) / sigma^2, kappa)`` from the Bessel forms (module docstring), ``x >= 0``."""
    xs = x.clamp_max(_X_ASYMPTOTIC)
    z = 0.25 * xs * xs
    i0, i1 = _bessel_scaled(z)
    mu = math.sqrt(0.5 * math.pi) * ((1.0 + 2.0 * z) * i0 + 2.0 * z * i1)
    rho = (2.0 + xs * xs - mu * mu).clamp(0.0, 1.0)
    kappa = (math.sqrt(0.125 * math.pi) * xs * (i0 + i1)).clamp(0.0, 1.0)
    far = x > _X_ASYMPTOTIC
    tail = 1.0 - 0.5 / torch.where(far, x * x, 1.0)
    return torch.where(far, tail, rho), torch.where(far, tail, kappa)


_TABLE_SIZE = 512
_T = torch.linspace(0.0, 1.0, _TABLE_SIZE + 1, dtype=torch.float64)
_X = _T[:-1] / (1.0 - _T[:-1])
_TABLE = torch.stack(_rice_exact(_X))  # (2, n): rho, kappa at t = x / (1 + x) on a uniform grid
_TABLE = torch.cat([_TABLE, torch.ones(2, 1, dtype=torch.float64)], 1)  # t = 1: x = inf


def rice_factors(x: Tensor) -> tuple[Tensor, Tensor]:
    """``(Var(d) / sigma^2, kappa)`` of a Rice distribution with ``x = nu / sigma >= 0`` (module docstring).

    Linear interpolation in ``t = x / (1 + x)`` of a 513-entry table of the Bessel forms (float64 at
    import; error < 2e-4, largest at the asymptotic switch x = 8), a handful of elementwise ops and gathers per pixel (ONNX-exportable).

    Examples:
        >>> var, kappa = rice_factors(torch.tensor([0.0, 100.0], dtype=torch.float64))
        >>> round(float(var[0]), 4), round(2 - math.pi / 2, 4)  # x = 0: Rayleigh, Var(d) = (2 - pi/2) sigma^2
        (0.4292, 0.4292)
        >>> round(float(var[1]), 3), round(float(kappa[1]), 3)  # x >> 1: Gaussian, the first order
        (1.0, 1.0)
    """
    t = clamp_nan(x, 0.0, 1e30)  # undefined pixels: any finite answer
    t = t / (1.0 + t) * _TABLE_SIZE
    i = torch.floor(t).clamp(0, _TABLE_SIZE - 1)
    f = t - i
    i = i.long()
    tab = _TABLE.to(x)
    lo, hi = tab[:, i], tab[:, i + 1]
    out = lo + f * (hi - lo)
    return out[0], out[1]
