"""The types of a validated capture (capture format v1): the :class:`Capture` and its images, conditions,
polarization groups, albedo reference and noise model; built by :func:`roughtorch.io.capture.load_capture`.

Conditions.  Images are grouped into *conditions*: one per distinct pattern polynomial (pattern mode) or
per LED (OLAT mode).  Within a condition the images are grouped by polarization and, inside that, the
exposures of one group are merged into one HDR response (:mod:`roughtorch.io.responses`).  Polarizations are
normalised to polarizer angles in degrees where that makes sense: ``parallel`` = 0, ``cross`` = 90.

References:
    Normative contract: ``../shared/spec/capture-format.md`` (capture format v1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import CaptureError

if TYPE_CHECKING:  # the pattern module needs torch; it is imported where it is used
    from ..patterns import LEDEmitter, Pattern, PatternSet

__all__ = [
    "SETUPS",
    "LIMITED_SETUPS",
    "POLARIZATIONS",
    "ImageEntry",
    "Reference",
    "Noise",
    "PolarizationGroup",
    "Condition",
    "Capture",
    "polarization_key",
    "dark_keys",
]

SETUPS = ("led_sphere", "lcd_panel", "reflective_dome", "continuous")
LIMITED_SETUPS = ("lcd_panel", "reflective_dome")
POLARIZATIONS = ("cross", "parallel", "none")  # named polarizer settings (an angle in degrees is the other kind)


@dataclass(frozen=True)
class Noise:
    """Camera noise model of stored image values (capture.json ``"noise": {"shot": s, "read": r}``).

    ``Var(x) = shot * x + read**2`` for a value ``x`` as stored in the file (RAW: after black-level subtraction
    and division by the white-level range), before exposure normalisation and dark subtraction.  ``shot`` is
    in stored units (variance per unit value, e.g. ``1 / gain`` for ``gain`` electrons per unit), ``read``
    a standard deviation in stored units.

    Examples:
        >>> n = Noise(shot=0.01, read=0.02)
        >>> round(float(n.variance(0.5)), 6), round(float(n.variance(-1.0)), 6)  # shot * max(x, 0) + read**2
        (0.0054, 0.0004)
    """

    shot: float
    read: float

    def variance(self, x):
        """``shot * max(x, 0) + read**2`` (elementwise; numpy arrays or floats)."""
        import numpy as np

        return self.shot * np.maximum(x, 0.0) + self.read * self.read

    def to_dict(self) -> dict:
        return {"shot": self.shot, "read": self.read}


@dataclass(frozen=True)
class ImageEntry:
    """One ``images[]`` entry, resolved.

    Attributes:
        index: position in ``images``.
        file: absolute path of the image.
        rel: the path as written in capture.json.
        pattern: the condition's polynomial (gain applied), or None for an OLAT entry.
        light: LED index for an OLAT entry, else None.
        polarization: ``"cross"``, ``"parallel"``, ``"none"`` or an angle in degrees (float).
        exposure: relative exposure (values are divided by it).
        noise: the entry's own noise model (``images[].noise``), or None (the capture's applies).

    Examples:
        >>> e = ImageEntry(3, Path("/cap/img/a.exr"), "img/a.exr", None, 17, "cross", 1.0)
        >>> e.field, e.angle, ImageEntry(0, Path("b"), "b", None, 0, 45.0, 2.0).angle
        ('images[3]', 90.0, 45.0)
    """

    index: int
    file: Path
    rel: str
    pattern: Pattern | None
    light: int | None
    polarization: str | float
    exposure: float
    noise: Noise | None = None

    @property
    def field(self) -> str:
        return f"images[{self.index}]"

    @property
    def angle(self) -> float | None:
        """Polarizer angle in degrees (parallel = 0, cross = 90), None for ``none``."""
        if self.polarization == "none":
            return None
        if self.polarization == "parallel":
            return 0.0
        if self.polarization == "cross":
            return 90.0
        return float(self.polarization)


@dataclass
class PolarizationGroup:
    """The images of one condition under one polarization (several exposures are merged to HDR).

    Examples:
        >>> PolarizationGroup(45.0, []).key, PolarizationGroup("cross", []).key
        ('45', 'cross')
    """

    polarization: str | float
    entries: list[ImageEntry]

    @property
    def key(self) -> str:
        return polarization_key(self.polarization)


@dataclass
class Condition:
    """One illumination condition: a pattern (pattern mode) or one LED (OLAT mode).

    ``mode`` is ``"pair"`` (cross + parallel), ``"series"`` (>= 3 polarizer angles) or ``"none"``
    (unpolarized: specular only).  ``groups`` are ordered: pair -> (parallel, cross); series -> by angle.

    Examples:
        >>> from roughtorch.io.capture import parse_manifest
        >>> from roughtorch.examples import example_manifest
        >>> m = example_manifest()  # const: a cross/parallel pair; z: a series of 3 polarizer angles
        >>> pair, series = parse_manifest(m, check_files=False).conditions
        >>> pair.name, pair.mode, [g.key for g in pair.groups], [e.rel for e in pair.entries]
        ('const', 'pair', ['parallel', 'cross'], ['p.exr', 'c.exr'])
        >>> series.name, series.mode, series.angles
        ('z', 'series', [0.0, 60.0, 120.0])
    """

    key: tuple
    pattern: Pattern | None
    light: int | None
    mode: str
    groups: list[PolarizationGroup]

    @property
    def name(self) -> str:
        return self.pattern.name if self.pattern is not None else f"light {self.light}"

    @property
    def angles(self) -> list[float]:
        return [float(g.entries[0].angle) for g in self.groups]  # type: ignore[arg-type]

    @property
    def entries(self) -> list[ImageEntry]:
        return [e for g in self.groups for e in g.entries]


@dataclass(frozen=True)
class Reference:
    """The ``reference`` extension: a patch of known diffuse reflectance (capture.json
    ``"reference": {"region": [u0, v0, u1, v1], "albedo": [r, g, b]}``).

    Attributes:
        region: integer pixel bounds ``(u0, v0, u1, v1)``: columns ``u0 <= u < u1``, rows ``v0 <= v < v1``
            (half-open, like Python slices ``[v0:v1, u0:u1]``), inside the image.
        albedo: the patch's diffuse reflectance per channel ``(r, g, b)``, each in (0, 1] (e.g. a
            calibrated grey card or a Spectralon tile).

    Examples:
        >>> Reference(region=(1, 2, 5, 4), albedo=(0.5, 0.5, 0.5)).slices()  # rows 2:4, columns 1:5
        (slice(2, 4, None), slice(1, 5, None))
    """

    region: tuple[int, int, int, int]
    albedo: tuple[float, float, float]

    def slices(self) -> tuple[slice, slice]:
        """``(rows, columns)`` slices of the patch."""
        u0, v0, u1, v1 = self.region
        return slice(v0, v1), slice(u0, u1)


def polarization_key(pol: str | float) -> str:
    """Canonical text of a polarization: ``cross``/``parallel``/``none`` or the angle, e.g. ``45``.

    Examples:
        >>> polarization_key("cross"), polarization_key(45.0), polarization_key(22.5)
        ('cross', '45', '22.5')
    """
    if isinstance(pol, str):
        return pol
    return f"{float(pol):g}"


@dataclass
class Capture:
    """A validated capture (capture format v1); images are not decoded yet (see :mod:`roughtorch.io.responses`).

    Attributes:
        path: the capture.json file; ``root`` its folder (relative paths are resolved against it).
        manifest: the parsed JSON (unmodified).
        setup: one of :data:`SETUPS`.
        camera: a :class:`roughtorch.calib.camera.Camera` module.
        width, height: image size from the camera block.
        lights: an :class:`~roughtorch.patterns.LEDEmitter` when ``lights`` is given, else None.
        coverage_deg: the coverage cone half-angle, or None.
        mask, dark: resolved paths (``dark`` a path or a dict polarization key -> path).
        images: all entries; conditions: grouped (see :class:`Condition`).
        olat: True for one-light-at-a-time captures.
        extra: unknown top-level fields (kept in the report).
        warnings: notes found while validating (non-fatal).
        reference: the albedo reference patch (:class:`Reference`), or None.
        noise: the capture's camera noise model (:class:`Noise`, ``noise``), or None.

    Examples:
        >>> from roughtorch.io.capture import parse_manifest
        >>> from roughtorch.examples import example_manifest
        >>> m = example_manifest()  # const: a cross/parallel pair; z: a series of 3 polarizer angles
        >>> c = parse_manifest(m, check_files=False)
        >>> c.setup, (c.width, c.height), c.polarization_modes, c.has_diffuse, c.olat
        ('led_sphere', (4, 2), ['pair', 'series'], True, False)
        >>> [p.name for p in c.pattern_set.patterns], c.dark_for("cross"), c.files()[0]
        (['const', 'z'], None, ('images[0].file', PosixPath('c.exr')))
    """

    path: Path
    root: Path
    manifest: dict
    setup: str
    camera: Any
    width: int
    height: int
    lights: LEDEmitter | None
    lights_file: Path | None
    coverage_deg: float | None
    mask: Path | None
    dark: Path | dict[str, Path] | None
    images: list[ImageEntry]
    conditions: list[Condition]
    olat: bool
    extra: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    reference: Reference | None = None
    noise: Noise | None = None

    def noise_for(self, entry: ImageEntry) -> Noise | None:
        """The noise model of an image entry: its own ``noise``, else the capture's (None without either)."""
        return entry.noise if entry.noise is not None else self.noise

    # ------------------------------------------------------------------------------------ derived facts
    @property
    def polarization_modes(self) -> list[str]:
        """Distinct polarization modes of the conditions (``pair``, ``series``, ``none``)."""
        return sorted({c.mode for c in self.conditions})

    @property
    def has_diffuse(self) -> bool:
        """True when polarization separates a diffuse part (every condition is a pair or a series)."""
        return all(c.mode != "none" for c in self.conditions)

    @property
    def pattern_set(self) -> PatternSet:
        """The conditions whose responses the estimator sees, in order.

        Pattern mode: the capture's distinct patterns in order of first appearance.  OLAT mode: the
        synthesized set (:mod:`roughtorch.io.capture`: ``SH_9``, or ``LIMITED_7`` for limited setups).
        """
        from ..patterns import LIMITED_7, SH_9, PatternSet

        if self.olat:
            names = LIMITED_7 if self.setup in LIMITED_SETUPS else SH_9
            return PatternSet.from_specs(names)
        return PatternSet(tuple(c.pattern for c in self.conditions))  # type: ignore[misc]

    def coverage(self) -> tuple[Any, float] | None:
        """``(axis (3,), half_angle_rad)`` of the emitter cone for limited setups, else None."""
        if self.coverage_deg is None or self.setup not in LIMITED_SETUPS:
            return None
        from ..calib.camera import camera_axis

        return camera_axis(self.camera), math.radians(self.coverage_deg)

    def files(self) -> list[tuple[str, Path]]:
        """Every file the capture refers to, as (field, path)."""
        out: list[tuple[str, Path]] = []
        if self.lights_file is not None:
            out.append(("lights", self.lights_file))
        if self.mask is not None:
            out.append(("mask", self.mask))
        if isinstance(self.dark, dict):
            out += [(f"dark.{k}", p) for k, p in self.dark.items()]
        elif self.dark is not None:
            out.append(("dark", self.dark))
        out += [(f"{e.field}.file", e.file) for e in self.images]
        return out

    def dark_for(self, pol: str | float) -> tuple[str, Path] | None:
        """The dark frame (field, path) for images of polarization ``pol`` (or None)."""
        if self.dark is None:
            return None
        if isinstance(self.dark, Path):
            return "dark", self.dark
        for key in dark_keys(pol):
            if key in self.dark:
                return f"dark.{key}", self.dark[key]
        raise CaptureError(f"no dark frame for polarization {polarization_key(pol)!r}", file=str(self.path), field="dark")


def dark_keys(pol: str | float) -> list[str]:
    """Keys of a per-polarization ``dark`` object that serve images of ``pol`` (``parallel`` = 0, ``cross`` = 90).

    Examples:
        >>> dark_keys("cross"), dark_keys(0.0), dark_keys(45.0)
        (['cross', '90'], ['0', 'parallel'], ['45'])
    """
    key = polarization_key(pol)
    alias = {"parallel": "0", "cross": "90", "0": "parallel", "90": "cross"}.get(key)
    return [key] + ([alias] if alias else [])
