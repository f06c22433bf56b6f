"""Mirror (chrome) ball calibration: find the ball, then each LED's direction from its highlight (paper §5.1).

Geometry (stage frame, directions away from the object, capture-spec cameras of :mod:`.camera`):

* A pixel's ray ``o + s d`` (``d`` from the camera into the scene) meets the ball (centre ``c``, radius ``R``)
  first at ``x = o + s d`` with ``s = -b - sqrt(b^2 - |o - c|^2 + R^2)``, ``b = d . (o - c)``; the normal is
  ``n = (x - c) / R``, the view ``v = -d``, and the mirror reflects toward ``r = 2 (n . v) n - v``.
* **Finding the ball** (:func:`find_ball`): kornia Sobel gradients, non-maximum suppression along the gradient
  with parabolic sub-pixel edge positions, RANSAC over 3-point fits and a Huber-weighted refinement on edges
  whose gradient is radial.  Orthographic: the silhouette is a circle (centre, radius in pixels; exact).
  Pinhole: the silhouette is the image of the cone tangent to the ball (an ellipse in the image, after
  distortion a general curve); we fit that cone directly on the edge rays (``d_k . a = cos alpha``; linear in
  ``a / cos alpha``), which is exact for any lens the camera model describes.  The cone fixes the ball up to
  scale about the camera centre; ``ball_radius`` (stage units) sets the scale, which changes no reflected
  direction (only the surface points used for parallax).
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
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import kornia
import torch
import torch.nn.functional as F

from ..errors import CalibrationError
from ..statistics import luminance
from .camera import Camera, OrthographicCamera, pixel_grid

__all__ = [
    "MirrorBall",
    "find_ball",
    "Highlight",
    "highlight",
    "LEDCalibration",
    "led_directions",
    "label_highlights",
    "triangulate_leds",
    "to_gray",
]


def to_gray(image: torch.Tensor, name: str = "photo") -> torch.Tensor:
    """``(H, W)``, ``(C, H, W)`` or ``(1, C, H, W)`` linear image -> ``(H, W)`` float64 (Rec. 709 luminance
    for 3 channels, the mean otherwise)."""
    x = torch.as_tensor(image)
    if not torch.is_floating_point(x):
        x = x.to(torch.float64)
    x = x.detach().to(device="cpu", dtype=torch.float64)
    if x.dim() == 4 and x.shape[0] == 1:
        x = x[0]
    if x.dim() == 3:
        x = luminance(x, 0)  # Rec. 709 for RGB, the channel mean otherwise
    if x.dim() != 2 or x.shape[0] < 8 or x.shape[1] < 8:
        raise CalibrationError(f"{name}: expected an image (H, W), (C, H, W) or (1, C, H, W) of at least 8x8, "
                               f"got shape {tuple(torch.as_tensor(image).shape)}")
    if not torch.isfinite(x).all():
        raise CalibrationError(f"{name}: image contains NaN or Inf")
    return x


# ---------------------------------------------------------------------------------------------------- ball
@dataclass
class MirrorBall:
    """A mirror ball seen by a camera.

    Attributes:
        camera: the camera (orthographic or pinhole).
        center: ``(3,)`` float64 ball centre, stage frame.
        radius: ball radius, stage units.
        center_px: ``(u, v)`` image of the centre (orthographic: circle centre; pinhole: projected centre).
        radius_px: apparent radius in pixels (orthographic: exact; pinhole: ``f * tan(alpha)``).
        residual_px: RMS distance of the inlier edges to the fitted silhouette, pixels.
        coverage: fraction of the silhouette's 36 angular sectors holding inlier edges.
    """

    camera: Camera
    center: torch.Tensor
    radius: float
    center_px: tuple[float, float]
    radius_px: float
    residual_px: float = 0.0
    coverage: float = 1.0

    @classmethod
    def from_image_circle(cls, camera: Camera, center_px: Sequence[float], radius_px: float, *,
                          depth: float = 0.0, ball_radius: float | None = None) -> "MirrorBall":
        """A ball given by its image circle (user input or a fit).

        Orthographic: centre on the ray of ``center_px`` at signed distance ``depth`` along ``view`` from the
        origin plane, radius ``radius_px * pixel_size`` (``ball_radius`` ignored).  Pinhole: the cone through
        the circle's centre ray with half-angle from the ray of ``center_px + (radius_px, 0)``; ``ball_radius``
        (default 1) sets the scale.
        """
        uv = torch.tensor([[float(center_px[0]), float(center_px[1])]], dtype=torch.float64)
        if not (radius_px > 0 and math.isfinite(radius_px)):
            raise CalibrationError(f"ball radius must be a positive number of pixels, got {radius_px}")
        if isinstance(camera, OrthographicCamera):
            o, _ = camera.pixel_to_ray(uv)
            c = o[0] + float(depth) * camera.view
            return cls(camera, c, float(radius_px) * camera.pixel_size, (float(center_px[0]), float(center_px[1])),
                       float(radius_px))
        o, d = camera.pixel_to_ray(uv)
        _, d2 = camera.pixel_to_ray(uv + torch.tensor([[float(radius_px), 0.0]], dtype=torch.float64))
        alpha = float(torch.acos((d[0] @ d2[0]).clamp(-1, 1)))
        return cls._from_cone(camera, d[0], alpha, 1.0 if ball_radius is None else float(ball_radius))

    @classmethod
    def _from_cone(cls, camera: Camera, axis: torch.Tensor, alpha: float, ball_radius: float,
                   residual_px: float = 0.0, coverage: float = 1.0) -> "MirrorBall":
        if not (0 < alpha < math.pi / 2):
            raise CalibrationError(f"mirror ball cone half-angle {math.degrees(alpha):.3g} deg is not in (0, 90)")
        dist = ball_radius / math.sin(alpha)
        c = camera.center + axis * dist
        uv = camera.project(c[None])[0]
        f = float(camera.K[0, 0])
        return cls(camera, c, ball_radius, (float(uv[0]), float(uv[1])), f * math.tan(alpha), residual_px, coverage)

    # -- per-pixel geometry
    def intersect(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """For pixel coordinates ``uv (..., 2)``: ``(hit, points (..., 3), normals (..., 3), reflected (..., 3))``
        with ``hit`` the boolean mask of rays meeting the ball (others hold finite placeholder values)."""
        o, d = self.camera.pixel_to_ray(uv.to(torch.float64))
        oc = o - self.center
        b = (d * oc).sum(-1)
        disc = b * b - (oc * oc).sum(-1) + self.radius**2
        hit = disc > 0
        s = -b - torch.sqrt(disc.clamp_min(0.0))
        x = o + s[..., None] * d
        n = (x - self.center) / self.radius
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        v = -d
        r = 2 * (n * v).sum(-1, keepdim=True) * n - v
        return hit, x, n, r

    def radius_fraction(self, uv: torch.Tensor) -> torch.Tensor:
        """``sin`` of the angle between normal and view at pixels ``uv``: 0 at the ball's centre, 1 at its rim
        (for an orthographic camera exactly the image distance to the centre over the image radius)."""
        hit, x, n, _ = self.intersect(uv)
        o, d = self.camera.pixel_to_ray(uv.to(torch.float64))
        cosv = -(n * d).sum(-1)
        frac = torch.sqrt((1 - cosv * cosv).clamp_min(0.0))
        return torch.where(hit, frac, torch.ones_like(frac))

    def direction_to_pixel(self, w: torch.Tensor, iters: int = 30) -> torch.Tensor:
        """Pixel ``(..., 2)`` at which the ball reflects toward direction ``w (..., 3)`` (a light at infinity).

        Orthographic: ``n = normalize(w + view)``.  Pinhole: fixed point ``n = normalize(w + v(n))`` with
        ``v`` the direction from the surface point to the camera centre (contracts by ~R / distance).
        """
        w = torch.as_tensor(w, dtype=torch.float64)
        w = w / w.norm(dim=-1, keepdim=True)
        if isinstance(self.camera, OrthographicCamera):
            n = w + self.camera.view
            n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
            return self.camera.project(self.center + self.radius * n)
        v = self.camera.center - self.center
        v = (v / v.norm()).expand_as(w)
        for _ in range(iters):
            n = w + v
            n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
            x = self.center + self.radius * n
            v = self.camera.center - x
            v = v / v.norm(dim=-1, keepdim=True)
        return self.camera.project(self.center + self.radius * n)

    def bbox(self, pad: int = 3) -> tuple[int, int, int, int]:
        """Pixel box ``(i0, i1, j0, j1)`` (rows, columns; end exclusive) holding the ball's silhouette plus ``pad``:
        the projections of 96 points of the tangent circle (the silhouette cone's contact points)."""
        cam = self.camera
        if isinstance(cam, OrthographicCamera):
            cu, cv = self.center_px
            r = self.radius_px
            box = (cv - r, cv + r, cu - r, cu + r)
        else:
            v = cam.center - self.center
            dist = float(v.norm())
            v = v / dist
            a = torch.tensor([1.0, 0, 0], dtype=torch.float64) if abs(float(v[0])) < 0.9 else \
                torch.tensor([0, 1.0, 0], dtype=torch.float64)
            t1 = torch.linalg.cross(v, a)
            t1 = t1 / t1.norm()
            t2 = torch.linalg.cross(v, t1)
            ca = self.radius / dist  # contact circle: c + R (cos b v + sin b u), cos b = R / dist
            sa = math.sqrt(max(0.0, 1 - ca * ca))
            ang = torch.linspace(0, 2 * math.pi, 97, dtype=torch.float64)[:-1]
            u = torch.cos(ang)[:, None] * t1 + torch.sin(ang)[:, None] * t2
            pts = self.center + self.radius * (ca * v + sa * u)
            uv = cam.project(pts)
            box = (float(uv[:, 1].min()), float(uv[:, 1].max()), float(uv[:, 0].min()), float(uv[:, 0].max()))
        i0 = max(0, int(math.floor(box[0])) - pad)
        i1 = min(cam.height, int(math.ceil(box[1])) + pad + 1)
        j0 = max(0, int(math.floor(box[2])) - pad)
        j1 = min(cam.width, int(math.ceil(box[3])) + pad + 1)
        return i0, max(i0, i1), j0, max(j0, j1)

    def mask(self, margin_px: float = 0.0) -> torch.Tensor:
        """``(H, W)`` bool: pixels whose ray meets the ball, at least ``margin_px`` inside its silhouette
        (orthographic: exact distance to the circle; pinhole: erosion by a disc of ``ceil(margin_px)``).
        Rays are traced only inside :meth:`bbox`."""
        H, W = self.camera.height, self.camera.width
        i0, i1, j0, j1 = self.bbox()
        out = torch.zeros(H, W, dtype=torch.bool)
        if i1 <= i0 or j1 <= j0:
            return out
        uv = pixel_grid(H, W, dtype=torch.float64)[i0:i1, j0:j1]
        hit, *_ = self.intersect(uv)
        if margin_px > 0:
            if isinstance(self.camera, OrthographicCamera):
                c = torch.tensor(self.center_px, dtype=torch.float64)
                hit = hit & ((uv - c).norm(dim=-1) <= self.radius_px - margin_px)
            else:
                k = int(math.ceil(margin_px))
                yy, xx = torch.meshgrid(torch.arange(-k, k + 1), torch.arange(-k, k + 1), indexing="ij")
                disc = ((yy * yy + xx * xx) <= margin_px * margin_px + 1e-9).to(torch.float32)[None, None]
                outside = F.conv2d(F.pad((~hit).to(torch.float32)[None, None], (k, k, k, k), value=1.0), disc)[0, 0]
                hit = hit & ~(outside > 0)
        out[i0:i1, j0:j1] = hit
        return out

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "radius": self.radius, "center_px": list(self.center_px),
                "radius_px": self.radius_px, "residual_px": self.residual_px, "coverage": self.coverage}


def _bilinear(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    H, W = img.shape
    g = torch.stack([2 * uv[..., 0] / (W - 1) - 1, 2 * uv[..., 1] / (H - 1) - 1], -1)
    out = F.grid_sample(img[None, None], g.reshape(1, 1, -1, 2), mode="bilinear", align_corners=True,
                        padding_mode="border")
    return out.reshape(uv.shape[:-1])


def _edges(gray: torch.Tensor, rel_threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sub-pixel edge points ``(K, 2)`` (u, v), unit gradient directions ``(K, 2)`` and magnitudes ``(K,)``."""
    g = kornia.filters.spatial_gradient(gray[None, None], mode="sobel", order=1, normalized=True)[0, 0]
    gx, gy = g[0], g[1]
    mag = torch.sqrt(gx * gx + gy * gy)
    sub = mag.flatten()[:: max(1, mag.numel() // 200000)]
    top = torch.quantile(sub, 0.999).item()
    noise = torch.quantile(sub, 0.5).item()  # most pixels are flat: the median gradient is the noise's
    thr = max(rel_threshold * max(top, 1e-300), 8.0 * noise)
    cand = mag > thr
    cand[:2] = False
    cand[-2:] = False
    cand[:, :2] = False
    cand[:, -2:] = False
    ii, jj = torch.nonzero(cand, as_tuple=True)
    if ii.numel() == 0:
        return torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0)
    m0 = mag[ii, jj]
    dirs = torch.stack([gx[ii, jj], gy[ii, jj]], -1) / m0[:, None]
    p = torch.stack([jj, ii], -1).to(torch.float64)
    mp = _bilinear(mag, p + dirs)
    mm = _bilinear(mag, p - dirs)
    keep = (m0 >= mp) & (m0 > mm)
    den = mm - 2 * m0 + mp
    delta = torch.where(den < 0, 0.5 * (mm - mp) / den.clamp(max=-1e-300), torch.zeros_like(den)).clamp(-0.5, 0.5)
    pts = p + delta[:, None] * dirs
    return pts[keep], dirs[keep], m0[keep]


def _circle3(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Circles through point triples ``(M, 3, 2)`` -> centres ``(M, 2)``, radii ``(M,)`` (inf if collinear)."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    a2, b2, c2 = (a * a).sum(-1), (b * b).sum(-1), (c * c).sum(-1)
    ok = d.abs() > 1e-9
    d = torch.where(ok, d, torch.ones_like(d))
    ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
    uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    cen = torch.stack([ux, uy], -1)
    r = (a - cen).norm(dim=-1)
    return cen, torch.where(ok, r, torch.full_like(r, float("inf")))


def _coverage(pts: torch.Tensor, center: torch.Tensor) -> float:
    ang = torch.atan2(pts[:, 1] - center[1], pts[:, 0] - center[0])
    bins = torch.floor((ang + math.pi) / (2 * math.pi) * 36).long().clamp(0, 35)
    return torch.unique(bins).numel() / 36.0


def find_ball(image: torch.Tensor, camera: Camera, *, min_radius_px: float = 8.0, max_radius_px: float | None = None,
              ball_radius: float | None = None, depth: float = 0.0, edge_threshold: float = 0.2,
              min_coverage: float = 0.6, iterations: int = 2000, seed: int = 0, name: str = "ball photo"
              ) -> MirrorBall:
    """Find a mirror ball's silhouette in a photo where it stands out from the background.

    Args:
        image: ``(H, W)``, ``(C, H, W)`` or ``(1, C, H, W)`` linear photo, of the camera's size.
        camera: the capture camera.
        min_radius_px, max_radius_px: search range of the apparent radius (default max: half the image).
        ball_radius: pinhole: ball radius in stage units (default 1; scale only); orthographic: ignored.
        depth: orthographic: signed offset of the ball centre along ``view`` from the origin plane.
        edge_threshold: edges below this fraction of the 99.9th-percentile gradient are ignored.
        min_coverage: fraction of 36 angular sectors of the silhouette that must hold edges.
        iterations, seed: RANSAC hypotheses and generator seed (deterministic).

    Raises:
        CalibrationError: wrong image size, or no circle with enough edge support (one line).
    """
    gray = to_gray(image, name)
    H, W = gray.shape
    if (W, H) != (camera.width, camera.height):
        raise CalibrationError(f"{name}: image is {W}x{H} but the camera is {camera.width}x{camera.height}")
    rmax = max_radius_px if max_radius_px is not None else 0.5 * min(H, W)
    pts, dirs, mag = _edges(gray, edge_threshold)
    if pts.shape[0] < 20:
        raise CalibrationError(f"{name}: no mirror ball found (only {pts.shape[0]} edge points; is the ball visible "
                               f"against the background?)")
    # subsample for speed, deterministically, preferring strong edges
    gen = torch.Generator().manual_seed(seed)
    if pts.shape[0] > 6000:
        idx = torch.argsort(mag, descending=True)[:6000]
        pts, dirs, mag = pts[idx], dirs[idx], mag[idx]
    K = pts.shape[0]
    best = None
    for chunk in range(0, iterations, 500):
        m = min(500, iterations - chunk)
        tri = torch.randint(0, K, (m, 3), generator=gen)
        cen, r = _circle3(pts[tri])
        ok = torch.isfinite(r) & (r >= min_radius_px) & (r <= rmax)
        if not ok.any():
            continue
        cen, r = cen[ok], r[ok]
        rel = pts[None] - cen[:, None]  # (M, K, 2)
        dist = rel.norm(dim=-1)
        radial = ((rel * dirs[None]).sum(-1) / dist.clamp_min(1e-9)).abs()
        inl = ((dist - r[:, None]).abs() < 1.0) & (radial > 0.9)
        score = inl.sum(1).to(torch.float64) / (2 * math.pi * r).clamp_min(1.0)  # support per unit circumference
        k = int(torch.argmax(score))
        if best is None or score[k] > best[0]:
            best = (float(score[k]), cen[k].clone(), float(r[k]))
    if best is None:
        raise CalibrationError(f"{name}: no mirror ball found (no circle of radius {min_radius_px:g}..{rmax:g} px)")
    _, cen, r = best
    # Huber-weighted Gauss-Newton refinement of (cu, cv, r) on radial edges near the circle
    for it in range(12):
        rel = pts - cen
        dist = rel.norm(dim=-1)
        radial = ((rel * dirs).sum(-1) / dist.clamp_min(1e-9)).abs()
        res = dist - r
        band = 3.0 if it < 4 else 1.5
        sel = (res.abs() < band) & (radial > 0.9)
        if sel.sum() < 10:
            break
        rs, rl, ds = res[sel], rel[sel], dist[sel]
        w = torch.where(rs.abs() < 0.5, torch.ones_like(rs), 0.5 / rs.abs())
        J = torch.cat([-rl / ds[:, None], -torch.ones_like(ds)[:, None]], 1)
        A = (J * w[:, None]).T @ J
        b = (J * w[:, None]).T @ rs
        step = torch.linalg.solve(A, -b)
        cen = cen + step[:2]
        r = r + float(step[2])
        if step.abs().max() < 1e-6:
            break
    rel = pts - cen
    dist = rel.norm(dim=-1)
    radial = ((rel * dirs).sum(-1) / dist.clamp_min(1e-9)).abs()
    sel = ((dist - r).abs() < 1.5) & (radial > 0.9)
    cov = _coverage(pts[sel], cen) if sel.any() else 0.0
    density = int(sel.sum()) / (2 * math.pi * max(r, 1e-9))  # edge points per pixel of outline (~1 for a ball)
    if cov < min_coverage or density < 0.5 * min_coverage or not (min_radius_px <= r <= rmax):
        raise CalibrationError(f"{name}: no mirror ball found (best circle r = {r:.1f} px at ({cen[0]:.1f}, "
                               f"{cen[1]:.1f}) has edges on {100 * cov:.0f}% of its outline and "
                               f"{100 * density:.0f}% of its length, need {100 * min_coverage:.0f}% and "
                               f"{50 * min_coverage:.0f}%)")
    rms = float(torch.sqrt(((dist - r)[sel] ** 2).mean()))
    if isinstance(camera, OrthographicCamera):
        ball = MirrorBall.from_image_circle(camera, (float(cen[0]), float(cen[1])), r, depth=depth)
        ball.residual_px, ball.coverage = rms, cov
        return ball
    return _fit_cone(camera, pts[sel], ball_radius, rms, cov, name)


def _fit_cone(camera: Camera, pts: torch.Tensor, ball_radius: float | None, rms: float, cov: float,
              name: str) -> MirrorBall:
    """Pinhole: fit the silhouette cone ``d_k . a = cos alpha`` on the edge rays (LS in ``a / cos alpha``)."""
    _, d = camera.pixel_to_ray(pts)
    f = float(camera.K[0, 0])
    w = torch.ones(d.shape[0], dtype=torch.float64)
    for _ in range(10):
        A = (d * w[:, None]).T @ d
        b = (d * w[:, None]).sum(0)
        ap = torch.linalg.solve(A, b)
        res = (d @ ap - 1.0) / ap.norm()  # ~ -sin(alpha) * (theta_k - alpha) / cos(alpha) ... in cos units
        cos_a = 1.0 / float(ap.norm())
        alpha = math.acos(min(1.0, cos_a))
        ang_res = res / max(math.sin(alpha), 1e-12)  # angular residual, radians
        px = ang_res.abs() * f
        w = torch.where(px < 0.5, torch.ones_like(px), 0.5 / px.clamp_min(1e-12))
    axis = ap / ap.norm()
    return MirrorBall._from_cone(camera, axis, alpha, 1.0 if ball_radius is None else float(ball_radius), rms, cov)


# ----------------------------------------------------------------------------------------------- highlights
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
    """Locate one LED's highlight on the ball in a one-light-at-a-time photo (see the module notes).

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
    vals = g[bmask]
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
    sv = torch.where(search, g, torch.full_like(g, -float("inf")))
    h, w = g.shape
    flat = int(torch.argmax(sv))
    pi, pj = divmod(flat, w)
    peak = float(g[pi, pj])
    zero3 = torch.zeros(3, dtype=torch.float64)
    if not (peak > noise and peak > med):
        return Highlight(False, zero3, zero3.clone(), peak=peak)
    thr = max(noise, med + frac * (peak - med))
    above = search & (g > thr)
    win = 24
    while True:
        a0, a1 = max(0, pi - win), min(h, pi + win + 1)
        b0, b1 = max(0, pj - win), min(w, pj + win + 1)
        comp_c = _flood(above[a0:a1, b0:b1], (pi - a0, pj - b0))
        open_edge = (a0 > 0 and bool(comp_c[0].any())) or (a1 < h and bool(comp_c[-1].any())) or \
                    (b0 > 0 and bool(comp_c[:, 0].any())) or (b1 < w and bool(comp_c[:, -1].any()))
        if not open_edge or win >= max(h, w):
            break
        win *= 4
    ii, jj = torch.nonzero(comp_c, as_tuple=True)
    ii, jj = ii + a0, jj + b0
    v = g[ii, jj]
    # local background: a plane fitted to a ring 2..4 px around the component (removes the bias a sloping
    # background, e.g. ambient light or a lit backdrop, would give the weighted centroid)
    crop = comp_c[None, None].to(torch.float32)
    k1 = torch.ones(1, 1, 5, 5)
    k2 = torch.ones(1, 1, 9, 9)
    near = F.conv2d(F.pad(crop, (4, 4, 4, 4)), k1, padding=2)[0, 0, 4:-4, 4:-4] > 0
    far = F.conv2d(F.pad(crop, (4, 4, 4, 4)), k2, padding=4)[0, 0, 4:-4, 4:-4] > 0
    ring = far & ~near & bmask[a0:a1, b0:b1] & ~(above[a0:a1, b0:b1])
    ri, rj = torch.nonzero(ring, as_tuple=True)
    base = torch.zeros_like(v)
    base_peak = med
    if ri.numel() >= 12:
        A = torch.stack([torch.ones_like(ri, dtype=torch.float64), (rj + b0 - pj).to(torch.float64),
                         (ri + a0 - pi).to(torch.float64)], -1)
        coef = torch.linalg.lstsq(A, g[ri + a0, rj + b0][:, None]).solution[:, 0]
        base = coef[0] + coef[1] * (jj - pj).to(torch.float64) + coef[2] * (ii - pi).to(torch.float64)
        base_peak = float(coef[0])
    else:
        base = torch.full_like(v, med)
    cut = frac * (peak - base_peak)
    wts = (torch.minimum(v, torch.full_like(v, sat)) - base - cut).clamp_min(0.0)
    if float(wts.sum()) <= 0:
        wts = torch.ones_like(v)
    uv = torch.stack([jj + j0, ii + i0], -1).to(torch.float64)
    _, x, _, r = ball.intersect(uv)
    wsum = wts.sum()
    mean_r = (wts[:, None] * r).sum(0)
    direction = mean_r / mean_r.norm()
    point = (wts[:, None] * x).sum(0) / wsum
    cen = (wts[:, None] * uv).sum(0) / wsum
    dev = 2 * torch.asin(((r - direction).norm(dim=-1) / 2).clamp(max=1))
    spread = float(torch.sqrt((wts * dev**2).sum() / wsum))
    n_above = int(above.sum())
    stray = (n_above - ii.numel()) / max(n_above, 1)
    frac_r = float(ball.radius_fraction(cen[None])[0])
    return Highlight(True, direction, point, (float(cen[0]), float(cen[1])), frac_r, peak, int(ii.numel()),
                     int((v >= sat).sum()), spread, float(stray))


# --------------------------------------------------------------------------------------------- LED directions
@dataclass
class LEDCalibration:
    """LED directions measured on a mirror ball.

    Attributes (N LEDs): ``directions (N, 3)`` float64 (rows of missing LEDs hold ``fallback`` directions or
    zeros), ``found (N,)`` bool, ``rim (N,)`` bool (highlight beyond ``rim_fraction`` of the radius),
    ``points (N, 3)`` ball surface points, ``highlights`` (per-LED :class:`Highlight`), ``names``, ``ball``.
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
        from .leds import nearest_neighbour_angles, resolvable_roughness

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
                    row["residual_deg"] = round(math.degrees(_angle(self.directions[k], nd)), 5)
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


def _angle(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.atan2(torch.linalg.cross(a, b, dim=-1).norm(dim=-1), (a * b).sum(-1)))


def led_directions(photos: Sequence[torch.Tensor], ball: MirrorBall, *, names: Sequence[str] | None = None,
                   saturation: float | None = None, frac: float = 0.1, rim_fraction: float = 0.9,
                   allow_missing: bool = False, fallback: torch.Tensor | None = None,
                   dark: torch.Tensor | None = None) -> LEDCalibration:
    """LED directions from one-light-at-a-time photos of a mirror ball (one photo per LED, in LED order).

    Args:
        photos: sequence of ``N`` linear images, all of the camera's size.
        ball: from :func:`find_ball` (or :meth:`MirrorBall.from_image_circle`).
        names: photo names for messages (default ``photo 0`` ...).
        saturation, frac: see :func:`highlight`.
        rim_fraction: highlights beyond this fraction of the radius are flagged ``rim``.
        allow_missing: return photos without a highlight as ``found = False`` instead of raising.
        fallback: ``(N, 3)`` approximate directions written into the rows of missing LEDs.
        dark: optional dark frame subtracted from every photo.

    Raises:
        CalibrationError: no photos, inconsistent sizes, saturated ball, or missing highlights (unless
            ``allow_missing``), each in one line naming the photos.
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
                raise CalibrationError(f"dark frame is {dk.shape[1]}x{dk.shape[0]} but {nm} is {g.shape[1]}x{g.shape[0]}")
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
    """
    from .leds import nearest_neighbour_angles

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
