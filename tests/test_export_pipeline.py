"""A whole capture pipeline as one ONNX graph (``roughtorch export``) run by ``onnx/run_capture.py`` with
onnxruntime and without torch gives the maps of ``roughtorch fit``.

Three simulated 24x24 captures cover the pipeline's cases, each exported once (60-200 s each on two cores, the
``--model ward`` case the longest) and fitted with a 16-pixel tile (several tiles, a tile without object
pixels, RAW halos across tiles and image borders):

* ``sh9``: continuous stage, 9 SH patterns, cross/parallel EXR pairs, a dark frame, NaN and negative input
  pixels, ``--model ward`` (full method; the mapping runs inside the graph);
* ``led``: LED sphere with a ``lights.csv``, 9 SH patterns, a polarizer-angle series (0, 45, 90, 135 deg,
  least-squares sinusoid fit), no model;
* ``raw``: LCD panel (limited7, coverage cone), camera-RAW DNG mosaics (GRBG, per-site black levels) at two
  exposures with clipped highlights in the long one (HDR merge drops them).

Every case has a noise model, so the graph also computes ``uncertainty.exr`` (pair with a dark frame and the
mapping's ``NOISY`` flag; polarizer series with a per-image noise model; under the RAW case's coverage cone
the cone's diffuse fit and truncation correction, :mod:`roughtorch.uncertainty.cone`).

Tolerances: the graph computes the same float32 operations as the eager path, in onnxruntime's kernels
(different summation order in the demosaic convolutions and the moment operator), so maps agree to float32
rounding; the bar here is 1e-5 relative (plus 1e-6 of the map's range for values near 0), unit vectors
within 1e-3 degrees (tangents up to sign), masks and reason maps identical.  ``uncertainty.exr``: UNC_RTOL
relative (plus 1e-6 of the channel's range): the standard errors are square roots of sums of squared
products of those maps' inputs, so their float32 rounding differences are a few times the maps'.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
pytest.importorskip("onnxruntime")

from roughtorch.cli import main as cli_main  # noqa: E402
from roughtorch.io.exr import read_exr, write_exr  # noqa: E402
from roughtorch.io.png import write_png  # noqa: E402
from roughtorch.patterns import LIMITED_7, SH_9  # noqa: E402

from .capture_factory import (  # noqa: E402
    BARREL_BEYOND_ITS_RANGE,
    moments,
    responses,
    write_capture,
    write_invertible_centre_mask,
)
from .io.test_raw import write_dng  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RUNNER = REPO / "onnx" / "run_capture.py"
SIZE, TILE = 24, 16
NOISE = {"shot": 1e-7, "read": 1e-6}  # every case propagates it: uncertainty.exr from the graph
VECTORS = ("diffuse_normal", "reflection", "specular_normal", "tangent", "surface_normal", "surface_tangent")


# ------------------------------------------------------------------------------------------------ captures
def _sh9_capture(root: Path) -> None:
    """Pairs of EXRs + a dark frame (added to every image), NaN and negative pixels in two images."""
    info = write_capture(root, SH_9, size=SIZE)
    m = info["manifest"]
    rng = np.random.default_rng(3)
    dark = (0.002 * rng.random((3, SIZE, SIZE))).astype(np.float32)
    write_exr(root / "dark.exr", dark, ("R", "G", "B"))
    for i, e in enumerate(m["images"]):
        im = read_exr(root / e["file"]).data + dark
        if i == 2:
            im[:, 5, 7] = np.nan
            im[1, 12, 12] = np.inf
        if i == 5:
            im[0, 9, 14] = -0.5
        write_exr(root / e["file"], im.astype(np.float32), ("R", "G", "B"))
    m["dark"] = "dark.exr"
    m["noise"] = NOISE
    (root / "capture.json").write_text(json.dumps(m, indent=1))


def _fib(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _led_capture(root: Path) -> None:
    """LED sphere (lights.csv, 80 LEDs), SH 9 patterns, a 4-angle polarizer series."""
    info = write_capture(root, SH_9, size=SIZE, setup="led_sphere", polarization="series", angles=(0, 45, 90, 135))
    L = _fib(80)
    w = np.full(80, 4 * math.pi / 80)
    (root / "lights.csv").write_text("x,y,z,weight\n" + "".join(f"{a},{b},{c},{d}\n" for (a, b, c), d in zip(L, w)))
    m = info["manifest"]
    m["lights"] = "lights.csv"
    m["noise"] = NOISE
    m["images"][5]["noise"] = {"shot": 2e-7, "read": 2e-6}  # an image's own model
    (root / "capture.json").write_text(json.dumps(m, indent=1))


def _mosaic(rgb: np.ndarray, layout: str = "GRBG") -> np.ndarray:
    """(3, H, W) -> (H, W): the channel each site of ``layout`` samples."""
    idx = {"R": 0, "G": 1, "B": 2}
    cfa = np.array([[idx[layout[0]], idx[layout[1]]], [idx[layout[2]], idx[layout[3]]]])
    H, W = rgb.shape[1:]
    site = cfa[np.arange(H)[:, None] % 2, np.arange(W)[None, :] % 2]
    return np.take_along_axis(rgb, site[None], 0)[0]


def _raw_capture(root: Path) -> None:
    """LCD panel, limited7, DNG mosaics at exposures 1 and 4 (the long one clips at the white level)."""
    (root / "img").mkdir(parents=True)
    mom = moments(SIZE, anisotropic=False, flat=True)
    S, D = responses(LIMITED_7, mom)
    black = np.array([[64, 66], [62, 64]], dtype=np.float64)
    white = 4095
    images = []
    for p, pat in enumerate(LIMITED_7):
        for pol, img in (("parallel", D[p] / 2 + S[p]), ("cross", D[p] / 2)):
            for e in (1.0, 4.0):
                lin = _mosaic(img) * e * 0.5
                bl = np.tile(black, (SIZE // 2, SIZE // 2))
                code = np.clip(np.round(bl + lin * (white - bl)), 0, white).astype(np.uint16)
                name = f"img/p{p}_{pol}_e{e:g}.dng"
                write_dng(root / name, code, layout="GRBG", black=(64, 66, 62, 64), white=white)
                images.append({"file": name, "pattern": pat, "polarization": pol, "exposure": e})
    write_png(root / "mask.png", (mom["mask"] * 255).astype(np.uint8), bit_depth=8)
    m = {"format": "roughtorch.capture/1", "setup": "lcd_panel", "coverage_deg": 60,
         "camera": {"model": "orthographic", "width": SIZE, "height": SIZE, "view": [0, 0, 1], "up": [0, 1, 0]},
         "mask": "mask.png", "images": images, "noise": NOISE}
    (root / "capture.json").write_text(json.dumps(m, indent=1))


CASES = {"sh9": (_sh9_capture, ["--model", "ward"]), "led": (_led_capture, []), "raw": (_raw_capture, [])}


# ------------------------------------------------------------------------------------------------ helpers
def _no_torch_env(tmp: Path) -> dict:
    """Environment whose ``import torch`` fails (a ``torch`` package that raises ImportError comes first)."""
    fake = tmp / "no_torch" / "torch"
    fake.mkdir(parents=True, exist_ok=True)
    (fake / "__init__.py").write_text("raise ImportError('torch is not available in this environment (test)')\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(fake.parent), str(REPO)])
    return env


def _run_capture(capture: Path, graph: Path, out: Path, env: dict, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(RUNNER), str(capture), "--graph", str(graph), "--out", str(out),
                           "--threads", "1", "--quiet", *extra], env=env, capture_output=True, text=True, timeout=300)


def _maps(folder: Path) -> dict[str, np.ndarray]:
    rep = json.loads((folder / "report.json").read_text())
    names = dict(rep["outputs"])
    if "mapping" in rep:
        m = rep["mapping"]["model"]
        names.update({f"brdf_{m}": None, "surface_normal": ("X", "Y", "Z"), "surface_tangent": ("X", "Y", "Z"),
                      "mapping_mask": ("Y",)})
    out = {}
    for p in sorted(folder.glob("*.exr")):
        ch = names.get(p.stem)
        if ch is None:
            import OpenEXR

            with OpenEXR.File(str(p), separate_channels=True) as f:  # rho_s.R, .G, .B, not the layer rho_s
                ch = tuple(f.channels().keys())
        out[p.stem] = read_exr(p, channels=list(ch)).data.astype(np.float64)
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray, axial: bool) -> np.ndarray:
    dot = (a * b).sum(0) / np.maximum(np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0), 1e-30)
    if axial:
        dot = np.abs(dot)
    return np.degrees(np.arccos(np.clip(dot, -1, 1)))


UNC_RTOL = 1e-4


def _assert_same_maps(fit: Path, ort: Path) -> None:
    a, b = _maps(fit), _maps(ort)
    assert sorted(a) == sorted(b)
    np.testing.assert_array_equal(a["mask"], b["mask"])
    if "mapping_mask" in a:
        np.testing.assert_array_equal(a["mapping_mask"], b["mapping_mask"])
    conf = a["mapping_mask"][0] > 0 if "mapping_mask" in a else None
    for k in a:
        x, y = a[k], b[k]
        assert np.isfinite(y).all(), k
        if k.startswith(("brdf_", "surface_")):
            # the mapping's Newton inversion is compared where it is confident (identical mapping_mask above);
            # where it flags a failure (solution outside the table, residual above tolerance) the iterate is
            # ill-conditioned and float32 rounding differences grow (seen: 17 such pixels of 392 differ)
            x, y = x[:, conf][:, :, None], y[:, conf][:, :, None]
        if k in VECTORS:
            nz = (np.linalg.norm(x, axis=0) > 0) | (np.linalg.norm(y, axis=0) > 0)
            ang = _angle_deg(x, y, axial=k in ("tangent", "surface_tangent"))[nz]
            assert ang.size == 0 or ang.max() < 1e-3, (k, float(ang.max()))
        else:
            scale = np.abs(x).reshape(x.shape[0], -1).max(1)[:, None, None]
            rtol = UNC_RTOL if k == "uncertainty" else 1e-5
            assert (np.abs(x - y) <= rtol * np.abs(x) + 1e-6 * scale).all(), (k, float(np.abs(x - y).max()))


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Build, export (``roughtorch export``) and fit (``roughtorch fit``) each capture once per module."""
    cache = {}

    def get(name: str):
        if name not in cache:
            make, extra = CASES[name]
            root = tmp_path_factory.mktemp(name)
            make(root / "capture")
            assert cli_main(["export", str(root / "capture"), "--out", str(root / "graph"), "--tile", str(TILE),
                             "--quiet", *extra]) == 0
            assert cli_main(["fit", str(root / "capture"), "--out", str(root / "fit"), "--tile", str(TILE), "--quiet",
                             *extra]) == 0
            cache[name] = root
        return cache[name]

    return get


# ------------------------------------------------------------------------------------------------ tests
@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_run_capture_without_torch_equals_fit(exported, tmp_path, name):
    root = exported(name)
    proc = _run_capture(root / "capture", root / "graph", tmp_path / "ort", _no_torch_env(tmp_path))
    assert proc.returncode == 0, proc.stderr
    _assert_same_maps(root / "fit", tmp_path / "ort")
    ra = json.loads((root / "fit" / "report.json").read_text())
    rb = json.loads((tmp_path / "ort" / "report.json").read_text())
    for k in ("method", "outputs", "object_pixels", "valid_pixels", "masked_pixels_by_reason", "masked_pixels_by_flag",
              "warnings", "albedo_calibration", "capture_extra_fields", "tile"):
        assert ra[k] == rb[k], k
    ua, ub = ra["uncertainty"], rb["uncertainty"]
    assert {k: v for k, v in ua.items() if k != "median_standard_errors"} == \
        {k: v for k, v in ub.items() if k != "median_standard_errors"}
    assert ua["written"] and ub["written"] and "uncertainty" in dict(rb["outputs"])
    for c, v in ua["median_standard_errors"].items():
        assert ub["median_standard_errors"][c] == pytest.approx(v, rel=UNC_RTOL, abs=1e-9), c
    assert ra["inputs"] == rb["inputs"]
    if "mapping" in ra:
        assert ra["mapping"]["flags"][next(f for f in ra["mapping"]["flags"] if "standard error" in f)] > 0  # NOISY
        for k in ("model", "table", "table_accuracy", "confident_pixels", "object_pixels", "refinement",
                  "noisy_roughness_fraction"):
            assert ra["mapping"][k] == rb["mapping"][k], k
        # which failure flag a non-confident pixel gets (outside the table / residual above tolerance) depends
        # on an ill-conditioned Newton iterate (see _assert_same_maps): the confident pixels are identical
        # (mapping_mask, confident_pixels above); the failure counts agree within 2 % of the object pixels
        # (seen: 4 of 392 pixels moved between the two failure flags after a last-bit change of the estimator)
        fa, fb = ra["mapping"]["flags"], rb["mapping"]["flags"]
        assert fa.keys() == fb.keys()
        tol = max(2, round(0.02 * ra["mapping"]["object_pixels"]))
        assert all(abs(fa[f] - fb[f]) <= tol for f in fa), (fa, fb)
    assert sorted(p.name for p in (root / "fit" / "previews").iterdir()) == \
        sorted(p.name for p in (tmp_path / "ort" / "previews").iterdir())
    assert rb["engine"]["name"] == "onnxruntime" and "torch" not in rb["versions"]


def test_cases_exercise_what_they_claim(exported):
    """The captures really contain invalid input, saturation, a dark frame and several tiles."""
    rep = json.loads((exported("sh9") / "fit" / "report.json").read_text())
    warn = " ".join(rep["warnings"])
    assert "non-finite (NaN/Inf) input" in warn and "negative input" in warn and rep["inputs"]["dark"]
    from roughtorch.io.rawfile import read_raw

    cap = exported("raw") / "capture"
    clipped = sum(int(read_raw(p).saturation.sum()) for p in (cap / "img").glob("*_e4.dng"))
    assert clipped > 20  # the long exposure clips: the HDR merge must drop those sites' pixels
    rep = json.loads((exported("raw") / "fit" / "report.json").read_text())
    assert "saturated in every exposure" not in " ".join(rep["warnings"])  # the short exposure is never clipped
    spec = json.loads((exported("raw") / "graph" / "pipeline.json").read_text())
    assert spec["config"]["kind"] == "raw" and spec["halo"] == 2 and spec["config"]["method"] == "limited"
    assert spec["config"]["raw"]["black"] == [[64.0, 66.0], [62.0, 64.0]]
    spec = json.loads((exported("led") / "graph" / "pipeline.json").read_text())
    assert spec["config"]["conditions"][0]["mode"] == "series" and spec["capture"]["lights"]["count"] == 80


def test_graph_checks_and_shape_inference(exported):
    import onnxruntime as ort

    import onnx

    graph = exported("raw") / "graph"
    spec = json.loads((graph / "pipeline.json").read_text())
    for name in ("pipeline.onnx", "camera.onnx"):
        model = onnx.load(str(graph / name))
        onnx.checker.check_model(model, full_check=True)
        onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
    sess = ort.InferenceSession(str(graph / "pipeline.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == list(spec["inputs"])
    assert [o.name for o in sess.get_outputs()] == spec["outputs"]
    assert spec["opset"] == 18 and spec["tile"] == TILE and "onnxruntime" in spec["versions"]


def test_configuration_mismatch_refused(exported, tmp_path, capsys):
    """A capture whose configuration differs from the graph's is refused: exit 2, one line, nothing written."""
    root = exported("led")
    cap = tmp_path / "cap"
    cap.mkdir()
    m = json.loads((root / "capture" / "capture.json").read_text())
    m["images"][3]["exposure"] = 2.0
    for rel in ("img", "lights.csv", "mask.png"):
        os.symlink(root / "capture" / rel, cap / rel)
    (cap / "capture.json").write_text(json.dumps(m))
    proc = _run_capture(cap, root / "graph", tmp_path / "out", _no_torch_env(tmp_path))
    assert proc.returncode == 2
    line = proc.stderr.strip()
    assert "\n" not in line and "images[3].exposure" in line and "exported graph" in line
    assert not (tmp_path / "out").exists()


def test_olat_capture_refused(tmp_path, capsys):
    root = tmp_path / "olat"
    (root / "img").mkdir(parents=True)
    L = _fib(12)
    (root / "lights.csv").write_text("x,y,z,weight\n" + "".join(f"{a},{b},{c},1\n" for a, b, c in L))
    images = []
    for i in range(12):
        for pol in ("parallel", "cross"):
            write_exr(root / f"img/l{i}_{pol}.exr", np.full((3, 4, 4), 0.1, np.float32))
            images.append({"file": f"img/l{i}_{pol}.exr", "light": i, "polarization": pol})
    m = {"format": "roughtorch.capture/1", "setup": "led_sphere", "lights": "lights.csv", "images": images,
         "camera": {"model": "orthographic", "width": 4, "height": 4, "view": [0, 0, 1], "up": [0, 1, 0]}}
    (root / "capture.json").write_text(json.dumps(m))
    assert cli_main(["export", str(root), "--out", str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "one-light-at-a-time" in err and "images[].light" in err
    assert not (tmp_path / "g").exists()


def test_lens_distortion_that_cannot_be_inverted_is_refused(tmp_path, capsys, monkeypatch):
    """camera.onnx gives the runner its view vectors: a lens model that cannot be inverted at the object's
    pixels is refused as ``roughtorch fit`` refuses it (one line naming camera.distortion, exit 2, nothing
    written); with a mask that leaves those pixels out the export goes on (stopped here at its first graph)."""
    import roughtorch.export_pipeline as ep
    from roughtorch.io.capture import load_capture

    root = tmp_path / "cap"
    write_capture(root, SH_9, size=8)
    m = json.loads((root / "capture.json").read_text())
    m["camera"] = BARREL_BEYOND_ITS_RANGE
    (root / "capture.json").write_text(json.dumps(m))
    assert cli_main(["export", str(root), "--out", str(tmp_path / "g"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "camera.distortion" in err and "cannot be inverted" in err, err
    assert not (tmp_path / "g").exists()
    write_invertible_centre_mask(root / "mask.png")
    m["mask"] = "mask.png"
    (root / "capture.json").write_text(json.dumps(m))

    class Reached(Exception):
        pass

    def stop(*args, **kwargs):
        raise Reached

    monkeypatch.setattr(ep, "export_onnx", stop)
    with pytest.raises(Reached):
        ep.export_pipeline(load_capture(root), tmp_path / "g2")


def test_io_layer_imports_without_torch(tmp_path):
    code = ("import roughtorch, roughtorch.io, roughtorch.io.capture, roughtorch.io.manifest, roughtorch.io.common, "
            "roughtorch.io.images, roughtorch.io.png, roughtorch.io.tiff, roughtorch.io.exr, roughtorch.io.rawfile, "
            "roughtorch.io.outputs, roughtorch.io.mask, roughtorch.io.responses, roughtorch.io.prefetch, "
            "roughtorch.io.memory, roughtorch.io.spill, roughtorch.report, roughtorch.calib.albedo, "
            "sys; assert 'torch' not in sys.modules; print(roughtorch.__version__)")
    proc = subprocess.run([sys.executable, "-c", code], env=_no_torch_env(tmp_path), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_manifest_parse_and_prefetch_start_without_torch(tmp_path):
    """``fit`` starts decoding before torch loads: the manifest's images, patterns and size parse torch-free."""
    from roughtorch.sim import example_capture

    cap = example_capture(tmp_path / "cap")
    code = ("import sys; from roughtorch.io.capture import load_capture; from roughtorch.io import prefetch; "
            f"c = load_capture({str(cap)!r}, build_camera=False); "
            f"assert c.camera is None and (c.width, c.height) > (0, 0) and len(c.conditions) == 9; "
            f"assert prefetch.start({str(cap.parent)!r}); pre = prefetch.claim(c); im = pre.get(*prefetch.capture_plan(c)[0]); "
            "assert im.data.size > 0; pre.close(); assert 'torch' not in sys.modules; print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], env=_no_torch_env(tmp_path), capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_other_tile_size_with_empty_tiles(exported, tmp_path):
    """``--tile 4`` (not the export's 16): the four corner tiles hold no object pixel (fit skips them; the runner
    gives their maps as fit does) and every RAW tile takes its halo from its neighbours (36 tiles)."""
    from roughtorch.io.images import read_image

    root = exported("raw")
    mask = read_image(root / "capture" / "mask.png").data[0] > 0
    assert not mask[:4, :4].any() and not mask[20:, 20:].any() and mask[8:16, 8:16].all()
    assert cli_main(["fit", str(root / "capture"), "--out", str(tmp_path / "fit"), "--tile", "4", "--quiet"]) == 0
    proc = _run_capture(root / "capture", root / "graph", tmp_path / "ort", _no_torch_env(tmp_path), "--tile", "4")
    assert proc.returncode == 0, proc.stderr
    _assert_same_maps(tmp_path / "fit", tmp_path / "ort")
    valid = read_exr(tmp_path / "ort" / "mask.exr").data
    assert (valid[:, :4, :4] == 0).all() and valid.sum() > 300


def test_tiles_on_several_workers_write_the_same_files(exported, tmp_path):
    """``--threads 3`` runs the 36 tiles of ``--tile 4`` three at a time (one intra-op thread each): the same
    maps, report counts and previews as one at a time (the tiles write disjoint regions; counts and the peak do
    not depend on the order)."""
    root = exported("raw")
    env = _no_torch_env(tmp_path)
    runs = {}
    for n in ("1", "3"):
        out = tmp_path / f"ort{n}"
        proc = subprocess.run([sys.executable, str(RUNNER), str(root / "capture"), "--graph", str(root / "graph"),
                               "--out", str(out), "--threads", n, "--tile", "4", "--quiet"], env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        runs[n] = out
    files = sorted(p.relative_to(runs["1"]) for p in runs["1"].rglob("*") if p.is_file() and p.name != "report.json")
    assert len(files) > 8
    for f in files:
        assert (runs["1"] / f).read_bytes() == (runs["3"] / f).read_bytes(), f
    r1, r3 = (json.loads((runs[n] / "report.json").read_text()) for n in ("1", "3"))
    for key in ("valid_pixels", "object_pixels", "masked_pixels_by_reason", "masked_pixels_by_flag", "statistics",
                "warnings", "uncertainty"):
        assert r1[key] == r3[key], key


def test_no_noise_model_no_uncertainty_output():
    """Without a noise model the graph has no ``uncertainty`` output and the runner's report says why (as fit)."""
    from roughtorch.export_pipeline import output_names, pipeline_config
    from roughtorch.io.capture import load_capture
    from roughtorch.sim import example_capture

    cap = load_capture(example_capture())
    cfg = pipeline_config(cap)
    assert cfg.noise is None and "uncertainty" not in output_names(cfg)


def test_mapping_start_table_ready_before_tracing(tmp_path):
    """The mapping's inverse (start) table is built or read when the graph is built, not lazily under export
    tracing (where building it failed: ``.numpy()`` of a traced tensor, on a machine without the cache)."""
    from roughtorch.export_pipeline import CaptureGraph, pipeline_config
    from roughtorch.io.capture import load_capture
    from roughtorch.mapping import get_table

    _sh9_capture(tmp_path / "capture")
    cap = load_capture(tmp_path / "capture")
    table = get_table("ward")
    table.inverse = None  # forget the memoised inverse: the graph must fetch it itself
    graph = CaptureGraph(pipeline_config(cap, "auto", "lstsq", "ward"), cap)
    assert graph.table is table and table.inverse is not None
