"""Look-up table data: grid, table record, model-parameter convention, persistence and cache paths.

A :class:`MappingTable` holds the *forward* map of one BRDF model and one emitter on a 4-D grid
(``log a_u`` x ``q = (a_v/a_u)^2`` x tangent angle ``phi`` x view angle ``theta``); its columns are listed in
:data:`COLUMNS` (see ``roughtorch.mapping`` for the measured frame they live in).  Tables are versioned
(:data:`TABLE_VERSION`), written as ``.npz`` and cached in ``$ROUGHTORCH_CACHE`` or ``~/.cache/roughtorch``.

References:
    Ghosh et al. 2009, "Estimating specular roughness and anisotropy from second order spherical gradient
    illumination", §5.2 (mapping to a model by a look-up table).
    Walter et al. 2007, "Microfacet models for refraction through rough surfaces" (exponent = 2/alpha^2 - 2).
"""
from __future__ import annotations

import enum
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .._checks import validate_choice
from ..errors import RoughtorchError
from ..io.atomic import atomic_file

__all__ = [
    "COLUMNS",
    "ISOTROPIC_MODELS",
    "MAPPED_MODELS",
    "MAPPING_REASON_TEXT",
    "SCALE_NAMES",
    "TABLE_VERSION",
    "MappingReason",
    "MappingTable",
    "TableGrid",
    "cache_dir",
    "cache_path",
    "check_model",
    "layout_hash",
    "load_table",
    "model_parameters",
    "save_table",
    "shipped_table_path",
]

TABLE_VERSION = 1
MAPPED_MODELS = ("ward", "beckmann", "ggx", "blinn_phong", "ashikhmin_shirley")
ISOTROPIC_MODELS = frozenset({"blinn_phong"})
SCALE_NAMES = {"ward": "rho_s", "beckmann": "rho_s", "ggx": "rho_s", "blinn_phong": "rho_s",
               "ashikhmin_shirley": "Rs"}
"""Name of each model's specular scale: the constant the unit-scale BRDF of :mod:`roughtorch.brdf` is
multiplied by (every model there has its scale outside; Ashikhmin-Shirley's ``Rs`` with ``F = 1``)."""

COLUMNS = ("c_pp", "c_ps", "c_ss", "ns_p", "ns_s", "albedo", "spread")
"""Table columns: measured covariance and specular-normal offset (divided by ``a_u^2``), the lobe's
directional albedo ``M0`` at unit scale, and (stage tables) the orientation spread of ``log sigma_v``."""

_DATA = Path(__file__).resolve().parent.parent / "data"


class MappingReason(enum.IntFlag):
    """Bit flags of the ``mapping_reason`` map.

    Examples:
        >>> [f.name for f in MappingReason if f & 9]  # a mapping_reason value of 9
        ['INPUT_MASKED', 'UNRESOLVED_BY_LAYOUT']
        >>> MAPPING_REASON_TEXT[MappingReason.OUT_OF_TABLE].split(" (")[0]
        'solution outside the table'
    """

    INPUT_MASKED = 1
    OUT_OF_TABLE = 2
    NOT_CONVERGED = 4
    UNRESOLVED_BY_LAYOUT = 8
    NO_TANGENT = 16
    NOISY = 32


MAPPING_REASON_TEXT = {
    MappingReason.INPUT_MASKED: "masked by the estimator (see reason)",
    MappingReason.OUT_OF_TABLE: "solution outside the table (roughness, anisotropy or view angle range)",
    MappingReason.NOT_CONVERGED: "inversion residual above tolerance (inconsistent statistics)",
    MappingReason.UNRESOLVED_BY_LAYOUT: "lobe narrower than the LED layout resolves (stage bias not correctable)",
    MappingReason.NO_TANGENT: "no tangent measured: isotropic inversion (mean variance)",
    MappingReason.NOISY: "roughness standard error above the stated fraction of the roughness (uncertainty.exr)",
}


@dataclass(frozen=True)
class TableGrid:
    """Axes of a table: ``alpha`` (log-spaced, ``n_alpha`` from ``alpha_min`` to ``alpha_max``), ``q`` =
    ``(a_v / a_u)^2`` (``n_q`` uniform from ``q_min`` to 1; 1 node for isotropic models), ``phi``
    (``n_phi`` uniform on ``[0, pi/2]``), ``theta`` (``n_theta`` uniform on ``[0, theta_max]``).

    Examples:
        >>> g = TableGrid(n_alpha=3, n_q=2, n_phi=2, n_theta=2)
        >>> [len(a) for a in g.axes()], [len(a) for a in g.axes(isotropic=True)]
        ([3, 2, 2, 2], [3, 1, 1, 2])
    """

    alpha_min: float = 0.02
    alpha_max: float = 0.6
    n_alpha: int = 14
    q_min: float = 0.04
    n_q: int = 9
    n_phi: int = 13
    theta_max_deg: float = 80.0
    n_theta: int = 17

    def axes(self, isotropic: bool = False) -> list[np.ndarray]:
        """The 4 float64 axes (log a_u, q, phi, theta)."""
        la = np.linspace(math.log(self.alpha_min), math.log(self.alpha_max), self.n_alpha)
        q = np.ones(1) if isotropic else np.linspace(self.q_min, 1.0, self.n_q)
        ph = np.zeros(1) if isotropic else np.linspace(0.0, math.pi / 2, self.n_phi)
        th = np.linspace(0.0, math.radians(self.theta_max_deg), self.n_theta)
        return [la, q, ph, th]


@dataclass(eq=False)
class MappingTable:
    """A forward table (:data:`COLUMNS`) with its metadata.

    Attributes:
        model: BRDF model name.
        axes: 4 float64 arrays (log a_u, q, phi, theta).
        values: ``(Na, Nq, Np, Nt, 7)`` float32 table.
        emitter: ``"continuous"`` or ``"leds"``.
        layout: hash of the LED layout ('' for continuous).
        sigma_floor: measured sigma below which a stage does not resolve the lobe (0 for continuous).
        accuracy: round-trip report (dict).
        version: :data:`TABLE_VERSION` at build time.
        source: where this process got the table (``"given"``, ``"shipped"``, ``"cache"``, ``"built"``…);
            for reports, not written to the file.
        path: the file it was read from or cached to (``None``: in memory only); not written.
        inverse: the resampled inverse table once built (``roughtorch.mapping.invert.inverse_table``);
            a memo, not written.

    Examples:
        >>> axes = TableGrid(n_alpha=2, n_q=2, n_phi=2, n_theta=2).axes()
        >>> table = MappingTable("ward", axes, np.zeros((2, 2, 2, 2, 7), np.float32))
        >>> table.key() == f"ward-continuous-none-v{TABLE_VERSION}", table.isotropic
        (True, False)
    """

    model: str
    axes: list[np.ndarray]
    values: np.ndarray
    emitter: str = "continuous"
    layout: str = ""
    sigma_floor: float = 0.0
    accuracy: dict = field(default_factory=dict)
    version: int = TABLE_VERSION
    source: str = "given"
    path: str | None = None
    inverse: MappingTable | None = field(default=None, repr=False)

    @property
    def isotropic(self) -> bool:
        """True for a table with one ``q`` node (isotropic model)."""
        return len(self.axes[1]) == 1

    def key(self) -> str:
        """Identity of the table: model, emitter, layout hash and version."""
        return f"{self.model}-{self.emitter}-{self.layout or 'none'}-v{self.version}"


def check_model(model: str) -> None:
    """Raise :class:`~roughtorch.errors.ChoiceError` unless ``model`` is one of :data:`MAPPED_MODELS`.

    Examples:
        >>> check_model("ggx")  # passes
        >>> check_model("lambert")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ChoiceError: model: expected one of 'ward', 'beckmann', ..., got 'lambert'
    """
    validate_choice(model, MAPPED_MODELS, "model")


def model_parameters(model: str, a_u: torch.Tensor, a_v: torch.Tensor) -> dict[str, torch.Tensor]:
    """The model's parameters (``MODELS[model].params`` names) from the equivalent roughness pair.

    Ward/Beckmann/GGX: ``alpha_u, alpha_v``; Blinn-Phong and Ashikhmin-Shirley: exponents
    ``2 / a^2 - 2`` (Walter et al. 2007).

    Example:
        >>> import torch
        >>> model_parameters("blinn_phong", torch.tensor([0.5]), torch.tensor([0.5]))["exponent"]
        tensor([6.])
    """
    check_model(model)
    if model in ("ward", "beckmann", "ggx"):
        return {"alpha_u": a_u, "alpha_v": a_v}
    if model == "blinn_phong":
        return {"exponent": 2.0 / (a_u * a_u) - 2.0}
    return {"n_u": 2.0 / (a_u * a_u) - 2.0, "n_v": 2.0 / (a_v * a_v) - 2.0}


def layout_hash(directions: torch.Tensor, weights: torch.Tensor) -> str:
    """A short stable hash of an LED layout (rounded to 1e-9).

    Examples:
        >>> d, w = torch.eye(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
        >>> h = layout_hash(d, w)
        >>> len(h), h == layout_hash(d + 1e-12, w), h == layout_hash(d, 2 * w)
        (16, True, False)
    """
    a = np.round(np.concatenate([np.asarray(directions, np.float64).ravel(), np.asarray(weights, np.float64).ravel()]), 9)
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------ persistence
def save_table(table: MappingTable, path) -> Path:
    """Write a table as ``.npz`` atomically (:func:`roughtorch.io.atomic.atomic_file`: a unique temporary
    name, fsync, rename, so concurrent savers do not collide); returns the path.

    Examples:
        >>> import tempfile
        >>> axes = TableGrid(n_alpha=2, n_q=2, n_phi=2, n_theta=2).axes()
        >>> table = MappingTable("ward", axes, np.zeros((2, 2, 2, 2, 7), np.float32))
        >>> path = save_table(table, Path(tempfile.mkdtemp()) / "ward.npz")
        >>> path.name, load_table(path).key() == table.key()
        ('ward.npz', True)
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"model": table.model, "emitter": table.emitter, "layout": table.layout, "version": table.version,
            "sigma_floor": table.sigma_floor, "accuracy": table.accuracy}
    with atomic_file(p, suffix=".npz") as tmp:
        np.savez_compressed(tmp, values=table.values, a0=table.axes[0], a1=table.axes[1], a2=table.axes[2],
                            a3=table.axes[3], meta=np.array(json.dumps(meta)))
    return p


def load_table(path) -> MappingTable:
    """Read a table written by :func:`save_table`; refuses other versions and other files.

    Examples:
        >>> import tempfile
        >>> axes = TableGrid(n_alpha=2, n_q=2, n_phi=2, n_theta=2).axes()
        >>> table = MappingTable("ward", axes, np.zeros((2, 2, 2, 2, 7), np.float32))
        >>> back = load_table(save_table(table, Path(tempfile.mkdtemp()) / "ward.npz"))
        >>> back.source, back.values.shape, bool((back.values == table.values).all())
        ('file', (2, 2, 2, 2, 7), True)
    """
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        axes = [z[f"a{i}"] for i in range(4)]
        values = z["values"]
    except (OSError, KeyError, ValueError) as err:
        raise RoughtorchError(f"{p}: not a roughtorch look-up table ({err})") from None
    if meta.get("version") != TABLE_VERSION:
        raise RoughtorchError(f"{p}: table version {meta.get('version')}, expected {TABLE_VERSION}: rebuild with roughtorch lut")
    return MappingTable(meta["model"], axes, values, meta["emitter"], meta["layout"], float(meta["sigma_floor"]),
                        meta.get("accuracy", {}), meta["version"], source="file", path=str(p))


def shipped_table_path(model: str) -> Path:
    """The continuous-emitter table shipped in ``roughtorch/data/lut_<model>.npz``.

    Examples:
        >>> shipped_table_path("ward").name, shipped_table_path("ward").is_file()
        ('lut_ward.npz', True)
    """
    return _DATA / f"lut_{model}.npz"


def cache_dir() -> Path:
    """The cache folder: ``$ROUGHTORCH_CACHE`` or ``~/.cache/roughtorch``.

    Examples:
        >>> os.environ["ROUGHTORCH_CACHE"], old = "/tmp/rt-cache", os.environ.get("ROUGHTORCH_CACHE")
        >>> str(cache_dir())
        '/tmp/rt-cache'
        >>> _ = os.environ.pop("ROUGHTORCH_CACHE") if old is None else os.environ.update(ROUGHTORCH_CACHE=old)
    """
    env = os.environ.get("ROUGHTORCH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "roughtorch"


def cache_path(model: str, layout: str = "") -> Path:
    """Where the cached table of ``model`` for an LED layout hash (``''``: continuous) lives.

    Examples:
        >>> cache_path("ward").name == f"ward-continuous-v{TABLE_VERSION}.npz", cache_path("ggx", "43cf8647").parent.name
        (True, 'lut')
    """
    return cache_dir() / "lut" / f"{model}-{layout or 'continuous'}-v{TABLE_VERSION}.npz"
