"""Synthetic shear data: forces of a shear model at given parameters (thesis Table 2.1)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .data import ShearData
from .model import MODES

SYNTHETIC_MAX_SHEAR = 0.5
SYNTHETIC_POINTS = 50


def synthetic_shear_grid(max_shear: float = SYNTHETIC_MAX_SHEAR, points: int = SYNTHETIC_POINTS,
                         gauss: int | None = None) -> np.ndarray:
    """Shear values of synthetic data: ``points`` equispaced values in (0, max_shear] (default 50 up to 0.5),
    or, with ``gauss`` = G, the G Gauss points of [0, max_shear] plus max_shear itself -- then the Gauss
    sampling of the fit reproduces the synthetic forces exactly (no interpolation error)."""
    if gauss is not None:
        x, _ = np.polynomial.legendre.leggauss(int(gauss))
        return np.concatenate([0.5 * max_shear * (x + 1.0), [max_shear]])
    return np.linspace(0.0, max_shear, points + 1)[1:]


def synthetic_data(model, params, modes: Sequence[str] | None = None, shears=None,
                   face_area_mm2: float = 9.0, noise: float = 0.0, seed: int = 0) -> ShearData:
    """Forces of ``model`` at ``params`` on the shear grid, as :class:`ShearData`, optionally with relative
    Gaussian ``noise`` (seeded: the same ``seed`` gives the same data)."""
    shears = synthetic_shear_grid() if shears is None else np.asarray(shears, float)
    rng = np.random.default_rng(seed)
    curves = {}
    for mode in modes or MODES:
        t = model.forces(mode, shears, params).force
        if noise:
            t = t * (1.0 + noise * rng.standard_normal(t.size))
        curves[mode] = (shears, t)
    return ShearData(curves, face_area_mm2=face_area_mm2, source="<synthetic>")


__all__ = ["synthetic_shear_grid", "synthetic_data", "SYNTHETIC_MAX_SHEAR", "SYNTHETIC_POINTS"]
