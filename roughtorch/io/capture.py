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

The resolved capture and its parts (:class:`Capture`, :class:`Condition`, ...) are the types of
:mod:`roughtorch.io.capture_types`, re-exported here.

OLAT captures (``light`` entries) are turned into pattern responses by synthesis,
``I_p = sum_i E_p(l_i) * image_i`` (spec, ``images[].light``); the synthesized set is
:data:`OLAT_PATTERNS_FULL` (the 9 SH conditions) for ``led_sphere``/``continuous`` and
:data:`OLAT_PATTERNS_LIMITED` (const, +-x, +-y, xx, yy) for ``lcd_panel``/``reflective_dome``.
With ``lights`` present in pattern mode the pattern polynomials are used unchanged: the moment solve is
the same, with sums over the LEDs in place of integrals.

References:
    A. Ghosh et al. "Estimating Specular Roughness and Anisotropy from Second Order Spherical Gradient
    Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §3 (the 9 SH conditions).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import CaptureError, PatternError, RoughtorchError
from . import capture_types
from .capture_types import (  # noqa: F401  (every name is re-exported: __all__ below)
    LIMITED_SETUPS,
    POLARIZATIONS,
    SETUPS,
    Capture,
    Condition,
    ImageEntry,
    Noise,
    PolarizationGroup,
    Reference,
    dark_keys,
    polarization_key,
)
from .manifest import (
    capture_schema,
    check_schema,
    image_size,
    manifest_error,
    read_manifest,
    short_json,
)

if TYPE_CHECKING:  # the emitters need torch; they are imported where they are used
    from ..patterns import LEDEmitter, Pattern

# the types of a capture are re-exported: this is their documented path
__all__ = [*capture_types.__all__, "OLAT_PATTERNS_FULL", "OLAT_PATTERNS_LIMITED", "parse_manifest", "load_capture",
           "load_led_emitter", "resolve_file", "parse_reference"]

#: The synthesized pattern sets of OLAT captures (``roughtorch.patterns.SH_9`` / ``LIMITED_7``); loaded on
#: first use (PEP 562) so that this module imports without torch.
_OLAT_SETS = {"OLAT_PATTERNS_FULL": "SH_9", "OLAT_PATTERNS_LIMITED": "LIMITED_7"}


def _noise(value: dict, file, fld: str) -> Noise:
    """Semantic check of a ``noise`` object after the schema (finite, non-negative, not both zero)."""
    shot, read = float(value["shot"]), float(value["read"])
    for name, v in (("shot", shot), ("read", read)):
        if not math.isfinite(v) or v < 0:
            raise manifest_error(f"expected a finite number >= 0, got {value[name]!r}", file, f"{fld}.{name}")
    if shot == 0 and read == 0:
        raise manifest_error("expected shot > 0 or read > 0 (a noise model with zero variance gives no uncertainty)", file, fld)
    return Noise(shot, read)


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
                   check_files: bool = True, build_camera: bool = True) -> Capture:
    """Validate a parsed capture.json and resolve it into a :class:`Capture`.

    Args:
        data: the parsed JSON value.
        file: name used in error messages (the capture.json path).
        root: folder that relative paths are resolved against (default: the folder of ``file``).
        check_files: require every referenced file to exist (default True).
        build_camera: build the camera module (``Capture.camera``); False leaves it None and reads only the
            image size, so the parse imports no torch (what :mod:`roughtorch.io.prefetch` needs to start
            decoding before torch is imported).

    Raises:
        CaptureError: naming ``file``, the JSON path and the expectation; nothing else escapes.

    Examples:
        >>> from roughtorch.examples import example_manifest
        >>> m = example_manifest()  # const: a cross/parallel pair; z: a series of 3 polarizer angles
        >>> c = parse_manifest(m, check_files=False)
        >>> len(c.images), [cond.mode for cond in c.conditions], c.images[1].exposure
        (5, ['pair', 'series'], 0.5)
        >>> parse_manifest({**m, "setup": "dome"}, check_files=False)
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: capture.json: setup: ...
    """
    try:
        return _parse_manifest(data, Path(file), Path(root) if root is not None else Path(file).parent, check_files,
                               build_camera)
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
    from ..pattern_specs import parse_pattern  # torch-free

    entries: list[ImageEntry] = []
    for i, d in enumerate(images):
        fld = f"images[{i}]"
        path = resolve_file(root, d["file"], file, f"{fld}.file", must_exist=check_files)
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
        dark = resolve_file(root, spec, file, "dark", must_exist=check_files)
    else:
        dark = {}
        for k, rel in spec.items():
            try:
                key = k if k in POLARIZATIONS else polarization_key(float(k))
            except ValueError:
                raise manifest_error(f"expected a polarization key (\"cross\", \"parallel\", \"none\" or an angle), got {k!r}",
                           file, f"dark.{k}") from None
            dark[key] = resolve_file(root, rel, file, f"dark.{k}", must_exist=check_files)
        for e in entries:
            if not any(k in dark for k in dark_keys(e.polarization)):
                raise manifest_error(f"no dark frame for polarization {polarization_key(e.polarization)!r} "
                           f"(used by {e.field}); expected keys {sorted(dark)} to cover every polarization",
                           file, "dark")
    return dark


def _manifest_warnings(camera, setup: str, coverage: float | None, lights: LEDEmitter | None, olat: bool,
                       entries: list[ImageEntry], conditions: list[Condition]) -> list[str]:
    """Non-fatal findings copied into the fit report (ignored camera fields, unflagged cones, unused LEDs...)."""
    warnings: list[str] = []
    if camera is not None and camera.ignored_fields:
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


def _parse_manifest(data: Any, file: Path, root: Path, check_files: bool, build_camera: bool = True) -> Capture:
    check_schema(data, file)
    setup = data["setup"]
    if build_camera:
        from ..calib.camera import camera_from_dict

        camera = camera_from_dict(data["camera"], file=str(file))
        width, height = int(camera.width), int(camera.height)
    else:  # the image size only: no camera module, so no torch
        camera = None
        width, height = _camera_size(data["camera"], file)

    lights = lights_file = None
    if "lights" in data:
        lights_file = resolve_file(root, data["lights"], file, "lights", must_exist=True)
        lights = load_led_emitter(lights_file)
    coverage = float(data["coverage_deg"]) if "coverage_deg" in data else None
    mask = resolve_file(root, data["mask"], file, "mask", must_exist=check_files) if "mask" in data else None
    reference = parse_reference(data["reference"], width, height, file) if "reference" in data else None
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


def _camera_size(block: Any, file: Path) -> tuple[int, int]:
    """``(width, height)`` of a camera block, by the cameras' own rule (:func:`~.manifest.image_size`)."""
    get = block.get if isinstance(block, dict) else (lambda key: None)
    return tuple(image_size(get(k), k, file=str(file), field=f"camera.{k}") for k in ("width", "height"))  # type: ignore[return-value]


def load_capture(path: str | Path, *, check_files: bool = True, build_camera: bool = True) -> Capture:
    """Read and validate ``capture.json`` (``path`` is the file or its folder).

    Raises:
        CaptureError: unreadable or malformed JSON, schema or semantic violations (message names the file,
            the JSON path and the expectation).

    Examples:
        >>> from roughtorch.examples import example_manifest
        >>> m = example_manifest()  # const: a cross/parallel pair; z: a series of 3 polarizer angles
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
    return parse_manifest(data, file=p, root=p.parent, check_files=check_files, build_camera=build_camera)


def __getattr__(name: str):
    if name in _OLAT_SETS:
        from .. import patterns

        return getattr(patterns, _OLAT_SETS[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
