import math

import pytest
import torch

from roughtorch.errors import PatternError, ShapeError
from roughtorch.patterns import (
    PRESET_NAMES,
    ConeEmitter,
    EvaluatePatterns,
    LEDEmitter,
    PatternSet,
    evaluate_patterns,
    parse_pattern,
    preset,
    real_sh,
    sh_polynomial,
)

from .lobes import polar_rule


def _dirs(n=257, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(n, 3, generator=g, dtype=dtype)
    return w / w.norm(dim=-1, keepdim=True)


# The spec's table, written out independently of the implementation.
def _spec_formula(name, w):
    x, y, z = w.unbind(-1)
    ax = {"x": x, "y": y, "z": z}
    if name == "const":
        return torch.ones_like(x)
    if name in ax:
        return (1 + ax[name]) / 2
    if name.startswith("-"):
        return (1 - ax[name[1:]]) / 2
    if name in ("xx", "yy", "zz"):
        return ax[name[0]] ** 2
    if name in ("xy", "xz", "yz"):
        return (1 + 2 * ax[name[0]] * ax[name[1]]) / 2
    l, m = (int(v) for v in name[3:].split(","))
    if l == 0:
        return torch.ones_like(x)
    poly = {
        (1, -1): y, (1, 0): z, (1, 1): x,
        (2, -2): x * y, (2, -1): y * z, (2, 0): 3 * z * z - 1, (2, 1): x * z, (2, 2): x * x - y * y,
    }[(l, m)]
    # max |Y_lm| over the sphere, found numerically on a dense grid (independent of the code's table)
    g = _dirs(200000, seed=5)
    gx, gy, gz = g.unbind(-1)
    gpoly = {
        (1, -1): gy, (1, 0): gz, (1, 1): gx,
        (2, -2): gx * gy, (2, -1): gy * gz, (2, 0): 3 * gz * gz - 1, (2, 1): gx * gz, (2, 2): gx * gx - gy * gy,
    }[(l, m)]
    mx = gpoly.abs().max()
    return (1 + poly / mx) / 2


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_matches_spec_formula(name):
    w = _dirs()
    got = preset(name)(w)
    want = _spec_formula(name, w)
    # the max|Y| reference is found on a grid: 1e-4 relative; the polynomial presets are exact
    atol = 1e-4 if name.startswith("sh:") and not name.startswith("sh:0") else 1e-14
    torch.testing.assert_close(got, want, rtol=0, atol=atol)


def test_spec_examples_exact():
    w = _dirs()
    torch.testing.assert_close(preset("sh:1,1")(w), preset("x")(w), rtol=0, atol=1e-15)
    torch.testing.assert_close(preset("sh:2,0")(w), (1 + 3 * w[:, 2] ** 2) / 4, rtol=0, atol=1e-15)
    torch.testing.assert_close(preset("sh:2,-2")(w), preset("xy")(w), rtol=0, atol=1e-15)
    torch.testing.assert_close(preset("sh:0,0")(w), torch.ones(len(w), dtype=w.dtype))


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_non_negative_and_bounded(name):
    v = preset(name)(_dirs(5000))
    assert v.min() >= -1e-12 and v.max() <= 1 + 1e-12


def test_real_sh_orthonormal_exact_quadrature():
    # product Gauss-Legendre x uniform phi is exact for polynomials of degree <= 4 in w
    w, q = polar_rule([0, 0, 1], [1, 0, 0], n_theta=8, n_phi=8)
    Y = real_sh(w)
    gram = torch.einsum("n,na,nb->ab", q, Y, Y)
    torch.testing.assert_close(gram, torch.eye(9, dtype=torch.float64), rtol=0, atol=1e-13)


def test_sh_polynomial_equals_real_sh():
    w = _dirs()
    Y = real_sh(w)
    for l in range(3):
        for m in range(-l, l + 1):
            torch.testing.assert_close(sh_polynomial(l, m)(w), Y[:, l * (l + 1) + m], rtol=0, atol=1e-14)


def test_real_sh_signs_graphics_convention():
    # no Condon-Shortley phase: Y_1,1 is +x, Y_1,-1 is +y
    Y = real_sh(torch.tensor([[1.0, 0, 0], [0, 1.0, 0]], dtype=torch.float64))
    assert Y[0, 3] > 0 and Y[1, 1] > 0


def test_explicit_polynomial_and_gain():
    w = _dirs()
    p = parse_pattern({"A": [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "b": [0, 0, 0], "c": 0})
    torch.testing.assert_close(p(w), w[:, 2] ** 2)
    g = parse_pattern({"A": [[1, 0, 0], [0, 0, 0], [0, 0, 0]], "b": [0.5, 0, 0], "c": 0.25, "gain": 2})
    torch.testing.assert_close(g(w), 2 * (w[:, 0] ** 2 + 0.5 * w[:, 0] + 0.25))
    torch.testing.assert_close(parse_pattern("x", gain=3.0)(w), 3 * (1 + w[:, 0]) / 2)


@pytest.mark.parametrize(
    "bad",
    [
        "sh:3,0", "sh:2,3", "w", "xyz", "", 17,
        {"A": [[0, 1, 0], [0, 0, 0], [0, 0, 0]]},  # not symmetric
        {"A": [[0, 0], [0, 0]]},
        {"b": [1, 2]},
        {"c": "one"},
        {"c": float("nan")},
        {"c": 1, "gain": -1},
        {"c": 1, "foo": 2},
        {},
    ],
)
def test_bad_patterns_raise(bad):
    with pytest.raises(PatternError):
        parse_pattern(bad)


def test_pattern_set_shapes_and_module(device, dtype):
    ps = PatternSet.from_specs(["const", "x", "sh:2,0", {"c": 2.0}])
    w = _dirs(dtype=dtype).to(device)
    out = ps(w)
    assert out.shape == (len(w), 4) and out.dtype == dtype and out.device.type == device.type
    mod = EvaluatePatterns(ps).to(device)
    torch.testing.assert_close(mod(w), out)
    torch.testing.assert_close(evaluate_patterns(ps.A, ps.b, ps.c, w), out)
    # batched leading dims
    assert ps(w.reshape(1, -1, 3)).shape == (1, len(w), 4)


def test_cone_emitter_support():
    cone = ConeEmitter([0, 0, 2.0], math.radians(30))
    w = torch.tensor([[0, 0, 1.0], [math.sin(math.radians(29)), 0, math.cos(math.radians(29))],
                      [math.sin(math.radians(31)), 0, math.cos(math.radians(31))]], dtype=torch.float64)
    assert cone.support(w).tolist() == [1.0, 1.0, 0.0]
    with pytest.raises(ShapeError):
        ConeEmitter([0, 0, 0], 0.5)
    with pytest.raises(ShapeError):
        ConeEmitter([0, 0, 1], 4.0)


def test_led_emitter_drive_and_checks():
    d = _dirs(150)
    leds = LEDEmitter(d * 3.0)  # unnormalised directions are normalised
    ps = PatternSet.from_specs(["const", "x", "zz"])
    drive = leds.drive(ps)
    assert drive.shape == (3, 150)
    torch.testing.assert_close(drive[1], (1 + d[:, 0]) / 2)
    torch.testing.assert_close(leds.weights.sum(), torch.tensor(4 * math.pi, dtype=torch.float64))
    with pytest.raises(ShapeError):
        LEDEmitter(torch.zeros(4, 3))
    with pytest.raises(ShapeError):
        LEDEmitter(d, torch.ones(3))
    with pytest.raises(ShapeError):
        LEDEmitter(d, -torch.ones(150))


# ------------------------------------------------------------------------------------ named-set registry
def test_named_sets_one_registry_with_aliases():
    from roughtorch._checks import validate_choice
    from roughtorch.errors import ChoiceError, RoughtorchError
    from roughtorch.patterns import (
        GRADIENT_9,
        LIMITED_7,
        NAMED_SETS,
        PAPER_ISOTROPIC_7,
        SH_9,
        named_set,
        parse_pattern_names,
    )

    assert NAMED_SETS == {"sh9": SH_9, "gradient9": GRADIENT_9, "isotropic7": PAPER_ISOTROPIC_7, "limited7": LIMITED_7}
    # the two spellings the command lines used to disagree on name one entry
    assert named_set("iso7") is named_set("isotropic7") is PAPER_ISOTROPIC_7
    assert parse_pattern_names(" ISO7 ") is PAPER_ISOTROPIC_7
    assert parse_pattern_names("x;sh:2,1") == ("x", "sh:2,1")
    assert parse_pattern_names("const,x") == ("const", "x")
    with pytest.raises(ChoiceError, match="named pattern set: expected one of 'sh9'.*got 'sh7'"):
        named_set("sh7")
    with pytest.raises(PatternError, match="no condition|expected a named set"):
        parse_pattern_names(" , ")
    assert issubclass(ChoiceError, RoughtorchError) and issubclass(ChoiceError, ValueError)
    with pytest.raises(ChoiceError):
        validate_choice([1], (1, 2), "x")  # unhashable: never a valid choice, and no TypeError


def test_command_lines_share_the_named_sets():
    from roughtorch.cli.calib import _conditions
    from roughtorch.patterns import PAPER_ISOTROPIC_7

    for name in ("iso7", "isotropic7"):
        assert tuple(_conditions(name).names) == PAPER_ISOTROPIC_7
