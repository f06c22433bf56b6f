"""The simulator's moments satisfy tr M2 = M0, which the 9-unknown moment solve relies on."""

from roughtorch.estimator import Estimator
from roughtorch.patterns import SH_9
from roughtorch.sim import Material, simulate_capture, sphere_scene


def test_trace_identity_and_exact_refit_generic_path():
    # Ashikhmin-Shirley goes through the generic (float32-evaluated) quadrature path
    sc = sphere_scene(size=24)
    res = simulate_capture(sc, Material("ashikhmin_shirley", {"n_u": 2000.0, "n_v": 500.0}), patterns=SH_9)
    tr = res.spec_m2.diagonal(dim1=-2, dim2=-1).sum(-1)
    ok = res.spec_m0 > 1e-6
    assert ((tr - res.spec_m0).abs() / res.spec_m0.abs().clamp_min(1e-30))[ok].max() < 1e-12
    gt = res.ground_truth()
    out = Estimator(SH_9)(res.specular.double(), None, sc.view.double())
    m = (gt["mask"][0, 0] > 0) & (out["mask"][0, 0] > 0)
    err = ((out["roughness"][0] - gt["roughness"][0]).abs() / gt["roughness"][0].clamp_min(1e-12))[:, m]
    assert err.max() < 1e-8
