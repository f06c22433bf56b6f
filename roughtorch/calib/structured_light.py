"""LCD panel / reflective dome calibration by structured light on a mirror ball (paper §5.1), and the images
an emitter must display to emit a pattern of the capture spec.

**Sequence** (:func:`structured_light_sequence`): for each emitter axis (``u`` = column, ``v`` = row; pixel
centres at integer coordinates) a Gray code of the half-period index ``floor(2 x / p)`` (each bit with its
inverse, decided by comparison, so the threshold is per pixel) and ``N`` phase-shifted sinusoids
``0.5 + 0.5 cos(2 pi x / p - 2 pi n / N)``; plus an all-white and an all-black frame.  Images are *linear
radiance* in [0, 1]; convert them with :func:`display_values` for the emitter's response curve.

**Decoding** (:func:`decode`): valid ball pixels have ``white - black`` above ``min_contrast`` of the ball's
best and a phase modulation of at least ``min_modulation`` of ``(white - black) / 2``.  The phase
``theta = atan2(sum I_n sin d_n, sum I_n cos d_n)`` (``d_n = 2 pi n / N``) gives ``f = x / p mod 1``; the Gray
value ``g`` gives ``x / p`` within ``1/4`` (``(g + 1/2) / 2``, off by at most one half-period next to a stripe
edge), so the period index is ``k = round((g + 1/2) / 2 - f)`` and ``x = p (k + f)``.

**Direction map** (:func:`direction_map`): every valid ball pixel gives a surface point ``s``, a reflected
direction ``r`` (from the ball geometry, :mod:`.mirror_ball`) and emitter coordinates ``q``.  The 2x2 cells of
the ball image are split into triangles and rasterised into the emitter grid (barycentric interpolation),
which gives the validity mask and, per emitter pixel, ``s`` and ``r``.  The direction of an emitter pixel is
the direction from the stage origin (the object) toward the emitting point ``P``:

* ``geometry="plane"`` (LCD panel): ``P(q) = M [q_u, q_v, 1]^T`` with ``M`` (3x3) fitted by linear least
  squares to ``(M q_k - s_k) x r_k = 0`` over all samples (exact for a flat panel, parallax included);
* ``geometry="sphere"`` (dome of radius ``distance`` about the origin): ``P = s + lambda r`` on the sphere;
* ``geometry="infinite"``: ``P`` at infinity, the direction is ``r`` (error up to ``R_ball / distance``).

**Calibration file** (:func:`save_direction_map`, ``.npz``): ``format`` = ``"roughtorch.emitter_directions/1"``,
``directions`` float32 ``(He, We, 3)`` (unit, stage frame, zero where invalid), ``valid`` uint8 ``(He, We)``,
``geometry`` (str), ``model`` float64 (the plane's ``M`` or ``[distance]`` or empty), ``axis`` float64 (3,)
(the camera's view axis), ``coverage_sr`` and ``coverage_deg`` (solid angle and cone half-angle about the
axis that the emitter covers completely) and ``meta`` (JSON string: camera, ball, decoding statistics).

**Emitter images** (:func:`emitter_image`): for a pattern ``E(w)`` and a direction map, display values ``d`` in
[0, 1] such that the emitted radiance, with the response ``L(d) = black + (1 - black) d^gamma`` (normalised to
``L(1) = 1``), is ``L(d) - L(0) = gain * E(w)`` (the capture's dark frame, taken showing 0, removes ``L(0)``);
with ``dark_subtracted=False`` it is ``L(d) = gain * (E(w) + offset)``, so record the pattern with ``c``
increased by ``offset``.  Pixels without a direction display 0.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * J. Salvi, J. Pagès, J. Batlle. "Pattern Codification Strategies in Structured Light Systems". Pattern
      Recognition 37(4), 2004 (Gray code and phase shifting).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .._checks import validate_choice
from ..errors import CalibrationError
from ..patterns import Pattern, parse_pattern
from .angles import angle_between
from .camera import camera_axis, pixel_grid
from .mirror_ball import MirrorBall, to_gray

__all__ = [
    "StructuredLightSequence",
    "structured_light_sequence",
    "display_values",
    "radiance_from_display",
    "decode",
    "DirectionMap",
    "direction_map",
    "save_direction_map",
    "load_direction_map",
    "emitter_image",
    "EMITTER_GEOMETRIES",
]

FORMAT = "roughtorch.emitter_directions/1"
EMITTER_GEOMETRIES = ("plane", "sphere", "infinite")  # LCD panel, dome of known radius, emitter at infinity


# ------------------------------------------------------------------------------------------------ sequence
@dataclass
class StructuredLightSequence:
    """Emitter images ``(K, He, We)`` float64 linear radiance, their ``names`` and the parameters.

    Examples:
        >>> seq = structured_light_sequence(16, 8, period=8.0, steps=4)
        >>> StructuredLightSequence.from_dict(seq.to_dict()).names == seq.names  # JSON round trip (seq.json)
        True
        >>> tuple(seq.image(seq.names[0]).shape)  # (H, W) emitter radiance in [0, 1]
        (8, 16)
    """

    width: int
    height: int
    period: float
    steps: int
    bits: dict[str, int]
    names: list[str]

    def images(self) -> torch.Tensor:
        """All ``K`` emitter images, ``(K, He, We)`` float64 in [0, 1] (linear radiance)."""
        return torch.stack([self.image(n) for n in self.names])

    def image(self, name: str) -> torch.Tensor:
        He, We = self.height, self.width
        if name == "white":
            return torch.ones(He, We, dtype=torch.float64)
        if name == "black":
            return torch.zeros(He, We, dtype=torch.float64)
        axis, kind, idx = name.split(":")
        n = We if axis == "u" else He
        x = torch.arange(n, dtype=torch.float64)
        if kind in ("gray", "grayinv"):
            code = torch.floor(2 * x / self.period).long()
            gray = code ^ (code >> 1)
            bit = ((gray >> (self.bits[axis] - 1 - int(idx))) & 1).to(torch.float64)
            line = bit if kind == "gray" else 1 - bit
        else:
            line = 0.5 + 0.5 * torch.cos(2 * math.pi * x / self.period - 2 * math.pi * int(idx) / self.steps)
        return line[None, :].expand(He, We).clone() if axis == "u" else line[:, None].expand(He, We).clone()

    def to_dict(self) -> dict:
        return {"format": "roughtorch.structured_light/1", "width": self.width, "height": self.height,
                "period": self.period, "steps": self.steps, "bits": dict(self.bits), "names": list(self.names)}

    @classmethod
    def from_dict(cls, d: dict) -> "StructuredLightSequence":
        try:
            if d.get("format") != "roughtorch.structured_light/1":
                raise CalibrationError(f"structured-light sequence: format must be roughtorch.structured_light/1, "
                                       f"got {d.get('format')!r}")
            seq = structured_light_sequence(int(d["width"]), int(d["height"]), float(d["period"]), int(d["steps"]))
        except (KeyError, TypeError, ValueError) as err:
            raise CalibrationError(f"structured-light sequence: missing or bad field ({err})") from None
        if list(d.get("names", seq.names)) != seq.names:
            raise CalibrationError("structured-light sequence: the image names do not match the parameters")
        return seq


def structured_light_sequence(width: int, height: int, period: float = 32.0, steps: int = 4
                              ) -> StructuredLightSequence:
    """The Gray code + phase shift sequence for an emitter of ``width x height`` pixels (module notes).

    Args:
        period: sinusoid period in emitter pixels; choose it at least ~4x the footprint of a camera pixel on
            the emitter (the ball magnifies strongly), and even.
        steps: phase steps (>= 3).

    Examples:
        >>> seq = structured_light_sequence(64, 32, period=16.0, steps=4)
        >>> seq.names[:3], len(seq.names)
        (['white', 'black', 'u:gray:0'], 20)
    """
    for v, nm in ((width, "width"), (height, "height"), (steps, "steps")):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise CalibrationError(f"structured light: {nm} must be a positive integer, got {v!r}")
    if steps < 3:
        raise CalibrationError(f"structured light: at least 3 phase steps are needed, got {steps}")
    if not (period >= 4):
        raise CalibrationError(f"structured light: period must be >= 4 emitter pixels, got {period}")
    bits = {}
    names = ["white", "black"]
    for axis, n in (("u", width), ("v", height)):
        ncodes = int(math.floor(2 * (n - 1) / period)) + 1
        b = max(1, int(math.ceil(math.log2(max(ncodes, 2)))))
        bits[axis] = b
        for k in range(b):
            names += [f"{axis}:gray:{k}", f"{axis}:grayinv:{k}"]
        names += [f"{axis}:phase:{k}" for k in range(steps)]
    return StructuredLightSequence(width, height, float(period), steps, bits, names)


# ------------------------------------------------------------------------------------------ emitter response
def _check_response(gamma: float, black: float) -> None:
    if not (gamma > 0 and math.isfinite(gamma)):
        raise CalibrationError(f"emitter gamma must be positive, got {gamma}")
    if not (0 <= black < 1):
        raise CalibrationError(f"emitter black level must be in [0, 1), got {black}")


def radiance_from_display(d: torch.Tensor, gamma: float = 2.2, black: float = 0.0) -> torch.Tensor:
    """Emitted radiance ``L(d) = black + (1 - black) d^gamma`` of display values ``d`` in [0, 1].

    Examples:
        >>> radiance_from_display(torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64), gamma=2.0, black=0.1).tolist()
        [0.1, 0.325, 1.0]
    """
    _check_response(gamma, black)
    return black + (1 - black) * d.clamp(0, 1) ** gamma


def display_values(radiance: torch.Tensor, gamma: float = 2.2, black: float = 0.0) -> torch.Tensor:
    """Display values ``d`` for which ``L(d) - L(0) = (1 - black) * radiance`` (``radiance`` in [0, 1]; the
    dark frame removes ``L(0)``): ``d = radiance^(1 / gamma)``.  For structured light only the shape matters.

    Examples:
        >>> d = display_values(torch.tensor([0.0, 0.25, 1.0], dtype=torch.float64), gamma=2.0)
        >>> d.tolist(), radiance_from_display(d, gamma=2.0).tolist()  # round trip
        ([0.0, 0.5, 1.0], [0.0, 0.25, 1.0])
    """
    _check_response(gamma, black)
    return radiance.clamp(0, 1) ** (1.0 / gamma)


def emitter_image(pattern, dmap: "DirectionMap", gamma: float = 2.2, black: float = 0.0,
                  dark_subtracted: bool = True) -> tuple[torch.Tensor, float, float]:
    """Display image ``(He, We)`` for a spec pattern on a calibrated emitter (module notes).

    Returns:
        ``(display, gain, offset)``: emitted radiance ``L(d) - L(0) = gain * E(w)`` (``offset = 0``), or with
        ``dark_subtracted=False`` ``L(d) = gain * (E(w) + offset)``.

    Raises:
        CalibrationError: the pattern is negative or zero over the emitter, or no pixel is valid.

    Examples:
        >>> d = torch.tensor([[[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]], dtype=torch.float64)  # a 2x1 emitter
        >>> dmap = DirectionMap(d, torch.tensor([[True, True]]), "infinite", torch.zeros(0), d[0, 0])
        >>> display, gain, offset = emitter_image("z", dmap, gamma=2.0)  # E(w) = (1 + w_z) / 2: 1 and 0.9
        >>> [round(v, 6) for v in display[0].tolist()], gain, offset  # sqrt(E / max E) for gamma 2
        ([1.0, 0.948683], 1.0, 0.0)
    """
    _check_response(gamma, black)
    p: Pattern = parse_pattern(pattern)
    valid = dmap.valid
    if not valid.any():
        raise CalibrationError("the direction map has no valid emitter pixel")
    E = p(dmap.directions)
    Ev = E[valid]
    eps = 64 * torch.finfo(torch.float64).eps
    if float(Ev.min()) < -eps:
        raise CalibrationError(f"pattern {p.name!r} is negative on the emitter (min {float(Ev.min()):.4g}); add an "
                               f"offset (c) to it")
    emax, emin = float(Ev.max()), max(float(Ev.min()), 0.0)
    if emax <= 0:
        raise CalibrationError(f"pattern {p.name!r} is zero over the emitter")
    if dark_subtracted:
        gain, offset = (1 - black) / emax, 0.0
        d = (E.clamp_min(0) / emax) ** (1 / gamma)
    else:
        offset = max(0.0, (black * emax - emin) / (1 - black))
        gain = 1.0 / (emax + offset)
        target = gain * (E.clamp_min(0) + offset)
        d = ((target - black).clamp_min(0) / (1 - black)) ** (1 / gamma)
    d = torch.where(valid, d.clamp(0, 1), torch.zeros_like(d))
    return d, float(gain), float(offset)


# -------------------------------------------------------------------------------------------------- decoding
# long: Gray-code + phase-shift decode of both axes on one frame dict and mask; docstring with an Example
def decode(photos, sequence: StructuredLightSequence, ball: MirrorBall, *, min_contrast: float = 0.1,
           min_modulation: float = 0.5, dark: torch.Tensor | None = None, names=None
           ) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Decode photos of the ball taken while the emitter shows ``sequence`` (in ``sequence.names`` order).

    Returns:
        ``(coords (H, W, 2) float64 emitter (u, v), valid (H, W) bool, stats dict)``; invalid pixels hold 0.

    Raises:
        CalibrationError: wrong number or sizes of photos, or no decodable ball pixel.

    Examples:
        >>> from roughtorch.calib.synthetic import ball_panel_hits, panel_hits, render_emitter_reflection
        >>> ball, hit, q, ok = ball_panel_hits()  # q: exact emitter coordinates of the ball pixels (what decode measures)
        >>> seq = structured_light_sequence(32, 20, period=8.0)
        >>> photos = [render_emitter_reflection(ball.camera, ball.center, ball.radius, img, panel_hits, supersample=1)
        ...           for img in seq.images()]
        >>> coords, valid, stats = decode(photos, seq, ball)
        >>> stats["valid_pixels"] > 100, bool((coords - q).norm(dim=-1)[valid].max() < 0.05)  # emitter pixels
        (True, True)
    """
    K = len(sequence.names)
    if len(photos) != K:
        raise CalibrationError(f"structured light: {len(photos)} photos for a sequence of {K} images")
    names = list(names) if names is not None else list(sequence.names)
    cam = ball.camera
    gs = []
    for nm, p in zip(names, photos):
        g = to_gray(p, nm)
        if g.shape != (cam.height, cam.width):
            raise CalibrationError(f"{nm}: photo is {g.shape[1]}x{g.shape[0]} but the camera is "
                                   f"{cam.width}x{cam.height}")
        gs.append(g)
    I = dict(zip(sequence.names, gs))
    if dark is not None:
        dk = to_gray(dark, "dark frame")
        I = {k: v - dk for k, v in I.items()}
    ballm = ball.mask(1.5)
    white, black = I["white"], I["black"]
    contrast = white - black
    cmax = float(contrast[ballm].max()) if ballm.any() else 0.0
    if cmax <= 0:
        raise CalibrationError("structured light: the ball shows no contrast between the white and black frames")
    valid = ballm & (contrast > min_contrast * cmax)
    coords = []
    modulation = torch.ones_like(white)
    for axis in ("u", "v"):
        b = sequence.bits[axis]
        code = torch.zeros_like(white, dtype=torch.long)
        bit = torch.zeros_like(white, dtype=torch.long)
        for k in range(b):
            gk = (I[f"{axis}:gray:{k}"] > I[f"{axis}:grayinv:{k}"]).long()
            bit = bit ^ gk  # Gray -> binary, MSB first
            code = (code << 1) | bit
        N = sequence.steps
        S = sum(I[f"{axis}:phase:{n}"] * math.sin(2 * math.pi * n / N) for n in range(N))
        C = sum(I[f"{axis}:phase:{n}"] * math.cos(2 * math.pi * n / N) for n in range(N))
        theta = torch.atan2(S, C)
        f = torch.remainder(theta / (2 * math.pi), 1.0)
        k = torch.round((code.to(torch.float64) + 0.5) / 2 - f)
        coords.append(sequence.period * (k + f))
        mod = (2.0 / N) * torch.sqrt(S * S + C * C) / (0.5 * contrast).clamp_min(1e-300)
        modulation = torch.minimum(modulation, mod)
    q = torch.stack(coords, -1)
    valid = valid & (modulation > min_modulation)
    # pixels on the border of the decoded region straddle the emitter's edge (partly black): drop them
    v = valid.clone()
    v[1:] &= valid[:-1]
    v[:-1] &= valid[1:]
    v[:, 1:] &= valid[:, :-1]
    v[:, :-1] &= valid[:, 1:]
    valid = v
    valid = valid & (q[..., 0] > -0.5) & (q[..., 0] < sequence.width - 0.5) & (q[..., 1] > -0.5) & \
        (q[..., 1] < sequence.height - 0.5)
    if int(valid.sum()) < 3:
        raise CalibrationError("structured light: no ball pixel could be decoded (is the emitter visible in the ball, "
                               "and the photos in sequence order?)")
    q = torch.where(valid[..., None], q, torch.zeros_like(q))
    stats = {"valid_pixels": int(valid.sum()), "ball_pixels": int(ballm.sum()),
             "median_modulation": float(modulation[valid].median())}
    return q, valid, stats


# --------------------------------------------------------------------------------------------- direction map
@dataclass
class DirectionMap:
    """Per-emitter-pixel directions: ``directions (He, We, 3)`` float64 (unit, from the stage origin toward the
    emitting point; zero where invalid), ``valid (He, We)`` bool, ``geometry``, ``model`` (plane M (3, 3),
    ``[distance]`` or empty), ``axis`` (3,), coverage (``coverage_sr``, ``coverage_deg``) and ``meta``.

    Examples:
        >>> d = torch.zeros(2, 3, 3, dtype=torch.float64)
        >>> d[..., 2] = 1.0  # every pixel straight up the axis
        >>> dmap = DirectionMap(d, torch.ones(2, 3, dtype=torch.bool), "infinite", torch.zeros(0), d[0, 0])
        >>> tuple(dmap.directions.shape), int(dmap.valid.sum()), dmap.geometry
        ((2, 3, 3), 6, 'infinite')
    """

    directions: torch.Tensor
    valid: torch.Tensor
    geometry: str
    model: torch.Tensor
    axis: torch.Tensor
    coverage_sr: float = 0.0
    coverage_deg: float = 0.0
    meta: dict = field(default_factory=dict)


def _rasterize(q: torch.Tensor, vals: torch.Tensor, valid: torch.Tensor, He: int, We: int, max_extent: float
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rasterise the triangles of the valid 2x2 cells of the ball image into the emitter grid.

    q (H, W, 2) emitter coordinates, vals (H, W, C); returns (He, We, C) barycentric interpolation and a mask.
    Triangles wider than ``max_extent`` emitter pixels (decoding errors, wrap-around) are skipped.
    """
    C = vals.shape[-1]
    out = torch.zeros(He * We, C, dtype=torch.float64)
    hit = torch.zeros(He * We, dtype=torch.bool)
    corners = [((0, 0), (0, 1), (1, 1)), ((0, 0), (1, 1), (1, 0))]
    H, W = valid.shape
    for tri in corners:
        sl = [(slice(a, H - 1 + a), slice(b, W - 1 + b)) for a, b in tri]
        ok = valid[sl[0]] & valid[sl[1]] & valid[sl[2]]
        P = [q[s][ok] for s in sl]
        V = [vals[s][ok] for s in sl]
        if P[0].shape[0] == 0:
            continue
        lo = torch.minimum(torch.minimum(P[0], P[1]), P[2])
        hi = torch.maximum(torch.maximum(P[0], P[1]), P[2])
        ext = hi - lo
        keep = (ext < max_extent).all(-1)
        P = [p[keep] for p in P]
        V = [v[keep] for v in V]
        lo, hi = torch.ceil(lo[keep]).long(), torch.floor(hi[keep]).long()
        if lo.shape[0] == 0:
            continue
        a, b, c = P
        den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        good = den.abs() > 1e-12
        den = torch.where(good, den, torch.ones_like(den))
        nx = int((hi[:, 0] - lo[:, 0]).max()) + 1
        ny = int((hi[:, 1] - lo[:, 1]).max()) + 1
        for dy in range(ny):
            for dx in range(nx):
                x = lo[:, 0] + dx
                y = lo[:, 1] + dy
                inb = good & (x <= hi[:, 0]) & (y <= hi[:, 1]) & (x >= 0) & (y >= 0) & (x < We) & (y < He)
                xf, yf = x.to(torch.float64), y.to(torch.float64)
                l1 = ((b[:, 1] - c[:, 1]) * (xf - c[:, 0]) + (c[:, 0] - b[:, 0]) * (yf - c[:, 1])) / den
                l2 = ((c[:, 1] - a[:, 1]) * (xf - c[:, 0]) + (a[:, 0] - c[:, 0]) * (yf - c[:, 1])) / den
                l3 = 1 - l1 - l2
                tol = -1e-9
                inside = inb & (l1 >= tol) & (l2 >= tol) & (l3 >= tol)
                if not inside.any():
                    continue
                idx = (y * We + x)[inside]
                val = l1[inside, None] * V[0][inside] + l2[inside, None] * V[1][inside] + l3[inside, None] * V[2][inside]
                out[idx] = val
                hit[idx] = True
    return out.reshape(He, We, C), hit.reshape(He, We)


def _fit_plane(q: torch.Tensor, s: torch.Tensor, r: torch.Tensor, iters: int = 8) -> torch.Tensor:
    """Fit ``M`` (3x3) with ``(M [q, 1] - s) x r = 0`` (3 equations per sample, rank 2).

    The algebraic residual ``|(P - s) x r|`` is the angle error times ``|P - s|``, which would pull the plane
    toward the ball; iteratively reweighted least squares with weights ``1 / |P - s|`` (and Huber weights on
    the angle, scale 0.1 degree, then rejection beyond 4 robust sigmas, against decoding outliers) minimises
    the angular residual instead.
    """
    qt = torch.cat([q, torch.ones_like(q[:, :1])], -1)  # (K, 3)
    Kn = q.shape[0]
    rx = torch.zeros(Kn, 3, 3, dtype=torch.float64)  # [r]_x, so that a x r = -[r]_x a
    rx[:, 0, 1], rx[:, 0, 2] = -r[:, 2], r[:, 1]
    rx[:, 1, 0], rx[:, 1, 2] = r[:, 2], -r[:, 0]
    rx[:, 2, 0], rx[:, 2, 1] = -r[:, 1], r[:, 0]
    # (M qt) x r with (M qt)_a = sum_j M_aj qt_j: derivative w.r.t. vec(M) (row-major a, j)
    J = torch.einsum("kia,kj->kiaj", -rx, qt).reshape(Kn, 3, 9)
    rhs = torch.linalg.cross(s, r, dim=-1)  # (M qt) x r = s x r
    scale = J.reshape(-1, 9).abs().amax(0).clamp_min(1e-300)  # q is in pixels: equilibrate the columns
    w = torch.ones(Kn, dtype=torch.float64)
    huber = math.radians(0.1)
    M = None
    for it in range(iters):
        sw = torch.sqrt(w)[:, None, None]
        A = (J * sw).reshape(-1, 9) / scale
        b = (rhs * sw[..., 0]).reshape(-1)
        M = (torch.linalg.lstsq(A, b[:, None]).solution[:, 0] / scale).reshape(3, 3)
        P = qt @ M.T
        dist = (P - s).norm(dim=-1).clamp_min(1e-12)
        ang = torch.linalg.cross(P - s, r, dim=-1).norm(dim=-1) / dist
        w = torch.where(ang < huber, torch.ones_like(ang), huber / ang.clamp_min(1e-300)) / dist**2
        if it >= 2:  # hard rejection of outliers beyond 4 robust sigmas (and beyond the Huber scale)
            sig = 1.4826 * float(ang.median())
            w = torch.where(ang > max(4 * sig, huber), torch.zeros_like(w), w)
    return M


# long: one sequence of checks and the direction solve; 32-line docstring
def direction_map(ball: MirrorBall, coords: torch.Tensor, valid: torch.Tensor, emitter_size: tuple[int, int], *,
                  geometry: str = "plane", distance: float | None = None, origin=(0.0, 0.0, 0.0),
                  max_cell_extent: float = 64.0, stats: dict | None = None) -> DirectionMap:
    """Directions of every emitter pixel from decoded ball pixels (module notes).

    Args:
        ball: the mirror ball (its camera, centre and radius in stage units).
        coords, valid: from :func:`decode`.
        emitter_size: ``(width, height)`` of the emitter in pixels.
        geometry: ``"plane"``, ``"sphere"`` (needs ``distance``) or ``"infinite"``.
        origin: the object position (stage frame) the directions are taken from.
        max_cell_extent: ball-image cells spanning more emitter pixels than this are not interpolated.

    Raises:
        CalibrationError: unknown geometry, too few samples, or an ill-posed plane fit.

    Examples:
        >>> from roughtorch.calib.synthetic import ball_panel_hits
        >>> ball, hit, q, ok = ball_panel_hits()  # a 32x20 panel in the plane z = 2 seen in a centred ball
        >>> dmap = direction_map(ball, q, hit & ok, (32, 20))  # emitter size (width, height)
        >>> [round(v, 6) + 0.0 for v in dmap.model[0].tolist()]  # first row of the fitted panel M: exact
        [0.2, 0.0, -3.1]
        >>> jj, ii = torch.meshgrid(torch.arange(32.0), torch.arange(20.0), indexing="xy")
        >>> P = torch.stack([(jj - 15.5) * 0.2, (9.5 - ii) * 0.2, torch.full_like(jj, 2.0)], -1).double()
        >>> cos = (P / P.norm(dim=-1, keepdim=True) * dmap.directions).sum(-1)[dmap.valid]
        >>> bool(cos.min() > math.cos(math.radians(1e-4)))  # every valid pixel's direction, parallax included
        True
    """
    We, He = int(emitter_size[0]), int(emitter_size[1])
    validate_choice(geometry, EMITTER_GEOMETRIES, "emitter geometry")
    if geometry == "sphere" and not (distance is not None and distance > 0):
        raise CalibrationError("emitter geometry 'sphere' needs its radius (distance > 0)")
    o = torch.as_tensor(origin, dtype=torch.float64)
    cam = ball.camera
    uv = pixel_grid(cam.height, cam.width, dtype=torch.float64)
    hit, x, _, r = ball.intersect(uv)
    valid = valid & hit
    if int(valid.sum()) < 10:
        raise CalibrationError(f"only {int(valid.sum())} decoded ball pixels: too few for a direction map")
    vals = torch.cat([x, r], -1)
    grid, mask = _rasterize(coords, vals, valid, He, We, max_cell_extent)
    s_e, r_e = grid[..., :3], grid[..., 3:]
    r_e = r_e / r_e.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    model = torch.zeros(0, dtype=torch.float64)
    meta = dict(stats or {})
    if geometry == "plane":
        qk, sk, rk = coords[valid], x[valid], r[valid]
        M = _fit_plane(qk, sk, rk)
        if not torch.isfinite(M).all():
            raise CalibrationError("emitter plane fit failed (non-finite); check the decoded coordinates")
        Pk = torch.cat([qk, torch.ones_like(qk[:, :1])], -1) @ M.T
        dk = Pk - sk
        dk = dk / dk.norm(dim=-1, keepdim=True)
        res = torch.rad2deg(angle_between(dk, rk))
        meta["plane_residual_deg"] = {"median": float(res.median()), "max": float(res.max())}
        jj, ii = torch.meshgrid(torch.arange(We, dtype=torch.float64), torch.arange(He, dtype=torch.float64),
                                indexing="xy")
        P = torch.stack([jj, ii, torch.ones_like(jj)], -1) @ M.T
        dirs = P - o
        model = M
    elif geometry == "sphere":
        p = s_e - o
        bb = (p * r_e).sum(-1)
        lam = -bb + torch.sqrt((bb * bb - (p * p).sum(-1) + distance**2).clamp_min(0))
        dirs = p + lam[..., None] * r_e
        model = torch.tensor([float(distance)], dtype=torch.float64)
    else:
        dirs = r_e
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    dirs = torch.where(mask[..., None], dirs, torch.zeros_like(dirs))
    axis = camera_axis(cam)
    sr, deg = _coverage(dirs, mask, axis)
    meta.update({"valid_emitter_pixels": int(mask.sum()), "ball": ball.to_dict(), "camera": cam.to_dict()})
    return DirectionMap(dirs, mask, geometry, model, axis, sr, deg, meta)


def _coverage(dirs: torch.Tensor, mask: torch.Tensor, axis: torch.Tensor) -> tuple[float, float]:
    """Solid angle of the valid emitter pixels (finite differences of the map) and the half-angle of the largest
    cone about ``axis`` inside the covered region (limited by the nearest boundary pixel; 0 if the axis itself
    is not covered)."""
    He, We = mask.shape
    if not mask.any():
        return 0.0, 0.0
    du = torch.zeros_like(dirs)
    dv = torch.zeros_like(dirs)
    du[:, 1:-1] = 0.5 * (dirs[:, 2:] - dirs[:, :-2])
    dv[1:-1] = 0.5 * (dirs[2:] - dirs[:-2])
    inner = mask.clone()
    inner[:, 1:-1] &= mask[:, 2:] & mask[:, :-2]
    inner[1:-1] &= mask[2:] & mask[:-2]
    inner[0], inner[-1], inner[:, 0], inner[:, -1] = False, False, False, False
    area = torch.linalg.cross(du, dv, dim=-1).norm(dim=-1)
    # boundary pixels count with the mean area of the interior ones
    mean_area = float(area[inner].mean()) if inner.any() else 0.0
    sr = float(area[inner].sum()) + mean_area * int((mask & ~inner).sum())
    boundary = mask & ~inner
    cosang = (dirs[boundary] @ axis).clamp(-1, 1)
    if cosang.numel() == 0:
        return sr, 0.0
    # is the axis inside the covered region?  (nearest valid direction within one pixel's angle)
    best = float((dirs[mask] @ axis).max())
    pix = math.sqrt(mean_area) if mean_area > 0 else 0.0
    if math.acos(min(1.0, best)) > 2 * pix:
        return sr, 0.0
    return sr, math.degrees(float(torch.acos(cosang.max())))


def save_direction_map(path, dmap: DirectionMap) -> None:
    """Write the calibration file (``.npz``, keys in the module docstring), atomically.

    Examples:
        >>> import tempfile
        >>> d = torch.zeros(1, 2, 3, dtype=torch.float64)
        >>> d[..., 2] = 1.0
        >>> path = Path(tempfile.mkdtemp()) / "emitter.npz"
        >>> save_direction_map(path, DirectionMap(d, torch.ones(1, 2, dtype=torch.bool), "infinite", torch.zeros(0),
        ...                                       d[0, 0]))
        >>> sorted(np.load(path).files)[:4], str(np.load(path)["format"])
        (['axis', 'coverage_deg', 'coverage_sr', 'directions'], 'roughtorch.emitter_directions/1')
    """
    from ..io.atomic import atomic_file

    p = Path(path)
    if p.suffix != ".npz":
        raise CalibrationError(f"{p}: the direction map is written as .npz")
    with atomic_file(p, suffix=".npz") as tmp:
        np.savez_compressed(tmp, format=np.array(FORMAT), directions=dmap.directions.numpy().astype(np.float32),
                            valid=dmap.valid.numpy().astype(np.uint8), geometry=np.array(dmap.geometry),
                            model=dmap.model.numpy(), axis=dmap.axis.numpy(),
                            coverage_sr=np.array(dmap.coverage_sr), coverage_deg=np.array(dmap.coverage_deg),
                            meta=np.array(json.dumps(dmap.meta)))


def load_direction_map(path) -> DirectionMap:
    """Read a calibration file written by :func:`save_direction_map`.

    Raises:
        CalibrationError: unreadable, wrong format, or inconsistent arrays.

    Examples:
        >>> import tempfile
        >>> d = torch.zeros(2, 3, 3, dtype=torch.float64)
        >>> d[..., 2] = 1.0
        >>> dmap = DirectionMap(d, torch.ones(2, 3, dtype=torch.bool), "infinite", torch.zeros(0), d[0, 0],
        ...                     meta={"note": "example"})
        >>> path = Path(tempfile.mkdtemp()) / "emitter.npz"
        >>> save_direction_map(path, dmap)
        >>> back = load_direction_map(path)
        >>> bool(torch.equal(back.directions, d)), back.geometry, back.meta
        (True, 'infinite', {'note': 'example'})
    """
    p = str(path)
    try:
        z = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise CalibrationError(f"{p}: cannot read direction map: {err}") from None
    with z:
        keys = set(z.files)
        need = {"format", "directions", "valid", "geometry", "model", "axis", "coverage_sr", "coverage_deg", "meta"}
        if not need <= keys:
            raise CalibrationError(f"{p}: not a roughtorch direction map (missing {sorted(need - keys)})")
        if str(z["format"]) != FORMAT:
            raise CalibrationError(f"{p}: format must be {FORMAT}, got {str(z['format'])!r}")
        d = torch.as_tensor(z["directions"].astype(np.float64))
        v = torch.as_tensor(z["valid"].astype(bool))
        if d.dim() != 3 or d.shape[-1] != 3 or v.shape != d.shape[:2]:
            raise CalibrationError(f"{p}: directions (He, We, 3) and valid (He, We) expected, got "
                                   f"{tuple(d.shape)} and {tuple(v.shape)}")
        n = d.norm(dim=-1, keepdim=True)
        d = torch.where(v[..., None], d / n.clamp_min(1e-300), torch.zeros_like(d))
        return DirectionMap(d, v, str(z["geometry"]), torch.as_tensor(z["model"]), torch.as_tensor(z["axis"]),
                            float(z["coverage_sr"]), float(z["coverage_deg"]), json.loads(str(z["meta"])))
