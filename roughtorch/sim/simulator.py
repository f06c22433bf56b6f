"""Simulated light-stage captures: exact moments -> responses -> polarized, noisy images (+ ground truth).

Pipeline (all per-pixel work vectorised; see :mod:`.reflectance` and :mod:`.quadrature`):

1. moments of the specular and diffuse reflectance functions of every masked pixel under the emitter
   (computed once);
2. responses to every pattern by linearity, ``I_p = c_p M0 + b_p . M1 + tr(A_p M2)``
   (:func:`roughtorch.moments.responses_from_moments`; for LEDs this equals ``sum_i W_i E_p(l_i) Rbar_i``),
   specular scaled by the specular albedo RGB and diffuse by the diffuse albedo RGB;
3. per polarization the camera image (:mod:`.polarization`); in OLAT mode one image per LED
   (``W_i Rbar_i``, LED ``i`` alone at ``E = 1``);
4. optional sensor noise (:mod:`.noise`) with a seeded generator.

Images are ``(C=3, H, W)`` in radiance units times the image's exposure (a reader divides by it).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * G. E. Healey, R. Kondepudy. "Radiometric CCD Camera Calibration and Noise Estimation". IEEE TPAMI
      16(3), 1994.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from .._checks import validate_choice
from ..errors import RoughtorchError
from ..io.capture_types import POLARIZATIONS, SETUPS
from ..moments import responses_from_moments
from ..patterns import (
    SH_9,
    ConeEmitter,
    ContinuousEmitter,
    Emitter,
    LEDEmitter,
    PatternSet,
)
from .noise import CameraNoise, apply_noise
from .polarization import polarized_image
from .quadrature import DEFAULT_RULE, QuadratureRule
from .reflectance import Material, PixelMoments, as_map, reflectance_moments
from .scenes import Scene

__all__ = ["SimResult", "simulate_capture", "parse_polarization", "SETUPS"]



def parse_polarization(spec: str | Sequence) -> list[str | float]:
    """``"cross_parallel"`` -> ``["cross", "parallel"]``; ``"none"``; ``"cross"``; ``"parallel"``;
    ``"angles:0,45,90,135"`` -> degrees ``[0.0, 45.0, 90.0, 135.0]``; or a list of those items.

    Examples:
        >>> parse_polarization("cross_parallel"), parse_polarization("angles:0,45,90")
        (['cross', 'parallel'], [0.0, 45.0, 90.0])
        >>> parse_polarization(["cross", 30])
        ['cross', 30.0]
    """
    if isinstance(spec, str):
        s = spec.strip()
        if s == "cross_parallel":
            return ["cross", "parallel"]
        if s in POLARIZATIONS:
            return [s]
        if s.startswith("angles:"):
            try:
                angles = [float(a) for a in s[len("angles:"):].split(",") if a.strip()]
            except ValueError:
                raise RoughtorchError(f"polarization {spec!r}: expected angles:DEG,DEG,... (numbers)") from None
            if not angles or not all(math.isfinite(a) for a in angles):
                raise RoughtorchError(f"polarization {spec!r}: expected at least one finite angle")
            return angles
        raise RoughtorchError(f"polarization {spec!r}: expected cross_parallel, none, cross, parallel or angles:DEG,...")
    out: list[str | float] = []
    for item in spec:
        if isinstance(item, str):
            if item not in POLARIZATIONS:
                raise RoughtorchError(f"polarization {item!r}: expected cross, parallel, none or a number (degrees)")
            out.append(item)
        elif isinstance(item, (int, float)) and not isinstance(item, bool) and math.isfinite(item):
            out.append(float(item))
        else:
            raise RoughtorchError(f"polarization {item!r}: expected cross, parallel, none or a number (degrees)")
    if not out:
        raise RoughtorchError("polarization: expected at least one state")
    return out


def _pol_tag(p: str | float) -> str:
    if isinstance(p, str):
        return {"cross": "cross", "parallel": "par", "none": "none"}[p]
    return f"pol{p:g}".replace(".", "p").replace("-", "m")


def _default_setup(emitter: Emitter) -> str:
    if isinstance(emitter, LEDEmitter):
        return "led_sphere"
    if isinstance(emitter, ConeEmitter):
        return "lcd_panel"
    return "continuous"


@dataclass
class SimResult:
    """A simulated capture (tensors in float64 unless noted).

    Attributes:
        scene, material, emitter, setup, patterns, polarizations: the inputs.
        moments: the colourless per-pixel moments (:class:`~roughtorch.sim.reflectance.PixelMoments`).
        spec_m0 ``(1, 3, H, W)``, spec_m1 ``(1, 3, H, W, 3)``, spec_m2 ``(1, 3, H, W, 3, 3)``: specular moments
            per channel (times the specular albedo); diff_m0, diff_m1, diff_m2 likewise for the diffuse part.
        specular, diffuse: noiseless responses ``(1, P, 3, H, W)`` (``S`` and ``D`` of the polarization model).
        entries: one capture.json image entry per image (``file`` filled by the writer), in order.
        noise, exposure, extinction, olat: image formation settings.
        dtype: dtype of the images (float32).

    Examples:
        >>> from roughtorch.sim.scenes import plane_scene
        >>> res = simulate_capture(plane_scene(4), rule=QuadratureRule(16, 32))
        >>> tuple(res.specular.shape), len(res.entries), res.entries[0]["pattern"], res.entries[0]["polarization"]
        ((1, 9, 3, 4, 4), 18, 'sh:0,0', 'cross')
    """

    scene: Scene
    material: Material
    emitter: Emitter
    setup: str
    patterns: PatternSet
    polarizations: list
    moments: PixelMoments
    spec_m0: torch.Tensor
    spec_m1: torch.Tensor
    spec_m2: torch.Tensor
    diff_m0: torch.Tensor
    diff_m1: torch.Tensor
    diff_m2: torch.Tensor
    specular: torch.Tensor
    diffuse: torch.Tensor
    entries: list[dict[str, Any]] = field(default_factory=list)
    noise: CameraNoise | None = None
    exposure: float = 1.0
    extinction: float | None = None
    olat: bool = False
    dtype: torch.dtype = torch.float32
    _phi: torch.Tensor | None = None

    @property
    def mask(self) -> torch.Tensor:
        return self.scene.mask

    @property
    def view(self) -> torch.Tensor:
        return self.scene.view

    def _olat_parts(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        m = self.moments
        H, W = self.scene.height, self.scene.width
        w = self.emitter.weights[i]
        s = torch.zeros(H * W, dtype=torch.float64)
        d = torch.zeros(H * W, dtype=torch.float64)
        s[m.index] = w * m.spec_led[:, i]
        d[m.index] = w * m.diff_led[:, i]
        spec_rgb = as_map(self.material.specular_albedo, "specular_albedo", H, W, 3)[0]
        diff_rgb = as_map(self.material.diffuse_albedo, "diffuse_albedo", H, W, 3)[0]
        return diff_rgb * d.reshape(1, H, W), spec_rgb * s.reshape(1, H, W)

    def clean_image(self, k: int) -> torch.Tensor:
        """The noiseless image ``(3, H, W)`` (float64, times exposure) of entry ``k``."""
        e = self.entries[k]
        if "light" in e:
            D, S = self._olat_parts(int(e["light"]))
        else:
            p = int(e["_index"])
            D, S = self.diffuse[0, p], self.specular[0, p]
        img = polarized_image(D, S, e["polarization"], self.extinction, self._phi if self._phi is not None else 0.0)
        exposure = float(e.get("exposure", 1.0))
        if exposure != 1.0:
            img = img * exposure
        return img * self.scene.mask[0]  # bool mask: promotes to the image dtype in the product

    def images(self) -> Iterator[tuple[dict[str, Any], torch.Tensor]]:
        """``(entry, image (3, H, W) in self.dtype)`` in order; noise drawn from one seeded generator."""
        g = torch.Generator().manual_seed(self.noise.seed) if self.noise is not None else None
        for k, e in enumerate(self.entries):
            img = self.clean_image(k)
            if self.noise is not None:
                img = apply_noise(img, self.noise, 1.0, g)
            yield {q: v for q, v in e.items() if not q.startswith("_")}, img.to(self.dtype)

    def ground_truth(self) -> dict[str, torch.Tensor]:
        """The spec's output maps from the exact moments (:func:`roughtorch.estimator.maps_from_moments`)."""
        from ..estimator import maps_from_moments

        m = self.scene.mask.to(torch.float64)
        maps = maps_from_moments(self.spec_m0, self.spec_m1, self.spec_m2, self.scene.view,
                                 self.diff_m0, self.diff_m1)
        out = {}
        for k, v in maps.items():
            if v.is_floating_point():
                v = torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0) * m.to(v)
            out[k] = v
        out["mask"] = out["mask"] * m
        return out


def _colour(moments: PixelMoments, rgb: torch.Tensor, H: int, W: int, which: str):
    """Scatter colourless moments into images and multiply by the RGB map ``(1, 3, H, W)``."""
    idx = moments.index
    m0 = torch.zeros(H * W, dtype=torch.float64)
    m1 = torch.zeros(H * W, 3, dtype=torch.float64)
    m2 = torch.zeros(H * W, 3, 3, dtype=torch.float64)
    m0[idx] = getattr(moments, f"{which}_m0")
    m1[idx] = getattr(moments, f"{which}_m1")
    m2[idx] = getattr(moments, f"{which}_m2")
    c = rgb[0]  # (3, H, W)
    m0 = c * m0.reshape(1, H, W)
    m1 = c[..., None] * m1.reshape(1, H, W, 3)
    m2 = c[..., None, None] * m2.reshape(1, H, W, 3, 3)
    return m0[None], m1[None], m2[None]


def _responses(patterns: PatternSet, moments: PixelMoments, rgb: torch.Tensor, H: int, W: int,
               which: str) -> torch.Tensor:
    """Responses ``(1, P, 3, H, W)`` of the ``which`` part: the forward model
    (:func:`roughtorch.moments.responses_from_moments`) on the colourless moments of the masked pixels, times
    the RGB map ``(1, 3, H, W)`` (equal to the responses of the coloured moments, by linearity)."""
    r = responses_from_moments(patterns, getattr(moments, f"{which}_m0"), getattr(moments, f"{which}_m1"),
                               getattr(moments, f"{which}_m2"))  # (Np, P)
    full = torch.zeros(r.shape[1], H * W, dtype=torch.float64)
    full[:, moments.index] = r.transpose(0, 1)
    return (full.reshape(1, -1, 1, H, W) * rgb[:, None]).contiguous()


# long: argument checks, moments, responses and the image entries in order; docstring with an Example
def simulate_capture(
    scene: Scene,
    material: Material | None = None,
    patterns: PatternSet | Sequence = SH_9,
    polarization: str | Sequence = "cross_parallel",
    emitter: Emitter | None = None,
    setup: str | None = None,
    noise: CameraNoise | None = None,
    exposure: float = 1.0,
    extinction: float | None = None,
    olat: bool = False,
    led_radius: float = 0.0,
    rule: QuadratureRule = DEFAULT_RULE,
    dtype: torch.dtype = torch.float32,
) -> SimResult:
    """Simulate a capture of ``scene`` made of ``material`` (module docstring).

    Args:
        scene: geometry and camera (:mod:`.scenes`).
        material: reflectance (default: Ward, alpha 0.2, grey diffuse 0.5, white specular).
        patterns: illumination conditions (ignored in OLAT mode).
        polarization: ``"cross_parallel"``, ``"none"``, ``"angles:0,45,..."`` or a list (:func:`parse_polarization`).
        emitter: ``ContinuousEmitter`` (default), ``ConeEmitter`` (axis = direction toward the camera) or
            ``LEDEmitter``.
        setup: the capture's ``setup`` field; default from the emitter (``continuous``, ``lcd_panel``,
            ``led_sphere``); a cone may also be ``reflective_dome``.
        noise: sensor model, or None for noiseless images.
        exposure: relative exposure written in each image entry (images are scaled by it).
        extinction: polarizer extinction ratio (None = ideal).
        olat: one image per LED instead of patterns (LED emitters only).
        led_radius: angular radius (radians) of each LED's disk (LED emitters).
        rule: quadrature node counts; dtype: working precision of the BRDF evaluation.

    Examples:
        >>> from roughtorch.sim.scenes import plane_scene
        >>> res = simulate_capture(plane_scene(4), patterns=["sh:0,0", "z"], polarization="none",
        ...                        rule=QuadratureRule(16, 32))
        >>> res.setup, [e["pattern"] for e in res.entries], tuple(res.diffuse.shape)
        ('continuous', ['sh:0,0', 'z'], (1, 2, 3, 4, 4))
    """
    material = Material() if material is None else material
    emitter = ContinuousEmitter() if emitter is None else emitter
    ps = patterns if isinstance(patterns, PatternSet) else PatternSet.from_specs(patterns)
    pols = parse_polarization(polarization)
    setup = _default_setup(emitter) if setup is None else setup
    validate_choice(setup, SETUPS, "setup")
    ok = {"led_sphere": LEDEmitter, "lcd_panel": ConeEmitter, "reflective_dome": ConeEmitter,
          "continuous": ContinuousEmitter}[setup]
    if not isinstance(emitter, ok):
        raise RoughtorchError(f"setup {setup!r} needs a {ok.__name__}, got {type(emitter).__name__}")
    if olat and not isinstance(emitter, LEDEmitter):
        raise RoughtorchError("olat: one-light-at-a-time images need an LED emitter (led_sphere)")
    if not (isinstance(exposure, (int, float)) and math.isfinite(exposure) and exposure > 0):
        raise RoughtorchError(f"exposure: expected a positive number, got {exposure!r}")
    H, W = scene.height, scene.width
    mom = reflectance_moments(scene, material, emitter, rule, dtype, led_radius, keep_led=olat)
    spec_rgb = as_map(material.specular_albedo, "specular_albedo", H, W, 3)
    diff_rgb = as_map(material.diffuse_albedo, "diffuse_albedo", H, W, 3)
    sm0, sm1, sm2 = _colour(mom, spec_rgb, H, W, "spec")
    dm0, dm1, dm2 = _colour(mom, diff_rgb, H, W, "diff")
    S = _responses(ps, mom, spec_rgb, H, W, "spec")  # (1, P, 3, H, W)
    D = _responses(ps, mom, diff_rgb, H, W, "diff")
    phi = material.polarization_angle
    phi_t = None if isinstance(phi, (int, float)) and phi == 0 else as_map(phi, "polarization_angle", H, W)[0]
    entries: list[dict[str, Any]] = []
    if olat:
        for i in range(len(emitter)):
            for p in pols:
                entries.append({"light": i, "polarization": p, "file": f"img/olat_{i:03d}_{_pol_tag(p)}.exr"})
    else:
        for k, pat in enumerate(ps.patterns):
            spec: str | dict = pat.name if _is_preset(pat) else {"A": [list(r) for r in pat.A], "b": list(pat.b),
                                                                   "c": pat.c}
            stem = pat.name.replace(":", "").replace(",", "_").replace("-", "m") if _is_preset(pat) else f"p{k:02d}"
            for p in pols:
                e = {"pattern": spec, "polarization": p, "file": f"img/{k:02d}_{stem}_{_pol_tag(p)}.exr", "_index": k}
                entries.append(e)
    for e in entries:
        if exposure != 1.0:
            e["exposure"] = float(exposure)
    return SimResult(scene, material, emitter, setup, ps, pols, mom, sm0, sm1, sm2, dm0, dm1, dm2, S, D, entries,
                     noise, float(exposure), extinction, olat, torch.float32, phi_t)


def _is_preset(pat) -> bool:
    from ..patterns import preset

    try:
        return preset(pat.name) == pat
    except RoughtorchError:  # a custom name is not a preset
        return False
