"""Benchmark ``roughtorch fit`` on a large capture: peak RSS and wall time (not run by the tests).

Writes a synthetic capture (default 24 megapixels, 18 images: the 9 SH conditions as cross/parallel
pairs, one luminance channel ``Y``, float32 EXR) into ``--work``, then runs ``python -m roughtorch fit`` in a
child process and reports its wall time and peak resident memory (``getrusage(RUSAGE_CHILDREN)``), next
to the size of the decoded inputs, so one can check that peak memory stays bounded by the inputs (the
fit streams images into the per-condition responses and runs the estimator over tiles).

    python scripts/bench_fit.py                      # 24 MP, 18 images
    python scripts/bench_fit.py --megapixels 4 --channels 3 --device cuda

Image content: a sphere with Lambertian diffuse moments (M0 = rho, M1 = 2/3 rho n, M2 = rho/4 (I + nn^T))
plus an isotropic specular lobe around the mirror direction (sigma = 0.15), rendered row-block by
row-block through the exact forward model :func:`roughtorch.moments.responses_from_moments`.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from roughtorch.io import write_exr
from roughtorch.moments import responses_from_moments
from roughtorch.patterns import SH_9, PatternSet


def _block_moments(rows: np.ndarray, H: int, W: int):
    x = (np.arange(W)[None, :] - (W - 1) / 2) / (W / 2)
    y = -(rows[:, None] - (H - 1) / 2) / (H / 2)
    x, y = np.broadcast_arrays(x, y)
    z = np.sqrt(np.clip(1 - x * x - y * y, 0.05, None))
    n = torch.from_numpy(np.stack([x, y, z], -1))
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    r = 2 * (n @ v)[..., None] * n - v
    s2 = 0.15 ** 2
    eye = torch.eye(3, dtype=torch.float64)
    rr = r[..., :, None] * r[..., None, :]
    k2 = 1 - 2 * s2
    e2 = s2 * (eye - rr) + k2 * rr
    spec = (0.2 * torch.ones(n.shape[:-1], dtype=torch.float64), 0.2 * math.sqrt(k2) * r, 0.2 * e2)
    nn = n[..., :, None] * n[..., None, :]
    diff = (0.5 * torch.ones(n.shape[:-1], dtype=torch.float64), 0.5 * (2 / 3) * n, 0.5 * 0.25 * (eye + nn))
    return spec, diff


def write_bench_capture(root: Path, megapixels: float, channels: int) -> tuple[int, int]:
    W = int(round(math.sqrt(megapixels * 1e6 * 1.5)))
    H = int(round(megapixels * 1e6 / W))
    ps = PatternSet.from_specs(SH_9)
    (root / "img").mkdir(parents=True, exist_ok=True)
    names = ("R", "G", "B") if channels == 3 else ("Y",)
    entries = []
    par = np.empty((len(SH_9), H, W), np.float32)
    cross = np.empty((len(SH_9), H, W), np.float32)
    for r0 in range(0, H, 256):  # every pattern from one moment evaluation per row block
        rows = np.arange(r0, min(r0 + 256, H))
        spec, diff = _block_moments(rows, H, W)
        S = responses_from_moments(ps, *spec).permute(2, 0, 1).numpy()
        D = responses_from_moments(ps, *diff).permute(2, 0, 1).numpy()
        par[:, rows] = D / 2 + S
        cross[:, rows] = D / 2
    for p, pat in enumerate(SH_9):
        for pol, img in (("parallel", par[p]), ("cross", cross[p])):
            f = f"img/p{p}_{pol}.exr"
            write_exr(root / f, np.broadcast_to(img, (channels, H, W)), names)
            entries.append({"file": f, "pattern": pat, "polarization": pol})
        print(f"  wrote condition {p + 1}/9", flush=True)
    m = {"format": "roughtorch.capture/1", "setup": "continuous",
         "camera": {"model": "orthographic", "width": W, "height": H, "view": [0, 0, 1], "up": [0, 1, 0]},
         "images": entries}
    (root / "capture.json").write_text(json.dumps(m, indent=1))
    return H, W


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--megapixels", type=float, default=24.0)
    ap.add_argument("--channels", type=int, choices=(1, 3), default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--work", type=Path, default=Path("bench_fit_work"))
    ap.add_argument("--keep", action="store_true", help="keep the capture and the output")
    ap.add_argument("--onnxruntime", action="store_true",
                    help="also export the capture's pipeline (roughtorch export) and time onnx/run_capture.py on it "
                    "(onnxruntime; --device cpu|cuda), beside roughtorch fit")
    ap.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads for --onnxruntime (0: default)")
    args = ap.parse_args()
    cap, out = args.work / "capture", args.work / "out"
    shutil.rmtree(args.work, ignore_errors=True)
    t = time.perf_counter()
    print(f"writing a {args.megapixels:g}-megapixel, 18-image capture ({args.channels} channel(s)) ...", flush=True)
    H, W = write_bench_capture(cap, args.megapixels, args.channels)
    print(f"  {W}x{H} in {time.perf_counter() - t:.1f} s", flush=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "roughtorch", "fit", str(cap), "--out", str(out), "--quiet",
                        "--device", args.device, "--tile", str(args.tile)])
    wall = time.perf_counter() - t
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if r.returncode != 0:
        print(f"fit failed with exit status {r.returncode}")
        return r.returncode
    inputs = 18 * H * W * args.channels * 4
    report = json.loads((out / "report.json").read_text())
    print(f"pixels:            {H * W / 1e6:.1f} MP ({W}x{H}), 18 images, {args.channels} channel(s)")
    print(f"decoded inputs:    {inputs / 2**30:.2f} GiB")
    print(f"fit wall time:     {wall:.1f} s  (load {report['timings']['load_s']:.1f} s, "
          f"estimate {report['timings']['fit_s']:.1f} s, rest = writing outputs and start-up)")
    print(f"peak RSS (child):  {peak_kib / 2**20:.2f} GiB  ({peak_kib * 1024 / inputs:.2f} x the decoded inputs)"
          + ("" if before == 0 else "  [includes earlier children]"))
    print(f"valid fraction:    {report['valid_fraction']:.4f}")
    if args.onnxruntime:
        rc = _bench_onnxruntime(args, cap, wall, report)
        if rc:
            return rc
    if not args.keep:
        shutil.rmtree(args.work, ignore_errors=True)
    return 0


_PEAK_RSS = ("import resource, runpy, sys; sys.argv = sys.argv[1:]; code = 0\n"
             "try:\n    runpy.run_path(sys.argv[0], run_name='__main__')\n"
             "except SystemExit as e:\n    code = e.code or 0\n"
             "print('PEAK_RSS_KIB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
             "sys.exit(code)")


def _bench_onnxruntime(args, cap: Path, torch_wall: float, torch_report: dict) -> int:
    """The onnxruntime path: ``roughtorch export`` once, then ``onnx/run_capture.py`` (its own peak RSS)."""
    graph, out = args.work / "graph", args.work / "out_onnxruntime"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "roughtorch", "export", str(cap), "--out", str(graph), "--quiet",
                        "--tile", str(args.tile)], capture_output=True, text=True)
    export_s = time.perf_counter() - t
    if r.returncode != 0:
        print(f"export failed with exit status {r.returncode}: {r.stderr.strip().splitlines()[-1:]}")
        return r.returncode
    runner = Path(__file__).resolve().parents[1] / "onnx" / "run_capture.py"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _PEAK_RSS, str(runner), str(cap), "--graph", str(graph), "--out",
                        str(out), "--quiet", "--device", args.device, "--threads", str(args.threads)],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        print(f"run_capture failed with exit status {r.returncode}: {r.stderr.strip()}")
        return r.returncode
    peak = [int(line.split()[1]) for line in r.stderr.splitlines() if line.startswith("PEAK_RSS_KIB")]
    rep = json.loads((out / "report.json").read_text())
    print(f"onnxruntime path:  export {export_s:.1f} s (once per configuration); run_capture wall {wall:.1f} s "
          f"(decode {rep['timings']['load_s']:.1f} s, graph {rep['timings']['fit_s']:.1f} s)"
          + (f", peak RSS {peak[0] / 2**20:.2f} GiB" if peak else ""))
    print(f"  ratio to roughtorch fit: wall {wall / torch_wall:.2f}x, estimate stage "
          f"{rep['timings']['fit_s'] / max(torch_report['timings']['fit_s'], 1e-9):.2f}x; "
          f"valid fraction {rep['valid_fraction']:.4f} (torch {torch_report['valid_fraction']:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
