"""Tests of roughtorch.render: analytic and independent checks, shapes, errors, gradients."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roughtorch import render
from roughtorch.errors import RoughtorchError, ShapeError


def _sphere(H, W, dtype, alpha=(0.2, 0.1), extent=0.85):
    ys, xs = torch.meshgrid(torch.linspace(extent, -extent, H, dtype=dtype), torch.linspace(-extent, extent, W, dtype=dtype), indexing="ij")
    z = torch.sqrt((1 - xs**2 - ys**2).clamp_min(0.02))
    n = torch.stack([xs, ys, z], 0)[None]
    n = n / n.norm(dim=1, keepdim=True)
    points = n.clone()  # unit sphere at the origin
    t = torch.tensor([1.0, 0.3, 0.0], dtype=dtype).reshape(1, 3, 1, 1).expand(1, 3, H, W)
    maps = {
        "diffuse_albedo": torch.tensor([0.2, 0.3, 0.4], dtype=dtype).reshape(1, 3, 1, 1).expand(1, 3, H, W).clone(),
        "diffuse_normal": n.clone(),
        "specular_albedo": torch.full((1, 1, H, W), 0.6, dtype=dtype),
        "specular_normal": n.clone(),
        "tangent": t.clone(),
        "brdf_ward": torch.stack([torch.full((1, H, W), alpha[0], dtype=dtype), torch.full((1, H, W), alpha[1], dtype=dtype)], 1),
    }
    view = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).reshape(1, 3, 1, 1).expand(1, 3, H, W)
    return maps, view, points


def _ward_numpy(wi, wo, n, t, au, av):
    """Ward (Walter 2005 eq. 2) written independently in numpy."""
    t = t - np.dot(t, n) * n
    t = t / np.linalg.norm(t)
    b = np.cross(n, t)
    ci, co = np.dot(wi, n), np.dot(wo, n)
    if ci <= 0 or co <= 0:
        return 0.0
    h = wi + wo
    e = ((np.dot(h, t) / au) ** 2 + (np.dot(h, b) / av) ** 2) / np.dot(h, n) ** 2
    return math.exp(-e) / (4 * math.pi * au * av * math.sqrt(ci * co))


def test_point_light_matches_independent_ward():
    H = W = 9
    maps, view, points = _sphere(H, W, torch.float64)
    pos = np.array([1.5, 2.0, 4.0])
    inten = np.array([10.0, 20.0, 30.0])
    lights = render.point_lights(pos[None], inten[None])
    img = render.render_lights(maps, view, lights, "ward", points=points).numpy()[0]
    n_img = maps["specular_normal"].numpy()[0]
    t = maps["tangent"].numpy()[0, :, 0, 0]
    rho_d = maps["diffuse_albedo"].numpy()[0, :, 0, 0]
    worst = 0.0
    for i in range(H):
        for j in range(W):
            n = n_img[:, i, j]
            p = points.numpy()[0, :, i, j]
            d = pos - p
            dist2 = d @ d
            l = d / math.sqrt(dist2)
            f = _ward_numpy(l, np.array([0.0, 0.0, 1.0]), n, t, 0.2, 0.1)
            ref = inten / dist2 * (rho_d / math.pi * max(0.0, n @ l) + 0.6 * f * max(0.0, n @ l))
            worst = max(worst, float(np.max(np.abs(img[:, i, j] - ref) / np.maximum(np.abs(ref), 1e-12))))
    assert worst < 1e-10, worst  # acceptance 1e-3 relative; float64 measures 4e-15 (bound: round-off margin)


def test_directional_lambert_analytic(dtype):
    maps, view, _ = _sphere(4, 4, dtype)
    lights = render.directional_lights([[0.0, 0.0, 1.0]], [[2.0]])
    img = render.render_lights(maps, view, lights, "lambert")
    n = maps["diffuse_normal"]
    expect = 2.0 * maps["diffuse_albedo"] / math.pi * n[:, 2:3]
    torch.testing.assert_close(img, expect, rtol=1e-5, atol=1e-6)


def test_hybrid_normals_per_channel():
    dtype = torch.float64
    maps, view, _ = _sphere(3, 3, dtype)
    n = maps["diffuse_normal"]
    tilted = torch.tensor([0.6, 0.0, 0.8], dtype=dtype).reshape(1, 3, 1, 1).expand_as(n)
    maps["diffuse_normals"] = torch.cat([tilted, n, n], 1)  # red channel has a tilted normal
    lights = render.directional_lights([[0.0, 0.0, 1.0]], 1.0)
    img = render.render_lights(maps, view, lights, "lambert")
    torch.testing.assert_close(img[:, 0], 0.2 / math.pi * 0.8 * torch.ones_like(img[:, 0]))
    torch.testing.assert_close(img[:, 1], 0.3 / math.pi * n[:, 2])


def test_sh_constant_environment_is_furnace():
    """Constant radiance 1: diffuse gives rho_d exactly; the specular lobe gives rho_s times the Ward
    directional albedo, checked against an independent Monte-Carlo-free quadrature of the numpy formula."""
    dtype = torch.float64
    maps, view, _ = _sphere(3, 3, dtype)
    sh = torch.zeros(3, 9, dtype=dtype)
    sh[:, 0] = 2 * math.sqrt(math.pi)
    img = render.render_sh(maps, view, sh, "ward", n_radial=48, n_azimuth=64)
    # centre pixel: normal = view = z; independent albedo by a dense theta-phi grid
    n = maps["specular_normal"][0, :, 1, 1].numpy()
    t = maps["tangent"][0, :, 0, 0].numpy()
    th = (np.arange(2000) + 0.5) * (math.pi / 2) / 2000
    ph = (np.arange(400) + 0.5) * 2 * math.pi / 400
    T, P = np.meshgrid(th, ph, indexing="ij")
    # frame around the normal
    e1 = np.cross(n, [0, 1.0, 0]); e1 /= np.linalg.norm(e1); e2 = np.cross(n, e1)
    w = np.sin(T)[..., None] * (np.cos(P)[..., None] * e1 + np.sin(P)[..., None] * e2) + np.cos(T)[..., None] * n
    tt = t - (t @ n) * n; tt /= np.linalg.norm(tt); bb = np.cross(n, tt)
    wo = np.array([0.0, 0.0, 1.0])
    h = w + wo
    ex = ((h @ tt / 0.2) ** 2 + (h @ bb / 0.1) ** 2) / (h @ n) ** 2
    f = np.exp(-ex) / (4 * math.pi * 0.02 * np.sqrt((w @ n) * (wo @ n)))
    alb = float((f * (w @ n) * np.sin(T)).sum() * (math.pi / 2 / 2000) * (2 * math.pi / 400))
    expect = maps["diffuse_albedo"][0, :, 1, 1] + 0.6 * alb
    torch.testing.assert_close(img[0, :, 1, 1], expect, rtol=2e-4, atol=0)


def test_sh_diffuse_matches_equirect_and_rh():
    """An l=1 environment L(w) = 1 + w_z: RH irradiance E(n) = pi + (2pi/3) n_z (exact) and the equirect path."""
    dtype = torch.float64
    maps, view, _ = _sphere(3, 3, dtype)
    maps["specular_albedo"] = torch.zeros_like(maps["specular_albedo"])
    sh = torch.zeros(1, 9, dtype=dtype)
    sh[0, 0] = 2 * math.sqrt(math.pi)
    sh[0, 2] = math.sqrt(4 * math.pi / 3)
    img = render.render_sh(maps, view, sh)
    nz = maps["diffuse_normal"][:, 2:3]
    expect = maps["diffuse_albedo"] / math.pi * (math.pi + 2 * math.pi / 3 * nz)
    torch.testing.assert_close(img, expect, rtol=1e-10, atol=1e-12)
    th = (torch.arange(64, dtype=dtype) + 0.5) * math.pi / 64
    env = (1 + torch.cos(th))[None, :, None].expand(1, 64, 128)
    img2 = render.render_equirect(maps, view, env, n_theta=64)
    torch.testing.assert_close(img2, expect, rtol=2e-3, atol=0)  # texel-centre rule, O(h^2)


def test_equirect_directions_solid_angle():
    w, dw, uv = render.equirect_directions(16)
    assert w.shape == (16 * 32, 3) and dw.shape == (512,) and uv.shape == (512, 2)
    assert abs(float(dw.sum()) - 4 * math.pi) < 1e-12
    torch.testing.assert_close(w.norm(dim=-1), torch.ones(512, dtype=torch.float64))


def test_module_equals_function_and_batching():
    dtype = torch.float32
    maps, view, points = _sphere(4, 5, dtype)
    lights = render.directional_lights([[0.2, 0.1, 1.0], [-0.5, 0.0, 1.0]], [[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    a = render.Renderer("ward")(maps, view, lights=lights)
    b = render.render_lights(maps, view, lights, "ward")
    torch.testing.assert_close(a, b)
    assert a.shape == (1, 3, 4, 5) and a.dtype == dtype and torch.isfinite(a).all()
    maps2 = {k: torch.cat([v, v], 0) for k, v in maps.items()}
    c = render.render_lights(maps2, view, lights, "ward")
    torch.testing.assert_close(c[1], b[0])


@pytest.mark.parametrize("model", ["beckmann", "ggx", "ashikhmin_shirley", "blinn_phong"])
def test_other_models_render_finite(model):
    from roughtorch.brdf import MODELS

    maps, view, _ = _sphere(3, 3, torch.float32)
    p = MODELS[model].params
    vals = {"alpha_u": 0.2, "alpha_v": 0.1, "exponent": 50.0, "n_u": 50.0, "n_v": 200.0}
    maps[f"brdf_{model}"] = torch.stack([torch.full((1, 3, 3), vals[k]) for k in p], 1)
    img = render.render_lights(maps, view, render.directional_lights([[0.0, 0.3, 1.0]], 1.0), model)
    sh = render.render_sh(maps, view, torch.ones(3, 9), model, n_radial=8, n_azimuth=8)
    assert torch.isfinite(img).all() and torch.isfinite(sh).all() and (img >= 0).all() and img.sum() > 0


def test_errors():
    maps, view, _ = _sphere(3, 3, torch.float32)
    lights = render.directional_lights([[0.0, 0.0, 1.0]])
    with pytest.raises(ShapeError):
        render.render_lights(maps, view[:, :2], lights)
    with pytest.raises(ShapeError):
        render.render_lights(maps, view, render.point_lights([[0, 0, 3.0]]))  # no points
    bad = dict(maps)
    del bad["brdf_ward"]
    with pytest.raises(ShapeError):
        render.render_lights(bad, view, lights)
    with pytest.raises(RoughtorchError):
        render.render_lights(maps, view, lights, "nope")
    with pytest.raises(RoughtorchError):
        render.Lights("spot", torch.zeros(1, 3), torch.ones(1))
    with pytest.raises(ShapeError):
        render.render_sh(maps, view, torch.ones(3, 16))
    with pytest.raises(RoughtorchError):
        render.Renderer()(maps, view)


def test_degenerate_maps_finite_gradients():
    maps, view, _ = _sphere(3, 3, torch.float64)
    maps["specular_normal"] = torch.zeros_like(maps["specular_normal"])  # undefined normal
    maps["specular_normal"].requires_grad_(True)
    img = render.render_lights(maps, view, render.directional_lights([[0.0, 0.0, 1.0]]))
    img.sum().backward()
    assert torch.isfinite(img).all() and torch.isfinite(maps["specular_normal"].grad).all()


def test_gradcheck_every_map():
    dtype = torch.float64
    maps, view, points = _sphere(2, 2, dtype, alpha=(0.4, 0.3), extent=0.2)
    names = ["diffuse_albedo", "diffuse_normal", "specular_albedo", "specular_normal", "tangent", "brdf_ward"]
    # perturb so no input sits on a symmetric point
    g = torch.Generator().manual_seed(1)
    leaves = [(maps[k] + 0.01 * torch.rand(maps[k].shape, generator=g, dtype=dtype)).requires_grad_(True) for k in names]
    lights = render.point_lights([[0.5, 0.8, 3.0], [-0.6, 0.2, 2.5]], [[1.0, 2.0, 3.0], [2.0, 1.0, 1.0]])

    def fn_lights(*xs):
        m = dict(zip(names, xs))
        return render.render_lights(m, view, lights, "ward", points=points)

    assert torch.autograd.gradcheck(fn_lights, leaves, eps=1e-6, atol=1e-6)

    def fn_sh(*xs):
        m = dict(zip(names, xs))
        return render.render_sh(m, view, torch.linspace(0.1, 1.0, 27, dtype=dtype).reshape(3, 9), "ward", n_radial=6, n_azimuth=6, lobe_scale=0.15)

    assert torch.autograd.gradcheck(fn_sh, leaves, eps=1e-6, atol=1e-5)
    # every map receives a non-zero gradient
    out = fn_lights(*leaves).sum()
    grads = torch.autograd.grad(out, leaves)
    assert all(float(g.abs().sum()) > 0 for g in grads)


def _write_maps(folder, H=6, W=7):
    from roughtorch.io import write_exr

    maps, view, _ = _sphere(H, W, torch.float32)
    folder.mkdir(parents=True, exist_ok=True)
    put = lambda stem, x, ch: write_exr(folder / f"{stem}.exr", x[0].numpy(), ch)  # noqa: E731
    put("diffuse_albedo", maps["diffuse_albedo"], ("R", "G", "B"))
    put("specular_albedo", maps["specular_albedo"].expand(1, 3, H, W), ("R", "G", "B"))
    put("diffuse_normal", maps["diffuse_normal"], ("X", "Y", "Z"))
    put("surface_normal", maps["specular_normal"], ("X", "Y", "Z"))
    put("surface_tangent", maps["tangent"], ("X", "Y", "Z"))
    put("brdf_ward", maps["brdf_ward"], ("alpha_u", "alpha_v"))
    put("mask", torch.ones(1, 1, H, W), ("Y",))
    return maps, view


def test_cli_render_and_validate(tmp_path):
    import json

    from roughtorch.cli import main
    from roughtorch.io import read_image

    maps, view = _write_maps(tmp_path / "maps")
    out = tmp_path / "img.exr"
    assert main(["render", str(tmp_path / "maps"), "--light", "dir:0.2,0.1,1:2", "--out", str(out)]) == 0
    img = read_image(out).data
    expect = render.render_lights(maps, view, render.directional_lights([[0.2, 0.1, 1.0]], 2.0), "ward")[0].numpy()
    np.testing.assert_allclose(img, expect, rtol=1e-5, atol=1e-6)
    assert main(["render", str(tmp_path / "maps"), "--light", "point:1,2,5:30", "--sphere", "--out", str(tmp_path / "p.exr")]) == 0
    assert main(["validate", str(tmp_path / "maps"), "--photo", str(out), "--light", "dir:0.2,0.1,1:2",
                 "--out-dir", str(tmp_path / "val")]) == 0
    rep = json.loads((tmp_path / "val" / "validate.json").read_text())
    assert rep["relative_error"] < 1e-6 and rep["psnr_db"] > 80
    png = read_image(tmp_path / "val" / "validate.png")
    assert png.data.shape == (3, 6, 21)
    # a darker photo gives a measurable error
    assert main(["validate", str(tmp_path / "maps"), "--photo", str(out), "--exposure", "2", "--light",
                 "dir:0.2,0.1,1:2", "--out-dir", str(tmp_path / "val2")]) == 0
    rep2 = json.loads((tmp_path / "val2" / "validate.json").read_text())
    assert abs(rep2["relative_error"] - 1.0) < 1e-5  # r = 2 p  ->  ||r - p|| / ||p|| = 1
    # bad input: exit status 2, one line
    assert main(["render", str(tmp_path / "maps"), "--light", "spot:0,0,1", "--out", str(out)]) == 2
    assert main(["render", str(tmp_path / "nope"), "--light", "dir:0,0,1", "--out", str(out)]) == 2


def test_cli_render_refuses_a_capture_camera_that_does_not_fit_the_maps(tmp_path, capsys):
    """``render --capture``: view vectors from a lens model that cannot be inverted at the rendered pixels
    would be wrong, and a camera of another size is not the maps' camera; each is refused in one line (exit
    2, nothing written).  The maps' own mask decides which pixels are rendered: a fit whose mask leaves the
    uninvertible corners out renders."""
    import json
    import shutil

    from roughtorch.cli import main
    from roughtorch.patterns import SH_9

    from ..capture_factory import (
        BARREL_BEYOND_ITS_RANGE,
        write_capture,
        write_invertible_centre_mask,
    )

    cap = tmp_path / "cap"
    write_capture(cap, SH_9, size=8)
    m = json.loads((cap / "capture.json").read_text())
    write_invertible_centre_mask(cap / "mask.png")
    m.update(camera=BARREL_BEYOND_ITS_RANGE, mask="mask.png")
    (cap / "capture.json").write_text(json.dumps(m))
    assert main(["fit", str(cap), "--out", str(tmp_path / "maps"), "--model", "ward", "--quiet"]) == 0
    light = ["--light", "dir:0,0,1", "--capture", str(cap / "capture.json")]
    assert main(["render", str(tmp_path / "maps"), *light, "--out", str(tmp_path / "a.exr")]) == 0
    capsys.readouterr()
    shutil.copytree(tmp_path / "maps", tmp_path / "all")
    (tmp_path / "all" / "mask.exr").unlink()  # every pixel rendered, the corners too
    wide = dict(m, camera=dict(BARREL_BEYOND_ITS_RANGE, width=10, K=[[4.0, 0, 4.5], [0, 4.0, 3.5], [0, 0, 1]]))
    (tmp_path / "wide.json").write_text(json.dumps(wide))
    for maps, args, needles in [("all", light, ("camera.distortion", "cannot be inverted")),
                                ("maps", ["--light", "dir:0,0,1", "--capture", str(tmp_path / "wide.json")],
                                 ("camera:", "10x8", "the maps 8x8"))]:
        out = tmp_path / f"{maps}.exr"
        assert main(["render", str(tmp_path / maps), *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and all(n in err for n in needles), err
        assert not out.exists()
