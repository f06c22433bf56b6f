"""Benchmark ``roughtorch fit`` against decoding its own images: wall time, ratio, peak RSS (not a test).

Writes a synthetic capture into ``--work`` (default 24 megapixels, one luminance channel ``Y``, the 9 SH
conditions as 18 cross/parallel float32 EXR images; ``--setup lcd_panel`` writes the 7 limited-coverage
conditions of eq. 9 as 14 images), then in the same run, alternating, ``--repeats`` times each:

- **decode**: a child process that only decodes the same EXR files with the OpenEXR binding (its pool sized
  to ``--threads`` like the fit's) -- the floor a fit cannot beat;
- **fit**: ``python -m roughtorch fit`` in a child process (``--threads``), its wall time and peak resident
  memory (``getrusage(RUSAGE_CHILDREN)`` of a fresh child each time).

Prints the medians, the CPU time (user + sys) of each child (on a shared machine the wall time includes
waiting for cores; the CPU time does not) and its kernel part (sys), the fit/decode ratio, the peak RSS
against the decoded-input size, and the fit's own phase timings from ``report.json``.

    python scripts/bench_fit.py                                  # 24 MP, Y, 18 images
    python scripts/bench_fit.py --size 2064x2064 --channels 3    # 2064², RGB
    python scripts/bench_fit.py --size 2064x2064 --channels 3 --setup lcd_panel

Image content: a sphere with Lambertian diffuse moments (M0 = rho, M1 = 2/3 rho n, M2 = rho/4 (I + nn^T))
plus an isotropic specular lobe around the mirror direction (sigma = 0.15), rendered row-block by
row-block through the exact forward model :func:`roughtorch.moments.responses_from_moments`, with
photo-like noise (``--noise``, relative) so that the files compress like photographs.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from roughtorch.io import write_exr
from roughtorch.moments import responses_from_moments
from roughtorch.patterns import LIMITED_7, SH_9, PatternSet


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


def write_bench_capture(root: Path, W: int, H: int, channels: int, setup: str = "continuous",
                        noise: float = 0.005, seed: int = 0) -> list[Path]:
    """Write the capture (module docstring); returns the image files."""
    names_p = SH_9 if setup == "continuous" else LIMITED_7
    ps = PatternSet.from_specs(names_p)
    (root / "img").mkdir(parents=True, exist_ok=True)
    names = ("R", "G", "B") if channels == 3 else ("Y",)
    gains = np.array([0.9, 0.7, 0.5] if channels == 3 else [1.0], np.float32)[:, None, None]
    entries, files = [], []
    P = len(names_p)
    par = np.empty((P, H, W), np.float32)
    cross = np.empty((P, H, W), np.float32)
    for r0 in range(0, H, 256):  # every pattern from one moment evaluation per row block
        rows = np.arange(r0, min(r0 + 256, H))
        spec, diff = _block_moments(rows, H, W)
        S = responses_from_moments(ps, *spec).permute(2, 0, 1).numpy()
        D = responses_from_moments(ps, *diff).permute(2, 0, 1).numpy()
        par[:, rows] = D / 2 + S
        cross[:, rows] = D / 2
    rng = np.random.default_rng(seed)
    for p, pat in enumerate(names_p):
        for pol, img in (("parallel", par[p]), ("cross", cross[p])):
            f = f"img/p{p}_{pol}.exr"
            x = img[None] * gains
            if noise > 0:  # photo-like: relative noise, so the files compress like photographs
                x = x * (1 + noise * rng.standard_normal(x.shape, dtype=np.float32))
            write_exr(root / f, np.clip(x, 0, None).astype(np.float32), names)
            entries.append({"file": f, "pattern": pat, "polarization": pol})
            files.append(root / f)
        print(f"  wrote condition {p + 1}/{P}", flush=True)
    m = {"format": "roughtorch.capture/1", "setup": setup,
         "camera": {"model": "orthographic", "width": W, "height": H, "view": [0, 0, 1], "up": [0, 1, 0]},
         "images": entries}
    if setup != "continuous":
        m["coverage_deg"] = 50.0
    (root / "capture.json").write_text(json.dumps(m, indent=1))
    return files


_DECODE = """
import sys
import OpenEXR
OpenEXR.set_global_thread_count(int(sys.argv[1]))
for f in sys.argv[2:]:
    with OpenEXR.File(f, separate_channels=True) as exr:
        [c.pixels for c in exr.channels().values()]
"""


def _child(cmd: list[str]) -> tuple[float, float, int, float, float]:
    """Wall time, peak RSS (GiB), exit status, CPU time (user + sys, s) and kernel time (sys, s) of a fresh
    child process."""
    import os

    t = time.perf_counter()
    pid = os.fork()
    if pid == 0:  # the child execs the command; its own rusage gives a clean peak
        try:
            os.execvp(cmd[0], cmd)
        finally:
            os._exit(127)
    _, status, ru = os.wait4(pid, 0)
    wall = time.perf_counter() - t
    return wall, ru.ru_maxrss / 2**20, os.waitstatus_to_exitcode(status), ru.ru_utime + ru.ru_stime, ru.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="6000x4000", help="WxH (default 6000x4000, 24 MP)")
    ap.add_argument("--channels", type=int, choices=(1, 3), default=1)
    ap.add_argument("--setup", choices=("continuous", "lcd_panel"), default="continuous")
    ap.add_argument("--noise", type=float, default=0.005, help="relative image noise (default 0.005)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--threads", type=int, default=None, help="--threads of the fit and of the decoder")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("bench_fit_work"))
    ap.add_argument("--keep", action="store_true", help="keep the capture and the output")
    ap.add_argument("--reuse", action="store_true", help="reuse a capture already in --work")
    ap.add_argument("--onnxruntime", action="store_true",
                    help="also export the capture's pipeline (roughtorch export) and time onnx/run_capture.py on it "
                    "(onnxruntime; --device cpu|cuda, --threads), beside roughtorch fit")
    args = ap.parse_args()
    W, H = (int(v) for v in args.size.lower().split("x"))
    cap, out = args.work / "capture", args.work / "out"
    if not (args.reuse and (cap / "capture.json").exists()):
        shutil.rmtree(args.work, ignore_errors=True)
        t = time.perf_counter()
        print(f"writing a {W}x{H} {args.setup} capture ({args.channels} channel(s)) ...", flush=True)
        files = write_bench_capture(cap, W, H, args.channels, args.setup, args.noise)
        print(f"  {len(files)} images in {time.perf_counter() - t:.1f} s", flush=True)
    else:
        files = sorted((cap / "img").glob("*.exr"))
    threads = args.threads or len(__import__("os").sched_getaffinity(0))
    decode, fit, rss, decode_cpu, fit_cpu, decode_sys, fit_sys = [], [], [], [], [], [], []
    for _ in range(args.repeats):
        wall, _, code, cpu, kernel = _child([sys.executable, "-c", _DECODE, str(threads)] + [str(f) for f in files])
        if code != 0:
            print(f"decode failed with exit status {code}")
            return 1
        decode.append(wall)
        decode_cpu.append(cpu)
        decode_sys.append(kernel)
        shutil.rmtree(out, ignore_errors=True)
        wall, peak, code, cpu, kernel = _child([sys.executable, "-m", "roughtorch", "fit", str(cap), "--out", str(out),
                                   "--quiet", "--device", args.device, "--tile", str(args.tile),
                                   "--threads", str(threads)])
        if code != 0:
            print(f"fit failed with exit status {code}")
            return code
        fit.append(wall)
        fit_cpu.append(cpu)
        fit_sys.append(kernel)
        rss.append(peak)
    med = statistics.median
    inputs = len(files) * H * W * args.channels * 4
    report = json.loads((out / "report.json").read_text())
    tm = report["timings"]
    print(f"capture:           {W}x{H} ({H * W / 1e6:.1f} MP), {len(files)} images, {args.channels} channel(s), "
          f"{args.setup}, {threads} thread(s), median of {args.repeats}")
    print(f"decoded inputs:    {inputs / 2**30:.2f} GiB")
    print(f"decode alone:      {med(decode):.2f} s  (runs {', '.join(f'{t:.2f}' for t in decode)})")
    rest = fit[-1] - tm["load_s"] - tm["fit_s"]
    print(f"fit wall time:     {med(fit):.2f} s  (runs {', '.join(f'{t:.2f}' for t in fit)}); last run: load "
          f"{tm['load_s']:.2f} s, estimate {tm['fit_s']:.2f} s, start-up + writing {rest:.2f} s")
    print(f"CPU time:          decode {med(decode_cpu):.2f} s, fit {med(fit_cpu):.2f} s (user + sys, medians; "
          "on a shared machine the wall time includes waiting for cores)")
    print(f"kernel time:       decode {med(decode_sys):.2f} s, fit {med(fit_sys):.2f} s (sys, medians: mostly first "
          "touches of fresh memory and page-cache writes, README 'Benchmarks')")
    print(f"fit / decode:      {med(fit) / med(decode):.2f}x  (pairwise "
          f"{', '.join(f'{f / d:.2f}' for f, d in zip(fit, decode))})")
    print(f"peak RSS (fit):    {med(rss):.2f} GiB = decoded inputs + {med(rss) - inputs / 2**30:.2f} GiB "
          f"({med(rss) * 2**30 / inputs:.2f}x)")
    print(f"valid fraction:    {report['valid_fraction']:.4f}")
    if args.onnxruntime:
        rc = _bench_onnxruntime(args, cap, med(fit), report, threads)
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


def _bench_onnxruntime(args, cap: Path, torch_wall: float, torch_report: dict, threads: int) -> int:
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
                        str(out), "--quiet", "--device", args.device, "--threads", str(threads)],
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
