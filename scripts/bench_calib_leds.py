"""Benchmark: LED directions from simulated 1024x1024 mirror-ball OLAT photos (the acceptance case).

Scene: ball radius ~200 px, LEDs 1 degree across (soft-edged discs), an irregular ~150-LED layout (a
Fibonacci sphere with every LED displaced by up to ~3 degrees), box-filtered pixels, Gaussian noise, and a
ball photo against a backdrop for :func:`find_ball`.  Reports the median / worst angular error of LEDs whose
highlight lies inside 0.9 of the ball radius (target: 0.2 / 0.5 degrees), the grazing ones separately, and
timings.  Usage: ``python scripts/bench_calib_leds.py [--pinhole] [--size 1024] [--threads 1]``.
"""
from __future__ import annotations

import argparse
import math
import time

import torch

from roughtorch.calib.angles import angle_between
from roughtorch.calib.camera import OrthographicCamera, PinholeCamera, camera_axis
from roughtorch.calib.highlights import led_directions
from roughtorch.calib.leds import fibonacci_directions
from roughtorch.calib.mirror_ball import find_ball
from roughtorch.calib.synthetic import render_ball_photo, render_led_photo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--radius-px", type=float, default=200.0)
    ap.add_argument("--pinhole", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--noise", type=float, default=1e-3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    N = args.size
    if args.pinhole:
        dist = 12.0
        f = args.radius_px * dist  # ball radius 1 at 12 units: tan(alpha) ~ 1/12
        cam = PinholeCamera(N, N, [[f, 0, N / 2 - 0.3], [0, f, N / 2 + 0.2], [0, 0, 1]],
                            distortion=[-0.05, 0.01, 0, 0], R=[[1, 0, 0], [0, -1, 0], [0, 0, -1]], t=[0, 0, dist])
        c, R = torch.tensor([0.03, -0.02, 0.0], dtype=torch.float64), 1.0
    else:
        cam = OrthographicCamera(N, N, [0.05, -0.1, 1.0], [0, 1, 0])
        c, R = (0.013 * cam.right - 0.021 * cam.up).clone(), args.radius_px * cam.pixel_size
    g = torch.Generator().manual_seed(1)
    L = fibonacci_directions(160)
    L = L + 0.05 * torch.randn(L.shape, generator=g, dtype=torch.float64)
    L = L / L.norm(dim=-1, keepdim=True)
    L = L[(L @ camera_axis(cam)) > -0.8]  # LEDs behind the ball are not photographed

    t0 = time.perf_counter()
    img = render_ball_photo(cam, c, R, supersample=2, noise=2 * args.noise)
    photos = [render_led_photo(cam, c, R, direction=d, led_radius=math.radians(0.5), noise=args.noise, seed=k)
              for k, d in enumerate(L)]
    t1 = time.perf_counter()
    ball = find_ball(img, cam, ball_radius=1.0 if args.pinhole else None)
    t2 = time.perf_counter()
    cal = led_directions(photos, ball)
    t3 = time.perf_counter()
    err = torch.rad2deg(angle_between(cal.directions, L))
    inner = ~cal.rim
    print(f"camera {'pinhole' if args.pinhole else 'orthographic'} {N}x{N}, ball radius {ball.radius_px:.2f} px "
          f"(edge residual {ball.residual_px:.3f} px), {len(L)} LEDs ({int(inner.sum())} inner, "
          f"{int((~inner).sum())} beyond 0.9 radius)")
    print(f"inner LEDs: median {float(err[inner].median()):.4f} deg, worst {float(err[inner].max()):.4f} deg "
          f"(target 0.2 / 0.5)")
    if (~inner).any():
        print(f"grazing LEDs (reported, not judged): median {float(err[~inner].median()):.4f} deg, "
              f"worst {float(err[~inner].max()):.4f} deg")
    print(f"time: render {t1 - t0:.1f} s, find_ball {t2 - t1:.2f} s, led_directions {t3 - t2:.2f} s "
          f"({1000 * (t3 - t2) / len(L):.1f} ms per photo)")


if __name__ == "__main__":
    main()
