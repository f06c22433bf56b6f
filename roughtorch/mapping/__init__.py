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
    5    ``M0``: the lobe's directional albedo at unit scale (divides the measured specular albedo);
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

Layout: :mod:`.table` (table data, persistence, cache), :mod:`.frames` (local and measured frames, lobe
statistics), :mod:`.build` (building with the simulator; :func:`get_table`), :mod:`.invert` (per-pixel
inversion), :mod:`.maps` (image-level application).  The exportable module is
:class:`roughtorch.export.MappingModule`; the ``fit --model`` glue is :func:`roughtorch.pipeline.add_model_maps`.

References:
    Ghosh et al. 2009, "Estimating specular roughness and anisotropy from second order spherical gradient
    illumination", §5.2-5.3.  Ma et al. 2007 (diffuse normals).  Walter 2005, Notes on the Ward BRDF;
    Walter et al. 2007 (microfacet roughness conventions).
"""
from __future__ import annotations

from .build import (
    build_table,
    exact_measurements,
    get_table,
    model_reflectance,
    round_trip_accuracy,
    stage_moments_per_node,
)
from .frames import covariance_entries, lobe_statistics, measured_frame, plane_frame
from .invert import TableInterpolator, forward_lookup, inverse_table, invert, lobe_albedo
from .maps import (
    apply_mapping,
    brdf_channels,
    image_to_pixels,
    map_pixels,
    measured_covariance,
    parameter_rows,
    pixels_to_image,
    specular_scale,
)
from .table import (
    COLUMNS,
    ISOTROPIC_MODELS,
    MAPPED_MODELS,
    MAPPING_REASON_TEXT,
    SCALE_NAMES,
    TABLE_VERSION,
    MappingReason,
    MappingTable,
    TableGrid,
    cache_dir,
    cache_path,
    check_model,
    layout_hash,
    load_table,
    model_parameters,
    save_table,
    shipped_table_path,
)

__all__ = [
    "COLUMNS",
    "ISOTROPIC_MODELS",
    "MAPPED_MODELS",
    "MAPPING_REASON_TEXT",
    "SCALE_NAMES",
    "TABLE_VERSION",
    "MappingReason",
    "MappingTable",
    "TableGrid",
    "TableInterpolator",
    "apply_mapping",
    "build_table",
    "cache_dir",
    "cache_path",
    "check_model",
    "covariance_entries",
    "exact_measurements",
    "forward_lookup",
    "get_table",
    "image_to_pixels",
    "inverse_table",
    "invert",
    "layout_hash",
    "load_table",
    "lobe_statistics",
    "map_pixels",
    "measured_covariance",
    "measured_frame",
    "model_parameters",
    "model_reflectance",
    "parameter_rows",
    "pixels_to_image",
    "plane_frame",
    "round_trip_accuracy",
    "save_table",
    "shipped_table_path",
    "specular_scale",
    "brdf_channels",
    "stage_moments_per_node",
    "lobe_albedo",
]
