"""IPOPT's C interface (ipopt_capi): same answers as cyipopt.Problem, evaluation errors and stops."""
import cyipopt
import numpy as np
import pytest

from cardiac_nlp.nlp.ipopt_capi import IpoptCProblem


class Toy:
    """min (x-1)^2 + x0 x1  s.t.  x0+x1+x2 = 1,  x0^2 + x2^2 = 0.5,  -10 <= x <= 10 (solution (0.5, 0, 0.5))."""

    def __init__(self):
        self.calls = 0
        self.iterations = 0

    def objective(self, x):
        self.calls += 1
        return float(np.sum((x - 1) ** 2) + x[0] * x[1])

    def gradient(self, x):
        g = 2 * (x - 1)
        g[0] += x[1]
        g[1] += x[0]
        return g

    def constraints(self, x):
        return np.array([x.sum(), x[0] ** 2 + x[2] ** 2])

    def jacobianstructure(self):
        return np.array([0, 0, 0, 1, 1]), np.array([0, 1, 2, 0, 2])

    def jacobian(self, x):
        return np.array([1.0, 1.0, 1.0, 2 * x[0], 2 * x[2]])

    def hessianstructure(self):
        return np.array([0, 1, 1, 2]), np.array([0, 0, 1, 2])

    def hessian(self, x, lam, obj_factor):
        return np.array([2 * obj_factor + 2 * lam[1], obj_factor, 2 * obj_factor, 2 * obj_factor + 2 * lam[1]])

    def intermediate(self, alg_mod, iter_count, *rest):
        self.iterations = iter_count


def _solve(cls, obj, x0=np.zeros(3), **options):
    p = cls(n=3, m=2, problem_obj=obj, lb=-10 * np.ones(3), ub=10 * np.ones(3), cl=[1.0, 0.5], cu=[1.0, 0.5])
    for k, v in {"print_level": 0, "sb": "yes", "tol": 1e-10, **options}.items():
        p.add_option(k, v)
    return p.solve(x0)


def test_same_solution_and_multipliers_as_cyipopt():
    x_c, info_c = _solve(IpoptCProblem, Toy())
    x_y, info_y = _solve(cyipopt.Problem, Toy())
    assert info_c["status"] == info_y["status"] == 0
    np.testing.assert_allclose(x_c, [0.5, 0.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(x_c, x_y, atol=1e-12)
    np.testing.assert_allclose(info_c["mult_g"], info_y["mult_g"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(info_c["mult_x_L"], info_y["mult_x_L"], atol=1e-12)
    assert info_c["obj_val"] == pytest.approx(info_y["obj_val"], rel=1e-14)
    assert info_c["status_msg"].startswith("Algorithm terminated successfully")


def test_integer_value_for_a_numeric_option_and_limited_memory_without_hessian():
    toy = Toy()

    class NoHessian:  # the callbacks of a limited-memory problem: no hessian, no hessianstructure
        objective, gradient, constraints = toy.objective, toy.gradient, toy.constraints
        jacobian, jacobianstructure = toy.jacobian, toy.jacobianstructure

    obj = NoHessian()
    x, info = _solve(IpoptCProblem, obj, hessian_approximation="limited-memory", constr_mult_init_max=0)
    assert info["status"] == 0
    np.testing.assert_allclose(x, [0.5, 0.0, 0.5], atol=1e-7)


def test_evaluation_error_shortens_the_step():
    class Fragile(Toy):
        refused = 0

        def objective(self, x):  # the first two trial points fail: IPOPT must back off, not stop
            if self.calls in (1, 2):
                self.calls += 1
                self.refused += 1
                raise cyipopt.CyIpoptEvaluationError("outside the domain")
            return super().objective(x)

    obj = Fragile()
    x, info = _solve(IpoptCProblem, obj, x0=np.array([0.0, 0.0, 0.0]))
    assert obj.refused > 0
    assert info["status"] == 0
    np.testing.assert_allclose(x, [0.5, 0.0, 0.5], atol=1e-7)


def test_other_exceptions_stop_ipopt_and_are_raised():
    class Broken(Toy):
        def jacobian(self, x):
            if self.iterations >= 2:
                raise RuntimeError("kernel failed")
            return super().jacobian(x)

    with pytest.raises(RuntimeError, match="kernel failed"):
        _solve(IpoptCProblem, Broken())


def test_intermediate_false_is_a_user_stop():
    class Stopper(Toy):
        def intermediate(self, alg_mod, iter_count, *rest):
            return iter_count < 2

    x, info = _solve(IpoptCProblem, Stopper())
    assert info["status"] == 5


def test_current_iterate_in_the_intermediate_callback_matches_cyipopt():
    class Recording(Toy):
        def __init__(self):
            super().__init__()
            self.problem, self.iterates = None, []

        def intermediate(self, alg_mod, iter_count, *rest):
            it = self.problem.get_current_iterate(scaled=False)
            self.iterates.append((it["x"].copy(), it["g"].copy(), it["mult_g"].copy()))

    runs = {}
    for cls in (IpoptCProblem, cyipopt.Problem):
        obj = Recording()
        p = cls(n=3, m=2, problem_obj=obj, lb=-10 * np.ones(3), ub=10 * np.ones(3), cl=[1.0, 0.5], cu=[1.0, 0.5])
        obj.problem = p
        for k, v in {"print_level": 0, "sb": "yes", "tol": 1e-10}.items():
            p.add_option(k, v)
        p.solve(np.zeros(3))
        runs[cls] = obj.iterates
    ours, theirs = runs[IpoptCProblem], runs[cyipopt.Problem]
    assert len(ours) == len(theirs) > 2
    for a, b in zip(ours, theirs):
        for u, v in zip(a, b):
            np.testing.assert_allclose(u, v, atol=1e-12)
    np.testing.assert_allclose(ours[-1][0], [0.5, 0.0, 0.5], atol=1e-8)
    with pytest.raises(RuntimeError, match="during solve"):
        IpoptCProblem(n=3, m=2, problem_obj=Toy(), lb=-np.ones(3), ub=np.ones(3), cl=[1.0, 0.5],
                      cu=[1.0, 0.5]).get_current_iterate()
