"""Tests of ``roughtorch calib camera|leds|lcd|patterns|layout`` (the command line, end to end, small scenes)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from roughtorch.calib.camera import OrthographicCamera
from roughtorch.calib.leds import geodesic_layout, read_lights_csv, write_lights_csv
from roughtorch.calib.structured_light import (
    DirectionMap,
    display_values,
    radiance_from_display,
    save_direction_map,
    structured_light_sequence,
)
from roughtorch.calib.synthetic import (
    render_ball_photo,
    render_emitter_reflection,
    render_led_photo,
)
from roughtorch.cli import main
from roughtorch.io.png import write_png16

YAML = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 520., 0., 319.5, 0., 515., 239.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -0.2, 0.05, 0.001, 0.0, 0.0 ]
"""


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _png(path, img):
    write_png16(path, (np.clip(img.numpy(), 0, 1) * 65535 + 0.5).astype(np.uint16))


def _capture(tmp_path, camera):
    d = tmp_path / "cap"
    d.mkdir()
    (d / "capture.json").write_text(json.dumps({"format": "roughtorch.capture/1", "setup": "led_sphere",
                                                "camera": camera, "extra": {"kept": True}, "images": []}))
    return d


def _err_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    return err[0]


def test_camera_import(tmp_path, capsys):
    cap = _capture(tmp_path, {"model": "pinhole", "width": 640, "height": 480, "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                              "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "t": [0, 0, 3]})
    (tmp_path / "cal.yml").write_text(YAML)
    assert main(["calib", "camera", "--opencv", str(tmp_path / "cal.yml"), "--capture", str(cap)]) == 0
    d = json.loads((cap / "capture.json").read_text())
    cam = d["camera"]
    assert cam["model"] == "pinhole" and cam["K"][0][0] == 520 and cam["distortion"] == [-0.2, 0.05, 0.001, 0, 0]
    assert cam["R"] == [[1, 0, 0], [0, -1, 0], [0, 0, -1]] and cam["t"] == [0, 0, 3]  # pose kept
    assert d["extra"] == {"kept": True} and "kept R, t" in capsys.readouterr().out
    assert not list(cap.glob(".capture.json*"))
    # errors: one line, exit 2
    assert main(["calib", "camera", "--opencv", str(tmp_path / "cal.yml"), "--capture", str(tmp_path)]) == 2
    assert "capture.json not found" in _err_line(capsys)
    assert main(["calib", "camera", "--opencv", str(tmp_path / "nope.yml"), "--capture", str(cap)]) == 2
    assert "cannot read" in _err_line(capsys)
    assert main(["calib", "camera", "--opencv", str(tmp_path / "cal.yml"), "--capture", str(cap),
                 "--width", "100"]) == 2
    assert "disagrees" in _err_line(capsys)


def test_layout_and_pattern_table(tmp_path, capsys):
    out = tmp_path / "lights.csv"
    assert main(["calib", "layout", "--spacing-deg", "18", "--out", str(out)]) == 0
    L = read_lights_csv(out)
    assert 140 <= L.directions.shape[0] <= 155 and abs(float(L.weights.sum()) - 4 * math.pi) < 1e-9
    assert main(["calib", "patterns", "--lights", str(out), "--out", str(tmp_path / "t.json"), "--conditions",
                 "gradient9", "--report", str(tmp_path / "q.json")]) == 0
    t = json.loads((tmp_path / "t.json").read_text())
    assert len(t["conditions"]) == 9 and max(max(c["drive"]) for c in t["conditions"]) == pytest.approx(1)
    q = json.loads((tmp_path / "q.json").read_text())
    assert q["lobes"]["sigma_min"] in (0.15, 0.2) and len(q["quadrature"]) == 9
    assert "resolvable roughness" in capsys.readouterr().out
    assert main(["calib", "patterns", "--lights", str(out), "--out", str(tmp_path / "t.csv"), "--conditions",
                 "x,-x,zz"]) == 0
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == "led,dir_x,dir_y,dir_z,x,-x,zz"
    assert main(["calib", "patterns", "--lights", str(out), "--out", str(tmp_path / "t.csv"), "--conditions",
                 "q"]) == 2
    _err_line(capsys)


def test_leds_cli(tmp_path, capsys):
    cam = OrthographicCamera(256, 256, [0, 0, 1], [0, 1, 0])
    c = torch.tensor([0.02, -0.01, 0.0], dtype=torch.float64)
    R = 100 * cam.pixel_size
    cap = _capture(tmp_path, cam.to_dict())
    L = geodesic_layout(20)
    truth = L.directions[(L.directions @ cam.view) > 0.0]
    files = []
    for k, d in enumerate(truth):
        f = tmp_path / f"led_{k:02d}.png"
        _png(f, render_led_photo(cam, c, R, direction=d, noise=5e-4, seed=k, supersample=4))
        files.append(str(f))
    _png(tmp_path / "ball.png", render_ball_photo(cam, c, R, supersample=2, noise=1e-3))
    write_lights_csv(tmp_path / "approx.csv", truth + 0.01, torch.ones(len(truth)))
    out = tmp_path / "lights.csv"
    rc = main(["calib", "leds", *files, "--capture", str(cap), "--ball-photo", str(tmp_path / "ball.png"),
               "--out", str(out), "--report", str(tmp_path / "rep.json"), "--layout", str(tmp_path / "approx.csv")])
    assert rc == 0, capsys.readouterr().err
    got = read_lights_csv(out)
    ang = torch.rad2deg(torch.acos((got.directions * truth).sum(-1).clamp(-1, 1)))
    rep = json.loads((tmp_path / "rep.json").read_text())
    inner = torch.tensor([not r["rim"] for r in rep["leds"]])
    assert float(ang[inner].max()) < 0.5 and float(ang[inner].median()) < 0.2
    assert abs(float(got.weights.sum()) - 4 * math.pi) < 1e-9 and rep["count"] == len(truth)
    text = capsys.readouterr().out
    assert "spacing: median" in text and "residual to --layout" in text
    # inconsistent sizes / no ball / missing LED: one-line errors, exit 2
    _png(tmp_path / "small.png", torch.zeros(128, 128, dtype=torch.float64))
    assert main(["calib", "leds", files[0], str(tmp_path / "small.png"), "--capture", str(cap), "--ball",
                 "128,128,100", "--out", str(out)]) == 2
    assert "inconsistent sizes" in _err_line(capsys)
    _png(tmp_path / "flat.png", torch.full((256, 256), 0.5, dtype=torch.float64))
    assert main(["calib", "leds", *files, "--capture", str(cap), "--ball-photo", str(tmp_path / "flat.png"),
                 "--out", str(out)]) == 2
    assert "no mirror ball found" in _err_line(capsys)
    _png(tmp_path / "dark.png", torch.zeros(256, 256, dtype=torch.float64))
    bc = cam.project(c[None])[0].tolist()
    ball = f"{bc[0]},{bc[1]},100"
    assert main(["calib", "leds", files[0], str(tmp_path / "dark.png"), "--capture", str(cap), "--ball", ball,
                 "--out", str(out)]) == 2
    assert "have no highlight" in _err_line(capsys)
    assert main(["calib", "leds", files[0], str(tmp_path / "dark.png"), "--capture", str(cap), "--ball", ball,
                 "--out", str(out), "--allow-missing"]) == 2
    assert "need --layout" in _err_line(capsys)
    # without --ball/--ball-photo the ball is looked for in the mean of the photos
    assert main(["calib", "leds", *files[:3], "--capture", str(cap), "--out", str(out)]) == 2
    assert "no mirror ball found" in (e := _err_line(capsys)) and "give the ball with" in e
    lit = []
    base = render_ball_photo(cam, c, R, supersample=2, noise=1e-3)
    for k, d in enumerate(truth[:3]):
        f = tmp_path / f"lit_{k}.png"
        _png(f, 0.5 * base + render_led_photo(cam, c, R, direction=d, supersample=4))
        lit.append(str(f))
    assert main(["calib", "leds", *lit, "--capture", str(cap), "--out", str(out)]) == 0
    got = read_lights_csv(out)
    ang = torch.rad2deg(torch.acos((got.directions * truth[:3]).sum(-1).clamp(-1, 1)))
    assert float(ang.max()) < 0.5  # ball of 100 px: sub-pixel highlights


def test_lcd_and_emitter_images_cli(tmp_path, capsys):
    cam = OrthographicCamera(128, 128, [0, 0, 1], [0, 1, 0])
    c = torch.zeros(3, dtype=torch.float64)
    R = 56 * cam.pixel_size
    cap = _capture(tmp_path, cam.to_dict())
    We, He = 96, 64
    P0 = torch.tensor([-1.5, 1.0, 2.5], dtype=torch.float64)
    ex = torch.tensor([3.0 / We, 0, 0], dtype=torch.float64)
    ey = torch.tensor([0, -2.0 / He, 0], dtype=torch.float64)

    def to_emitter(x, r):
        lam = (P0[2] - x[..., 2]) / torch.where(r[..., 2].abs() < 1e-9, torch.full_like(r[..., 2], 1e-9), r[..., 2])
        P = x + lam[..., None] * r
        uv = torch.stack([(P[..., 0] - P0[0]) / ex[0], (P[..., 1] - P0[1]) / ey[1]], -1)
        ok = (lam > 0) & (uv[..., 0] > -0.5) & (uv[..., 0] < We - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < He - 0.5)
        return uv, ok

    seqdir = tmp_path / "seq"
    assert main(["calib", "patterns", "--structured-light", str(We), str(He), "--period", "16", "--out",
                 str(seqdir), "--gamma", "2.2"]) == 0
    seq = structured_light_sequence(We, He, 16.0)
    pngs = sorted(seqdir.glob("*.png"))
    assert len(pngs) == len(seq.names) and (seqdir / "seq.json").is_file()
    files = []
    for k, name in enumerate(seq.names):
        L = radiance_from_display(display_values(seq.image(name), 2.2), 2.2)
        f = tmp_path / f"p{k:02d}.png"
        _png(f, render_emitter_reflection(cam, c, R, L, to_emitter, supersample=2))
        files.append(str(f))
    bc = cam.project(c[None])[0].tolist()
    out = tmp_path / "lcd.npz"
    assert main(["calib", "lcd", *files, "--sequence", str(seqdir / "seq.json"), "--capture", str(cap), "--ball",
                 f"{bc[0]},{bc[1]},56", "--out", str(out), "--update-capture"]) == 0, capsys.readouterr().err
    from roughtorch.calib.structured_light import load_direction_map

    dm = load_direction_map(out)
    jj, ii = torch.meshgrid(torch.arange(We, dtype=torch.float64), torch.arange(He, dtype=torch.float64),
                            indexing="xy")
    P = P0 + jj[..., None] * ex + ii[..., None] * ey
    w = P / P.norm(dim=-1, keepdim=True)
    ang = torch.rad2deg(torch.acos((dm.directions * w).sum(-1).clamp(-1, 1)))[dm.valid]
    assert dm.valid.float().mean() > 0.5 and float(ang.median()) < 0.2
    d = json.loads((cap / "capture.json").read_text())
    assert d["coverage_deg"] == pytest.approx(dm.coverage_deg, abs=1e-3) and d["coverage_deg"] > 10
    assert main(["calib", "patterns", "--direction-map", str(out), "--conditions", "limited7", "--out",
                 str(tmp_path / "em"), "--black", "0.02"]) == 0
    meta = json.loads((tmp_path / "em" / "emitter_images.json").read_text())
    assert len(meta["images"]) == 7 and all(v["gain"] > 0 for v in meta["images"].values())
    assert main(["calib", "lcd", *files[:-1], "--sequence", str(seqdir / "seq.json"), "--capture", str(cap),
                 "--ball", f"{bc[0]},{bc[1]},56", "--out", str(out)]) == 2
    assert "photos for a sequence" in _err_line(capsys)
    # a direction map can also be built by hand and used for emitter images
    dm2 = DirectionMap(w, torch.ones(He, We, dtype=torch.bool), "plane", torch.zeros(0), torch.tensor([0, 0, 1.0]))
    save_direction_map(tmp_path / "hand.npz", dm2)
    assert main(["calib", "patterns", "--direction-map", str(tmp_path / "hand.npz"), "--conditions", "z", "--out",
                 str(tmp_path / "em2")]) == 0
