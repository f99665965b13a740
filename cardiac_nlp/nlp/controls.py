"""Controls of an estimation problem: named blocks of values with bounds, and the optimiser's variables.

A :class:`Controls` object describes the vector m that an optimiser moves, in physical units, as named
blocks -- eight scalar material parameters (``("a", 1), ("b", 1), ...``), a P1 field with one value per
vertex (``("gamma", 2731)``) or four such fields at once -- with lower and upper bounds per entry.  It
splits a vector into ``{name: value}`` (a float for a block of size 1, an array otherwise) and joins such
a mapping back, so results are reported by name whatever the size of the problem.

:class:`Scaling` is the map m = m(x) between the physical controls and the optimiser's variables x:

* ``log``  -- x = log m: bounds stay simple, parameters spanning 1e-2..60 become O(1) and a step changes
  every parameter by a similar relative amount (the default of the shear fits);
* ``ref``  -- x = m / m_ref;
* ``none`` -- x = m (fields such as gamma in [0, 0.9], which may sit at a zero bound).

It is diagonal, so gradients and Gauss-Newton matrices transform with D = diag(dm/dx) and bound
multipliers back to physical units with 1 / D.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError

SCALINGS = ("log", "ref", "none")


class Controls:
    """Named blocks of controls with bounds (see the module docstring).

    Parameters
    ----------
    blocks:
        ``[(name, size), ...]`` in vector order, or just names (each of size 1).
    lower, upper:
        bounds: a number, one value per block, or one value per entry (``-inf``/``inf`` for none).
    """

    def __init__(self, blocks: Sequence, lower=-np.inf, upper=np.inf):
        parsed = [(b, 1) if isinstance(b, str) else (str(b[0]), int(b[1])) for b in blocks]
        if not parsed or any(size < 1 for _, size in parsed):
            raise InputError("controls need at least one block of size >= 1", field="controls")
        names = [n for n, _ in parsed]
        if len(set(names)) != len(names):
            raise InputError(f"duplicate control names in {names}", field="controls")
        self.names = tuple(names)
        self.sizes = tuple(s for _, s in parsed)
        self.offsets = tuple(int(v) for v in np.concatenate([[0], np.cumsum(self.sizes)]))
        self.n = self.offsets[-1]
        self.lower = self._expand(lower, "lower")
        self.upper = self._expand(upper, "upper")
        if np.any(self.lower >= self.upper):
            bad = self.entry_name(int(np.flatnonzero(self.lower >= self.upper)[0]))
            raise InputError(f"lower bound >= upper bound for {bad}", field="bounds")

    def _expand(self, value, what: str) -> np.ndarray:
        v = np.asarray(value, float)
        if v.ndim == 0:
            return np.full(self.n, float(v))
        v = v.reshape(-1)
        if v.size == self.n:
            out = v.copy()
        elif v.size == len(self.names):
            out = np.repeat(v, self.sizes)
        else:
            raise InputError(f"{what} bounds: expected 1, {len(self.names)} or {self.n} values, got {v.size}",
                             field=what)
        if np.any(np.isnan(out)):
            raise InputError(f"{what} bounds contain NaN", field=what)
        return out

    # -- naming ---------------------------------------------------------------------------------------------
    @property
    def scalar(self) -> bool:
        """Every block has size 1 (a parameter vector rather than fields)."""
        return all(s == 1 for s in self.sizes)

    def block(self, name: str) -> slice:
        k = self.names.index(name)
        return slice(self.offsets[k], self.offsets[k + 1])

    def entry_name(self, i: int) -> str:
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.names[k] if self.sizes[k] == 1 else f"{self.names[k]}[{i - self.offsets[k]}]"

    def split(self, x) -> dict:
        """``{name: float}`` for blocks of size 1, ``{name: array}`` otherwise."""
        x = np.asarray(x, float).reshape(-1)
        if x.size != self.n:
            raise InputError(f"expected {self.n} control values, got {x.size}", field="controls")
        return {n: (float(x[o]) if s == 1 else x[o:o + s].copy())
                for n, s, o in zip(self.names, self.sizes, self.offsets)}

    def join(self, values) -> np.ndarray:
        """A vector from ``{name: value}`` (scalars broadcast over a block) or from a vector."""
        if isinstance(values, Mapping):
            missing = [n for n in self.names if n not in values]
            if missing:
                raise InputError(f"missing control(s) {', '.join(missing)}", field="controls",
                                 fix=f"give {', '.join(self.names)}")
            out = np.empty(self.n)
            for n, s, o in zip(self.names, self.sizes, self.offsets):
                out[o:o + s] = np.broadcast_to(np.asarray(values[n], float).reshape(-1), (s,))
            return out
        v = np.asarray(values, float).reshape(-1)
        if v.size == 1 and self.n > 1:
            return np.full(self.n, float(v[0]))
        if v.size != self.n:
            raise InputError(f"expected {self.n} control values, got {v.size}", field="controls")
        return v.copy()

    def clip(self, m) -> np.ndarray:
        return np.clip(np.asarray(m, float), self.lower, self.upper)

    def at_bounds(self, m, rtol: float = 1e-6, atol: float = 1e-8) -> np.ndarray:
        """Mask of the entries within rtol |bound| + atol of a bound."""
        m = np.asarray(m, float)
        lo, hi = self.lower, self.upper
        return (np.isfinite(lo) & (np.abs(m - lo) <= rtol * np.abs(lo) + atol)) | \
            (np.isfinite(hi) & (np.abs(m - hi) <= rtol * np.abs(hi) + atol))

    def active_bounds(self, m, rtol: float = 1e-6, atol: float = 1e-8) -> list[str]:
        """Names of the entries at a bound (:meth:`at_bounds`; one line per block beyond 50 entries)."""
        at = self.at_bounds(m, rtol, atol)
        idx = np.flatnonzero(at)
        if idx.size > 50:
            return [f"{n}: {int(np.sum(at[self.block(n)]))} of {s} entries"
                    for n, s in zip(self.names, self.sizes) if np.any(at[self.block(n)])]
        return [self.entry_name(int(i)) for i in idx]

    def spec(self) -> dict:
        return {"blocks": [[n, s] for n, s in zip(self.names, self.sizes)],
                "lower": [None if not np.isfinite(v) else float(v) for v in self.lower],
                "upper": [None if not np.isfinite(v) else float(v) for v in self.upper]}


@dataclass
class Scaling:
    """m = m(x): ``log`` x = log m, ``ref`` x = m / reference, ``none`` x = m."""

    kind: str = "log"
    reference: np.ndarray | None = None

    def __post_init__(self):
        if self.kind not in SCALINGS:
            raise InputError(f"unknown scaling '{self.kind}'", field="scaling", fix=f"use {', '.join(SCALINGS)}")
        if self.kind == "ref":
            if self.reference is None:
                raise InputError("the 'ref' scaling needs reference magnitudes", field="scaling")
            self.reference = np.asarray(self.reference, float)

    def to_m(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        if self.kind == "log":
            return np.exp(x)
        if self.kind == "ref":
            return x * self.reference
        return x.copy()

    def to_x(self, m) -> np.ndarray:
        m = np.asarray(m, float)
        if self.kind == "log":
            with np.errstate(divide="ignore"):
                return np.log(m)
        if self.kind == "ref":
            return m / self.reference
        return m.copy()

    def dm_dx(self, x) -> np.ndarray:
        """Diagonal of dm/dx."""
        x = np.asarray(x, float)
        if self.kind == "log":
            return np.exp(x)
        if self.kind == "ref":
            return np.broadcast_to(self.reference, x.shape).copy()
        return np.ones_like(x)

    def bounds_x(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        lo = np.asarray(lower, float)
        hi = np.asarray(upper, float)
        if self.kind == "log":
            if np.any(hi <= 0):
                raise InputError("the 'log' scaling needs positive upper bounds", field="scaling",
                                 fix="use scaling 'none' for controls that may be zero or negative")
            with np.errstate(divide="ignore"):
                return np.where(lo > 0, np.log(np.maximum(lo, 1e-300)), -np.inf), np.log(hi)
        return self.to_x(lo), self.to_x(hi)


def as_scaling(kind: "str | Scaling", reference=None) -> Scaling:
    if isinstance(kind, Scaling):
        return kind
    return Scaling(kind, reference if kind == "ref" else None)


__all__ = ["Controls", "Scaling", "SCALINGS", "as_scaling"]
