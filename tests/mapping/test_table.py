"""roughtorch.mapping.table: building tiny tables, save/load round trip, versions, the shipped tables,
model parameters and ``roughtorch lut``."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from roughtorch import mapping as M
from roughtorch.errors import RoughtorchError


def test_tiny_table_build_save_load(tmp_path):
    g = M.TableGrid(n_alpha=4, n_q=3, n_phi=3, n_theta=4, alpha_min=0.05, alpha_max=0.4)
    from roughtorch.sim import QuadratureRule

    tab = M.build_table("ward", grid=g, accuracy_points=20, rule=QuadratureRule(16, 24))
    assert tab.values.shape == (4, 3, 3, 4, 7) and np.isfinite(tab.values).all()
    assert set(tab.accuracy) >= {"alpha_rel_err_median", "normal_err_deg_median", "tangent_err_deg_median"}
    p = M.save_table(tab, tmp_path / "t.npz")
    back = M.load_table(p)
    np.testing.assert_array_equal(back.values, tab.values)
    assert back.model == "ward" and back.version == M.TABLE_VERSION and back.key() == tab.key()
    iso = M.build_table("blinn_phong", grid=g, accuracy_points=10, rule=QuadratureRule(16, 24))
    assert iso.isotropic and iso.values.shape == (4, 1, 1, 4, 7)
    assert iso.accuracy["alpha_rel_err_median"] < 0.05


def test_version_refused(tmp_path):
    g = M.TableGrid(n_alpha=2, n_q=2, n_phi=2, n_theta=2)
    from roughtorch.sim import QuadratureRule

    tab = M.build_table("ward", grid=g, accuracy_points=0, rule=QuadratureRule(8, 8))
    tab.version = 999
    p = M.save_table(tab, tmp_path / "old.npz")
    with pytest.raises(RoughtorchError):
        M.load_table(p)
    (tmp_path / "junk.npz").write_bytes(b"not a table")
    with pytest.raises(RoughtorchError):
        M.load_table(tmp_path / "junk.npz")


def test_shipped_tables_exist_small_and_accurate():
    for model in M.MAPPED_MODELS:
        p = M.shipped_table_path(model)
        assert p.is_file() and p.stat().st_size < 2_000_000
        acc = M.load_table(p).accuracy
        # pinned figures of the shipped files (README "Measured accuracy"): medians 0.09-0.23 %, p95 0.49-1.39 %
        assert acc["alpha_rel_err_median"] < 0.003 and acc["alpha_rel_err_p95"] < 0.015, (model, acc)


def test_model_parameters():
    a = torch.tensor([0.1])
    assert M.model_parameters("ward", a, a / 2)["alpha_v"].item() == pytest.approx(0.05)
    assert M.model_parameters("blinn_phong", a, a)["exponent"].item() == pytest.approx(198.0)
    assert M.model_parameters("ashikhmin_shirley", a, a / 2)["n_v"].item() == pytest.approx(798.0)
    with pytest.raises(RoughtorchError):
        M.model_parameters("phong", a, a)


def test_cli_lut(tmp_path, monkeypatch, capsys):
    import json

    from roughtorch.cli import main

    out = tmp_path / "bp.npz"
    monkeypatch.setenv("ROUGHTORCH_CACHE", str(tmp_path / "cache"))
    assert main(["lut", "--model", "blinn_phong", "--grid", "quick", "--accuracy-points", "5", "--out", str(out), "--cache"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["model"] == "blinn_phong" and len(rep["files"]) == 2 and "alpha_rel_err_median" in rep["accuracy"]
    assert M.load_table(out).isotropic
    assert (tmp_path / "cache" / "lut" / f"blinn_phong-continuous-v{M.TABLE_VERSION}.npz").is_file()
    assert main(["lut", "--model", "ward"]) == 2  # neither --out nor --cache


def test_save_table_is_atomic_with_unique_temp_names(tmp_path, monkeypatch):
    """save_table writes a uniquely named temporary file and renames it: nothing else is left behind, and a
    failed write leaves neither a partial table nor a temporary file."""
    import os

    from roughtorch.io import (
        atomic as A,  # the one atomic writer save_table goes through
    )

    g = M.TableGrid(n_alpha=2, n_q=2, n_phi=2, n_theta=2)
    tab = M.MappingTable("ward", g.axes(), np.zeros((2, 2, 2, 2, 7), np.float32))
    names = []
    real = os.replace
    monkeypatch.setattr(A.os, "replace", lambda a, b: names.append(os.path.basename(a)) or real(a, b))
    M.save_table(tab, tmp_path / "t.npz")
    M.save_table(tab, tmp_path / "t.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]
    assert len(set(names)) == 2 and all(n.startswith(".t.npz.") and n.endswith(".npz") for n in names)

    def boom(a, b):
        raise OSError("disk full")

    monkeypatch.setattr(A.os, "replace", boom)
    with pytest.raises(OSError):
        M.save_table(tab, tmp_path / "u.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]
    back = M.load_table(tmp_path / "t.npz")
    assert back.source == "file" and back.path == str(tmp_path / "t.npz") and back.inverse is None
