"""Shared helpers of the error-analysis scripts ``scripts/fig*_*.py`` (paper §4, §5.3, Figures 2-5).

Each script simulates captures with :mod:`roughtorch.sim`, fits them with :class:`roughtorch.estimator.Estimator`
(9 SH conditions, ``full`` method) and writes a PNG plot and a CSV into ``--out``; ``--quick`` shrinks the
parameter grids so that the test suite runs it in seconds.  Angles are radians in code, degrees in the CSV
columns named ``*_deg``.
"""
from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from roughtorch.estimator import Estimator  # noqa: E402
from roughtorch.patterns import SH_9  # noqa: E402

__all__ = ["parse_args", "pyplot", "write_csv", "estimate", "rms_sigma", "exponent_of_alpha", "alpha_of_exponent",
           "angle_deg", "log_ticks", "save"]


def parse_args(doc: str, argv: Sequence[str] | None = None, threads: int = 2) -> argparse.Namespace:
    """``--out DIR`` (default ``figures``), ``--quick``, ``--threads`` (torch intra-op threads)."""
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--out", default="figures", metavar="DIR", help="output folder for the PNG and the CSV")
    ap.add_argument("--quick", action="store_true", help="small grids (seconds; used by the test suite)")
    ap.add_argument("--threads", type=int, default=threads, help=f"torch threads (default {threads})")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    args.out = Path(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 100, "savefig.dpi": 100, "font.size": 9, "axes.grid": True,
                         "grid.alpha": 0.3, "legend.fontsize": 7})
    return plt


def write_csv(path: Path, rows: Iterable[Mapping[str, object]]) -> Path:
    """Rows of dicts (same keys) -> CSV with a header; floats with 7 significant digits."""
    rows = list(rows)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.7g}" if isinstance(v, float) else v) for k, v in r.items()})
    return path


def estimate(specular: torch.Tensor, view: torch.Tensor, dtype: torch.dtype = torch.float32) -> dict:
    """Fit specular responses ``(1, 9, C, H, W)`` to the SH_9 conditions -> the estimator's maps.

    A fresh :class:`Estimator` per dtype (its operator is built in float64 and cast once; a module moved
    from float32 back to float64 would keep the float32-rounded operator)."""
    est = Estimator(SH_9, method="full").to(dtype)
    with torch.no_grad():
        return est(specular.to(dtype), None, view.to(dtype))


def rms_sigma(roughness: torch.Tensor) -> torch.Tensor:
    """Isotropic summary ``sqrt((sigma_u^2 + sigma_v^2) / 2)`` of a ``(B, 2, H, W)`` roughness map."""
    r = roughness.to(torch.float64)
    return torch.sqrt(0.5 * (r[:, 0] ** 2 + r[:, 1] ** 2))


def exponent_of_alpha(alpha):
    """Phong-type exponent with the same isotropic width as a Beckmann/Ward ``alpha``: ``n = 2/alpha^2 - 2``."""
    return 2.0 / (alpha * alpha) - 2.0


def alpha_of_exponent(n):
    """Inverse of :func:`exponent_of_alpha`: ``alpha = sqrt(2 / (n + 2))``."""
    return (2.0 / (n + 2.0)) ** 0.5


def angle_deg(a: torch.Tensor, b: torch.Tensor, axial: bool = False) -> torch.Tensor:
    """Angle in degrees between ``(..., 3)`` vectors along dim 1 of ``(B, 3, H, W)`` maps; ``axial``: modulo 180."""
    a, b = a.to(torch.float64), b.to(torch.float64)
    c = torch.linalg.cross(a, b, dim=1).norm(dim=1)
    d = (a * b).sum(1)
    if axial:
        d = d.abs()
    return torch.rad2deg(torch.atan2(c, d))


def log_ticks(ax, values: Sequence[float], axis: str = "x") -> None:
    """Log scale on ``axis`` with plain-number labels at ``values`` (no minor labels)."""
    from matplotlib.ticker import (
        FixedLocator,
        NullFormatter,
        NullLocator,
        ScalarFormatter,
    )

    a = ax.xaxis if axis == "x" else ax.yaxis
    (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
    a.set_major_locator(FixedLocator(list(values)))
    a.set_major_formatter(ScalarFormatter())
    a.set_minor_locator(NullLocator())
    a.set_minor_formatter(NullFormatter())


def save(fig, path: Path, dpi: int = 90) -> Path:
    """Save a figure as PNG (compact: < 300 kB for the committed full-run figures) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
