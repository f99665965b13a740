"""Strain-misfit weighting by the noise covariance: the whitening, its marginal for missing strains, the
covariance specs a user gives, and the whitened misfit in both solve paths (objective and gradient)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cardiac_nlp.errors import InputError
from cardiac_nlp.experiments.lv import strain_weighting as sw


def test_whitening_is_the_normalised_inverse_covariance_per_segment():
    S = sw.TABLE_3_1_COVARIANCE
    s = np.trace(S) / 3
    rng = np.random.default_rng(0)
    d = rng.standard_normal(3 * 4)
    M = sw.strain_whitening(S, np.ones(12, bool))
    expected = sum(s * seg @ np.linalg.solve(S, seg) for seg in d.reshape(4, 3))
    assert np.sum((M @ d) ** 2) == pytest.approx(expected, rel=1e-12)
    # an isotropic covariance is eq. 3.14's equal weights, whatever its size
    assert np.allclose(sw.strain_whitening(4e-4 * np.eye(3), np.ones(6, bool)).toarray(), np.eye(6))


def test_missing_strains_use_the_marginal_covariance_of_the_measured_ones():
    S = sw.TABLE_3_1_COVARIANCE
    s = np.trace(S) / 3
    measured = np.array([True, False, True, False, False, False, True, True, True])
    M = sw.strain_whitening(S, measured)
    assert M.shape == (5, 5)  # segment 2 unmeasured: no rows
    d = np.arange(1.0, 6.0)
    sub = S[np.ix_([0, 2], [0, 2])]
    expected = s * d[:2] @ np.linalg.solve(sub, d[:2]) + s * d[2:] @ np.linalg.solve(S, d[2:])
    assert np.sum((M @ d) ** 2) == pytest.approx(expected, rel=1e-12)


def test_covariance_specs_and_their_errors():
    assert sw.strain_covariance(None) is None and sw.strain_covariance("identity") is None
    assert np.array_equal(sw.strain_covariance("Table-3.1"), sw.TABLE_3_1_COVARIANCE)
    six = sw.strain_covariance("1.43e-4,0.73e-4,0.66e-4,6.8e-4,6.31e-4,7.26e-4")
    assert np.allclose(six, sw.TABLE_3_1_COVARIANCE, rtol=1e-12, atol=0)
    for bad, needle in [("table-9", "unknown strain covariance"), ("1,2,3", "6 entries"),
                        ([[1, 0, 0], [0, 1, 0], [0, 0, -1]], "positive definite"),
                        ("1,2,0,1,0,1", "positive definite"), ([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]], "symmetric")]:
        with pytest.raises(InputError, match=needle):
            sw.strain_covariance(bad)


def test_bridge_variances_are_those_of_the_generated_noise():
    """v_k of the drift-corrected random walk against the covariance of 4,000 generated noise histories."""
    from cardiac_nlp.experiments.lv.contraction_synthetic import strain_noise

    times = np.arange(1.0, 9.0)
    v = sw.strain_noise_variances(times, "bridge")
    assert np.allclose(v, [k * (9 - k) / 9 for k in range(1, 9)], rtol=1e-12)
    rng = np.random.default_rng(3)
    W = np.concatenate([strain_noise(rng, times) for _ in range(235)], axis=1)  # (8, 3995, 3)
    S = sw.TABLE_3_1_COVARIANCE
    for k in range(times.size):
        sample = np.cov(W[k].T)
        assert np.allclose(sample, v[k] * S, rtol=0.1, atol=0.1 * v[k] * np.abs(S).max()), k
    # unevenly spaced points: the general formula, checked the same way
    times = np.array([1.0, 1.5, 4.0, 6.0])
    v = sw.strain_noise_variances(times, "bridge")
    W = np.concatenate([strain_noise(rng, times) for _ in range(235)], axis=1)
    for k in range(times.size):
        assert np.trace(np.cov(W[k].T)) == pytest.approx(v[k] * np.trace(S), rel=0.1), k
    assert np.array_equal(sw.strain_noise_variances(times), np.ones(4))



def test_sequential_prediction_is_the_regression_of_the_generated_noise_on_the_previous_point():
    """rho_k and the conditional variance factor of the bridge against 3,995 generated noise histories: the
    least-squares regression of e_k on e_(k-1) and the covariance of what it leaves, even and uneven times."""
    from cardiac_nlp.experiments.lv.contraction_synthetic import strain_noise

    S = sw.TABLE_3_1_COVARIANCE
    rng = np.random.default_rng(5)
    for times in (np.arange(1.0, 9.0), np.array([1.0, 1.5, 4.0, 6.0])):
        rho, var = sw.strain_noise_prediction(times, "bridge-sequential")
        v = sw.strain_noise_variances(times, "bridge-sequential")
        assert rho[0] == 0.0 and var[0] == v[0] and np.all(var[1:] < v[1:])
        W = np.concatenate([strain_noise(rng, times) for _ in range(235)], axis=1)  # (n_t, 3995, 3)
        W = W - W.mean(axis=1, keepdims=True)
        for k in range(1, times.size):
            x, y = W[k - 1].reshape(-1), W[k].reshape(-1)
            r = (x @ y) / (x @ x)
            assert r == pytest.approx(rho[k], abs=0.03), k
            left = W[k] - rho[k] * W[k - 1]
            assert np.trace(np.cov(left.T)) == pytest.approx(var[k] * np.trace(S), rel=0.1), k
    n = 8
    rho, var = sw.strain_noise_prediction(np.arange(1.0, n + 1), "bridge-sequential")
    assert np.allclose(rho[1:], [(n + 1 - k) / (n + 2 - k) for k in range(2, n + 1)], rtol=1e-12)
    assert np.allclose(var[1:], rho[1:], rtol=1e-12)
    for model in ("independent", "bridge"):
        rho, var = sw.strain_noise_prediction(np.arange(1.0, n + 1), model)
        assert not rho.any() and np.array_equal(var, sw.strain_noise_variances(np.arange(1.0, n + 1), model))


def test_conditioning_on_both_sides_is_the_regression_of_the_generated_noise_on_the_neighbours():
    """strain_noise_conditional: on the points before k it is rho_k and the sequential variance; on all other
    points it is the regression of e_k on e_(k-1), e_(k+1) of 3,995 generated histories (even spacing: the
    mean of the neighbours, variance factor 1/2, the tridiagonal precision of the bridge)."""
    from cardiac_nlp.experiments.lv.contraction_synthetic import strain_noise

    S = sw.TABLE_3_1_COVARIANCE
    rng = np.random.default_rng(7)
    for times in (np.arange(1.0, 9.0), np.array([1.0, 1.5, 4.0, 6.0, 6.5])):
        n = times.size
        C = sw.strain_noise_covariance(times, "bridge-smoothed")
        assert np.allclose(np.diag(C), sw.strain_noise_variances(times, "bridge"), rtol=1e-12)
        P = np.linalg.inv(C)
        even = np.allclose(np.diff(times), 1.0)
        if even:  # a Markov chain: tridiagonal precision, and the past enters through the previous point alone
            assert np.allclose(P[np.abs(np.subtract.outer(range(n), range(n))) > 1], 0.0, atol=1e-9)
        rho, var = sw.strain_noise_prediction(times, "bridge-sequential")
        W = np.concatenate([strain_noise(rng, times) for _ in range(235)], axis=1)
        W = W - W.mean(axis=1, keepdims=True)
        for k in range(1, n):
            w, v = sw.strain_noise_conditional(times, "bridge-sequential", k, range(k))
            if even:
                assert np.allclose(w, np.eye(k)[-1] * rho[k], atol=1e-12) and v == pytest.approx(var[k], rel=1e-12)
            assert v <= var[k] + 1e-12  # the whole past predicts at least as well as the previous point
            others = [j for j in range(n) if j != k]
            w, v = sw.strain_noise_conditional(times, "bridge-smoothed", k, others)
            assert v == pytest.approx(1.0 / P[k, k], rel=1e-10) and v <= var[k] + 1e-12
            X = np.stack([W[j].reshape(-1) for j in others], axis=1)
            coef = np.linalg.lstsq(X, W[k].reshape(-1), rcond=None)[0]
            assert np.allclose(coef, w, atol=0.04), (k, coef, w)
            left = W[k] - np.tensordot(w, W[others], axes=1)
            assert np.trace(np.cov(left.T)) == pytest.approx(v * np.trace(S), rel=0.1), k
    w, v = sw.strain_noise_conditional(np.arange(1.0, 9.0), "bridge-smoothed", 4, [0, 1, 2, 3, 5, 6, 7])
    assert np.allclose(w, [0, 0, 0, 0.5, 0.5, 0, 0], atol=1e-12) and v == pytest.approx(0.5, rel=1e-12)
    for model in ("independent", "bridge"):  # no conditioning: the marginal variance
        w, v = sw.strain_noise_conditional(np.arange(1.0, 9.0), model, 4, [3, 5])
        assert not w.any() and v == sw.strain_noise_variances(np.arange(1.0, 9.0), model)[4]
    with pytest.raises(ValueError):
        sw.strain_noise_conditional(np.arange(1.0, 9.0), "bridge-smoothed", 4, [4])


def test_point_variance_scales_the_whitening_and_bad_times_are_refused():
    S = sw.TABLE_3_1_COVARIANCE
    measured = np.ones(6, bool)
    M1, M2 = sw.strain_whitening(S, measured), sw.strain_whitening(S, measured, 2.0)
    assert np.allclose(M2.toarray(), M1.toarray() / np.sqrt(2.0), rtol=1e-12)
    assert sw.strain_whitening(None, measured) is None  # eq. 3.14 unweighted: no matrix at all
    assert np.allclose(sw.strain_whitening(None, measured, 4.0).toarray(), 0.5 * np.eye(6))
    with pytest.raises(InputError, match="volumes.csv.*reference frame"):
        sw.strain_noise_variances([0.0, 1.0, 2.0], "bridge", source="volumes.csv")
    with pytest.raises(InputError, match="unknown strain noise model"):
        sw.strain_noise_variances([1.0, 2.0], "brownian")


@pytest.fixture(scope="module")
def weighted_lv():
    from cardiac_nlp.experiments.lv import contraction as lv

    p = lv.make_lv_problem(resolution=(3, 6, 1))
    return dataclasses.replace(p, strain_covariance="table-3.1")


def test_whitened_contraction_gradient_taylor_and_residuals(weighted_lv):
    from cardiac_nlp.experiments.lv import contraction as lv

    p = weighted_lv
    rf = lv.ContractionMisfit(p)
    rng = np.random.default_rng(1)
    g0 = 0.03 + 0.01 * rng.random(p.n_gamma)
    tt = rf.taylor_test(g0, rng.standard_normal(p.n_gamma), h0=2e-3)
    assert min(tt.rates_1) > 1.9, tt
    w = rf.state(g0)
    parts = p.objective_parts(w, g0)
    r = p.residuals(w)
    # |r|^2 is the whitened data part; the thesis's unweighted I_strain is reported beside it
    assert r @ r == pytest.approx(p.alpha * parts["volume"] + (1 - p.alpha) * parts["strain_weighted"], rel=1e-12)
    assert parts["strain_weighted"] != pytest.approx(parts["strain"], rel=1e-3)
    J = rf.residual_jacobian(g0)
    adj = rf.gradient(g0)
    assert np.abs(2 * J.T @ r + 2 * p.lam * (p.K_reg @ g0) - adj).max() <= 1e-8 * np.abs(adj).max()


def test_whitened_misfit_is_the_same_in_the_full_space_model(weighted_lv):
    import pyomo.environ as pyo

    from cardiac_nlp.experiments.lv import contraction as lv
    from cardiac_nlp.experiments.lv import contraction_fullspace as lvf

    tight = dataclasses.replace(weighted_lv, newton=lv.newton_options(atol=1e-9))
    nlp = lvf.build_full_space(tight, 0.03)
    parts = tight.objective_parts(nlp.state_vector(), nlp.gamma())
    assert pyo.value(nlp.model.misfit) == pytest.approx(parts["total"], rel=1e-10)
