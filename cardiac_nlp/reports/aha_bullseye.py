"""AHA 17-segment bull's-eye plots (Cerqueira et al. 2002) of segment values, matplotlib off-screen.

Rings from the outside in: basal segments 1-6 (60-degree sectors), mid 7-12, apical 13-16 (90-degree
sectors), apex 17 in the centre.  Segment 1 (basal anterior) is centred at the top (90 degrees on the plot)
and the numbering runs counter-clockwise as seen from the apex, as in the clinical convention and in
:mod:`cardiac_nlp.geometry.aha` (anterior 1, anteroseptal 2, ..., anterolateral 6; apical anterior 13,
septal 14, inferior 15, lateral 16).  Segments without a value (NaN) are drawn hatched.
"""
from __future__ import annotations

import numpy as np

#: (inner radius, outer radius) of the rings: apex, apical, mid, basal
RING_RADII = {"apex": (0.0, 0.25), "apical": (0.25, 0.5), "mid": (0.5, 0.75), "basal": (0.75, 1.0)}


def segment_wedges():
    """(segment, r_in, r_out, theta_start_deg, theta_end_deg) of the 17 segments on the plot."""
    out = []
    for ring, first, n in (("basal", 1, 6), ("mid", 7, 6), ("apical", 13, 4)):
        r0, r1 = RING_RADII[ring]
        width = 360.0 / n
        for i in range(n):
            centre = 90.0 + i * width  # counter-clockwise from the top
            out.append((first + i, r0, r1, centre - width / 2, centre + width / 2))
    out.append((17, *RING_RADII["apex"], 0.0, 360.0))
    return out


def draw_bullseye(ax, values, *, vmin=None, vmax=None, cmap="viridis", labels: bool = True, numbers: bool = True,
                  fmt: str = "{:.2f}"):
    """Draw segment ``values`` (17,) on ``ax`` (``labels``: the values, with the segment ``numbers``); returns
    the ScalarMappable for a colour bar."""
    import matplotlib as mpl
    from matplotlib.patches import Wedge

    v = np.asarray(values, float).reshape(17)
    finite = v[np.isfinite(v)]
    lo = vmin if vmin is not None else (float(finite.min()) if finite.size else 0.0)
    hi = vmax if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    if hi <= lo:
        hi = lo + 1e-12
    norm = mpl.colors.Normalize(lo, hi)
    cm = mpl.colormaps[cmap]
    for seg, r0, r1, t0, t1 in segment_wedges():
        val = v[seg - 1]
        face = cm(norm(val)) if np.isfinite(val) else "white"
        ax.add_patch(Wedge((0, 0), r1, t0, t1, width=r1 - r0, facecolor=face, edgecolor="k", linewidth=0.6,
                           hatch=None if np.isfinite(val) else "//"))
        if labels:
            rm = 0.5 * (r0 + r1) if seg != 17 else 0.0
            tm = np.deg2rad(0.5 * (t0 + t1))
            text = (f"{seg}\n" if numbers else "") + (fmt.format(val) if np.isfinite(val) else "-")
            ax.text(rm * np.cos(tm), rm * np.sin(tm), text, ha="center", va="center", fontsize=6 if numbers else 5.5)
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-1.05, 1.05)
    ax.set_aspect("equal")
    ax.axis("off")
    return mpl.cm.ScalarMappable(norm=norm, cmap=cm)


__all__ = ["draw_bullseye", "segment_wedges", "RING_RADII"]
