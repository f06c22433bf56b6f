"""The capture manifest (``capture.json``, capture format v1): parse, validate, describe.

Normative contract: ``../shared/spec/capture-format.md``.  Validation runs in two stages:

1. **Structure** against the published JSON Schema ``roughtorch/data/capture.schema.json``
   (:mod:`roughtorch.io.manifest`: :func:`~roughtorch.io.manifest.read_manifest`,
   :func:`~roughtorch.io.manifest.check_schema`, draft 2020-12, checked with ``jsonschema``).  Unknown
   top-level fields are allowed and kept (:attr:`Capture.extra`, copied into the fit report); an unknown field inside an image
   entry is an error.
2. **Semantics**: pattern polynomials (presets, explicit ``{"A", "b", "c"}``, optional ``gain`` inside the
   pattern object or, as a documented extension, in the image entry), light indices against ``lights``,
   camera block (:func:`roughtorch.calib.camera.camera_from_dict`), files exist, polarization groups are
   complete (a cross/parallel pair, a series of >= 3 polarizer angles, or ``none``), no mix of pattern and
   one-light-at-a-time (OLAT) entries.  The ``reference`` extension (a patch of known albedo, see
   :class:`Reference`) must lie inside the image and be non-empty.

Every failure raises :class:`~roughtorch.errors.CaptureError` whose one-line message names the file, the
JSON path of the field (e.g. ``images[3].polarization``) and what was expected.  No other exception
escapes :func:`load_capture` / :func:`parse_manifest` (a hypothesis fuzz test holds it to that).

Conditions.  Images are grouped into *conditions*: one per distinct pattern polynomial (pattern mode) or
per LED (OLAT mode).  Within a condition the images are grouped by polarization and, inside that, the
exposures of one group are merged into one HDR response (:mod:`roughtorch.io.responses`).  Polarizations are
normalised to polarizer angles in degrees where that makes sense: ``parallel`` = 0, ``cross`` = 90.

OLAT captures (``light`` entries) are turned into pattern responses by synthesis,
``I_p = sum_i E_p(l_i) * image_i`` (spec, ``images[].light``); the synthesized set is
:data:`OLAT_PATTERNS_FULL` (the 9 SH conditions) for ``led_sphere``/``continuous`` and
:data:`OLAT_PATTERNS_LIMITED` (const, +-x, +-y, xx, yy) for ``lcd_panel``/``reflective_dome``.
With ``lights`` present in pattern mode the pattern polynomials are used unchanged: the moment solve is
the same, with sums over the LEDs in place of integrals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import CaptureError, PatternError, RoughtorchError
from .manifest import (
    capture_schema,
    check_schema,
    manifest_error,
    read_manifest,
    short_json,
)

if TYPE_CHECKING:  # the pattern and camera modules need torch; they are imported where they are used
    from ..patterns import LEDEmitter, Pattern, PatternSet

__all__ = [
    "SETUPS",
    "LIMITED_SETUPS",
    "POLARIZATIONS",
    "OLAT_PATTERNS_FULL",
    "OLAT_PATTERNS_LIMITED",
    "ImageEntry",
    "Reference",
    "Noise",
    "PolarizationGroup",
    "Condition",
    "Capture",
    "parse_manifest",
    "load_capture",
    "load_led_emitter",
    "resolve_file",
    "parse_reference",
]

SETUPS = ("led_sphere", "lcd_panel", "reflective_dome", "continuous")
LIMITED_SETUPS = ("lcd_panel", "reflective_dome")
POLARIZATIONS = ("cross", "parallel", "none")  # named polarizer settings (an angle in degrees is the other kind)
#: The synthesized pattern sets of OLAT captures (``roughtorch.patterns.SH_9`` / ``LIMITED_7``); loaded on
#: first use (PEP 562) so that this module imports without torch.
_OLAT_SETS = {"OLAT_PATTERNS_FULL": "SH_9", "OLAT_PATTERNS_LIMITED": "LIMITED_7"}


# --------------------------------------------------------------------------------------------- data model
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


def _noise(value: dict, file, fld: str) -> Noise:
    """Semantic check of a ``noise`` object after the schema (finite, non-negative, not both zero)."""
    shot, read = float(value["shot"]), float(value["read"])
    for name, v in (("shot", shot), ("read", read)):
        if not math.isfinite(v) or v < 0:
            raise manifest_error(f"expected a finite number >= 0, got {value[name]!r}", file, f"{fld}.{name}")
    if shot == 0 and read == 0:
        raise manifest_error("expected shot > 0 or read > 0 (a noise model with zero variance gives no uncertainty)", file, fld)
    return Noise(shot, read)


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
        >>> m = {"format": "roughtorch.capture/1", "setup": "led_sphere",
        ...      "camera": {"model": "orthographic", "width": 4, "height": 2, "view": [0, 0, 1], "up": [0, 1, 0]},
        ...      "images": [{"file": "c.exr", "pattern": "const", "polarization": "cross"},
        ...                 {"file": "p.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
        ...                 {"file": "z0.exr", "pattern": "z", "polarization": 0},
        ...                 {"file": "z60.exr", "pattern": "z", "polarization": 60},
        ...                 {"file": "z120.exr", "pattern": "z", "polarization": 120}]}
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


def _reference(value: dict, width: int, height: int, file) -> Reference:
    """Semantic checks of ``reference`` after the schema (integers, 4 and 3 items, albedo in (0, 1])."""
    u0, v0, u1, v1 = (int(x) for x in value["region"])
    if not (u0 < u1 and v0 < v1):
        raise manifest_error(f"expected u0 < u1 and v0 < v1 (a non-empty patch), got {[u0, v0, u1, v1]}", file, "reference.region")
    if u1 > width or v1 > height:
        raise manifest_error(f"patch {[u0, v0, u1, v1]} extends beyond the {width}x{height} image: expected u1 <= {width} "
                   f"and v1 <= {height}", file, "reference.region")
    albedo = tuple(float(x) for x in value["albedo"])
    if not all(math.isfinite(a) for a in albedo):
        raise manifest_error(f"expected finite reflectances in (0, 1], got {list(albedo)}", file, "reference.albedo")
    return Reference(region=(u0, v0, u1, v1), albedo=albedo)  # type: ignore[arg-type]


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
        >>> m = {"format": "roughtorch.capture/1", "setup": "led_sphere",
        ...      "camera": {"model": "orthographic", "width": 4, "height": 2, "view": [0, 0, 1], "up": [0, 1, 0]},
        ...      "images": [{"file": "c.exr", "pattern": "const", "polarization": "cross"},
        ...                 {"file": "p.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
        ...                 {"file": "z0.exr", "pattern": "z", "polarization": 0},
        ...                 {"file": "z60.exr", "pattern": "z", "polarization": 60},
        ...                 {"file": "z120.exr", "pattern": "z", "polarization": 120}]}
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
        synthesized set (module docstring).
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
        for key in _dark_keys(pol):
            if key in self.dark:
                return f"dark.{key}", self.dark[key]
        raise CaptureError(f"no dark frame for polarization {polarization_key(pol)!r}", file=str(self.path), field="dark")


def _dark_keys(pol: str | float) -> list[str]:
    """Keys of a per-polarization ``dark`` object that serve images of ``pol`` (``parallel`` = 0, ``cross`` = 90)."""
    key = polarization_key(pol)
    alias = {"parallel": "0", "cross": "90", "0": "parallel", "90": "cross"}.get(key)
    return [key] + ([alias] if alias else [])


# ---------------------------------------------------------------------------------------------- parsing
def _resolve(root: Path, rel: str, file, fld: str, *, must_exist: bool = True) -> Path:
    if "\x00" in rel:
        raise manifest_error("path contains a NUL character", file, fld)
    p = Path(rel)
    p = p if p.is_absolute() else root / p
    if must_exist:
        try:
            exists = p.exists()
        except (OSError, ValueError):
            exists = False
        if not exists:
            raise manifest_error(f"file not found: {p}", file, fld)
        if not p.is_file():
            raise manifest_error(f"expected a file, found a directory or special file: {p}", file, fld)
    return p


def resolve_file(root: Path, rel: str, file, fld: str, *, must_exist: bool = True) -> Path:
    """``rel`` (as written in capture.json ``file``) resolved against the capture folder ``root``.

    Raises:
        CaptureError: NUL in the path; with ``must_exist`` a missing file or a directory (naming ``fld``).

    Examples:
        >>> resolve_file(Path("/cap"), "img/a.exr", "capture.json", "images[0].file", must_exist=False)
        PosixPath('/cap/img/a.exr')
        >>> resolve_file(Path("/nonexistent"), "a.exr", "capture.json", "images[0].file")
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: capture.json: images[0].file: file not found: /nonexistent/a.exr
    """
    return _resolve(root, rel, file, fld, must_exist=must_exist)


def parse_reference(value: dict, width: int, height: int, file) -> Reference:
    """The ``reference`` block (schema-checked) as a :class:`Reference` inside a ``width x height`` image.

    Examples:
        >>> parse_reference({"region": [0, 0, 2, 2], "albedo": [0.9, 0.9, 0.9]}, 4, 4, "capture.json").region
        (0, 0, 2, 2)
        >>> parse_reference({"region": [0, 0, 8, 2], "albedo": [0.9, 0.9, 0.9]}, 4, 4, "capture.json")
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: capture.json: reference.region: patch [0, 0, 8, 2] extends beyond the 4x4 image: expected u1 <= 4 and v1 <= 4
    """
    return _reference(value, width, height, file)


def load_led_emitter(path: str | Path, *, field: str = "lights") -> LEDEmitter:
    """The :class:`~roughtorch.patterns.LEDEmitter` of a lights CSV (header ``x,y,z,weight``; one LED per row).

    Parsing and validation are :func:`roughtorch.calib.leds.read_lights_csv`'s (which returns the
    :class:`~roughtorch.calib.leds.LEDLayout`); ``field`` names the manifest field in error messages.

    Examples:
        >>> import tempfile
        >>> csv = Path(tempfile.mkdtemp()) / "lights.csv"
        >>> _ = csv.write_text("x,y,z,weight\\n0,0,2,1\\n1,0,0,0.5\\n")
        >>> leds = load_led_emitter(csv)
        >>> leds.directions.tolist(), leds.weights.tolist()  # directions normalised
        ([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], [1.0, 0.5])
    """
    from ..calib.leds import read_lights_csv as _read_layout
    from ..patterns import LEDEmitter

    try:
        layout = _read_layout(path)
    except CaptureError as err:
        if field == "lights":
            raise
        raise CaptureError(str(err).replace(": lights: ", f": {field}: ", 1)) from None
    return LEDEmitter(layout.directions, layout.weights)


def _pattern_key(p: Pattern) -> tuple:
    return (p.A, p.b, p.c)


def _polarization(value, file, fld: str) -> str | float:
    if isinstance(value, str):
        if value not in POLARIZATIONS:  # schema catches this; kept for direct callers
            raise manifest_error(f"expected \"cross\", \"parallel\", \"none\" or an angle in degrees, got {short_json(value)}", file, fld)
        return value
    v = float(value)
    if not math.isfinite(v):
        raise manifest_error(f"polarizer angle must be finite, got {value!r}", file, fld)
    return v


def _group_condition(key, pattern, light, entries: list[ImageEntry], file) -> Condition:
    name = pattern.name if pattern is not None else f"light {light}"
    where = ", ".join(e.field for e in entries)
    pols = {}
    for e in entries:
        pols.setdefault(e.polarization if isinstance(e.polarization, str) else float(e.polarization), []).append(e)
    if "none" in pols:
        if len(pols) > 1:
            raise manifest_error(f"condition {name!r} mixes polarization \"none\" with polarized images ({where}): "
                       "expected either unpolarized images only or polarized ones only", file,
                       f"{pols['none'][0].field}.polarization")
        return Condition(key, pattern, light, "none", [PolarizationGroup("none", pols["none"])])
    by_angle: dict[float, list[ImageEntry]] = {}
    for e in entries:
        a = float(e.angle) % 180.0  # type: ignore[arg-type]
        a = 0.0 if abs(a - 180.0) < 1e-9 else a
        by_angle.setdefault(round(a, 9), []).append(e)
    angles = sorted(by_angle)
    if set(angles) <= {0.0, 90.0}:
        if len(angles) == 2:
            groups = [PolarizationGroup("parallel", by_angle[0.0]), PolarizationGroup("cross", by_angle[90.0])]
            return Condition(key, pattern, light, "pair", groups)
        missing = "cross" if angles == [0.0] else "parallel"
        have = entries[0]
        raise manifest_error(f"condition {name!r} has no {missing} image (only {polarization_key(have.polarization)} in {where}): "
                   "expected a cross/parallel pair, a series of >= 3 polarizer angles, or \"none\"", file,
                   f"{have.field}.polarization")
    if len(angles) < 3:
        raise manifest_error(f"condition {name!r} has polarizer angles {angles} ({where}): expected a cross/parallel pair "
                   "(90 and 0 degrees) or >= 3 distinct angles modulo 180 for a series fit", file,
                   f"{entries[0].field}.polarization")
    groups = [PolarizationGroup(by_angle[a][0].polarization, by_angle[a]) for a in angles]
    return Condition(key, pattern, light, "series", groups)


def parse_manifest(data: Any, *, file: str | Path = "capture.json", root: str | Path | None = None,
                   check_files: bool = True) -> Capture:
    """Validate a parsed capture.json and resolve it into a :class:`Capture`.

    Args:
        data: the parsed JSON value.
        file: name used in error messages (the capture.json path).
        root: folder that relative paths are resolved against (default: the folder of ``file``).
        check_files: require every referenced file to exist (default True).

    Raises:
        CaptureError: naming ``file``, the JSON path and the expectation; nothing else escapes.

    Examples:
        >>> m = {"format": "roughtorch.capture/1", "setup": "led_sphere",
        ...      "camera": {"model": "orthographic", "width": 4, "height": 2, "view": [0, 0, 1], "up": [0, 1, 0]},
        ...      "images": [{"file": "c.exr", "pattern": "const", "polarization": "cross"},
        ...                 {"file": "p.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
        ...                 {"file": "z0.exr", "pattern": "z", "polarization": 0},
        ...                 {"file": "z60.exr", "pattern": "z", "polarization": 60},
        ...                 {"file": "z120.exr", "pattern": "z", "polarization": 120}]}
        >>> c = parse_manifest(m, check_files=False)
        >>> len(c.images), [cond.mode for cond in c.conditions], c.images[1].exposure
        (5, ['pair', 'series'], 0.5)
        >>> parse_manifest({**m, "setup": "dome"}, check_files=False)
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: capture.json: setup: ...
    """
    try:
        return _parse_manifest(data, Path(file), Path(root) if root is not None else Path(file).parent, check_files)
    except CaptureError:
        raise
    except RoughtorchError as e:  # PatternError, ShapeError, CalibrationError from helpers
        raise manifest_error(str(e), file) from None
    except RecursionError:
        raise manifest_error("JSON nesting too deep", file) from None
    except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError) as e:
        raise manifest_error(f"invalid manifest ({type(e).__name__}: {e})", file) from None


def _image_entries(images: list, file: Path, root: Path, check_files: bool, lights: LEDEmitter | None,
                   lights_file: Path | None) -> list[ImageEntry]:
    """The ``images[]`` entries (schema-valid) resolved: file, pattern (with gain) or LED, polarization, exposure."""
    from ..patterns import parse_pattern

    entries: list[ImageEntry] = []
    for i, d in enumerate(images):
        fld = f"images[{i}]"
        path = _resolve(root, d["file"], file, f"{fld}.file", must_exist=check_files)
        pattern = None
        light = None
        if "pattern" in d:
            try:
                pattern = parse_pattern(d["pattern"])
                if "gain" in d:
                    pattern = pattern.scaled(float(d["gain"]))
            except PatternError as e:
                raise manifest_error(str(e), file, f"{fld}.pattern") from None
        else:
            light = int(d["light"])
            if lights is None:
                raise manifest_error("a one-light-at-a-time entry needs the top-level \"lights\" CSV", file, f"{fld}.light")
            if light >= len(lights):
                raise manifest_error(f"LED index {light} out of range: {lights_file} has {len(lights)} LEDs (0..{len(lights) - 1})",
                           file, f"{fld}.light")
            if "gain" in d:
                raise manifest_error("gain applies to patterns only, not to one-light-at-a-time entries", file, f"{fld}.gain")
        pol = _polarization(d["polarization"], file, f"{fld}.polarization")
        exposure = float(d.get("exposure", 1.0))
        if not math.isfinite(exposure) or exposure <= 0:
            raise manifest_error(f"expected a positive finite exposure, got {d.get('exposure')!r}", file, f"{fld}.exposure")
        inoise = _noise(d["noise"], file, f"{fld}.noise") if "noise" in d else None
        entries.append(ImageEntry(i, path, d["file"], pattern, light, pol, exposure, inoise))
    return entries


def _conditions(entries: list[ImageEntry], olat: bool, file: Path) -> list[Condition]:
    """Images grouped into conditions (one per pattern, or per LED for OLAT), each a pair, a series or "none"."""
    groups: dict[tuple, list[ImageEntry]] = {}
    for e in entries:
        key = ("light", e.light) if olat else _pattern_key(e.pattern)  # type: ignore[arg-type]
        groups.setdefault(key, []).append(e)
    conditions = [
        _group_condition(k, None if olat else es[0].pattern, es[0].light if olat else None, es, file)
        for k, es in groups.items()
    ]
    if olat:
        ref = conditions[0]
        for c in conditions[1:]:
            if [g.key for g in c.groups] != [g.key for g in ref.groups]:
                raise manifest_error(f"light {c.light} has polarizations {[g.key for g in c.groups]}, expected "
                           f"{[g.key for g in ref.groups]} like light {ref.light}: every LED of an OLAT capture needs "
                           "the same polarizations", file, f"{c.entries[0].field}.polarization")
    if len({c.mode == "none" for c in conditions}) > 1:
        c = next(c for c in conditions if c.mode == "none")
        raise manifest_error("some conditions are unpolarized (\"none\") and others polarized: expected one kind for the "
                   "whole capture", file, f"{c.entries[0].field}.polarization")
    return conditions


def _dark_frames(spec, entries: list[ImageEntry], file: Path, root: Path, check_files: bool
                 ) -> Path | dict[str, Path]:
    """The ``dark`` field: one frame, or one per polarization key covering every image's polarization."""
    if isinstance(spec, str):
        dark = _resolve(root, spec, file, "dark", must_exist=check_files)
    else:
        dark = {}
        for k, rel in spec.items():
            try:
                key = k if k in POLARIZATIONS else polarization_key(float(k))
            except ValueError:
                raise manifest_error(f"expected a polarization key (\"cross\", \"parallel\", \"none\" or an angle), got {k!r}",
                           file, f"dark.{k}") from None
            dark[key] = _resolve(root, rel, file, f"dark.{k}", must_exist=check_files)
        for e in entries:
            if not any(k in dark for k in _dark_keys(e.polarization)):
                raise manifest_error(f"no dark frame for polarization {polarization_key(e.polarization)!r} "
                           f"(used by {e.field}); expected keys {sorted(dark)} to cover every polarization",
                           file, "dark")
    return dark


def _manifest_warnings(camera, setup: str, coverage: float | None, lights: LEDEmitter | None, olat: bool,
                       entries: list[ImageEntry], conditions: list[Condition]) -> list[str]:
    """Non-fatal findings copied into the fit report (ignored camera fields, unflagged cones, unused LEDs...)."""
    warnings: list[str] = []
    if camera.ignored_fields:
        warnings.append(f"camera: unknown field(s) {list(camera.ignored_fields)} ignored")
    if setup in LIMITED_SETUPS and coverage is None:
        warnings.append(f"setup {setup!r} without coverage_deg: pixels whose lobe leaves the emitter cone are not flagged")
    if lights is not None and olat:
        used = {e.light for e in entries}
        unused = len(lights) - len(used)
        if unused:
            warnings.append(f"{unused} of {len(lights)} LEDs have no image: the synthesized patterns omit them")
    for c in conditions:
        for g in c.groups:
            exps = [e.exposure for e in g.entries]
            if len(exps) != len(set(exps)):
                warnings.append(f"condition {c.name!r} ({g.key}): repeated exposures {exps} are averaged")
    return warnings


def _parse_manifest(data: Any, file: Path, root: Path, check_files: bool) -> Capture:
    check_schema(data, file)
    setup = data["setup"]
    from ..calib.camera import camera_from_dict

    camera = camera_from_dict(data["camera"], file=str(file))
    width, height = int(camera.width), int(camera.height)

    lights = lights_file = None
    if "lights" in data:
        lights_file = _resolve(root, data["lights"], file, "lights", must_exist=True)
        lights = load_led_emitter(lights_file)
    coverage = float(data["coverage_deg"]) if "coverage_deg" in data else None
    mask = _resolve(root, data["mask"], file, "mask", must_exist=check_files) if "mask" in data else None
    reference = _reference(data["reference"], width, height, file) if "reference" in data else None
    noise = _noise(data["noise"], file, "noise") if "noise" in data else None

    entries = _image_entries(data["images"], file, root, check_files, lights, lights_file)

    olat_entries = [e for e in entries if e.light is not None]
    olat = bool(olat_entries)
    if olat and len(olat_entries) != len(entries):
        first = next(e for e in entries if e.pattern is not None)
        raise manifest_error("capture mixes one-light-at-a-time (light) entries with pattern entries: expected one kind only",
                   file, f"{first.field}.pattern")

    conditions = _conditions(entries, olat, file)

    dark = _dark_frames(data["dark"], entries, file, root, check_files) if "dark" in data else None

    warnings = _manifest_warnings(camera, setup, coverage, lights, olat, entries, conditions)
    extra = {k: v for k, v in data.items() if k not in capture_schema()["properties"]}
    return Capture(
        path=file, root=root, manifest=data, setup=setup, camera=camera, width=width, height=height,
        lights=lights, lights_file=lights_file, coverage_deg=coverage, mask=mask, dark=dark, images=entries,
        conditions=conditions, olat=olat, extra=extra, warnings=warnings, reference=reference, noise=noise,
    )


def load_capture(path: str | Path, *, check_files: bool = True) -> Capture:
    """Read and validate ``capture.json`` (``path`` is the file or its folder).

    Raises:
        CaptureError: unreadable or malformed JSON, schema or semantic violations (message names the file,
            the JSON path and the expectation).

    Examples:
        >>> m = {"format": "roughtorch.capture/1", "setup": "led_sphere",
        ...      "camera": {"model": "orthographic", "width": 4, "height": 2, "view": [0, 0, 1], "up": [0, 1, 0]},
        ...      "images": [{"file": "c.exr", "pattern": "const", "polarization": "cross"},
        ...                 {"file": "p.exr", "pattern": "const", "polarization": "parallel", "exposure": 0.5},
        ...                 {"file": "z0.exr", "pattern": "z", "polarization": 0},
        ...                 {"file": "z60.exr", "pattern": "z", "polarization": 60},
        ...                 {"file": "z120.exr", "pattern": "z", "polarization": 120}]}
        >>> import json, tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "capture.json").write_text(json.dumps(m))
        >>> load_capture(folder, check_files=False).path.name
        'capture.json'
        >>> load_capture(folder)
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: ...capture.json: images[0].file: file not found: .../c.exr
    """
    data, p = read_manifest(path)
    return parse_manifest(data, file=p, root=p.parent, check_files=check_files)


def __getattr__(name: str):
    if name in _OLAT_SETS:
        from .. import patterns

        return getattr(patterns, _OLAT_SETS[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
