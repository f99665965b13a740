"""The reduced-space contract: controls -> objective, gradient, Gauss-Newton matrix (pyadjoint style).

A :class:`ReducedFunctional` is J(m) = J(w(m), m) with the states w(m) eliminated (forward solves) and the
gradient from the adjoint.  A problem plugs in by subclassing it:

.. code-block:: python

    class MyMisfit(ReducedFunctional):
        supports_gauss_newton = True                        # optional

        def __init__(self, ...):
            super().__init__(Controls([("gamma", n)], lower=0.0, upper=0.9))

        def compute(self, m, *, gradient, gauss_newton) -> Evaluation:
            ...                                             # forward solves, adjoints
            return Evaluation(value, grad, gn, report={"volume_misfit": ...})

``compute`` may return more than asked (e.g. the gradient with every forward solve, which then costs no
second solve when the optimiser asks for it) and raises :class:`~cardiac_nlp.errors.ConvergenceError`
when a forward solve fails: the drivers (:mod:`cardiac_nlp.nlp.minimize`) turn that into an infeasible
point (a shorter step).  The Gauss-Newton matrix may be a dense array or a scipy sparse matrix; a
subclass whose matrix has a fixed sparsity pattern returns it from :meth:`gauss_newton_pattern` so that the
IPOPT driver does not treat it as dense.  :meth:`hessp` (exact Hessian-vector products) is optional too.

The base class caches the last evaluations by control vector (IPOPT asks for f, grad f and the Hessian at
the same point), counts distinct points and failures, and keeps no per-evaluation copy of the controls,
so its memory stays O(n) for fields of 10^4 values.

:func:`taylor_test` is the contract of a gradient (thesis eq. 2.21): the remainder
|J(m + h dm) - J(m) - h dJ.dm| must fall as h^2.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import ConvergenceError
from .controls import Controls


@dataclass
class Evaluation:
    """J and its derivatives at m (physical controls); ``report`` holds problem quantities at m."""

    value: float
    gradient: np.ndarray | None = None
    gauss_newton: object | None = None  # (n, n) ndarray or scipy.sparse matrix
    report: dict = field(default_factory=dict)


class ReducedFunctional:
    """Base class of every reduced-space problem (see the module docstring)."""

    #: the subclass's ``compute`` returns a Gauss-Newton matrix when asked
    supports_gauss_newton: bool = False
    #: the subclass implements :meth:`hessp`
    supports_hessp: bool = False
    #: number of cached evaluations
    cache_size: int = 4
    #: the subclass computes the gradient with every forward solve (cheap where the adjoint reuses Newton's
    #: factorisation); drivers switch it off when they difference the objective instead
    eager_gradient: bool = False
    #: largest change of any control between an optimiser's iterate and its trial points (None: no limit).
    #: IPOPT's drivers reject a longer trial point before evaluating it, and the line search shortens the
    #: step; for functionals whose forward solve costs grow with the step (homotopies)
    max_trial_step: float | None = None

    def __init__(self, controls: Controls):
        self.controls = controls
        self.failures = 0
        self._cache: OrderedDict[bytes, Evaluation] = OrderedDict()
        self._points: set[int] = set()  # hashes of the distinct points asked for a value / a gradient
        self._gradient_points: set[int] = set()

    @property
    def evaluations(self) -> int:
        """Distinct points at which the objective was asked for."""
        return len(self._points)

    @property
    def gradient_evaluations(self) -> int:
        """Distinct points at which the gradient was asked for."""
        return len(self._gradient_points)

    def reset_counters(self) -> None:
        self._points.clear()
        self._gradient_points.clear()
        self.failures = 0

    # -- to implement -----------------------------------------------------------------------------------
    def compute(self, m: np.ndarray, *, gradient: bool, gauss_newton: bool) -> Evaluation:  # pragma: no cover
        raise NotImplementedError

    def hessp(self, m: np.ndarray, v: np.ndarray) -> np.ndarray:  # pragma: no cover - optional
        raise NotImplementedError(f"{type(self).__name__} gives no Hessian-vector products")

    def gauss_newton_pattern(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(rows, cols) of the lower triangle of the Gauss-Newton matrix, or None for a dense matrix."""
        return None

    # -- cached evaluation ------------------------------------------------------------------------------
    @property
    def n_controls(self) -> int:
        return self.controls.n

    @staticmethod
    def _key(m) -> bytes:
        return np.asarray(m, float).reshape(-1).tobytes()

    def cached(self, m) -> Evaluation | None:
        """The cached :class:`Evaluation` at m, None if m was not evaluated or has left the cache."""
        return self._cache.get(self._key(m))

    def evaluate(self, m, *, gradient: bool = True, gauss_newton: bool = False) -> Evaluation:
        """The (cached) :class:`Evaluation` at m with at least what is asked for."""
        m = np.asarray(m, float).reshape(-1)
        key = self._key(m)
        self._points.add(hash(key))
        if gradient:
            self._gradient_points.add(hash(key))
        hit = self._cache.get(key)
        if hit is not None and (hit.gradient is not None or not gradient) and \
                (hit.gauss_newton is not None or not gauss_newton):
            self._cache.move_to_end(key)
            return hit
        try:
            ev = self.compute(m.copy(), gradient=gradient, gauss_newton=gauss_newton)
            if not math.isfinite(ev.value) or (ev.gradient is not None and not np.all(np.isfinite(ev.gradient))):
                raise ConvergenceError("the objective or its gradient is not finite at this point")
        except ConvergenceError:
            self.failures += 1
            raise
        self._cache[key] = ev
        self._cache.move_to_end(key)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return ev

    def __call__(self, m) -> float:
        return self.evaluate(m, gradient=False).value

    def gradient(self, m) -> np.ndarray:
        return np.array(self.evaluate(m, gradient=True).gradient, float)

    def value_and_gradient(self, m) -> tuple[float, np.ndarray]:
        ev = self.evaluate(m, gradient=True)
        return ev.value, np.array(ev.gradient, float)

    def gauss_newton(self, m):
        if not self.supports_gauss_newton:
            raise NotImplementedError(f"{type(self).__name__} gives no Gauss-Newton matrix")
        return self.evaluate(m, gradient=True, gauss_newton=True).gauss_newton

    def report(self, m) -> dict:
        """Problem quantities at m (from the evaluation there)."""
        return dict(self.evaluate(m, gradient=False).report)

    def taylor_test(self, m, dm, **kw) -> "TaylorResult":
        m = np.asarray(m, float)
        return taylor_test(self, self.gradient(m), m, np.asarray(dm, float), **kw)


@dataclass
class TaylorResult:
    h: list
    remainders_0: list  # |J(x+h dx) - J(x)|            -> order 1
    remainders_1: list  # |J(x+h dx) - J(x) - h g.dx|   -> order 2
    rates_0: list = field(default_factory=list)
    rates_1: list = field(default_factory=list)

    @property
    def min_rate(self) -> float:
        return float(min(self.rates_1)) if self.rates_1 else float("nan")


def taylor_test(value: Callable[[np.ndarray], float], gradient: np.ndarray, x: np.ndarray, dx: np.ndarray,
                h0: float = 1e-2, steps: int = 4, factor: float = 0.5) -> TaylorResult:
    """Second-order Taylor remainder test of ``gradient`` at ``x`` in direction ``dx``."""
    j0 = value(x)
    gdx = float(np.dot(gradient, dx))
    hs, r0, r1 = [], [], []
    h = h0
    for _ in range(steps):
        jh = value(x + h * dx)
        hs.append(h)
        r0.append(abs(jh - j0))
        r1.append(abs(jh - j0 - h * gdx))
        h *= factor

    def rates(r):
        return [float(np.log(r[i] / r[i + 1]) / np.log(1 / factor)) if r[i + 1] > 0 and r[i] > 0 else float("inf")
                for i in range(len(r) - 1)]
    return TaylorResult(hs, r0, r1, rates(r0), rates(r1))


__all__ = ["Evaluation", "ReducedFunctional", "TaylorResult", "taylor_test"]
