"""Figures of the shear fits: stress-strain curves (thesis Fig. 2.3), correlations, multi-start spread."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ...reports.figures import pyplot, save_figure
from .problem import ShearFitProblem


MODE_COLOURS = {"FS": "tab:red", "FN": "tab:orange", "SF": "tab:green", "SN": "tab:olive", "NF": "tab:blue",
                "NS": "tab:purple"}


def stress_strain_rows(problem: ShearFitProblem, params) -> list[dict]:
    area = problem.data.face_area_mm2
    rows = []
    for mode, c in problem.curves(params).items():
        for g, wk, d, mdl in zip(c["shear"], c["weight"], c["data_mN"], c["model_mN"]):
            rows.append({"mode": mode, "shear": float(g), "weight": float(wk), "data_force_mN": float(d),
                         "model_force_mN": float(mdl), "data_stress_kPa": float(d) / area,
                         "model_stress_kPa": float(mdl) / area})
    return rows


def plot_stress_strain(rows: list[dict], path, title: str = "") -> None:
    """Thesis Fig. 2.3: dots = data at the Gauss points, lines = model; one panel for all modes and one per
    mode (2 x 3 grid), shear stress (kPa) against the amount of shear."""
    plt = pyplot()
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    fig = plt.figure(figsize=(13, 6.2))
    gs = fig.add_gridspec(2, 4, width_ratios=[1.6, 1, 1, 1])
    ax0 = fig.add_subplot(gs[:, 0])
    small = [fig.add_subplot(gs[k // 3, 1 + k % 3]) for k in range(min(len(modes), 6))]
    for k, mode in enumerate(modes):
        sel = [r for r in rows if r["mode"] == mode]
        g = [r["shear"] for r in sel]
        col = MODE_COLOURS.get(mode, None)
        ax0.plot(g, [r["data_stress_kPa"] for r in sel], "o", ms=3, color=col, label=f"{mode} data")
        ax0.plot(g, [r["model_stress_kPa"] for r in sel], "-", color=col, lw=1.5)
        if k < len(small):
            ax = small[k]
            ax.plot(g, [r["data_stress_kPa"] for r in sel], "o", ms=2.5, color=col)
            ax.plot(g, [r["model_stress_kPa"] for r in sel], "-", color=col, lw=1.5)
            ax.set_title(mode, fontsize=10)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=8)
            if k % 3 == 0:
                ax.set_ylabel("shear stress (kPa)", fontsize=8)
            if k >= 3:
                ax.set_xlabel("amount of shear", fontsize=8)
    ax0.set_xlabel("amount of shear")
    ax0.set_ylabel("shear stress (kPa)")
    ax0.grid(alpha=0.3)
    ax0.legend(fontsize=8, ncol=1, loc="upper left")
    ax0.set_title("all modes (dots: data at Gauss points, lines: model)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    save_figure(fig, path)


def plot_correlation(ident: Mapping, path, title: str = "") -> None:
    """Correlation matrix of the estimates (parameters at bounds blank)."""
    plt = pyplot()
    names = ident["names"]
    C = np.array([[np.nan if v is None else v for v in row] for row in ident["correlation"]], float)
    fig, ax = plt.subplots(figsize=(6.4, 5.4))
    im = ax.imshow(np.ma.masked_invalid(C), cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax.set_yticks(range(len(names)), names)
    for i in range(len(names)):
        for j in range(len(names)):
            if np.isfinite(C[i, j]):
                ax.text(j, i, f"{C[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if abs(C[i, j]) > 0.6 else "black")
            else:
                ax.text(j, i, "bnd", ha="center", va="center", fontsize=6, color="grey")
    fig.colorbar(im, ax=ax, shrink=0.85, label="correlation")
    ax.set_title(title or "correlation of the estimates (Gauss-Newton)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_multistart(minima: Sequence[float], path, reference: float | None = None, title: str = "",
                    reference_label: str = "continuation") -> None:
    """Spread of the multi-start minima: left the sorted misfits (failed starts not drawn), right their
    relative excess over the best one (log scale), which shows whether the starts found one or several
    minima even when they agree to many digits."""
    plt = pyplot()
    from matplotlib.ticker import ScalarFormatter
    v = np.array([np.inf if x is None else x for x in minima], float)
    v = np.sort(v[np.isfinite(v)])
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    k = np.arange(1, v.size + 1)
    ax.plot(k, v, "o-", ms=4, label="multi-start minima (sorted)")
    if reference is not None:
        ax.axhline(reference, color="tab:red", ls="--", label=f"{reference_label}: {reference:.6g} mN")
    if v.size:
        lo, hi = v[0], v[-1]
        if reference is not None:
            lo, hi = min(lo, reference), max(hi, reference)
        pad = max(0.02 * lo, 0.1 * (hi - lo))
        ax.set_ylim(lo - pad, hi + pad)
    ax.yaxis.set_major_formatter(ScalarFormatter(useOffset=False))
    ax.set_xlabel("rank of the start")
    ax.set_ylabel("misfit I (mN)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or f"multi-start: {v.size} converged starts", fontsize=10)
    if v.size:
        base = min(v[0], reference) if reference is not None else v[0]
        excess = np.maximum((v - base) / base, 1e-16)
        bx.semilogy(k, excess, "o-", ms=4, color="tab:green")
        bx.axhline(1e-3, color="grey", ls=":", lw=0.8, label="0.1 %")
        bx.legend(fontsize=8)
    bx.set_xlabel("rank of the start")
    bx.set_ylabel("(I - I_best) / I_best")
    bx.grid(alpha=0.3, which="both")
    bx.set_title("relative excess over the best minimum", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


__all__ = ["MODE_COLOURS", "stress_strain_rows", "plot_stress_strain", "plot_correlation", "plot_multistart"]
