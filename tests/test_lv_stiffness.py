"""Paper III: the two-state strain observation, the stiffness functional's derivatives, Algorithm 2 on a
coarse LV, the L-corner, equibiaxial and Klotz curves, and the scar-fraction file."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from cardiac_nlp.errors import InputError, SolverError
from cardiac_nlp.experiments.lv.data import read_scar_fractions, write_scar_fractions
from cardiac_nlp.experiments.lv.equibiaxial import equibiaxial_stress
from cardiac_nlp.experiments.lv.klotz import MMHG_KPA, klotz_curve
from cardiac_nlp.experiments.lv.lcurve import l_corner, refine_around
from cardiac_nlp.experiments.lv.model import load_geometry
from cardiac_nlp.experiments.lv.stiffness import (StiffnessMisfit, StiffnessProblem, StiffnessSettings,
                                                 StrainSeries, segment_averages)
from cardiac_nlp.experiments.lv.stiffness_synthetic import HOMOGENEOUS_TRUTH, make_stiffness_case
from cardiac_nlp.experiments.lv.unloading import (UnloadingOptions, backward_displacement_update,
                                                  cell_map_gradients, fibres_per_point, push_forward_fibres,
                                                  reference_geometry, unload)
from cardiac_nlp.fem.spaces import TaylorHoodSpace
from cardiac_nlp.mechanics.observations import RegionalStrain, RelativeDeformation
from cardiac_nlp.runtime.checkpoint import Checkpoint

COARSE = (4, 12, 1)  # 86 vertices, 216 cells, every AHA segment present


@pytest.fixture(scope="module")
def coarse():
    return load_geometry(resolution=COARSE, alpha_endo=40.0, alpha_epi=-50.0)


@pytest.fixture(scope="module")
def case():
    return make_stiffness_case(resolution=COARSE)


@pytest.fixture(scope="module")
def scar_case():
    return make_stiffness_case(resolution=COARSE, scar=(4, 5, 10, 11), pressures=(0.0, 0.3, 0.6))


# ------------------------------------------------------------------------------------------------ observation
def test_relative_deformation_values_and_jacobians(coarse):
    sp_ = TaylorHoodSpace(coarse.mesh)
    rd = RelativeDeformation(sp_, coarse.segments, coarse.directions, segment_ids=range(1, 17))
    assert rd.n_obs == 48
    rng = np.random.default_rng(0)
    w0 = 0.05 * rng.standard_normal(sp_.n_dofs)
    w = 0.05 * rng.standard_normal(sp_.n_dofs)
    np.testing.assert_allclose(rd.values(w0, w0), 1.0, atol=1e-13)  # F F^-1 = I
    J0, J = rd.jacobians(w0, w)
    d = rng.standard_normal(sp_.n_dofs)
    h = 1e-6
    fd = (rd.values(w0, w + h * d) - rd.values(w0, w - h * d)) / (2 * h)
    fd0 = (rd.values(w0 + h * d, w) - rd.values(w0 - h * d, w)) / (2 * h)
    np.testing.assert_allclose(J @ d, fd, atol=1e-8)
    np.testing.assert_allclose(J0 @ d, fd0, atol=1e-8)
    # with a homogeneous first state F0 = const it is RegionalStrain(kind="deformation", F0=F0)
    F0 = np.diag([1.05, 0.97, 1.02])
    X = sp_.p2.node_coords
    w_aff = np.concatenate([(X @ (F0 - np.eye(3)).T).ravel(), np.zeros(sp_.n_p)])
    rs = RegionalStrain(sp_, coarse.segments, coarse.directions, kind="deformation", F0=F0,
                        segment_ids=range(1, 17))
    np.testing.assert_allclose(rd.values(w_aff, w), rs.values(w), atol=1e-12)


# ------------------------------------------------------------------------------------------------ functional
def _four_field_problem(case, **kw):
    series = StrainSeries.from_measurements(case.measurements)
    return StiffnessProblem(case.image, series, HOMOGENEOUS_TRUTH, lam=1e-3, **kw)


def test_taylor_test_of_the_gradient_wrt_all_four_fields(case):
    problem = _four_field_problem(case)
    assert problem.controls.n == 4 * case.image.n_vertices
    misfit = StiffnessMisfit(problem)
    assert misfit.sensitivities == "adjoint"
    rng = np.random.default_rng(3)
    m = problem.initial_controls() * np.exp(0.2 * rng.standard_normal(problem.controls.n))
    # all four fields at once: every vertex value stiffened by 50-100 %, then a random-sign direction
    for dm in (m * rng.uniform(0.5, 1.0, m.size), m * rng.uniform(-0.5, 0.5, m.size)):
        res = misfit.taylor_test(m, dm, h0=0.1, steps=4)
        assert min(res.rates_1) >= 1.9, res.rates_1


def test_adjoint_and_forward_sensitivities_agree(case):
    problem = _four_field_problem(case, fit=("a", "b_f"))  # two fields: 172 forward right-hand sides
    m = problem.initial_controls() * np.exp(0.1 * np.random.default_rng(1).standard_normal(problem.controls.n))
    evs = {}
    for mode in ("adjoint", "forward"):
        misfit = StiffnessMisfit(problem, sensitivities=mode)
        evs[mode] = misfit.compute(m, gradient=True, gauss_newton=True)
    a, f = evs["adjoint"], evs["forward"]
    assert a.value == pytest.approx(f.value, rel=1e-12)
    np.testing.assert_allclose(a.gradient, f.gradient, rtol=1e-9, atol=1e-12 * np.abs(f.gradient).max())
    np.testing.assert_allclose(a.gauss_newton, f.gauss_newton, atol=1e-9 * np.abs(f.gauss_newton).max())
    # the gradient alone (one adjoint per time point) is the Gauss-Newton path's 2 J^T r
    g = StiffnessMisfit(problem, sensitivities="adjoint").compute(m, gradient=True, gauss_newton=False).gradient
    np.testing.assert_allclose(g, a.gradient, rtol=1e-8, atol=1e-12 * np.abs(g).max())


def test_zero_misfit_at_the_truth_on_the_true_reference(case):
    series = StrainSeries.from_measurements(case.measurements)
    truth_geom = reference_geometry(case.image, case.truth.points)  # fibres pulled back to the truth
    problem = StiffnessProblem(truth_geom, series, HOMOGENEOUS_TRUTH, fit=("a", "a_f"), homogeneous=True)
    misfit = StiffnessMisfit(problem)
    assert misfit.sensitivities == "forward"
    assert misfit(problem.initial_controls()) < 1e-24
    # and the pulled-back fibres are the true ones
    np.testing.assert_allclose(truth_geom.fibres[:, :, 0], fibres_per_point(case.truth_geometry)[:, :, 0],
                               atol=1e-12)


# ------------------------------------------------------------------------------------------------ unloading
def test_fibre_push_forward_is_exactly_invertible(coarse):
    rng = np.random.default_rng(2)
    X0 = coarse.mesh.points
    X1 = X0 + 0.3 * rng.standard_normal(X0.shape)
    F = cell_map_gradients(coarse.mesh, X0, X1)
    back = cell_map_gradients(coarse.mesh, X1, X0)
    np.testing.assert_allclose(np.einsum("cij,cjk->cik", back, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-10)
    fib = fibres_per_point(coarse)
    again = push_forward_fibres(push_forward_fibres(fib, F), back)
    np.testing.assert_allclose(again[:, :, 0], fib[:, :, 0], atol=1e-12)
    np.testing.assert_allclose(np.einsum("cqij,cqkj->cqik", again, again),
                               np.broadcast_to(np.eye(3), again.shape), atol=1e-12)


def test_an_inverting_update_is_shrunk_and_logged(coarse, caplog):
    mesh = coarse.mesh
    X0 = mesh.points
    u = np.zeros_like(X0)
    c = mesh.cells[0]
    u[c[0]] = 2.0 * (X0[c[0]] - X0[c[1:]].mean(axis=0))  # X0 - u reflects vertex 0 through the opposite face
    upd = backward_displacement_update(mesh, X0, u, min_volume_ratio=0.05)
    assert upd.theta < 1.0 and upd.n_bad_full >= 1 and upd.min_volume_ratio > 0.05
    with pytest.raises(SolverError, match="inverts"):
        backward_displacement_update(mesh, X0 - u, u, min_volume_ratio=0.05, max_shrinks=0)


@pytest.mark.parametrize("start", [{"a": 5.0, "a_f": 0.5}])
def test_algorithm_2_recovers_the_unloaded_mesh_and_resumes(case, tmp_path, start, caplog):
    """Thesis §4.3.1 on a coarse LV: stop at a re-inflation distance of 5e-4 mm; the reference is the true
    zero-pressure mesh to 1e-3 mm and a, a_f the truth to 1e-3 kPa.  Rerunning on the checkpoint loads every
    iteration; dropping the last one recomputes it to the same numbers."""
    series = StrainSeries.from_measurements(case.measurements)
    settings = StiffnessSettings(values=dict(HOMOGENEOUS_TRUTH), fit=("a", "a_f"), homogeneous=True)
    options = UnloadingOptions(volume_tol_mL=None, distance_tol_mm=5e-4)
    ck = Checkpoint(tmp_path, {"case": "coarse"})
    res = unload(case.image, series, settings, start, options=options, checkpoint=ck, truth=case.truth)
    last = res.rows[-1]
    assert res.converged and last["reinflation_distance_mm"] < 5e-4
    assert last["D_max_mm"] < 1e-3 and last["eps_a"] < 1e-3 and last["eps_af"] < 1e-3
    assert res.rows[0]["initial_D_max_mm"] == pytest.approx(case.info["image_to_truth_distance_mm"], rel=1e-9)
    assert res.rows[0]["volume_mL"] > res.rows[-1]["volume_mL"]  # unloading shrinks the cavity
    again = unload(case.image, series, settings, start, options=options, checkpoint=ck, truth=case.truth)
    assert again.rows == res.rows
    n = len(res.rows) - 1
    for p in ck.path.glob(f"unit-unload-{n:03d}.*"):
        p.unlink()
    third = unload(case.image, series, settings, start, options=options, checkpoint=ck, truth=case.truth)
    assert third.rows[-1]["D_max_mm"] == pytest.approx(last["D_max_mm"], rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(third.controls, res.controls, rtol=1e-8)


def test_scar_case_truth_and_fractions(scar_case):
    fr = scar_case.scar_fractions
    assert all(fr[s] > 0.5 for s in (4, 5, 10, 11))
    assert all(fr[s] < 0.5 for s in (1, 7, 13, 14, 16))
    avg = segment_averages(scar_case.truth_geometry, scar_case.truth.material["a"], range(1, 17))
    assert avg[3] > 3.0 and avg[0] < 2.0  # segment 4 scarred (x3 of 1.5), segment 1 healthy
    assert scar_case.info["image_to_truth_distance_mm"] == 0.0  # image at zero pressure


# ------------------------------------------------------------------------------------------------ curves
def test_l_corner_of_a_tikhonov_problem():
    """min |A x - b|^2 + lam |x|^2 with a decaying spectrum: the corner sits where lam ~ the noise level."""
    rng = np.random.default_rng(0)
    n = 40
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    V, _ = np.linalg.qr(rng.standard_normal((n, n)))
    s = 10.0 ** np.linspace(0, -8, n)
    A = U @ np.diag(s) @ V.T
    x_true = V @ (s ** 0.5)
    b = A @ x_true + 1e-4 * rng.standard_normal(n)
    lams = 10.0 ** np.arange(-14, 1, 1.0)
    rho, eta = [], []
    for lam in lams:
        x = np.linalg.solve(A.T @ A + lam * np.eye(n), A.T @ b)
        rho.append(np.sum((A @ x - b) ** 2))
        eta.append(np.sum(x ** 2))
    curve = l_corner(lams[::-1], rho[::-1], eta[::-1])  # any order
    assert curve.method == "curvature"
    assert 1e-10 <= curve.lam <= 1e-6, curve.lam
    assert all(np.isfinite(curve.curvature[1:-1])) and np.isnan(curve.curvature[0])
    assert len(refine_around(curve)) == 2
    with pytest.raises(InputError):
        l_corner([0.0, 1.0], [1.0, 2.0], [2.0, 1.0])


def test_equibiaxial_stress_matches_the_constitutive_kernels():
    from cardiac_nlp.materials.constitutive import ConstitutiveModel
    from cardiac_nlp.materials.kernels import kernels_for
    from cardiac_nlp.materials.laws import get_law

    params = {"a": 0.8, "b": 4.0, "a_f": 2.5, "b_f": 6.0}
    lam = np.linspace(1.0, 1.15, 7)
    sf, sc = equibiaxial_stress(params, lam)
    kern = kernels_for(ConstitutiveModel(get_law("ho-ti"), isochoric=True))
    F = np.zeros((lam.size, 3, 3))
    F[:, 0, 0] = F[:, 1, 1] = lam
    F[:, 2, 2] = lam ** -2
    fib = np.tile(np.eye(3).reshape(1, 9), (lam.size, 1))
    m = np.tile([params[k] for k in ("a", "b", "a_f", "b_f")], (lam.size, 1))
    P = np.asarray(kern.stress(F.reshape(-1, 9), np.zeros(lam.size), fib, m)[0]).reshape(-1, 3, 3)
    sigma = np.einsum("nij,nkj->nik", P, F)  # J = 1; p from sigma_33 = 0
    np.testing.assert_allclose(sigma[:, 0, 0] - sigma[:, 2, 2], sf, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sigma[:, 1, 1] - sigma[:, 2, 2], sc, rtol=1e-10, atol=1e-12)
    assert np.all(sf[1:] > sc[1:])  # the fibre is stiffer


def test_klotz_curve_through_the_measured_point():
    k = klotz_curve(150.0, 12.0 * MMHG_KPA)
    assert k.v0_mL == pytest.approx(150.0 * (0.6 - 0.006 * 12.0))
    assert k.pressure_kPa(150.0) == pytest.approx(12.0 * MMHG_KPA, rel=1e-10)
    assert k.pressure_kPa(k.v30_mL) == pytest.approx(30.0 * MMHG_KPA, rel=1e-10)
    assert k.volume_mL(12.0 * MMHG_KPA) == pytest.approx(150.0, rel=1e-10)
    high = klotz_curve(150.0, 25.0 * MMHG_KPA)
    assert high.pressure_kPa(150.0) == pytest.approx(25.0 * MMHG_KPA, rel=1e-10)
    with pytest.raises(InputError):
        klotz_curve(-1.0, 1.0)


# ------------------------------------------------------------------------------------------------ files
def test_scar_fraction_file_round_trip_and_errors(tmp_path):
    p = tmp_path / "scar.csv"
    write_scar_fractions(p, {4: 0.6, 10: 0.25})
    got = read_scar_fractions(p)
    assert got[4] == 0.6 and got[10] == 0.25 and got[1] == 0.0 and len(got) == 17
    bad = tmp_path / "bad.csv"
    for text, needle in (("segment,scar_fraction\n4,60\n", r"outside \[0, 1\]"), ("segment,scar\n4,0.5\n", "missing"),
                         ("segment,scar_fraction\n18,0.5\n", "outside 1-17"),
                         ("segment,scar_fraction\n4,0.5\n4,0.1\n", "twice")):
        bad.write_text(text)
        with pytest.raises(InputError, match=needle):
            read_scar_fractions(bad)


def test_mesh_file_fibres_are_read_back(tmp_path, case):
    from cardiac_nlp.mesh.io import write_mesh

    p = tmp_path / "image.vtu"
    write_mesh(p, case.image.mesh, cell_data={"fibre": case.image.fibres[:, 0], "sheet": case.image.fibres[:, 1]})
    g = load_geometry(p, fibres="auto")
    assert g.info["fibres"] == "file"
    np.testing.assert_allclose(g.fibres, case.image.fibres, atol=1e-12)
    np.testing.assert_array_equal(g.segments, case.image.segments)
    assert load_geometry(p, fibres="rule").info["fibres"] == "rule"
    plain = tmp_path / "plain.vtu"
    write_mesh(plain, case.image.mesh)
    with pytest.raises(InputError, match="fibre"):
        load_geometry(plain, fibres="file")


def test_bad_stiffness_inputs_are_input_errors(case):
    series = StrainSeries.from_measurements(case.measurements)
    with pytest.raises(InputError, match="a_f"):
        StiffnessProblem(case.image, series, {**HOMOGENEOUS_TRUTH, "a_f": -1.0})
    with pytest.raises(InputError, match="unknown material parameter"):
        StiffnessProblem(case.image, series, HOMOGENEOUS_TRUTH, fit=("a", "c"))
    with pytest.raises(InputError, match="time point"):
        StrainSeries([0.1], np.zeros((1, 16, 3)))
    with pytest.raises(InputError, match="no strains"):
        StrainSeries([0.1, 0.2], np.full((2, 16, 3), np.nan))


def test_a_shrunk_update_is_logged_and_recorded(case, caplog):
    """With a strict guard (cells may not lose 0.1 % of their volume) the first backward update is shrunk:
    the row records theta < 1 and the log says so."""
    series = StrainSeries.from_measurements(case.measurements)
    settings = StiffnessSettings(values=dict(HOMOGENEOUS_TRUTH), fit=("a",), homogeneous=True)
    options = UnloadingOptions(volume_tol_mL=1e-9, max_iterations=2, min_volume_ratio=0.999)
    caplog.set_level(logging.WARNING, logger="cardiac_nlp")
    res = unload(case.image, series, settings, {"a": 1.5}, options=options)
    assert res.rows[0]["theta"] < 1.0 and res.rows[0]["bad_cells_full_update"] > 0
    assert any("shrunk to theta" in r.getMessage() and "iteration 0" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_heterogeneous_recovery_of_segmental_averages():
    """A scar in segments 4, 5, 10, 11 (a, a_f x3, b, b_f x2), noise-free strains at 0-2 kPa, the reference
    known: fitting all four P1 fields (lam = 1e-5) recovers the segmental averages of a and a_f to 10 %."""
    from cardiac_nlp.experiments.lv.model import PAPER2_MATERIAL
    from cardiac_nlp.experiments.lv.stiffness import fit_stiffness
    from cardiac_nlp.experiments.lv.stiffness_fit import truth_errors

    case = make_stiffness_case(resolution=COARSE, scar=(4, 5, 10, 11))
    series = StrainSeries.from_measurements(case.measurements)
    settings = StiffnessSettings(values=dict(PAPER2_MATERIAL), lam=1e-5)
    problem = settings.problem(case.image, series)
    fit = fit_stiffness(StiffnessMisfit(problem), None, **settings.optimiser())
    err = truth_errors(case.image, problem.material(fit.x), case.truth, scar=case.scar_fractions)["segment_errors"]
    for n in ("a", "a_f"):
        assert err[n]["max_abs_relative_error_scar"] < 0.10, (n, err[n]["relative_error"])
        assert err[n]["max_abs_relative_error_healthy"] < 0.10, (n, err[n]["relative_error"])


# ------------------------------------------------------------------------------------------------ unloading, fixed parameters
def test_unload_geometry_recovers_the_stress_free_mesh(case, tmp_path, caplog):
    """Backward displacement with the true parameters: the synthetic image (the truth inflated to 0.1 kPa,
    0.9 mm away) unloads onto the true zero-pressure mesh; a checkpointed rerun loads every iteration."""
    from cardiac_nlp.experiments.lv.unloading import unload_geometry

    p0 = case.info["pressures_kPa"][0]
    ck = Checkpoint(tmp_path, {"case": "unload-geometry"})
    res = unload_geometry(case.image, HOMOGENEOUS_TRUTH, p0, spring=case.info["spring_kPa_mm"], checkpoint=ck)
    assert res.converged and res.reinflation_distance_mm < 5e-4
    assert np.max(np.linalg.norm(res.points - case.truth.points, axis=1)) < 1e-3
    assert res.rows[0]["reinflation_distance_mm"] > 0.5  # the image itself is far from a fixed point
    assert res.rows[-1]["reference_volume_mL"] < res.rows[0]["reference_volume_mL"]
    assert res.geometry.fibres.shape[:2] == (case.image.mesh.n_cells, fibres_per_point(case.image).shape[1])
    again = unload_geometry(case.image, HOMOGENEOUS_TRUTH, p0, spring=case.info["spring_kPa_mm"], checkpoint=ck)
    assert again.rows == res.rows
    np.testing.assert_array_equal(again.points, res.points)
    same = unload_geometry(case.image, HOMOGENEOUS_TRUTH, 0.0)
    assert same.converged and same.geometry is case.image
    with pytest.raises(InputError, match="pressure"):
        unload_geometry(case.image, HOMOGENEOUS_TRUTH, -0.1)
    with pytest.raises(InputError, match="fibre mode"):
        unload_geometry(case.image, HOMOGENEOUS_TRUTH, p0, fibres="rotate")


def test_unload_geometry_inverts_the_loaded_reference_of_discovery(coarse):
    """The discovery package's loaded-reference data (fibres carried to the image by vertex, spring 1):
    unloading the image with the true material at p_0 gives back the stress-free mesh."""
    from cardiac_nlp.experiments.lv.discovery import loaded_reference_measurements
    from cardiac_nlp.experiments.lv.model import PAPER2_MATERIAL
    from cardiac_nlp.experiments.lv.unloading import unload_geometry

    image, _ = loaded_reference_measurements(coarse, 0.5, [0.5, 1.0], spring=1.0)
    assert np.max(np.linalg.norm(image.mesh.points - coarse.mesh.points, axis=1)) > 1.0
    res = unload_geometry(image, PAPER2_MATERIAL, 0.5, spring=1.0, fibres="carry", distance_tol_mm=1e-5)
    assert res.converged
    np.testing.assert_allclose(res.points, coarse.mesh.points, atol=1e-4)
    assert res.geometry.fibres is image.fibres
