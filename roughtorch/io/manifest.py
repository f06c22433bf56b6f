"""``capture.json`` as JSON (capture format v1): read it, and check its structure against the published schema.

Stage 1 of the manifest validation (:mod:`roughtorch.io.capture` does stage 2, the semantics):

* :func:`read_manifest`: the file (or the folder holding it) read as UTF-8 JSON, at most 64 MiB, NaN and
  Infinity refused;
* :func:`check_schema`: a JSON object, ``format`` equal to :data:`FORMAT`, then the published JSON Schema
  ``roughtorch/data/capture.schema.json`` (:func:`capture_schema`, draft 2020-12, checked with ``jsonschema``,
  imported on first use).

Every failure raises :class:`~roughtorch.errors.CaptureError` (:func:`manifest_error`) whose one-line message
names the file, the JSON path of the field (:func:`json_path`, e.g. ``images[3].polarization``) and what was
expected.  Standard library only (and ``jsonschema`` for :func:`check_schema`): importable without torch, and
used as is by the torch-free runner ``onnx/run_capture.py``.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import CaptureError

__all__ = ["FORMAT", "json_path", "schema_path", "capture_schema", "check_schema", "read_manifest", "manifest_error",
           "short_json", "image_size"]

FORMAT = "roughtorch.capture/1"
_MAX_JSON_BYTES = 64 << 20


def json_path(parts) -> str:
    """``["images", 3, "polarization"]`` -> ``images[3].polarization`` (``$`` for the root).

    Examples:
        >>> json_path(["images", 3, "polarization"]), json_path([])
        ('images[3].polarization', '$')
    """
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out or "$"


def schema_path() -> Path:
    """Filesystem path of the shipped JSON Schema of capture.json (format v1).

    Examples:
        >>> schema_path().name, schema_path().is_file()
        ('capture.schema.json', True)
    """
    return Path(str(resources.files("roughtorch") / "data" / "capture.schema.json"))


@lru_cache(maxsize=1)
def capture_schema() -> dict:
    """The JSON Schema of capture.json (format v1) as a dict (draft 2020-12).

    Examples:
        >>> s = capture_schema()
        >>> s["$schema"], s["type"]
        ('https://json-schema.org/draft/2020-12/schema', 'object')
    """
    return json.loads(schema_path().read_text(encoding="utf-8"))


@lru_cache(maxsize=1)
def _validator():
    import jsonschema

    schema = capture_schema()
    cls = jsonschema.validators.validator_for(schema)
    return cls(schema)


def short_json(value: Any, limit: int = 60) -> str:
    """``value`` as JSON text for an error message, cut to ``limit`` characters.

    Examples:
        >>> short_json({"a": [1, 2]}), short_json("x" * 100, limit=10)
        ('{"a": [1, 2]}', '"xxxxxx...')
    """
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _schema_error_message(err) -> tuple[str, str]:
    """(field, message) for a jsonschema ValidationError, one line."""
    path = json_path(list(err.absolute_path))
    expect = err.schema.get("x-expect") if isinstance(err.schema, Mapping) else None
    v = err.validator
    if v == "required":
        missing = err.message.split("'")[1] if "'" in err.message else err.message
        sub = json_path(list(err.absolute_path) + [missing])
        return sub, "missing required field" + (f" ({expect})" if expect and path == "$" else "")
    if v == "additionalProperties":
        return path, " ".join(err.message.split()) + (f"; expected {expect}" if expect else "")
    if expect:
        return path, f"expected {expect}, got {short_json(err.instance)}"
    return path, " ".join(err.message.split())


def image_size(value, what: str, *, file=None, field=None) -> int:
    """A camera's ``width`` or ``height``: a positive integer, else :class:`~roughtorch.errors.CaptureError`
    (the rule of :mod:`roughtorch.calib.camera`'s cameras, here without torch for the manifest's parser).

    Examples:
        >>> image_size(4, "width")
        4
        >>> image_size(4.0, "width", field="camera.width")
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: camera.width: width must be a positive integer, got 4.0
    """
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise CaptureError(f"{what} must be a positive integer, got {value!r}", file=file, field=field)
    return int(value)


def manifest_error(msg: str, file, fld: str | None = None) -> CaptureError:
    """The :class:`~roughtorch.errors.CaptureError` (not raised) naming ``file``, the JSON path ``fld`` and ``msg``
    (on one line).

    Example:
        >>> str(manifest_error("expected a positive finite exposure,\\n got -1", "capture.json", "images[3].exposure"))
        'capture.json: images[3].exposure: expected a positive finite exposure, got -1'
    """
    return CaptureError(" ".join(str(msg).split()), file=str(file), field=fld)


def check_schema(data: Any, file: str | Path = "capture.json") -> None:
    """Structural checks of a parsed capture.json: a JSON object, ``format``, the published JSON Schema.

    Raises:
        CaptureError: naming ``file``, the JSON path and the expectation.

    Examples:
        >>> check_schema([1, 2])
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: capture.json: $: expected a JSON object at the top level, got list
        >>> check_schema({"format": "roughtorch.capture/2"})
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: capture.json: format: expected the string "roughtorch.capture/1", got "roughtorch.capture/2"
    """
    if not isinstance(data, dict):
        raise manifest_error(f"expected a JSON object at the top level, got {type(data).__name__}", file, "$")
    if "format" in data and data["format"] != FORMAT:
        raise manifest_error(f"expected the string \"{FORMAT}\", got {short_json(data['format'])}", file, "format")
    errors = sorted(_validator().iter_errors(data), key=lambda e: (len(list(e.absolute_path)), list(map(str, e.absolute_path))))
    if errors:
        import jsonschema

        best = jsonschema.exceptions.best_match(errors)
        # prefer the deepest precise error below a oneOf at the image level (e.g. a bad polarization)
        fld, msg = _schema_error_message(best)
        raise manifest_error(msg, file, fld)


def read_manifest(path: str | Path) -> tuple[Any, Path]:
    """The parsed JSON of ``capture.json`` (``path`` is the file or its folder) and the file's path.

    Only the JSON is read (no schema or semantic checks: :func:`check_schema`,
    :func:`roughtorch.io.capture.parse_manifest`); needs neither torch nor jsonschema.

    Raises:
        CaptureError: missing, unreadable, oversized, non-UTF-8 or malformed JSON (NaN/Infinity refused).

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "capture.json").write_text('{"format": "roughtorch.capture/1"}')
        >>> data, path = read_manifest(folder)
        >>> data, path.name
        ({'format': 'roughtorch.capture/1'}, 'capture.json')
        >>> _ = (folder / "capture.json").write_text('{"exposure": NaN}')
        >>> read_manifest(folder)
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: ...capture.json: malformed JSON: NaN is not valid JSON (numbers must be finite)
    """
    p = Path(path)
    if p.is_dir():
        p = p / "capture.json"
    if not p.is_file():
        raise manifest_error("capture manifest not found (expected a folder holding capture.json, or the file itself)", p)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise manifest_error(f"cannot read the manifest ({e.strerror or e})", p) from None
    if len(raw) > _MAX_JSON_BYTES:
        raise manifest_error(f"manifest is larger than {_MAX_JSON_BYTES >> 20} MiB", p)
    try:
        data = json.loads(raw.decode("utf-8-sig"), parse_constant=_reject_constant)
    except UnicodeDecodeError as e:
        raise manifest_error(f"not UTF-8 text ({e.reason} at byte {e.start})", p) from None
    except json.JSONDecodeError as e:
        raise manifest_error(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}", p) from None
    except RecursionError:
        raise manifest_error("malformed JSON: nesting too deep", p) from None
    except ValueError as e:
        raise manifest_error(f"malformed JSON: {e}", p) from None
    return data, p


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON (numbers must be finite)")
