"""The error-analysis scripts (``scripts/fig*_*.py``): each ``--quick`` run writes its PNG and CSV,
and the CSV's key numbers satisfy physics-based checks.

Tolerances and why:

* Fig. 2: the estimate from a float64 simulation equals the exact second moments to 1e-9 relative (the SH
  solve is exact linear algebra; measured ~1e-12); the quadrature agrees with a 4x denser rule to 1e-3
  (documented ~1e-5 near normal view, up to ~5e-4 for narrow lobes at 75 deg); the narrow-lobe Ward limit
  sigma = sqrt(2) alpha at normal view holds to 1% at alpha = 0.02 (O(alpha^2) correction ~0.2%); the
  in-plane axis at 60 deg view follows sqrt(2) alpha cos(60 deg) to 2%; the Fresnel ratio of the albedo at
  normal view is F0 = 0.1 (to 2%: Schlick varies by <1e-4 across a narrow lobe) and the roughness ratio stays
  within 3% (Fresnel varies across the lobe only at grazing view).
* Fig. 3: the albedo division removes Fresnel from sigma to 6% up to 80 deg while the albedo itself changes
  by > 2x; sigma_u (across the plane of incidence) changes by < 3% up to 40 deg (Ward: 0.1%).
* Fig. 4: at normal view the recovered tangent azimuth is exact to float32 (< 1e-2 deg); at 45 deg view
  the median azimuth error stays below 2 deg.
* Fig. 5: the continuous emitter reproduces the exact moments (cv < 1e-3), the 18 deg LED sphere breaks
  down (cv > 10%) at sigma ~ 0.07 and is reliable (cv < 2%) at sigma ~ 0.45, and a denser layout is better.
"""
from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _run(name: str, out: Path) -> None:
    proc = subprocess.run([sys.executable, str(SCRIPTS / f"{name}.py"), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _png_ok(path: Path) -> None:
    assert path.exists()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 10_000


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("figures")


def test_fig2_roughness_accuracy(out):
    _run("fig2_roughness_accuracy", out)
    _png_ok(out / "fig2_roughness_accuracy.png")
    rows = _rows(out / "fig2_roughness_accuracy.csv")
    assert {r["model"] for r in rows} == {"ward", "ashikhmin_shirley"}
    for r in rows:
        assert float(r["method_rel_err_f64"]) < 1e-9
        assert float(r["quadrature_rel_err"]) < 1e-3
    w = [r for r in rows if r["model"] == "ward" and float(r["alpha"]) == pytest.approx(0.02)]
    w0 = next(r for r in w if float(r["view_deg"]) == 0.0)
    w60 = next(r for r in w if float(r["view_deg"]) == 60.0)
    assert float(w0["scale_u"]) == pytest.approx(math.sqrt(2), rel=1e-2)
    assert float(w0["scale_v"]) == pytest.approx(math.sqrt(2), rel=1e-2)
    assert float(w60["scale_u"]) == pytest.approx(math.sqrt(2), rel=1e-2)
    assert float(w60["scale_v"]) == pytest.approx(math.sqrt(2) * 0.5, rel=2e-2)
    # rough lobes fall below the narrow-lobe limit (horizon, cosine, normalisation)
    w0r = [r for r in rows if r["model"] == "ward" and float(r["view_deg"]) == 0.0]
    assert float(w0r[-1]["scale_u"]) < float(w0r[0]["scale_u"]) - 0.1
    a = [r for r in rows if r["model"] == "ashikhmin_shirley"]
    for r in a:
        assert abs(float(r["fresnel_sigma_ratio"]) - 1) < 3e-2
        if float(r["view_deg"]) == 0.0:
            assert float(r["fresnel_albedo_ratio"]) == pytest.approx(0.1, rel=2e-2)


def test_fig3_view_independence(out):
    _run("fig3_view_independence", out)
    _png_ok(out / "fig3_view_independence.png")
    rows = _rows(out / "fig3_view_independence.csv")
    for model in ("ward", "ashikhmin_shirley"):
        r = [x for x in rows if x["model"] == model]
        assert float(r[-1]["theta_hi_deg"]) >= 80.0
        for x in r:
            assert abs(float(x["fresnel_sigma_u_ratio"]) - 1) < 6e-2
            assert abs(float(x["fresnel_sigma_v_ratio"]) - 1) < 6e-2
            if float(x["theta_hi_deg"]) <= 40.0:
                assert abs(float(x["sigma_u_rel"]) - 1) < 3e-2
        # Fresnel raises the albedo toward grazing view by more than 2x relative to F = 1
        assert float(r[-1]["fresnel_albedo_ratio"]) > 2 * float(r[0]["fresnel_albedo_ratio"])
        # the in-plane axis is foreshortened like cos(theta_v)
        mid = [x for x in r if float(x["theta_hi_deg"]) <= 60.0]
        for x in mid:
            assert float(x["sigma_v_rel_over_cos"]) == pytest.approx(1.0, abs=5e-2)


def test_fig4_tangent_recovery(out):
    _run("fig4_tangent_recovery", out)
    _png_ok(out / "fig4_tangent_recovery.png")
    rows = {float(r["view_deg"]): r for r in _rows(out / "fig4_tangent_recovery.csv")}
    assert set(rows) == {0.0, 45.0}
    for r in rows.values():
        assert int(r["valid_pixels"]) == int(r["disk_pixels"]) > 100
        assert float(r["err_median_deg"]) <= float(r["err_p95_deg"]) <= float(r["err_max_deg"])
    assert float(rows[0.0]["err_max_deg"]) < 1e-2
    assert float(rows[45.0]["err_median_deg"]) < 2.0
    # the lobe is elongated along the tangent: measured sigma_u / sigma_v ~ alpha_u / alpha_v
    assert float(rows[0.0]["sigma_u_median"]) / float(rows[0.0]["sigma_v_median"]) > 2.0


def test_fig5_led_resolution(out):
    _run("fig5_led_resolution", out)
    _png_ok(out / "fig5_led_resolution.png")
    rows = _rows(out / "fig5_led_resolution.csv")
    by = {}
    for r in rows:
        by.setdefault(r["curve"], []).append(r)
    cont = by["continuous"]
    assert all(float(r["cv"]) < 1e-3 and abs(float(r["bias"])) < 1e-3 for r in cont)
    led18 = next(v for k, v in by.items() if k.startswith("LED 18"))
    led9 = next(v for k, v in by.items() if k.startswith("LED 9"))
    assert 140 <= int(led18[0]["curve"].split("(")[1].split()[0]) <= 160  # ~150 LEDs
    narrow, rough = led18[0], led18[-1]
    assert float(narrow["sigma_true"]) < 0.1 < 0.3 < float(rough["sigma_true"])
    assert float(narrow["cv"]) > 0.10
    assert float(rough["cv"]) < 0.02
    assert float(led9[0]["cv"]) < float(led18[0]["cv"])
    thr = {r["curve"]: r for r in _rows(out / "fig5_thresholds.csv")}
    t18 = next(v for k, v in thr.items() if k.startswith("LED 18"))
    assert 0.1 < float(t18["sigma_at_cv_0.05"]) < 0.3
    assert float(t18["nyquist_sigma_min_nominal"]) == pytest.approx(0.2, rel=1e-6)
    # the shot-noise curve agrees with the propagated standard errors (roughtorch.uncertainty): the pixels'
    # errors in units of their predicted standard error have a spread of 1 within 20 % (one noise draw over
    # ~100-200 pixels: sampling error ~7 %), and the predicted spatial variation matches within 25 %, where the
    # lobe is resolved (sigma > 0.1; at sigma 0.07, SNR 300 the relative error is ~16 % and a third of the
    # pixels are masked)
    noisy = [r for k, v in by.items() if "shot noise" in k for r in v if float(r["sigma_true"]) > 0.1]
    assert noisy
    for r in noisy:
        assert 0.8 <= float(r["noise_z_std"]) <= 1.2, r
        assert 0.75 <= float(r["cv_predicted"]) / float(r["cv"]) <= 1.25, r
