"""LED layouts of light stages: geodesic layouts, exact spherical-Voronoi solid angles, relative intensities
from a white reference, and the ``lights.csv`` file of the capture spec.

Conventions: directions are unit 3-vectors in the stage frame pointing from the object toward the LED;
solid angles in steradians; angles in radians (degrees only in files and reports for people).

``lights.csv`` (capture spec): header ``x,y,z,weight``, one LED per row (row order = the ``light`` index of
``images[]``); ``weight`` = solid angle times calibrated relative intensity (LED ``i`` shines
``E(l_i) * weight_i`` in pattern mode).

Spherical Voronoi cells are computed exactly: the cell of LED ``i`` is the intersection of the hemispheres
``{w : w . (l_i - l_j) >= 0}``; each of the six cube faces (gnomonic charts, where great circles are straight
lines) is clipped by these half-planes (only the violated ones, most violated first) and the clipped convex
polygons' solid angles are summed with the Van Oosterom-Strackee triangle formula.  The result is exact up to
float64 rounding (the cells sum to 4 pi to ~1e-12), for any layout, including partial ones (cells of LEDs at
the border of a partial stage then extend over the empty part of the sphere: pass ``weights`` explicitly or
use :func:`voronoi_solid_angles` with ``cap`` to clip to the stage's support cone).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * A. Van Oosterom, J. Strackee. "The Solid Angle of a Plane Triangle". IEEE Trans. Biomedical
      Engineering 30(2), 1983.
    * E. B. Saff, A. B. J. Kuijlaars. "Distributing Many Points on a Sphere". The Mathematical Intelligencer
      19(1), 1997 (spiral / Fibonacci point sets).
"""
from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .._checks import validate_choice
from ..errors import CalibrationError, CaptureError
from ..io.atomic import atomic_write
from .angles import (  # re-exported: part of the layout API
    nearest_neighbour_angles,
    resolvable_roughness,
)
from .camera import camera_axis
from .highlights import (
    LEDCalibration,
    label_highlights,
    led_directions,
    triangulate_leds,
)
from .mirror_ball import MirrorBall, to_gray

__all__ = [
    "LEDLayout",
    "fibonacci_directions",
    "icosphere_directions",
    "geodesic_layout",
    "voronoi_solid_angles",
    "nearest_neighbour_angles",
    "resolvable_roughness",
    "relative_intensities",
    "read_lights_csv",
    "write_lights_csv",
    "LEDStageCalibration",
    "calibrate_leds",
]


class LEDLayout(NamedTuple):
    """An LED layout: ``directions (N, 3)`` float64 unit vectors and ``weights (N,)`` float64 (steradians
    times relative intensity; the solid angles alone for generated layouts).

    Examples:
        >>> lay = geodesic_layout(20)
        >>> tuple(lay.directions.shape), tuple(lay.weights.shape)
        ((20, 3), (20,))
    """

    directions: torch.Tensor
    weights: torch.Tensor


# ------------------------------------------------------------------------------------------------- layouts
def fibonacci_directions(n: int) -> torch.Tensor:
    """``n`` near-uniform unit directions ``(n, 3)`` float64 on a Fibonacci (golden-angle) spiral, z from
    ``1 - 1/n`` to ``-1 + 1/n`` (equal-area latitude bands).

    Examples:
        >>> d = fibonacci_directions(100)
        >>> tuple(d.shape), bool(torch.allclose(d.norm(dim=-1), torch.ones(100, dtype=torch.float64)))
        ((100, 3), True)
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise CalibrationError(f"number of LEDs must be a positive integer, got {n!r}")
    k = torch.arange(n, dtype=torch.float64)
    z = 1.0 - (2.0 * k + 1.0) / n
    phi = k * (math.pi * (3.0 - math.sqrt(5.0)))
    s = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    return torch.stack([s * torch.cos(phi), s * torch.sin(phi), z], dim=-1)


def icosphere_directions(frequency: int) -> torch.Tensor:
    """Vertices ``(10 f^2 + 2, 3)`` of the icosahedron with each edge divided into ``f`` parts (class I
    geodesic sphere), projected on the unit sphere; f = 4 gives 162 LEDs ~16 degrees apart.

    Examples:
        >>> icosphere_directions(1).shape  # the icosahedron's 12 vertices
        torch.Size([12, 3])
        >>> icosphere_directions(2).shape  # 10 f^2 + 2
        torch.Size([42, 3])
    """
    if isinstance(frequency, bool) or not isinstance(frequency, int) or frequency < 1:
        raise CalibrationError(f"icosphere frequency must be a positive integer, got {frequency!r}")
    p = (1.0 + math.sqrt(5.0)) / 2.0
    V = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p],
                  [0, -1, -p], [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], float)
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
         (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    f = frequency
    pts = []
    for a, b, c in F:
        A, B, C = V[a], V[b], V[c]
        for i in range(f + 1):
            for j in range(f + 1 - i):
                pts.append((A * (f - i - j) + B * i + C * j) / f)
    P = np.asarray(pts)
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    # deduplicate shared edge/corner points
    key = np.round(P * 1e9).astype(np.int64)
    _, idx = np.unique(key, axis=0, return_index=True)
    P = P[np.sort(idx)]
    return torch.as_tensor(P, dtype=torch.float64)


def geodesic_layout(n_or_spacing: int | float = 150, method: str = "fibonacci") -> LEDLayout:
    """A full-sphere LED layout with exact spherical-Voronoi solid-angle weights (sum 4 pi).

    Args:
        n_or_spacing: an ``int`` is the number of LEDs; a ``float`` is the target nearest-neighbour spacing
            in radians (hexagonal packing: ``n = round(4 pi / (sqrt(3)/2 spacing^2))``; 18 degrees gives 147,
            the paper's ~150-LED sphere).  With ``method="icosphere"`` an int is the subdivision frequency
            (10 f^2 + 2 LEDs) and a float picks the frequency whose edge length is closest to the spacing.
        method: ``"fibonacci"`` or ``"icosphere"``.

    Returns:
        :class:`LEDLayout` (directions ``(N, 3)``, weights ``(N,)`` steradians), float64.

    Examples:
        >>> lay = geodesic_layout(150)
        >>> lay.directions.shape[0], round(float(lay.weights.sum()), 9) == round(4 * math.pi, 9)
        (150, True)
    """
    if isinstance(n_or_spacing, bool) or not isinstance(n_or_spacing, (int, float)):
        raise CalibrationError(f"n_or_spacing must be an int (count) or a float (radians), got {n_or_spacing!r}")
    if isinstance(n_or_spacing, float) and not (0 < n_or_spacing < math.pi / 2):
        raise CalibrationError(f"LED spacing must be in (0, pi/2) radians, got {n_or_spacing!r}")
    if method == "fibonacci":
        if isinstance(n_or_spacing, float):
            n = max(4, int(round(4 * math.pi / (math.sqrt(3) / 2 * n_or_spacing**2))))
        else:
            n = n_or_spacing
        d = fibonacci_directions(n)
    elif method == "icosphere":
        if isinstance(n_or_spacing, float):
            edge = 1.1071487177940904  # icosahedron edge angle, radians
            f = max(1, int(round(edge / n_or_spacing)))
        else:
            f = n_or_spacing
        d = icosphere_directions(f)
    else:
        raise CalibrationError(f"layout method must be 'fibonacci' or 'icosphere', got {method!r}")
    return LEDLayout(d, voronoi_solid_angles(d))


# ---------------------------------------------------------------------------------------- spherical Voronoi
def _triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Solid angle of spherical triangles with (unnormalised) vertex rays ``(..., 3)`` (Van Oosterom-Strackee)."""
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = la * lb * lc + np.einsum("...i,...i->...", a, b) * lc + np.einsum("...i,...i->...", a, c) * lb \
        + np.einsum("...i,...i->...", b, c) * la
    return 2.0 * np.arctan2(num, den)


_FACES = [(np.array(a, float), np.array(e1, float), np.array(e2, float)) for a, e1, e2 in (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)), ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
    ((0, 1, 0), (0, 0, 1), (1, 0, 0)), ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)), ((0, 0, -1), (0, 1, 0), (1, 0, 0)))]


def _clip(poly: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Clip a convex polygon (vertices on a chart plane, ``(V, 3)``) to ``{x : n . x >= 0}``."""
    f = poly @ n
    out = []
    V = len(poly)
    for k in range(V):
        p, q = poly[k], poly[(k + 1) % V]
        fp, fq = f[k], f[(k + 1) % V]
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            out.append(p + (fp / (fp - fq)) * (q - p))
    return np.asarray(out) if out else np.zeros((0, 3))


def _cell_solid_angle(i: int, P: np.ndarray, normals: np.ndarray, cap_normals: np.ndarray) -> float:
    total = 0.0
    for a, e1, e2 in _FACES:
        cons = np.concatenate([normals, cap_normals]) if len(cap_normals) else normals
        if np.any(cons @ a + np.abs(cons @ e1) + np.abs(cons @ e2) < 0):
            continue  # the face lies entirely outside one half-space
        poly = np.stack([a - e1 - e2, a + e1 - e2, a + e1 + e2, a - e1 + e2])
        for _ in range(len(cons) + 1):
            if len(poly) < 3:
                break
            viol = poly @ cons.T  # (V, M)
            worst = viol.min(axis=0)
            m = int(np.argmin(worst))
            if worst[m] >= -1e-15:
                break
            poly = _clip(poly, cons[m])
        if len(poly) >= 3:
            total += float(_triangle_solid_angle(poly[0][None], poly[1:-1], poly[2:]).sum())
    return total


def voronoi_solid_angles(directions: torch.Tensor | np.ndarray, cap: tuple[Sequence[float], float] | None = None
                         ) -> torch.Tensor:
    """Exact solid angles ``(N,)`` float64 of the spherical Voronoi cells of ``directions (N, 3)``.

    Args:
        directions: LED directions (normalised here); must be distinct.
        cap: optional ``(axis, half_angle)`` with ``half_angle <= pi/2``, for partial stages: clip every cell to
            the cone ``w . axis >= cos(half_angle)``, represented by the circumscribed 64-sided polygonal cone
            (planes through the origin tangent to the cone; its solid angle exceeds the cap's by < 0.1 %).

    Raises:
        CalibrationError: fewer than 1 direction, non-finite or duplicate directions.

    Examples:
        >>> octahedron = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]])
        >>> [round(v / math.pi, 9) for v in voronoi_solid_angles(octahedron).tolist()]  # 4 pi / 6 each
        [0.666666667, 0.666666667, 0.666666667, 0.666666667, 0.666666667, 0.666666667]
    """
    P = torch.as_tensor(directions, dtype=torch.float64).detach().cpu().numpy()
    if P.ndim != 2 or P.shape[-1] != 3 or len(P) < 1 or not np.isfinite(P).all():
        raise CalibrationError(f"LED directions must be a finite (N, 3) array with N >= 1, got shape {P.shape}")
    nrm = np.linalg.norm(P, axis=1, keepdims=True)
    if (nrm <= 0).any():
        raise CalibrationError("LED directions must be non-zero")
    P = P / nrm
    cap_normals = np.zeros((0, 3))
    if cap is not None:
        axis = np.asarray(cap[0], float)
        axis = axis / np.linalg.norm(axis)
        half = float(cap[1])
        if not (0 < half <= math.pi / 2):
            raise CalibrationError(f"cap half-angle must be in (0, pi/2] radians (a convex cone), got {half}")
        t1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(axis, t1)
        ang = np.linspace(0, 2 * math.pi, 64, endpoint=False)
        # plane through the origin tangent to the cone along the ruling axis cos h + u sin h
        u = np.cos(ang)[:, None] * t1 + np.sin(ang)[:, None] * t2
        cap_normals = axis[None] * math.sin(half) - u * math.cos(half)
    out = np.zeros(len(P))
    if len(P) == 1 and cap is None:
        return torch.full((1,), 4 * math.pi, dtype=torch.float64)
    for i in range(len(P)):
        d = P[i][None] - np.delete(P, i, axis=0)
        if (np.linalg.norm(d, axis=1) < 1e-12).any():
            raise CalibrationError(f"LED {i}: duplicate direction {P[i].tolist()}")
        out[i] = _cell_solid_angle(i, P, d, cap_normals)
    return torch.as_tensor(out, dtype=torch.float64)


# ------------------------------------------------------------------------------------- relative intensities
def relative_intensities(values: torch.Tensor, directions: torch.Tensor, normals: torch.Tensor,
                         min_cosine: float = 0.2) -> tuple[torch.Tensor, torch.Tensor]:
    """Relative LED intensities from photos of a diffuse (Lambertian) white reference.

    Under LED ``i`` a Lambertian reference pixel with normal ``n_p`` records
    ``I_ip = (rho / pi) E_i max(0, n_p . l_i)``, so ``E_i ~ sum_p I_ip / sum_p max(0, n_p . l_i)``.

    Args:
        values: ``(N, P)`` reference pixel values per LED (dark frame subtracted), ``P`` pixels.
        directions: ``(N, 3)`` LED directions.
        normals: ``(P, 3)`` or ``(3,)`` reference normals (a flat target: one normal; a white ball: per pixel).
        min_cosine: LEDs whose mean cosine ``sum_p max(0, n_p . l_i) / P`` is below it are not measurable
            (grazing or behind the reference) and get intensity 1 and ``valid = False``.

    Returns:
        ``(intensity (N,), valid (N,) bool)``, normalised so that the mean over valid LEDs is 1.

    Raises:
        CalibrationError: shapes disagree, non-finite or negative values, or no LED is measurable.

    Examples:
        >>> d = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> values = torch.tensor([[1.0], [2 * 0.8]], dtype=torch.float64)  # LED 1 twice as bright, cosine 0.8
        >>> intensity, valid = relative_intensities(values, d, torch.tensor([0.0, 0.0, 1.0]))
        >>> [round(v, 9) for v in intensity.tolist()], valid.tolist()  # ratio 2, mean 1
        ([0.666666667, 1.333333333], [True, True])
    """
    v = torch.as_tensor(values, dtype=torch.float64)
    d = torch.as_tensor(directions, dtype=torch.float64)
    n = torch.as_tensor(normals, dtype=torch.float64)
    if n.dim() == 1:
        n = n[None]
    if v.dim() == 1:
        v = v[:, None]
    if v.dim() != 2 or d.shape != (v.shape[0], 3) or n.dim() != 2 or n.shape[-1] != 3 or \
            (n.shape[0] not in (1, v.shape[1])):
        raise CalibrationError(f"relative_intensities: values (N, P), directions (N, 3), normals (P, 3) or (3,) "
                               f"expected, got {tuple(v.shape)}, {tuple(d.shape)}, {tuple(n.shape)}")
    if not torch.isfinite(v).all():
        raise CalibrationError("white reference values must be finite")
    d = d / d.norm(dim=-1, keepdim=True)
    n = n / n.norm(dim=-1, keepdim=True)
    cos = (d @ n.T).clamp_min(0.0)  # (N, P')
    mean_cos = cos.mean(dim=1)
    if n.shape[0] == 1:
        geo = cos[:, 0] * v.shape[1]
    else:
        geo = cos.sum(dim=1)
    valid = mean_cos >= min_cosine
    if not valid.any():
        raise CalibrationError(f"no LED lights the white reference at a mean cosine >= {min_cosine}")
    inten = torch.ones(v.shape[0], dtype=torch.float64)
    inten[valid] = v.sum(dim=1)[valid] / geo[valid]
    if (inten[valid] <= 0).any():
        bad = torch.nonzero(valid & (inten <= 0)).flatten().tolist()
        raise CalibrationError(f"LEDs {bad}: the white reference is not lit (non-positive signal)")
    inten[valid] = inten[valid] / inten[valid].mean()
    return inten, valid


# ------------------------------------------------------------------------------------------------ lights.csv
def write_lights_csv(path, directions: torch.Tensor, weights: torch.Tensor) -> None:
    """Write ``lights.csv`` (header ``x,y,z,weight``; directions normalised; 17 significant digits), atomically
    (temporary file in the same folder, then rename).

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / 'lights.csv'
        >>> write_lights_csv(path, torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]), torch.tensor([0.5, 0.5]))
        >>> print(path.read_text())
        x,y,z,weight
        0.0,0.0,1.0,0.5
        0.0,1.0,0.0,0.5
    """
    d = torch.as_tensor(directions, dtype=torch.float64)
    w = torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
    if d.dim() != 2 or d.shape[-1] != 3 or d.shape[0] != w.shape[0] or d.shape[0] == 0:
        raise CalibrationError(f"write_lights_csv: directions (N, 3) and weights (N,) expected, got "
                               f"{tuple(d.shape)} and {tuple(w.shape)}")
    if not (torch.isfinite(d).all() and torch.isfinite(w).all()) or (w < 0).any():
        raise CalibrationError("write_lights_csv: directions and weights must be finite, weights >= 0")
    nrm = d.norm(dim=-1, keepdim=True)
    if (nrm <= 0).any():
        raise CalibrationError("write_lights_csv: directions must be non-zero")
    d = d / nrm
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["x", "y", "z", "weight"])
    for row, wt in zip(d.tolist(), w.tolist()):
        wr.writerow([repr(float(x)) for x in row] + [repr(float(wt))])
    atomic_write(path, buf.getvalue())


def read_lights_csv(path) -> LEDLayout:
    """Read ``lights.csv`` (header ``x,y,z,weight``, any column order, surrounding spaces allowed).

    Directions are normalised (a non-unit row is accepted, a zero one is an error).

    Raises:
        CaptureError: unreadable file, wrong header, non-numeric, non-finite, zero direction, negative weight
            (message names the file, ``lights`` and the row).

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / 'lights.csv'
        >>> _ = path.write_text(' x, y ,z,weight\\n0,0,2,0.5\\n1,0,0,0.25\\n')  # spaces allowed, rows normalised
        >>> lay = read_lights_csv(path)
        >>> lay.directions.tolist(), lay.weights.tolist()
        ([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], [0.5, 0.25])
    """
    p = str(path)
    try:
        with open(p, encoding="utf-8-sig", newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as err:
        raise CaptureError(f"cannot read: {err.strerror or err}", file=p, field="lights") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise CaptureError("empty file, expected header x,y,z,weight", file=p, field="lights")
    header = [c.strip().lower() for c in rows[0]]
    if sorted(header) != ["weight", "x", "y", "z"]:
        raise CaptureError(f"header must be x,y,z,weight, got {','.join(rows[0])}", file=p, field="lights")
    cols = [header.index(k) for k in ("x", "y", "z", "weight")]
    if len(rows) < 2:
        raise CaptureError("no LED rows after the header", file=p, field="lights")
    data = []
    for k, r in enumerate(rows[1:], start=2):
        if len(r) != 4:
            raise CaptureError(f"line {k}: expected 4 values, got {len(r)}", file=p, field="lights")
        try:
            vals = [float(r[c]) for c in cols]
        except ValueError:
            raise CaptureError(f"line {k}: expected numbers, got {','.join(r)}", file=p, field="lights") from None
        if not all(math.isfinite(x) for x in vals):
            raise CaptureError(f"line {k}: values must be finite", file=p, field="lights")
        if vals[3] < 0:
            raise CaptureError(f"line {k}: weight must be >= 0, got {vals[3]}", file=p, field="lights")
        if math.sqrt(sum(x * x for x in vals[:3])) <= 0:
            raise CaptureError(f"line {k}: direction must be non-zero", file=p, field="lights")
        data.append(vals)
    a = torch.tensor(data, dtype=torch.float64)
    d = a[:, :3] / a[:, :3].norm(dim=-1, keepdim=True)
    return LEDLayout(d, a[:, 3].clone())


# ------------------------------------------------------------------------------------- the whole calibration
@dataclass
class LEDStageCalibration:
    """Result of :func:`calibrate_leds` for ``N`` LEDs.

    Attributes:
        directions: ``(N, 3)`` float64 unit directions (parallax removed when a second ball position was given).
        weights: ``(N,)`` float64 ``lights.csv`` weights, ``solid_angles * intensities``.
        solid_angles: ``(N,)`` steradians (spherical Voronoi cells, or ``4 pi / N`` each).
        intensities: ``(N,)`` relative intensities (1 without a white reference).
        calibration: the :class:`~roughtorch.calib.highlights.LEDCalibration` of the (first) ball position.
        report: JSON-ready summary (per-LED rows, missing and grazing LEDs, spacing, weights, notes).

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photos
        >>> ball = centred_ball(96, 40.0)
        >>> dirs = torch.tensor([[0.3, 0.2, 1.0], [-0.4, 0.1, 1.0], [0.1, -0.5, 1.0]], dtype=torch.float64)
        >>> photos = render_led_photos(ball, dirs, led_radius=math.radians(3.0))  # one photo per LED
        >>> stage = calibrate_leds(ball, photos)  # spherical-Voronoi weights, no white reference
        >>> tuple(stage.directions.shape), round(float(stage.solid_angles.sum()) / (4 * math.pi), 9)  # cells tile S^2
        ((3, 3), 1.0)
        >>> bool(torch.equal(stage.weights, stage.solid_angles * stage.intensities)), stage.intensities.tolist()
        (True, [1.0, 1.0, 1.0])
    """

    directions: torch.Tensor
    weights: torch.Tensor
    solid_angles: torch.Tensor
    intensities: torch.Tensor
    calibration: LEDCalibration
    report: dict


def _white_intensities(white_photos: Sequence[torch.Tensor], region: Sequence[int], directions: torch.Tensor,
                       normal: torch.Tensor, dark: torch.Tensor | None, notes: list[str]) -> torch.Tensor:
    """Relative intensities from white-reference photos (one per LED), over the pixel box ``region``."""
    N = directions.shape[0]
    if len(white_photos) != N:
        raise CalibrationError(f"white reference: {len(white_photos)} photos for {N} LEDs")
    u0, v0, u1, v1 = (int(round(x)) for x in region)
    vals = []
    for k, photo in enumerate(white_photos):
        g = to_gray(photo, f"white reference photo {k}")
        if not (0 <= u0 < u1 <= g.shape[1] and 0 <= v0 < v1 <= g.shape[0]):
            raise CalibrationError(f"white region {tuple(region)} is not a box inside the {g.shape[1]}x{g.shape[0]} "
                                   f"image")
        if dark is not None:
            g = g - dark
        vals.append(g[v0:v1, u0:u1].reshape(-1))
    intensity, ok = relative_intensities(torch.stack(vals), directions, normal)
    if not bool(ok.all()):
        notes.append(f"LEDs {torch.nonzero(~ok).flatten().tolist()} do not light the white reference: "
                     f"intensity 1 assumed")
    return intensity


# long: the LED calibration's steps in order, each with its refusal; 41-line docstring
def calibrate_leds(ball: MirrorBall, photos: Sequence[torch.Tensor] | None = None, *,
                   names: Sequence[str] | None = None, all_lit: torch.Tensor | None = None,
                   all_lit_name: str = "all-lit photo", layout: LEDLayout | None = None,
                   saturation: float | None = None, allow_missing: bool = False, dark: torch.Tensor | None = None,
                   second_ball: MirrorBall | None = None, second_photos: Sequence[torch.Tensor] | None = None,
                   second_names: Sequence[str] | None = None, white_photos: Sequence[torch.Tensor] | None = None,
                   white_region: Sequence[int] | None = None, white_normal: Sequence[float] | None = None,
                   weights: str = "voronoi") -> LEDStageCalibration:
    """Calibrate an LED stage: directions from mirror-ball photos, solid angles, intensities, a report.

    The steps of ``roughtorch calib leds`` (paper §5.1): LED directions from one photo per LED
    (:func:`~roughtorch.calib.highlights.led_directions`) or from one photo with all LEDs lit labelled by an
    approximate ``layout`` (:func:`~roughtorch.calib.highlights.label_highlights`); parallax removed with
    photos at a second ball position (:func:`~roughtorch.calib.highlights.triangulate_leds`); solid angles
    (:func:`voronoi_solid_angles`, or ``4 pi / N`` each for ``weights="uniform"``); relative intensities
    from photos of a flat white reference (:func:`relative_intensities`).

    Args:
        ball: the ball in the photos (:func:`~roughtorch.calib.mirror_ball.find_ball`).
        photos: one linear photo per LED, in LED order (not with ``all_lit``).
        names: photo names for messages.
        all_lit: one photo with every LED lit (needs ``layout``), instead of ``photos``.
        layout: approximate layout: labels for ``all_lit``, fallback rows for missing LEDs, residuals.
        saturation, allow_missing, dark: as :func:`~roughtorch.calib.highlights.led_directions` (``dark`` is
            subtracted from every photo, white references included).
        second_ball, second_photos, second_names: the ball and its photos (same LED order) at a second position.
        white_photos: one photo of a flat white reference per LED; ``white_region`` its pixel box
            ``(u0, v0, u1, v1)``; ``white_normal`` its normal (default: the camera axis).
        weights: ``"voronoi"`` or ``"uniform"`` solid angles.

    Raises:
        CalibrationError: inconsistent inputs (counts, sizes, a missing layout), missing highlights, or an
            unlit white reference, in one line.
        ChoiceError: unknown ``weights``.

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photos
        >>> ball = centred_ball(96, 40.0)
        >>> dirs = torch.tensor([[0.3, 0.2, 1.0], [-0.4, 0.1, 1.0], [0.1, -0.5, 1.0]], dtype=torch.float64)
        >>> photos = render_led_photos(ball, dirs, led_radius=math.radians(3.0))  # one photo per LED
        >>> stage = calibrate_leds(ball, photos, weights="uniform")
        >>> cos = (stage.directions * dirs / dirs.norm(dim=-1, keepdim=True)).sum(-1)
        >>> bool((cos > math.cos(math.radians(0.5))).all())  # within 0.5 deg (measured 0.2 deg)
        True
        >>> stage.report["count"], stage.report["missing"], stage.report["weights"]["model"]
        (3, [], 'uniform')
    """
    validate_choice(weights, ("voronoi", "uniform"), "weights")
    dk = to_gray(dark, "dark frame") if dark is not None else None
    nominal = layout.directions if layout is not None else None
    if all_lit is not None:
        if nominal is None:
            raise CalibrationError("--all-lit needs --layout (the approximate layout labels the highlights)")
        photo = to_gray(all_lit, all_lit_name)
        cal = label_highlights(photo - dk if dk is not None else photo, ball, nominal, saturation=saturation,
                               name=all_lit_name)
    else:
        if not photos:
            raise CalibrationError("no LED photos given (or use --all-lit with --layout)")
        if nominal is not None and nominal.shape[0] != len(photos):
            raise CalibrationError(f"--layout has {nominal.shape[0]} LEDs but {len(photos)} photos were given")
        cal = led_directions(photos, ball, names=names, saturation=saturation, allow_missing=allow_missing,
                             fallback=nominal, dark=dk)
        if allow_missing and nominal is None and not bool(cal.found.all()):
            raise CalibrationError("missing LEDs need --layout to write their rows (lights.csv keeps LED order)")
    directions = cal.directions
    notes: list[str] = []
    if second_photos:
        if len(second_photos) != len(cal.highlights):
            raise CalibrationError(f"second ball position: {len(second_photos)} photos for {len(cal.highlights)} LEDs")
        if second_ball is None:
            raise CalibrationError("second ball position: photos given without the ball")
        cal2 = led_directions(second_photos, second_ball, names=second_names, saturation=saturation, dark=dk)
        directions, _, miss = triangulate_leds(cal, cal2)
        notes.append(f"parallax removed from two ball positions (median ray miss {float(miss.median()):.4g})")
    N = directions.shape[0]
    if weights == "voronoi":
        solid = voronoi_solid_angles(directions)
    else:
        solid = torch.full((N,), 4 * math.pi / N, dtype=torch.float64)
    intensity = torch.ones(N, dtype=torch.float64)
    if white_photos:
        if white_region is None:
            raise CalibrationError("--white needs --white-region U0,V0,U1,V1")
        normal = torch.as_tensor(white_normal, dtype=torch.float64) if white_normal is not None \
            else camera_axis(ball.camera)
        intensity = _white_intensities(white_photos, white_region, directions, normal, dk, notes)
    report = cal.report(nominal=nominal)
    report["notes"] += notes
    report["weights"] = {"model": weights, "solid_angle_sum_sr": float(solid.sum()),
                         "intensity_min": float(intensity.min()), "intensity_max": float(intensity.max())}
    return LEDStageCalibration(directions, solid * intensity, solid, intensity, cal, report)

