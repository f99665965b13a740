"""Shear-cube parameter estimation (thesis Paper I): misfit, gradients, Table 2.1, multi-start, CLI contracts.

The default tests keep the FE work small (N = 1, 2 with few Gauss points; ~2 min on a loaded 2-core
machine); ``pytest -m slow`` adds Table 2.1 with the full G = 40 and per-parameter Taylor tests.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from cardiac_nlp.cli.main import main
from cardiac_nlp.errors import InputError
from cardiac_nlp.experiments.parameter_sets import get_parameter_set, resolve_parameters
from cardiac_nlp.experiments.shear import fit as sf
from cardiac_nlp.experiments.shear.data import ShearData, load_builtin_dokos
from cardiac_nlp.experiments.shear.identifiability import identifiability
from cardiac_nlp.experiments.shear.model import MODES, make_shear_model, parse_mode
from cardiac_nlp.experiments.shear.problem import ShearFitProblem, taylor_check
from cardiac_nlp.experiments.shear.synthetic import synthetic_data, synthetic_shear_grid
from cardiac_nlp.runtime.threads import limit_threads
from cardiac_nlp.runtime.checkpoint import Checkpoint

TARGET = get_parameter_set("synthetic-target")  # Table 2.1: 80 % of ho2009
START = {k: 1.25 * v for k, v in TARGET.items()}  # 125 % of the target


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    limit_threads(1)  # tiny cubes: OpenMP threads only add overhead (and spin on a loaded machine)
    yield
    limit_threads(os.cpu_count() or 1)


def _max_rel(problem, params, target) -> float:
    return float(np.max(np.abs(problem.param_vector(params) / problem.param_vector(target) - 1)))


# ----------------------------------------------------------------------------------------------------------
# misfit, eps_rel, gradients
# ----------------------------------------------------------------------------------------------------------

def test_parameter_sets_and_resolution():
    ho = get_parameter_set("ho2009")
    assert ho == {"a": 0.059, "b": 8.023, "a_f": 18.472, "b_f": 16.026, "a_s": 2.481, "b_s": 11.120,
                  "a_fs": 0.216, "b_fs": 11.436}
    assert get_parameter_set("ho2009", "ho-ti") == {k: ho[k] for k in ("a", "b", "a_f", "b_f")}
    assert TARGET["b"] == pytest.approx(6.4184)
    for name in ("goektepe2011", "wang2013", "thesis-ortho-fe", "thesis-ti-fe", "thesis-ti-multistart"):
        assert len(get_parameter_set(name)) == 8
    assert resolve_parameters('{"base": "ho2009", "a": 0.1}')["a"] == 0.1
    for bad, text in [("nope", "unknown parameter set"), ('{"a": 1', "malformed JSON"),
                      ('{"base": "ho2009", "a": -1}', "must be positive"),
                      ('{"base": "ho2009", "a": NaN}', "NaN"), ('{"a": 1}', "missing parameter 'b'"),
                      ('{"base": "ho2009", "c": 1}', "unknown parameter")]:
        with pytest.raises(InputError, match=text):
            resolve_parameters(bad)


def test_eps_rel_and_misfit_on_known_data():
    # t_data = c on [0, 1]: Gauss (exact) I^2 = 1/3, midpoint rule over the one interval I^2 = 1/4
    data = ShearData({"FS": (np.array([0.0, 1.0]), np.array([0.0, 1.0]))})
    pb = ShearFitProblem(data, "homogeneous", gauss=5)
    assert pb.eps_rel() == pytest.approx((math.sqrt(1 / 3) - 0.5) / 0.5, rel=1e-12)
    # misfit = sqrt(sum_k w_k (t_model - t_data)^2), by hand
    c, w, t = pb.points["FS"]
    model = make_shear_model("homogeneous").forces("FS", c, get_parameter_set("ho2009")).force
    assert pb.misfit(get_parameter_set("ho2009")) == pytest.approx(math.sqrt(np.sum(w * (model - t) ** 2)),
                                                                   rel=1e-13)
    # the packaged data: G = 9 already gives eps_rel < 1 % (thesis §2.2.6), G = 40 is the default
    dokos = ShearFitProblem(load_builtin_dokos(), "homogeneous")
    assert dokos.gauss == 40 and dokos.eps_rel() < 0.01
    assert load_builtin_dokos().relative_gauss_error(9) < 0.01


def test_homogeneous_gradient_and_gauss_newton_match_finite_differences():
    pb = ShearFitProblem(load_builtin_dokos(), "homogeneous", gauss=10)
    m = pb.param_vector(get_parameter_set("goektepe2011"))
    ev = pb.misfit_evaluation(m)
    fd = pb.fd_gradient(m, rel_step=1e-7, scheme="central")
    assert np.allclose(ev.gradient, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    H = ev.gauss_newton
    assert np.allclose(H, H.T) and np.all(np.linalg.eigvalsh(H) > -1e-10 * np.abs(H).max())
    # GN = 2 J^T W J: its directional curvature matches the residual linearisation
    J = np.vstack([ev.jacobians[md] for md in pb.modes])
    wts = np.concatenate([pb.points[md][1] for md in pb.modes])
    assert np.allclose(H, 2 * (J.T * wts) @ J)


def test_surface_force_matches_the_homogeneous_analytic_stress():
    """force='dpsi_dF' (thesis eq. 2.16 without pressure) on a prescribed homogeneous shear."""
    from cardiac_nlp.experiments.shear.surface import surface_force_and_partials
    ho = get_parameter_set("ho2009")
    fe = make_shear_model("fe", 1, force="dpsi_dF")
    hom = make_shear_model("homogeneous")
    rng = np.random.default_rng(1)
    for mode in MODES:
        i, j = parse_mode(mode)
        pb, _ = fe.problem(mode)
        pb.set_inputs(**{k: np.array([v]) for k, v in ho.items()})
        X = pb.space.p2.node_coords
        u = np.zeros_like(X)
        u[:, j] = 0.3 * X[:, i]
        w = pb.space.join(u, rng.normal(size=pb.space.n_p))  # the pressure must not matter
        t, dt_dw, _ = surface_force_and_partials(pb, w, j, True, fe.param_names)
        assert t == pytest.approx(hom.forces(mode, [0.3], ho).force[0], rel=1e-12)
        dw = rng.normal(size=w.size) * 1e-7
        t2, _, _ = surface_force_and_partials(pb, w + dw, j, False, fe.param_names)
        assert (t2 - t) == pytest.approx(dt_dw @ dw, rel=1e-3)


def test_plate_restricted_reaction_equals_the_full_assembly():
    """The reaction partials assembled on the plate cells only equal e.R_full, K_full^T e, e.dR/dm."""
    from cardiac_nlp.experiments.shear.surface import reaction_force_and_partials
    ho = get_parameter_set("ho2009")
    fe = make_shear_model("fe", 2)
    for mode in ("FS", "NF"):
        fe.forces(mode, [0.1, 0.2], ho)
        pb, cs = fe.problem(mode)
        w = cs.last.w
        _, j = parse_mode(mode)
        e = np.zeros(pb.space.n_dofs)
        e[pb.space.u_dofs(pb.bc_nodes("dirichlet:top"), (j,)).ravel()] = 1.0
        t, dt_dw, explicit = reaction_force_and_partials(pb, w, e, j, True, fe.param_names)
        assert t == pytest.approx(float(e @ pb.residual(w, full=True)), rel=1e-12)
        ref = pb.tangent_full(w).T @ e
        assert np.allclose(dt_dw, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        vjp = pb.input_vjp(w, e, fe.param_names, full_rows=True)
        for k in fe.param_names:
            assert explicit[k][0] == pytest.approx(vjp[k][0], rel=1e-10, abs=1e-14)


@pytest.mark.parametrize("n", [1, 2])
def test_taylor_remainder_is_second_order_for_the_fe_cube(n):
    """Thesis eq. 2.21, all eight parameters perturbed at once."""
    # N = 2: the modes FS, SF, NS already involve all eight parameters (fibre, sheet and fs terms)
    modes = None if n == 1 else ("FS", "SF", "NS")
    pb = ShearFitProblem(load_builtin_dokos(), "fe", n, gauss=4, modes=modes,
                            model_options={"max_shear_increment": 0.1})  # fewer continuation steps: faster
    res = taylor_check(pb, get_parameter_set("ho2009"), seed=n)
    assert res["min_rate"] >= 1.9, res["rates"]
    assert all(v != 0 for v in res["direction"].values()) and len(res["direction"]) == 8


@pytest.mark.slow
@pytest.mark.parametrize("force", ["reaction", "dpsi_dF"])
def test_taylor_per_parameter_fe(force):
    pb = ShearFitProblem(load_builtin_dokos(), "fe", 1, gauss=4, model_options={"force": force})
    res = taylor_check(pb, get_parameter_set("ho2009"), per_parameter=True)
    assert res["min_rate"] >= 1.9
    assert min(v["min_rate"] for v in res["per_parameter"].values()) >= 1.9


@pytest.mark.parametrize("optimizer", ["ipopt", "slsqp"])
def test_failed_forward_solves_become_infeasible_points(optimizer, monkeypatch):
    """A ConvergenceError of the forward model (Newton failed) must not abort the fit: IPOPT gets
    CyIpoptEvaluationError and backtracks, SLSQP a large objective."""
    from cardiac_nlp.errors import ConvergenceError
    pb = _small_problem()
    real = pb.model.forces

    def forces(mode, shears, params, jacobian=False):
        if np.asarray(params)[0] > 0.2:  # the optimum has a = 0.29: the fit must stop at the wall
            raise ConvergenceError("simulated Newton failure")
        return real(mode, shears, params, jacobian)

    monkeypatch.setattr(pb.model, "forces", forces)
    res = sf.fit(pb, get_parameter_set("ho2009"), optimizer=optimizer)
    assert res.counts["failed_evaluations"] > 0 and pb.stats["failures"] > 0
    assert res.params["a"] <= 0.2 and math.isfinite(sf.misfit_mN(res))
    assert sf.misfit_mN(res) < pb.misfit(get_parameter_set("ho2009"))


# ----------------------------------------------------------------------------------------------------------
# Table 2.1: synthetic data
# ----------------------------------------------------------------------------------------------------------

def test_table_2_1_homogeneous_recovers_the_target():
    G = 40
    data = synthetic_data(make_shear_model("homogeneous"), TARGET, shears=synthetic_shear_grid(gauss=G))
    pb = ShearFitProblem(data, "homogeneous", gauss=G)
    res = sf.fit(pb, START)
    assert res.success and res.status in (0, 1)
    assert _max_rel(pb, res.params, TARGET) <= 1e-4
    assert sf.misfit_mN(res) < 1e-5
    # SLSQP (the thesis's optimiser) gets there too
    res2 = sf.fit(pb, START, optimizer="slsqp")
    assert _max_rel(pb, res2.params, TARGET) <= 1e-4


def _fe_table_2_1(G, **model_options):
    fe = make_shear_model("fe", 1, **model_options)
    data = synthetic_data(fe, TARGET, shears=synthetic_shear_grid(gauss=G))
    pb = ShearFitProblem(data, "fe", 1, gauss=G, model_options=model_options)
    res = sf.fit(pb, START, hessian="gauss-newton")
    assert res.status in (0, 1), res.message
    assert _max_rel(pb, res.params, TARGET) <= 1e-3
    return res


def test_table_2_1_fe_n1_recovers_the_target_small_G():
    res = _fe_table_2_1(6, max_shear_increment=0.125)  # continuation steps = the 6 Gauss points: faster
    assert sf.misfit_mN(res) < 1e-4


@pytest.mark.slow
def test_table_2_1_fe_n1_recovers_the_target_full_G():
    _fe_table_2_1(40)


# ----------------------------------------------------------------------------------------------------------
# multi-start
# ----------------------------------------------------------------------------------------------------------

def test_multistart_points_are_seeded_and_follow_the_thesis_recipe():
    a = sf.multistart_points(30, 8, seed=7)
    assert np.array_equal(a, sf.multistart_points(30, 8, seed=7))
    assert np.array_equal(a[:10], sf.multistart_points(10, 8, seed=7))  # more starts extend the list
    assert not np.array_equal(a, sf.multistart_points(30, 8, seed=8))
    assert a.shape == (30, 8) and np.all(a >= 0)
    assert np.all(a.sum(axis=1) <= 40.0)  # successive differences of sorted points in [0, 40]
    assert np.all(np.cumsum(a, axis=1) <= 40.0)


def _small_problem():
    return ShearFitProblem(load_builtin_dokos(), "homogeneous", gauss=12)


def test_interrupted_multistart_resumes_to_identical_results(tmp_path, monkeypatch):
    pb = _small_problem()
    reference = sf.multistart(pb, 3, seed=0)
    assert reference.best["I_mN"] == pytest.approx(min(r["I_mN"] for r in reference.runs))
    config = {"kind": "test", "seed": 0}
    calls = {"n": 0}
    real = sf.run_multistart_unit

    def flaky(unit):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(unit)

    monkeypatch.setattr(sf, "run_multistart_unit", flaky)
    with pytest.raises(KeyboardInterrupt):
        sf.multistart(pb, 3, seed=0, checkpoint=Checkpoint(tmp_path, config))
    assert len(Checkpoint(tmp_path, config).completed()) == 2
    monkeypatch.setattr(sf, "run_multistart_unit", real)
    resumed = sf.multistart(pb, 3, seed=0, checkpoint=Checkpoint(tmp_path, config))
    def strip(runs):  # wall-clock times differ between runs; everything else must be identical
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in runs]

    assert strip(resumed.runs) == strip(reference.runs)
    assert resumed.best_index == reference.best_index
    assert resumed.summary() == reference.summary()


def test_mesh_continuation_checkpoints_each_level(tmp_path):
    pb = _small_problem()
    ck = Checkpoint(tmp_path, {"kind": "continuation"})
    runs = sf.mesh_continuation(pb, get_parameter_set("ho2009"), ["homogeneous"], checkpoint=ck)
    assert "level-homogeneous" in ck
    again = sf.mesh_continuation(pb, get_parameter_set("ho2009"), ["homogeneous"], checkpoint=ck)
    assert again[0][1].params == runs[0][1].params and again[0][1].objective == runs[0][1].objective


def test_identifiability_reports_standard_errors_and_sloppy_directions():
    pb = _small_problem()
    res = sf.fit(pb, get_parameter_set("ho2009"))
    ident = identifiability(pb, res.params)
    assert set(ident["standard_errors"]) == set(pb.param_names)
    C = np.array(ident["correlation"], float)
    assert np.allclose(np.diag(C), 1) and np.allclose(C, C.T)
    lam = [d["eigenvalue"] for d in ident["sloppy_directions"]]
    assert lam == sorted(lam) and lam[0] > 0


# ----------------------------------------------------------------------------------------------------------
# CLI contracts
# ----------------------------------------------------------------------------------------------------------

def _run_json(capfd, *argv):
    code = main(["--json", *argv])
    out, err = capfd.readouterr()
    assert code == 0, err
    return json.loads(out)


def test_cli_shear_forward_json(capfd):
    res = _run_json(capfd, "shear", "forward", "--model", "fe", "--n", "1", "--params", "ho2009", "--mode", "FS",
                    "--shear", "0.1,0.3")
    assert res["mode"] == "FS" and res["shear"] == [0.1, 0.3] and len(res["force_mN"]) == 2
    ref = make_shear_model("fe", 1).forces("FS", [0.1, 0.3], get_parameter_set("ho2009")).force
    assert np.allclose(res["force_mN"], ref, rtol=1e-9)
    hom = _run_json(capfd, "shear", "forward", "--model", "homogeneous", "--params",
                    '{"base": "ho2009", "a": 0.1}', "--mode", "ns", "--shear", "0.3,0.1")
    assert hom["mode"] == "NS" and hom["shear"] == [0.3, 0.1] and hom["force_mN"][0] > hom["force_mN"][1] > 0


def test_cli_shear_taylor_json(capfd):
    res = _run_json(capfd, "shear", "taylor", "--model", "fe", "--n", "1", "--gauss", "2")
    assert len(res["rates"]) == 3 and all(abs(r - 2) < 0.1 for r in res["rates"]) and res["passed"]


def test_cli_shear_fit_and_synthetic(capfd, tmp_path):
    csv = tmp_path / "syn.csv"
    syn = _run_json(capfd, "shear", "synthetic", "--params", "ho2009", "--scale", "0.8", "--model", "homogeneous",
                    "--gauss", "10", "--out", str(csv))
    assert syn["points_per_mode"] == 11 and csv.is_file()
    out = tmp_path / "fit"
    res = _run_json(capfd, "shear", "fit", "--data", str(csv), "--model", "homogeneous", "--gauss", "10",
                    "--out", str(out))
    for key in ("params", "I_mN", "evaluations", "gradient_evaluations", "ipopt_status"):
        assert key in res
    assert res["I_mN"] < 1e-6 and max(abs(res["params"][k] / TARGET[k] - 1) for k in TARGET) < 1e-4
    for name in ("result.json", "stress_strain.png", "stress_strain.csv", "correlation.png", "run.log"):
        assert (out / name).is_file(), name
    ms = _run_json(capfd, "shear", "fit", "--model", "homogeneous", "--gauss", "6", "--multistart", "2",
                   "--out", str(tmp_path / "ms"))
    assert ms["multistart"]["starts"] == 2 and (tmp_path / "ms" / "multistart.png").is_file()


def test_cli_full_space_agrees_with_the_reduced_space(capfd, tmp_path):
    argv = ["shear", "fit", "--model", "homogeneous", "--gauss", "4"]
    full = _run_json(capfd, *argv, "--space", "full", "--out", str(tmp_path / "full"))
    red = _run_json(capfd, *argv, "--out", str(tmp_path / "red"))
    assert full["space"] == "full" and full["I_mN"] == pytest.approx(red["I_mN"], rel=1e-7)
    for k, v in red["params"].items():
        assert full["params"][k] == pytest.approx(v, rel=1e-4)


def test_problem_file_shear_synthetic_runs(capfd, tmp_path):
    """models/shear-synthetic.toml with the homogeneous model (seconds; the FE version is the slow test)."""
    from pathlib import Path
    toml = Path(__file__).resolve().parent.parent / "models" / "shear-synthetic.toml"
    res = _run_json(capfd, "run", str(toml), "--set", "data=synthetic:homogeneous", "--set", "model=homogeneous",
                    "--set", f"out={tmp_path / 'syn'}")
    assert max(abs(res["params"][k] / TARGET[k] - 1) for k in TARGET) < 1e-4


@pytest.mark.slow
def test_problem_file_shear_synthetic_fe(capfd, tmp_path):
    from pathlib import Path
    toml = Path(__file__).resolve().parent.parent / "models" / "shear-synthetic.toml"
    res = _run_json(capfd, "run", str(toml), "--set", f"out={tmp_path / 'syn'}")
    assert max(abs(res["params"][k] / TARGET[k] - 1) for k in TARGET) < 1e-3


@pytest.mark.slow
def test_multistart_on_dask_workers_equals_serial():
    pb = _small_problem()
    serial = sf.multistart(pb, 4, seed=0)
    parallel = sf.multistart(pb, 4, seed=0, workers=2)
    assert [r["params"] for r in parallel.runs] == [r["params"] for r in serial.runs]
    assert parallel.best_index == serial.best_index
