"""Fit a capture with an exported pipeline graph and onnxruntime -- no torch needed.

    python onnx/run_capture.py CAPTURE --graph DIR --out MAPS [--threads N] [--device cpu|cuda]

``DIR`` is what ``roughtorch export CAPTURE --out DIR`` wrote (``pipeline.onnx``, ``camera.onnx``,
``pipeline.json``).  Writes the same files as ``roughtorch fit`` (one float32 EXR per map, ``mask.exr``,
``report.json``, ``previews/*.png``), atomically.

Needs numpy, OpenEXR, onnxruntime, rawpy (RAW captures), tifffile, pillow, jsonschema and tqdm, and
roughtorch's I/O layer, which imports without torch (``pip install --no-deps -e .``): the manifest
(:mod:`roughtorch.io.manifest`: JSON and schema checks; the capture's configuration must equal the one the
graph was exported for), the decoders (:mod:`roughtorch.io.images`, :mod:`roughtorch.io.rawfile`), the
mask, the report (:mod:`roughtorch.report`) and the writers (:mod:`roughtorch.io.outputs`).

Memory: the decoded planes go to a disk-backed array (``numpy.memmap`` in a temporary folder), so RAM holds
one decoded image, one tile of every plane and the output maps.  Every tile of ``tile x tile`` pixels (plus
the graph's halo) goes through the graph; tiles without an object pixel get the maps of ``roughtorch fit``
(0, reason ``outside the object mask``).  Exit status: 0 success, 2 bad input (one line on stderr), 1
internal error.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    import roughtorch  # noqa: F401
except ImportError:  # run from a checkout without installing: use the repository's package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from roughtorch.errors import CaptureError, ImageReadError, RoughtorchError  # noqa: E402
from roughtorch.io.capture import parse_reference, resolve_file  # noqa: E402
from roughtorch.io.manifest import check_schema, read_manifest  # noqa: E402

PROG = "run_capture"
#: Order of the report's invalid-input warnings (that of roughtorch.io.responses's counts).
_COUNT_ORDER = ("non-finite (NaN/Inf) input", "negative input", "outside the EXR data window",
                "saturated in every exposure")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("capture", metavar="CAPTURE", help="folder holding capture.json (or the file)")
    p.add_argument("--graph", required=True, metavar="DIR", help="folder written by roughtorch export")
    p.add_argument("--out", required=True, metavar="MAPS", help="output folder (new or empty unless --overwrite)")
    p.add_argument("--threads", type=int, default=0, metavar="N",
                   help="CPU: tiles run N at a time, one onnxruntime intra-op thread each (0, the default: all cores "
                        "this process may use)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="onnxruntime provider (default cpu)")
    p.add_argument("--tile", type=int, default=None, metavar="PIXELS",
                   help="tile edge in pixels (even; default: the export's)")
    p.add_argument("--overwrite", action="store_true", help="replace an output folder that already holds files")
    p.add_argument("--no-previews", action="store_true", help="do not write previews/*.png")
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary line")
    return p


# ------------------------------------------------------------------------------------------- pipeline.json
def load_spec(graph: Path) -> dict:
    f = graph / "pipeline.json"
    if not f.is_file():
        raise RoughtorchError(f"{f}: not found: expected the folder written by roughtorch export (--graph)")
    try:
        spec = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise RoughtorchError(f"{f}: cannot read pipeline.json ({e})") from None
    if not isinstance(spec, dict) or spec.get("format") != "roughtorch.pipeline/1":
        raise RoughtorchError(f"{f}: format: expected \"roughtorch.pipeline/1\"")
    for name in (spec["graph"], spec["camera_graph"]["file"]):
        if not (graph / name).is_file():
            raise RoughtorchError(f"{graph / name}: not found (pipeline.json names it)")
    return spec


def check_configuration(data: dict, file: Path, spec: dict) -> None:
    """The capture must have the configuration the graph was exported for (everything but file names)."""
    cfg, cap = spec["config"], spec["capture"]
    why = "; export the graph for this capture's configuration (roughtorch export)"
    if data["setup"] != cap["setup"]:
        raise CaptureError(f"expected {cap['setup']!r} like the exported graph, got {data['setup']!r}{why}",
                           file=str(file), field="setup")
    if data["camera"] != cap["camera"]:
        raise CaptureError(f"camera block differs from the exported graph's{why}", file=str(file), field="camera")
    if data.get("coverage_deg") != cap["coverage_deg"]:
        raise CaptureError(f"expected {cap['coverage_deg']!r} like the exported graph{why}", file=str(file),
                           field="coverage_deg")
    if ("mask" in data) != cfg["has_mask"]:
        raise CaptureError(f"the exported graph {'needs' if cfg['has_mask'] else 'has no'} an object mask{why}",
                           file=str(file), field="mask")
    if (cap["lights"] is None) != ("lights" not in data):
        raise CaptureError(f"the exported graph {'has no' if cap['lights'] is None else 'needs a'} lights CSV{why}",
                           file=str(file), field="lights")
    if cap["lights"] is not None:
        import hashlib

        lf = resolve_file(file.parent, data["lights"], file, "lights")
        if hashlib.sha256(lf.read_bytes()).hexdigest() != cap["lights"]["sha256"]:
            raise CaptureError(f"{lf.name} differs from the LED layout the graph was exported with{why}", file=str(file),
                               field="lights")
    dark = data.get("dark")
    if (dark is None) != (cap["dark"] is None) or (isinstance(dark, dict) != isinstance(cap["dark"], dict)) or \
            (isinstance(dark, dict) and sorted(dark) != sorted(cap["dark"])):
        raise CaptureError(f"dark frames differ from the exported graph's ({cap['dark']!r}){why}", file=str(file),
                           field="dark")
    imgs = data["images"]
    if len(imgs) != len(cfg["images"]):
        raise CaptureError(f"{len(imgs)} images, expected {len(cfg['images'])} like the exported graph{why}",
                           file=str(file), field="images")
    for i, (d, e) in enumerate(zip(imgs, cfg["images"])):
        got = {"pattern": d.get("pattern"), "gain": d.get("gain"), "polarization": d["polarization"],
               "exposure": float(d.get("exposure", 1.0))}
        want = {"pattern": e["pattern"], "gain": e["gain"], "polarization": e["polarization"],
                "exposure": float(e["exposure"])}
        for k in got:
            a, b = got[k], want[k]
            same = (float(a) == float(b)) if k == "polarization" and not isinstance(a, str) and not isinstance(b, str) \
                else a == b
            if not same:
                raise CaptureError(f"{k} {a!r} differs from the exported graph's {b!r}{why}", file=str(file),
                                   field=f"images[{i}].{k}")
        if "light" in d:
            raise CaptureError("one-light-at-a-time captures are not run through an exported graph", file=str(file),
                               field=f"images[{i}].light")


# ------------------------------------------------------------------------------------------------ decoding
class Planes:
    """Decoded planes of the images (manifest order) in disk-backed arrays, with the per-plane flags."""

    def __init__(self, tmp: Path, name: str, n: int, c: int, h: int, w: int) -> None:
        self.data = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=np.float32, shape=(n, c, h, w))
        self.nodata = np.lib.format.open_memmap(tmp / f"{name}_nodata.npy", mode="w+", dtype=np.uint8, shape=(n, h, w))
        self.saturated = np.lib.format.open_memmap(tmp / f"{name}_sat.npy", mode="w+", dtype=np.uint8,
                                                   shape=(n, h, w))


def decode_into(planes: Planes, k: int, path: Path, fld: str, cfg: dict, warnings: list[str], *,
                dark: bool = False) -> None:
    """Decode one image as the exported graph expects it (RAW: mosaic codes; else the decoded values)."""
    H, W = cfg["height"], cfg["width"]
    if cfg["kind"] == "raw":
        from roughtorch.io.rawfile import read_raw

        raw = read_raw(path, field=fld)
        levels = {"cfa": raw.cfa.tolist(), "black": raw.black_level.tolist(), "white": float(raw.white_level)}
        if levels != cfg["raw"]:
            raise ImageReadError(f"RAW layout/levels {levels} differ from the exported graph's {cfg['raw']} (levels are "
                                 "fixed at export): export the graph for this camera", file=str(path), field=fld)
        shape = raw.mosaic.shape
        data, nodata, sat, note = raw.mosaic[None], ~raw.valid, raw.saturation, raw.warnings
    else:
        from roughtorch.io.images import read_image

        im = read_image(path, field=fld)
        shape = (im.height, im.width)
        want = tuple(cfg["channels"])
        if im.channels != want and not (dark and im.channels == ("Y",)):
            raise CaptureError(f"image has channels {','.join(im.channels)}, expected {','.join(want)} like the "
                               "exported graph (every image of a capture needs the same channels)", file=str(path),
                               field=fld)
        data = im.data
        if dark and data.shape[0] != planes.data.shape[1]:
            data = np.broadcast_to(data, (planes.data.shape[1],) + data.shape[1:])
        nodata = ~im.valid
        sat = im.saturation if im.saturation is not None else np.zeros(shape, bool)
        note = im.warnings
    if shape != (H, W):
        raise CaptureError(f"image is {shape[1]}x{shape[0]} pixels, expected {W}x{H} (camera.width x camera.height)"
                           " like every image of the capture", file=str(path), field=fld)
    planes.data[k] = data
    planes.nodata[k] = nodata
    planes.saturated[k] = sat
    for w in note:
        if w not in warnings:
            warnings.append(w)


def _tile(arr: np.ndarray, r0: int, r1: int, c0: int, c1: int, a: int) -> np.ndarray:
    """``arr[..., r0-a:r1+a, c0-a:c1+a]`` with zeros outside the image."""
    H, W = arr.shape[-2:]
    out = np.zeros(arr.shape[:-2] + (r1 - r0 + 2 * a, c1 - c0 + 2 * a), dtype=np.float32)
    ra, rb, ca, cb = max(r0 - a, 0), min(r1 + a, H), max(c0 - a, 0), min(c1 + a, W)
    out[..., ra - (r0 - a):rb - (r0 - a), ca - (c0 - a):cb - (c0 - a)] = arr[..., ra:rb, ca:cb]
    return out


def _sessions(graph: Path, spec: dict, device: str, threads: int):
    """The pipeline and camera sessions and how many tiles run at once.

    On the CPU ``threads`` tiles (default: all cores) run at once on one session, each with one intra-op
    thread: a tile's few hundred elementwise nodes then stay in its core's cache, which on the project's
    2-core machines ran the estimator graph 1.8x faster than one tile at a time on two intra-op threads
    (``scripts/bench_estimator.py``).  On CUDA the tiles run one at a time.
    """
    import onnxruntime as ort

    from roughtorch.io.outputs import available_cores

    providers = ["CPUExecutionProvider"]
    if device == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise RoughtorchError("--device cuda: onnxruntime has no CUDAExecutionProvider here (install "
                                  "onnxruntime-gpu, or use --device cpu)")
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
    if threads < 0:
        raise RoughtorchError(f"--threads: expected a non-negative integer, got {threads}")
    workers = 1 if device == "cuda" else (threads or available_cores())
    opts = ort.SessionOptions()
    if device != "cuda":
        opts.intra_op_num_threads = 1  # --threads 1: one tile at a time on one core, as the help says
    main = ort.InferenceSession(str(graph / spec["graph"]), opts, providers=providers)
    cam = ort.InferenceSession(str(graph / spec["camera_graph"]["file"]), opts, providers=providers)
    return main, cam, workers


# -------------------------------------------------------------------------------------------------- run
def run_capture(capture: str | Path, graph: str | Path, out: str | Path, *, threads: int = 0, device: str = "cpu",
                tile: int | None = None, overwrite: bool = False, previews: bool = True, quiet: bool = True) -> dict:
    """Run ``capture`` through the exported graph in ``graph`` and write the maps into ``out``; returns the report."""
    from roughtorch.io.mask import read_mask
    from roughtorch.io.outputs import check_output_dir, write_outputs
    from roughtorch.report import ReasonTable, build_report

    t0 = time.perf_counter()
    graph = Path(graph)
    check_output_dir(out, overwrite)
    data, file = read_manifest(capture)
    src, dst = file.parent.resolve(), Path(out).resolve()
    if dst == src or dst in src.parents:
        raise CaptureError(f"the output folder would replace the capture folder {src}: choose another --out",
                           file=str(out), field="--out")
    spec = load_spec(graph)
    check_schema(data, file)
    check_configuration(data, file, spec)
    cfg = spec["config"]
    root = file.parent
    H, W = cfg["height"], cfg["width"]
    tile = int(spec["tile"] if tile is None else tile)
    if tile < 2 or tile % 2:
        raise RoughtorchError(f"--tile: expected an even number of pixels >= 2, got {tile}")
    files = [resolve_file(root, d["file"], file, f"images[{i}].file") for i, d in enumerate(data["images"])]
    cap_mask = resolve_file(root, data["mask"], file, "mask") if "mask" in data else None
    reference = parse_reference(data["reference"], W, H, file) if "reference" in data else None
    lights_file = resolve_file(root, data["lights"], file, "lights") if "lights" in data else None
    dark_paths: list[tuple[str, Path]] = []
    for d in cfg["darks"]:
        fld = d["field"]
        rel = data["dark"] if fld == "dark" else data["dark"][fld.split(".", 1)[1]]
        dark_paths.append((fld, resolve_file(root, rel, file, fld)))
    session, camera, workers = _sessions(graph, spec, device, threads)
    warnings: list[str] = []

    class _Shape:  # what read_mask needs
        mask, width, height = cap_mask, W, H

    mask = read_mask(_Shape) if cap_mask is not None else None
    from tqdm import tqdm

    bar_off = quiet or not sys.stderr.isatty()
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="run_capture-") as tmpd:
        tmp = Path(tmpd)
        planes = Planes(tmp, "planes", len(files), cfg["in_channels"], H, W)
        for k, f in enumerate(tqdm(files, desc="decoding", unit="img", disable=bar_off, leave=False)):
            decode_into(planes, k, f, f"images[{k}].file", cfg, warnings)
        darks = None
        if dark_paths:
            cd = max(d["channels"] for d in cfg["darks"])
            darks = Planes(tmp, "dark", len(dark_paths), cd, H, W)
            for j, (fld, p) in enumerate(dark_paths):
                decode_into(darks, j, p, fld, cfg, warnings, dark=True)
        t2 = time.perf_counter()
        maps, counts, peak = _run_tiles(session, camera, spec, planes, darks, mask, tile, bar_off, workers)
        t3 = time.perf_counter()
    if not np.isfinite(peak) or peak <= 0:
        raise CaptureError("every image is dark (no positive value" + (" inside the mask" if mask is not None else "")
                           + " after exposure normalisation and dark subtraction): nothing to fit", file=str(file),
                           field="images")
    if len(cfg["channels"]) == 1:  # luminance-only capture: the spec's albedo maps are R, G, B
        for k in ("diffuse_albedo", "specular_albedo"):
            if k in maps:
                maps[k] = np.repeat(maps[k], 3, axis=0)
    calibration = None
    if reference is not None:
        from roughtorch.calib.albedo import apply_albedo_scale, reference_scale

        scale, calibration = reference_scale(maps["diffuse_albedo"], maps["mask"][0] > 0.5, reference.region,
                                             reference.albedo, file=str(file))
        apply_albedo_scale(maps, scale)
    channels = {k: tuple(v) for k, v in spec["channels"].items()}
    obj = mask if mask is not None else np.ones((H, W), bool)
    report = build_report(
        inputs=_inputs(data, file, spec, files, cap_mask, lights_file, dark_paths), maps=maps,
        channels={k: v for k, v in channels.items() if not k.startswith(("brdf_", "surface_", "mapping_"))},
        object_mask=obj, method=cfg["method"], why=cfg["why"], reasons=ReasonTable.from_json(spec["reasons"]),
        warnings=list(spec["capture"]["warnings"]) + warnings,
        input_counts={k: counts[k] for k in _COUNT_ORDER if counts.get(k)},
        luminance_only=len(cfg["channels"]) == 1, has_diffuse=cfg["has_diffuse"],
        discrete_leds=spec["capture"]["lights"] is not None, timings={"validate_s": t1 - t0, "load_s": t2 - t1,
                                                                       "fit_s": t3 - t2},
        device=device, tile=tile, versions=_versions(), extra=_extra(data), threads=workers)
    report["albedo_calibration"] = calibration
    report["uncertainty"] = _uncertainty_report(spec, maps)
    if not report["uncertainty"]["written"]:
        report["warnings"].append(report["uncertainty"]["why"])
    report["engine"] = {"name": "onnxruntime", "graph": str(graph / spec["graph"]), "exported_with": spec["versions"]}
    if spec.get("mapping"):
        report["mapping"] = _mapping_report(maps, channels, spec, maps["mask"][0] > 0)
    t = time.perf_counter()
    right_up = None if spec["right_up"] is None else tuple(np.asarray(v, dtype=np.float64) for v in spec["right_up"])
    write_outputs(out, maps, channels, report, overwrite=overwrite, with_previews=previews, right_up=right_up)
    report["timings"]["write_s"] = round(time.perf_counter() - t, 4)
    return report


def _run_tiles(session, camera, spec, planes: Planes, darks: Planes | None, mask, tile: int, bar_off: bool,
               workers: int = 1):
    """Every tile through the graph, ``workers`` at a time (the first alone: it allocates the maps); returns the
    maps, the input counts and the peak value.  The tiles write disjoint regions and the counts and the peak
    do not depend on the order, so the result is the same for any ``workers``."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    cfg = spec["config"]
    H, W, a = cfg["height"], cfg["width"], int(spec["halo"])
    outside_bit = int(spec["reasons"]["outside_mask"])
    names = spec["outputs"]
    est = [k for k in names if k not in ("input_counts", "peak") and not k.startswith(("brdf_", "surface_", "mapping_"))]
    maps: dict[str, np.ndarray] = {}
    lock = threading.Lock()
    tiles = [(r, min(r + tile, H), c, min(c + tile, W)) for r in range(0, H, tile) for c in range(0, W, tile)]
    in_names = list(spec["inputs"])

    def one(t: tuple[int, int, int, int]) -> tuple[np.ndarray, float]:
        r0, r1, c0, c1 = t
        feed: dict[str, np.ndarray] = {}
        feed["planes"] = _tile(planes.data, r0, r1, c0, c1, a)[None]
        feed["nodata"] = _tile(planes.nodata, r0, r1, c0, c1, a)[None]
        if "saturated" in in_names:
            feed["saturated"] = _tile(planes.saturated, r0, r1, c0, c1, a)[None]
        if "support" in in_names:  # 1 inside the image, 0 in the halo beyond its border
            sup = np.zeros((1, 1, r1 - r0 + 2 * a, c1 - c0 + 2 * a), np.float32)
            sup[..., max(a - r0, 0):min(r1 - r0 + 2 * a, H - r0 + a), max(a - c0, 0):min(c1 - c0 + 2 * a, W - c0 + a)] = 1
            feed["support"] = sup
        if darks is not None:
            feed["dark"] = _tile(darks.data, r0, r1, c0, c1, a)[None]
            feed["dark_nodata"] = _tile(darks.nodata, r0, r1, c0, c1, a)[None]
        v, u = np.meshgrid(np.arange(r0, r1, dtype=np.float64), np.arange(c0, c1, dtype=np.float64), indexing="ij")
        uv = np.stack([u.ravel(), v.ravel()], -1)
        view = camera.run(None, {"uv": uv})[0].astype(np.float32)
        feed["view_vectors"] = np.ascontiguousarray(view.reshape(r1 - r0, c1 - c0, 3).transpose(2, 0, 1))[None]
        m = None
        if mask is not None:
            m = mask[r0:r1, c0:c1]
            feed["object_mask"] = m.astype(np.float32)[None, None]
        res = dict(zip(names, session.run(names, {k: feed[k] for k in in_names})))
        empty = m is not None and not m.any()
        for k in names:
            if k in ("input_counts", "peak"):
                continue
            x = res[k][0]
            if k not in maps:
                with lock:
                    if k not in maps:
                        maps[k] = np.zeros((x.shape[0], H, W), dtype=np.int32 if x.dtype.kind in "iu" else np.float32)
            if empty and k in est:  # roughtorch fit does not evaluate a tile without object pixels
                x = np.full_like(x, outside_bit) if k == "reason" else np.zeros_like(x)
            maps[k][:, r0:r1, c0:c1] = x
        return res["input_counts"][0].sum(axis=(1, 2), dtype=np.float64), float(res["peak"].max())

    with tqdm(total=len(tiles), desc="fitting", unit="tile", disable=bar_off, leave=False) as bar:
        results = [one(tiles[0])]
        bar.update(1)
        with ThreadPoolExecutor(max(1, workers)) as pool:
            for r in pool.map(one, tiles[1:]):
                results.append(r)
                bar.update(1)
    counts = np.sum([c for c, _ in results], axis=0)
    peak = max(p for _, p in results)
    if peak <= -1e38:
        peak = -np.inf
    return maps, {n: int(round(c)) for n, c in zip(spec["input_counts"], counts)}, peak


def _inputs(data, file, spec, files, cap_mask, lights_file, dark_paths) -> dict:
    cfg = spec["config"]
    rel = [d["file"] for d in data["images"]]
    conditions = [{"name": c["name"], "polarization": c["mode"],
                   "images": [rel[k] for g in c["groups"] for k in cfg["groups"][g]]} for c in cfg["conditions"]]
    dark = None
    if dark_paths:
        dark = str(dark_paths[0][1]) if dark_paths[0][0] == "dark" else {f.split(".", 1)[1]: str(p) for f, p in dark_paths}
    lights = spec["capture"]["lights"]
    return {
        "capture": str(file), "setup": data["setup"], "camera": data.get("camera"),
        "size": [cfg["width"], cfg["height"]], "channels": list(cfg["channels"]), "images": len(files),
        "conditions": conditions, "patterns": spec["capture"]["patterns"], "olat": False,
        "lights": None if lights is None else {"file": str(lights_file), "count": lights["count"]},
        "coverage_deg": spec["capture"]["coverage_deg"], "mask": None if cap_mask is None else str(cap_mask),
        "dark": dark, "polarizer_series": cfg["series"] if any(c["mode"] == "series" for c in cfg["conditions"]) else None,
    }


def _extra(data: dict) -> dict:
    from roughtorch.io.manifest import capture_schema

    return {k: v for k, v in data.items() if k not in capture_schema()["properties"]}


def _uncertainty_report(spec, maps) -> dict:
    """The report's ``uncertainty`` section (that of ``roughtorch fit``): pipeline.json's, with the median of
    every channel over the valid pixels when the graph wrote the map."""
    unc = dict(spec.get("uncertainty") or {"written": False, "why": "uncertainty.exr is not part of the exported graph"})
    unc.pop("noisy_roughness_fraction", None)
    if not unc["written"]:
        return unc
    valid = maps["mask"][0] > 0.5
    med = {n: (float(np.median(maps["uncertainty"][i][valid])) if valid.any() else None)
           for i, n in enumerate(unc["channels"])}
    # graphs exported before the errors shared the estimator's chain have no computed_with_maps
    return {"written": True, "computed_with_maps": unc.get("computed_with_maps", False), "noise": unc["noise"],
            "per_image_noise": unc["per_image_noise"],
            "channels": unc["channels"], "median_standard_errors": med, "units": unc["units"], "notes": unc["notes"]}


def _mapping_report(maps, channels, spec, obj) -> dict:
    """The report's ``mapping`` section (that of ``roughtorch.mapping.add_model_maps``; ``obj``: the fit's valid
    pixels, as there)."""
    mp = spec["mapping"]
    model = mp["model"]
    reason = maps["mapping_reason"][0]
    counts = {text: int(((reason & bit) > 0)[obj].sum()) for bit, text in mp["reasons"]}
    conf = (maps["mapping_mask"][0] > 0) & obj
    stats = {}
    for i, name in enumerate(channels[f"brdf_{model}"]):
        vals = maps[f"brdf_{model}"][i][conf]
        stats[name] = {"median": float(np.median(vals)) if vals.size else None,
                       "p05": float(np.percentile(vals, 5)) if vals.size else None,
                       "p95": float(np.percentile(vals, 95)) if vals.size else None}
    rep = {k: mp[k] for k in ("model", "table", "emitter", "sigma_floor", "table_source", "table_file", "lights_file",
                              "table_accuracy")}
    rep.update({"refinement": "off", "confident_pixels": int(conf.sum()), "object_pixels": int(obj.sum()),
                "flags": counts, "parameters": stats, "note": mp["note"],
                "noisy_roughness_fraction": (spec.get("uncertainty") or {}).get("noisy_roughness_fraction")})
    return rep


def _versions() -> dict:
    import onnxruntime

    from roughtorch import __version__

    return {"roughtorch": __version__, "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rep = run_capture(args.capture, args.graph, args.out, threads=args.threads, device=args.device,
                          tile=args.tile, overwrite=args.overwrite, previews=not args.no_previews, quiet=args.quiet)
    except RoughtorchError as err:
        print(f"{PROG}: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"{PROG}: method {rep['method']['name']}; {rep['valid_pixels']} of {rep['object_pixels']} object pixels "
              f"valid ({100 * rep['valid_fraction']:.1f}%); wrote {len(rep['outputs'])} maps to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
