"""One-light-at-a-time captures: the exact covariance of the synthesized responses' unknowns.

Every synthesized condition is a fixed linear combination of the LED images, ``z_k = sum_l W_kl I_l``
(:func:`roughtorch.io.responses.synthesis_weights`), so with independent LED images of variances
``var_l`` the responses' covariance is ``W diag(var) W^T`` -- correlated across conditions -- and the
unknowns' is ``(A+ W) diag(var) (A+ W)^T``.  ``G = A+ W`` is formed once in float64
(:func:`~roughtorch.uncertainty.propagate.covariance_operators`); the 45 luminance covariance entries of
every pixel are then one matrix product of the fixed ``(45, L C)`` rows ``G_i G_j w_c^2`` with the LED
images' ``(L C, H W)`` variances, accumulated over chunks of LEDs, so neither the ``L`` variance images nor
a ``(P, P)`` covariance per pixel is ever held.  The variances of the LED images come from the capture's
noise model at the merged (HDR, dark-subtracted) values, which needs the images once more: the responses
keep only their sums.

Under a coverage cone the estimator's diffuse fit and truncation correction are linearised as response-space
rows (:mod:`.cone`), so ``of="responses"`` accumulates the synthesized (luminance) responses' own covariance
entries instead, ``P (P + 1) / 2`` per pixel and polarization (28 for the limited set).

Polarization: a cross/parallel pair gives each LED the sources ``s_l = par_l - cross_l`` and
``d_l = 2 cross_l`` (``Var = v_par + v_cross`` and ``4 v_cross``); ``none`` gives ``s_l`` only.  A
polarizer series separates the synthesized responses non-linearly and is not propagated
(:func:`~roughtorch.uncertainty.uncertainty_support`).  A dark frame, subtracted from every LED image,
is a common term of direction ``W 1``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import RoughtorchError
from .propagate import covariance_operators, response_covariance_operators
from .variances import GroupVariances, uncertainty_support

__all__ = ["OlatCovariance", "olat_covariance"]

_CHUNK = 8
"""LED images whose variances are stacked for one matrix product (memory: ``_CHUNK * C * H * W`` floats)."""


@dataclass
class OlatCovariance:
    """The unknowns' covariance entries of an OLAT capture (float32 numpy, layout of
    :func:`~roughtorch.uncertainty.propagate.covariance_operators`).

    Attributes:
        specular: ``(E, H, W)``: the 45 luminance entries of the moment unknowns (4 x 45 for the ``limited``
            method's sub-solves), then ``Var(M0)``; diffuse: ``(10, H, W)`` entries of the diffuse
            ``(M1, M0)`` or None (:func:`olat_covariance` ``of="responses"``: the luminance responses'
            ``P (P + 1) / 2`` entries, each).
        notes: approximations used, for the report.

    Examples:
        >>> cov = OlatCovariance(np.zeros((46, 2, 3), np.float32), None)
        >>> cov.specular.shape, cov.diffuse, cov.notes
        ((46, 2, 3), None, [])
    """

    specular: np.ndarray
    diffuse: np.ndarray | None
    notes: list[str] = field(default_factory=list)


# long: one pass over the LEDs' merged groups with the chunked matrix products; docstring with an Example
def olat_covariance(capture, responses, estimator, *, chunk: int = _CHUNK, of: str = "unknowns") -> OlatCovariance:
    """Covariance entries of the unknowns of an OLAT capture's synthesized responses (module docstring).

    Args:
        capture: a one-light-at-a-time :class:`~roughtorch.io.capture.Capture` with a noise model.
        responses: its :class:`~roughtorch.io.responses.Responses` (for the channels and pattern set).
        estimator: the estimator of the fit (its operators, method and diffuse solver).
        chunk: LED images per matrix product.
        of: ``"unknowns"``: the unknowns' entries (``specular (E, H, W)``, ``diffuse (10, H, W)``);
            ``"responses"``: the luminance synthesized responses' own entries ``(P (P + 1) / 2, H, W)`` each
            (:func:`~roughtorch.uncertainty.propagate.response_covariance_operators`), which a cone estimator's
            response-space rows need (:func:`~roughtorch.uncertainty.cone.cone_standard_errors`).

    Raises:
        RoughtorchError: :func:`uncertainty_support` refuses the capture, or it is not OLAT.

    Examples:
        >>> import tempfile
        >>> from roughtorch.calib.leds import geodesic_layout
        >>> from roughtorch.estimator import Estimator
        >>> from roughtorch.io.capture import load_capture
        >>> from roughtorch.io.responses import load_responses
        >>> from roughtorch.patterns import LEDEmitter
        >>> from roughtorch.sim import CameraNoise, QuadratureRule, plane_scene, simulate_capture
        >>> from roughtorch.sim.capture_writer import write_capture
        >>> lay = geodesic_layout(40)
        >>> sim = simulate_capture(plane_scene(2), emitter=LEDEmitter(lay.directions, lay.weights), olat=True,
        ...                        noise=CameraNoise(), rule=QuadratureRule(8, 16))
        >>> capture = load_capture(write_capture(sim, tempfile.mkdtemp(), ground_truth=False))
        >>> cov = olat_covariance(capture, load_responses(capture), Estimator(capture.pattern_set))
        >>> cov.specular.shape, cov.diffuse.shape  # 45 entries + Var(M0); 10 diffuse entries
        ((46, 2, 2), (10, 2, 2))
    """
    from ..io.responses import merged_groups, synthesis_weights

    why = uncertainty_support(capture)
    if why is not None:
        raise RoughtorchError(why)
    if not capture.olat:
        raise RoughtorchError("olat_covariance: not a one-light-at-a-time capture (use response_variances)")
    C = responses.specular.shape[1]
    H, W = capture.height, capture.width
    mixing = torch.from_numpy(synthesis_weights(capture, responses.patterns))  # (P, L) float64
    with_diffuse = responses.diffuse is not None
    if of == "responses":
        r = response_covariance_operators(mixing.shape[0], C, mixing)
        ops = {"specular": r["rows"], "specular_common": r["common"],
               "diffuse": r["rows"] if with_diffuse else None, "diffuse_common": r["common"]}
    elif of == "unknowns":
        ops = covariance_operators(estimator, C, mixing, with_diffuse)
    else:
        raise ValueError(f"olat_covariance: of must be 'unknowns' or 'responses', got {of!r}")
    rows_s = ops["specular"].to(torch.float32).numpy()  # (E, L C)
    rows_d = None if ops["diffuse"] is None else ops["diffuse"].to(torch.float32).numpy()
    cov_s = np.zeros((rows_s.shape[0], H * W), np.float32)
    cov_d = None if rows_d is None else np.zeros((rows_d.shape[0], H * W), np.float32)
    gv = GroupVariances(capture, C)
    common_s = common_d = None
    conds = capture.conditions
    for l0 in range(0, len(conds), chunk):
        part = conds[l0:l0 + chunk]
        vs = np.empty((len(part), C, H * W), np.float32)
        vd = None if cov_d is None else np.empty_like(vs)
        for i, (cond, merged) in enumerate(merged_groups(capture, part)):
            if cond.mode == "none":
                v, d = gv.group(merged[0], cond.groups[0])
                vs[i] = v.reshape(C, -1)
                if d is not None:
                    common_s = d[1][1]
            else:  # pair: groups are (parallel, cross)
                (v_par, d_par), (v_cross, d_cross) = (gv.group(x, g) for x, g in zip(merged, cond.groups))
                vs[i] = (v_par + v_cross).reshape(C, -1)
                if vd is not None:
                    vd[i] = (4.0 * v_cross).reshape(C, -1)
                if d_cross is not None:
                    common_d = 4.0 * d_cross[1][1]
                    same = d_par is not None and d_par[0] == d_cross[0]
                    common_s = np.zeros_like(d_cross[1][1]) if same else d_par[1][1] + d_cross[1][1]
            del merged
        cols = slice(l0 * C, (l0 + len(part)) * C)
        cov_s += rows_s[:, cols] @ vs.reshape(-1, H * W)
        if cov_d is not None:
            cov_d += rows_d[:, cols] @ vd.reshape(-1, H * W)
    notes = [("one-light-at-a-time: the synthesized responses' covariance W diag(var) W^T (correlated across "
              "conditions) propagated exactly through " + ("(A+ W)" if of == "unknowns" else
                                                           "the coverage cone's response-space rows") +
              "; LED images independent, read a second time for their variances")]
    if common_s is not None:
        cov_s += ops["specular_common"].to(torch.float32).numpy() @ np.ascontiguousarray(common_s).reshape(C, -1)
        notes.append("dark frame noise propagated as a common-mode term of every LED image")
    if cov_d is not None and common_d is not None:
        cov_d += ops["diffuse_common"].to(torch.float32).numpy() @ np.ascontiguousarray(common_d).reshape(C, -1)
    shape = lambda a: None if a is None else a.reshape(-1, H, W)
    return OlatCovariance(shape(cov_s), shape(cov_d), notes)
