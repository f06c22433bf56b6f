"""Camera import from COLMAP sparse models (``cameras.txt``/``images.txt`` or ``cameras.bin``/``images.bin``).

Layout (COLMAP ``doc/format.rst`` and ``scripts/python/read_write_model.py``):

* ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` one line per camera, ``#`` comments.
* ``images.txt``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and the 2-D points
  line (possibly empty).
* ``cameras.bin`` (little endian): ``uint64`` count, then per camera ``int32 camera_id, int32 model_id,
  uint64 width, uint64 height`` and ``num_params`` float64 (fixed per model).
* ``images.bin``: ``uint64`` count, then per image ``int32 image_id``, 4 float64 ``qw qx qy qz``, 3 float64
  ``tx ty tz``, ``int32 camera_id``, the NUL-terminated UTF-8 name, ``uint64 num_points2D`` and that many
  ``(float64 x, float64 y, int64 point3D_id)``.

When a folder holds both forms COLMAP reads the binary one; so does this module.  COLMAP 3.12+ adds
``rigs.*`` and ``frames.*`` but still writes every image's ``cam_from_world`` pose in ``images.*`` in the
layout above (``src/colmap/scene/reconstruction_io_binary.cc``); the rig files are not needed here.

Conventions converted into capture format v1 (schema: ``roughtorch/data/capture.schema.json``):

* **Pose.** COLMAP stores world-to-camera ``x_cam = R(q) x_world + t`` with the Hamilton unit quaternion
  ``q = (qw, qx, qy, qz)`` and OpenCV camera axes (x right, y down, z forward) -- the spec's ``R``, ``t``
  when the stage frame is COLMAP's world frame; :func:`roughtorch.calib.poses.pose_in_stage` applies a
  ``stage_from_world`` similarity otherwise.
* **Pixels.** COLMAP puts the *corner* of the image at (0, 0), so the centre of the top-left pixel is at
  (0.5, 0.5); the spec (OpenCV) puts that centre at (0, 0).  The principal point therefore moves by -0.5 px
  in both axes (``cx_spec = cx_colmap - 0.5``); focal lengths and distortion coefficients are unchanged.
* **Models.** SIMPLE_PINHOLE ``f cx cy``; PINHOLE ``fx fy cx cy``; SIMPLE_RADIAL ``f cx cy k``; RADIAL
  ``f cx cy k1 k2``; OPENCV ``fx fy cx cy k1 k2 p1 p2``; FULL_OPENCV ``fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6``.
  Their distortion is OpenCV's (radial polynomial, rational for FULL_OPENCV, tangential p1 p2), written as
  the spec's OpenCV coefficient list ``k1 k2 p1 p2[ k3 k4 k5 k6]``.  Fisheye and FOV models are refused by
  name.

References:
    * J. L. Schönberger, J.-M. Frahm. "Structure-from-Motion Revisited". CVPR 2016 (COLMAP).
"""
from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..errors import CalibrationError

__all__ = ["COLMAP_MODELS", "SUPPORTED_MODELS", "ColmapCamera", "ColmapImage", "colmap_camera", "read_colmap_model",
           "rotation_from_quaternion"]

#: COLMAP camera model ids -> (name, number of parameters), as in ``read_write_model.py`` (and
#: RAD_TAN_THIN_PRISM_FISHEYE, id 11, 16 parameters, of COLMAP 3.9+).
COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
_PARAMS = {name: n for name, n in COLMAP_MODELS.values()}
#: models whose projection is the capture format's pinhole + OpenCV distortion
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass(frozen=True)
class ColmapCamera:
    """One ``cameras.*`` entry: id, COLMAP model name, image size in pixels and the model's parameters
    (COLMAP's pixel convention: the top-left pixel's centre at (0.5, 0.5)).

    Examples:
        >>> cam = ColmapCamera(1, "PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
        >>> cam.model, cam.width, len(cam.params) == _PARAMS[cam.model]
        ('PINHOLE', 640, True)
    """

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class ColmapImage:
    """One ``images.*`` entry: id, world-to-camera pose (unit quaternion ``qw qx qy qz`` and translation,
    ``x_cam = R(q) x_world + t``), the id of its camera and the image name.

    Examples:
        >>> im = ColmapImage(7, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 2.0), 1, "cam07.exr")
        >>> rotation_from_quaternion(im.qvec).diagonal().tolist(), im.tvec[2], im.name
        ([1.0, 1.0, 1.0], 2.0, 'cam07.exr')
    """

    image_id: int
    qvec: tuple[float, float, float, float]  # qw, qx, qy, qz (world -> camera)
    tvec: tuple[float, float, float]
    camera_id: int
    name: str


def rotation_from_quaternion(q) -> torch.Tensor:
    """Rotation ``(3, 3)`` float64 of a Hamilton quaternion ``(qw, qx, qy, qz)`` (normalised here).

    Examples:
        >>> [[round(v, 9) + 0.0 for v in row] for row in rotation_from_quaternion([1.0, 0.0, 0.0, 0.0]).tolist()]
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)


# ---------------------------------------------------------------------------------------------- text form
def _text_lines(path: Path):
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not a UTF-8 text file") from None
    return text.splitlines()


def _numbers(fields, conv, path: Path, no: int, what: str):
    try:
        vals = [conv(f) for f in fields]
    except ValueError:
        raise CalibrationError(f"{path}: line {no}: {what}: expected numbers, got {' '.join(fields)!r}") from None
    if conv is float and not all(math.isfinite(v) for v in vals):
        raise CalibrationError(f"{path}: line {no}: {what}: values must be finite")
    return vals


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams: dict[int, ColmapCamera] = {}
    for no, raw in enumerate(_text_lines(path), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        f = line.split()
        if len(f) < 4:
            raise CalibrationError(f"{path}: line {no}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line!r}")
        cid, w, h = _numbers([f[0], f[2], f[3]], int, path, no, "CAMERA_ID, WIDTH, HEIGHT")
        model = f[1].upper()
        params = tuple(_numbers(f[4:], float, path, no, "PARAMS"))
        if model in _PARAMS and len(params) != _PARAMS[model]:
            raise CalibrationError(f"{path}: line {no}: a {model} camera has {_PARAMS[model]} parameters, got "
                                   f"{len(params)}")
        cams[cid] = ColmapCamera(cid, model, w, h, params)
    return cams


def _read_images_txt(path: Path) -> list[ColmapImage]:
    images: list[ColmapImage] = []
    lines = _text_lines(path)
    i = 0
    while i < len(lines):
        no, line = i + 1, lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        f = line.split()
        if len(f) < 10:
            raise CalibrationError(f"{path}: line {no}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got "
                                   f"{line[:80]!r}")
        iid, cid = _numbers([f[0], f[8]], int, path, no, "IMAGE_ID, CAMERA_ID")
        q = _numbers(f[1:5], float, path, no, "QW QX QY QZ")
        t = _numbers(f[5:8], float, path, no, "TX TY TZ")
        images.append(ColmapImage(iid, tuple(q), tuple(t), cid, " ".join(f[9:])))  # type: ignore[arg-type]
        i += 1  # the POINTS2D line that follows every image line (it may be empty)
    return images


# -------------------------------------------------------------------------------------------- binary form
class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.fh = open(path, "rb")
        except OSError as err:
            raise CalibrationError(f"{path}: cannot read: {err.strerror or err}") from None
        self.size = os.fstat(self.fh.fileno()).st_size

    def read(self, fmt: str):
        n = struct.calcsize("<" + fmt)
        data = self.fh.read(n)
        if len(data) != n:
            raise CalibrationError(f"{self.path}: truncated at byte {self.fh.tell()} (not a COLMAP binary model?)")
        return struct.unpack("<" + fmt, data)

    def skip(self, n: int) -> None:
        if self.fh.tell() + n > self.size:
            raise CalibrationError(f"{self.path}: truncated at byte {self.fh.tell()} (not a COLMAP binary model?)")
        self.fh.seek(n, 1)

    def cstring(self) -> str:
        buf = bytearray()
        while True:
            chunk = self.fh.read(1)
            if not chunk:
                raise CalibrationError(f"{self.path}: truncated inside an image name")
            if chunk == b"\x00":
                break
            buf += chunk
            if len(buf) > 65536:
                raise CalibrationError(f"{self.path}: image name longer than 64 KiB (not a COLMAP binary model?)")
        try:
            return buf.decode("utf-8")
        except UnicodeDecodeError:
            raise CalibrationError(f"{self.path}: an image name is not UTF-8") from None

    def close(self) -> None:
        self.fh.close()


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    try:
        (count,) = r.read("Q")
        if count * 24 > r.size:
            raise CalibrationError(f"{path}: claims {count} cameras in {r.size} bytes (not a COLMAP binary model?)")
        cams: dict[int, ColmapCamera] = {}
        for _ in range(count):
            cid, mid, w, h = r.read("iiQQ")
            if mid not in COLMAP_MODELS:
                raise CalibrationError(f"{path}: camera {cid} has unknown COLMAP model id {mid} (known: 0 to "
                                       f"{max(COLMAP_MODELS)}); convert the model to text with a newer "
                                       f"'colmap model_converter --output_type TXT'")
            name, n = COLMAP_MODELS[mid]
            params = r.read("d" * n)
            if not all(math.isfinite(v) for v in params):
                raise CalibrationError(f"{path}: camera {cid}: parameters must be finite")
            cams[cid] = ColmapCamera(cid, name, int(w), int(h), tuple(params))
        return cams
    finally:
        r.close()


def _read_images_bin(path: Path) -> list[ColmapImage]:
    r = _Reader(path)
    try:
        (count,) = r.read("Q")
        if count * 73 > r.size:
            raise CalibrationError(f"{path}: claims {count} images in {r.size} bytes (not a COLMAP binary model?)")
        images: list[ColmapImage] = []
        for _ in range(count):
            props = r.read("idddddddi")
            name = r.cstring()
            (npts,) = r.read("Q")
            r.skip(24 * npts)  # (x, y, point3D_id) per 2-D point
            q, t = props[1:5], props[5:8]
            if not all(math.isfinite(v) for v in q + t):
                raise CalibrationError(f"{path}: image {name!r}: pose values must be finite")
            images.append(ColmapImage(props[0], q, t, props[8], name))  # type: ignore[arg-type]
        return images
    finally:
        r.close()


def read_colmap_model(sparse_dir) -> tuple[dict[int, ColmapCamera], list[ColmapImage], str]:
    """Cameras and images of a COLMAP sparse model folder (binary preferred, as COLMAP does).

    Returns:
        ``(cameras by id, images, "bin" or "txt")``.

    Raises:
        CalibrationError: no model in the folder, truncated or malformed files (one line naming the file).

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "cameras.txt").write_text("# ID MODEL WIDTH HEIGHT PARAMS\\n1 PINHOLE 640 480 500 500 320 240\\n")
        >>> _ = (d / "images.txt").write_text("1 1 0 0 0 0 0 2 1 cam01.exr\\n\\n")
        >>> cams, images, fmt = read_colmap_model(d)
        >>> cams[1].model, [im.name for im in images], fmt
        ('PINHOLE', ['cam01.exr'], 'txt')
    """
    d = Path(sparse_dir)
    if not d.is_dir():
        raise CalibrationError(f"{d}: not a folder (expected a COLMAP sparse model folder, e.g. sparse/0)")
    for ext, rc, ri in (("bin", _read_cameras_bin, _read_images_bin), ("txt", _read_cameras_txt, _read_images_txt)):
        cp, ip = d / f"cameras.{ext}", d / f"images.{ext}"
        if cp.is_file() or ip.is_file():
            for f in (cp, ip):
                if not f.is_file():
                    raise CalibrationError(f"{f}: missing (a COLMAP model has cameras.{ext} and images.{ext})")
            return rc(cp), ri(ip), ext
    subs = sorted(p.name for p in d.iterdir() if p.is_dir() and ((p / "cameras.bin").is_file()
                                                                 or (p / "cameras.txt").is_file()))
    hint = f"; models are in the subfolders {', '.join(subs)}: pass {d / subs[0]}" if subs else ""
    raise CalibrationError(f"{d}: no cameras.bin/images.bin or cameras.txt/images.txt{hint}")


def _find_image(images: list[ColmapImage], name: str, where: str) -> ColmapImage:
    """Exact name, else a unique match of the file name, else a unique match of the name without extension."""
    exact = [im for im in images if im.name == name]
    if len(exact) == 1:
        return exact[0]
    if len(exact) > 1:
        raise CalibrationError(f"{where}: image name {name!r} appears {len(exact)} times")
    for key in (lambda s: Path(s.replace("\\", "/")).name, lambda s: Path(s.replace("\\", "/")).stem):
        hits = [im for im in images if key(im.name) == key(name)]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise CalibrationError(f"{where}: image {name!r} is ambiguous: {', '.join(im.name for im in hits[:5])}; "
                                   f"give the full name")
    some = ", ".join(im.name for im in images[:5]) + (", ..." if len(images) > 5 else "")
    raise CalibrationError(f"{where}: no image named {name!r} among its {len(images)} images ({some or 'none'})")


def colmap_camera(sparse_dir, image: str) -> dict[str, Any]:
    """The capture-format pinhole camera of one image of a COLMAP model.

    Args:
        sparse_dir: the model folder (``cameras.*``, ``images.*``).
        image: the image's name in the model (exact; else a unique file name or stem match).

    Returns:
        ``{"K", "distortion" (list or None), "width", "height", "R", "t", "pose", "model", "camera_id",
        "image_id", "name", "format"}`` with ``K`` in the spec's pixel convention (principal point - 0.5) and
        ``x_cam = R x_world + t`` in COLMAP's world frame.

    Raises:
        CalibrationError: image not found, a model other than :data:`SUPPORTED_MODELS`, bad files.

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "cameras.txt").write_text("1 SIMPLE_RADIAL 640 480 500 320 240 0.01\\n")
        >>> _ = (d / "images.txt").write_text("1 1 0 0 0 0 0 2 1 cam01.exr\\n\\n")
        >>> cam = colmap_camera(d, "cam01")  # a unique stem matches
        >>> cam["K"][0], cam["distortion"], cam["t"]  # principal point moved by -0.5 px
        ([500.0, 0.0, 319.5], [0.01, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0])
    """
    cams, images, fmt = read_colmap_model(sparse_dir)
    where = f"{Path(sparse_dir) / ('images.' + fmt)}"
    im = _find_image(images, image, where)
    if im.camera_id not in cams:
        raise CalibrationError(f"{where}: image {im.name!r} refers to camera {im.camera_id}, which "
                               f"cameras.{fmt} does not have")
    cam = cams[im.camera_id]
    src = f"{Path(sparse_dir) / ('cameras.' + fmt)}: camera {cam.camera_id}"
    if cam.model not in SUPPORTED_MODELS:
        raise CalibrationError(f"{src}: COLMAP model {cam.model} is not supported (supported: "
                               f"{', '.join(SUPPORTED_MODELS)}; the capture format's pinhole camera takes "
                               f"OpenCV's standard distortion only)")
    if cam.width <= 0 or cam.height <= 0:
        raise CalibrationError(f"{src}: width and height must be positive, got {cam.width}x{cam.height}")
    p = cam.params
    if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        extra = list(p[3:])
    else:
        fx, fy, cx, cy = p[:4]
        extra = list(p[4:])
    if not (fx > 0 and fy > 0):
        raise CalibrationError(f"{src}: focal lengths must be positive, got {fx}, {fy}")
    if cam.model == "SIMPLE_RADIAL":
        dist = [extra[0], 0.0, 0.0, 0.0]
    elif cam.model == "RADIAL":
        dist = [extra[0], extra[1], 0.0, 0.0]
    elif cam.model == "OPENCV":
        dist = extra  # k1 k2 p1 p2
    elif cam.model == "FULL_OPENCV":
        dist = extra  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's 8-coefficient order
    else:
        dist = None
    qn = math.sqrt(sum(v * v for v in im.qvec))
    if not abs(qn - 1.0) < 1e-3:
        raise CalibrationError(f"{where}: image {im.name!r}: the quaternion (QW, QX, QY, QZ) = {list(im.qvec)} is "
                               f"not a unit quaternion (norm {qn:.6g}); are the columns in COLMAP's order?")
    K = [[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]]
    return {"K": K, "distortion": dist, "width": cam.width, "height": cam.height,
            "R": rotation_from_quaternion(im.qvec).tolist(), "t": list(im.tvec),
            "pose": f"COLMAP image {im.image_id} {im.name!r}", "model": cam.model, "camera_id": cam.camera_id,
            "image_id": im.image_id, "name": im.name, "format": fmt}
