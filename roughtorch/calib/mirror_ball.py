"""Mirror (chrome) ball: its geometry seen by a camera and finding it in a photo (paper §5.1).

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

The LED highlights seen on the ball are found by :mod:`roughtorch.calib.highlights`.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §5.1.
    * M. A. Fischler, R. C. Bolles. "Random Sample Consensus". Communications of the ACM 24(6), 1981 (RANSAC).
    * J. Canny. "A Computational Approach to Edge Detection". IEEE TPAMI 8(6), 1986 (non-maximum suppression).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..errors import CalibrationError
from ..statistics import luminance
from .camera import Camera, OrthographicCamera, pixel_grid

__all__ = [
    "MirrorBall",
    "find_ball",
    "to_gray",
]


def to_gray(image: torch.Tensor, name: str = "photo") -> torch.Tensor:
    """``(H, W)``, ``(C, H, W)`` or ``(1, C, H, W)`` linear image -> ``(H, W)`` float64 (Rec. 709 luminance
    for 3 channels, the mean otherwise).

    Examples:
        >>> to_gray(torch.ones(3, 8, 8)).shape, to_gray(torch.ones(3, 8, 8)).dtype
        (torch.Size([8, 8]), torch.float64)
    """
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

    Examples:
        >>> cam = OrthographicCamera(64, 64)
        >>> ball = MirrorBall.from_image_circle(cam, (31.5, 31.5), 20.0)
        >>> hit, x, n, r = ball.intersect(torch.tensor([[31.5, 31.5]], dtype=torch.float64))  # the ball's centre pixel
        >>> bool(hit), [round(v, 9) + 0.0 for v in r[0].tolist()]  # reflects straight back to the camera
        (True, [0.0, 0.0, 1.0])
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
    import kornia  # ~1 s import: on use (not at the import of every module that reaches this one)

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


def _ransac_circle(pts: torch.Tensor, dirs: torch.Tensor, iterations: int, gen: torch.Generator,
                   min_radius: float, max_radius: float) -> tuple[torch.Tensor, float] | None:
    """RANSAC over 3-point circles of the edge points ``pts (K, 2)`` with unit gradients ``dirs (K, 2)``.

    A hypothesis scores its inliers (within 1 px of the circle, gradient within ~25 deg of radial) per unit
    circumference; returns the best ``(centre (2,), radius)`` with radius in ``[min_radius, max_radius]``,
    or ``None``.
    """
    K = pts.shape[0]
    best = None
    for chunk in range(0, iterations, 500):
        m = min(500, iterations - chunk)
        tri = torch.randint(0, K, (m, 3), generator=gen)
        cen, r = _circle3(pts[tri])
        ok = torch.isfinite(r) & (r >= min_radius) & (r <= max_radius)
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
    return None if best is None else (best[1], best[2])


def _refine_circle(pts: torch.Tensor, dirs: torch.Tensor, cen: torch.Tensor, r: float
                   ) -> tuple[torch.Tensor, float]:
    """Huber-weighted Gauss-Newton refinement of ``(cu, cv, r)`` on radial edges near the circle."""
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
    return cen, r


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

    Examples:
        >>> from roughtorch.calib.synthetic import render_ball_photo
        >>> cam = OrthographicCamera(64, 64)
        >>> photo = render_ball_photo(cam, (0.1, -0.05, 0.0), 20 * cam.pixel_size, supersample=2)
        >>> ball = find_ball(photo, cam)
        >>> [round(v, 1) for v in ball.center_px], round(ball.radius_px, 1)  # truth (34.7, 33.1), 20 px
        ([34.7, 33.1], 20.0)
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
    best = _ransac_circle(pts, dirs, iterations, gen, min_radius_px, rmax)
    if best is None:
        raise CalibrationError(f"{name}: no mirror ball found (no circle of radius {min_radius_px:g}..{rmax:g} px)")
    cen, r = _refine_circle(pts, dirs, *best)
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
