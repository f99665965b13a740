"""The AHA 17-segment bull's-eye plot (Cerqueira et al. 2002) of one value per segment.

Rings from the outside: basal (segments 1-6), mid (7-12), apical (13-16), the apex (17) in the centre.
Anterior (1, 7, 13) is at the top, the septum (2-3, 8-9, 14) on the left, inferior (4, 10, 15) at the
bottom and lateral (5-6, 11-12, 16) on the right -- the view from the apex used by echo software.  Segments
without a value (NaN, or absent) are grey; ``marked`` segments get a thick outline (e.g. scar).  The
numbering is that of :mod:`cardiac_nlp.geometry.aha`.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from .figures import pyplot

#: (inner radius, outer radius) of each ring
RINGS = {"basal": (0.75, 1.0), "mid": (0.5, 0.75), "apical": (0.25, 0.5), "apex": (0.0, 0.25)}


def segment_wedges() -> dict[int, tuple[float, float, float, float]]:
    """{segment: (r_inner, r_outer, theta_start_deg, theta_end_deg)} of the standard layout."""
    out = {}
    for k in range(6):  # basal 1 and mid 7 centred at the top, counter-clockwise towards the septum
        centre = 90.0 + 60.0 * k
        out[1 + k] = (*RINGS["basal"], centre - 30.0, centre + 30.0)
        out[7 + k] = (*RINGS["mid"], centre - 30.0, centre + 30.0)
    for k in range(4):
        centre = 90.0 + 90.0 * k
        out[13 + k] = (*RINGS["apical"], centre - 45.0, centre + 45.0)
    out[17] = (*RINGS["apex"], 0.0, 360.0)
    return out


def _segment_values(values) -> dict[int, float]:
    """{segment: finite value} of a mapping {segment: value} or a sequence of the 17 values in segment order."""
    if not isinstance(values, Mapping):
        arr = np.asarray(values, float).reshape(-1)
        if arr.size != 17:
            raise ValueError(f"a bull's-eye takes 17 segment values, got {arr.size}")
        values = {k + 1: v for k, v in enumerate(arr)}
    return {int(k): float(v) for k, v in values.items() if v is not None and np.isfinite(v)}


def plot_bullseye(ax, values, *, cmap: str = "viridis", vmin=None, vmax=None, label: str = "", marked=(),
                  fmt: str = "{:.2f}", title: str = "", numbers: bool = True, labels: bool = True,
                  fontsize: float = 6.5):
    """Draw the bull's-eye of ``values`` ({segment: value}, or the 17 values in segment order) on ``ax``;
    ``labels``: write the values, with the segment ``numbers`` (smaller, towards each wedge's outer edge);
    returns the ScalarMappable for a colour bar."""
    import matplotlib as mpl
    from matplotlib.patches import Wedge

    vals = _segment_values(values)
    finite = list(vals.values())
    lo = vmin if vmin is not None else (min(finite) if finite else 0.0)
    hi = vmax if vmax is not None else (max(finite) if finite else 1.0)
    if hi - lo <= 1e-6 * max(abs(lo), abs(hi)):  # a constant field: a neutral band around the value
        mid = 0.5 * (lo + hi)
        lo, hi = (mid * 0.9, mid * 1.1) if mid != 0 else (-1.0, 1.0)
    norm = mpl.colors.Normalize(lo, hi)
    cm = mpl.colormaps[cmap]
    marked = {int(s) for s in marked}
    for seg, (r0, r1, t0, t1) in segment_wedges().items():
        v = vals.get(seg)
        colour = cm(norm(v)) if v is not None else (0.85, 0.85, 0.85, 1.0)
        ax.add_patch(Wedge((0, 0), r1, t0, t1, width=r1 - r0, facecolor=colour,
                           edgecolor="k" if seg not in marked else "crimson", lw=0.8 if seg not in marked else 2.5))
        if not labels:
            continue
        tm = np.radians(0.5 * (t0 + t1))
        shade = colour[0] * 0.299 + colour[1] * 0.587 + colour[2] * 0.114
        ink = "white" if shade < 0.5 else "black"
        value = "-" if v is None else fmt.format(v)
        if seg == 17:  # the apex: the number above the value
            ax.text(0.0, 0.0, f"{seg}\n{value}" if numbers else value, ha="center", va="center",
                    fontsize=fontsize, color=ink)
            continue
        if numbers:
            r_number = r0 + 0.75 * (r1 - r0)
            ax.text(r_number * np.cos(tm), r_number * np.sin(tm), f"{seg}", ha="center", va="center",
                    fontsize=fontsize - 1.5, color=ink, alpha=0.8)
        r_value = r0 + (0.35 if numbers else 0.5) * (r1 - r0)
        ax.text(r_value * np.cos(tm), r_value * np.sin(tm), value, ha="center", va="center", fontsize=fontsize,
                color=ink)
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-1.05, 1.05)
    ax.set_aspect("equal")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=10)
    sm = mpl.cm.ScalarMappable(norm=norm, cmap=cm)
    return sm


def bullseye_figure(values: Mapping[int, float], *, label: str = "", title: str = "", marked=(), **kw):
    """A figure with one bull's-eye and its colour bar."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.6, 4.0))
    sm = plot_bullseye(ax, values, marked=marked, title=title, **kw)
    fig.colorbar(sm, ax=ax, fraction=0.046, pad=0.04, label=label)
    ax.text(0, -1.1, "anterior top, septum left, inferior bottom, lateral right", ha="center", fontsize=6.5)
    fig.tight_layout()
    return fig


__all__ = ["plot_bullseye", "bullseye_figure", "segment_wedges"]
