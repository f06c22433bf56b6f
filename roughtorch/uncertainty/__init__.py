"""Per-pixel uncertainty: propagation of the camera noise model through the whole estimate (first order, plus
the Rice law of the eigenvalue split).

The stored values' variance ``Var(y) = s y + r^2`` (capture spec ``noise``) is carried through exposure
normalisation, the HDR merge and the dark frame (a common term of every condition), the polarization
separation, the fixed moment solve (``Cov(x) = A+ Sigma A+^T``) and each method's statistics (closed-form
gradients), with the Rice law of the eigenvalue split near isotropy.  The chain step by step, and how it is
checked (``tests/uncertainty/``, ``scripts/uncertainty_mc.py``), is in ``docs/uncertainty.md``.
One-light-at-a-time captures: every synthesized condition is a linear combination of the LED images, so the
responses' covariance ``W diag(var) W^T`` is correlated across conditions; :mod:`.olat` propagates it exactly
through ``A+ W``; a polarizer series of OLAT images, separated after the synthesis, through the first-order
weights of each pattern's separation (:class:`.olat.SeriesCovariance`).
Coverage cones (:class:`~roughtorch.cone_fit.ConeEstimator`, limited setups): :mod:`.cone` linearises the
truncation correction (the table's bilinear slopes) and the cone diffuse fit (implicit function theorem) as
response-space rows; an OLAT capture under a cone gets the synthesized responses' own covariance
(:func:`.olat.olat_covariance` ``of="responses"``, :func:`.propagate.covariance_from_responses`).

Submodules: :mod:`.variances` (noise model -> response covariance, ``A+ Sigma A+^T``), :mod:`.jacobians`,
:mod:`.split` (Rice factors), :mod:`.propagate` (standard errors), :mod:`.olat` (OLAT covariance),
:mod:`.cone` (coverage cones),
:mod:`.maps` (``uncertainty.exr`` of a capture, the mapping's noise flag, Monte Carlo check), :mod:`.export`
(ONNX: closed forms only, so every method exports; the ``full`` method's ``tangent="projection"`` row uses
autodiff and does not), :mod:`.graph` (response variances inside the whole-capture graph),
:mod:`.examples` (the docstrings' inputs).

Output channels (spec): ``sigma_u``, ``sigma_v`` (roughness units), ``specular_normal_deg``, ``tangent_deg``
(``full`` only; capped at ``90 / sqrt(3)`` degrees, the spread of a uniformly random axis), ``specular_albedo``
(relative), ``diffuse_normal_deg``, ``diffuse_albedo`` (relative; with a diffuse part only).  Tensors are
``(B, C, H, W)`` at the boundaries and ``(B, K, N)`` pixel rows inside.

References:
    Ghosh et al. (2009), eqs. 3-8 (moments, covariance, eigenvalues); Ma et al. (2007) (separation, normals).
    Standard first-order (delta-method) propagation, e.g. JCGM 100:2008 (GUM) §5.1.2; eigenvalue and
    eigenvector perturbation as in Magnus & Neudecker, *Matrix Differential Calculus*, ch. 8.
"""
from __future__ import annotations

from .cone import (
    ConeStandardErrors,
    cone_diffuse_errors,
    cone_diffuse_rows,
    cone_standard_errors,
    truncation_errors,
)
from .export import SpecularErrorsGraph, StandardErrorsGraph, export_standard_errors
from .jacobians import (
    autodiff_jacobian,
    full_gradients,
    isotropic_gradients,
    limited_gradients,
    normal_variance,
)
from .maps import (
    NOISY_ROUGHNESS_FRACTION,
    TileVariances,
    monte_carlo_spread,
    monte_carlo_spread_series,
    noisy_roughness,
    uncertainty_maps,
)
from .olat import OlatCovariance, SeriesCovariance, olat_covariance
from .propagate import (
    TANGENT_CAP_DEG,
    UNCERTAINTY_CHANNELS,
    UNCERTAINTY_UNITS,
    StandardErrors,
    covariance_from_responses,
    covariance_operators,
    estimate_with_errors,
    gradient_variance,
    output_names,
    quadratic_forms,
    response_covariance_operators,
    standard_errors,
)
from .variances import (
    ResponseVariances,
    common_row,
    covariance_rows,
    image_variance,
    merged_variance,
    pair_variances,
    response_variances,
    series_coefficients,
    series_variances,
    uncertainty_support,
    unknowns_covariance,
    unknowns_covariance_entries,
)

__all__ = [
    "NOISY_ROUGHNESS_FRACTION",
    "TANGENT_CAP_DEG",
    "UNCERTAINTY_CHANNELS",
    "UNCERTAINTY_UNITS",
    "ConeStandardErrors",
    "OlatCovariance",
    "ResponseVariances",
    "SeriesCovariance",
    "SpecularErrorsGraph",
    "StandardErrors",
    "StandardErrorsGraph",
    "TileVariances",
    "autodiff_jacobian",
    "common_row",
    "covariance_from_responses",
    "cone_diffuse_errors",
    "cone_diffuse_rows",
    "cone_standard_errors",
    "covariance_operators",
    "covariance_rows",
    "estimate_with_errors",
    "export_standard_errors",
    "full_gradients",
    "gradient_variance",
    "image_variance",
    "isotropic_gradients",
    "limited_gradients",
    "merged_variance",
    "monte_carlo_spread",
    "monte_carlo_spread_series",
    "noisy_roughness",
    "normal_variance",
    "olat_covariance",
    "output_names",
    "pair_variances",
    "quadratic_forms",
    "response_covariance_operators",
    "response_variances",
    "series_coefficients",
    "series_variances",
    "standard_errors",
    "truncation_errors",
    "uncertainty_maps",
    "uncertainty_support",
    "unknowns_covariance",
    "unknowns_covariance_entries",
]
