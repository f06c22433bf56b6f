"""LED directions from mirror-ball highlights: one LED per photo, all LEDs in one photo, and parallax.

Conventions: directions are unit 3-vectors in the stage frame pointing from the object toward the LED;
pixel coordinates ``(u, v)`` with the centre of the top-left pixel at ``(0, 0)`` (capture spec); the ball
and its reflection geometry are :class:`~roughtorch.calib.mirror_ball.MirrorBall`'s.

* **Highlights** (:func:`highlight`): inside the ball (minus a 1.5 px rim band), threshold at
  ``background + frac * (peak - background)`` (and above the noise floor, ``median + 8 * 1.4826 * MAD``), keep the
  4-connected component of the peak, subtract the local background (a plane fitted to a ring 2-4 px around
  the component), weight pixels by ``min(I, saturation) - background - frac * (peak - background)`` (saturated pixels
  get equal weight, so a clipped plateau counts by area, not by its unknown true radiance), and average the
  *reflected directions* of the pixels (not their image positions).  For an orthographic camera each pixel
  covers the same reflected solid angle, ``4 A_pixel / R^2`` (``d omega_r = 4 (n . v) d omega_n``), so this is
  the radiance-weighted mean direction of the LED; for a pinhole camera the same holds to first order in
  ``R / distance``.  Highlights beyond 0.9 of the ball's radius are flagged ``rim`` (grazing reflections:
  reported, less accurate).
* **Parallax** (:func:`triangulate_leds`): an LED at finite distance seen from two ball positions gives two
  reflected rays; their closest point is the LED position, and its direction from the stage origin replaces
  the directions seen from the ball surfaces.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §5.1.
    * P. Debevec. "Rendering Synthetic Objects into Real Scenes". SIGGRAPH 1998 (light probes from a
      mirrored ball).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from ..errors import CalibrationError
from .angles import angle_between, nearest_neighbour_angles, resolvable_roughness
from .camera import pixel_grid
from .mirror_ball import MirrorBall, to_gray

__all__ = [
    "Highlight",
    "highlight",
    "LEDCalibration",
    "led_directions",
    "label_highlights",
    "triangulate_leds",
]


@dataclass
class Highlight:
    """One LED highlight on the ball.

    Attributes:
        found: a highlight above the noise floor was found.
        direction: ``(3,)`` float64 unit reflected direction (toward the LED, from the ball surface).
        point: ``(3,)`` surface point of the ball at the highlight (stage frame).
        centroid_px: ``(u, v)`` intensity-weighted image centroid.
        radius_fraction: ``sin`` of the normal-view angle at the centroid (0 centre, 1 rim).
        peak: highest pixel value; pixels: component size; saturated: saturated pixels in it.
        spread: RMS angular radius (radians) of the weighted reflected directions about the mean (the LED's
            apparent size; large values flag blur or several LEDs).
        stray: fraction of above-threshold ball pixels outside the component (another light, interreflection).

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photo
        >>> ball = centred_ball(96, 40.0)
        >>> w = torch.tensor([0.3, 0.2, 1.0], dtype=torch.float64) / math.sqrt(1.13)
        >>> h = highlight(render_led_photo(ball.camera, ball.center, ball.radius, direction=w,
        ...                                led_radius=math.radians(3.0)), ball)
        >>> h.found, h.direction.shape, h.saturated, 0.0 < h.radius_fraction < 0.9
        (True, torch.Size([3]), 0, True)
    """

    found: bool
    direction: torch.Tensor
    point: torch.Tensor
    centroid_px: tuple[float, float] = (float("nan"), float("nan"))
    radius_fraction: float = 1.0
    peak: float = 0.0
    pixels: int = 0
    saturated: int = 0
    spread: float = 0.0
    stray: float = 0.0


def _flood(mask: torch.Tensor, seed_ij: tuple[int, int]) -> torch.Tensor:
    """4-connected component of ``mask (h, w)`` containing ``seed_ij`` (iterated masked dilation)."""
    comp = torch.zeros_like(mask)
    comp[seed_ij] = True
    kernel = torch.tensor([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=torch.float32)[None, None]
    m = mask.to(torch.float32)
    c = comp.to(torch.float32)
    for _ in range(mask.shape[0] * mask.shape[1]):
        nxt = (F.conv2d(c[None, None], kernel, padding=1)[0, 0] > 0).to(torch.float32) * m
        if torch.equal(nxt, c):
            break
        c = nxt
    return c > 0


def _ball_crop(ball: MirrorBall, rim_margin_px: float, cache: dict | None):
    """Bounding box ``(i0, i1, j0, j1)`` of the ball's pixels and the eroded ball mask inside it (cached)."""
    key = ("crop", rim_margin_px)
    if cache is not None and key in cache:
        return cache[key]
    m = ball.mask(rim_margin_px)
    if m.sum() == 0:
        raise CalibrationError("the mirror ball is not in the image")
    rows = torch.nonzero(m.any(1)).flatten()
    cols = torch.nonzero(m.any(0)).flatten()
    i0, i1, j0, j1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    out = ((i0, i1, j0, j1), m[i0:i1, j0:j1])
    if cache is not None:
        cache[key] = out
    return out


def highlight(photo: torch.Tensor, ball: MirrorBall, *, saturation: float | None = None, frac: float = 0.1,
              rim_margin_px: float = 1.5, region: torch.Tensor | None = None, name: str = "photo",
              _mask_cache: dict | None = None) -> Highlight:
    """Locate one LED's highlight on the ball in a one-light-at-a-time photo (method in the module docstring).

    Args:
        photo: linear image (``(H, W)``, ``(C, H, W)``, ``(1, C, H, W)``), the camera's size.
        ball: the ball.
        saturation: the clipping level of the photo; ``None``: pixels equal to the photo's maximum on the
            ball, when at least two share it, are taken as clipped.
        frac: threshold as a fraction of (peak - background).
        rim_margin_px: ball pixels closer than this to the silhouette are ignored (edge blur, background).
        region: optional ``(H, W)`` bool mask restricting the search (used by :func:`label_highlights`).

    Raises:
        CalibrationError: wrong size, or the ball is mostly saturated.

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photo
        >>> ball = centred_ball(96, 40.0)
        >>> w = torch.tensor([0.3, 0.2, 1.0], dtype=torch.float64) / math.sqrt(1.13)
        >>> photo = render_led_photo(ball.camera, ball.center, ball.radius, direction=w, led_radius=math.radians(3.0))
        >>> h = highlight(photo, ball)
        >>> h.found, math.degrees(float(angle_between(h.direction, w))) < 0.5  # measured 0.2 deg at this size
        (True, True)
    """
    gray = photo if (isinstance(photo, torch.Tensor) and photo.dim() == 2 and photo.dtype == torch.float64
                     and _mask_cache is not None and _mask_cache.get("checked") is photo) else to_gray(photo, name)
    H, W = gray.shape
    cam = ball.camera
    if (W, H) != (cam.width, cam.height):
        raise CalibrationError(f"{name}: photo is {W}x{H} but the camera is {cam.width}x{cam.height}")
    (i0, i1, j0, j1), bmask = _ball_crop(ball, rim_margin_px, _mask_cache)
    if bmask.sum() < 20:
        raise CalibrationError(f"{name}: the ball covers fewer than 20 pixels")
    g = gray[i0:i1, j0:j1]
    search = bmask if region is None else (bmask & region[i0:i1, j0:j1])
    med, noise, sat = _levels(g[bmask], saturation, name)
    sv = torch.where(search, g, torch.full_like(g, -float("inf")))
    pi, pj = divmod(int(torch.argmax(sv)), g.shape[1])
    peak = float(g[pi, pj])
    zero3 = torch.zeros(3, dtype=torch.float64)
    if not (peak > noise and peak > med):
        return Highlight(False, zero3, zero3.clone(), peak=peak)
    above = search & (g > max(noise, med + frac * (peak - med)))
    comp_c, (a0, a1, b0, b1) = _peak_component(above, pi, pj)
    ii, jj = torch.nonzero(comp_c, as_tuple=True)
    ii, jj = ii + a0, jj + b0
    v = g[ii, jj]
    ring = _background_ring(comp_c) & bmask[a0:a1, b0:b1] & ~(above[a0:a1, b0:b1])
    ri, rj = torch.nonzero(ring, as_tuple=True)
    base, base_peak = _local_background(g, ri + a0, rj + b0, ii, jj, pi, pj, med)
    wts = (torch.minimum(v, torch.full_like(v, sat)) - base - frac * (peak - base_peak)).clamp_min(0.0)
    if float(wts.sum()) <= 0:
        wts = torch.ones_like(v)
    uv = torch.stack([jj + j0, ii + i0], -1).to(torch.float64)
    direction, point, cen, spread = _weighted_reflection(ball, uv, wts)
    n_above = int(above.sum())
    stray = (n_above - ii.numel()) / max(n_above, 1)
    frac_r = float(ball.radius_fraction(cen[None])[0])
    return Highlight(True, direction, point, (float(cen[0]), float(cen[1])), frac_r, peak, int(ii.numel()),
                     int((v >= sat).sum()), spread, float(stray))


def _levels(vals: torch.Tensor, saturation: float | None, name: str) -> tuple[float, float, float]:
    """``(median, noise floor, saturation level)`` of the ball's pixel values ``vals`` (1-D).

    The noise floor is ``median + 8 * 1.4826 * MAD`` (a robust 8-sigma bound, on at most ~20000 samples);
    without a given ``saturation``, the maximum counts as the clipping level when at least two pixels share it.
    """
    sub = vals[:: max(1, vals.numel() // 20000)]
    med = float(sub.median())
    mad = float((sub - med).abs().median())
    noise = med + 8 * 1.4826 * mad
    sat = saturation
    if sat is None:
        gmax = float(vals.max())
        n_at_max = int((vals >= gmax).sum())
        sat = gmax if n_at_max >= 2 and gmax > 0 else float("inf")
    n_sat_ball = int((vals >= sat).sum())
    if n_sat_ball > 0.5 * vals.numel():
        raise CalibrationError(f"{name}: {100 * n_sat_ball / vals.numel():.0f}% of the ball is saturated (at "
                               f"{sat:g}); lower the exposure")
    return med, noise, sat


def _peak_component(above: torch.Tensor, pi: int, pj: int) -> tuple[torch.Tensor, tuple[int, int, int, int]]:
    """The 4-connected component of ``above`` holding the peak ``(pi, pj)``, in a window grown until it holds it.

    Returns the component inside the window and the window ``(a0, a1, b0, b1)`` (rows, columns).
    """
    h, w = above.shape
    win = 24
    while True:
        a0, a1 = max(0, pi - win), min(h, pi + win + 1)
        b0, b1 = max(0, pj - win), min(w, pj + win + 1)
        comp_c = _flood(above[a0:a1, b0:b1], (pi - a0, pj - b0))
        open_edge = (a0 > 0 and bool(comp_c[0].any())) or (a1 < h and bool(comp_c[-1].any())) or \
                    (b0 > 0 and bool(comp_c[:, 0].any())) or (b1 < w and bool(comp_c[:, -1].any()))
        if not open_edge or win >= max(h, w):
            return comp_c, (a0, a1, b0, b1)
        win *= 4


def _background_ring(comp: torch.Tensor) -> torch.Tensor:
    """Pixels 2..4 px (square dilations of 5 and 9 px) around the component ``comp`` (same window)."""
    crop = comp[None, None].to(torch.float32)
    k1 = torch.ones(1, 1, 5, 5)
    k2 = torch.ones(1, 1, 9, 9)
    near = F.conv2d(F.pad(crop, (4, 4, 4, 4)), k1, padding=2)[0, 0, 4:-4, 4:-4] > 0
    far = F.conv2d(F.pad(crop, (4, 4, 4, 4)), k2, padding=4)[0, 0, 4:-4, 4:-4] > 0
    return far & ~near


def _local_background(g: torch.Tensor, ri: torch.Tensor, rj: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
                      pi: int, pj: int, med: float) -> tuple[torch.Tensor, float]:
    """Background under the component pixels ``(ii, jj)`` and at the peak, from the ring pixels ``(ri, rj)``.

    A plane fitted (least squares) to at least 12 ring pixels removes the bias a sloping background, e.g.
    ambient light or a lit backdrop, would give the weighted centroid; with fewer, the ball's median.
    """
    if ri.numel() < 12:
        return torch.full(ii.shape, med, dtype=g.dtype), med
    A = torch.stack([torch.ones_like(ri, dtype=torch.float64), (rj - pj).to(torch.float64),
                     (ri - pi).to(torch.float64)], -1)
    coef = torch.linalg.lstsq(A, g[ri, rj][:, None]).solution[:, 0]
    base = coef[0] + coef[1] * (jj - pj).to(torch.float64) + coef[2] * (ii - pi).to(torch.float64)
    return base, float(coef[0])


def _weighted_reflection(ball: MirrorBall, uv: torch.Tensor, wts: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """``(direction, point, centroid_px, spread)``: weighted mean reflected direction of the pixels ``uv``,
    mean surface point, image centroid and RMS angular radius of the directions about the mean."""
    _, x, _, r = ball.intersect(uv)
    wsum = wts.sum()
    mean_r = (wts[:, None] * r).sum(0)
    direction = mean_r / mean_r.norm()
    point = (wts[:, None] * x).sum(0) / wsum
    cen = (wts[:, None] * uv).sum(0) / wsum
    dev = 2 * torch.asin(((r - direction).norm(dim=-1) / 2).clamp(max=1))
    return direction, point, cen, float(torch.sqrt((wts * dev**2).sum() / wsum))


# --------------------------------------------------------------------------------------------- LED directions
@dataclass
class LEDCalibration:
    """LED directions measured on a mirror ball.

    Attributes (N LEDs): ``directions (N, 3)`` float64 (rows of missing LEDs hold ``fallback`` directions or
    zeros), ``found (N,)`` bool, ``rim (N,)`` bool (highlight beyond ``rim_fraction`` of the radius),
    ``points (N, 3)`` ball surface points, ``highlights`` (per-LED :class:`Highlight`), ``names``, ``ball``.

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photos
        >>> ball = centred_ball(96, 40.0)
        >>> dirs = torch.tensor([[0.3, 0.2, 1.0], [-0.4, 0.1, 1.0]], dtype=torch.float64)
        >>> photos = render_led_photos(ball, dirs, led_radius=math.radians(3.0))  # one photo per LED
        >>> cal = led_directions(photos, ball)
        >>> rep = cal.report(nominal=dirs)
        >>> rep["count"], rep["missing"], rep["residual_deg"]["max"] < 0.5
        (2, [], True)
    """

    directions: torch.Tensor
    found: torch.Tensor
    rim: torch.Tensor
    points: torch.Tensor
    highlights: list[Highlight]
    names: list[str]
    ball: MirrorBall
    rim_fraction: float = 0.9
    notes: list[str] = field(default_factory=list)

    def report(self, nominal: torch.Tensor | None = None) -> dict:
        """Per-LED table and summary: found/missing, rim flags, centroid, radius fraction, peak, saturation,
        spread (deg), residual to ``nominal`` directions (deg) if given, nearest-neighbour spacing and the
        resolvable roughness (paper §5.3)."""
        rows = []
        for k, h in enumerate(self.highlights):
            row = {"led": k, "photo": self.names[k], "found": bool(h.found), "rim": bool(self.rim[k])}
            if h.found:
                row.update({"direction": [round(float(x), 9) for x in self.directions[k]],
                            "centroid_px": [round(h.centroid_px[0], 3), round(h.centroid_px[1], 3)],
                            "radius_fraction": round(h.radius_fraction, 4), "peak": h.peak, "pixels": h.pixels,
                            "saturated_pixels": h.saturated, "spread_deg": round(math.degrees(h.spread), 4),
                            "stray_fraction": round(h.stray, 4)})
                if nominal is not None:
                    nd = torch.as_tensor(nominal, dtype=torch.float64)[k]
                    nd = nd / nd.norm()
                    row["residual_deg"] = round(math.degrees(float(angle_between(self.directions[k], nd))), 5)
            rows.append(row)
        out = {"leds": rows, "count": len(rows), "missing": [k for k, h in enumerate(self.highlights) if not h.found],
               "rim": [k for k in range(len(rows)) if bool(self.rim[k]) and self.highlights[k].found],
               "ball": self.ball.to_dict(), "notes": list(self.notes)}
        good = self.found.clone()
        if int(good.sum()) >= 2:
            nn_ = nearest_neighbour_angles(self.directions[good])
            med = float(nn_.median())
            out["nearest_neighbour_deg"] = {"median": math.degrees(med), "min": math.degrees(float(nn_.min())),
                                            "max": math.degrees(float(nn_.max()))}
            out["resolvable_roughness"] = resolvable_roughness(med)
        if nominal is not None:
            res = [r["residual_deg"] for r in rows if "residual_deg" in r and not r["rim"]]
            if res:
                res_t = torch.tensor(res)
                out["residual_deg"] = {"median": float(res_t.median()), "max": float(res_t.max())}
        return out


def led_directions(photos: Sequence[torch.Tensor], ball: MirrorBall, *, names: Sequence[str] | None = None,
                   saturation: float | None = None, frac: float = 0.1, rim_fraction: float = 0.9,
                   allow_missing: bool = False, fallback: torch.Tensor | None = None,
                   dark: torch.Tensor | None = None) -> LEDCalibration:
    """LED directions from one-light-at-a-time photos of a mirror ball (one photo per LED, in LED order).

    Args:
        photos: sequence of ``N`` linear images, all of the camera's size.
        ball: from :func:`~roughtorch.calib.mirror_ball.find_ball` (or :meth:`MirrorBall.from_image_circle`).
        names: photo names for messages (default ``photo 0`` ...).
        saturation, frac: see :func:`highlight`.
        rim_fraction: highlights beyond this fraction of the radius are flagged ``rim``.
        allow_missing: return photos without a highlight as ``found = False`` instead of raising.
        fallback: ``(N, 3)`` approximate directions written into the rows of missing LEDs.
        dark: optional dark frame subtracted from every photo.

    Raises:
        CalibrationError: no photos, inconsistent sizes, saturated ball, or missing highlights (unless
            ``allow_missing``), each in one line naming the photos.

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photos
        >>> ball = centred_ball(96, 40.0)
        >>> dirs = torch.tensor([[0.3, 0.2, 1.0], [-0.4, 0.1, 1.0]], dtype=torch.float64)
        >>> dirs = dirs / dirs.norm(dim=-1, keepdim=True)
        >>> photos = render_led_photos(ball, dirs, led_radius=math.radians(3.0))  # one photo per LED
        >>> cal = led_directions(photos, ball, names=["led0.exr", "led1.exr"])
        >>> cal.found.tolist(), bool((angle_between(cal.directions, dirs) < math.radians(0.5)).all())
        ([True, True], True)
    """
    if len(photos) == 0:
        raise CalibrationError("no LED photos given")
    names = list(names) if names is not None else [f"photo {k}" for k in range(len(photos))]
    if len(names) != len(photos):
        raise CalibrationError(f"{len(names)} names for {len(photos)} photos")
    sizes = {}
    for nm, p in zip(names, photos):
        t = torch.as_tensor(p)
        sizes.setdefault(tuple(t.shape[-2:]), nm)
    if len(sizes) > 1:
        desc = ", ".join(f"{nm}: {s[1]}x{s[0]}" for s, nm in sizes.items())
        raise CalibrationError(f"LED photos have inconsistent sizes ({desc})")
    dk = to_gray(dark, "dark frame") if dark is not None else None
    cache: dict = {}
    hs = []
    for nm, p in zip(names, photos):
        g = to_gray(p, nm)
        if dk is not None:
            if dk.shape != g.shape:
                raise CalibrationError(f"dark frame is {dk.shape[1]}x{dk.shape[0]} but {nm} is "
                                       f"{g.shape[1]}x{g.shape[0]}")
            g = g - dk
        cache["checked"] = g
        hs.append(highlight(g, ball, saturation=saturation, frac=frac, name=nm, _mask_cache=cache))
    missing = [k for k, h in enumerate(hs) if not h.found]
    if missing and not allow_missing:
        shown = ", ".join(f"{k} ({names[k]})" for k in missing[:8]) + (" ..." if len(missing) > 8 else "")
        raise CalibrationError(f"{len(missing)} of {len(hs)} LEDs have no highlight on the ball: {shown}; "
                               f"check the LEDs or allow missing LEDs with a fallback layout")
    N = len(hs)
    dirs = torch.zeros(N, 3, dtype=torch.float64)
    pts = torch.zeros(N, 3, dtype=torch.float64)
    for k, h in enumerate(hs):
        if h.found:
            dirs[k], pts[k] = h.direction, h.point
    found = torch.tensor([h.found for h in hs])
    if fallback is not None:
        fb = torch.as_tensor(fallback, dtype=torch.float64)
        if fb.shape != (N, 3):
            raise CalibrationError(f"fallback layout has shape {tuple(fb.shape)}, expected ({N}, 3)")
        dirs[~found] = fb[~found] / fb[~found].norm(dim=-1, keepdim=True)
    rim = torch.tensor([h.found and h.radius_fraction > rim_fraction for h in hs])
    notes = []
    if missing:
        notes.append(f"missing LEDs {missing}" + (" (fallback directions written)" if fallback is not None else ""))
    return LEDCalibration(dirs, found, rim, pts, hs, names, ball, rim_fraction, notes)


def label_highlights(photo: torch.Tensor, ball: MirrorBall, approx_directions: torch.Tensor, *,
                     max_error: float | None = None, saturation: float | None = None, frac: float = 0.1,
                     name: str = "photo") -> LEDCalibration:
    """LED directions from ONE photo with all LEDs lit, labelled by an approximate layout.

    Each approximate direction is mapped to its expected ball pixel; the search is restricted to the disc of
    pixels whose reflected direction lies within ``max_error`` (default: 0.4 x the smallest nearest-neighbour
    spacing of the layout) of it, and the highlight there is measured as in :func:`highlight`.

    Raises:
        CalibrationError: as :func:`led_directions`; LEDs whose disc holds no highlight are reported missing
            (and raise unless every LED is found, since a label cannot be guessed).

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball, render_led_photo
        >>> ball = centred_ball(96, 40.0)
        >>> dirs = torch.tensor([[0.3, 0.2, 1.0], [-0.4, 0.1, 1.0]], dtype=torch.float64)
        >>> dirs = dirs / dirs.norm(dim=-1, keepdim=True)
        >>> photo = sum(render_led_photo(ball.camera, ball.center, ball.radius, direction=d,
        ...                              led_radius=math.radians(3.0)) for d in dirs)  # both LEDs lit
        >>> approx = dirs + 0.05 * torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
        >>> cal = label_highlights(photo, ball, approx)  # labelled by the nearby approximate layout
        >>> bool((angle_between(cal.directions, dirs) < math.radians(0.5)).all())
        True
    """
    gray = to_gray(photo, name)
    approx = torch.as_tensor(approx_directions, dtype=torch.float64)
    approx = approx / approx.norm(dim=-1, keepdim=True)
    if max_error is None:
        max_error = 0.4 * float(nearest_neighbour_angles(approx).min()) if approx.shape[0] > 1 else 0.2
    uv = pixel_grid(ball.camera.height, ball.camera.width, dtype=torch.float64)
    hit, _, _, refl = ball.intersect(uv)
    cache: dict = {}
    hs = []
    cosmax = math.cos(max_error)
    cache["checked"] = gray
    for k in range(approx.shape[0]):
        region = hit & ((refl @ approx[k]) >= cosmax)
        hs.append(highlight(gray, ball, saturation=saturation, frac=frac, region=region, name=f"{name} LED {k}",
                            _mask_cache=cache))
    missing = [k for k, h in enumerate(hs) if not h.found]
    if missing:
        raise CalibrationError(f"{name}: no highlight within {math.degrees(max_error):.1f} deg of the approximate "
                               f"directions of LEDs {missing[:8]}{' ...' if len(missing) > 8 else ''}")
    N = len(hs)
    dirs = torch.stack([h.direction for h in hs])
    pts = torch.stack([h.point for h in hs])
    rim = torch.tensor([h.radius_fraction > 0.9 for h in hs])
    return LEDCalibration(dirs, torch.ones(N, dtype=torch.bool), rim, pts, hs, [name] * N, ball)


def triangulate_leds(first: LEDCalibration, second: LEDCalibration, origin: Sequence[float] = (0.0, 0.0, 0.0),
                     min_parallax: float = math.radians(1.0), stage_radius: float | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Remove parallax: LED positions from two ball positions (same LEDs, same order).

    For each LED the reflected rays ``p1 + s r1`` and ``p2 + t r2`` (surface points and directions of the two
    calibrations) are intersected in the least-squares sense (midpoint of the closest points).  Where the two
    rays are within ``min_parallax`` radians of parallel (the LED lies near the line through the two ball
    positions, or very far) the intersection is ill-conditioned; such LEDs are instead put on the sphere of
    radius ``stage_radius`` around ``origin`` (default: the median distance of the well-conditioned LEDs;
    without any, they are taken at infinity: direction = mean of ``r1`` and ``r2``).

    Returns:
        ``(directions (N, 3) from origin, positions (N, 3), miss (N,))``, ``miss`` the distance between the two
        rays at their closest points (stage units; 0 for LEDs placed on the sphere).

    Raises:
        CalibrationError: different LED counts, or LEDs missing from either calibration.

    Examples:
        >>> from roughtorch.calib.synthetic import centred_ball
        >>> ball = centred_ball(8, 2.0)
        >>> led = torch.tensor([0.0, 0.0, 10.0], dtype=torch.float64)  # the LED's position
        >>> def seen_from(p):  # an exact calibration: ball surface point and direction toward the LED
        ...     p = torch.tensor([p], dtype=torch.float64)
        ...     r = (led - p) / (led - p).norm(dim=-1, keepdim=True)
        ...     return LEDCalibration(r, torch.tensor([True]), torch.tensor([False]), p, [], ["photo"], ball)
        >>> dirs, pos, miss = triangulate_leds(seen_from([1.0, 0.0, 0.0]), seen_from([-1.0, 0.0, 0.0]))
        >>> [round(v, 9) + 0.0 for v in pos[0].tolist()], [round(v, 9) + 0.0 for v in dirs[0].tolist()]
        ([0.0, 0.0, 10.0], [0.0, 0.0, 1.0])
    """
    if first.directions.shape != second.directions.shape:
        raise CalibrationError(f"two ball positions have {first.directions.shape[0]} and "
                               f"{second.directions.shape[0]} LEDs")
    bad = torch.nonzero(~(first.found & second.found)).flatten().tolist()
    if bad:
        raise CalibrationError(f"LEDs {bad[:8]} are missing from one ball position; cannot triangulate them")
    o = torch.as_tensor(origin, dtype=torch.float64)
    p1, r1, p2, r2 = first.points - o, first.directions, second.points - o, second.directions
    w0 = p1 - p2
    b = (r1 * r2).sum(-1)
    d = (r1 * w0).sum(-1)
    e = (r2 * w0).sum(-1)
    den = 1 - b * b  # unit directions
    sin_par = torch.sqrt(den.clamp_min(0))
    good = sin_par > math.sin(min_parallax)
    den = torch.where(good, den, torch.ones_like(den))
    s = (b * e - d) / den
    t = (e - b * d) / den
    q1 = p1 + s[:, None] * r1
    q2 = p2 + t[:, None] * r2
    pos = 0.5 * (q1 + q2)
    miss = (q1 - q2).norm(dim=-1)
    good = good & (s > 0) & (t > 0)  # a crossing behind a ball is noise, not an LED
    mean_r = r1 + r2
    mean_r = mean_r / mean_r.norm(dim=-1, keepdim=True)
    D = stage_radius
    if D is None and bool(good.any()):
        D = float(pos[good].norm(dim=-1).median())
    if D is not None:
        def on_sphere(p, r):
            bb = (p * r).sum(-1)
            ss = -bb + torch.sqrt((bb * bb - (p * p).sum(-1) + D * D).clamp_min(0))
            return p + ss[:, None] * r
        fallback = 0.5 * (on_sphere(p1, r1) + on_sphere(p2, r2))
    else:
        fallback = 1e12 * mean_r
    pos = torch.where(good[:, None], pos, fallback)
    miss = torch.where(good, miss, torch.zeros_like(miss))
    dirs = pos / pos.norm(dim=-1, keepdim=True)
    return dirs, pos + o, miss
