"""Benchmark the per-pixel estimator: Mpix/s for eager torch and onnxruntime, against the memory floor.

For each method (``full`` with the 9 SH conditions, ``isotropic`` with the paper's 7, ``limited`` with the
LCD set of eq. 9), RGB specular + diffuse responses of ``--size``² pixels are run through

- ``Estimator`` in eager torch on the CPU (and CUDA when present), called once on the whole image (it runs
  cache-sized blocks of pixels on ``torch.get_num_threads()`` single-threaded workers), with fresh output
  maps and again into preallocated ones (``out=``: the floor copies into preallocated buffers too, and a
  fresh map's first-touched pages cost about as much as the compiled estimate);
- the same graph exported to ONNX and run with onnxruntime's CPU provider (and CUDA when present), on the
  ``--tile`` tiles a deployment runner feeds it: on the CPU ``torch.get_num_threads()`` tiles at once, one
  intra-op thread each (as ``onnx/run_capture.py`` runs them), and for comparison one tile at a time with
  that many intra-op threads;

and, in the same run, the *floor*: copying the same input tensors once into preallocated buffers
(``torch.Tensor.copy_``), the least any per-pixel estimator must pay to read its inputs.  Every figure is
the median over ``--repeats`` runs; the ratio to the floor is printed beside it.

    python scripts/bench_estimator.py                 # 1024², full/isotropic/limited, eager + onnxruntime
    python scripts/bench_estimator.py --size 2048 --methods full --no-onnx
    python scripts/bench_estimator.py --quick         # 256², 3 repeats (a smoke run)
    python scripts/bench_estimator.py --compiled      # also Estimator.compile_blocks() (torch.compile)

The responses come from the exact forward model (:func:`roughtorch.moments.responses_from_moments`) of a
sphere with a Lambertian diffuse part and an anisotropic specular lobe, so almost every pixel is valid and
the timing reflects real inputs (the per-pixel path is branch-free: its cost does not depend on the values).
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import io
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from roughtorch import Estimator, PatternSet
from roughtorch.moments import responses_from_moments
from roughtorch.patterns import LIMITED_7, PAPER_ISOTROPIC_7, SH_9

SETS = {"full": SH_9, "isotropic": PAPER_ISOTROPIC_7, "limited": LIMITED_7}


def sphere_responses(patterns: PatternSet, size: int, channels: int = 3, device="cpu"):
    """``(1, P, C, H, W)`` specular and diffuse responses and ``(1, 3, H, W)`` views of a sphere (float32)."""
    t = torch.linspace(-0.95, 0.95, size, dtype=torch.float64)
    y, x = torch.meshgrid(-t, t, indexing="ij")
    z = torch.sqrt((1 - x * x - y * y).clamp_min(0.02))
    n = torch.stack([x, y, z], -1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    r = 2 * (n @ v)[..., None] * n - v
    # anisotropic lobe around r: variances 0.04 / 0.01 along an axis orthogonal to r
    a = torch.linalg.cross(r, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(r))
    a = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True).clamp_min(1e-9)
    b = torch.linalg.cross(r, a)
    outer = lambda p, q: p[..., :, None] * q[..., None, :]
    s2 = 0.04 * outer(a, a) + 0.01 * outer(b, b)
    k = math.sqrt(1 - 0.05)
    m2 = s2 + k * k * outer(r, r)
    m2 = m2 / m2.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None]  # tr M2 = M0 = 1
    spec = responses_from_moments(patterns, torch.ones_like(x), k * r, m2)  # (H, W, P)
    eye = torch.eye(3, dtype=torch.float64)
    diff = responses_from_moments(patterns, torch.ones_like(x), (2 / 3) * n, 0.25 * (eye + outer(n, n)))
    gains = torch.tensor([0.9, 0.7, 0.5], dtype=torch.float64)[:channels]
    S = (0.3 * spec.permute(2, 0, 1)[:, None] * gains[:, None, None]).float()[None].contiguous()
    D = (0.5 * diff.permute(2, 0, 1)[:, None] * gains[:, None, None]).float()[None].contiguous()
    view = torch.zeros(1, 3, size, size)
    view[:, 2] = 1.0
    return S.to(device), D.to(device), view.to(device)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def median_time(fn, repeats: int, device="cpu") -> float:
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def floor_time(spec, diff, view, repeats, device) -> float:
    """Copy the inputs once into preallocated buffers (the memory floor)."""
    bufs = [torch.empty_like(t) for t in (spec, diff, view)]

    def copy():
        for b, t in zip(bufs, (spec, diff, view)):
            b.copy_(t)

    return median_time(copy, repeats, device)


def onnx_time(est: Estimator, spec, diff, view, repeats: int, tile: int, provider: str,
              workers: int = 1) -> float | None:
    """Median time of the exported graph over ``tile``² tiles: one tile at a time with ``torch.get_num_threads()``
    intra-op threads (``workers=1``), or ``workers`` tiles at once on one session with one intra-op thread
    each (onnxruntime releases the GIL in ``run``; a tile's elementwise nodes then stay in its core's cache)."""
    try:
        import onnxruntime as ort

        from roughtorch.export import export_estimator
    except ImportError:
        return None
    if provider not in ort.get_available_providers():
        return None
    with tempfile.TemporaryDirectory() as d:
        with contextlib.redirect_stdout(io.StringIO()):  # the exporter's progress lines
            path = export_estimator(Path(d) / "est.onnx", est.patterns, est.method)
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1 if workers > 1 else torch.get_num_threads()
        sess = ort.InferenceSession(str(path), so, providers=[provider])
    names = [o.name for o in sess.get_outputs()]
    S, D, V = (t.cpu().numpy() for t in (spec, diff, view))
    H, W = S.shape[-2:]
    tiles = [(r, c) for r in range(0, H, tile) for c in range(0, W, tile)]
    feeds = [{"specular": S[..., r:r + tile, c:c + tile].copy(), "diffuse": D[..., r:r + tile, c:c + tile].copy(),
              "view": V[..., r:r + tile, c:c + tile].copy()} for r, c in tiles]
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(workers)

        def run():
            list(pool.map(lambda f: sess.run(names, f), feeds))
    else:
        def run():
            for f in feeds:
                sess.run(names, f)

    try:
        return median_time(run, repeats)
    finally:
        if workers > 1:
            pool.shutdown()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1024, help="image edge in pixels (default 1024)")
    ap.add_argument("--tile", type=int, default=256, help="onnxruntime tile edge (default 256)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--methods", default="full,isotropic,limited")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--compiled", action="store_true",
                    help="also time Estimator.compile_blocks() (torch.compile; the compile itself is timed apart)")
    ap.add_argument("--quick", action="store_true", help="256², 3 repeats")
    a = ap.parse_args(argv)
    if a.quick:
        a.size, a.repeats = 256, 3
    if a.threads:
        torch.set_num_threads(a.threads)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    mpix = a.size * a.size / 1e6
    print(f"estimator benchmark: {a.size}x{a.size} RGB, tile {a.tile}, median of {a.repeats}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for method in a.methods.split(","):
        ps = PatternSet.from_specs(SETS[method])
        for dev in devices:
            spec, diff, view = sphere_responses(ps, a.size, device=dev)
            est = Estimator(ps, method).to(dev).eval()
            with torch.inference_mode():
                floor = floor_time(spec, diff, view, a.repeats, dev)
                t_eager = median_time(functools.partial(est, spec, diff, view), a.repeats, dev)
                bufs = {k: torch.empty_like(t) for k, t in est(spec, diff, view).items()}
                t_out = median_time(functools.partial(est, spec, diff, view, out=bufs), a.repeats, dev)
            valid = float(est(spec[..., :64, :64], diff[..., :64, :64], view[..., :64, :64])["mask"].mean())
            print(f"{method:9s} {len(ps)} conditions  {dev:4s} floor {mpix / floor:8.1f} Mpix/s | "
                  f"eager {mpix / t_eager:7.1f} Mpix/s ({t_eager / floor:5.1f}x floor)  [valid {valid:.2f}]")
            print(f"{'':9s} {'':13s} {dev:4s} eager, out= {mpix / t_out:7.1f} Mpix/s ({t_out / floor:5.1f}x floor; "
                  f"into preallocated maps, as the floor copies into preallocated buffers)")
            if a.compiled and dev == "cpu":
                est.compile_blocks()
                with torch.inference_mode():
                    t0 = time.perf_counter()
                    est(spec, diff, view)  # the first call compiles
                    t_compile = time.perf_counter() - t0
                    t_comp = median_time(functools.partial(est, spec, diff, view), a.repeats, dev)
                    t_comp_out = median_time(functools.partial(est, spec, diff, view, out=bufs), a.repeats, dev)
                est.compile_blocks(False)
                print(f"{'':9s} {'':13s} {dev:4s} compiled {mpix / t_comp:7.1f} Mpix/s "
                      f"({t_comp / floor:5.1f}x floor, {t_eager / t_comp:4.2f}x eager's speed; first call "
                      f"{t_compile:.0f} s)")
                print(f"{'':9s} {'':13s} {dev:4s} compiled, out= {mpix / t_comp_out:7.1f} Mpix/s "
                      f"({t_comp_out / floor:5.1f}x floor, {t_out / t_comp_out:4.2f}x eager out='s speed)")
            if not a.no_onnx:
                prov = "CPUExecutionProvider" if dev == "cpu" else "CUDAExecutionProvider"
                n = torch.get_num_threads() if dev == "cpu" else 1
                t_onnx = onnx_time(est.cpu(), spec, diff, view, a.repeats, a.tile, prov, workers=n)
                if t_onnx is not None:
                    how = f"{n} tiles at once" if n > 1 else "one tile at a time"
                    print(f"{'':9s} {'':13s} {dev:4s} onnxruntime {mpix / t_onnx:7.1f} Mpix/s "
                          f"({t_onnx / floor:5.1f}x floor, {t_eager / t_onnx:4.2f}x eager's time; {how})")
                if n > 1:
                    t_one = onnx_time(est.cpu(), spec, diff, view, a.repeats, a.tile, prov)
                    print(f"{'':9s} {'':13s} {dev:4s} onnxruntime {mpix / t_one:7.1f} Mpix/s one tile at a time, "
                          f"{n} intra-op threads ({n} tiles at once: {t_one / t_onnx:4.2f}x its speed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
