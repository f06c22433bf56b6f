"""End-to-end acceptance of ``roughtorch fit`` on captures written by the tests (capture format v1).

Captures come from analytic moments (``tests/capture_factory.py``): responses are exact, so the core
estimator's maps must match the ground truth (``maps_from_moments`` of the same moments) up to float32
EXR storage.  Tolerances (the acceptance tolerances of the fit): 9 SH conditions -> sigma within 0.1 %
(median; 1 % at the 99th percentile), normals/reflection within 0.01 deg, mask keeps >= 98 % of the
object; 7 isotropic conditions -> sigma within 1 % where the view is within 10 deg of the normal; LCD
panel limited mode -> median sigma error within 4 %.  Angles are measured with atan2(|a x b|, a.b), which
stays accurate for tiny angles (acos of a float32 dot product would not).
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from roughtorch.cli import main
from roughtorch.io import read_image, write_exr
from roughtorch.io.capture import load_capture
from roughtorch.io.responses import load_responses
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9, PatternSet
from roughtorch.pipeline import TiledFit, build_estimator, fit, fit_capture

from .capture_factory import sphere_geometry, write_capture


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b, axis=0), axis=0), (a * b).sum(0)))


def read_map(out: Path, stem: str) -> np.ndarray:
    return read_image(out / f"{stem}.exr", channels=_CH[stem]).data


_CH = {"roughness": ("sigma_u", "sigma_v"), "mask": ("Y",), "tangent": ("X", "Y", "Z"),
       "specular_normal": ("X", "Y", "Z"), "reflection": ("X", "Y", "Z"), "diffuse_normal": ("X", "Y", "Z"),
       "diffuse_albedo": ("R", "G", "B"), "specular_albedo": ("R", "G", "B")}


@pytest.fixture(scope="module")
def sh9(tmp_path_factory):
    """The 9 SH conditions, cross/parallel, anisotropic lobes, fitted through the CLI."""
    root = tmp_path_factory.mktemp("sh9")
    info = write_capture(root / "cap", SH_9, size=28, anisotropic=True)
    assert main(["fit", str(root / "cap"), "--out", str(root / "out"), "--quiet", "--tile", "16"]) == 0
    return info, root / "out"


def test_sh9_anisotropic_acceptance(sh9):
    info, out = sh9
    T, obj = info["truth"], info["mask"]
    mask = read_map(out, "mask")[0] > 0.5
    assert (mask & obj).sum() >= 0.98 * obj.sum()
    assert not (mask & ~obj).any()
    rel = np.abs(read_map(out, "roughness") - T["roughness"]) / T["roughness"]
    sel = rel[:, obj]
    assert np.median(sel) < 1e-3 and np.percentile(sel, 99) < 1e-2
    for stem in ("specular_normal", "reflection"):
        assert angle_deg(read_map(out, stem), T[stem])[obj].max() < 0.01, stem
    assert angle_deg(read_map(out, "diffuse_normal"), T["diffuse_normal"])[obj].max() < 0.05
    t = angle_deg(read_map(out, "tangent"), T["tangent"])
    t = np.minimum(t, 180 - t)
    assert np.percentile(t[obj], 99) < 1.0
    np.testing.assert_allclose(read_map(out, "diffuse_albedo")[:, obj], T["diffuse_albedo"][:, obj], rtol=1e-4)
    np.testing.assert_allclose(read_map(out, "specular_albedo")[:, obj], T["specular_albedo"][:, obj], rtol=1e-4)
    report = json.loads((out / "report.json").read_text())
    assert report["method"]["name"] == "full"
    assert report["valid_fraction"] >= 0.98


def test_sh9_sigma_matches_second_moments(sh9):
    """sigma_u, sigma_v equal the lobe's construction values (its true second moments), not only maps_from_moments."""
    info, out = sh9
    su, sv = (s.numpy() for s in info["moments"]["sigma"])
    obj = info["mask"]
    r = read_map(out, "roughness")
    np.testing.assert_allclose(r[0][obj], su[obj], rtol=1e-3)
    np.testing.assert_allclose(r[1][obj], sv[obj], rtol=1e-3)


def test_isotropic_7(tmp_path):
    info = write_capture(tmp_path / "cap", PAPER_ISOTROPIC_7, size=24, anisotropic=False)
    res = fit_capture(tmp_path / "cap")
    assert res.method == "isotropic" and "tangent" not in res.channels
    obj = info["mask"]
    n = info["moments"]["normal"].numpy()
    near = obj & (n[..., 2] >= math.cos(math.radians(10)))
    su = info["moments"]["sigma"][0].numpy()
    r = res.maps["roughness"]
    assert near.sum() > 10
    np.testing.assert_allclose(r[0][near], su[near], rtol=1e-2)
    np.testing.assert_array_equal(r[0], r[1])
    assert all(np.isfinite(v).all() for v in res.maps.values())


def test_lcd_panel_limited(tmp_path):
    info = write_capture(tmp_path / "cap", LIMITED_7, size=20, flat=True, setup="lcd_panel", coverage_deg=50)
    res = fit_capture(tmp_path / "cap")
    assert res.method == "limited"
    obj = info["mask"] & (res.maps["mask"][0] > 0.5)
    assert obj.sum() > 0.9 * info["mask"].sum()
    su = info["moments"]["sigma"][0].numpy()
    err = np.abs(res.maps["roughness"][0] - su) / su
    assert np.median(err[obj]) < 0.04


def _fib(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _olat_pair(tmp_path: Path, size: int = 10, n_led: int = 60):
    """An OLAT capture and the pattern-mode capture of the same LED stage (SH 9 synthesized)."""
    n, obj = sphere_geometry(size)
    v = np.array([0.0, 0.0, 1.0])
    r = 2 * (n @ v)[..., None] * n - v
    L = _fib(n_led)
    w = np.full(n_led, 4 * math.pi / n_led)
    cos = np.clip(np.einsum("hwk,nk->nhw", n, L), 0, None)
    Rd = np.array([0.5, 0.4, 0.3])[None, :, None, None] / math.pi * cos[:, None]
    Rs = 0.8 * np.exp(6.0 * (np.einsum("hwk,nk->nhw", r, L) - 1))[:, None].repeat(3, 1) * cos[:, None]
    par = w[:, None, None, None] * (Rd / 2 + Rs)
    cross = w[:, None, None, None] * (Rd / 2)
    cam = {"model": "orthographic", "width": size, "height": size, "view": [0, 0, 1], "up": [0, 1, 0]}
    roots = {}
    for kind in ("olat", "pattern"):
        root = tmp_path / kind
        (root / "img").mkdir(parents=True)
        (root / "lights.csv").write_text("x,y,z,weight\n" + "".join(f"{a},{b},{c},{d}\n" for (a, b, c), d in zip(L, w)))
        images = []
        if kind == "olat":
            for i in range(n_led):
                for pol, img in (("parallel", par[i]), ("cross", cross[i])):
                    write_exr(root / f"img/l{i}_{pol}.exr", img.astype(np.float32))
                    images.append({"file": f"img/l{i}_{pol}.exr", "light": i, "polarization": pol})
        else:
            E = PatternSet.from_specs(SH_9)(torch.from_numpy(L)).numpy()  # (N, P)
            for p, pat in enumerate(SH_9):
                for pol, stack in (("parallel", par), ("cross", cross)):
                    img = np.einsum("n,nchw->chw", E[:, p], stack)
                    write_exr(root / f"img/p{p}_{pol}.exr", img.astype(np.float32))
                    images.append({"file": f"img/p{p}_{pol}.exr", "pattern": pat, "polarization": pol})
        write_exr(root / "mask.exr", obj.astype(np.float32)[None], ("Y",))
        manifest = {"format": "roughtorch.capture/1", "setup": "led_sphere", "camera": cam, "lights": "lights.csv",
                    "mask": "mask.exr", "images": images}
        (root / "capture.json").write_text(json.dumps(manifest))
        roots[kind] = root
    return roots, obj


def test_olat_equals_pattern_mode(tmp_path):
    roots, obj = _olat_pair(tmp_path)
    a = fit_capture(roots["olat"])
    b = fit_capture(roots["pattern"])
    assert a.method == b.method == "full"
    assert a.capture.olat and not b.capture.olat
    np.testing.assert_array_equal(a.maps["mask"], b.maps["mask"])
    valid = a.maps["mask"][0] > 0.5
    assert valid.sum() > 0.9 * obj.sum()
    for k in ("roughness", "specular_albedo", "diffuse_albedo"):
        np.testing.assert_allclose(a.maps[k][:, valid], b.maps[k][:, valid], rtol=2e-4, atol=1e-6)
    for k in ("specular_normal", "diffuse_normal"):
        assert angle_deg(a.maps[k], b.maps[k])[valid].max() < 0.01


def test_hdr_merge_drops_saturated_pixels(tmp_path):
    """Two 16-bit PNG exposures (1 and 4); the long one clips.  The merge must ignore the clipped pixels."""
    info = write_capture(tmp_path / "cap", SH_9, size=16, fmt="png16", exposures=(1.0, 4.0), scale=0.9)
    cap = load_capture(tmp_path / "cap")
    resp = load_responses(cap)
    s_m = info["moments"]
    from .capture_factory import responses

    S, D = responses(SH_9, s_m)
    S, D = 0.9 * S, 0.9 * D
    par = D / 2 + S
    assert (par * 4 > 1).any(), "the long exposure must clip somewhere for this test to mean anything"
    # merged parallel - cross recovered: specular within the short exposure's quantisation
    err = np.abs(resp.specular - S)
    assert err.max() < 2.5 / 65535
    # where the long exposure does not clip, the long exposure's finer quantisation dominates
    ok = (par * 4 < 1) & (D / 2 * 4 < 1)
    assert err[ok].max() < 1.2 / 65535
    res = fit_capture(cap)
    assert res.report["valid_fraction"] > 0.98


def test_png16_capture_fits(tmp_path):
    info = write_capture(tmp_path / "cap", SH_9, size=16, fmt="png16", scale=0.9)
    res = fit_capture(tmp_path / "cap")
    obj = info["mask"]
    rel = np.abs(res.maps["roughness"] - info["truth"]["roughness"]) / info["truth"]["roughness"]
    assert np.median(rel[:, obj]) < 5e-3  # 16-bit quantisation of S = parallel - cross
    assert angle_deg(res.maps["specular_normal"], info["truth"]["specular_normal"])[obj].max() < 0.5


@pytest.mark.parametrize("series", ["lstsq", "max_min"])
def test_polarizer_series_equals_pair(tmp_path, series):
    pair = write_capture(tmp_path / "pair", SH_9, size=14)
    write_capture(tmp_path / "series", SH_9, size=14, polarization="series", angles=(0, 45, 90, 135))
    a = fit_capture(tmp_path / "pair")
    b = fit_capture(tmp_path / "series", series=series)
    obj = pair["mask"]
    for k in ("roughness", "specular_albedo", "diffuse_albedo"):
        np.testing.assert_allclose(b.maps[k][:, obj], a.maps[k][:, obj], rtol=1e-4, atol=1e-6)
    assert b.report["inputs"]["polarizer_series"] == series


def test_unpolarized_is_specular_only(tmp_path):
    info = write_capture(tmp_path / "cap", SH_9, size=12, polarization="none")
    res = fit_capture(tmp_path / "cap")
    assert "diffuse_albedo" not in res.channels and "diffuse_normal" not in res.channels
    obj = info["mask"]
    rel = np.abs(res.maps["roughness"] - info["truth"]["roughness"]) / info["truth"]["roughness"]
    assert np.median(rel[:, obj]) < 1e-3


def test_dark_frame_and_exposure(tmp_path):
    """Images with a dark offset and exposure 2: after normalisation the fit equals the clean capture."""
    info = write_capture(tmp_path / "cap", SH_9, size=12)
    root = tmp_path / "cap"
    m = json.loads((root / "capture.json").read_text())
    dark = np.full((3, 12, 12), 0.02, np.float32)
    write_exr(root / "dark.exr", dark)
    for e in m["images"]:
        im = read_image(root / e["file"]).data
        write_exr(root / e["file"], (im + dark) * 2.0)
        e["exposure"] = 2.0
    m["dark"] = "dark.exr"
    (root / "capture.json").write_text(json.dumps(m))
    res = fit_capture(root)
    obj = info["mask"]
    np.testing.assert_allclose(res.maps["roughness"][:, obj], info["truth"]["roughness"][:, obj], rtol=1e-3)


def test_raw_capture_is_linear_and_fits(tmp_path, shared_data):
    """A real camera RAW (Kodak DC50 KDC) as the images of a tiny limited-coverage capture."""
    kdc = shared_data / "raw" / "RAW_KODAK_DC50.KDC"
    ref = read_image(kdc)
    H, W = ref.height, ref.width
    pats = ("const", "x", "y", "xx", "yy")
    images = [{"file": str(kdc), "pattern": p, "polarization": "none"} for p in pats]
    images[0]["exposure"] = 2.0
    (tmp_path / "cap").mkdir()
    obj = np.zeros((H, W), np.uint8)
    obj[200:260, 300:380] = 255  # a small object keeps the fit cheap: tiles outside it are skipped
    from roughtorch.io import write_png

    write_png(tmp_path / "cap" / "mask.png", obj, bit_depth=8)
    m = {"format": "roughtorch.capture/1", "setup": "lcd_panel", "mask": "mask.png",
         "camera": {"model": "orthographic", "width": W, "height": H, "view": [0, 0, 1], "up": [0, 1, 0]},
         "images": images}
    (tmp_path / "cap" / "capture.json").write_text(json.dumps(m))
    cap = load_capture(tmp_path / "cap")
    resp = load_responses(cap)
    ok = ~resp.invalid
    assert ok.mean() > 0.99
    # linear: exposure 2 halves every value exactly; the others equal the linear decode
    np.testing.assert_allclose(resp.specular[0][:, ok], ref.data[:, ok] / 2, rtol=1e-6)
    np.testing.assert_array_equal(resp.specular[1][:, ok], ref.data[:, ok])
    out = tmp_path / "out"
    assert main(["fit", str(tmp_path / "cap"), "--out", str(out), "--quiet", "--no-previews", "--tile", "128"]) == 0
    r = read_map(out, "roughness")
    assert r.shape == (2, H, W) and np.isfinite(r).all()
    assert (read_map(out, "mask")[0][obj == 0] == 0).all()


def test_tiling_does_not_change_results(tmp_path):
    write_capture(tmp_path / "cap", SH_9, size=20)
    cap = load_capture(tmp_path / "cap")
    resp = load_responses(cap)
    est = build_estimator(cap, "full")
    a = TiledFit(est, cap.camera, tile=7)(resp)
    b = TiledFit(est, cap.camera, tile=64)(resp)
    for k in a:  # identical up to float32 reduction order across batch sizes
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6)


def test_pinhole_camera_views(tmp_path):
    """A pinhole camera: per-pixel view vectors come from calib.camera (the fit runs and stays finite)."""
    write_capture(tmp_path / "cap", SH_9, size=12)
    m = json.loads((tmp_path / "cap" / "capture.json").read_text())
    m["camera"] = {"model": "pinhole", "width": 12, "height": 12, "K": [[40, 0, 5.5], [0, 40, 5.5], [0, 0, 1]],
                   "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "t": [0, 0, 5]}
    (tmp_path / "cap" / "capture.json").write_text(json.dumps(m))
    res = fit_capture(tmp_path / "cap")
    assert all(np.isfinite(v).all() for v in res.maps.values())
    from roughtorch.calib.camera import camera_from_dict

    view = camera_from_dict(m["camera"])(torch.float64)[0].numpy()
    sn = res.maps["specular_normal"]
    refl = res.maps["reflection"]
    valid = res.maps["mask"][0] > 0.5
    expect = refl + view
    expect /= np.linalg.norm(expect, axis=0, keepdims=True)
    assert angle_deg(sn, expect)[valid].max() < 1e-3


def test_fit_writes_atomically(tmp_path, monkeypatch):
    """A failure while writing leaves no output folder and no temporary folder behind."""
    write_capture(tmp_path / "cap", SH_9, size=10)
    import roughtorch.io.outputs as outputs_mod

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(outputs_mod, "write_png", boom)
    with pytest.raises(OSError):
        fit(tmp_path / "cap", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["cap"]
    shutil.rmtree(tmp_path / "cap")


def test_luminance_only_capture(tmp_path):
    """Single-channel (Y) EXR images fit like RGB ones; the albedo maps repeat Y in R, G, B (spec channels)."""
    info = write_capture(tmp_path / "cap", SH_9, size=10)
    m = json.loads((tmp_path / "cap" / "capture.json").read_text())
    for e in m["images"]:
        p = tmp_path / "cap" / e["file"]
        write_exr(p, read_image(p).data[1:2], ("Y",))
    res = fit_capture(tmp_path / "cap")
    obj = info["mask"]
    np.testing.assert_allclose(res.maps["roughness"][:, obj], info["truth"]["roughness"][:, obj], rtol=1e-3)
    assert res.maps["diffuse_albedo"].shape[0] == 3
    np.testing.assert_allclose(res.maps["diffuse_albedo"][0][obj], 0.4, rtol=1e-4)


def test_dark_frame_per_polarization(tmp_path):
    info = write_capture(tmp_path / "cap", SH_9, size=10)
    root = tmp_path / "cap"
    m = json.loads((root / "capture.json").read_text())
    darks = {"cross": 0.01, "parallel": 0.03}
    for pol, level in darks.items():
        write_exr(root / f"dark_{pol}.exr", np.full((3, 10, 10), level, np.float32))
    for e in m["images"]:
        im = read_image(root / e["file"]).data
        write_exr(root / e["file"], im + darks[e["polarization"]])
    m["dark"] = {pol: f"dark_{pol}.exr" for pol in darks}
    (root / "capture.json").write_text(json.dumps(m))
    res = fit_capture(root)
    obj = info["mask"]
    np.testing.assert_allclose(res.maps["roughness"][:, obj], info["truth"]["roughness"][:, obj], rtol=1e-3)
    assert res.report["inputs"]["dark"] == {k: str(root / f"dark_{k}.exr") for k in darks}


def test_auto_method_follows_setup(tmp_path):
    """led_sphere/continuous: full, else isotropic, else limited; lcd_panel: limited even with 9 SH conditions."""
    from roughtorch.pipeline import choose_method

    cases = [("continuous", SH_9, "full"), ("led_sphere", PAPER_ISOTROPIC_7, "isotropic"),
             ("led_sphere", LIMITED_7, "limited"), ("lcd_panel", SH_9, "limited")]
    for i, (setup, pats, expect) in enumerate(cases):
        write_capture(tmp_path / f"c{i}", pats, size=4, setup=setup, mask=False)
        assert choose_method(load_capture(tmp_path / f"c{i}"))[0] == expect, (setup, pats)


@pytest.mark.parametrize("names,setup", [(SH_9, "continuous"), (LIMITED_7, "lcd_panel")])
def test_fit_scales_albedos_with_the_images_and_undoes_their_exposure(tmp_path, names, setup):
    """A capture whose images are all ``2^20`` times brighter fits to the same maps, mask and flags bit for
    bit, with albedos ``2^20`` times larger (the responses are linear in the images; power-of-two scaling is
    exact, so any absolute constant mixed into scaled values would show); the same images declared with
    ``exposure: 2^20`` fit to the unscaled capture's maps exactly (the loader divides by the exposure).
    Polarization separation, masking, tiling and, for the LCD panel, the cone solve are all in the chain."""
    s = 2.0 ** 20
    kw = dict(size=12, setup=setup, coverage_deg=50.0 if setup == "lcd_panel" else None)
    for name, extra in (("one", {}), ("bright", {"scale": s}), ("declared", {"scale": s, "exposures": (s,)})):
        write_capture(tmp_path / name, names, **kw, **extra)
    one, bright, declared = (fit_capture(tmp_path / n, tile=8).maps for n in ("one", "bright", "declared"))
    assert int(one["mask"].sum()) >= 12  # valid pixels for the comparison to mean something (LCD: 14 of 144)
    for k, want in one.items():
        scaled = want * s if k in ("specular_albedo", "diffuse_albedo") else want
        assert np.array_equal(bright[k], scaled), k
        assert np.array_equal(declared[k], want), k


def test_values_that_overflow_their_exposure_are_masked_not_fatal(tmp_path):
    """Images stored at ``2^-120`` of their values with ``exposure: 2^-120`` declared fit like the plain
    capture; a few stored values so large that dividing them by the exposure leaves float32 (1e30 / 2^-120)
    are masked as invalid input and counted in the report's warnings, and every other pixel's maps are the
    plain capture's, bit for bit (the overflow used to make the whole capture "dark")."""
    from roughtorch.io import read_exr
    from roughtorch.io.responses import OVERFLOW_COUNT
    from roughtorch.validity import Reason

    s = 2.0 ** -120
    write_capture(tmp_path / "plain", SH_9, size=12)
    info = write_capture(tmp_path / "tiny", SH_9, size=12, scale=s, exposures=(s,))
    first = tmp_path / "tiny" / info["manifest"]["images"][0]["file"]
    img = read_exr(first).data.copy()
    hot = [(3, 4), (6, 6), (7, 2)]
    for r, c in hot:
        img[:, r, c] = 1e30
    write_exr(first, img)
    plain, tiny = fit_capture(tmp_path / "plain", tile=8), fit_capture(tmp_path / "tiny", tile=8)
    rows, cols = zip(*hot)
    assert (tiny.maps["mask"][0, rows, cols] == 0).all()
    assert all(int(r) & int(Reason.INVALID_INPUT) for r in tiny.maps["reason"][0, rows, cols])
    keep = np.ones((12, 12), bool)
    keep[rows, cols] = False
    assert keep[plain.maps["mask"][0] > 0.5].sum() > 50  # valid pixels left to compare
    for k, want in plain.maps.items():
        assert np.array_equal(tiny.maps[k][..., keep], want[..., keep]), k
    assert any(f"{len(hot)} pixel(s) with {OVERFLOW_COUNT} masked" in w for w in tiny.report["warnings"]), tiny.report["warnings"]
