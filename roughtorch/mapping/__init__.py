"""From model-independent roughness to BRDF-model parameters: view- and stage-aware look-up tables.

The paper (§5.2) maps its roughness to a model by "a scale factor or a look-up table".  A single scale is
not enough: the measured lobe foreshortens at oblique view, the projected tangent drifts and the lobe's mean
(hence the specular normal) leaves the true normal.  This module tabulates the *forward* map (model
parameters, view and tangent angle -> the covariance, normal offset and albedo the estimator measures) with
the simulator's quadrature, and inverts it per pixel with a fixed number of Newton steps (no data-dependent
control flow: exportable).  The covariance is rebuilt from the estimator's maps (:func:`measured_covariance`);
stage tables (LED sums of a ``lights.csv`` layout) flag pixels the layout cannot resolve as *unresolved*
rather than return a confident wrong number.  The derivation (table axes and channels, the measured frame,
the inversion, the two-root tangent ambiguity and how the diffuse normal resolves it, stage tables) is in
``docs/mapping.md``.

Tables are versioned (:data:`TABLE_VERSION`), cached (``$ROUGHTORCH_CACHE`` or ``~/.cache/roughtorch``, keyed
by model + layout hash + version), shipped for the continuous emitter in ``roughtorch/data/lut_<model>.npz``
and built by ``roughtorch lut``; each carries its own round-trip accuracy on held-out off-grid points.

Layout: :mod:`.table` (table data, persistence, cache), :mod:`.frames` (local and measured frames, lobe
statistics), :mod:`.build` (building with the simulator; :func:`get_table`), :mod:`.invert` (per-pixel
inversion), :mod:`.maps` (image-level application).  The exportable module is
:class:`roughtorch.export.MappingModule`; the ``fit --model`` glue is :func:`roughtorch.pipeline.add_model_maps`.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §5.2-5.3.
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007 (diffuse normals).
    * B. Walter. "Notes on the Ward BRDF". Technical Report PCG-05-06, Cornell University, 2005.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007 (microfacet roughness conventions).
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
from .invert import (
    TableInterpolator,
    forward_lookup,
    inverse_table,
    invert,
    lobe_albedo,
)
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
