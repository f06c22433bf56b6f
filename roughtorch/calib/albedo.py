"""Absolute albedo from a reference patch of known diffuse reflectance in the frame.

The fitted albedos are in the capture's units (camera response x exposure x emitter intensity): a gain
``k_c`` per channel ``c`` that is common to every pixel.  A patch of known diffuse reflectance ``a_c``
(a calibrated grey card, a Spectralon tile) measures it: with ``m_c`` the mean fitted diffuse albedo over
the patch's valid pixels,

    s_c = a_c / m_c,      diffuse_albedo_c <- s_c * diffuse_albedo_c,   specular_albedo_c <- s_c * specular_albedo_c.

Both albedos scale by the same ``s_c`` because both are linear in the same image values (the capture's
gain multiplies the specular and the diffuse responses alike; the moments' ratios, hence normals and
roughness, do not change).  The mean is an unweighted mean over the patch pixels that the fit kept
(mask = 1); a patch with no such pixel, or a non-positive mean, cannot calibrate.

Capture field: ``"reference": {"region": [u0, v0, u1, v1], "albedo": [r, g, b]}`` (an extension of the
capture format; :class:`roughtorch.io.capture.Reference`).

References:
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
"""
from __future__ import annotations

import numpy as np

from ..errors import CaptureError

__all__ = ["reference_scale", "apply_albedo_scale"]


def reference_scale(diffuse_albedo: np.ndarray, valid: np.ndarray, region: tuple[int, int, int, int],
                    albedo, *, file: str | None = None) -> tuple[np.ndarray, dict]:
    """Per-channel scale ``s_c = albedo_c / mean(diffuse_albedo_c over the patch's valid pixels)``.

    Args:
        diffuse_albedo: ``(C, H, W)`` fitted diffuse albedo (C = 3, R, G, B).
        valid: bool ``(H, W)``, the fit's mask.
        region: ``(u0, v0, u1, v1)``, columns ``u0 <= u < u1``, rows ``v0 <= v < v1``.
        albedo: ``(C,)`` known reflectance of the patch.
        file: capture.json, for the error message.

    Returns:
        ``(scale float64 (C,), report section)``; the section holds the region, the reference albedo, the
        measured patch mean, the scale, the number of patch pixels used and the patch's relative spread
        (standard deviation / mean per channel: a patch that is not uniform, or partly in shadow, shows here).

    Raises:
        CaptureError: no valid pixel in the patch, or a patch mean that is not positive and finite
            (field ``reference.region``).

    Examples:
        >>> import numpy as np
        >>> fitted = np.full((3, 4, 4), 0.25)
        >>> scale, section = reference_scale(fitted, np.ones((4, 4), bool), (0, 0, 2, 2), [0.5, 0.5, 0.5])
        >>> scale.tolist(), section['pixels']
        ([2.0, 2.0, 2.0], 4)
    """
    u0, v0, u1, v1 = (int(x) for x in region)
    a = np.asarray(albedo, dtype=np.float64)
    patch = np.asarray(diffuse_albedo[:, v0:v1, u0:u1], dtype=np.float64)
    ok = np.asarray(valid[v0:v1, u0:u1], dtype=bool)
    n = int(ok.sum())
    if n == 0:
        raise CaptureError(f"no valid fitted pixel in the reference patch {[u0, v0, u1, v1]} (is it inside the "
                           "mask, lit and polarization-separated?)", file=file, field="reference.region")
    vals = patch[:, ok]  # (C, n)
    mean = vals.mean(axis=1)
    if not (np.isfinite(mean).all() and (mean > 0).all()):
        raise CaptureError(f"the reference patch {[u0, v0, u1, v1]} has a mean diffuse albedo {mean.tolist()}: "
                           "expected positive values", file=file, field="reference.region")
    scale = a / mean
    section = {
        "region": [u0, v0, u1, v1],
        "albedo": a.tolist(),
        "measured_diffuse_albedo": mean.tolist(),
        "scale": scale.tolist(),
        "pixels": n,
        "patch_relative_std": (vals.std(axis=1) / mean).tolist(),
    }
    return scale, section


def apply_albedo_scale(maps: dict, scale: np.ndarray, keys=("diffuse_albedo", "specular_albedo")) -> None:
    """Multiply the albedo maps ``(C, H, W)`` of ``maps`` by ``scale`` ``(C,)`` in place (masked pixels
    are 0 and stay 0).

    Examples:
        >>> import numpy as np
        >>> maps = {'diffuse_albedo': np.full((3, 2, 2), 0.25), 'specular_albedo': np.full((3, 2, 2), 0.1)}
        >>> apply_albedo_scale(maps, np.array([2.0, 2.0, 2.0]))  # in place
        >>> float(maps['diffuse_albedo'][0, 0, 0]), float(maps['specular_albedo'][0, 0, 0])
        (0.5, 0.2)
    """
    s = np.asarray(scale, dtype=np.float64)
    for k in keys:
        if k in maps:
            maps[k] = (maps[k].astype(np.float64) * s[:, None, None]).astype(maps[k].dtype)
