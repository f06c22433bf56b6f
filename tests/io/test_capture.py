"""capture.json parsing and validation (roughtorch.io.capture): schema, semantics, grouping, fuzz."""
from __future__ import annotations

import copy
import json
import math

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roughtorch.errors import CaptureError, RoughtorchError
from roughtorch.io.capture import load_capture, load_led_emitter, parse_manifest
from roughtorch.io.manifest import FORMAT, capture_schema, json_path, schema_path
from roughtorch.patterns import LIMITED_7, SH_9, preset

from ..capture_factory import write_capture


def base_manifest() -> dict:
    return {
        "format": FORMAT,
        "setup": "led_sphere",
        "camera": {"model": "orthographic", "width": 4, "height": 4, "view": [0, 0, 1], "up": [0, 1, 0]},
        "images": [
            {"file": "a.exr", "pattern": "const", "polarization": "cross"},
            {"file": "b.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
            {"file": "c.exr", "pattern": {"A": [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "b": [0, 0, 0], "c": 0},
             "polarization": "cross"},
            {"file": "d.exr", "pattern": "zz", "polarization": "parallel"},
        ],
    }


def parse(m, **kw):
    return parse_manifest(m, file="capture.json", root="/nonexistent", check_files=False, **kw)


def error_of(m) -> str:
    with pytest.raises(CaptureError) as e:
        parse(m)
    text = str(e.value)
    assert "\n" not in text
    return text


def test_schema_is_shipped_and_valid():
    assert schema_path().is_file()
    schema = capture_schema()
    jsonschema.validators.validator_for(schema).check_schema(schema)
    jsonschema.validate(base_manifest(), schema)


def test_spec_example_parses(tmp_path):
    """The spec's own example manifest (with its files) loads."""
    (tmp_path / "img").mkdir()
    for f in ("img/const_cross.exr", "img/const_par.exr", "img/custom.exr", "img/olat_017.exr", "mask.png", "dark.exr"):
        (tmp_path / f).write_bytes(b"x")
    (tmp_path / "lights.csv").write_text("x,y,z,weight\n" + "0,0,1,0.1\n" * 20)
    m = {
        "format": "roughtorch.capture/1", "setup": "led_sphere",
        "camera": {"model": "orthographic", "width": 256, "height": 256, "view": [0, 0, 1], "up": [0, 1, 0]},
        "lights": "lights.csv", "coverage_deg": 90, "mask": "mask.png", "dark": "dark.exr",
        "images": [
            {"file": "img/const_cross.exr", "pattern": "const", "polarization": "cross"},
            {"file": "img/const_par.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
        ],
    }
    (tmp_path / "capture.json").write_text(json.dumps(m))
    cap = load_capture(tmp_path)
    assert cap.setup == "led_sphere" and len(cap.lights) == 20 and cap.coverage() is None
    assert [c.mode for c in cap.conditions] == ["pair"]
    # the spec's custom + OLAT entries: a custom pattern at 45 degrees alone is not a complete group
    m["images"].append({"file": "img/custom.exr", "pattern": {"A": [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "b": [0, 0, 0],
                                                              "c": 0}, "polarization": 45})
    (tmp_path / "capture.json").write_text(json.dumps(m))
    with pytest.raises(CaptureError, match=r"images\[2\]\.polarization"):
        load_capture(tmp_path)


def test_grouping_and_patterns():
    cap = parse(base_manifest())
    assert len(cap.conditions) == 2
    c0, c1 = cap.conditions
    assert c0.mode == c1.mode == "pair"
    assert [g.key for g in c0.groups] == ["parallel", "cross"]
    assert cap.pattern_set.names == ["const", "custom"]
    # the explicit polynomial equals the zz preset: both entries are one condition
    assert cap.pattern_set.patterns[1].A == preset("zz").A
    assert cap.images[1].exposure == 0.5
    assert cap.has_diffuse and not cap.olat


def test_gain_multiplies_pattern():
    m = base_manifest()
    m["images"][0]["pattern"] = {"c": 1, "gain": 2.0}
    m["images"][1]["pattern"] = {"c": 1, "gain": 2.0}
    m["images"][2]["gain"] = 3.0
    m["images"][3]["gain"] = 3.0
    cap = parse(m)
    assert cap.pattern_set.c.tolist() == [2.0, 0.0]
    assert cap.pattern_set.A[1, 2, 2] == 3.0


def test_unknown_top_level_fields_kept():
    m = base_manifest()
    m["operator"] = {"name": "A. Person"}
    m["session"] = 7
    cap = parse(m)
    assert cap.extra == {"operator": {"name": "A. Person"}, "session": 7}


@pytest.mark.parametrize(
    "mutate, needles",
    [
        (lambda m: m.update(format="roughtorch.capture/0"), ["format", "roughtorch.capture/1"]),
        (lambda m: m.pop("setup"), ["setup", "missing"]),
        (lambda m: m.update(setup="moon"), ["setup", "led_sphere"]),
        (lambda m: m["images"][2].update(extra=1), ["images[2]", "extra"]),
        (lambda m: m["images"][1].pop("polarization"), ["images[1].polarization", "missing"]),
        (lambda m: m["images"][1].update(polarization="diag"), ["images[1].polarization", "cross"]),
        (lambda m: m["images"][1].update(exposure=-1), ["images[1].exposure", "positive"]),
        (lambda m: m["images"][0].update(light=3), ["images[0]", "exactly one of pattern or light"]),
        (lambda m: m["images"][0].pop("pattern"), ["images[0]", "exactly one of pattern or light"]),
        (lambda m: m["images"][0].update(pattern="sh:4,0"), ["images[0].pattern", "sh:4,0"]),
        (lambda m: m["images"][0].update(pattern={"A": [[0, 1, 0], [0, 0, 0], [0, 0, 0]]}), ["images[0].pattern", "symmetric"]),
        (lambda m: m["images"][0].update(pattern={"b": [1, 2]}), ["images[0].pattern"]),
        (lambda m: m.update(images=[]), ["images", "non-empty"]),
        (lambda m: m["camera"].update(model="fisheye"), ["camera.model", "orthographic"]),
        (lambda m: m["camera"].pop("width"), ["camera.width", "missing"]),
        (lambda m: m["camera"].update(up=[0, 0, 1]), ["camera.up", "parallel"]),
        (lambda m: m.update(coverage_deg=0), ["coverage_deg"]),
        (lambda m: m.update(dark={"cross": "d.exr"}), ["dark", "parallel"]),
        (lambda m: m["images"][0].update(light=0) or m["images"][0].pop("pattern"), ["images[0].light", "lights"]),
        (lambda m: m["images"].pop(1), ["images[0].polarization", "no parallel image"]),
    ],
)
def test_errors_name_file_field_expectation(mutate, needles):
    m = base_manifest()
    mutate(m)
    text = error_of(m)
    assert text.startswith("capture.json: ")
    for n in needles:
        assert n in text, (n, text)


def test_top_level_not_an_object():
    assert "expected a JSON object" in error_of([1, 2, 3])


def test_malformed_and_missing_files(tmp_path):
    with pytest.raises(CaptureError, match="capture manifest not found"):
        load_capture(tmp_path)
    (tmp_path / "capture.json").write_text("{not json")
    with pytest.raises(CaptureError, match=r"capture.json: malformed JSON at line 1 column 2"):
        load_capture(tmp_path)
    (tmp_path / "capture.json").write_text('{"format": NaN}')
    with pytest.raises(CaptureError, match="malformed JSON"):
        load_capture(tmp_path)
    (tmp_path / "capture.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CaptureError, match="UTF-8"):
        load_capture(tmp_path)
    (tmp_path / "capture.json").write_text(json.dumps(base_manifest()))
    with pytest.raises(CaptureError, match=r"images\[0\]\.file: file not found"):
        load_capture(tmp_path)


def test_series_and_none_modes():
    m = base_manifest()
    m["images"] = [{"file": f"{a}.exr", "pattern": "const", "polarization": a} for a in (0, 60, 120)]
    cap = parse(m)
    assert cap.conditions[0].mode == "series" and cap.conditions[0].angles == [0.0, 60.0, 120.0]
    m["images"] = [{"file": f"{a}.exr", "pattern": "const", "polarization": a} for a in (0, 180, 45)]
    assert "3 distinct angles" in error_of(m)  # 0 and 180 are one angle modulo 180
    m["images"] = [{"file": "n.exr", "pattern": "const", "polarization": "none"},
                   {"file": "x.exr", "pattern": "x", "polarization": "none"}]
    cap = parse(m)
    assert not cap.has_diffuse and cap.polarization_modes == ["none"]
    m["images"].append({"file": "y.exr", "pattern": "y", "polarization": "cross"})
    m["images"].append({"file": "y2.exr", "pattern": "y", "polarization": "parallel"})
    assert "unpolarized" in error_of(m)


def test_olat_manifest(tmp_path):
    (tmp_path / "lights.csv").write_text("x,y,z,weight\n0,0,2,0.5\n1,0,0,0.25\n0,1,0,0.25\n")
    m = base_manifest()
    m["lights"] = "lights.csv"
    m["images"] = [{"file": f"l{i}{p}.exr", "light": i, "polarization": p} for i in range(3) for p in ("cross", "parallel")]
    cap = parse_manifest(m, file=tmp_path / "capture.json", check_files=False)
    assert cap.olat and len(cap.conditions) == 3
    assert cap.pattern_set.names == list(SH_9)
    np.testing.assert_allclose(cap.lights.directions[0].numpy(), [0, 0, 1])
    m["setup"] = "lcd_panel"
    assert parse_manifest(m, file=tmp_path / "capture.json", check_files=False).pattern_set.names == list(LIMITED_7)
    m["images"][0]["light"] = 3
    with pytest.raises(CaptureError, match=r"images\[0\]\.light: LED index 3 out of range"):
        parse_manifest(m, file=tmp_path / "capture.json", check_files=False)
    m["images"][0]["light"] = 0
    m["images"].append({"file": "p.exr", "pattern": "const", "polarization": "cross"})
    with pytest.raises(CaptureError, match="mixes one-light-at-a-time"):
        parse_manifest(m, file=tmp_path / "capture.json", check_files=False)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("", "empty"),
        ("a,b,c,d\n1,2,3,4\n", "header"),
        ("x,y,z,weight\n", "no LED rows"),
        ("x,y,z,weight\n0,0,1\n", "line 2"),
        ("x,y,z,weight\n0,0,0,1\n", "non-zero"),
        ("x,y,z,weight\n0,0,1,-1\n", "weight"),
        ("x,y,z,weight\n0,0,1,nan\n", "finite"),
    ],
)
def test_lights_csv_errors(tmp_path, text, needle):
    p = tmp_path / "lights.csv"
    p.write_text(text)
    with pytest.raises(CaptureError, match=needle) as e:
        load_led_emitter(p)
    assert str(p) in str(e.value)


def test_json_path():
    assert json_path(["images", 3, "polarization"]) == "images[3].polarization"
    assert json_path([]) == "$"


def test_coverage_for_limited_setups(tmp_path):
    write_capture(tmp_path / "c", LIMITED_7, size=4, setup="lcd_panel", coverage_deg=50)
    cap = load_capture(tmp_path / "c")
    axis, half = cap.coverage()
    np.testing.assert_allclose(axis.numpy(), [0, 0, 1])
    assert math.isclose(half, math.radians(50))


# --------------------------------------------------------------------------------------------- fuzz
_json = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 300) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8) | st.sampled_from(["cross", "parallel", "none", "const", "sh:2,1", "x", FORMAT]),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(
        st.sampled_from(["file", "pattern", "light", "polarization", "exposure", "gain", "A", "b", "c", "model",
                         "width", "height", "view", "up", "K", "images", "setup", "format", "camera", "dark",
                         "lights", "mask", "coverage_deg", "zz"]) | st.text(max_size=4), children, max_size=5),
    max_leaves=20,
)

_KEYS = ["format", "setup", "camera", "images", "lights", "coverage_deg", "mask", "dark"]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_json)
def test_fuzz_random_json(value):
    try:
        parse(value)
    except CaptureError:
        pass


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_mutated_manifest(data):
    m = copy.deepcopy(base_manifest())
    for _ in range(data.draw(st.integers(1, 3))):
        where = data.draw(st.sampled_from(["top", "image", "camera", "pattern"]))
        value = data.draw(_json)
        if where == "top":
            m[data.draw(st.sampled_from(_KEYS))] = value
        elif where == "image" and isinstance(m.get("images"), list) and m["images"]:
            e = m["images"][data.draw(st.integers(0, len(m["images"]) - 1))]
            if isinstance(e, dict):
                e[data.draw(st.sampled_from(["file", "pattern", "light", "polarization", "exposure", "gain"]))] = value
        elif where == "camera" and isinstance(m.get("camera"), dict):
            m["camera"][data.draw(st.sampled_from(["model", "width", "height", "view", "up", "K", "R", "t"]))] = value
        elif isinstance(m.get("images"), list) and m["images"] and isinstance(m["images"][0], dict):
            m["images"][0]["pattern"] = value
    try:
        parse(m)
    except CaptureError:
        pass


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_fuzz_manifest_bytes(tmp_path_factory, blob):
    d = tmp_path_factory.mktemp("fz")
    (d / "capture.json").write_bytes(blob)
    try:
        load_capture(d)
    except CaptureError:
        pass


def test_only_documented_errors_escape_on_pathological_json(tmp_path):
    deep = "[" * 100000 + "]" * 100000
    (tmp_path / "capture.json").write_text(deep)
    with pytest.raises(RoughtorchError):
        load_capture(tmp_path)


def test_dark_keys_accept_angle_aliases():
    m = base_manifest()
    m["images"][0]["polarization"] = 90
    m["images"][1]["polarization"] = 0
    m["dark"] = {"cross": "dc.exr", "parallel": "dp.exr"}
    cap = parse(m)
    assert cap.conditions[0].mode == "pair"
    assert cap.dark_for(90.0)[1].name == "dc.exr" and cap.dark_for(0.0)[1].name == "dp.exr"
    m["dark"] = {"90": "dc.exr", "0": "dp.exr"}
    assert parse(m).dark_for("cross")[1].name == "dc.exr"
