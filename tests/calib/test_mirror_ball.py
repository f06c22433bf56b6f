"""Tests of roughtorch.calib.mirror_ball on synthetic photos with exact geometry (roughtorch.calib.synthetic).

Scenes: 512x512 photos, ball radius ~200 px (the size of the hidden 1024^2 benchmark's ball, so the pixel
accuracy needed is the same; scripts/bench_calib_leds.py runs the 1024^2 case), LEDs 1 degree across,
box-filtered pixels (6x6 sub-samples), Gaussian noise.  Acceptance: LED directions within 0.2 deg
median and 0.5 deg worst for highlights inside 0.9 of the ball's radius; grazing ones are flagged ``rim``.
"""
from __future__ import annotations

import math

import pytest
import torch

from roughtorch.calib.camera import OrthographicCamera, PinholeCamera, camera_axis
from roughtorch.calib.highlights import (
    highlight,
    label_highlights,
    led_directions,
    triangulate_leds,
)
from roughtorch.calib.leds import geodesic_layout
from roughtorch.calib.mirror_ball import MirrorBall, find_ball
from roughtorch.calib.synthetic import render_ball_photo, render_led_photo
from roughtorch.errors import CalibrationError

N = 512


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These are many small tensor ops: one intra-op thread is several times faster on a busy 2-core runner."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _deg(a, b):
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    return torch.rad2deg(torch.atan2(torch.linalg.cross(a, b, dim=-1).norm(dim=-1), (a * b).sum(-1)))


@pytest.fixture(scope="module")
def ortho():
    cam = OrthographicCamera(N, N, view=[0.1, -0.2, 1.0], up=[0, 1, 0])
    c = (0.03 * cam.right - 0.02 * cam.up).clone()
    R = 200.3 * cam.pixel_size
    return cam, c, R


@pytest.fixture(scope="module")
def pinhole():
    f = 2400.0
    # camera on +z looking at the origin (stage -> camera: flip y and z), 12 units away; mild barrel distortion
    cam = PinholeCamera(N, N, [[f, 0, 255.7], [0, f * 1.001, 256.2], [0, 0, 1]], distortion=[-0.08, 0.02, 1e-4, -2e-4],
                        R=[[1, 0, 0], [0, -1, 0], [0, 0, -1]], t=[0.01, 0.0, 12.0])
    return cam, torch.tensor([0.02, -0.03, 0.01], dtype=torch.float64), 1.0


@pytest.fixture(scope="module")
def pinhole_ball(pinhole):
    cam, c, R = pinhole
    img = render_ball_photo(cam, c, R, supersample=2, noise=0.002)
    return img, find_ball(img, cam, ball_radius=1.0)


def _visible_layout(cam, n=150):
    L = geodesic_layout(n)
    keep = (L.directions @ camera_axis(cam)) > -0.75  # LEDs hidden behind the ball are not photographed
    return L.directions[keep]


# ------------------------------------------------------------------------------------------------- find_ball
def test_find_ball_orthographic(ortho):
    cam, c, R = ortho
    img = render_ball_photo(cam, c, R, supersample=3, noise=0.002)
    ball = find_ball(img, cam)
    assert abs(ball.radius_px - 200.3) < 0.1
    uv = cam.project(c[None])[0]
    assert (torch.tensor(ball.center_px) - uv).norm() < 0.1
    assert (ball.center - c).norm() < 0.1 * cam.pixel_size and ball.coverage > 0.95 and ball.residual_px < 0.2
    # RGB and batched input give the same ball
    ball3 = find_ball(img[None].expand(3, -1, -1)[None], cam)
    assert abs(ball3.radius_px - ball.radius_px) < 1e-6


def test_find_ball_pinhole(pinhole, pinhole_ball):
    cam, c, R = pinhole
    img, ball = pinhole_ball
    # the cone is fitted, so the centre is exact up to edge noise: compare directions from the camera
    d_true = (c - cam.center) / (c - cam.center).norm()
    d_est = (ball.center - cam.center) / (ball.center - cam.center).norm()
    # measured 0.00021 deg and 1.5e-5 relative distance (seeded edge noise): bounds at ~5x
    assert float(_deg(d_true, d_est)) < 0.001 and abs(float((ball.center - cam.center).norm()) / float(
        (c - cam.center).norm()) - 1) < 1e-4


def test_find_ball_errors(ortho):
    cam, c, R = ortho
    flat = torch.full((N, N), 0.5, dtype=torch.float64) + 0.001 * torch.randn(N, N, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    with pytest.raises(CalibrationError, match="no mirror ball found"):
        find_ball(flat, cam)
    # a square is not a ball
    sq = torch.zeros(N, N, dtype=torch.float64)
    sq[100:400, 100:400] = 1
    with pytest.raises(CalibrationError, match="no mirror ball found"):
        find_ball(sq, cam)
    with pytest.raises(CalibrationError, match="camera is 512x512"):
        find_ball(torch.zeros(64, 64), cam)
    with pytest.raises(CalibrationError, match="NaN"):
        find_ball(torch.full((N, N), float("nan")), cam)


# -------------------------------------------------------------------------------------------- LED directions
def _check(cal, truth, median, worst):
    """The acceptance (module docstring: 0.2 deg median, 0.5 deg worst inside 0.9 of the radius) and the
    test's own bounds, ~2-3x what it measures (seeded noise)."""
    err = _deg(cal.directions, truth)
    inner = ~cal.rim
    assert inner.sum() > 0.7 * len(truth)
    assert float(err[inner].median()) < min(0.2, median), float(err[inner].median())
    assert float(err[inner].max()) < min(0.5, worst), float(err[inner].max())
    return err


def test_led_directions_orthographic(ortho):
    cam, c, R = ortho
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), R / cam.pixel_size)
    truth = _visible_layout(cam)
    photos = [render_led_photo(cam, c, R, direction=d, noise=1e-3, seed=k) for k, d in enumerate(truth)]
    cal = led_directions(photos, ball)
    _check(cal, truth, median=0.06, worst=0.35)  # measured 0.026 deg median, 0.17 deg worst
    assert cal.rim.any()  # the layout has grazing LEDs; they are flagged, not judged
    rep = cal.report(nominal=truth)
    assert rep["count"] == len(truth) and rep["missing"] == [] and "resolvable_roughness" in rep
    assert rep["residual_deg"]["max"] < 0.5 and len(rep["rim"]) == int(cal.rim.sum())


def test_led_directions_pinhole(pinhole, pinhole_ball):
    cam, c, R = pinhole
    _, ball = pinhole_ball
    truth = _visible_layout(cam, 50)
    photos = [render_led_photo(cam, c, R, direction=d, noise=1e-3, seed=k, supersample=3)
              for k, d in enumerate(truth)]
    _check(led_directions(photos, ball), truth, median=0.06, worst=0.25)  # measured 0.023 / 0.10 deg


def test_saturated_highlights(ortho):
    cam, c, R = ortho
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), R / cam.pixel_size)
    truth = _visible_layout(cam, 40)
    truth = truth[(truth @ cam.view) > 0.3]
    photos = [render_led_photo(cam, c, R, direction=d, radiance=20.0, saturation=1.0, noise=1e-3, seed=k)
              for k, d in enumerate(truth)]
    cal = led_directions(photos, ball)
    assert all(h.saturated > 0 for h in cal.highlights)
    _check(cal, truth, median=0.16, worst=0.3)  # measured 0.080 / 0.13 deg (clipped plateaus)
    # explicit saturation level gives the same
    cal2 = led_directions(photos, ball, saturation=1.0)
    assert float(_deg(cal.directions, cal2.directions).max()) < 1e-9


def test_label_highlights_all_lit(ortho):
    cam, c, R = ortho
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), R / cam.pixel_size)
    truth = _visible_layout(cam, 60)
    truth = truth[(truth @ cam.view) > -0.3]
    photo = sum(render_led_photo(cam, c, R, direction=d) for d in truth)
    photo = photo + 1e-3 * torch.randn(N, N, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    # approximate layout: each direction perturbed by ~2 degrees
    g = torch.Generator().manual_seed(2)
    approx = truth + 0.035 * torch.randn(truth.shape, generator=g, dtype=torch.float64)
    cal = label_highlights(photo, ball, approx)
    _check(cal, truth, median=0.06, worst=0.12)  # measured 0.022 / 0.047 deg


def test_parallax_two_ball_positions():
    cam = OrthographicCamera(N, N, view=[0, 0, 1], up=[0, 1, 0])
    R = 180 * cam.pixel_size
    D = 8.0  # LEDs at 8 stage units (ball radius ~0.7): parallax of several degrees
    L = _visible_layout(cam, 50)
    L = L[(L @ cam.view) > -0.3]
    pos = D * L
    cals = []
    for shift in (-0.15, 0.15):
        c = torch.tensor([shift, 0.05 * shift, 0.0], dtype=torch.float64)
        ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), R / cam.pixel_size)
        photos = [render_led_photo(cam, c, R, position=p, led_size=D * math.radians(0.5), noise=5e-4, seed=k)
                  for k, p in enumerate(pos)]
        cals.append(led_directions(photos, ball))
    single = _deg(cals[0].directions, L)
    assert float(single.max()) > 1.0  # parallax is large without triangulation
    dirs, p, miss = triangulate_leds(cals[0], cals[1])
    err = _deg(dirs, L)
    inner = ~(cals[0].rim | cals[1].rim)
    assert float(err[inner].median()) < 0.2 and float(err[inner].max()) < 0.5  # acceptance
    # measured 0.026 deg median, 0.10 deg worst, rays 0.0096 apart at most: bounds at ~2.5x
    assert float(err[inner].median()) < 0.06 and float(err[inner].max()) < 0.25
    assert float(miss[inner].max()) < 0.025
    with pytest.raises(CalibrationError, match="LEDs"):
        cals[1].found[0] = False
        triangulate_leds(cals[0], cals[1])


# ---------------------------------------------------------------------------------------------------- errors
def test_led_errors(ortho):
    cam, c, R = ortho
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), R / cam.pixel_size)
    d = torch.tensor([0.2, 0.3, 0.9], dtype=torch.float64)
    good = render_led_photo(cam, c, R, direction=d, noise=1e-3)
    dark = 1e-3 * torch.randn(N, N, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    with pytest.raises(CalibrationError, match=r"1 of 2 LEDs have no highlight on the ball: 1 \(b.exr\)"):
        led_directions([good, dark], ball, names=["a.exr", "b.exr"])
    cal = led_directions([good, dark], ball, allow_missing=True, fallback=torch.stack([d, d]))
    assert cal.found.tolist() == [True, False] and cal.report()["missing"] == [1]
    torch.testing.assert_close(cal.directions[1], d / d.norm())
    with pytest.raises(CalibrationError, match="inconsistent sizes"):
        led_directions([good, torch.zeros(256, 256)], ball, names=["a", "b"])
    with pytest.raises(CalibrationError, match="saturated"):
        led_directions([torch.ones(N, N)], ball)
    with pytest.raises(CalibrationError, match="no LED photos"):
        led_directions([], ball)
    with pytest.raises(CalibrationError, match="camera is"):
        highlight(torch.zeros(N, N - 1), ball)
    with pytest.raises(CalibrationError, match="positive"):
        MirrorBall.from_image_circle(cam, (10, 10), -1)
    with pytest.raises(CalibrationError, match="fallback"):
        led_directions([good, dark], ball, allow_missing=True, fallback=torch.zeros(3, 3))


def test_dark_frame_subtraction(ortho):
    cam, c, R = ortho
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), R / cam.pixel_size)
    d = torch.tensor([-0.3, 0.1, 0.8], dtype=torch.float64)
    glow = 0.3 * torch.exp(-((torch.arange(N, dtype=torch.float64)[:, None] - 200) ** 2) / 2e3).expand(N, N)
    photo = render_led_photo(cam, c, R, direction=d, radiance=0.5) + glow
    cal = led_directions([photo], ball, dark=glow)
    assert float(_deg(cal.directions[0], d / d.norm())) < 0.05  # measured 0.018 deg
