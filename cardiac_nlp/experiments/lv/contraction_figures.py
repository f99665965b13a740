"""Figures of a contraction assimilation (thesis Paper II Figs. 3.3, 3.5-3.7, 3.9), written as PNG atomically.

* :func:`plot_strain_curves` -- measured vs model (c, r, l) strain per AHA segment over the points (Fig. 3.5);
* :func:`plot_pv_loop` -- measured vs model cavity volume against pressure, and over the points (Fig. 3.6);
* :func:`plot_misfits` -- strain and volume misfit per point at the start (the previous point's gamma) and
  at the optimum (Fig. 3.7);
* :func:`plot_tradeoff` -- the alpha and lambda trade-off curves with their L-corners (Fig. 3.3);
* :func:`plot_gamma_bullseyes` -- segment means of gamma per contraction point on AHA bull's-eyes (fitted,
  and true when known);
* :func:`plot_regional_vs_global` -- misfits per point of the regional and the global gamma (Fig. 3.9).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ...reports.bullseye import plot_bullseye
from ...reports.figures import pyplot, save_figure
from .data import DIRECTIONS

DIRECTION_LABELS = {"c": "circumferential", "r": "radial", "l": "longitudinal"}
DIRECTION_COLOURS = {"c": "tab:blue", "r": "tab:red", "l": "tab:green"}


def plot_strain_curves(path, times, measured: np.ndarray, model: np.ndarray, *, n_passive: int = 0,
                       title: str = "") -> None:
    """17 panels (segments in AHA rows: basal, mid, apical + apex) of measured (markers) and model (lines)
    strains (n_t, 17, 3) over the points; the atrial-systole points are shaded."""
    plt = pyplot()
    from ...geometry.aha import SEGMENT_NAMES

    times = np.asarray(times, float)
    fig, axes = plt.subplots(3, 6, figsize=(16, 8), sharex=True, sharey=True)
    slots = list(range(1, 13)) + [13, 14, 15, 16, 17]
    flat = axes.ravel()
    for ax, seg in zip(flat, slots):
        for j, d in enumerate(DIRECTIONS):
            col = DIRECTION_COLOURS[d]
            ax.plot(times, model[:, seg - 1, j], "-", color=col, lw=1.4,
                    label=f"model {DIRECTION_LABELS[d]}" if seg == 1 else None)
            ax.plot(times, measured[:, seg - 1, j], "o", color=col, ms=3.5, mfc="none",
                    label=f"measured {DIRECTION_LABELS[d]}" if seg == 1 else None)
        if n_passive:
            ax.axvspan(times[0] - 0.5 * (times[1] - times[0] if times.size > 1 else 1), times[n_passive - 1] +
                       0.5 * (times[min(n_passive, times.size - 1)] - times[n_passive - 1] if times.size > 1 else 1),
                       color="0.9", zorder=0)
        ax.axhline(0, color="0.6", lw=0.5)
        ax.set_title(f"{seg} {SEGMENT_NAMES[seg]}", fontsize=8)
        ax.tick_params(labelsize=7)
    flat[-1].axis("off")
    handles, labels = flat[0].get_legend_handles_labels()
    flat[-1].legend(handles, labels, loc="center", fontsize=8, frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("time point", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("strain", fontsize=8)
    fig.suptitle(title or "segment strains: measured (o) vs model (-); shaded: atrial systole", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_pv_loop(path, pressures, measured_mL, model_mL, *, n_passive: int = 0, times=None, title: str = "") -> None:
    """Left: pressure-volume loop, measured vs model; right: volume over the points."""
    plt = pyplot()
    p = np.asarray(pressures, float)
    times = np.arange(1, p.size + 1) if times is None else np.asarray(times, float)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.plot(measured_mL, p, "o--", color="tab:blue", label="measured")
    a1.plot(model_mL, p, "s-", color="tab:red", mfc="none", label="model")
    for k, (v, pk) in enumerate(zip(measured_mL, p)):
        a1.annotate(str(k + 1), (v, pk), textcoords="offset points", xytext=(4, 4), fontsize=7)
    a1.set_xlabel("cavity volume (mL)")
    a1.set_ylabel("pressure (kPa)")
    a1.legend()
    a1.set_title("pressure-volume loop")
    a2.plot(times, measured_mL, "o--", color="tab:blue", label="measured")
    a2.plot(times, model_mL, "s-", color="tab:red", mfc="none", label="model")
    if n_passive:
        a2.axvspan(times[0] - 0.5, times[n_passive - 1] + 0.5, color="0.9", zorder=0, label="atrial systole")
    a2.set_xlabel("time point")
    a2.set_ylabel("cavity volume (mL)")
    a2.legend()
    fig.suptitle(title or "cavity volume: measured vs model")
    fig.tight_layout()
    save_figure(fig, path)


def plot_misfits(path, rows: Sequence[Mapping]) -> None:
    """Strain (I_strain) and volume (I_vol) misfits per contraction point: start (dotted) and optimum; after
    smoothing sweeps the start is the point's gamma of the sweep before."""
    plt = pyplot()
    k = [r["point"] for r in rows]
    swept = any(len(r.get("ipopt_iterations_per_sweep") or []) > 1 for r in rows)
    start = "the previous sweep's gamma" if swept else "previous gamma"
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(k, [max(r["I_strain_initial"], 1e-16) for r in rows], ":o", color="tab:blue",
                label=f"strain, start ({start})")
    ax.semilogy(k, [max(r["I_strain"], 1e-16) for r in rows], "-o", color="tab:blue", label="strain, optimum")
    ax.semilogy(k, [max(r["I_vol_initial"], 1e-16) for r in rows], ":s", color="tab:red",
                label=f"volume, start ({start})")
    ax.semilogy(k, [max(r["I_vol"], 1e-16) for r in rows], "-s", color="tab:red", label="volume, optimum")
    ax.set_xlabel("time point")
    ax.set_ylabel("misfit  I_strain, I_vol")
    ax.set_xticks(k)
    ax.legend(fontsize=8)
    ax.set_title("misfits of the contraction points")
    fig.tight_layout()
    save_figure(fig, path)


def plot_tradeoff(path, sweeps: Mapping[str, Mapping]) -> None:
    """Fig. 3.3: alpha sweep (I_strain_mean vs I_vol_mean) and lambda sweep (data misfit vs mean
    ||Grad gamma||^2), log-log, each point labelled by its weight and the L-corner circled."""
    plt = pyplot()
    kinds = [k for k in ("alpha", "lam") if k in sweeps]
    if not kinds:
        return
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.5 * len(kinds), 4.3), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        sw = sweeps[kind]
        rows = sw["rows"]
        if kind == "alpha":
            x = [r["I_vol_mean"] for r in rows]
            y = [r["I_strain_mean"] for r in rows]
            ax.set_xlabel("mean volume misfit  I_vol (eq. 3.20)")
            ax.set_ylabel("mean strain misfit  I_strain (eq. 3.19)")
            name = "alpha"
            ax.set_title(f"alpha trade-off (lambda = {sw['fixed']:g})")
        else:
            x = [r["data_mean"] for r in rows]
            y = [r["grad_gamma_sq_mean"] for r in rows]
            ax.set_xlabel("mean data misfit  I_alpha")
            ax.set_ylabel("mean ||Grad gamma||^2 (mm)")
            name = "lambda"
            ax.set_title(f"lambda trade-off (alpha = {sw['fixed']:g})")
        ax.loglog(np.maximum(x, 1e-16), np.maximum(y, 1e-16), "o-", color="tab:blue")
        for r, xi, yi in zip(rows, x, y):
            ax.annotate(f"{r['value']:g}", (max(xi, 1e-16), max(yi, 1e-16)), textcoords="offset points",
                        xytext=(4, 3), fontsize=7)
        c = sw.get("corner", -1)
        if c is not None and 0 <= c < len(rows):
            ax.loglog([max(x[c], 1e-16)], [max(y[c], 1e-16)], "o", ms=14, mfc="none", mec="tab:red", mew=2,
                      label=f"L-corner: {name} = {rows[c]['value']:g}")
        if sw.get("selected") is not None:
            ax.plot([], [], " ", label=f"used: {name} = {sw['selected']:g}")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def plot_gamma_bullseyes(path, points: Sequence[int], gamma_segments: np.ndarray,
                         truth_segments: np.ndarray | None = None) -> None:
    """AHA bull's-eyes of the segment-mean gamma (n_points, 17) per contraction point (and the truth)."""
    plt = pyplot()
    rows = 1 if truth_segments is None else 2
    n = len(points)
    fig, axes = plt.subplots(rows, n, figsize=(2.6 * n + 1.2, 2.7 * rows + 0.4), squeeze=False)
    finite = gamma_segments[np.isfinite(gamma_segments)]
    hi = float(finite.max()) if finite.size else 1.0
    if truth_segments is not None and np.isfinite(truth_segments).any():
        hi = max(hi, float(np.nanmax(truth_segments)))
    sm = None
    for i, k in enumerate(points):
        sm = plot_bullseye(axes[0, i], gamma_segments[i], vmin=0.0, vmax=hi, fmt="{:.3f}", numbers=i == 0,
                           fontsize=6.0)
        axes[0, i].set_title(f"point {k}: fitted", fontsize=9)
        if truth_segments is not None:
            plot_bullseye(axes[1, i], truth_segments[i], vmin=0.0, vmax=hi, fmt="{:.3f}", numbers=False,
                          fontsize=6.0)
            axes[1, i].set_title(f"point {k}: true", fontsize=9)
    if sm is not None:
        fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.8, label="segment mean of gamma")
    fig.suptitle("fibre shortening gamma per AHA segment (bull's-eye seen from the apex; 1 = basal anterior)",
                 fontsize=10)
    save_figure(fig, path)


def plot_regional_vs_global(path, regional: Sequence[Mapping], global_: Sequence[Mapping]) -> None:
    """Fig. 3.9: volume (left) and strain (right) misfits per point for the regional and the global gamma."""
    plt = pyplot()
    k = [r["point"] for r in regional]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in ((a1, "I_vol", "volume misfit I_vol"), (a2, "I_strain", "strain misfit I_strain")):
        ax.semilogy(k, [max(r[key], 1e-16) for r in regional], "-o", color="tab:blue", label="regional gamma (P1)")
        ax.semilogy(k, [max(r[key], 1e-16) for r in global_], "-s", color="tab:orange", label="global gamma")
        ax.set_xlabel("time point")
        ax.set_ylabel(label)
        ax.set_xticks(k)
        ax.legend(fontsize=8)
    fig.suptitle("regional vs global contraction")
    fig.tight_layout()
    save_figure(fig, path)


__all__ = ["plot_strain_curves", "plot_pv_loop", "plot_misfits", "plot_tradeoff", "plot_gamma_bullseyes",
           "plot_regional_vs_global"]
