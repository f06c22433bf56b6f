"""Capture writer (format v1 + ground truth) and the ``roughtorch simulate`` command line."""
from __future__ import annotations

import json

import pytest
import torch

from roughtorch.calib.leds import geodesic_layout, read_lights_csv
from roughtorch.cli import main
from roughtorch.io.capture import load_capture
from roughtorch.io.images import read_image
from roughtorch.patterns import LEDEmitter
from roughtorch.sim import Material, simulate_capture, sphere_scene
from roughtorch.sim.capture_writer import MAP_CHANNELS, write_capture


def test_write_capture_matches_spec(tmp_path):
    scene = sphere_scene(10)
    res = simulate_capture(scene, Material(params={"alpha_u": 0.1, "alpha_v": 0.25}), patterns=("const", "x", "zz"))
    path = write_capture(res, tmp_path / "cap")
    data = json.loads(path.read_text())
    assert data["format"] == "roughtorch.capture/1" and data["setup"] == "continuous"
    assert data["camera"] == scene.camera.to_dict() and data["mask"] == "mask.png"
    assert len(data["images"]) == 6
    for e in data["images"]:
        assert set(e) <= {"file", "pattern", "polarization", "exposure", "light"}
        assert e["polarization"] in ("cross", "parallel") and (tmp_path / "cap" / e["file"]).is_file()
    cap = load_capture(path)  # the reader of the core accepts it
    assert cap is not None
    # images round-trip (float32 EXR) and equal the in-memory ones
    for (entry, img), e in zip(res.images(), data["images"]):
        disk = torch.from_numpy(read_image(tmp_path / "cap" / e["file"]).data)
        torch.testing.assert_close(disk, img, rtol=0, atol=0)
    gt = tmp_path / "cap" / "ground_truth"
    for name, ch in MAP_CHANNELS.items():
        im = read_image(gt / f"{name}.exr", channels=ch)
        assert im.data.shape == (len(ch), 10, 10)
    g = json.loads((gt / "ground_truth.json").read_text())
    assert g["material"]["brdf"] == ["ward"] and g["scene"] == "sphere"
    au = read_image(gt / "params" / "alpha_u.exr", channels=("Y",)).data[0]
    assert abs(au[5, 5] - 0.1) < 1e-7
    rough = read_image(gt / "roughness.exr", channels=("sigma_u", "sigma_v")).data
    assert (rough[0] >= rough[1]).all() and rough[0, 5, 5] > 0.2  # sigma ~ sqrt(2) alpha_v for the wider axis


def test_write_led_olat_capture_png16(tmp_path):
    lay = geodesic_layout(20)
    em = LEDEmitter(lay.directions, lay.weights)
    res = simulate_capture(sphere_scene(6), emitter=em, olat=True, polarization="none")
    path = write_capture(res, tmp_path / "olat", image_format="png16")
    data = json.loads(path.read_text())
    assert data["setup"] == "led_sphere" and data["lights"] == "lights.csv"
    assert [e["light"] for e in data["images"]] == list(range(20))
    assert all(e["file"].endswith(".png") for e in data["images"])
    back = read_lights_csv(tmp_path / "olat" / "lights.csv")
    torch.testing.assert_close(back.directions, em.directions)
    torch.testing.assert_close(back.weights, em.weights)
    load_capture(path)


def test_cli_smoke(tmp_path, capsys):
    out = tmp_path / "s"
    rc = main(["simulate", "--size", "8", "--alpha", "0.1,0.3", "--tangent-angle", "30", "--patterns", "iso7",
               "--noise", "1000,20000,3,12", "--out", str(out)])
    assert rc == 0 and (out / "capture.json").is_file()
    data = json.loads((out / "capture.json").read_text())
    assert len(data["images"]) == 14
    rc = main(["simulate", "--size", "8", "--setup", "lcd_panel", "--coverage", "70", "--patterns", "limited7",
               "--polarization", "angles:0,90", "--out", str(tmp_path / "lcd")])
    assert rc == 0
    assert json.loads((tmp_path / "lcd" / "capture.json").read_text())["coverage_deg"] == pytest.approx(70)
    rc = main(["simulate", "--size", "6", "--geodesic", "30", "--olat", "--out", str(tmp_path / "o")])
    assert rc == 0 and len(json.loads((tmp_path / "o" / "capture.json").read_text())["images"]) == 60


@pytest.mark.parametrize("argv", [
    ["--alpha", "abc"],
    ["--alpha", "-0.1"],
    ["--brdf", "nope"],
    ["--polarization", "sideways"],
    ["--patterns", "const,bogus"],
    ["--olat"],
    ["--param", "f0"],
    ["--setup", "continuous", "--geodesic", "20"],
])
def test_cli_bad_input_exit_2(tmp_path, capsys, argv):
    rc = main(["simulate", "--size", "4", *argv, "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "error" in err


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--scene", "--brdf", "--alpha", "--setup", "--lights", "--geodesic", "--patterns",
                 "--polarization", "--olat", "--noise", "--format", "--out"):
        assert flag in text
