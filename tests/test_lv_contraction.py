"""Paper II contraction assimilation: noise model, error measures, L-corner, gradients and Gauss-Newton
matrices of the contraction and passive functionals, the multi-point workflow and its CLI.

Default tests run on a 62-vertex human-sized ellipsoid (resolution 4,8,1) and the 38-vertex land2015 mesh;
``-m slow`` runs the thesis-size checks on the 2,668-vertex mesh (Taylor test with >= 2,500 controls, Table
3.2 errors, regional vs global gamma).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import types

import numpy as np
import pytest

from cardiac_nlp.cli.main import main
from cardiac_nlp.experiments.lv import contraction as lv
from cardiac_nlp.experiments.lv import contraction_errors as ce
from cardiac_nlp.experiments.lv import contraction_synthetic as cs
from cardiac_nlp.nlp.controls import Controls
from cardiac_nlp.nlp.lcurve import l_corner
from cardiac_nlp.nlp.reduced import Evaluation, ReducedFunctional

TINY = (4, 8, 1)


# ------------------------------------------------------------------------------------------ noise model
def test_strain_noise_is_a_drift_corrected_random_walk_with_table_3_1_steps():
    rng = np.random.default_rng(1)
    times = np.arange(1.0, 9.0)
    samples = np.array([cs.strain_noise(rng, times, n_segments=17) for _ in range(600)])  # (s, 8, 17, 3)
    x = samples.transpose(0, 2, 1, 3).reshape(-1, 8, 3)  # (samples x segments, points, crl)
    n = times.size + 1  # the cycle closes one step after the last point
    for k in range(8):
        frac = (k + 1) / n
        cov = np.cov(x[:, k, :].T)
        expected = (k + 1) * (1 - frac) * cs.TABLE_3_1_COVARIANCE  # Gaussian bridge of the steps
        assert np.abs(x[:, k, :].mean(axis=0)).max() < 4 * np.sqrt(expected.diagonal().max() / x.shape[0])
        assert np.allclose(cov, expected, rtol=0.12, atol=0.06 * expected.max())
    # without the correction the mean drift of Table 3.1 accumulates: check the raw walk once
    raw = np.cumsum(np.random.default_rng(2).multivariate_normal(cs.TABLE_3_1_MEAN, cs.TABLE_3_1_COVARIANCE,
                                                                 size=(4000, 9)), axis=1)
    assert np.allclose(raw[:, -1].mean(axis=0), 9 * cs.TABLE_3_1_MEAN, atol=0.004)


def test_volume_noise_has_the_thesis_spread():
    v = cs.volume_noise(np.random.default_rng(0), 20000)
    assert abs(v.mean()) < 0.1 and v.std() == pytest.approx(4.3, rel=0.02)


# ------------------------------------------------------------------------------------------ L-corner
def test_l_corner_finds_the_maximum_curvature_of_an_l_curve_either_direction():
    # Tikhonov on a diagonal problem: singular values s, data b; x_lam = s b / (s^2 + lam)
    s = np.logspace(0, -6, 40)
    b = s * np.ones_like(s) + 1e-4 * np.random.default_rng(0).standard_normal(s.size)
    lam = np.logspace(-12, 0, 25)
    res = np.array([np.linalg.norm(lm / (s ** 2 + lm) * b) for lm in lam])
    sol = np.array([np.linalg.norm(s * b / (s ** 2 + lm)) for lm in lam])
    c = l_corner(res, sol)
    assert 0 < c.index < lam.size - 1
    # the corner is where the noise floor (1e-4 * sqrt(40) ~ 6e-4) meets the solution norm plateau
    assert 1e-10 <= lam[c.index] <= 1e-6
    assert l_corner(res[::-1], sol[::-1]).index == lam.size - 1 - c.index
    assert l_corner([1.0, 2.0], [2.0, 1.0]).index == 0  # too short: no curvature


# ------------------------------------------------------------------------------------------ error measures
@pytest.fixture(scope="module")
def tiny_model():
    return lv.contraction_model(size=None, resolution=TINY)


def test_segment_average_is_exact_for_p1_fields(tiny_model):
    mesh = tiny_model.geometry.mesh
    z = mesh.points[:, 2]
    got = tiny_model.segment_average @ z
    vol = np.abs(mesh.cell_volumes())
    cent = mesh.points[mesh.cells].mean(axis=1)[:, 2]
    seg = tiny_model.geometry.segments
    for i, s in enumerate(tiny_model.segment_ids):
        sel = seg == s
        assert got[i] == pytest.approx(np.sum(vol[sel] * cent[sel]) / vol[sel].sum(), rel=1e-12)


def test_gamma_and_displacement_errors_on_known_fields(tiny_model):
    nv = tiny_model.n_vertices
    true = np.vstack([np.full(nv, 0.1), np.full(nv, 0.2)])
    err = ce.gamma_error(1.1 * true, true, tiny_model.segment_average)
    # point 2: |0.22 - 0.2| / 0.2 = 0.1 in every segment; point 1: 0.01 / 0.2
    assert err["gamma_err"] == pytest.approx(0.1, rel=1e-12)
    assert err["per_point"] == pytest.approx([0.05, 0.1], rel=1e-12)
    n_u = tiny_model.mechanics.space.n_u
    w = np.zeros((2, tiny_model.mechanics.space.n_dofs))
    w2 = w.copy()
    w2[1, :n_u] = np.tile([0.3, 0.4, 0.0], n_u // 3)
    d = ce.displacement_error(w2, w, n_u)
    assert d["u_err_mm"] == pytest.approx(0.5) and d["per_point_mm"] == pytest.approx([0.0, 0.5])
    m = ce.mean_misfits([{"strain": 51e-4, "volume": 0.04, "regularisation": 2.0},
                         {"strain": 0.0, "volume": 0.01, "regularisation": 0.0}], 51)
    assert m["I_strain_mean"] == pytest.approx(0.5e-4) and m["I_vol_mean"] == pytest.approx(0.15)
    assert m["grad_gamma_sq_mean"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------ gradients
@pytest.fixture(scope="module")
def coarse_state():
    return lv.make_lv_problem(resolution=(3, 6, 1))


def test_gamma_gradient_taylor_and_gauss_newton_jacobian(coarse_state):
    p = coarse_state
    rf = lv.ContractionMisfit(p)
    rng = np.random.default_rng(0)
    g0 = 0.03 + 0.01 * rng.random(p.n_gamma)
    d = rng.standard_normal(p.n_gamma)
    tt = rf.taylor_test(g0, d, h0=1e-2)
    assert min(tt.rates_1) > 1.9
    ev = rf.evaluate(g0, gradient=True, gauss_newton=True)
    adj = lv.ContractionMisfit(p).gradient(g0)
    assert np.abs(ev.gradient - adj).max() <= 1e-10 * np.abs(adj).max()  # the adjoint gradient beside GN
    J = rf.residual_jacobian(g0)
    h = 1e-6
    # central differences at h = 1e-6 need states converged far below the fits' Newton tolerance
    tight = lv.ContractionMisfit(dataclasses.replace(p, newton=lv.newton_options(atol=1e-9)))
    fd = (p.residuals(tight.state(g0 + h * d)) - p.residuals(tight.state(g0 - h * d))) / (2 * h)
    assert np.abs(J @ d - fd).max() <= 1e-6 * np.abs(fd).max()
    r = p.residuals(rf.state(g0))
    assert np.abs(2 * J.T @ r + p.pull_back(2 * p.lam * (p.K_reg @ p.gamma_field(g0)))
                  - adj).max() <= 1e-8 * np.abs(adj).max()  # J^T r == the adjoint gradient
    G = np.asarray(ev.gauss_newton)
    exact = 2 * J.T @ J + 2 * p.lam * p.K_reg.toarray()
    # the Gauss-Newton block is solved to GAUSS_NEWTON_RTOL: G is exact to about that
    assert np.allclose(G, G.T) and np.abs(G - exact).max() <= 10 * lv.GAUSS_NEWTON_RTOL * np.abs(exact).max()


def test_global_gamma_is_one_control_with_a_consistent_gradient(coarse_state):
    p = coarse_state
    pg = lv.LVContractionProblem(p.mechanics, p.volume, p.strain, p.V_obs, p.eps_obs, p.alpha, p.lam, p.gamma_max,
                                 p.K_reg, p.pressure, w_passive=p.w_passive, representation="global")
    rf = lv.ContractionMisfit(pg)
    assert rf.n_controls == 1
    tt = rf.taylor_test(np.array([0.04]), np.array([1.0]), h0=1e-2)
    assert min(tt.rates_1) > 1.9
    ev = rf.evaluate([0.04], gradient=True, gauss_newton=True)
    # a constant gamma has no gradient: its regularisation is round-off of the stiffness matrix's row sums
    round_off = 1e-13 * 0.04 ** 2 * np.abs(p.K_reg).sum()
    assert np.asarray(ev.gauss_newton).shape == (1, 1) and abs(ev.report["parts"]["regularisation"]) < round_off


def test_failed_forward_solve_is_an_infeasible_point_not_a_crash(coarse_state):
    from cardiac_nlp.errors import ConvergenceError

    from dataclasses import replace

    rf = lv.ContractionMisfit(replace(coarse_state, max_gamma_increment=0.3))  # fail in few homotopy steps
    with pytest.raises(ConvergenceError):
        rf.evaluate(np.full(coarse_state.n_gamma, 0.9), gradient=True)  # full shortening under pressure
    assert rf.failures == 1
    assert np.isfinite(rf(np.full(coarse_state.n_gamma, 0.02)))  # the functional recovers from its last state


def test_passive_misfit_gradient_and_recovery_of_a_and_a_f(tiny_model):
    from cardiac_nlp.experiments.lv import contraction_passive as cp
    from cardiac_nlp.experiments.lv.model import PAPER2_MATERIAL

    tiny_model.set_material(PAPER2_MATERIAL)
    p = [0.93, 2.0, 4.8]
    truth = cs.simulate(tiny_model, p, np.zeros((3, tiny_model.n_vertices)))
    V, eps = truth[1], [tiny_model.strain.values(w) for w in truth[0]]
    rf = cp.AtrialSystoleMisfit(tiny_model, p, V, eps, alpha=0.5)
    m = np.array([1.5, 2.2])
    tt = rf.taylor_test(m, np.array([0.3, -0.2]), h0=1e-2)
    assert min(tt.rates_1) > 1.9
    weighted = cp.AtrialSystoleMisfit(tiny_model, p, V, eps, alpha=0.5, strain_covariance="table-3.1")
    tt = weighted.taylor_test(m, np.array([0.3, -0.2]), h0=1e-2)
    assert min(tt.rates_1) > 1.9 and weighted(m) != pytest.approx(rf(m), rel=1e-3)
    # per-point noise variances (the bridge model) divide each point's whitened strain misfit
    bridged = cp.AtrialSystoleMisfit(tiny_model, p, V, eps, alpha=0.0, strain_covariance="table-3.1",
                                     strain_variances=[0.5, 1.0, 2.0])
    parts = [cp.AtrialSystoleMisfit(tiny_model, [pk], [Vk], [ek], alpha=0.0, strain_covariance="table-3.1")
             for pk, Vk, ek in zip(p, V, eps)]
    assert bridged(m) == pytest.approx(sum(f(m) / v for f, v in zip(parts, [0.5, 1.0, 2.0])), rel=1e-8)
    fit = cp.fit_passive(tiny_model, p, V, {**PAPER2_MATERIAL, "a": 1.5, "a_f": 2.2}, strains=eps, alpha=0.5)
    assert fit.success
    assert fit.params["a"] == pytest.approx(PAPER2_MATERIAL["a"], rel=1e-4)
    assert fit.params["a_f"] == pytest.approx(PAPER2_MATERIAL["a_f"], rel=1e-4)
    assert -1 < fit.report["identifiability"]["correlation"] < 1
    tiny_model.set_material(PAPER2_MATERIAL)


class _NoisyExponentialFit(ReducedFunctional):
    """Least squares a exp(a_f t) against noisy data (a residual left at the optimum, so Gauss-Newton converges
    linearly) whose misfit values carry a relative rounding of ``rounding``, as a misfit of states solved to a
    Newton tolerance does; the gradient and Gauss-Newton matrix are exact."""

    supports_gauss_newton = True

    def __init__(self, rounding: float):
        super().__init__(Controls(["a", "a_f"], lower=0.0, upper=np.inf))
        self.rounding = rounding
        self.t = np.linspace(0.1, 1.0, 12)
        self.y = 1.3 * np.exp(2.6 * self.t) + np.random.default_rng(3).normal(0.0, 5.0, self.t.size)

    def compute(self, m, *, gradient, gauss_newton):
        e = np.exp(m[1] * self.t)
        r = m[0] * e - self.y
        J = np.column_stack([e, m[0] * self.t * e])
        h = int.from_bytes(hashlib.sha1(np.asarray(m, float).tobytes()).digest()[:8], "little") / 2 ** 63 - 1
        return Evaluation(float(r @ r) * (1 + self.rounding * h), 2 * J.T @ r if gradient else None,
                          2 * J.T @ J if gauss_newton else None)


def test_passive_fit_stops_at_the_rounding_level_of_its_misfit():
    """The a, a_f fit ends once the misfit has stopped changing (acceptable_tol 1e-4, change 1e-7) instead of
    line-searching on rounding (seed 3 of the noisy medium ventricle: 13 iterations in 23 min)."""
    from cardiac_nlp.experiments.lv.contraction_passive import PASSIVE_IPOPT_OPTIONS
    from cardiac_nlp.nlp.minimize import minimize

    def fit(rounding, options):
        rf = _NoisyExponentialFit(rounding)
        res = minimize(rf, [1.0, 2.0], method="ipopt", hessian="gauss-newton", scaling="log", options=options)
        return res, rf.evaluations

    exact, _ = fit(0.0, {"tol": 1e-12, "max_iter": 200})
    noisy, n_noisy = fit(1e-8, PASSIVE_IPOPT_OPTIONS)
    tight, n_tight = fit(1e-8, {**PASSIVE_IPOPT_OPTIONS, "acceptable_tol": 1e-6, "acceptable_obj_change_tol": 1e-8})
    assert noisy.success and noisy.iterations <= 8
    for k in ("a", "a_f"):  # a, a_f correlated by -0.99 here (0.39 on the ventricle): 5e-4 off the optimum
        assert noisy.params[k] == pytest.approx(exact.params[k], rel=1e-3)
    assert tight.iterations >= 2 * noisy.iterations and n_tight >= 2 * n_noisy


def test_bridge_noise_model_weighs_each_point_by_its_variance(tiny_data, monkeypatch):
    """With ``strain_noise = "bridge"`` the gamma fit of point k is built with v_k of the drift-corrected walk."""
    from cardiac_nlp.experiments.lv import contraction_assimilation as ca
    from cardiac_nlp.experiments.lv import strain_weighting as sw
    from cardiac_nlp.experiments.lv.data import load_measurements

    meas = load_measurements(tiny_data / "strains.csv", tiny_data / "volumes.csv")
    seen = {}

    class Built(Exception):
        pass

    def capture(model, **kw):
        seen.update(kw)
        raise Built

    monkeypatch.setattr(ca, "contraction_problem", capture)
    model = types.SimpleNamespace(segment_ids=list(range(1, 18)))
    v = sw.strain_noise_variances(meas.times, "bridge")
    for k in (3, 7):
        with pytest.raises(Built):
            ca.fit_point(model, meas, k, ca.AssimilationSettings(strain_noise="bridge"), None, None, {}, {})
        assert seen["strain_variance"] == pytest.approx(v[k], rel=1e-12)
    assert v[3] > v[7]  # mid-cycle strains are noisier than those near the closing of the cycle
    with pytest.raises(Built):
        ca.fit_point(model, meas, 3, ca.AssimilationSettings(), None, None, {}, {})
    assert seen["strain_variance"] == 1.0

    # bridge-sequential: the strains less rho_k times the previous residual, weighed by the conditional variance
    rho, cond = sw.strain_noise_prediction(meas.times, "bridge-sequential")
    residual = np.linspace(-0.01, 0.02, 51)
    residual[5] = np.nan  # a strain missing at point k - 1 leaves that entry of point k as measured
    settings = ca.AssimilationSettings(strain_noise="bridge-sequential")
    with pytest.raises(Built):
        ca.fit_point(model, meas, 4, settings, None, None, {}, {}, {3: residual})
    expected = meas.strain_vector(4, model.segment_ids) - rho[4] * np.nan_to_num(residual)
    np.testing.assert_allclose(seen["strains"], expected, rtol=0, atol=1e-15)
    assert seen["strains"][5] == meas.strain_vector(4, model.segment_ids)[5]
    assert seen["strain_variance"] == pytest.approx(cond[4], rel=1e-12) and cond[4] < v[4] / 2
    with pytest.raises(Built):  # called on its own (a lambda sweep): the marginal variance, strains as measured
        ca.fit_point(model, meas, 4, settings, None, None, {}, {})
    assert seen["strain_variance"] == pytest.approx(v[4], rel=1e-12)
    np.testing.assert_array_equal(seen["strains"], meas.strain_vector(4, model.segment_ids))


# ------------------------------------------------------------------------------------------ CLI workflow
def _run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("lvsyn") / "clean"
    code = main(["lv", "synthetic", "--case", "contraction", "--resolution", "4,8,1", "--out", str(out), "--json",
                 "--quiet"])
    assert code == 0
    return out


def test_lv_synthetic_writes_the_files_a_user_brings(tiny_data):
    from cardiac_nlp.experiments.lv.data import load_measurements

    info = json.loads((tiny_data / "synthetic.json").read_text())
    for key in ("mesh", "strains", "volumes", "truth"):
        assert key in info
    meas = load_measurements(info["strains"], info["volumes"])
    assert meas.n_times == 8 and np.allclose(meas.pressure_kPa, cs.PAPER2_PRESSURES)
    truth = cs.read_truth(info["truth"])
    assert truth.gamma.shape[0] == 8 and np.all(truth.gamma[:3] == 0) and truth.gamma[3:].max() > 0.1
    assert (tiny_data / "truth" / "truth.xdmf").is_file() and (tiny_data / "truth" / "truth.h5").is_file()


def test_fit_contraction_recovers_clean_synthetic_data_and_resumes(tiny_data, tmp_path, capsys, monkeypatch):
    from cardiac_nlp.experiments.lv import contraction_assimilation as ca

    args = ["lv", "fit-contraction", "--mesh", str(tiny_data / "mesh.vtu"), "--strains",
            str(tiny_data / "strains.csv"), "--volumes", str(tiny_data / "volumes.csv"), "--truth",
            str(tiny_data / "truth"), "--lam", "1e-4", "--fix-material", "--out", str(tmp_path / "fit"), "--json",
            "--quiet"]
    real = ca.fit_point
    calls = []
    residuals = {}

    def interrupted(model, meas, k, *a, **kw):
        if k == 5 and not calls.count("resumed"):
            raise KeyboardInterrupt
        calls.append(k)
        residuals[k] = a[5][k - 1]  # measured minus model strains of point k - 1 (after a resume: its checkpoint)
        return real(model, meas, k, *a, **kw)

    monkeypatch.setattr(ca, "fit_point", interrupted)
    code, _, _ = _run(args, capsys)
    assert code == 130 and calls == [3, 4] and not (tmp_path / "fit").exists()
    calls.append("resumed")
    code, out, err = _run(args + ["--resume"], capsys)
    assert code == 0, err
    assert [c for c in calls if c != "resumed"] == [3, 4, 5, 6, 7]  # points 4, 5 came from the checkpoints
    assert all(r.shape == (51,) and np.all(np.abs(r) < 0.02) for r in residuals.values())  # clean data
    r = json.loads(out)
    assert [p["point"] for p in r["points"]] == [4, 5, 6, 7, 8]
    # 62 vertices and 52 observations per point: gamma is recovered to 1 % (measured 0.0104), the displacement
    # to 0.48 mm (Table 3.2 on the 2,668-vertex mesh: 0.0212, 1.18 mm); the strains to ~1e-3 rms per strain
    assert r["gamma_err"] < 0.02 and r["u_err_mm"] < 0.7
    assert all(p["I_strain"] < 3e-4 and p["I_vol"] < 1e-6 for p in r["points"])
    for name in ("fields.xdmf", "fields.h5", "fields.npz", "points.csv", "strain_curves.png", "pv_loop.png",
                 "misfits.png", "gamma_bullseye.png", "result.json", "run.log"):
        assert (tmp_path / "fit" / name).is_file(), name


def test_smoothed_fit_refits_each_point_from_both_sides_and_resumes_inside_a_sweep(tiny_data, tmp_path, capsys,
                                                                                   monkeypatch):
    """bridge-smoothed: the sequential pass conditions point k on the points before it, the sweep on all others;
    an interrupt in the sweep resumes at its first unfinished point; clean data stay recovered."""
    from cardiac_nlp.experiments.lv import contraction_assimilation as ca

    args = ["lv", "fit-contraction", "--mesh", str(tiny_data / "mesh.vtu"), "--strains",
            str(tiny_data / "strains.csv"), "--volumes", str(tiny_data / "volumes.csv"), "--truth",
            str(tiny_data / "truth"), "--lam", "1e-4", "--fix-material", "--strain-covariance", "table-3.1",
            "--strain-noise", "bridge-smoothed", "--out", str(tmp_path / "fit"), "--json", "--quiet"]
    real = ca.fit_point
    calls = []

    def interrupted(model, meas, k, *a, **kw):
        known = sorted(a[5])
        if len(known) == 7 and k == 5 and "resumed" not in calls:
            raise KeyboardInterrupt
        calls.append((k, tuple(known)))
        return real(model, meas, k, *a, **kw)

    monkeypatch.setattr(ca, "fit_point", interrupted)
    code, _, _ = _run(args, capsys)
    assert code == 130
    assert calls == [(k, tuple(range(k))) for k in range(3, 8)] + [(3, (0, 1, 2, 4, 5, 6, 7)),
                                                                  (4, (0, 1, 2, 3, 5, 6, 7))]
    calls.append("resumed")
    code, out, err = _run(args + ["--resume"], capsys)
    assert code == 0, err
    assert calls[-3:] == [(k, tuple(j for j in range(8) if j != k)) for k in (5, 6, 7)]
    r = json.loads(out)
    assert [len(p["ipopt_iterations_per_sweep"]) for p in r["points"]] == [2] * 5
    assert r["gamma_err"] < 0.02 and r["u_err_mm"] < 0.7


@pytest.mark.parametrize("extra, needle", [
    (["--alpha", "1.5"], "alpha"),
    (["--lam", "-1"], "lam"),
    (["--gamma", "patchy"], "gamma"),
    (["--sweep", "sideways"], "sweep"),
    (["--hessian", "bfgs"], "hessian"),
    (["--material", "{\"a\": -1, \"b\": 5, \"a_f\": 1, \"b_f\": 5}"], "a"),
    (["--truth", "/nonexistent/truth"], "truth"),
    (["--resolution", "4,x,1"], "resolution"),
    (["--strain-covariance", "table-9"], "strain covariance"),
    (["--strain-covariance", "1,0,0,1,0,-1"], "positive definite"),
    (["--strain-noise", "brownian"], "strain noise"),
])
def test_fit_contraction_bad_options_are_one_line_exit_2(tiny_data, tmp_path, capsys, extra, needle):
    args = ["lv", "fit-contraction", "--mesh", str(tiny_data / "mesh.vtu"), "--strains",
            str(tiny_data / "strains.csv"), "--volumes", str(tiny_data / "volumes.csv"), "--out", str(tmp_path / "o")]
    code, out, err = _run(args + extra, capsys)
    lines = [l for l in err.splitlines() if l.strip()]
    assert code == 2 and out == "" and len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "o").exists()


def test_fit_contraction_malformed_strains_name_file_row_and_column(tiny_data, tmp_path, capsys):
    bad = tmp_path / "strains.csv"
    text = (tiny_data / "strains.csv").read_text().splitlines()
    text[5] = text[5].rsplit(",", 1)[0] + ",oops"
    bad.write_text("\n".join(text) + "\n")
    code, _, err = _run(["lv", "fit-contraction", "--mesh", str(tiny_data / "mesh.vtu"), "--strains", str(bad),
                         "--volumes", str(tiny_data / "volumes.csv"), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "strains.csv" in err and "row 6" in err and "strain" in err


def test_lv_synthetic_unknown_case_is_one_line_exit_2(tmp_path, capsys):
    code, out, err = _run(["lv", "synthetic", "--case", "contractoin", "--out", str(tmp_path / "s")], capsys)
    assert code == 2 and "contraction" in err and not (tmp_path / "s").exists()


def test_truth_of_another_mesh_is_an_input_error(tiny_data, tmp_path, capsys):
    code, _, err = _run(["lv", "fit-contraction", "--resolution", "4,9,1", "--strains",
                         str(tiny_data / "strains.csv"), "--volumes", str(tiny_data / "volumes.csv"), "--truth",
                         str(tiny_data / "truth"), "--fix-material", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "truth" in err


# ------------------------------------------------------------------------------------------ thesis size
@pytest.mark.slow
def test_taylor_test_of_the_gamma_gradient_with_2500_controls():
    model = lv.contraction_model(size="medium")
    assert model.n_vertices >= 2500
    syn_gamma = lv.gaussian_wave(model.geometry.mesh, 0.1, 0.5, 0.3)
    res = cs.simulate(model, [1.0], syn_gamma[None])
    p = lv.contraction_problem(model, pressure=1.0, volume_mL=res[1][0] * 1.02,
                               strains=model.strain.values(res[0][0]) + 0.01, alpha=0.8, lam=0.01)
    rf = lv.ContractionMisfit(p, w_start=res[0][0], start_inputs=p.inputs(syn_gamma))
    d = np.random.default_rng(0).standard_normal(model.n_vertices) * 0.02
    tt = rf.taylor_test(syn_gamma, d, h0=0.5, steps=4)
    assert min(tt.rates_1) >= 1.9, tt
