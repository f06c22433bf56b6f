"""The ``roughtorch`` command line: fit / info / demo help, outputs per spec, exit codes, quiet mode."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from roughtorch.cli import COMMANDS, main
from roughtorch.estimator import MAP_CHANNELS
from roughtorch.io import read_exr, read_image
from roughtorch.patterns import PAPER_ISOTROPIC_7, SH_9

from ..capture_factory import write_capture


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    write_capture(root / "cap", SH_9, size=12, extra={"operator": "test bench", "notes": [1, 2]})
    rc = main(["fit", str(root / "cap"), "--out", str(root / "out"), "--quiet"])
    assert rc == 0
    return root


@pytest.mark.parametrize("cmd", COMMANDS)
def test_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    assert f"roughtorch {cmd}" in capsys.readouterr().out


def test_outputs_exactly_per_spec(fitted):
    out = fitted / "out"
    exrs = sorted(p.stem for p in out.glob("*.exr"))
    assert exrs == sorted(MAP_CHANNELS)
    for stem, names in MAP_CHANNELS.items():
        im = read_exr(out / f"{stem}.exr", channels=names)
        assert im.channels == names and im.dtype_on_disk == "float32"
        assert np.isfinite(im.data).all()
    mask = read_exr(out / "mask.exr", channels=("Y",)).data
    assert set(np.unique(mask)) <= {0.0, 1.0}
    previews = sorted(p.name for p in (out / "previews").iterdir())
    assert "roughness.png" in previews and "tangent.png" in previews and "specular_normal.png" in previews
    im = read_image(out / "previews" / "roughness.png")
    assert im.bit_depth == 8 and im.channels == ("R", "G", "B")
    report = json.loads((out / "report.json").read_text())
    assert report["method"]["name"] == "full"
    assert report["capture_extra_fields"] == {"operator": "test bench", "notes": [1, 2]}
    assert set(report["statistics"]) == set(MAP_CHANNELS) - {"mask"}
    assert report["statistics"]["roughness"]["sigma_u"]["median"] > 0
    assert {"roughtorch", "torch", "numpy", "python"} <= set(report["versions"])
    assert {"validate_s", "load_s", "fit_s"} <= set(report["timings"])
    assert not [p for p in fitted.iterdir() if p.name.startswith(".out.")]


def test_isotropic_outputs_no_tangent(tmp_path):
    write_capture(tmp_path / "cap", PAPER_ISOTROPIC_7, size=10, anisotropic=False)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert not (tmp_path / "out" / "tangent.exr").exists()
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["method"]["name"] == "isotropic"
    assert any("tangent.exr not written" in w for w in report["warnings"])


def test_method_override(tmp_path):
    write_capture(tmp_path / "cap", SH_9, size=10)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet", "--method", "isotropic"]) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["method"]["name"] == "isotropic"
    r = read_exr(tmp_path / "out" / "roughness.exr", channels=("sigma_u", "sigma_v")).data
    np.testing.assert_array_equal(r[0], r[1])


def test_summary_line_unless_quiet(tmp_path, capsys):
    write_capture(tmp_path / "cap", SH_9, size=8)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "method full" in out and "object pixels valid" in out
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out2"), "--quiet"]) == 0
    assert capsys.readouterr().out == ""


def test_info(fitted, capsys):
    assert main(["info", str(fitted / "cap")]) == 0
    out = capsys.readouterr().out
    assert "setup:        continuous" in out
    assert "conditions:   9" in out and "pair" in out
    assert "full       yes" in out and "auto picks:   full" in out
    assert "problems:     none" in out


def test_info_reports_problems(tmp_path, capsys):
    write_capture(tmp_path / "cap", PAPER_ISOTROPIC_7, size=8, anisotropic=False)
    m = json.loads((tmp_path / "cap" / "capture.json").read_text())
    (tmp_path / "cap" / m["images"][3]["file"]).write_bytes(b"garbage")
    assert main(["info", str(tmp_path / "cap")]) == 2
    cap = capsys.readouterr()
    assert "full       no:" in cap.out and "isotropic  yes" in cap.out
    assert "images[3].file" in cap.err and len(cap.err.strip().splitlines()) == 1


def test_internal_error_exit_1_and_debug(tmp_path, capsys, monkeypatch):
    write_capture(tmp_path / "cap", SH_9, size=8)
    import roughtorch.pipeline as pl

    def boom(*a, **k):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(pl, "load_responses", boom)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "internal error" in err and "kaboom" in err and "Traceback" not in err
    assert main(["--debug", "fit", str(tmp_path / "cap"), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert "Traceback" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_python_dash_m_roughtorch(fitted):
    """The module entry point runs as a subprocess (no TTY: progress bars are off), exit 2 on bad input."""
    r = subprocess.run([sys.executable, "-m", "roughtorch", "info", str(fitted / "nope")], capture_output=True,
                       text=True, cwd=Path(__file__).resolve().parents[2], timeout=120)
    assert r.returncode == 2
    assert "capture manifest not found" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_demo_small(tmp_path, capsys):
    """The demo pipeline end to end on a small object: table printed, maps and captures written atomically."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--size", "20", "--leds", "300", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "led_sphere" in text and "continuous" in text and "led_sphere+noise" in text
    errors = json.loads((out / "errors.json").read_text())
    for run in ("led_sphere", "continuous"):  # noiseless: exact up to float32
        assert errors[run]["sigma_u_med_%"] < 0.1 and errors[run]["spec_normal_med_deg"] < 0.01
        assert (out / run / "maps" / "roughness.exr").exists()
        assert (out / run / "capture" / "capture.json").exists()
        text = (out / run / "maps" / "report.json").read_text()
        assert ".demo.tmp-" not in text  # the reports name where the files are, not the renamed-away folder
        report = json.loads(text)
        assert report["inputs"]["capture"].startswith(str(out.absolute() / run / "capture"))
        assert Path(report["inputs"]["capture"]).exists()
    assert main(["demo", "--out", str(out), "--size", "20", "--quiet"]) == 2  # folder holds files
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".demo.")]


def test_fit_model_ward_refine_end_to_end(tmp_path):
    """A simulated anisotropic Ward sphere (roughtorch.sim, 16 x 16, 30 deg view): ``fit --model ward --refine``
    writes brdf_ward.exr, the report says refinement on, and no pixel's data term got worse."""
    import math

    from roughtorch.sim import Material, simulate_capture, sphere_scene
    from roughtorch.sim.capture_writer import write_capture as write_sim

    scene = sphere_scene(16, view_angle=math.radians(30.0))
    mat = Material("ward", {"alpha_u": 0.25, "alpha_v": 0.12})
    write_sim(simulate_capture(scene, mat, SH_9), tmp_path / "cap", ground_truth=False)
    out = tmp_path / "out"
    assert main(["fit", str(tmp_path / "cap"), "--out", str(out), "--quiet", "--model", "ward", "--refine",
                 "--refine-iterations", "6", "--no-previews"]) == 0
    im = read_exr(out / "brdf_ward.exr", channels=("alpha_u", "alpha_v"))
    assert np.isfinite(im.data).all()
    assert not (out / "lobe_axis.exr").exists()  # kept in memory for the mapping, not an output
    rep = json.loads((out / "report.json").read_text())["mapping"]
    assert rep["refinement"] == "on" and rep["emitter"] == "continuous"
    rr = rep["refinement_report"]
    assert rr["pixels_refined"] > 100 and rr["never_worse"] and rr["pixels_worse"] == 0
    assert rr["data_term_after_median"] <= rr["data_term_before_median"] and rr["iterations"] == 6
    mask = read_exr(out / "mapping_mask.exr", channels=("Y",)).data[0] > 0
    a = im.data[:, mask]
    assert abs(float(np.median(a[0])) / 0.25 - 1) < 0.05 and abs(float(np.median(a[1])) / 0.12 - 1) < 0.05
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "o2"), "--quiet", "--refine"]) == 2


def test_fit_model_led_sphere_uses_stage_table(tmp_path, monkeypatch):
    """An LED-sphere capture (142 LEDs): ``fit --model ward`` builds the stage-aware table for its lights.csv on
    first use (a tiny grid injected here to stay fast), caches it, reuses it, and the report says which."""
    import functools

    from roughtorch import mapping as M
    from roughtorch.calib.leds import geodesic_layout
    from roughtorch.mapping import build as MB
    from roughtorch.patterns import LEDEmitter
    from roughtorch.sim import Material, QuadratureRule, simulate_capture, sphere_scene
    from roughtorch.sim.capture_writer import write_capture as write_sim

    lay = geodesic_layout(142)
    em = LEDEmitter(lay.directions, lay.weights)
    res = simulate_capture(sphere_scene(12), Material("ward", {"alpha_u": 0.3, "alpha_v": 0.3}), SH_9, emitter=em)
    write_sim(res, tmp_path / "cap", ground_truth=False)
    monkeypatch.setenv("ROUGHTORCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(MB, "_MEMO", {})
    calls = []
    tiny = M.TableGrid(n_alpha=4, n_q=2, n_phi=2, n_theta=4, alpha_min=0.05, alpha_max=0.5, theta_max_deg=60)
    real = functools.partial(M.build_table, grid=tiny, n_rot=3, accuracy_points=0, rule=QuadratureRule(8, 8))
    monkeypatch.setattr(MB, "build_table", lambda model, leds=None, **k: calls.append(model) or real(model, leds))
    args = ["fit", str(tmp_path / "cap"), "--quiet", "--model", "ward", "--no-previews"]
    assert main(args + ["--out", str(tmp_path / "o1")]) == 0
    rep = json.loads((tmp_path / "o1" / "report.json").read_text())["mapping"]
    assert calls == ["ward"] and rep["emitter"] == "leds" and rep["table_source"] == "built"
    assert rep["lights_file"].endswith("lights.csv") and rep["sigma_floor"] > 0 and rep["refinement"] == "off"
    from roughtorch.io.capture import load_capture

    cap = load_capture(tmp_path / "cap")
    lay_hash = M.layout_hash(cap.lights.directions, cap.lights.weights)
    assert lay_hash in rep["table"].replace("-", " ") or lay_hash in rep["table_file"]
    assert (tmp_path / "cache" / "lut" / Path(rep["table_file"]).name).is_file()
    monkeypatch.setattr(MB, "_MEMO", {})
    assert main(args + ["--out", str(tmp_path / "o2")]) == 0
    rep2 = json.loads((tmp_path / "o2" / "report.json").read_text())["mapping"]
    assert calls == ["ward"] and rep2["table_source"] == "cache" and rep2["table_file"] == rep["table_file"]
    assert (tmp_path / "o2" / "brdf_ward.exr").is_file()


def _modes(root: Path) -> set[tuple[str, int]]:
    import stat

    return {("d" if p.is_dir() else "f", stat.S_IMODE(p.stat().st_mode)) for p in [root, *root.rglob("*")]}


def test_out_parents_umask_and_stale_temporaries(tmp_path):
    """``--out results/run1`` creates ``results/`` (mkdir -p); files 0644 and folders 0755 under umask 022
    (not mkstemp's 0600); a killed run's old temporary folder beside it is removed, a young one is listed."""
    import os
    import time

    write_capture(tmp_path / "cap", SH_9, size=10)
    old_mask = os.umask(0o022)
    try:
        out = tmp_path / "results" / "run1"
        assert main(["fit", str(tmp_path / "cap"), "--out", str(out), "--quiet"]) == 0
        assert _modes(out) == {("d", 0o755), ("f", 0o644)}
        report = json.loads((out / "report.json").read_text())
        assert report["temporary_folders"] == {"removed": [], "left": []}
        dead = tmp_path / "results" / ".run2.tmp-killed"
        (dead / "previews").mkdir(parents=True)
        (dead / "roughness.exr").write_bytes(b"partial")
        t = time.time() - 2 * 86400
        os.utime(dead, (t, t))
        young = tmp_path / "results" / ".run2.tmp-recent"
        young.mkdir()
        assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "results" / "run2"), "--quiet"]) == 0
        report = json.loads((tmp_path / "results" / "run2" / "report.json").read_text())
        assert report["temporary_folders"]["removed"] == [str(dead)]
        assert [d["path"] for d in report["temporary_folders"]["left"]] == [str(young)]
        assert not dead.exists() and young.exists()
        assert sorted(p.name for p in (tmp_path / "results").iterdir()) == [".run2.tmp-recent", "run1", "run2"]
    finally:
        os.umask(old_mask)


def test_out_below_a_file_is_refused(tmp_path, capsys):
    write_capture(tmp_path / "cap", SH_9, size=10)
    (tmp_path / "afile").write_text("x")
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "afile" / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "afile" in err[0] and "--out" in err[0] and "not a folder" in err[0]


def test_masked_pixels_counted_once_by_primary_reason(tmp_path):
    """Without a mask the background fails several tests at once; the report counts each masked pixel
    once (primary reason), the reason map and ``masked_pixels_by_flag`` keep every flag."""
    from roughtorch.estimator import REASON_TEXT, Reason
    from roughtorch.pipeline import PRIMARY_REASON_ORDER

    cap = write_capture(tmp_path / "cap", SH_9, size=12, mask=False)
    from roughtorch.io import write_exr

    for entry in cap["manifest"]["images"]:  # a black background, as a real photograph without a mask has
        f = tmp_path / "cap" / entry["file"]
        write_exr(f, read_exr(f).data * cap["mask"][None], ("R", "G", "B"))
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    reason = read_exr(tmp_path / "out" / "mask.exr", channels=("Y",)).data[0] == 0
    n_masked = report["object_pixels"] - report["valid_pixels"]
    assert n_masked == int(reason.sum()) > 0
    by = report["masked_pixels_by_reason"]
    assert sum(by.values()) == n_masked  # each masked pixel once
    m0 = REASON_TEXT[Reason.NONPOSITIVE_M0]
    assert by == {m0: n_masked}  # black background: M0 = 0 is the cause, listed once
    flags = report["masked_pixels_by_flag"]
    assert flags[m0] == n_masked and len(flags) >= 2 and sum(flags.values()) > n_masked  # several flags each
    warning = next(w for w in report["warnings"] if "object pixels masked" in w)
    assert warning.endswith(f"by primary reason: {m0}: {n_masked}")
    assert PRIMARY_REASON_ORDER[:3] == (Reason.INVALID_INPUT, Reason.NO_SIGNAL, Reason.NONPOSITIVE_M0)
    assert set(PRIMARY_REASON_ORDER) == set(Reason)


def test_reason_counts_priority():
    from roughtorch.estimator import REASON_TEXT, Reason
    from roughtorch.pipeline import _reason_counts

    R = Reason
    reason = np.array([[R.NO_SIGNAL | R.NONPOSITIVE_M0 | R.ILL_CONDITIONED | R.NO_DIFFUSE,
                        R.NONPOSITIVE_M0 | R.UNRESOLVED_VARIANCE, R.UNRESOLVED_VARIANCE | R.NO_DIFFUSE,
                        R.INVALID_INPUT | R.NO_SIGNAL, 0, R.OUTSIDE_MASK]], dtype=np.int32)
    sel = np.array([[True, True, True, True, True, False]])
    primary, every = _reason_counts(reason, sel)
    T = REASON_TEXT
    assert primary == {T[R.INVALID_INPUT]: 1, T[R.NO_SIGNAL]: 1, T[R.NONPOSITIVE_M0]: 1, T[R.UNRESOLVED_VARIANCE]: 1}
    assert every == {T[R.NO_SIGNAL]: 2, T[R.NONPOSITIVE_M0]: 2, T[R.ILL_CONDITIONED]: 1, T[R.NO_DIFFUSE]: 2,
                     T[R.UNRESOLVED_VARIANCE]: 2, T[R.INVALID_INPUT]: 1}


def test_fit_compile_flag_compiles_the_estimator_blocks(tmp_path, monkeypatch):
    """``fit --compile`` turns on Estimator.compile_blocks (CPU); the maps are the same files (this capture's
    blocks are shorter than Estimator.block_pixels, so they run eagerly: the plumbing is what is checked;
    tests/test_fast_path.py checks compiled blocks against eager ones)."""
    from roughtorch.estimator import Estimator

    calls = []
    real = Estimator.compile_blocks
    monkeypatch.setattr(Estimator, "compile_blocks", lambda self, *a, **k: calls.append(self) or real(self, *a, **k))
    write_capture(tmp_path / "cap", SH_9, size=12)
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert not calls
    assert main(["fit", str(tmp_path / "cap"), "--out", str(tmp_path / "b"), "--quiet", "--compile"]) == 0
    assert len(calls) == 1
    for stem, names in MAP_CHANNELS.items():
        a, b = (read_exr(tmp_path / d / f"{stem}.exr", channels=names).data for d in "ab")
        np.testing.assert_array_equal(a, b, err_msg=stem)
    # the tiles (256², this 12² capture one of them) are shorter than a compiled block: the report says so
    warns = {d: json.loads((tmp_path / d / "report.json").read_text())["warnings"] for d in "ab"}
    note = [w for w in warns["b"] if w.startswith("--compile:")]
    assert not any(w.startswith("--compile:") for w in warns["a"])
    assert len(note) == 1 and note[0].startswith("--compile: tiles of 12x12 pixels are smaller than the estimator's "
                                                 "compiled blocks of 131072 pixels")
