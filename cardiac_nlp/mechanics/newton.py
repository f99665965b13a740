"""Newton's method with a globalised step and load/homotopy continuation with a predictor (thesis Algorithm 1).

* :func:`newton_solve` -- Newton on the free dofs.  Every iteration is one evaluation of the residual with the
  point tangents, one assembly of K into the problem's fixed pattern and one solve of K dw = -R: by GMRES
  preconditioned with the last numeric factorisation while that converges in at most 20 iterations
  (``reuse_factorization``; the factorisation may come from an earlier iteration or from the previous
  continuation step), else by a new numeric factorisation (the symbolic analysis is reused), which then
  becomes the preconditioner.  A GMRES solve whose rate after 5 iterations cannot reach the tolerance is
  abandoned, and that Newton solve refactorises from then on (the shear cube from rest).  The solves are
  inexact Newton steps: relative residual eta_k = min(1e-4, 0.01 ||R_k|| / ||R_0||) (``forcing``), which keeps
  the quadratic convergence (same iteration counts, states equal to 1e-15) and lets GMRES with an older
  factorisation and the refinement of inexact factors (single precision; the symmetric part of the LV's
  follower-pressure tangent, ``nonsymmetric_factorization``) stop early.  A trial state is evaluated once and, when accepted, its point
  tangents give the next K, so the line search costs nothing while full steps are taken.  Steps that invert
  elements (J <= 0 at a quadrature point) or produce NaN are shortened; the last factorisation is kept for
  reuse (the adjoint, the continuation predictor) and the tangent at the returned state is assembled on demand.
* :class:`ContinuationSolver` -- moves any inputs (pressure, gamma field, Dirichlet values, material
  parameters) from their current to target values in M = ceil(max|Delta| / delta_max) equal increments
  (Algorithm 1), predicting each new state from the last one, halving the increment on failure instead of
  giving up, with a cache of converged states keyed by the inputs.  Failure after ``max_halvings`` ends in
  :class:`~cardiac_nlp.errors.ConvergenceError`, which optimisers turn into an "infeasible point".

Globalisation (``NewtonOptions.merit``, ``watchdog``).  The incompressible problem is a saddle point: the
state w = (u, p) makes the Lagrangian  L = int psi(F) + p (J - 1)  stationary, not minimal, so L is no merit
function (the Newton direction need not descend on it, and L is linear in p).  The residual norm ||R|| is a
merit for any Newton direction, but it adds displacement rows (mN) to pressure rows (mm^3) and, far from the
solution, it grows along Newton steps that do converge (the Land beam's first step raises it 30-fold, then
Newton converges quadratically), so a monotone test on it backtracks good steps: Newton crawls.  Therefore:

  * non-monotone watchdog (Chamberlain et al. 1982): after a full step, the next full step is accepted when
    it is admissible and ||R|| stays below ``watchdog_growth`` times the best residual so far; if Newton is
    not below the best residual again within ``watchdog`` iterations it returns to that best state and goes
    on monotonically.  Plain Newton's speed where plain Newton converges, a safeguard where it does not.
  * otherwise a backtracking line search whose default merit ``"natural"`` accepts a step of length lambda
    when either the residual decreases sufficiently, ||R(w + lambda dw)|| <= (1 - 1e-4 lambda) ||R(w)||, or
    the natural monotonicity test of affine-covariant Newton methods (Deuflhard 2004, NLEQ-ERR) holds: the
    simplified Newton correction dw_bar = -K(w)^{-1} R(w + lambda dw) (one extra solve with the factorisation
    at hand) is shorter than the Newton correction, ||dw_bar|| <= (1 - lambda/4) ||dw||.  This test lives in
    the state space, where it is invariant to the scaling of the equations; the norm weighs the displacement
    and pressure blocks by the size of their Newton corrections, so it is free of units.  A rejected step is
    shortened to Deuflhard's estimate lambda' = lambda^2 ||dw|| / (2 ||dw_bar - (1 - lambda) dw||), kept in
    [lambda/4, lambda/2]; after a damped step the next one starts from Deuflhard's a-priori estimate, at
    least twice the last damping.

``merit="residual"`` replaces the natural test by the plain monotone backtracking on ||R||; ``watchdog=0``
makes the iteration monotone; ``line_search=False`` accepts every admissible step (J > 0 and finite),
halving only steps that invert elements.

Predictor (``ContinuationSolver(predictor=...)``).  ``"tangent"`` (default): the Euler predictor
w + dw_pred, K dw_pred = -(R(w; new loads) + K_FD Delta w_D), solved with the factorisation of the last Newton
iteration (one solve, no new factorisation), which also lifts new Dirichlet values into the interior;
``"secant"``: linear extrapolation through the last two converged states (the first increment of a path takes
the tangent when a factorisation is at hand); ``"none"``: the last state.

``ContinuationSolver(intermediate_rtol=...)`` stops the increments before the last one at that fraction of their
initial residual: only the end of the path is returned, and a state that is one Newton correction from the
path is as good a start for the next increment as a converged one.
"""
from __future__ import annotations

import hashlib
import logging
import math
import time
from collections import OrderedDict
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from ..errors import ConvergenceError, InputError, SolverError
from .linear_solver import PRECISIONS, Factorization, LaggedKrylovSolver, factorize
from .problem import Inputs, Linearization, MechanicsProblem

log = logging.getLogger(__name__)

MERITS = ("natural", "residual")
#: a predicted state whose simplified Newton correction is longer than this multiple of the predicted increment
#: is discarded (the linearisation no longer describes the step; e.g. a prediction from a state far from
#: equilibrium).  Slender structures give ratios above 1 for predictions that still save iterations.
PREDICTOR_MAX_THETA = 10.0
PREDICTORS = ("tangent", "secant", "none")
#: smallest symmetric problem (free dofs) that Newton factorises in single precision by default
SINGLE_PRECISION_MIN_DOFS = 20_000
NONSYMMETRIC_FACTORIZATIONS = ("lu", "symmetric-part", "auto")
#: loosest relative residual of an inexact Newton step (``NewtonOptions.forcing``)
FORCING_MAX = 1e-4


@dataclass
class NewtonOptions:
    atol: float = 1e-10
    rtol: float = 1e-11
    max_iter: int = 25
    line_search: bool = True
    max_backtracks: int = 10
    linear_solver: str | None = None
    #: step acceptance: "natural" (residual decrease or natural monotonicity) or "residual" (monotone ||R||)
    merit: str = "natural"
    #: non-monotone watchdog: a full step may raise ||R|| (up to ``watchdog_growth`` times the best residual so
    #: far) if Newton gets below the best residual within ``watchdog`` iterations; otherwise it returns to the
    #: best state and continues monotonically; 0 = monotone
    watchdog: int = 3
    watchdog_growth: float = 1e4
    #: solve K dw = -R by GMRES preconditioned with the last factorisation (of this solve, or the one handed
    #: in by the continuation) instead of refactorising, while GMRES reaches ``krylov_rtol`` within
    #: ``krylov_max_iter`` iterations; otherwise (and whenever no factorisation is at hand) factorise K
    reuse_factorization: bool = True
    krylov_rtol: float = 1e-13
    krylov_max_iter: int = 20
    #: "single": factorise K in single precision (PARDISO; about half the time) and refine each solve in double
    #: precision to the accuracy of a double-precision factorisation; a refinement that stalls refactorises in
    #: double for the rest of the solve.  "double": double-precision factors.  "auto": single for symmetric
    #: tangents of at least ``SINGLE_PRECISION_MIN_DOFS`` free dofs, where the factorisation dominates (the
    #: LDL^T of the Dirichlet/spring problems: shear cube N = 12, 49,072 dofs, 19-24 % less time per Newton
    #: iteration, same iterates), double otherwise: on small problems the refinement sweeps of the many
    #: adjoint and Gauss-Newton solves per factorisation cost more than the factorisation saves (the reduced
    #: shear fit at N = 2 took 1.8x longer); the non-symmetric LV tangents use their symmetric part instead
    #: (below: a single-precision LU of the medium LV was slower than the double one, 7.1 against 6.3 s)
    factorization_precision: str = "auto"
    #: non-symmetric tangents (follower pressure): "symmetric-part" factorises (K + K^T) / 2 by PARDISO's
    #: LDL^T and refines each solve against K (:class:`~.linear_solver.PardisoFactorization`; the medium LV,
    #: 57,373 free dofs, ||K - K^T|| = 2.8e-4 ||K||: 2.3-3.1 s against 6.1-6.4 s for the LU, 36 M against 73 M
    #: entries in the factors, three digits per sweep), "lu" the LU of K; "auto": the symmetric part, falling
    #: back to the LU for the rest of the solve when the refinement stalls (K too far from symmetric: the Land
    #: beam under its large follower pressure)
    nonsymmetric_factorization: str = "auto"
    #: inexact Newton (Dembo, Eisenstat and Steihaug 1982): the linear solves of iteration k stop at the
    #: relative residual eta_k = min(FORCING_MAX, forcing ||R_k|| / ||R_0||).  eta_k = O(||R_k||) keeps the
    #: quadratic convergence; what it saves are the refinement sweeps of single-precision solves and GMRES
    #: iterations with a lagged factorisation (double-precision substitutions are exact anyway).  0: every
    #: solve as exact as the factorisation allows
    forcing: float = 1e-2

    def __post_init__(self):
        if self.merit not in MERITS:
            raise InputError(f"unknown Newton merit '{self.merit}'", field="merit", fix=f"choose {' or '.join(MERITS)}")
        if self.factorization_precision not in PRECISIONS + ("auto",):
            raise InputError(f"unknown factorisation precision '{self.factorization_precision}'",
                             field="factorization_precision", fix=f"choose auto, {' or '.join(PRECISIONS)}")
        if self.nonsymmetric_factorization not in NONSYMMETRIC_FACTORIZATIONS:
            raise InputError(f"unknown non-symmetric factorisation '{self.nonsymmetric_factorization}'",
                             field="nonsymmetric_factorization", fix=f"choose {', '.join(NONSYMMETRIC_FACTORIZATIONS)}")


@dataclass
class NewtonResult:
    w: np.ndarray
    converged: bool
    iterations: int
    residual_norm: float
    history: list = field(default_factory=list)
    factorization: Factorization | None = None  # the last one used: of K at this or an earlier iterate
    #: residual evaluations (line-search trials included) and the accepted damping factor of each iteration
    evaluations: int = 0
    damping: list = field(default_factory=list)
    linearization: Linearization | None = field(default=None, repr=False)
    #: numeric factorisations done, and Newton steps solved by GMRES with an earlier factorisation
    factorizations: int = 0
    krylov_steps: int = 0
    #: wall seconds spent in each phase (``NEWTON_PHASES``); the rest of the solve is bookkeeping
    seconds: dict = field(default_factory=dict)
    #: the :class:`FactorizationKind` the solve ended with (after any fallback): where the next solve of the
    #: same problem starts
    kind: FactorizationKind | None = None

    @property
    def tangent(self):
        """K_FF at the returned state (assembled on first use from the last evaluation)."""
        K = self.__dict__.get("_tangent")
        if K is None and self.linearization is not None:
            K = self.linearization.tangent()
            self.linearization.release_point_data()
            self.__dict__["_tangent"] = K
        return K

    @tangent.setter
    def tangent(self, K):
        self.__dict__["_tangent"] = K


#: phases timed by :func:`newton_solve`: evaluations of the residual and point state (``evaluations`` of
#: them, line-search trials included), tangent matrix assembly (one per iteration), numeric factorisations
#: (with the symbolic analysis of a new pattern), and the solves with a factorisation (substitutions, GMRES
#: iterations with a lagged factorisation, simplified Newton corrections)
NEWTON_PHASES = ("evaluation", "tangent", "factorization", "linear_solve")


class _Clock:
    """Accumulates wall seconds per phase: ``with clock("tangent"): ...``."""

    def __init__(self):
        self.seconds = dict.fromkeys(NEWTON_PHASES, 0.0)

    @contextmanager
    def __call__(self, phase: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - t0


def _norm(v: np.ndarray) -> float:
    """||v||; inf (without a warning) for a trial state whose residual entries are finite but square to overflow."""
    with np.errstate(over="ignore"):
        return float(np.linalg.norm(v))


def _block_weights(problem: MechanicsProblem, dw: np.ndarray) -> np.ndarray:
    """Weights of the free dofs making the displacement and pressure blocks of ``dw`` equally long."""
    is_p = problem.free >= problem.space.n_u
    wts = np.empty(dw.size)
    for mask in (~is_p, is_p):
        if mask.any():
            nb = float(np.linalg.norm(dw[mask]))
            wts[mask] = 1.0 / nb if nb > 0 else 1.0
    return wts


def newton_solve(problem: MechanicsProblem, w0: np.ndarray, inputs: Inputs | None = None,
                 options: NewtonOptions | None = None, *, factorization: Factorization | None = None,
                 kind: FactorizationKind | None = None) -> NewtonResult:
    """Newton's method from ``w0`` at ``inputs`` (module docstring).  ``factorization``: of a nearby tangent
    (e.g. the last one of the previous continuation step), the preconditioner of the first GMRES solve when
    ``options.reuse_factorization``; ``kind``: the factorisation to start with (default: the options'; a
    continuation passes on the ``kind`` of its last result, so that a fallback is not tried again)."""
    opt = options or NewtonOptions()
    inputs = inputs or problem.inputs
    free = problem.free
    clock = _Clock()
    w = np.array(w0, float, copy=True)
    it = 0
    n_eval = 0
    damping: list[float] = []
    history: list[float] = []
    fac = None
    n_fact, n_krylov = 0, 0
    rn = float("inf")
    lin = None
    kind = kind or resolved_factorization(problem, opt)

    def result(converged: bool = False) -> NewtonResult:
        # failures clear ``lin`` first: their last evaluation is of no use to the caller
        return NewtonResult(w, converged, it, rn, history, fac, n_eval, damping, linearization=lin,
                            factorizations=n_fact, krylov_steps=n_krylov, seconds=clock.seconds, kind=kind)

    target = problem.apply_dirichlet(w, inputs)
    jump = target - w
    if np.any(jump != 0):
        # first Newton step with the Dirichlet increment lifted into the interior (avoids inverted elements)
        it = 1
        lifted = _lifted_step(problem, w, target, jump, inputs, opt, clock, kind)
        n_eval += 1
        if lifted is None:
            w = target
            return result()
        w, fac, n_fact, kind = lifted
        damping.append(1.0)
    with clock("evaluation"):
        lin = problem.evaluate(w, inputs)
    n_eval += 1
    R = lin.residual
    r0 = rn = _norm(R)
    history.append(rn)
    if not np.isfinite(rn) or lin.min_jacobian <= 0:
        lin = None
        return result()
    tol = max(opt.atol, opt.rtol * r0)
    # preconditioner of the GMRES steps: the lifted step's factorisation, else the one handed in
    lagged = (fac or factorization) if opt.reuse_factorization else None
    lag_allowed = opt.reuse_factorization
    step_solver = None
    last = None  # (dw, dw_bar, lambda) of a damped previous iteration, for the a-priori damping estimate
    watchdog = opt.watchdog if opt.line_search else 0
    best = (w, rn)  # the watchdog's reference: the state with the smallest residual so far
    relaxed = 0  # iterations since a relaxed step left the best state (0: monotone so far)
    while rn > tol and it < opt.max_iter:
        it += 1
        eta = min(FORCING_MAX, opt.forcing * rn / r0) if opt.forcing > 0 and r0 > 0 else None
        if watchdog > 0 and relaxed >= watchdog:
            # the relaxed step was not followed by progress within the watchdog's iterations: back to the best
            # state, monotone from here on
            w = best[0]
            with clock("evaluation"):
                lin = problem.evaluate(w, inputs)
            n_eval += 1
            R, rn = lin.residual, best[1]
            watchdog, relaxed, last = 0, 0, None
        with clock("tangent"):
            K = lin.tangent()
        dw = None
        if lag_allowed and lagged is not None and lagged.current:
            solver = LaggedKrylovSolver(K, lagged, opt.krylov_rtol, opt.krylov_max_iter)
            try:
                with clock("linear_solve"):
                    dw = -solver.solve(R, rtol=eta)
                fac, step_solver = lagged, solver
                n_krylov += 1
                if solver.iterations > opt.krylov_max_iter // 2:
                    lagged = None  # the tangent has moved away from the factorised one: refactorise next time
            except SolverError as exc:
                log.debug("%s: refactorising, no lagged factorisation for the rest of this solve", exc)
                dw, lag_allowed = None, False
        if dw is None:
            try:
                fac, dw, kind, k = _factor_solve(problem, K, R, opt, clock, kind, eta)
                n_fact += k
                step_solver = fac
                dw = -dw
            except SolverError as exc:
                log.debug("linear solve failed: %s", exc)
                lin = None
                return result()
            if opt.reuse_factorization:
                lagged = fac
        if not np.all(np.isfinite(dw)):
            lin = None
            return result()
        lin.release_point_data()
        step = None
        entered = False
        tried_full = False
        if watchdog > 0 and relaxed == 0 and last is None:
            tried_full = True
            # non-monotone full step: accepted when admissible and not absurdly worse than the best state
            w_try = w.copy()
            w_try[free] += dw
            with clock("evaluation"):
                lin_try = problem.evaluate(w_try, inputs)
            n_eval += 1
            rn_try = _norm(lin_try.residual) if lin_try.admissible else math.inf
            if rn_try <= (1 - 1e-4) * best[1] or rn_try < opt.atol:
                step = _Step(w_try, lin_try, 1.0, 0)
            elif rn_try <= opt.watchdog_growth * best[1]:
                step, relaxed, entered = _Step(w_try, lin_try, 1.0, 0), 1, True
            else:
                del lin_try
        if step is None:
            lam0 = 0.5 if tried_full else 1.0
            if last is not None:  # Deuflhard: lambda_0 = min(1, ||dw_k-1|| ||dw_bar_k|| lambda_k-1 / (||dw_bar_k - dw_k|| ||dw_k||))
                dw_prev, dw_bar, lam_prev = last
                wts = _block_weights(problem, dw)
                den = _norm(wts * (dw_bar - dw)) * _norm(wts * dw)
                num = _norm(wts * dw_prev) * _norm(wts * dw_bar) * lam_prev
                lam0 = min(1.0, max(num / den if den > 0 else 1.0, 2 * lam_prev))
            step = _line_search(problem, w, dw, R, rn, step_solver, inputs, opt, lam0, clock, eta)
            n_eval += step.evaluations
            if step.linearization is None:
                lin = None
                return result()
        lam = step.lam
        damping.append(lam)
        w, lin = step.w, step.linearization
        R = lin.residual
        rn = _norm(R)
        history.append(rn)
        if rn <= (1 - 1e-4) * best[1]:
            best, relaxed = (w, rn), 0
        elif relaxed and not entered:
            relaxed += 1
        last = (dw, step.dw_bar, lam) if lam < 1.0 and step.dw_bar is not None else None
    return result(rn <= tol)


@dataclass
class _Step:
    w: np.ndarray | None
    linearization: Linearization | None
    lam: float
    evaluations: int
    dw_bar: np.ndarray | None = None  # simplified Newton correction at the accepted state, if computed


def _line_search(problem: MechanicsProblem, w, dw, R, rn, fac, inputs, opt: NewtonOptions,
                 lam0: float, clock: _Clock, eta: float | None = None) -> _Step:
    """Shorten the Newton step dw until the trial state is admissible and (with a line search) acceptable;
    ``eta``: the relative residual of the simplified Newton corrections (that of the step)."""
    free = problem.free
    lam = min(1.0, lam0)
    weights = None
    n = 0
    for _ in range(opt.max_backtracks + 1):
        w_try = w.copy()
        w_try[free] += lam * dw
        with clock("evaluation"):
            lin = problem.evaluate(w_try, inputs)
        n += 1
        if not lin.admissible:
            lam *= 0.5
            continue
        if not opt.line_search:
            return _Step(w_try, lin, lam, n)
        rn_try = _norm(lin.residual)
        decrease = rn_try <= (1 - 1e-4 * lam) * rn or rn_try < opt.atol
        if opt.merit == "residual":
            if decrease:
                return _Step(w_try, lin, lam, n)
            lam *= 0.5
            continue
        if decrease and lam == 1.0:
            return _Step(w_try, lin, lam, n)
        # natural monotonicity: simplified Newton correction with the factorisation at hand
        try:
            with clock("linear_solve"):
                dw_bar = -fac.solve(lin.residual, rtol=eta)
        except SolverError:
            dw_bar = None
        if dw_bar is None or not np.all(np.isfinite(dw_bar)):
            if decrease:
                return _Step(w_try, lin, lam, n)
            lam *= 0.5
            continue
        if weights is None:
            weights = _block_weights(problem, dw)
        n_dw = _norm(weights * dw)
        theta = _norm(weights * dw_bar) / n_dw
        dev = _norm(weights * (dw_bar - (1 - lam) * dw))
        mu = 0.5 * n_dw * lam * lam / dev if dev > 0 else math.inf  # Deuflhard's damping estimate
        if decrease or theta <= 1 - lam / 4:
            return _Step(w_try, lin, lam, n, dw_bar)
        lam = min(max(mu, lam / 4), lam / 2)
    return _Step(None, None, lam, n)


def _lifted_step(problem: MechanicsProblem, w, target, jump, inputs, opt: NewtonOptions, clock: _Clock,
                 kind: FactorizationKind):
    """(w + dw, factorisation, factorisations done, kind of the next ones) with dw_D = jump and
    K_FF dw_F = -R_F - K_FD jump (None if the step inverts elements or the solve fails).  K_FF comes from the problem's fixed pattern, K_FD jump from the point
    tangents without assembling the constrained columns."""
    free = problem.free
    with clock("evaluation"):
        lin = problem.evaluate(w, inputs)
        if not lin.admissible:
            return None
        rhs = -(lin.residual + lin.tangent_action(jump)[free])
    with clock("tangent"):
        K = lin.tangent()
    try:
        fac, dwF, kind, n_fact = _factor_solve(problem, K, rhs, opt, clock, kind,
                                               FORCING_MAX if opt.forcing > 0 else None)
    except SolverError:
        return None
    out = target.copy()
    out[free] = w[free] + dwF
    if not np.all(np.isfinite(out)) or problem.min_jacobian(out) <= 0:
        return None
    return out, fac, n_fact, kind


@dataclass(frozen=True)
class FactorizationKind:
    """How Newton factorises the tangent: PARDISO precision, and the symmetric part of a non-symmetric K."""
    precision: str = "double"
    symmetric_part: bool = False

    def fallback(self) -> FactorizationKind | None:
        """The next more exact kind (the LU before double precision), None for the exact one."""
        if self.symmetric_part:
            return FactorizationKind(self.precision, False)
        if self.precision == "single":
            return FactorizationKind("double", False)
        return None


def resolved_factorization(problem: MechanicsProblem, opt: NewtonOptions) -> FactorizationKind:
    """The factorisation Newton starts with on ``problem`` (the "auto" options resolved)."""
    if opt.factorization_precision != "auto":
        precision = opt.factorization_precision
    else:
        big = problem.n_free >= SINGLE_PRECISION_MIN_DOFS
        precision = "single" if problem.symmetric_tangent and big else "double"
    return FactorizationKind(precision, not problem.symmetric_tangent and opt.nonsymmetric_factorization != "lu")


def _factor_solve(problem: MechanicsProblem, K, rhs, opt: NewtonOptions, clock: _Clock, kind: FactorizationKind,
                  rtol: float | None = None):
    """:func:`factorize_and_solve` with Newton's linear solver and phase clock."""
    return factorize_and_solve(K, rhs, kind, symmetric=problem.symmetric_tangent, method=opt.linear_solver,
                               rtol=rtol, clock=clock)


def factorize_and_solve(K, rhs, kind: FactorizationKind, *, symmetric: bool, method: str | None = None,
                        rtol: float | None = None, transpose: bool = False, clock: _Clock | None = None):
    """(factorisation, K^{-1} rhs (K^{-T} rhs with ``transpose``) to the relative residual ``rtol``, kind of
    the next factorisations, factorisations done): an inexact factorisation (single precision, symmetric
    part) whose refined solve stalls is replaced by the next more exact one
    (:meth:`FactorizationKind.fallback`), which the caller then keeps."""
    timed = clock or (lambda phase: nullcontext())
    done = 0
    while True:
        try:
            with timed("factorization"):
                fac = factorize(K, method, symmetric=symmetric, precision=kind.precision,
                                symmetric_part=kind.symmetric_part)
            done += 1
            with timed("linear_solve"):
                x = fac.solve_transpose(rhs, rtol=rtol) if transpose else fac.solve(rhs, rtol=rtol)
            return fac, x, kind, done
        except SolverError as exc:
            kind = kind.fallback()
            if kind is None:
                raise
            log.debug("%s: refactorising as %s", exc, kind)


def _input_key(inputs: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha1()
    for k in sorted(inputs):
        h.update(k.encode())
        h.update(np.ascontiguousarray(inputs[k], float).tobytes())
    return h.hexdigest()


def tangent_predictor(problem: MechanicsProblem, w: np.ndarray, inputs: Inputs,
                      factorization: Factorization) -> np.ndarray | None:
    """Euler predictor of the equilibrium at ``inputs`` from the equilibrium ``w`` at other inputs.

    dw_D is the change of the Dirichlet values and K dw_F = -(R_F(w; inputs) + K_FD dw_D), solved with
    ``factorization`` (of a tangent near w, e.g. Newton's last).  None if the factorisation is no longer
    held, the solve fails, the predicted state inverts elements, or the simplified Newton correction at the
    predicted state is longer than the predicted increment itself (the prediction left the region where the
    linearisation holds).
    """
    if factorization is None or not factorization.current:
        return None
    free = problem.free
    target = problem.apply_dirichlet(w, inputs)
    jump = target - w
    moved = bool(np.any(jump != 0))
    lin = problem.evaluate(w, inputs, tangent=moved)
    if not lin.admissible:
        return None
    rhs = lin.residual + lin.tangent_action(jump)[free] if moved else lin.residual
    try:
        dw = factorization.solve(-rhs, rtol=FORCING_MAX)
    except SolverError:
        return None
    out = target.copy()
    out[free] = w[free] + dw
    if not np.all(np.isfinite(out)):
        return None
    check = problem.evaluate(out, inputs, tangent=False)
    if not check.admissible:
        return None
    try:
        correction = factorization.solve(-check.residual, rtol=FORCING_MAX)
    except SolverError:
        return None
    increment = out[free] - w[free]
    wts = _block_weights(problem, increment)
    theta = float(np.linalg.norm(wts * correction) / max(float(np.linalg.norm(wts * increment)), 1e-300))
    log.debug("tangent predictor: simplified correction / increment = %.3g", theta)
    if not theta <= PREDICTOR_MAX_THETA:
        return None
    return out


class ContinuationSolver:
    """Homotopy Newton solver with capped increments, a predictor, halving on failure and a state cache."""

    def __init__(self, problem: MechanicsProblem, *, max_increment: Mapping[str, float] | None = None,
                 newton: NewtonOptions | None = None, max_halvings: int = 8, cache_size: int = 64,
                 predictor: str = "tangent", intermediate_rtol: float | None = None):
        if predictor not in PREDICTORS:
            raise InputError(f"unknown continuation predictor '{predictor}'", field="predictor",
                             fix=f"choose one of {', '.join(PREDICTORS)}")
        self.problem = problem
        self.max_increment = dict(max_increment or {})
        self.newton = newton or NewtonOptions()
        self.max_halvings = max_halvings
        self.predictor = predictor
        #: relative tolerance (to the step's initial residual) of the increments before the last one; None: as
        #: tight as the last.  Only the end of the path is returned, so the states along it only need to stay in
        #: Newton's basin of the next increment
        self.intermediate_rtol = intermediate_rtol
        self.cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self.cache_size = cache_size
        self.last: NewtonResult | None = None
        #: the factorisation kind of the next Newton solve (that of the last one, after any fallback)
        self.kind: FactorizationKind | None = None
        self.stats = {"solves": 0, "newton_iterations": 0, "steps": 0, "halvings": 0, "cache_hits": 0,
                      "predictions": 0}

    def _held(self, w_start) -> Factorization | None:
        """The last factorisation if ``w_start`` is the state the last solve returned (else None)."""
        if self.last is not None and w_start is not None and self.last.w is w_start:
            return self.last.factorization
        return None

    def _remember(self, inputs, w):
        key = _input_key(inputs)
        self.cache[key] = w.copy()
        self.cache.move_to_end(key)
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)

    def lookup(self, inputs) -> np.ndarray | None:
        return self.cache.get(_input_key(inputs))

    def _intermediate_options(self) -> NewtonOptions:
        return replace(self.newton, rtol=max(self.newton.rtol, float(self.intermediate_rtol)))

    def n_increments(self, start: Inputs, target: Inputs) -> int:
        M = 1
        for k, cap in self.max_increment.items():
            if k in target and cap > 0:
                M = max(M, math.ceil(float(np.max(np.abs(target[k] - start[k]))) / cap - 1e-12))
        return max(M, 1)

    def _predict(self, w, s, s_try, trial, fac, previous) -> np.ndarray:
        """Initial Newton guess at load fraction ``s_try`` from the equilibrium ``w`` at ``s``."""
        # the secant needs two states on the path: its first increment takes the tangent when a factorisation is
        # at hand
        first_secant = self.predictor == "secant" and previous is None
        if (self.predictor == "tangent" or first_secant) and fac is not None:
            w_pred = tangent_predictor(self.problem, w, trial, fac)
            if w_pred is not None:
                self.stats["predictions"] += 1
                return w_pred
        if self.predictor == "secant" and previous is not None:
            s_prev, w_prev = previous
            if s > s_prev:
                w_pred = w + (s_try - s) / (s - s_prev) * (w - w_prev)
                if np.all(np.isfinite(w_pred)) and self.problem.min_jacobian(w_pred) > 0:
                    self.stats["predictions"] += 1
                    return w_pred
        return w

    def solve(self, target: Mapping[str, np.ndarray], w_start: np.ndarray | None = None,
              start: Inputs | None = None) -> NewtonResult:
        """Solve at ``target`` inputs (overrides of the problem's inputs), continuing from ``start``.

        ``start`` are the inputs at which ``w_start`` is an equilibrium (default: the problem's current inputs
        and the zero state).  On success the problem's inputs become the target.
        """
        pb = self.problem
        start = dict(start or pb.inputs)
        goal = pb.with_inputs(target)
        w = pb.zero_state() if w_start is None else np.asarray(w_start, float)
        self.stats["solves"] += 1
        cached = self.lookup(goal)
        if cached is not None:
            self.stats["cache_hits"] += 1
            res = newton_solve(pb, cached, goal, self.newton, factorization=self._held(w_start), kind=self.kind)
            self.kind = res.kind
            if res.converged:
                self.last = res
                pb.inputs = goal
                return res
        # Newton's last factorisation belongs to w only if w is the state that solve returned
        fac = self._held(w_start)
        M = self.n_increments(start, goal)
        s, ds = 0.0, 1.0 / M
        consecutive = 0
        total_it = 0
        # hard budget: a path that keeps failing is an infeasible point, not a reason to stall an optimiser
        budget = self.newton.max_iter * (M + 2 * self.max_halvings)
        res = None
        previous = None  # (fraction, state) of the converged step before the current one
        while s < 1.0 - 1e-14:
            step = min(ds, 1.0 - s)
            s_try = s + step
            trial = {k: start[k] + s_try * (goal[k] - start[k]) for k in goal}
            guess = self._predict(w, s, s_try, trial, fac, previous) if self.predictor != "none" else w
            last_step = s_try >= 1.0 - 1e-14
            opts = self.newton if last_step or self.intermediate_rtol is None else self._intermediate_options()
            res = newton_solve(pb, guess, trial, opts, factorization=fac, kind=self.kind)
            self.kind = res.kind
            total_it += res.iterations
            self.stats["steps"] += 1
            if res.converged:
                previous = (s, w)
                w, s = res.w, s_try
                fac = res.factorization
                self._remember(trial, w)
                consecutive = 0
                ds = min(2 * step, 1.0 / M)  # grow back towards the nominal increment after a success
            else:
                consecutive += 1
                self.stats["halvings"] += 1
                ds = step / 2
                if consecutive > self.max_halvings or total_it > budget:
                    break
        self.stats["newton_iterations"] += total_it
        if res is None or s < 1.0 - 1e-14:
            raise ConvergenceError(
                f"Newton continuation failed at load fraction {s:.4g} (residual {res.residual_norm if res else float('nan'):.3g})",
                residual_norm=res.residual_norm if res else None, reached_fraction=s, iterations=total_it)
        res.iterations = total_it
        self.last = res
        pb.inputs = goal
        return res
