"""Synthetic calibration photos with exact geometry (used by the calibration tests and benchmarks).

A perfect mirror ball (centre ``c``, radius ``R``, reflectance ``rho``, no Fresnel variation) seen by a
capture-spec camera: every pixel is integrated over ``supersample x supersample`` sub-pixel rays (box pixel
filter).  A ray hits the ball at ``x`` with normal ``n`` and reflects toward ``r = 2 (n . v) n - v``.

* :func:`render_ball_photo`: the ball against a bright backdrop (for
  :func:`~roughtorch.calib.mirror_ball.find_ball`), the ball reflecting a dim smooth environment.
* :func:`render_led_photo`: one LED, a disc of angular radius ``led_radius`` (radians, as seen from the ball
  centre for a distant LED, or of physical radius ``led_size`` at ``position``) with a linear soft edge of
  20 % of its radius; only a window around the analytic highlight is rendered (the rest is background);
  :func:`render_led_photos`: one such photo per LED of a layout.
* :func:`render_emitter_reflection`: the ball reflecting an emitter that shows an image, through a map from
  directions (or points and directions) to emitter pixel coordinates (LCD panel, dome), bilinear lookup;
  :func:`panel_hits` is such a map for a flat panel facing the ball.

References:
    * P. Debevec. "Rendering Synthetic Objects into Real Scenes". SIGGRAPH 1998 (mirrored-ball light probes).
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F

from .camera import Camera, OrthographicCamera, pixel_grid
from .mirror_ball import MirrorBall

__all__ = ["render_ball_photo", "render_led_photo", "render_emitter_reflection", "ball_hits", "panel_hits", "render_led_photos",
           "centred_ball", "ball_panel_hits"]


def _sub_offsets(s: int) -> torch.Tensor:
    o = (torch.arange(s, dtype=torch.float64) + 0.5) / s - 0.5
    oy, ox = torch.meshgrid(o, o, indexing="ij")
    return torch.stack([ox.flatten(), oy.flatten()], -1)  # (s*s, 2)


def centred_ball(size: int, radius_px: float) -> MirrorBall:
    """The mirror ball of a ``size x size`` orthographic view (:class:`~roughtorch.calib.camera.OrthographicCamera`
    defaults: looking along ``-z``), its image circle centred, ``radius_px`` pixels in radius.

    Examples:
        >>> ball = centred_ball(96, 40.0)
        >>> ball.camera.width, round(ball.radius / ball.camera.pixel_size, 9), ball.center.tolist()
        (96, 40.0, [0.0, 0.0, 0.0])
    """
    c = (size - 1) / 2.0
    return MirrorBall.from_image_circle(OrthographicCamera(size, size), (c, c), radius_px)


def ball_hits(camera: Camera, uv: torch.Tensor, center, radius: float):
    """Ray-sphere hits at pixel coordinates ``uv (..., 2)``: ``(hit, x, n, r)`` (independent of mirror_ball).

    Examples:
        >>> from roughtorch.calib.camera import OrthographicCamera
        >>> cam = OrthographicCamera(32, 32)
        >>> uv = torch.tensor([[15.5, 15.5], [0.0, 0.0]], dtype=torch.float64)
        >>> hit, x, n, r = ball_hits(cam, uv, (0.0, 0.0, 0.0), 10.0)
        >>> hit.tolist(), [round(v, 9) + 0.0 for v in r[0].tolist()]  # the centre pixel reflects back along +z
        ([True, True], [0.0, 0.0, 1.0])
    """
    c = torch.as_tensor(center, dtype=torch.float64)
    o, d = camera.pixel_to_ray(uv)
    oc = o - c
    b = (d * oc).sum(-1)
    disc = b * b - (oc * oc).sum(-1) + radius * radius
    hit = disc >= 0
    s = -b - torch.sqrt(disc.clamp_min(0))
    x = o + s[..., None] * d
    n = (x - c) / radius
    r = d - 2 * (d * n).sum(-1, keepdim=True) * n
    return hit, x, n, r


def render_ball_photo(camera: Camera, center, radius: float, *, backdrop: float = 1.0, rho: float = 0.8,
                      environment: Callable[[torch.Tensor], torch.Tensor] | None = None, supersample: int = 4,
                      noise: float = 0.0, seed: int = 0) -> torch.Tensor:
    """``(H, W)`` float64 photo of the ball against a uniform ``backdrop``; inside, ``rho * environment(r)``
    (default ``0.15 + 0.1 * r_y``).

    Examples:
        >>> cam = OrthographicCamera(32, 32)
        >>> photo = render_ball_photo(cam, (0.0, 0.0, 0.0), 10 * cam.pixel_size, supersample=2)
        >>> tuple(photo.shape), photo[0, 0].item()  # the backdrop off the ball
        ((32, 32), 1.0)
        >>> round(photo[16, 16].item(), 4)  # rho (0.15 + 0.1 r_y) on the ball, r_y = -0.1 at this pixel
        0.112
    """
    env = environment or (lambda r: 0.15 + 0.1 * r[..., 1])
    H, W = camera.height, camera.width
    uv = pixel_grid(H, W, dtype=torch.float64)
    out = torch.zeros(H, W, dtype=torch.float64)
    for off in _sub_offsets(supersample):
        hit, _, _, r = ball_hits(camera, uv + off, center, radius)
        out += torch.where(hit, rho * env(r), torch.full_like(out, backdrop))
    out /= supersample * supersample
    if noise > 0:
        out += noise * torch.randn(H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    return out


def _highlight_pixel(camera: Camera, center: torch.Tensor, radius: float, w: torch.Tensor) -> torch.Tensor:
    if isinstance(camera, OrthographicCamera):
        n = w + camera.view
        n = n / n.norm()
        return camera.project((center + radius * n)[None])[0]
    v = camera.center - center
    v = v / v.norm()
    for _ in range(40):
        n = (w + v) / (w + v).norm()
        v = camera.center - (center + radius * n)
        v = v / v.norm()
    return camera.project((center + radius * n)[None])[0]


def render_led_photo(camera: Camera, center, radius: float, *, direction=None, position=None,
                     led_radius: float = math.radians(0.5), led_size: float | None = None, radiance: float = 1.0,
                     rho: float = 0.8, background: float = 0.0, supersample: int = 6, noise: float = 0.0,
                     saturation: float | None = None, seed: int = 0) -> torch.Tensor:
    """``(H, W)`` float64 photo of the ball lit by one LED (a distant ``direction`` or a ``position``).

    The LED is a disc of angular radius ``led_radius`` (distant LED) or of physical radius ``led_size`` at
    ``position`` (its angular radius then varies over the ball), with a 20 % linear soft edge.  Pixel values:
    ``background + rho * radiance * coverage``, plus Gaussian ``noise``, clipped at ``saturation``.

    Examples:
        >>> cam = OrthographicCamera(32, 32)
        >>> photo = render_led_photo(cam, (0.0, 0.0, 0.0), 12 * cam.pixel_size, direction=(0.0, 0.0, 1.0),
        ...                          led_radius=math.radians(10.0))
        >>> round(photo.max().item(), 4), int((photo > 0).sum())  # rho * the LED's pixel coverage (< 1); pixels lit
        (0.6722, 12)
    """
    c = torch.as_tensor(center, dtype=torch.float64)
    H, W = camera.height, camera.width
    out = torch.full((H, W), float(background), dtype=torch.float64)
    if position is not None:
        P = torch.as_tensor(position, dtype=torch.float64)
        w0 = (P - c) / (P - c).norm()
        size = led_size if led_size is not None else led_radius * float((P - c).norm())
    else:
        P = None
        w0 = torch.as_tensor(direction, dtype=torch.float64)
        w0 = w0 / w0.norm()
        size = None
    uv0 = _highlight_pixel(camera, c, radius, w0)
    # window: generous bound on the highlight's extent (tangential stretch 1 / (2 cos theta) near the rim)
    hit, _, n0, _ = ball_hits(camera, uv0[None], c, radius)
    rp = radius / (camera.pixel_size if isinstance(camera, OrthographicCamera) else 1.0)
    if not isinstance(camera, OrthographicCamera):
        rp = float(camera.K[0, 0]) * radius / float((camera.center - c).norm())
    _, d = camera.pixel_to_ray(uv0[None])
    cos_t = max(float(-(n0[0] * d[0]).sum()), 0.05) if bool(hit[0]) else 0.05
    ang = led_radius if size is None else size / float((P - c).norm())
    win = int(math.ceil(4 + 2.5 * rp * ang / cos_t))
    u0, v0 = int(round(float(uv0[0]))), int(round(float(uv0[1])))
    i0, i1 = max(0, v0 - win), min(H, v0 + win + 1)
    j0, j1 = max(0, u0 - win), min(W, u0 + win + 1)
    if i0 < i1 and j0 < j1:
        uv = pixel_grid(H, W, dtype=torch.float64)[i0:i1, j0:j1]
        acc = torch.zeros(i1 - i0, j1 - j0, dtype=torch.float64)
        for off in _sub_offsets(supersample):
            hit, x, _, r = ball_hits(camera, uv + off, c, radius)
            if P is None:
                wdir, a = w0, led_radius
                cosang = (r * wdir).sum(-1)
                a_t = torch.full_like(cosang, a)
            else:
                dv = P - x
                dist = dv.norm(dim=-1)
                cosang = (r * dv).sum(-1) / dist
                a_t = size / dist
            theta = torch.acos(cosang.clamp(-1, 1))
            cov = ((a_t - theta) / (0.2 * a_t) + 0.5).clamp(0, 1)
            acc += torch.where(hit, cov, torch.zeros_like(cov))
        out[i0:i1, j0:j1] += rho * radiance * acc / supersample**2
    if noise > 0:
        out = out + noise * torch.randn(H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    if saturation is not None:
        out = out.clamp(max=saturation)
    return out



def render_led_photos(ball, directions, **options) -> list[torch.Tensor]:
    """One :func:`render_led_photo` per distant LED ``directions (N, 3)`` (any length), of a ball given as a
    :class:`~roughtorch.calib.mirror_ball.MirrorBall` (its ``camera``, ``center``, ``radius``); ``options`` are
    :func:`render_led_photo`'s.

    Examples:
        >>> from roughtorch.calib.mirror_ball import MirrorBall
        >>> ball = MirrorBall.from_image_circle(OrthographicCamera(32, 32), (15.5, 15.5), 12.0)
        >>> photos = render_led_photos(ball, [[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]], led_radius=math.radians(10.0))
        >>> len(photos), tuple(photos[0].shape), [round(float(p.max()), 3) for p in photos]  # one highlight each
        (2, (32, 32), [0.672, 0.764])
    """
    return [render_led_photo(ball.camera, ball.center, ball.radius, direction=d, **options)
            for d in torch.as_tensor(directions, dtype=torch.float64)]

def ball_panel_hits(size: int = 40, radius_px: float = 17.0) -> tuple[MirrorBall, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A :func:`centred_ball` and, for each of its pixels, where the mirror reflection meets the default
    :func:`panel_hits` panel: ``(ball, hit (H, W), q (H, W, 2) exact emitter coordinates, ok (H, W))``.

    Example:
        >>> ball, hit, q, ok = ball_panel_hits()
        >>> q.shape, bool((hit & ok).any())
        (torch.Size([40, 40, 2]), True)
    """
    ball = centred_ball(size, radius_px)
    hit, x, _, r = ball.intersect(pixel_grid(size, size, dtype=torch.float64))
    q, ok = panel_hits(x, r)
    return ball, hit, q, ok


def panel_hits(x: torch.Tensor, r: torch.Tensor, width: int = 32, height: int = 20, distance: float = 2.0,
               pixel_size: float = 0.2) -> tuple[torch.Tensor, torch.Tensor]:
    """Where reflected rays (points ``x``, directions ``r``, ``(..., 3)``) meet a flat ``width x height`` panel
    in the plane ``z = distance``, centred on the ``z`` axis with its rows along ``-y`` (``pixel_size`` stage
    units per pixel): ``(uv (..., 2)`` emitter pixel coordinates, ``valid (...)`` rays that hit it ahead).

    Examples:
        >>> x = torch.zeros(2, 3, dtype=torch.float64)
        >>> r = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> uv, valid = panel_hits(x, r)  # straight up: the panel's centre; 36.9 deg off: 7.5 pixels right
        >>> uv.tolist(), valid.tolist()
        ([[15.5, 9.5], [23.0, 9.5]], [True, True])
    """
    cu, cv = (width - 1) / 2.0, (height - 1) / 2.0
    lam = (distance - x[..., 2]) / r[..., 2].clamp_min(1e-9)
    p = x + lam[..., None] * r
    uv = torch.stack([p[..., 0] / pixel_size + cu, cv - p[..., 1] / pixel_size], -1)
    return uv, (lam > 0) & ((uv[..., 0] - cu).abs() < width / 2) & ((uv[..., 1] - cv).abs() < height / 2)


def render_emitter_reflection(camera: Camera, center, radius: float, emitter_image: torch.Tensor,
                              to_emitter: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
                              *, rho: float = 0.8, supersample: int = 2, background: float = 0.0) -> torch.Tensor:
    """``(H, W)`` photo of the ball reflecting an emitter showing ``emitter_image (He, We)`` (linear radiance).

    ``to_emitter(points (..., 3), directions (..., 3)) -> (uv_e (..., 2), valid (...))`` maps a reflected ray
    to emitter pixel coordinates (``u`` column, ``v`` row, pixel centres at integers); the image is looked up
    bilinearly.

    Examples:
        >>> cam = OrthographicCamera(16, 16)
        >>> def dome(x, r):  # a distant emitter of 8x8 pixels indexed by the reflected direction's x and y
        ...     uv = torch.stack([(r[..., 0] + 1) * 3.5, (1 - r[..., 1]) * 3.5], -1)
        ...     return uv, torch.ones_like(r[..., 0], dtype=torch.bool)
        >>> white = torch.ones(8, 8, dtype=torch.float64)
        >>> photo = render_emitter_reflection(cam, (0.0, 0.0, 0.0), 6 * cam.pixel_size, white, dome)
        >>> round(photo[8, 8].item(), 6), photo[0, 0].item()  # rho on the ball, the background off it
        (0.8, 0.0)
    """
    c = torch.as_tensor(center, dtype=torch.float64)
    He, We = emitter_image.shape[-2:]
    img = emitter_image.to(torch.float64).reshape(1, 1, He, We)
    H, W = camera.height, camera.width
    uv = pixel_grid(H, W, dtype=torch.float64)
    out = torch.zeros(H, W, dtype=torch.float64)
    for off in _sub_offsets(supersample):
        hit, x, _, r = ball_hits(camera, uv + off, c, radius)
        ue, valid = to_emitter(x, r)
        g = torch.stack([2 * ue[..., 0] / (We - 1) - 1, 2 * ue[..., 1] / (He - 1) - 1], -1)
        g = torch.where(torch.isfinite(g), g, torch.full_like(g, 3.0))
        val = F.grid_sample(img, g[None], mode="bilinear", align_corners=True, padding_mode="zeros")[0, 0]
        out += torch.where(hit & valid, rho * val, torch.full_like(val, background))
    return out / supersample**2
