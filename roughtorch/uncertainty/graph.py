"""Response variances inside an exported capture graph (:mod:`roughtorch.export_pipeline`).

:class:`ResponseVariancesGraph` is :func:`~roughtorch.uncertainty.response_variances` in torch, for one
capture configuration fixed at export: the same image-variance, HDR-merge, dark-frame, pair and
polarizer-series formulas (:func:`~roughtorch.uncertainty.merged_variance`,
:func:`~roughtorch.uncertainty.pair_variances`, :func:`~roughtorch.uncertainty.series_variances`) on the
graph's merged group images of one tile, so onnxruntime writes the ``uncertainty.exr`` of ``roughtorch fit``.
Elementwise ops, fixed loops over groups and angles (not over pixels); float32 like the fit's variances.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["ResponseVariancesGraph", "noise_config", "variance_notes"]


def noise_config(capture) -> dict:
    """What the graph fixes of a capture's noise: per image ``shot``, ``read`` and the saturation level of its
    stored values (1 for integer formats, inf for EXR), and the noise of the dark frames (JSON-able).

    Examples:
        >>> from types import SimpleNamespace
        >>> from roughtorch.io.capture import Noise
        >>> e = SimpleNamespace(noise=None, file="a.exr")
        >>> cap = SimpleNamespace(noise=Noise(1e-5, 1e-3), images=[e], noise_for=lambda e: Noise(1e-5, 1e-3))
        >>> noise_config(cap)
        {'shot': [1e-05], 'read': [0.001], 'saturation': [inf], 'dark': {'shot': 1e-05, 'read': 0.001}}
    """
    from .variances import saturation_level

    nz = [capture.noise_for(e) for e in capture.images]
    dark = capture.noise if capture.noise is not None else nz[0]
    return {"shot": [n.shot for n in nz], "read": [n.read for n in nz],
            "saturation": [saturation_level(e.file) for e in capture.images],
            "dark": {"shot": dark.shot, "read": dark.read}}


def variance_notes(capture, series: str = "lstsq") -> list[str]:
    """The notes :func:`~roughtorch.uncertainty.response_variances` reports for ``capture``, from its
    configuration alone (no image read).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_capture_responses
        >>> capture, _ = example_capture_responses()
        >>> variance_notes(capture)[0][:40]  # pairs without a dark frame: the one general note
        'first-order propagation at the measured '
    """
    notes = [("first-order propagation at the measured values; images independent; HDR saturation predicted "
              "from the merged value (integer formats saturate at 1)")]
    common = extra = False
    for c in capture.conditions:
        darks = [capture.dark_for(g.polarization) for g in c.groups]
        if c.mode == "none":
            common |= darks[0] is not None
        elif c.mode == "pair":
            common |= darks[1] is not None
        elif darks[0] is not None:
            same = all(d is not None and str(d[1]) == str(darks[0][1]) for d in darks)
            common |= same
            extra |= not same
    if common:
        notes.append("dark frame noise propagated as a common-mode term of every condition")
    if any(c.mode == "series" for c in capture.conditions):
        notes.append(f"polarizer series ({series}): variances through the separation at the fitted amplitude "
                     "and angle (first order)")
    if extra:
        notes.append("per-angle dark frames of a polarizer series: their noise is added per condition (its "
                     "correlation across conditions is not tracked)")
    if capture.coverage() is not None:
        from .variances import CONE_NOTE

        notes.append(CONE_NOTE)
    return notes


class ResponseVariancesGraph(nn.Module):
    """Response variances of one tile from the graph's merged groups (module docstring).

    Args:
        cfg: the :class:`~roughtorch.export_pipeline.PipelineConfig` (``groups``, ``conditions``, ``exposures``,
            ``dark_of``, ``series``, ``noise``).

    ``forward(merged, dark, S, D, angles)``: ``merged`` the list of group images ``(1, C, h, w)`` (exposure
    merged, dark subtracted), ``dark (1, Dk, C, h, w)`` or None, ``S``, ``D`` the separated responses
    ``(1, P, C, h, w)`` (NaN-free), ``angles`` per condition the series angle ``phi (1, C, h, w)`` or None.
    Returns ``(var_specular, var_diffuse, common_specular, common_diffuse)`` as
    :func:`~roughtorch.uncertainty.standard_errors` takes them (None where absent).

    Examples:
        >>> from types import SimpleNamespace
        >>> cfg = SimpleNamespace(groups=[[0], [1]], conditions=[{"mode": "pair", "groups": [0, 1]}],
        ...                       exposures=[1.0, 1.0], dark_of=[-1, -1], series="lstsq",
        ...                       noise={"shot": [0.01, 0.01], "read": [0.0, 0.0], "saturation": [math.inf] * 2,
        ...                              "dark": {"shot": 0.01, "read": 0.0}})
        >>> par, cross = torch.full((1, 1, 1, 1), 0.5), torch.full((1, 1, 1, 1), 0.2)
        >>> vs, vd, cs, cd = ResponseVariancesGraph(cfg)([par, cross], None, (par - cross)[:, None],
        ...                                              (2 * cross)[:, None], [None])
        >>> round(float(vs), 6), round(float(vd), 6), cs, cd  # 0.01 (0.5 + 0.2), 4 (0.01 0.2)
        (0.007, 0.008, None, None)
    """

    def __init__(self, cfg) -> None:
        super().__init__()
        from ..separation import PolarizerSeriesFit

        self.cfg = cfg
        self.noise = cfg.noise
        self._ops = {}
        for i, c in enumerate(cfg.conditions):
            if c["mode"] == "series" and cfg.series == "lstsq":
                self._ops[i] = PolarizerSeriesFit(c["angles"]).operator.numpy()  # (3, K) float64

    def _dark_var(self, dark: Tensor, j: int) -> Tensor:
        n = self.noise["dark"]
        return dark[:, j].clamp_min(0.0) * n["shot"] + n["read"] * n["read"]

    def _group_var(self, x: Tensor, gi: int, dark: Tensor | None) -> Tensor:
        """:func:`~roughtorch.uncertainty.merged_variance` of group ``gi`` at merged values ``x (1, C, h, w)``."""
        cfg, nz = self.cfg, self.noise
        members = cfg.groups[gi]
        j = cfg.dark_of[members[0]]
        d = dark[:, j] if (dark is not None and j >= 0) else None
        signal = (x if d is None else x + d).clamp_min(0.0)
        if len(members) == 1 and math.isinf(nz["saturation"][members[0]]):
            k = members[0]
            e = cfg.exposures[k]
            return signal * float(np.float32(nz["shot"][k] / e)) + float(np.float32(nz["read"][k] ** 2 / (e * e)))
        num = den = None
        for k in members:
            e = cfg.exposures[k]
            y = signal * e
            ok = (y < nz["saturation"][k]).to(x.dtype)
            n_k = ok * (y * nz["shot"][k] + nz["read"][k] ** 2)
            num, den = (n_k, ok * e) if num is None else (num + n_k, den + ok * e)
        pos = den > 0
        return torch.where(pos, num / torch.where(pos, den, torch.ones_like(den)) ** 2, torch.zeros_like(num))

    # long: the three polarization modes with their dark-frame terms, mirroring response_variances
    def forward(self, merged: list[Tensor], dark: Tensor | None, S: Tensor, D: Tensor | None,
                angles: list[Tensor | None]):
        cfg = self.cfg
        vs, vd = [], []
        cs = cd = None
        dark_of_group = [cfg.dark_of[g[0]] for g in cfg.groups]
        for p, c in enumerate(cfg.conditions):
            gs = c["groups"]
            if c["mode"] == "none":
                vs.append(self._group_var(S[:, p], gs[0], dark))
                if dark is not None and dark_of_group[gs[0]] >= 0:
                    cs = self._dark_var(dark, dark_of_group[gs[0]])
            elif c["mode"] == "pair":
                cross = 0.5 * D[:, p]
                v_par, v_cross = self._group_var(S[:, p] + cross, gs[0], dark), self._group_var(cross, gs[1], dark)
                vs.append(v_par + v_cross)
                vd.append(4.0 * v_cross)
                jp, jc = dark_of_group[gs[0]], dark_of_group[gs[1]]
                if dark is not None and jc >= 0:
                    cd = 4.0 * self._dark_var(dark, jc)
                    same = jp == jc
                    cs = torch.zeros_like(cd) if same else (
                        (self._dark_var(dark, jp) if jp >= 0 else 0.0) + self._dark_var(dark, jc))
            else:
                s, d = self._series(p, c, S[:, p], D[:, p], angles[p], dark)
                js = [dark_of_group[g] for g in gs]
                if dark is not None and js[0] >= 0:
                    if all(j == js[0] for j in js):
                        cd = 4.0 * self._dark_var(dark, js[0])
                        cs = torch.zeros_like(cd)
                    else:
                        d = d + 4.0 * sum(self._dark_var(dark, j) for j in js if j >= 0) / len(js)
                vs.append(s)
                vd.append(d)
        return torch.stack(vs, 1), (torch.stack(vd, 1) if vd else None), cs, cd

    def _series(self, p: int, c: dict, S: Tensor, D: Tensor, phi: Tensor, dark: Tensor | None):
        """:func:`~roughtorch.uncertainty.series_variances` of condition ``p``: ``(Var(S), Var(D))``."""
        th = [math.radians(a) for a in c["angles"]]
        a, b = 0.5 * (S + D), 0.5 * S
        xs = [a + b * torch.cos(2.0 * (t - phi)) for t in th]
        v = [self._group_var(x, g, dark) for x, g in zip(xs, c["groups"])]
        if p not in self._ops:  # max_min: the brightest and darkest predicted images
            pred, vv = torch.stack(xs), torch.stack(v)
            vmax = torch.gather(vv, 0, pred.argmax(0, keepdim=True))[0]
            vmin = torch.gather(vv, 0, pred.argmin(0, keepdim=True))[0]
            return vmax + vmin, 4.0 * vmin
        op = self._ops[p]
        c2, s2 = torch.cos(2.0 * phi), torch.sin(2.0 * phi)
        vs = vd = None
        for k in range(len(th)):
            ob = float(op[1, k]) * c2 + float(op[2, k]) * s2
            od = float(op[0, k]) - ob
            tk, uk = 4.0 * ob * ob * v[k], 4.0 * od * od * v[k]
            vs, vd = (tk, uk) if vs is None else (vs + tk, vd + uk)
        return vs, vd
