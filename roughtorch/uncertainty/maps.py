"""Capture-level uncertainty: ``uncertainty.exr`` tile by tile, and the Monte Carlo check of the propagation."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..estimator import Estimator
from ..statistics import luminance
from ..threads import map_in_workers
from .cone import cone_standard_errors, is_cone_estimator
from .olat import SeriesCovariance, olat_covariance
from .propagate import covariance_from_responses, output_names, standard_errors
from .variances import (
    GroupVariances,
    image_variance,
    pair_variances,
    response_variances,
)

__all__ = ["NOISY_ROUGHNESS_FRACTION", "TileVariances", "monte_carlo_spread", "monte_carlo_spread_series",
           "noisy_roughness", "uncertainty_maps"]

NOISY_ROUGHNESS_FRACTION = 0.1
"""A pixel whose roughness standard error exceeds this fraction of its roughness (either axis) is not a
confident mapping (``mapping_reason`` flag ``NOISY``): 10 %, about the accuracy the paper's Fig. 2 reports
for the estimator itself, so noise above it dominates the mapped parameters' error."""


def uncertainty_maps(capture, responses, estimator: Estimator, *, tile: int = 256,
                     device: torch.device | str = "cpu",
                     series: str = "lstsq") -> tuple[np.ndarray, tuple[str, ...], list[str]]:
    """``uncertainty.exr`` of a loaded capture: standard errors tile by tile, as :class:`~roughtorch.pipeline.TiledFit`.

    Args:
        capture: the :class:`~roughtorch.io.capture.Capture` (with a noise model; :func:`uncertainty_support`);
            one-light-at-a-time captures through :func:`~roughtorch.uncertainty.olat.olat_covariance`.
        responses: its loaded :class:`~roughtorch.io.responses.Responses`.
        estimator: the estimator of the fit (its method decides the channels).
        tile: tile edge in pixels; device: where the tiles are computed; series: the polarizer-series
            separation of the responses (:func:`~roughtorch.uncertainty.response_variances`).
    Returns:
        float32 ``(K, H, W)`` standard errors, their channel names (:func:`output_names`) and notes for the
        report.  Pixels outside the capture mask are 0 (the caller also zeroes masked pixels).

    Examples:
        >>> from roughtorch.estimator import Estimator
        >>> from roughtorch.uncertainty.examples import example_capture_responses
        >>> capture, responses = example_capture_responses()  # a 4x4 noisy SH_9 capture of pairs, loaded
        >>> se, names, notes = uncertainty_maps(capture, responses, Estimator(capture.pattern_set))
        >>> se.shape, names[:4], bool((se >= 0).all())
        ((7, 4, 4), ('sigma_u', 'sigma_v', 'specular_normal_deg', 'tangent_deg'), True)
    """
    cone = is_cone_estimator(estimator)
    if capture.olat:  # correlated responses: their covariance accumulated image by image (.olat); a cone's rows
        # are response-space rows, so it gets the responses' own covariance entries
        cov = olat_covariance(capture, responses, estimator, of="responses" if cone else "unknowns", series=series)
        notes = cov.notes
    else:  # the response variances tile by tile (below): per pixel, so no full-size variance arrays
        cov, tv = None, TileVariances(capture, responses, estimator, series)
        notes = tv.notes
    spec, diff = responses.specular, responses.diffuse
    H, W = spec.shape[2:]
    names = output_names(estimator.method, diff is not None and estimator.diffuse_solver is not None)
    out = np.zeros((len(names), H, W), np.float32)
    dev = torch.device(device)

    def t(a, r0, r1, c0, c1, lead=True):
        if a is None:
            return None
        x = np.ascontiguousarray(a[..., r0:r1, c0:c1])
        return torch.from_numpy(np.nan_to_num(x, nan=0.0))[None].to(dev)

    def one(box: tuple[int, int, int, int]) -> None:
        r0, r1, c0, c1 = box
        if responses.mask is not None and not responses.mask[r0:r1, c0:c1].any():
            return
        v = torch.arange(r0, r1, dtype=torch.float64)
        u = torch.arange(c0, c1, dtype=torch.float64)
        uv = torch.stack([u[None, :].expand(r1 - r0, -1), v[:, None].expand(-1, c1 - c0)], -1)
        view = capture.camera.pixel_to_view(uv).to(torch.float32).permute(2, 0, 1)[None].to(dev)
        if cov is not None and cone:
            se = cone_standard_errors(estimator, t(spec, *box), t(diff, *box), view, None,
                                      response_covariance=(t(cov.specular, *box), t(cov.diffuse, *box)))
        elif cov is not None:
            se = standard_errors(estimator, t(spec, *box), t(diff, *box), view, None,
                                 covariance=(t(cov.specular, *box), t(cov.diffuse, *box)))
        else:  # independent responses; a cone estimator: its diffuse fit and truncation correction (.cone)
            se = _errors_of(estimator)(estimator, t(spec, *box), t(diff, *box), view, *tv.tensors(*box, dev))
        for i, k in enumerate(names):
            out[i, r0:r1, c0:c1] = se[k][0, 0].cpu().numpy()

    # CPU: the tiles on the single-threaded workers of roughtorch.threads, one per core, as TiledFit's (a
    # 256² tile is one block of the standard errors, which would otherwise run on this thread alone); the
    # first tile alone (a compiled block compiles once).  Other devices: tiles in order.
    threads = torch.get_num_threads() if dev.type == "cpu" else 1
    tiles = [(r0, min(H, r0 + tile), c0, min(W, c0 + tile)) for r0 in range(0, H, tile) for c0 in range(0, W, tile)]
    with torch.no_grad():
        map_in_workers(one, tiles[:1], threads)
        map_in_workers(one, tiles[1:], threads)
    if responses.mask is not None:
        out *= responses.mask[None]
    return out, names, notes


class TileVariances:
    """The response variances of a capture tile by tile, for :class:`~roughtorch.pipeline.TiledFit`'s tiles
    that compute the maps and their standard errors in one chain (:func:`.propagate.estimate_with_errors`).

    ``tv(r0, r1, c0, c1)`` is :func:`response_variances` of that window (the dark frames read once, on
    construction, with the report's ``notes``), :meth:`tensors` the same as the ``var_*`` and ``common_*``
    arguments of the standard errors; ``names`` the channels of ``uncertainty.exr``
    (:func:`output_names`).  For captures of
    independent responses and a plain :class:`~roughtorch.estimator.Estimator` (:meth:`supports`); others
    (one light at a time, coverage cones) go through :func:`uncertainty_maps` after the fit.

    Example:
        >>> from roughtorch.uncertainty.examples import example_capture_responses
        >>> capture, responses = example_capture_responses()  # a 4x4 noisy SH_9 capture of pairs, loaded
        >>> est = Estimator(capture.pattern_set)
        >>> tv = TileVariances(capture, responses, est)
        >>> TileVariances.supports(capture, est), tv(0, 2, 0, 4).specular.shape, tv.names[:2]
        (True, (9, 3, 2, 4), ('sigma_u', 'sigma_v'))
        >>> tv.tensors(0, 2, 0, 4, torch.device("cpu"))[0].shape  # var_specular of the window, batch-first
        torch.Size([1, 9, 3, 2, 4])
    """

    def __init__(self, capture, responses, estimator: Estimator, series: str = "lstsq") -> None:
        self.capture, self.responses, self.series = capture, responses, series
        self.groups = GroupVariances(capture, responses.specular.shape[1])
        # the notes depend on the capture only: those of a one-pixel window (which also reads the dark frames)
        self.notes = response_variances(capture, responses, series, window=(0, 1, 0, 1), groups=self.groups).notes
        self.names = output_names(estimator.method, responses.diffuse is not None
                                  and estimator.diffuse_solver is not None)

    @staticmethod
    def supports(capture, estimator) -> bool:
        """Whether the capture's errors can be computed with the maps' tiles (class docstring)."""
        from .variances import uncertainty_support

        return (isinstance(estimator, Estimator) and not is_cone_estimator(estimator) and not capture.olat
                and uncertainty_support(capture) is None)

    def __call__(self, r0: int, r1: int, c0: int, c1: int):
        return response_variances(self.capture, self.responses, self.series, window=(r0, r1, c0, c1),
                                  groups=self.groups)

    def tensors(self, r0: int, r1: int, c0: int, c1: int, device: torch.device) -> tuple[Tensor | None, ...]:
        """``(var_specular, var_diffuse, common_specular, common_diffuse)`` of the window as ``(1, ...)``
        tensors on ``device`` (None where the capture has none), for :func:`.propagate.standard_errors`
        and :func:`.propagate.estimate_with_errors`."""
        rv = self(r0, r1, c0, c1)
        return tuple(None if a is None else torch.from_numpy(np.ascontiguousarray(a))[None].to(device)
                     for a in (rv.specular, rv.diffuse, rv.common_specular, rv.common_diffuse))


def _errors_of(estimator):
    """The standard-error function of an estimator: :func:`.cone.cone_standard_errors` for a cone estimator."""
    return cone_standard_errors if is_cone_estimator(estimator) else standard_errors


def monte_carlo_spread(estimator, parallel: Tensor, cross: Tensor, view: Tensor, mask: Tensor, noise,
                       seeds: int, generator: torch.Generator,
                       mixing: Tensor | None = None, per_draw: bool = False) -> tuple[dict, dict, Tensor]:
    """Predicted and empirical standard errors of a cross/parallel pair capture, for checking the propagation.

    ``seeds`` noisy copies of the noise-free ``parallel`` and ``cross`` images ``(1, P, C, H, W)`` are drawn
    with ``noise`` (a :class:`roughtorch.sim.CameraNoise`) and fitted with ``estimator``.  With ``mixing``
    ``W (P, L)`` the images are ``(1, L, C, H, W)`` one-light-at-a-time images and the responses are
    synthesized from the noisy ones, ``S_p = sum_l W_pl (par_l - cross_l)``, ``D_p = 2 sum_l W_pl cross_l``
    (as :mod:`roughtorch.io.responses` does; the prediction is :func:`standard_errors` with ``mixing``).  A
    :class:`~roughtorch.cone_fit.ConeEstimator` is predicted by :func:`~.cone.cone_standard_errors` (with or
    without ``mixing``).  Returns
    ``(predicted, empirical, valid)``: per channel (``sigma_u``, ``sigma_v``, ``specular_normal_deg``,
    ``diffuse_normal_deg``, ``specular_albedo``, ``diffuse_albedo``) the RMS over seeds of
    :func:`standard_errors` and the spread over seeds of the fitted maps (``(H, W)`` each), and the pixels
    valid in every seed (and in ``mask``).  ``per_draw=True``: each channel's predictions of every draw,
    ``(seeds, H, W)``, instead of their RMS (for other summaries: where first order breaks down, a few draws
    predict very large errors and dominate the RMS; ``scripts/uncertainty_mc.py`` reports the median too).

    Examples:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> est, spec, view = example_lobe()  # SH_9; sigma_u = 0.2, sigma_v = 0.1 at normal view; (1, 9, 3, 2, 2)
        >>> from roughtorch.sim import CameraNoise
        >>> par, cross = spec.float() + 0.1, torch.full((1, 9, 3, 2, 2), 0.1)  # specular = par - cross
        >>> mask = torch.ones(1, 1, 2, 2)
        >>> pred, emp, valid = monte_carlo_spread(est, par, cross, view.float(), mask, CameraNoise(bits=None), 4,
        ...                                       torch.Generator().manual_seed(0))
        >>> sorted(pred) == sorted(emp), pred["sigma_u"].shape, valid.shape
        (True, torch.Size([2, 2]), torch.Size([2, 2]))
    """
    from ..sim import apply_noise

    blk = noise.capture_block()
    maps, pred = [], []
    for _ in range(seeds):
        par, cr = apply_noise(parallel, noise, 1.0, generator), apply_noise(cross, noise, 1.0, generator)
        S, D = par - cr, 2 * cr
        if mixing is not None:
            S, D = (torch.einsum("pl,blchw->bpchw", mixing.to(S), t) for t in (S, D))
        maps.append(estimator(S, D, view, mask))
        vs, vd, _ = pair_variances(image_variance(par, blk["shot"], blk["read"]),
                                   image_variance(cr, blk["shot"], blk["read"]))
        pred.append(_errors_of(estimator)(estimator, S, D, view, vs, vd, mixing=mixing))
    return _spread(maps, pred, mask, per_draw)


def monte_carlo_spread_series(estimator, images: Tensor, angles_deg, mixing: Tensor, view: Tensor, mask: Tensor,
                              noise, seeds: int, generator: torch.Generator, series: str = "lstsq",
                              per_draw: bool = False) -> tuple[dict, dict, Tensor]:
    """:func:`monte_carlo_spread` of a one-light-at-a-time polarizer-series capture.

    ``images (L, K, C, H, W)``: the noise-free image of every LED ``l`` at every polarizer angle ``k``
    (``angles_deg``).  Each draw adds ``noise`` to every image, synthesizes the series ``z_pk = sum_l W_pl
    I_lk`` (``mixing W (P, L)``) and separates it per pattern (``series``: ``lstsq`` or ``max_min``), as
    :mod:`roughtorch.io.responses` does; the prediction is :class:`~.olat.SeriesCovariance` at the draw's
    image variances and separation, then :func:`standard_errors` (a cone estimator:
    :func:`~.cone.cone_standard_errors` with the response entries).  Returns what :func:`monte_carlo_spread`
    returns.

    Example:
        >>> from roughtorch.uncertainty.examples import example_lobe
        >>> from roughtorch.sim import CameraNoise
        >>> est, spec, view = example_lobe()  # SH_9 responses (1, 9, 3, 2, 2); here 9 "LEDs", W = I
        >>> th = torch.deg2rad(torch.tensor([0.0, 45.0, 90.0, 135.0])).reshape(1, 4, 1, 1, 1)
        >>> images = 0.1 + spec[0][:, None].float() * (1 + torch.cos(2 * th)) / 2  # polarized along 0 deg
        >>> pred, emp, valid = monte_carlo_spread_series(est, images, [0, 45, 90, 135], torch.eye(9), view.float(),
        ...                                              torch.ones(1, 1, 2, 2), CameraNoise(bits=None), 4,
        ...                                              torch.Generator().manual_seed(0))
        >>> sorted(pred) == sorted(emp), pred["sigma_u"].shape
        (True, torch.Size([2, 2]))
    """
    from ..separation import PolarizerSeriesFit, separate_max_min
    from ..sim import apply_noise

    L, K, C, H, W = images.shape
    blk = noise.capture_block()
    Wm = mixing.to(images)
    fit = PolarizerSeriesFit(angles_deg) if series == "lstsq" else None
    rad = torch.deg2rad(torch.as_tensor([float(a) for a in angles_deg], dtype=images.dtype))
    cone = is_cone_estimator(estimator)
    maps, pred = [], []
    for _ in range(seeds):
        x = apply_noise(images, noise, 1.0, generator)
        z = torch.einsum("pl,lkchw->pkchw", Wm, x)
        if fit is not None:
            sep = fit(z)
            S, D, phi = sep["specular"], sep["diffuse"], sep["angle"]
        else:
            S, D = separate_max_min(z)
            phi = rad[z.argmax(1)]
        maps.append(estimator(S[None], D[None], view, mask))
        flat = lambda t: t.reshape(t.shape[0], C, H * W).numpy()
        acc = SeriesCovariance(mixing.double().numpy(), angles_deg, series, flat(S), flat(D), flat(phi))
        var = image_variance(x, blk["shot"], blk["read"])
        for k in range(K):
            acc.add(k, slice(0, L), flat(var[:, k]))
            acc.close(k)
        rs, rd = (torch.from_numpy(r)[None] for r in acc.result())
        if cone:
            se = cone_standard_errors(estimator, S[None], D[None], view, None,
                                      response_covariance=tuple(r.reshape(1, -1, H, W) for r in (rs, rd)))
        else:
            cov = (covariance_from_responses(estimator, rs), covariance_from_responses(estimator, rd, diffuse=True))
            se = standard_errors(estimator, S[None], D[None], view, None,
                                 covariance=tuple(c.reshape(1, -1, H, W) for c in cov))
        pred.append(se)
    return _spread(maps, pred, mask, per_draw)


def _spread(maps: list[dict], pred: list[dict], mask: Tensor, per_draw: bool) -> tuple[dict, dict, Tensor]:
    """The Monte Carlo summary of :func:`monte_carlo_spread`: each draw's fitted ``maps`` and predicted
    standard errors ``pred`` -> ``(predicted, empirical, valid)``."""
    valid = torch.stack([m["mask"][0, 0] > 0 for m in maps]).all(0) & (mask[0, 0] > 0)

    def stack(f):
        return torch.stack([f(m) for m in maps])

    emp = {"sigma_u": stack(lambda m: m["roughness"][0, 0]).std(0),
           "sigma_v": stack(lambda m: m["roughness"][0, 1]).std(0)}
    for key in ("specular_normal", "diffuse_normal"):
        n = stack(lambda m, key=key: m[key][0])
        mean = torch.nn.functional.normalize(n.mean(0), dim=0)
        emp[key + "_deg"] = torch.rad2deg(torch.acos((n * mean).sum(1).clamp(-1, 1)).pow(2).mean(0).sqrt())
    for key in ("specular_albedo", "diffuse_albedo"):
        a = stack(lambda m, key=key: luminance(m[key][0], 0))
        emp[key] = a.std(0) / a.mean(0)
    draws = {k: torch.stack([q[k][0, 0] for q in pred]) for k in emp}
    predicted = draws if per_draw else {k: d.pow(2).mean(0).sqrt() for k, d in draws.items()}
    return predicted, emp, valid


def noisy_roughness(uncertainty: np.ndarray, names, roughness: np.ndarray,
                    fraction: float = NOISY_ROUGHNESS_FRACTION) -> np.ndarray:
    """``(H, W)`` bool: ``sigma_u`` / ``sigma_v`` standard error above ``fraction`` of the roughness.

    Args:
        uncertainty: ``(K, H, W)`` the ``uncertainty.exr`` channels ``names`` (:func:`uncertainty_maps`).
        roughness: ``(2, H, W)`` the ``roughness`` map (``sigma_u``, ``sigma_v``).

    Examples:
        >>> unc = np.array([[[0.01, 0.05]], [[0.01, 0.01]]])  # (K=2, H=1, W=2): sigma_u, sigma_v errors
        >>> noisy_roughness(unc, ("sigma_u", "sigma_v"), np.full((2, 1, 2), 0.2)).tolist()  # 0.05 > 10 % of 0.2
        [[False, True]]
    """
    names = tuple(names)
    out = np.zeros(roughness.shape[1:], bool)
    for i, key in enumerate(("sigma_u", "sigma_v")):
        se = uncertainty[names.index(key)]
        out |= se > fraction * np.maximum(roughness[i], 0.0)
    return out
