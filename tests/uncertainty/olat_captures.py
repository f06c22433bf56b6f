"""Shared OLAT captures of the uncertainty tests: a simulated one-light-at-a-time capture written with a noise
model (optionally a dark frame, a coverage cone), and the polarizer series' covariance on its stored images."""
from __future__ import annotations

import json
import math

import numpy as np

from roughtorch.calib.leds import geodesic_layout
from roughtorch.io import read_exr
from roughtorch.io.capture import load_capture
from roughtorch.io.exr import write_exr
from roughtorch.io.responses import synthesis_weights
from roughtorch.patterns import LEDEmitter
from roughtorch.sim import (
    CameraNoise,
    Material,
    QuadratureRule,
    plane_scene,
    simulate_capture,
)
from roughtorch.sim.capture_writer import write_capture
from roughtorch.uncertainty import SeriesCovariance

SHOT, READ = 1e-5, 3e-4
"""The ``noise`` block the captures carry (stored values; Var = SHOT y + READ^2)."""


def stored_variance(y):
    """``SHOT y + READ^2`` of stored values (negative values count as 0)."""
    return SHOT * np.maximum(y, 0) + READ * READ


def olat_capture(folder, n_leds: int, material: Material, *, polarization=None, cone_deg: float | None = None,
                 dark: bool = False, rule: QuadratureRule = QuadratureRule(8, 16)):
    """A 6x6 plane seen by a geodesic stage of ``n_leds`` (under ``cone_deg``: only the LEDs inside it, an
    ``lcd_panel`` with ``coverage_deg``), one image per LED (and polarization, or series angle), written to
    ``folder`` with the ``noise`` block (and a constant ``dark.exr`` of 0.001); the loaded capture."""
    lay = geodesic_layout(n_leds)
    dirs, weights = lay.directions, lay.weights
    if cone_deg is not None:
        keep = dirs[:, 2] > math.cos(math.radians(cone_deg))
        dirs, weights = dirs[keep], weights[keep]
    extra = {} if polarization is None else {"polarization": polarization}
    sim = simulate_capture(plane_scene(6), material, emitter=LEDEmitter(dirs, weights), olat=True, rule=rule,
                           noise=CameraNoise(gain=1e5, read_noise=5.0, bits=None), **extra)
    path = write_capture(sim, folder, ground_truth=False)
    m = json.loads(path.read_text())
    m["noise"] = {"shot": SHOT, "read": READ}
    if cone_deg is not None:
        m.update(setup="lcd_panel", coverage_deg=cone_deg)
    if dark:
        write_exr(folder / "dark.exr", np.full((3, 6, 6), 0.001, np.float32), ("R", "G", "B"))
        m["dark"] = "dark.exr"
    path.write_text(json.dumps(m))
    return load_capture(folder)


def stored_series_covariance(capture, responses, angles, dark: bool = False):
    """:class:`SeriesCovariance` fed the stored LED images' variances (float64), angle by angle; with the
    constant dark frame shared by every angle.  ``(specular (T, N), diffuse (T, N))``."""
    C, N = 3, capture.height * capture.width
    flat = lambda a: np.nan_to_num(a, nan=0.0).reshape(a.shape[0], C, N).astype(np.float64)
    acc = SeriesCovariance(synthesis_weights(capture, responses.patterns), angles, "lstsq", flat(responses.specular),
                           flat(responses.diffuse), flat(responses.series_angle))
    for k in range(len(angles)):
        y = np.stack([read_exr(c.groups[k].entries[0].file).data for c in capture.conditions]).astype(np.float64)
        acc.add(k, slice(0, len(capture.conditions)), stored_variance(y).reshape(-1, C, N))
        acc.close(k, ("dark.exr", np.full((C, N), stored_variance(0.001))) if dark else None)
    return acc.result()
