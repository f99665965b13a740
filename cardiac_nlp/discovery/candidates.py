"""Candidate effects: extensions of a model by parameters theta_e, with theta_e = 0 the current model.

A :class:`Candidate` names a physical effect the current model lacks (``"sheet"`` -- the sheet family of
the Holzapfel-Ogden law; ``"scar:7"`` -- a stiffer region in AHA segment 7; ``"basal-spring"``...), says in
one line what it is, which parameters theta_e extend the model (scored at theta_e = 0 and fitted by the
confirmation refit) with their bounds (``lower = 0`` makes the test one-sided: a stiffness may only be
added), which further parameters the refit frees (``freed``: e.g. the exponent b_e of an exponential term,
which the data cannot see while its amplitude is zero), and where it acts.  The catalogues live with their
problems (:mod:`cardiac_nlp.experiments.shear.discovery`, :mod:`cardiac_nlp.experiments.lv.discovery`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

KINDS = ("constitutive", "heterogeneity", "reference geometry", "boundary", "active", "fibres")


@dataclass(frozen=True)
class Candidate:
    """One candidate effect (see the module docstring)."""

    name: str
    kind: str
    explanation: str
    parameters: tuple[str, ...]
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()
    freed: tuple[str, ...] = ()
    where: str = ""
    family: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise InputError(f"unknown kind of effect '{self.kind}' for {self.name}", field="kind",
                             fix=f"use one of {', '.join(KINDS)}")
        if not self.parameters:
            raise InputError(f"candidate {self.name} has no parameters", field="parameters")
        k = len(self.parameters)
        object.__setattr__(self, "lower", tuple(self.lower) if self.lower else (-np.inf,) * k)
        object.__setattr__(self, "upper", tuple(self.upper) if self.upper else (np.inf,) * k)
        if len(self.lower) != k or len(self.upper) != k:
            raise InputError(f"candidate {self.name}: one bound per parameter", field="bounds")

    @property
    def n_parameters(self) -> int:
        """Parameters the confirmation refit adds: theta_e and the freed ones."""
        return len(self.parameters) + len(self.freed)

    @property
    def one_sided(self) -> bool:
        return any(np.isfinite(v) for v in self.lower + self.upper)

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "explanation": self.explanation,
                "parameters": list(self.parameters), "freed": list(self.freed), "where": self.where,
                "family": self.family,
                "lower": [float(v) if np.isfinite(v) else None for v in self.lower],
                "upper": [float(v) if np.isfinite(v) else None for v in self.upper]}


def check_catalogue(candidates) -> list[Candidate]:
    """The candidates as a list, with unique names."""
    out = list(candidates)
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"duplicate candidate names {', '.join(dup)}", field="candidates")
    return out


__all__ = ["Candidate", "KINDS", "check_catalogue"]
