"""Trade-off (L-) curves of regularised fits and their corner (the L-criterion, Hansen 1992).

A weight (a regularisation parameter lambda, or a weight alpha between two misfits) traces a curve of two
competing quantities (x_k, y_k), k = 1..n, ordered by the weight.  On log-log axes the curve is often L-shaped;
the corner -- the point of maximum curvature -- is a good compromise between the two.

:func:`l_corner` takes the discrete curve and returns the index of its corner: the point whose Menger
curvature (the inverse radius of the circle through it and its two neighbours) is largest among the points
where the curve bends towards the origin (the convex side of an L), in log10 coordinates.  The Menger
curvature needs no parametrisation, so unevenly spaced weights (powers of ten, linear steps) are fine.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass
class Corner:
    index: int  # of the corner point, or -1 when the curve has no convex bend
    curvature: np.ndarray  # signed Menger curvature per point (0 at the ends), log10 coordinates


def menger_curvature(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Signed curvature 4 area / (|ab| |bc| |ca|) of each interior point with its neighbours (0 at the ends);
    positive where the polyline turns counter-clockwise."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    k = np.zeros(x.size)
    for i in range(1, x.size - 1):
        ax, ay = x[i - 1], y[i - 1]
        bx, by = x[i], y[i]
        cx, cy = x[i + 1], y[i + 1]
        cross = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        d = np.hypot(bx - ax, by - ay) * np.hypot(cx - bx, cy - by) * np.hypot(cx - ax, cy - ay)
        k[i] = 2.0 * cross / d if d > 0 else 0.0
    return k


def l_corner(x, y, *, log: bool = True) -> Corner:
    """Corner of the trade-off curve through (x_k, y_k) (ordered by the weight; see the module docstring).

    The sign convention does not depend on the direction of travel: a point counts as convex if the
    curve bends towards the origin there (towards small x and y).
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 1:
        raise InputError("trade-off curve: x and y must be 1-D of the same length", field="curve")
    if x.size < 3:
        return Corner(-1 if x.size == 0 else 0, np.zeros(x.size))
    if log:
        if np.any(x <= 0) or np.any(y <= 0):
            floor = np.min(np.concatenate([x[x > 0], y[y > 0], [1.0]])) * 1e-3
            x, y = np.maximum(x, floor), np.maximum(y, floor)
        x, y = np.log10(x), np.log10(y)
    k = menger_curvature(x, y)
    # travelling from small x / large y to large x / small y, a bend towards the origin turns
    # counter-clockwise (positive); flip the sign for the other direction of travel
    if (x[-1] - x[0]) - (y[-1] - y[0]) < 0:
        k = -k
    convex = np.flatnonzero(k > 0)
    if convex.size == 0:
        return Corner(-1, k)
    return Corner(int(convex[np.argmax(k[convex])]), k)


__all__ = ["Corner", "l_corner", "menger_curvature"]
