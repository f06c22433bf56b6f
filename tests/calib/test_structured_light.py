"""Tests of roughtorch.calib.structured_light on a synthetic LCD panel and a dome seen in a mirror ball.

Scene: orthographic 256x256 camera, ball radius 110 px (~0.86 stage units), an LCD of 320x200 pixels, flat,
tilted, 2.5 units from the object (strong parallax: up to ~20 degrees between the ball's surface points),
shown through a gamma-2.2 response with a 2 % black level; photos integrate 2x2 sub-pixel rays plus noise.
Acceptance: direction maps within 0.2 deg median; the tests also hold the measured accuracy (0.0015 deg
median with the plane model, 0.004 deg for the dome) to ~2-3x.
"""
from __future__ import annotations

import json

import pytest
import torch

from roughtorch.calib.camera import OrthographicCamera, pixel_grid
from roughtorch.calib.mirror_ball import MirrorBall
from roughtorch.calib.structured_light import (
    StructuredLightSequence,
    decode,
    direction_map,
    display_values,
    emitter_image,
    load_direction_map,
    radiance_from_display,
    save_direction_map,
    structured_light_sequence,
)
from roughtorch.calib.synthetic import render_emitter_reflection
from roughtorch.errors import CalibrationError, ChoiceError

We, He = 320, 200
GAMMA, BLACK = 2.2, 0.02


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _deg(a, b):
    return torch.rad2deg(torch.atan2(torch.linalg.cross(a, b, dim=-1).norm(dim=-1), (a * b).sum(-1)))


class LCD:
    def __init__(self):
        ctr = torch.tensor([0.3, 0.2, 2.5], dtype=torch.float64)
        ex = torch.tensor([1.0, 0, 0.15], dtype=torch.float64)
        ey = torch.tensor([0, -1.0, 0.1], dtype=torch.float64)
        self.ex = ex / ex.norm() * (4.0 / We)
        self.ey = ey / ey.norm() * (2.5 / He)
        self.P0 = ctr - self.ex * (We - 1) / 2 - self.ey * (He - 1) / 2
        n = torch.linalg.cross(self.ex, self.ey)
        self.n = n / n.norm()
        G = torch.stack([torch.stack([self.ex @ self.ex, self.ex @ self.ey]),
                         torch.stack([self.ex @ self.ey, self.ey @ self.ey])])
        self.Ginv = torch.linalg.inv(G)

    def __call__(self, x, r):
        den = (r * self.n).sum(-1)
        den = torch.where(den.abs() < 1e-12, torch.full_like(den, 1e-12), den)
        lam = ((self.P0 - x) * self.n).sum(-1) / den
        dP = x + lam[..., None] * r - self.P0
        uv = torch.stack([(dP * self.ex).sum(-1), (dP * self.ey).sum(-1)], -1) @ self.Ginv.T
        ok = (lam > 0) & (uv[..., 0] > -0.5) & (uv[..., 0] < We - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < He - 0.5)
        return uv, ok

    def truth(self):
        jj, ii = torch.meshgrid(torch.arange(We, dtype=torch.float64), torch.arange(He, dtype=torch.float64),
                                indexing="xy")
        P = self.P0 + jj[..., None] * self.ex + ii[..., None] * self.ey
        return P / P.norm(dim=-1, keepdim=True)


def _photos(cam, c, R, seq, to_emitter, noise=1e-3):
    out = []
    for k, img in enumerate(seq.images()):
        L = radiance_from_display(display_values(img, GAMMA, BLACK), GAMMA, BLACK)
        ph = render_emitter_reflection(cam, c, R, L, to_emitter, supersample=2)
        out.append(ph + noise * torch.randn(ph.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(k)))
    return out


@pytest.fixture(scope="module")
def scene():
    cam = OrthographicCamera(256, 256, [0, 0, 1], [0, 1, 0])
    c = torch.tensor([0.01, -0.02, 0.0], dtype=torch.float64)
    R = 110 * cam.pixel_size
    lcd = LCD()
    seq = structured_light_sequence(We, He, period=32)
    photos = _photos(cam, c, R, seq, lcd)
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), 110)
    return cam, c, R, lcd, seq, photos, ball


def test_sequence_images_and_roundtrip():
    seq = structured_light_sequence(100, 37, period=8, steps=3)
    imgs = seq.images()
    assert imgs.shape == (len(seq.names), 37, 100) and float(imgs.min()) >= 0 and float(imgs.max()) <= 1
    assert seq.bits == {"u": 5, "v": 4}  # ceil(log2(#half periods)): 25 and 10 codes
    # Gray code: neighbouring half-period stripes differ in exactly one bit
    bits = torch.stack([seq.image(f"u:gray:{k}")[0] for k in range(5)])
    codes = [tuple(bits[:, j].tolist()) for j in range(0, 100, 4)]
    assert all(sum(a != b for a, b in zip(c1, c2)) == 1 for c1, c2 in zip(codes, codes[1:]))
    torch.testing.assert_close(seq.image("u:gray:2") + seq.image("u:grayinv:2"), torch.ones(37, 100, dtype=torch.float64))
    d = json.loads(json.dumps(seq.to_dict()))
    assert StructuredLightSequence.from_dict(d).names == seq.names
    with pytest.raises(CalibrationError, match="format"):
        StructuredLightSequence.from_dict({**d, "format": "x"})
    with pytest.raises(CalibrationError, match="steps"):
        structured_light_sequence(10, 10, steps=2)
    with pytest.raises(CalibrationError, match="period"):
        structured_light_sequence(10, 10, period=2)


def test_display_response_roundtrip():
    e = torch.linspace(0, 1, 11, dtype=torch.float64)
    d = display_values(e, GAMMA, BLACK)
    torch.testing.assert_close(radiance_from_display(d, GAMMA, BLACK) - BLACK, (1 - BLACK) * e)
    with pytest.raises(CalibrationError, match="black"):
        display_values(e, 2.2, 1.0)
    with pytest.raises(CalibrationError, match="gamma"):
        radiance_from_display(e, 0.0, 0.0)


def test_decode_accuracy(scene):
    cam, c, R, lcd, seq, photos, ball = scene
    q, valid, stats = decode(photos, seq, ball)
    _, x, _, r = ball.intersect(pixel_grid(256, 256, dtype=torch.float64))
    qt, ok = lcd(x, r)
    assert stats["valid_pixels"] > 3000 and bool((ok | ~valid).all())
    err = (q - qt)[valid].norm(dim=-1)
    # emitter pixels; measured 0.012 median, 0.047 max (seeded noise): bounds at ~2x that
    assert float(err.median()) < 0.025 and float(err.max()) < 0.1


def test_direction_map_plane(scene, tmp_path):
    cam, c, R, lcd, seq, photos, ball = scene
    q, valid, stats = decode(photos, seq, ball)
    dm = direction_map(ball, q, valid, (We, He), geometry="plane", stats=stats)
    assert dm.directions.shape == (He, We, 3) and dm.valid.float().mean() > 0.8
    err = _deg(dm.directions, lcd.truth())[dm.valid]
    assert float(err.median()) < 0.2 and float(err.max()) < 0.5, (float(err.median()), float(err.max()))  # acceptance
    # measured 0.0015 deg median, 0.0020 deg max (the module's plane model is exact; this is decoding noise)
    assert float(err.median()) < 0.005 and float(err.max()) < 0.01, (float(err.median()), float(err.max()))
    # coverage against the true map on the same mask
    from roughtorch.calib.structured_light import _coverage

    sr, deg = _coverage(torch.where(dm.valid[..., None], lcd.truth(), torch.zeros(He, We, 3, dtype=torch.float64)),
                        dm.valid, dm.axis)
    assert dm.coverage_sr == pytest.approx(sr, rel=0.01) and dm.coverage_deg == pytest.approx(deg, abs=0.1)
    assert 15 < dm.coverage_deg < 25
    # the ball-surface-only model has the parallax error the plane removes
    inf = direction_map(ball, q, valid, (We, He), geometry="infinite")
    assert float(_deg(inf.directions, lcd.truth())[inf.valid].median()) > 1.0
    # calibration file round trip
    p = tmp_path / "lcd.npz"
    save_direction_map(p, dm)
    back = load_direction_map(p)
    assert torch.equal(back.valid, dm.valid) and back.geometry == "plane"
    assert float(_deg(back.directions, dm.directions)[dm.valid].max()) < 1e-3  # float32 storage
    assert back.coverage_deg == pytest.approx(dm.coverage_deg) and "ball" in back.meta
    # emitter images for spec patterns (black level removed by the dark frame / kept as an offset)
    for pat in ("z", "xx", "sh:2,0"):
        d, gain, off = emitter_image(pat, back, GAMMA, BLACK)
        from roughtorch.patterns import parse_pattern

        E = parse_pattern(pat)(back.directions)
        L = radiance_from_display(d, GAMMA, BLACK) - BLACK
        torch.testing.assert_close(L[back.valid], gain * E[back.valid], atol=1e-12, rtol=1e-9)
        assert off == 0 and float(d[~back.valid].abs().max()) == 0
        d2, g2, off2 = emitter_image(pat, back, GAMMA, BLACK, dark_subtracted=False)
        torch.testing.assert_close(radiance_from_display(d2, GAMMA, BLACK)[back.valid],
                                   g2 * (E[back.valid] + off2), atol=1e-12, rtol=1e-9)
        assert float(d2.max()) <= 1 and float(d2.min()) >= 0
    with pytest.raises(CalibrationError, match="negative"):
        emitter_image({"A": [[0] * 3] * 3, "b": [0, 0, -1], "c": 0}, back)


def test_direction_map_sphere_dome():
    """A dome of radius 3 about the origin; emitter pixel = gnomonic (tan) coordinates of the point's direction."""
    cam = OrthographicCamera(160, 160, [0, 0, 1], [0, 1, 0])
    R = 70 * cam.pixel_size
    c = torch.zeros(3, dtype=torch.float64)
    D, We2, He2, span = 3.0, 120, 90, (1.2, 0.9)

    def to_emitter(x, r):
        b = (x * r).sum(-1)
        lam = -b + torch.sqrt((b * b - (x * x).sum(-1) + D * D).clamp_min(0))
        P = x + lam[..., None] * r
        tu, tv = P[..., 0] / P[..., 2], P[..., 1] / P[..., 2]
        uv = torch.stack([(tu / span[0] + 0.5) * (We2 - 1), (0.5 - tv / span[1]) * (He2 - 1)], -1)
        ok = (P[..., 2] > 0) & (uv[..., 0] > -0.5) & (uv[..., 0] < We2 - 0.5) & (uv[..., 1] > -0.5) & \
            (uv[..., 1] < He2 - 0.5)
        return uv, ok

    seq = structured_light_sequence(We2, He2, period=16)
    photos = _photos(cam, c, R, seq, to_emitter)
    ball = MirrorBall.from_image_circle(cam, cam.project(c[None])[0].tolist(), 70)
    q, valid, _ = decode(photos, seq, ball)
    dm = direction_map(ball, q, valid, (We2, He2), geometry="sphere", distance=D)
    jj, ii = torch.meshgrid(torch.arange(We2, dtype=torch.float64), torch.arange(He2, dtype=torch.float64),
                            indexing="xy")
    w = torch.stack([(jj / (We2 - 1) - 0.5) * span[0], (0.5 - ii / (He2 - 1)) * span[1], torch.ones_like(jj)], -1)
    w = w / w.norm(dim=-1, keepdim=True)
    err = _deg(dm.directions, w)[dm.valid]
    assert dm.valid.float().mean() > 0.7 and float(err.median()) < 0.2  # acceptance
    assert float(err.median()) < 0.01 and float(err.max()) < 0.05  # measured 0.0043 median, 0.018 max (deg)
    with pytest.raises(CalibrationError, match="distance"):
        direction_map(ball, q, valid, (We2, He2), geometry="sphere")


def test_decode_errors(scene, tmp_path):
    cam, c, R, lcd, seq, photos, ball = scene
    with pytest.raises(CalibrationError, match="photos for a sequence"):
        decode(photos[:-1], seq, ball)
    with pytest.raises(CalibrationError, match="camera is 256x256"):
        decode([torch.zeros(100, 100)] * len(photos), seq, ball)
    with pytest.raises(CalibrationError, match="no contrast"):
        decode([torch.zeros(256, 256)] * len(photos), seq, ball)
    with pytest.raises(CalibrationError, match="could be decoded"):
        decode(photos[:2] + [photos[0]] * (len(photos) - 2), seq, ball)  # no modulation
    q, valid, _ = decode(photos, seq, ball)
    with pytest.raises(ChoiceError, match="geometry"):  # an option string: a choice
        direction_map(ball, q, valid, (We, He), geometry="cylinder")
    with pytest.raises(CalibrationError, match="too few"):
        direction_map(ball, q, torch.zeros_like(valid), (We, He))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_direction_map(bad)
    import numpy as np

    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(CalibrationError, match="not a roughtorch direction map"):
        load_direction_map(tmp_path / "other.npz")
