"""Model-discrepancy discovery on the shear cube, and the problem-agnostic machinery it runs on.

* the invariant terms beyond HO (laws): same numbers as HO/HO-TI for their terms, exact tangents, zero
  amplitudes only for added terms;
* statistics and scoring on linear models where the answer is known in closed form;
* the candidate columns (adjoint) against finite differences, homogeneous and FE;
* hidden effect: orthotropic data fitted with the transversely isotropic law -> names the sheet and
  fibre-sheet terms, misfit drops >= 80 %; negative control: noisy data of the fitted model -> nothing;
* the shipped Dokos data; the ``discover`` command's JSON contract and its bad-input errors.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cardiac_nlp.cli.main import main
from cardiac_nlp.discovery.candidates import Candidate
from cardiac_nlp.discovery.loop import discover
from cardiac_nlp.discovery.residuals import Residuals, analyse
from cardiac_nlp.discovery.scoring import Linearisation, score_candidates
from cardiac_nlp.discovery.statistics import nested_test, runs_test
from cardiac_nlp.errors import InputError
from cardiac_nlp.experiments.parameter_sets import get_parameter_set
from cardiac_nlp.experiments.shear.data import load_builtin_dokos
from cardiac_nlp.experiments.shear.discovery import FULL_LAW, ShearDiscovery
from cardiac_nlp.experiments.shear.model import HomogeneousShearModel, make_shear_model
from cardiac_nlp.experiments.shear.synthetic import synthetic_data
from cardiac_nlp.materials.constitutive import ConstitutiveModel
from cardiac_nlp.materials.kernels import kernels_for
from cardiac_nlp.materials.laws import InvariantLaw, get_law

HO2009 = get_parameter_set("ho2009", "ho")
SHEARS = np.linspace(0.0, 0.5, 21)[1:]


def _random_F(rng, n=20):
    F = np.eye(3) + 0.15 * rng.standard_normal((n, 3, 3))
    return F / np.cbrt(np.linalg.det(F))[:, None, None]


# -- laws ----------------------------------------------------------------------------------------------------

def test_invariant_law_reproduces_ho_and_ho_ti_numbers():
    rng = np.random.default_rng(0)
    F = _random_F(rng)
    fib = np.tile(np.eye(3).reshape(9), (F.shape[0], 1))
    p = np.zeros(F.shape[0])
    for ref, ext in (("ho", "ho-ti+s+fs"), ("ho-ti", "ho-ti")):
        old = get_law(ref)
        new = InvariantLaw("ho-ti", tuple(ext.split("+")[1:]))
        assert new.parameter_names == old.parameter_names
        m = np.tile([HO2009[k] for k in old.parameter_names], (F.shape[0], 1))
        P_old = kernels_for(ConstitutiveModel(old, isochoric=True)).stress(F, p, fib, m)[0]
        P_new = kernels_for(ConstitutiveModel(new, isochoric=True)).stress(F, p, fib, m)[0]
        np.testing.assert_allclose(P_new, P_old, rtol=1e-13, atol=1e-13)


def test_added_terms_vanish_at_zero_amplitude_and_only_they_may():
    law = get_law(FULL_LAW)
    assert law.name == FULL_LAW and len(law.parameter_names) == 17
    values = {k: 0.0 if k in ("a_s", "a_fs", "a_n", "a_fn", "a_sn", "a_2", "kappa") else 10.0
              for k in law.parameter_names}
    law.check_parameters(values)
    assert law.admissible([values[k] for k in law.parameter_names])
    with pytest.raises(InputError, match="'a' must be positive"):
        law.check_parameters({**values, "a": 0.0})
    with pytest.raises(InputError, match="'b_n' must be positive"):
        law.check_parameters({**values, "b_n": 0.0})
    with pytest.raises(InputError, match="unknown strain-energy term"):
        get_law("ho-ti+xyz")
    # a zero-amplitude extension gives exactly the HO-TI stress
    rng = np.random.default_rng(1)
    F = _random_F(rng)
    fib = np.tile(np.eye(3).reshape(9), (F.shape[0], 1))
    m = np.tile([values[k] if k not in HO2009 or k in ("a_s", "a_fs") else HO2009[k]
                 for k in law.parameter_names], (F.shape[0], 1))
    P = kernels_for(ConstitutiveModel(law, isochoric=True)).stress(F, np.zeros(F.shape[0]), fib, m)[0]
    ti = get_law("ho-ti")
    m_ti = np.tile([HO2009[k] for k in ti.parameter_names], (F.shape[0], 1))
    P_ti = kernels_for(ConstitutiveModel(ti, isochoric=True)).stress(F, np.zeros(F.shape[0]), fib, m_ti)[0]
    np.testing.assert_allclose(P, P_ti, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("isochoric", [False, True])
def test_new_terms_tangent_and_parameter_derivatives_match_finite_differences(isochoric):
    """Point kernels of the full law (interpreted, not compiled): dP/dF and dP/dm against central differences."""
    from cardiac_nlp.materials.kernels import MaterialKernels

    law = get_law(FULL_LAW)
    values = {k: 1.0 for k in law.parameter_names}
    values.update({"b": 2.0, "b_f": 3.0, "b_s": 3.0, "b_fs": 2.0, "b_n": 3.0, "b_fn": 2.0, "b_sn": 2.0,
                   "b_2": 1.5, "kappa": 5.0})
    k = MaterialKernels(ConstitutiveModel(law, isochoric=isochoric), compile=False)
    rng = np.random.default_rng(7)
    n = 6
    F = np.eye(3) + 0.1 * np.eye(3) + 0.1 * rng.standard_normal((n, 3, 3))  # stretched: I4 > 1 for f, s, n
    p = rng.standard_normal(n)
    fib = np.tile(np.eye(3).reshape(9), (n, 1))
    m = np.tile([values[k_] for k_ in law.parameter_names], (n, 1))
    _, _, _, A = k.tangent(F, p, fib, m)
    dF = rng.standard_normal((n, 3, 3))
    e = 1e-6
    fd = (k.stress(F + e * dF, p, fib, m)[0] - k.stress(F - e * dF, p, fib, m)[0]) / (2 * e)
    np.testing.assert_allclose(np.einsum("nijkl,nkl->nij", A, dF), fd, rtol=1e-6, atol=1e-7)
    dm = k.field_derivatives(F, p, fib, m)
    for j in range(m.shape[1]):
        mp, mm = m.copy(), m.copy()
        mp[:, j] += e
        mm[:, j] -= e
        fdm = (k.stress(F, p, fib, mp)[0] - k.stress(F, p, fib, mm)[0]) / (2 * e)
        np.testing.assert_allclose(dm[..., j], fdm, rtol=1e-6, atol=1e-7, err_msg=law.parameter_names[j])


# -- statistics and scoring on linear models -----------------------------------------------------------------

def test_runs_test_separates_noise_from_patterns():
    rng = np.random.default_rng(0)
    assert runs_test(rng.standard_normal(200)).p_value > 0.01
    blocks = np.concatenate([np.ones(50), -np.ones(50), np.ones(50), -np.ones(50)])
    assert runs_test(blocks).p_value < 1e-10


def test_score_matches_refit_of_a_linear_model_and_groups_collinear_candidates():
    """Linear residual model r = A m + B theta - d: the Gauss-Newton score is the exact misfit reduction."""
    rng = np.random.default_rng(2)
    n = 80
    x = np.linspace(0, 1, n)
    A = np.column_stack([np.ones(n), x])
    cols = {"quad": x ** 2, "quad-copy": 2.0 * x ** 2, "sine": np.sin(7 * x), "neg-quad": -x ** 2,
            "line": 3 * x}
    sigma = 0.01
    d = A @ [1.0, 2.0] + 0.3 * x ** 2 + sigma * rng.standard_normal(n)
    m = np.linalg.lstsq(A, d, rcond=None)[0]
    r = A @ m - d
    res = Residuals(r, 1.0, {"bin": (x * 4).astype(int).clip(0, 3)}, np.zeros(n), sigma=sigma)
    cands = [Candidate(k, "constitutive", k, (k,), (0.0,), (math.inf,)) for k in cols]
    lin = Linearisation(res, A, {k: v[:, None] for k, v in cols.items()})
    scores = {s.name: s for s in score_candidates(lin, cands, n_params=2)}
    full = np.column_stack([A, cols["quad"]])
    S1 = float(np.sum((full @ np.linalg.lstsq(full, d, rcond=None)[0] - d) ** 2))
    assert scores["quad"].predicted_misfit == pytest.approx(S1, rel=1e-9)
    assert scores["quad"].step[0] == pytest.approx(np.linalg.lstsq(full, d, rcond=None)[0][2], rel=1e-8)
    assert scores["quad"].significant and scores["quad"].rank in (1, 2)
    assert set(scores["quad"].group) == {"quad", "quad-copy"}  # the data cannot tell them apart
    assert scores["neg-quad"].reduction == 0.0 and "neg-quad" not in scores["quad"].group  # one-sided
    assert "neg-quad" in scores["quad"].opposite
    assert scores["line"].visibility == pytest.approx(0.0, abs=1e-10)  # absorbed by the model
    assert not scores["line"].significant
    # the score's gradient is the adjoint dS/dtheta = 2 B^T r
    assert scores["sine"].gradient[0] == pytest.approx(2 * np.sin(7 * x) @ r)
    an = analyse(res, 2, alpha=0.01)
    assert an.sigma_source == "known" and an.runs.p_value < 1e-3  # the missing x^2 leaves a sign pattern
    # nested test of the refit agrees with the score's
    t = nested_test(res.misfit, S1, n, 3, 1, sigma)
    assert t.statistic == pytest.approx(scores["quad"].statistic, rel=1e-9)


# -- the shear problem: candidate columns ---------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["homogeneous", "fe"])
def test_candidate_columns_match_finite_differences(kind):
    """dr/dtheta_e at theta_e = 0 (one adjoint pass) against a forward difference in theta_e >= 0."""
    shears = np.array([0.1, 0.2, 0.3])
    truth = get_parameter_set("ho2009", "ho")
    data = synthetic_data(make_shear_model(kind, 1, "ho"), truth, modes=("FS", "SF", "NS"), shears=shears)
    prob = ShearDiscovery(data, kind, 1, "ho-ti", options={"max_iter": 0})
    fit = prob.fit(prob.initial_model())
    cands = prob.candidates(fit.model)
    lin = prob.linearise(fit, cands)
    rf = prob.restriction(fit.model)
    base = rf.full(rf.controls.join(fit.params))
    names = prob.problem.param_names

    def residuals(x):
        ev = prob.problem.misfit_evaluation(x, jacobian=False)
        return np.concatenate([ev.residuals[md] for md in prob.problem.modes])

    r0 = residuals(base)
    for c in cands:
        if c.name == "compressibility":
            assert np.max(np.abs(lin.columns[c.name])) < 1e-10  # incompressible: unseen
            continue
        h = 1e-6
        x = base.copy()
        x[names.index(c.parameters[0])] += h
        fd = (residuals(x) - r0) / h
        col = lin.columns[c.name][:, 0]
        assert np.max(np.abs(col - fd)) <= 1e-4 * max(np.max(np.abs(col)), 1e-8), c.name


def test_restriction_gradient_taylor_at_zero_amplitudes():
    data = synthetic_data(HomogeneousShearModel("ho"), HO2009, shears=SHEARS)
    prob = ShearDiscovery(data, "homogeneous", law="ho-ti+s+fs+n")
    model = prob.initial_model()
    rf = prob.restriction(model)
    m = rf.controls.join({**prob.init, "a_s": 0.0, "a_fs": 0.0, "a_n": 0.0})
    dm = np.where(np.isin(rf.free, ["a_s", "a_fs", "a_n"]), 0.5, 0.1 * m)  # amplitudes move into a >= 0
    t = rf.taylor_test(m, dm, h0=0.05, steps=4)
    assert min(t.rates_1) > 1.8


# -- hidden effects ------------------------------------------------------------------------------------------

def test_orthotropic_data_fitted_transversely_isotropic_names_sheet_terms():
    data = synthetic_data(HomogeneousShearModel("ho"), HO2009, shears=SHEARS)
    res = discover(ShearDiscovery(data, "homogeneous", law="ho-ti"))
    steps = res.steps()
    assert set(res.added) == {"sheet", "fibre-sheet"}
    assert all(s["rank"] == 1 for s in steps)
    for s in steps:
        assert s["misfit_after"] < s["misfit_before"]
    assert steps[0]["relative_drop"] >= 0.8  # the first true effect alone already removes >= 80 %
    assert res.final.misfit <= 1e-8 * res.initial.misfit
    final = res.final.params
    for k, v in HO2009.items():
        assert final[k] == pytest.approx(v, rel=1e-4), k
    # the last round scores nothing significant, and reports the compressibility term as unseen
    last = res.rounds[-1]
    assert last.added is None and not any(s.significant for s in last.scores)
    assert next(s for s in last.scores if s.name == "compressibility").visibility == 0.0
    d = res.to_dict()
    for s in d["steps"]:
        assert {"effect", "score", "misfit_before", "misfit_after"} <= set(s)
    assert d["final_misfit"] == pytest.approx(res.final.misfit)


def test_noisy_orthotropic_data_still_names_sheet_terms():
    data = synthetic_data(HomogeneousShearModel("ho"), HO2009, shears=SHEARS, noise=0.02, seed=3)
    res = discover(ShearDiscovery(data, "homogeneous", law="ho-ti", noise_model="relative"))
    assert set(res.added) == {"sheet", "fibre-sheet"}
    assert 1 - res.final.misfit / res.initial.misfit >= 0.8
    assert res.rounds[-1].added is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_negative_control_noisy_data_of_the_fitted_model_names_nothing(seed):
    ti = get_parameter_set("ho2009", "ho-ti")
    data = synthetic_data(HomogeneousShearModel("ho-ti"), ti, shears=SHEARS, noise=0.03, seed=seed)
    res = discover(ShearDiscovery(data, "homogeneous", law="ho-ti", noise_model="relative"))
    assert res.added == []
    assert not any(s.significant for s in res.rounds[0].scores)


def test_known_noise_level_is_used_as_the_yardstick():
    ti = get_parameter_set("ho2009", "ho-ti")
    clean = synthetic_data(HomogeneousShearModel("ho-ti"), ti, shears=SHEARS)
    rng = np.random.default_rng(5)
    from cardiac_nlp.experiments.shear.data import ShearData
    sigma = 0.2
    noisy = ShearData({m: (c.shear, c.force_mN + sigma * rng.standard_normal(c.shear.size))
                       for m, c in clean.curves.items()})
    res = discover(ShearDiscovery(noisy, "homogeneous", law="ho-ti", noise=sigma))
    assert res.added == []
    assert res.final_analysis.sigma_source == "known"
    assert res.final_analysis.chi_square.p_value > 1e-3  # the misfit is what sigma = 0.2 mN explains


def test_dokos_data_from_a_transversely_isotropic_start():
    res = discover(ShearDiscovery(load_builtin_dokos(), "homogeneous", law="ho-ti"))
    assert set(res.added[:2]) == {"sheet", "fibre-sheet"}
    assert res.final.misfit < 0.05 * res.initial.misfit
    assert res.final.result.report["I_mN"] < 2.0


# -- command line -------------------------------------------------------------------------------------------

def test_discover_command_json_contract(tmp_path, capsys):
    out = tmp_path / "disc"
    code = main(["discover", "--problem", "shear", "--data", "builtin", "--law", "ho-ti", "--out", str(out),
                 "--json", "--quiet"])
    assert code == 0
    d = json.loads(capsys.readouterr().out)
    assert d["steps"] and {"effect", "score", "misfit_before", "misfit_after"} <= set(d["steps"][0])
    assert d["final_misfit"] == pytest.approx(d["steps"][-1]["misfit_after"])
    for name in ("discovery.json", "report.md", "residual_maps.png", "scores.png", "discovery_curves.png"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "discovery.json").read_text())
    assert saved["final_misfit"] == pytest.approx(d["final_misfit"])
    assert "fibre-sheet" in (out / "report.md").read_text()


def test_resumed_discovery_takes_the_same_path(tmp_path):
    from cardiac_nlp.runtime.checkpoint import Checkpoint

    data = synthetic_data(HomogeneousShearModel("ho"), HO2009, shears=SHEARS, noise=0.01, seed=2)
    first = discover(ShearDiscovery(data, "homogeneous", law="ho-ti"), checkpoint=Checkpoint(tmp_path, {"x": 1}))
    again = discover(ShearDiscovery(data, "homogeneous", law="ho-ti"), checkpoint=Checkpoint(tmp_path, {"x": 1}))
    assert again.added == first.added
    assert again.final.misfit == pytest.approx(first.final.misfit, rel=1e-8)


@pytest.mark.parametrize("argv, message", [
    (["--alpha", "2"], "expected a number in (0, 1)"),
    (["--candidates", "sheet,warp"], "unknown candidate(s) warp"),
    (["--law", "guccione"], "Holzapfel-Ogden-type law"),
    (["--law", "ho-ti+vol"], "volumetric"),
    (["--noise", "-1"], "expected a positive number"),
])
def test_discover_bad_input_exits_2(tmp_path, capsys, argv, message):
    code = main(["discover", "--problem", "shear", "--out", str(tmp_path / "x")] + argv)
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_fe_cube_orthotropic_data_fitted_transversely_isotropic_names_sheet_terms():
    shears = np.linspace(0.0, 0.4, 9)[1:]
    data = synthetic_data(make_shear_model("fe", 1, "ho"), HO2009, shears=shears)
    res = discover(ShearDiscovery(data, "fe", 1, "ho-ti"))
    assert set(res.added) == {"sheet", "fibre-sheet"}
    assert res.steps()[0]["relative_drop"] >= 0.7
    assert res.final.misfit <= 1e-8 * res.initial.misfit
    for k, v in HO2009.items():
        assert res.final.params[k] == pytest.approx(v, rel=1e-4), k


def _linear_problem(seed=0):
    """r = A m + b_e theta_e - d with the twin candidates x^2 and x^2 (1 + 1e-4 x): a problem-agnostic run."""
    from cardiac_nlp.discovery.loop import DiscoveryProblem, Fit
    from cardiac_nlp.nlp.controls import Controls
    from cardiac_nlp.nlp.minimize import minimize
    from cardiac_nlp.nlp.reduced import Evaluation, ReducedFunctional

    rng = np.random.default_rng(seed)
    n = 120
    x = np.linspace(0, 1, n)
    columns = {"m0": np.ones(n), "m1": x, "quad": x ** 2, "quad-twin": x ** 2 * (1 + 1e-4 * x), "sine": np.sin(9 * x)}
    sigma = 0.01
    d = 1.0 + 2.0 * x + 0.3 * x ** 2 + sigma * rng.standard_normal(n)

    class LS(ReducedFunctional):
        supports_gauss_newton = True

        def __init__(self, names):
            super().__init__(Controls(names, [-10.0 if k.startswith("m") else 0.0 for k in names], 10.0))
            self.A = np.column_stack([columns[k] for k in names])

        def compute(self, m, *, gradient, gauss_newton):
            r = self.A @ m - d
            return Evaluation(float(r @ r), 2 * self.A.T @ r, 2 * self.A.T @ self.A)

    class Linear(DiscoveryProblem):
        region_by = ("half",)
        units = "-"
        title = "linear"

        def initial_model(self):
            return ("m0", "m1")

        def candidates(self, model):
            return [Candidate(k, "constitutive", k, (k,), (0.0,), (math.inf,)) for k in ("quad", "quad-twin", "sine")
                    if k not in model]

        def extend(self, model, candidate):
            return model + (candidate.name,)

        def fit(self, model, start=None):
            rf = LS(model)
            m0 = [dict(start or {}).get(k, 0.0) for k in model]
            res = minimize(rf, m0, method="ipopt", hessian="gauss-newton", scaling="none",
                           options={"tol": 1e-12})
            m = rf.controls.join(res.params)
            r = rf.A @ m - d
            return Fit(model, res, Residuals(r, 1.0, {"half": (x > 0.5).astype(int)}, np.zeros(n)), len(model),
                       "+".join(model), dict(res.params))

        def linearise(self, fit, candidates):
            A = np.column_stack([columns[k] for k in fit.model])
            return Linearisation(fit.residuals, A, {c.name: columns[c.name][:, None] for c in candidates})

    return Linear()


def test_loop_on_a_linear_problem_names_the_indistinguishable_twin():
    res = discover(_linear_problem())
    assert len(res.added) == 1 and res.added[0] in ("quad", "quad-twin")
    other = ({"quad", "quad-twin"} - set(res.added)).pop()
    step = res.steps()[0]
    assert other in step["group"] and other in step["ambiguous_with"]
    assert step["relative_drop"] > 0.8
    assert "sine" not in res.added
