"""Typed errors of cardiac-nlp.

Two families matter to callers:

* :class:`InputError` -- a user mistake (bad file, bad parameter, bad mesh).  The CLI prints its one-line
  message on stderr and exits with code 2; library users catch it to report the problem.
* :class:`SolverError` and its child :class:`ConvergenceError` -- the numerics failed at a given point
  (e.g. Newton diverged even after halving the load increment).  Optimisers turn it into an "infeasible
  point" (cyipopt: raise ``cyipopt.CyIpoptEvaluationError``) instead of crashing.
"""
from __future__ import annotations


class CardiacNLPError(Exception):
    """Base class of all errors raised on purpose by cardiac-nlp."""


class InputError(CardiacNLPError, ValueError):
    """A user mistake.  ``str(err)`` is one line naming the source (file), the field and the fix."""

    def __init__(self, problem: str, *, source: str | None = None, field: str | None = None,
                 fix: str | None = None):
        self.problem = problem
        self.source = source
        self.field = field
        self.fix = fix
        parts = []
        if source:
            parts.append(str(source))
        if field:
            parts.append(f"field '{field}'")
        head = ": ".join(parts)
        msg = f"{head}: {problem}" if head else problem
        if fix:
            msg += f" -- fix: {fix}"
        super().__init__(msg.replace("\n", " "))


class MeshError(InputError):
    """An invalid mesh (inverted/degenerate cells, missing markers, not tetrahedral).

    ``remedy`` names the keyword of :func:`cardiac_nlp.mesh.io.read_mesh` that repairs the defect
    (``"marker_names"`` or ``"fix_orientation"``; None when only the file can be fixed), so that a caller
    exposing the keyword under another name -- the command line's ``--markers`` and ``--fix-orientation`` --
    can state the fix in its own terms.
    """

    def __init__(self, problem: str, *, source: str | None = None, field: str | None = None,
                 fix: str | None = None, remedy: str | None = None):
        super().__init__(problem, source=source, field=field, fix=fix)
        self.remedy = remedy


class FolderInUseError(InputError):
    """Another run holds the output folder (see :mod:`cardiac_nlp.runtime.folder_lock`); ``holder`` tells who:
    a :class:`~cardiac_nlp.runtime.folder_lock.LockHolder` (pid, host, start time, command) or None."""

    def __init__(self, problem: str, *, source: str | None = None, field: str | None = None,
                 fix: str | None = None, holder=None):
        super().__init__(problem, source=source, field=field, fix=fix)
        self.holder = holder


class SolverError(CardiacNLPError, RuntimeError):
    """A numerical solve failed."""


class ConvergenceError(SolverError):
    """Newton (with line search and increment halving) did not converge.

    Carries the last accepted load fraction and residual norm so callers can report or recover.
    """

    def __init__(self, message: str, *, residual_norm: float | None = None,
                 reached_fraction: float | None = None, iterations: int | None = None):
        self.residual_norm = residual_norm
        self.reached_fraction = reached_fraction
        self.iterations = iterations
        super().__init__(message)
