"""Reader of OpenCV FileStorage files (YAML ``%YAML:1.0``, XML ``<opencv_storage>``, JSON) into Python data.

What OpenCV's ``cv::FileStorage`` writes: maps of named nodes, sequences, scalars and matrices.

* YAML: block maps and sequences, flow collections ``[ ... ]`` / ``{ ... }`` over several lines, quoted and
  plain scalars, ``#`` comments, the ``%YAML:1.0`` directive and ``---``; matrices tagged ``!!opencv-matrix``
  (or ``!!opencv-nd-matrix``), which is what plain YAML loaders choke on.
* XML: ``<opencv_storage>`` root; matrices ``type_id="opencv-matrix"`` with ``rows``, ``cols``, ``dt`` and
  whitespace-separated ``data``; sequences as whitespace-separated text or ``<_>`` elements.
* JSON: objects; matrices ``{"type_id": "opencv-matrix", ...}``.

Matrices come back as :class:`OpenCVMatrix` (a dict with ``rows``, ``cols``, ``dt``, ``data``);
:func:`matrix_values` reads any of them, for every ``dt`` (``u c w s i f d h`` with an optional channel
count, e.g. ``"2f"``).  Node names are compared with :func:`lookup` case-insensitively and ignoring
``_``, ``-`` and blanks.  base64-encoded data (``cv::FileStorage::BASE64``) is refused.

References:
    * G. Bradski. "The OpenCV Library". Dr. Dobb's Journal of Software Tools, 2000 (FileStorage format).
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

from ..errors import CalibrationError

__all__ = ["OpenCVMatrix", "lookup", "matrix_values", "norm_name", "read_opencv_storage"]


def norm_name(name: str) -> str:
    """Node names compare case-insensitively and ignoring ``_``, ``-`` and spaces (``Camera_Matrix`` ==
    ``cameraMatrix``).

    Examples:
        >>> norm_name('Camera_Matrix'), norm_name('distortion-coefficients')
        ('cameramatrix', 'distortioncoefficients')
    """
    return "".join(ch for ch in str(name).lower() if ch.isalnum())


#: OpenCV matrix element types (``dt``): uchar, schar, ushort, short, int, float, double, float16
_DT_TYPES = "ucwsifdh"


class OpenCVMatrix(dict):
    """An OpenCV matrix node (``!!opencv-matrix`` / ``type_id="opencv-matrix"``): ``rows``, ``cols``, ``dt``,
    ``data`` (or ``sizes`` for ``opencv-nd-matrix``).

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / 'calib.yml'
        >>> _ = path.write_text('%YAML:1.0\\n---\\nD: !!opencv-matrix\\n  rows: 1\\n  cols: 2\\n  dt: d\\n'
        ...                     '  data: [0.1, -0.02]\\n')
        >>> node = read_opencv_storage(path)["D"]
        >>> isinstance(node, OpenCVMatrix), node["rows"], node["cols"], node["data"]
        (True, 1, 2, [0.1, -0.02])
    """


def _scalar(text: str) -> Any:
    """A YAML/XML scalar: quoted -> str; integer; float (``1.``, ``3e+002``, ``.Inf``, ``.Nan``); else str."""
    v = text.strip()
    if len(v) >= 2 and v[0] == v[-1] and v[0] in "\"'":
        return v[1:-1].replace('\\"', '"') if v[0] == '"' else v[1:-1].replace("''", "'")
    if v and (v.lstrip("+-").isdigit()):
        return int(v)
    low = v.lower()
    if low in (".inf", "+.inf"):
        return math.inf
    if low == "-.inf":
        return -math.inf
    if low == ".nan":
        return math.nan
    try:
        return float(v)
    except ValueError:
        return v


def _strip_comment(line: str) -> str:
    """The line without a ``# comment`` (a ``#`` at the start or after a blank, outside quotes)."""
    quote = None
    i = 0
    while i < len(line):
        ch = line[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 1
            elif ch == quote:
                quote = None
        elif ch in "\"'" and (i == 0 or line[i - 1] in " \t:[{,-"):
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
        i += 1
    return line


def _split_key(text: str) -> tuple[str, str] | None:
    """``key: rest`` -> ``(key, rest)`` (key possibly quoted), or None when ``text`` is not a map entry."""
    if text[:1] in "\"'":
        end = text.find(text[0], 1)
        if end < 0 or text[end + 1:end + 2] != ":":
            return None
        return text[1:end], text[end + 2:].strip()
    for i, ch in enumerate(text):
        if ch in "[{\"'":
            return None
        if ch == ":" and (i + 1 == len(text) or text[i + 1] in " \t"):
            return text[:i].strip(), text[i + 1:].strip()
    return None


class _FlowParser:
    """YAML flow collections ``[ ... ]`` / ``{ ... }`` (nested, quoted strings), as OpenCV writes them."""

    def __init__(self, text: str, where: str) -> None:
        self.s, self.i, self.where = text, 0, where

    def fail(self, msg: str) -> CalibrationError:
        return CalibrationError(f"{self.where}: {msg}")

    def ws(self) -> None:
        while self.i < len(self.s) and self.s[self.i] in " \t\r\n":
            self.i += 1

    def parse(self) -> Any:
        v = self.value()
        self.ws()
        if self.i != len(self.s):
            raise self.fail(f"unexpected text after the closing bracket: {self.s[self.i:self.i + 20]!r}")
        return v

    def value(self) -> Any:
        self.ws()
        if self.i >= len(self.s):
            raise self.fail("unexpected end of a flow collection")
        ch = self.s[self.i]
        if ch == "[":
            return self.items("]")
        if ch == "{":
            return self.items("}")
        if ch in "\"'":
            end = self.i + 1
            while end < len(self.s) and (self.s[end] != ch or (ch == '"' and self.s[end - 1] == "\\")):
                end += 1
            if end >= len(self.s):
                raise self.fail("unterminated quoted string")
            tok, self.i = self.s[self.i:end + 1], end + 1
            return _scalar(tok)
        start = self.i
        while self.i < len(self.s) and self.s[self.i] not in ",]}":
            if self.s[self.i] == ":" and self.i + 1 < len(self.s) and self.s[self.i + 1] in " \t":
                break
            self.i += 1
        return _scalar(self.s[start:self.i])

    def items(self, close: str) -> Any:
        self.i += 1
        out: Any = [] if close == "]" else {}
        while True:
            self.ws()
            if self.i < len(self.s) and self.s[self.i] == close:
                self.i += 1
                return out
            v = self.value()
            self.ws()
            if close == "}":
                if self.i >= len(self.s) or self.s[self.i] != ":":
                    raise self.fail("expected 'key: value' in a flow map")
                self.i += 1
                out[str(v)] = self.value()
                self.ws()
            else:
                out.append(v)
            if self.i < len(self.s) and self.s[self.i] == ",":
                self.i += 1
            elif self.i < len(self.s) and self.s[self.i] == close:
                continue
            else:
                raise self.fail(f"expected ',' or '{close}' in a flow collection")


def _tagged(value: Any, tag: str | None, where: str) -> Any:
    if tag is None:
        return value
    if "binary" in tag or "base64" in tag:
        raise CalibrationError(f"{where}: base64-encoded data is not supported; write the file without "
                               f"cv::FileStorage::BASE64")
    if "opencv-matrix" in tag or "opencv-nd-matrix" in tag:
        if not isinstance(value, Mapping):
            raise CalibrationError(f"{where}: an {tag} must be a map with rows, cols, dt and data")
        return OpenCVMatrix(value)
    return value


class _YamlParser:
    """OpenCV FileStorage YAML (``%YAML:1.0`` / ``%YAML 1.0``, ``---``, ``!!opencv-matrix`` tags): block maps and
    sequences, flow collections over several lines, quoted/plain scalars, ``#`` comments.  Anchors, aliases
    and block scalars (``|``, ``>``) are not part of what OpenCV writes and are refused."""

    def __init__(self, text: str, path: str) -> None:
        self.path = path
        self.lines: list[tuple[int, str, int]] = []
        for no, raw in enumerate(text.splitlines(), 1):
            if raw.startswith(("%", "--- ")) or raw.strip() in ("---", "..."):
                continue
            body = _strip_comment(raw).rstrip()
            if not body.strip():
                continue
            lead = body[:len(body) - len(body.lstrip())]
            if "\t" in lead:
                raise CalibrationError(f"{path}: line {no}: tab in indentation (YAML indents with spaces)")
            self.lines.append((len(lead), body.strip(), no))
        self.i = 0

    def fail(self, no: int, msg: str) -> CalibrationError:
        return CalibrationError(f"{self.path}: line {no}: {msg}")

    def parse(self) -> Any:
        if not self.lines:
            return {}
        v = self.block(self.lines[0][0])
        if self.i < len(self.lines):
            raise self.fail(self.lines[self.i][2], f"unexpected indentation of {self.lines[self.i][1]!r}")
        return v

    @staticmethod
    def _is_item(text: str) -> bool:
        return text == "-" or text.startswith("- ")

    def block(self, indent: int) -> Any:
        return self.seq(indent) if self._is_item(self.lines[self.i][1]) else self.map(indent)

    def map(self, indent: int) -> dict:
        out: dict[str, Any] = {}
        while self.i < len(self.lines) and self.lines[self.i][0] == indent and not self._is_item(self.lines[self.i][1]):
            _, text, no = self.lines[self.i]
            kv = _split_key(text)
            if kv is None:
                raise self.fail(no, f"expected 'key: value', got {text!r}")
            self.i += 1
            out[kv[0]] = self.value(kv[1], indent, no, kv[0], in_map=True)
        return out

    def seq(self, indent: int) -> list:
        out: list[Any] = []
        while self.i < len(self.lines) and self.lines[self.i][0] == indent and self._is_item(self.lines[self.i][1]):
            _, text, no = self.lines[self.i]
            rest = text[1:].lstrip()
            if rest and _split_key(rest) is not None and rest[0] not in "[{!":
                # "- key: value": a map whose first entry sits on the item line, at the column of "key"
                self.lines[self.i] = (indent + len(text) - len(rest), rest, no)
                out.append(self.map(self.lines[self.i][0]))
            else:
                self.i += 1
                out.append(self.value(rest, indent, no, f"item {len(out)}", in_map=False))
        return out

    def value(self, rest: str, indent: int, no: int, name: str, in_map: bool) -> Any:
        tag = None
        if rest.startswith("!"):
            tag, _, rest = rest.partition(" ")
            rest = rest.strip()
        where = f"{self.path}: line {no}: {name}"
        if tag is not None and ("binary" in tag or "base64" in tag):
            _tagged(None, tag, where)  # raises: base64 data
        if rest[:1] in ("&", "*", "|", ">"):
            raise self.fail(no, f"{name}: YAML anchors, aliases and block scalars are not OpenCV FileStorage")
        if rest == "":
            if self.i < len(self.lines) and self.lines[self.i][0] > indent:
                v = self.block(self.lines[self.i][0])
            elif (in_map and self.i < len(self.lines) and self.lines[self.i][0] == indent
                  and self._is_item(self.lines[self.i][1])):
                v = self.seq(indent)  # "key:\n- a\n- b" (a sequence may sit at its key's indentation)
            else:
                v = None
        elif rest[0] in "[{":
            buf = rest
            while not _balanced(buf) and self.i < len(self.lines):
                buf += " " + self.lines[self.i][1]
                self.i += 1
            if not _balanced(buf):
                raise self.fail(no, f"{name}: unterminated '{rest[0]}'")
            v = _FlowParser(buf, where).parse()
        else:
            v = _scalar(rest)
        return _tagged(v, tag, where)


def _balanced(text: str) -> bool:
    depth, quote = 0, None
    for i, ch in enumerate(text):
        if quote:
            if ch == quote and not (quote == '"' and text[i - 1] == "\\"):
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
    return depth <= 0 and quote is None


def _parse_fs_yaml(text: str, path: str) -> dict[str, Any]:
    """OpenCV FileStorage YAML -> nested dicts/lists/scalars, matrices as :class:`_Matrix`."""
    data = _YamlParser(text, path).parse()
    if not isinstance(data, Mapping):
        raise CalibrationError(f"{path}: expected a map of named nodes at the top level")
    return dict(data)


def _xml_node(el) -> Any:
    children = list(el)
    tid = el.get("type_id", "")
    if "opencv-matrix" in tid or "opencv-nd-matrix" in tid:
        m = OpenCVMatrix({c.tag: _xml_node(c) for c in children})
        if "data" in m and not isinstance(m["data"], list):
            m["data"] = [m["data"]]
        return m
    if children:
        if all(c.tag == "_" for c in children):
            return [_xml_node(c) for c in children]
        return {c.tag: _xml_node(c) for c in children}
    text = (el.text or "").strip()
    if not text:
        return None
    if text[0] in "\"'":
        return _scalar(text)
    parts = text.split()
    return _scalar(parts[0]) if len(parts) == 1 else [_scalar(p) for p in parts]


def _parse_fs_xml(text: str, path: str) -> dict[str, Any]:
    """OpenCV FileStorage XML (``<opencv_storage>``; matrices ``type_id="opencv-matrix"``; whitespace-separated
    sequences; ``<_>`` sequence elements)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise CalibrationError(f"{path}: invalid XML at line {err.position[0]}: {str(err).split(':')[0]}") from None
    if root.tag != "opencv_storage":
        raise CalibrationError(f"{path}: expected an OpenCV FileStorage XML file (root <opencv_storage>), got "
                               f"<{root.tag}>")
    data = _xml_node(root)
    return data if isinstance(data, dict) else {}


def _flatten(obj: Any, name: str, path: str) -> list[float]:
    if isinstance(obj, (list, tuple)):
        out: list[float] = []
        for x in obj:
            out.extend(_flatten(x, name, path))
        return out
    if isinstance(obj, bool) or not isinstance(obj, (int, float)):
        raise CalibrationError(f"{path}: {name}: expected numbers, got {obj!r}")
    return [float(obj)]


def matrix_values(obj: Any, name: str, path: str) -> list[float]:
    """Values (row-major, channels interleaved) of an OpenCV matrix node or a plain (nested) list.

    A matrix map has ``rows``, ``cols`` (or ``sizes`` for an n-d matrix), ``dt`` (``u c w s i f d h``, with an
    optional channel count: ``"2f"``) and ``data`` with ``rows * cols * channels`` numbers.

    Examples:
        >>> matrix_values({'rows': 2, 'cols': 2, 'dt': 'd', 'data': [1, 0, 0, 2]}, 'K', 'calib.yml')
        [1.0, 0.0, 0.0, 2.0]
        >>> matrix_values([[1, 2], [3, 4]], 'K', 'calib.yml')  # a plain nested list
        [1.0, 2.0, 3.0, 4.0]
    """
    if isinstance(obj, Mapping):
        keys = {norm_name(k): k for k in obj}
        if "data" not in keys:
            raise CalibrationError(f"{path}: {name}: expected an opencv-matrix with rows, cols and data")
        raw = obj[keys["data"]]
        if isinstance(raw, str) and raw.startswith("$base64$"):
            raise CalibrationError(f"{path}: {name}: base64-encoded data is not supported; write the file without "
                                   f"cv::FileStorage::BASE64")
        data = _flatten(raw if raw is not None else [], name, path)
        dt = str(obj.get(keys.get("dt", "dt"), "d")).strip().strip("\"'")
        digits = dt.rstrip(_DT_TYPES)
        base = dt[len(digits):]
        if len(base) != 1 or (digits and not digits.isdigit()):
            raise CalibrationError(f"{path}: {name}: dt {dt!r} is not an OpenCV matrix type (one of u c w s i f d "
                                   f"h, optionally preceded by a channel count such as \"2f\")")
        channels = int(digits) if digits else 1
        if "sizes" in keys:
            sizes = _flatten(obj[keys["sizes"]], f"{name}.sizes", path)
            count = math.prod(int(s) for s in sizes)
        else:
            rows = obj.get(keys.get("rows", "rows"), 1)
            cols = obj.get(keys.get("cols", "cols"), len(data) // max(channels, 1) if "rows" not in keys else None)
            for what, v in (("rows", rows), ("cols", cols)):
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise CalibrationError(f"{path}: {name}.{what}: expected a non-negative integer, got {v!r}")
            count = rows * cols
        if count * channels != len(data):
            raise CalibrationError(f"{path}: {name}: rows*cols*channels = {count * channels} (dt {dt!r}) but data "
                                   f"has {len(data)} values")
        if base in "ucwsi" and any(v != int(v) for v in data if math.isfinite(v)):
            raise CalibrationError(f"{path}: {name}: dt {dt!r} is an integer type but data holds non-integers")
        vals = data
    else:
        vals = _flatten(obj, name, path)
    if not all(math.isfinite(v) for v in vals):
        raise CalibrationError(f"{path}: {name}: values must be finite, got {vals}")
    return vals


def lookup(data: Mapping[str, Any], names: Sequence[str], path: str) -> tuple[str | None, Any]:
    """The node of ``data`` whose name matches one of ``names`` (case-insensitively, ignoring ``_ -`` and
    blanks); several matching nodes must agree.

    Examples:
        >>> lookup({'Camera_Matrix': 1, 'other': 2}, ['camera_matrix', 'K'], 'calib.yml')  # (name found, node)
        ('Camera_Matrix', 1)
    """
    wanted = {norm_name(n) for n in names}
    hits = [(k, v) for k, v in data.items() if norm_name(k) in wanted]
    if not hits:
        return None, None
    if len(hits) > 1 and any(json.dumps(v, sort_keys=True, default=str) !=
                             json.dumps(hits[0][1], sort_keys=True, default=str) for _, v in hits[1:]):
        raise CalibrationError(f"{path}: nodes {', '.join(k for k, _ in hits)} name the same quantity but differ; "
                               f"keep one")
    return hits[0]


def read_opencv_storage(path) -> dict[str, Any]:
    """Parse an OpenCV FileStorage file (YAML, XML or JSON, picked by content) into nested dicts and lists.

    Matrices (``!!opencv-matrix``, ``type_id="opencv-matrix"``) come back as maps with ``rows``, ``cols``,
    ``dt`` and ``data``.

    Raises:
        CalibrationError: unreadable file or syntax error (one line naming the file and the line).

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / 'calib.yml'
        >>> _ = path.write_text('%YAML:1.0\\n---\\nimage_width: 640\\nflags: [1, 2]\\n')
        >>> read_opencv_storage(path)
        {'image_width': 640, 'flags': [1, 2]}
    """
    p = str(path)
    try:
        with open(p, "rb") as fh:
            blob = fh.read()
    except OSError as err:
        raise CalibrationError(f"{p}: cannot read OpenCV calibration file: {err.strerror or err}") from None
    try:
        text = blob.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise CalibrationError(f"{p}: not a text file (OpenCV FileStorage YAML, XML or JSON)") from None
    stripped = text.lstrip()
    if stripped.startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise CalibrationError(f"{p}: invalid JSON at line {err.lineno}: {err.msg}") from None
        if isinstance(data, Mapping) and "opencv_storage" in data and isinstance(data["opencv_storage"], Mapping):
            data = data["opencv_storage"]
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{p}: expected a JSON object at the top level")

        def tag(v):
            if isinstance(v, Mapping):
                d = {k: tag(x) for k, x in v.items()}
                return OpenCVMatrix(d) if "matrix" in str(v.get("type_id", "")) else d
            if isinstance(v, list):
                return [tag(x) for x in v]
            return v

        return tag(data)
    if stripped.startswith("<"):
        return _parse_fs_xml(text, p)
    first = next((ln.strip() for ln in stripped.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    if stripped.startswith("%YAML") or first.startswith("---") or _split_key(first) is not None:
        return _parse_fs_yaml(text, p)
    raise CalibrationError(f"{p}: not an OpenCV FileStorage YAML (%YAML:1.0), XML or JSON file")
