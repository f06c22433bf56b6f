"""Camera noise: exposure, photon (shot) noise and read noise in electrons, saturation, quantisation.

Model (per pixel and channel, ``x`` the noiseless image value in radiance units at exposure 1):

    e     = Poisson(exposure * x * gain) + Normal(0, read_noise)      electrons
    e     = clip(e, 0, full_well)                                       saturation
    DN    = round(e / full_well * (2^bits - 1))                          quantisation (bits=None: none)
    value = DN / (2^bits - 1) * full_well / gain                         stored value (= exposure * x on average)

``gain`` is electrons per unit of image value (so the noiseless signal ``exposure * x`` maps to
``exposure * x * gain`` electrons); a reader divides the stored value by ``exposure`` (capture spec).
The quantisation step in stored units is ``full_well / gain / (2^bits - 1)``; stored values are saturated
at ``full_well / gain``.  Randomness comes from a seeded :class:`torch.Generator`, so a capture is
reproducible; Poisson and normal draws are taken in float64 on the CPU generator.

The matching capture-format noise model (capture.json ``"noise"``, :meth:`CameraNoise.capture_block`) of the
stored values ``y`` follows from it: ``Var(y) = y / gain + (read_noise / gain)^2 + step^2 / 12``
(Poisson variance of the electrons, read noise, uniform quantisation error), i.e. ``shot = 1 / gain`` and
``read = sqrt((read_noise / gain)^2 + step^2 / 12)``; saturation (clipping at the full well) and the clip at
0 electrons are outside the model (they only matter within a few standard deviations of 0 or of the
full well).

References:
    * G. E. Healey, R. Kondepudy. "Radiometric CCD Camera Calibration and Noise Estimation". IEEE TPAMI
      16(3), 1994.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import RoughtorchError

__all__ = ["CameraNoise", "apply_noise"]


@dataclass(frozen=True)
class CameraNoise:
    """Sensor parameters (see module docstring).

    Attributes:
        gain: electrons per unit image value (> 0).
        full_well: saturation, electrons (> 0).
        read_noise: read noise std, electrons (>= 0).
        bits: ADC bit depth (1..32) or None for no quantisation.
        shot: whether photon noise is drawn.
        seed: RNG seed.

    Examples:
        >>> n = CameraNoise(gain=1000.0, full_well=20000.0, read_noise=3.0, bits=12)
        >>> n.saturation, round(n.step, 6)  # full well / gain; 12-bit steps of the stored values
        (20.0, 0.004884)
    """

    gain: float = 1000.0
    full_well: float = 20000.0
    read_noise: float = 3.0
    bits: int | None = 12
    shot: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("gain", "full_well"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise RoughtorchError(f"noise {name}: expected a positive number, got {v!r}")
        if not (isinstance(self.read_noise, (int, float)) and math.isfinite(self.read_noise) and self.read_noise >= 0):
            raise RoughtorchError(f"noise read_noise: expected a number >= 0 electrons, got {self.read_noise!r}")
        if self.bits is not None and (isinstance(self.bits, bool) or not isinstance(self.bits, int)
                                      or not 1 <= self.bits <= 32):
            raise RoughtorchError(f"noise bits: expected an integer in 1..32 or None, got {self.bits!r}")

    @property
    def saturation(self) -> float:
        """Largest stored value (image units at exposure 1)."""
        return self.full_well / self.gain

    @property
    def step(self) -> float:
        """Quantisation step in stored units (0 without quantisation)."""
        return 0.0 if self.bits is None else self.saturation / (2**self.bits - 1)

    def capture_block(self, file_step: float = 0.0) -> dict[str, float]:
        """The capture.json ``noise`` block ``{"shot": s, "read": r}`` of the stored values (module docstring).

        Args:
            file_step: a further quantisation step of the image file in stored units (e.g. ``1 / 65535``
                for 16-bit PNG), added as ``file_step^2 / 12``.

        Example:
            >>> CameraNoise(gain=1000.0, read_noise=3.0, bits=None).capture_block()
            {'shot': 0.001, 'read': 0.003}
        """
        shot = 1.0 / self.gain if self.shot else 0.0
        var_read = (self.read_noise / self.gain) ** 2 + (self.step**2 + file_step**2) / 12.0
        return {"shot": shot, "read": math.sqrt(var_read)}


def apply_noise(image: torch.Tensor, noise: CameraNoise, exposure: float = 1.0,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Stored image values of a noiseless image ``(...)`` (module docstring); same shape, dtype, device.

    Args:
        image: noiseless values in radiance units (at exposure 1), non-negative.
        noise: sensor parameters.
        exposure: relative exposure (> 0); the result is ``~ exposure * image``.
        generator: RNG; default a CPU generator seeded with ``noise.seed``.

    Examples:
        >>> x = torch.full((100000,), 0.5, dtype=torch.float64)
        >>> y = apply_noise(x, CameraNoise(gain=1000.0, read_noise=0.0, bits=None))
        >>> round(y.mean().item(), 3), round(y.std().item() / math.sqrt(0.5 / 1000), 1)  # Poisson: std sqrt(x/gain)
        (0.5, 1.0)
        >>> apply_noise(torch.full((2,), 30.0), CameraNoise()).tolist()  # clipped at the full well
        [20.0, 20.0]
    """
    if not (isinstance(exposure, (int, float)) and math.isfinite(exposure) and exposure > 0):
        raise RoughtorchError(f"exposure: expected a positive number, got {exposure!r}")
    g = generator if generator is not None else torch.Generator().manual_seed(noise.seed)
    x = image.detach().to("cpu", torch.float64).clamp_min(0.0)
    e = x * (exposure * noise.gain)
    if noise.shot:
        e = torch.poisson(e, generator=g)
    if noise.read_noise > 0:
        e = e + noise.read_noise * torch.randn(e.shape, generator=g, dtype=torch.float64)
    e = e.clamp(0.0, noise.full_well)
    if noise.bits is not None:
        levels = 2**noise.bits - 1
        e = torch.round(e / noise.full_well * levels) * (noise.full_well / levels)
    return (e / noise.gain).to(device=image.device, dtype=image.dtype)
