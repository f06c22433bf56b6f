"""Per-pixel uncertainty: propagation of the camera noise model through the whole estimate (first order, plus
the Rice law of the eigenvalue split).

Chain (capture spec, ``noise`` and ``uncertainty.exr``; design notes "data flow"):

1. **Image variances.**  A stored value ``y`` has ``Var(y) = s y + r^2`` (:class:`roughtorch.io.capture.Noise`,
   per capture or per image entry), evaluated at the measured value (an unbiased plug-in: the model is
   linear in the mean).
2. **Normalisation** (:mod:`roughtorch.io.responses`): ``x = y / e - d`` for exposure ``e`` and dark frame ``d``.
   The HDR merge ``x = sum_k w_k x_k / sum_k w_k`` with ``w_k = e_k`` over the unsaturated exposures gives
   ``Var(x) = sum_k Var(y_k) / (sum_k e_k)^2`` (the stored values are predicted as ``y_k = e_k (x + d)``;
   for 16-bit PNG/TIFF and RAW a predicted ``y_k >= 1`` counts as saturated, EXR never saturates).  The
   dark frame is subtracted from every image of its polarization: its variance ``Var(d) = s d + r^2`` is
   *common* to all conditions (a rank-one term of the response covariance, along the all-ones vector).
3. **Separation** (:mod:`roughtorch.separation`): a pair gives ``S = par - cross`` and ``D = 2 cross``, so
   ``Var(S) = Var(par) + Var(cross)``, ``Var(D) = 4 Var(cross)`` and ``Cov(S, D) = -2 Var(cross)``.  The
   response covariance is diagonal over conditions and channels (independent images) plus the dark term.
   ``Cov(S, D)`` is returned but no output needs it: every output channel is a function of the specular
   unknowns alone or of the diffuse unknowns alone (the tangent's re-expression on the diffuse plane keeps
   its azimuth), so only the marginal covariances enter.  A polarizer series goes through its fit
   (:func:`series_variances`: the images predicted from the fitted amplitude and angle, then the fixed
   pseudo-inverse or max/min).  One-light-at-a-time captures are not propagated
   (:func:`uncertainty_support` says so): their responses are correlated over all conditions through every
   LED image, which needs the per-LED images.
4. **Moment solve**: the unknowns are ``x = A+ z`` for the fixed pseudo-inverse ``A+``
   (:class:`roughtorch.moments.MomentSolver`), so ``Cov(x) = A+ Sigma A+^T`` exactly
   (:func:`unknowns_covariance`).  Luminance unknowns combine channels with weights ``w_c``:
   ``Sigma_lum = sum_c w_c^2 Sigma_c`` (channels are independent).
5. **Statistics**: ``Var(f) = g^T Cov(x) g`` for the gradient ``g`` of each output ``f`` with respect to the
   unknowns.  It is evaluated without forming ``Cov(x)``: ``h = A+^T g`` (one matrix product for all
   pixels) and ``Var(f) = sum_p h_p^2 Var(z_p) + (g . A+ 1)^2 Var(common)``, with closed-form gradients
   for every method (:mod:`.jacobians`).
6. **Eigenvalue split** (``full``, :mod:`.split`): near isotropy ``(lam1 - lam2) / 2`` is the length of a
   2-D Gaussian vector, Rice distributed; its variance and its covariance with the mean eigenvalue are
   scaled by the Rice factors (exact for Gaussian noise, the first-order values for a well resolved split).

Closed-form Jacobians of every method's statistics: :mod:`roughtorch.uncertainty.jacobians`.

ONNX: :func:`export_standard_errors` exports the graph of any method (closed forms: elementwise ops and
matrix products; only the ``full`` method's ``tangent="projection"`` row uses autodiff and does not export).

Submodules: :mod:`.variances` (noise model -> response covariance, ``A+ Sigma A+^T``), :mod:`.jacobians`,
:mod:`.split` (Rice factors), :mod:`.propagate` (standard errors), :mod:`.maps` (``uncertainty.exr`` of a
capture, the mapping's noise flag, Monte Carlo check), :mod:`.export` (ONNX).

Output channels (spec): ``sigma_u``, ``sigma_v`` (roughness units), ``specular_normal_deg``, ``tangent_deg``
(``full`` only), ``specular_albedo`` (relative), ``diffuse_normal_deg``, ``diffuse_albedo`` (relative) (the
diffuse ones only with a diffuse part).  ``tangent_deg`` is capped at ``90 / sqrt(3)`` degrees, the spread
of a uniformly random axis, where the lobe is too close to isotropic for a first-order answer.  Angles are
in degrees (files for people), everything else in the maps' units.  Tensors are ``(B, C, H, W)`` at the
boundaries and ``(B, K, N)`` pixel rows inside.

References:
    Ghosh et al. (2009), eqs. 3-8 (moments, covariance, eigenvalues); Ma et al. (2007) (separation, normals).
    Standard first-order (delta-method) propagation, e.g. JCGM 100:2008 (GUM) §5.1.2; eigenvalue and
    eigenvector perturbation as in Magnus & Neudecker, *Matrix Differential Calculus*, ch. 8.
"""
from __future__ import annotations

from .export import SpecularErrorsGraph, StandardErrorsGraph, export_standard_errors
from .jacobians import (
    autodiff_jacobian,
    full_gradients,
    isotropic_gradients,
    limited_gradients,
)
from .maps import (
    NOISY_ROUGHNESS_FRACTION,
    monte_carlo_spread,
    noisy_roughness,
    uncertainty_maps,
)
from .propagate import (
    TANGENT_CAP_DEG,
    UNCERTAINTY_CHANNELS,
    StandardErrors,
    gradient_variance,
    output_names,
    standard_errors,
)
from .variances import (
    ResponseVariances,
    image_variance,
    merged_variance,
    pair_variances,
    response_variances,
    series_variances,
    uncertainty_support,
    unknowns_covariance,
)

__all__ = [
    "NOISY_ROUGHNESS_FRACTION",
    "TANGENT_CAP_DEG",
    "UNCERTAINTY_CHANNELS",
    "ResponseVariances",
    "SpecularErrorsGraph",
    "StandardErrors",
    "StandardErrorsGraph",
    "autodiff_jacobian",
    "export_standard_errors",
    "full_gradients",
    "gradient_variance",
    "image_variance",
    "isotropic_gradients",
    "limited_gradients",
    "merged_variance",
    "monte_carlo_spread",
    "noisy_roughness",
    "output_names",
    "pair_variances",
    "response_variances",
    "series_variances",
    "standard_errors",
    "uncertainty_maps",
    "uncertainty_support",
    "unknowns_covariance",
]
