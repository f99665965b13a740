"""Figures of the Paper III fits (thesis Figs. 4.5-4.11) from a
:class:`~cardiac_nlp.experiments.lv.stiffness_fit.StiffnessRunResult`.

* :func:`plot_l_curve` -- I_smooth* against I_data* in log-log axes, lam next to each point, the corner ringed;
* :func:`plot_strain_pressure` -- model (lines) and measured (dots) segment strains against the cavity
  pressure, one panel per direction, lines coloured by the segment's scar fraction (Fig. 4.6);
* :func:`plot_equibiaxial` -- fibre (solid) and cross-fibre (dotted) equibiaxial stress per region
  (Fig. 4.10) and, with scar data, the healthy and scarred averages of the basal and mid segments (Fig. 4.11);
* :func:`plot_pv_klotz` -- the model's passive PV curve, the measured volumes and the Klotz EDPVR (Fig. 4.9);
* :func:`plot_unloading` -- reference volume and I* per Algorithm-2 iteration (Table 4.2);
* :func:`write_bullseyes` -- one AHA bull's-eye of the segment averages per parameter (Fig. 4.7/Table 4.3).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ...reports.bullseye import bullseye_figure
from ...reports.figures import pyplot, save_figure
from .equibiaxial import DEFAULT_STRETCH, group_average
from .stiffness import PARAMETERS

LABELS = {"a": "a (kPa)", "b": "b", "a_f": "a_f (kPa)", "b_f": "b_f"}
DIRECTION_TITLES = ("circumferential", "radial", "longitudinal")


def _scar_colour(fraction: float, cmap=None):
    import matplotlib as mpl

    return (cmap or mpl.colormaps["coolwarm"])(0.1 + 0.85 * float(np.clip(fraction, 0, 1)))


def plot_l_curve(curve, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    ax.loglog(curve.I_data, curve.I_smooth, "o-", color="tab:blue", ms=5)
    for lam, x, y in zip(curve.lams, curve.I_data, curve.I_smooth):
        ax.annotate(f"{lam:.3g}", (x, y), textcoords="offset points", xytext=(5, 4), fontsize=7)
    ax.loglog([curve.I_data[curve.corner]], [curve.I_smooth[curve.corner]], "o", mfc="none", mec="crimson",
              ms=14, mew=2, label=f"corner: lam = {curve.lam:.3g} ({curve.method})")
    ax.set_xlabel("I_data* (eq. 4.5)")
    ax.set_ylabel("I_smooth* (eq. 4.6)")
    ax.set_title("L-curve of the smoothing weight (thesis Fig. 4.5)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def plot_strain_pressure(series, curves: Mapping, scar: Mapping[int, float] | None, path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.3), sharex=True)
    seg_ids = list(series.segment_ids)
    p_path = curves["strain_path_kPa"]
    model = curves["strain_path"]
    import matplotlib as mpl

    seg_cmap = mpl.colormaps["tab20"]
    for k, ax in enumerate(axes):
        for i, s in enumerate(seg_ids):
            col = _scar_colour(scar.get(s, 0.0)) if scar else seg_cmap(i % 20)
            ax.plot(p_path, model[:, i, k], "-", color=col, lw=1.2, label=f"{s}" if k == 0 else None)
            meas = series.strains[:, i, k]
            ok = np.isfinite(meas)
            ax.plot(series.pressures[ok], meas[ok], "o", ms=3, color="k")
        ax.set_title(DIRECTION_TITLES[k], fontsize=10)
        ax.set_xlabel("cavity pressure (kPa)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("strain diag(F F0^-1) - 1")
    axes[0].legend(fontsize=6, ncol=2, title="segment", title_fontsize=7, loc="best")
    fig.suptitle("segment strains: model (lines) and measured (dots)" +
                 (", colour = scar fraction (blue 0 .. red 1)" if scar else ""), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_equibiaxial(curves: Sequence[Mapping], scar: Mapping[int, float] | None, path,
                     groups_path=None, stretch=DEFAULT_STRETCH) -> None:
    plt = pyplot()
    import matplotlib as mpl

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.3))
    seg_cmap = mpl.colormaps["tab20"]
    basal = [c for c in curves if c["segment"] <= 6]
    mid_apical = [c for c in curves if c["segment"] > 6]
    for ax, sel, title in ((axes[0], basal, "basal segments 1-6"), (axes[1], mid_apical, "mid and apical 7-16")):
        for c in sel:
            col = _scar_colour(c["scar_fraction"]) if scar else seg_cmap((c["segment"] - 1) % 20)
            ax.plot(stretch, c["fibre_kPa"], "-", color=col, lw=1.3, label=str(c["segment"]))
            ax.plot(stretch, c["cross_kPa"], ":", color=col, lw=1.3)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("in-plane stretch (fibre = cross-fibre diagonal of F)")
        ax.set_ylabel("Cauchy stress (kPa)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2, title="segment", title_fontsize=7)
    fig.suptitle("simulated equibiaxial extension with regional mean parameters (solid: fibre, dotted: "
                 "cross-fibre)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    if groups_path is None or not scar:
        return
    basal_mid = [s for s in range(1, 13)]
    scarred = [s for s in basal_mid if scar.get(s, 0.0) > 0]
    healthy = [s for s in basal_mid if scar.get(s, 0.0) == 0]
    fig, ax = plt.subplots(figsize=(5.4, 4.2))
    for segs, col, name in ((healthy, "tab:blue", "scar-free"), (scar and scarred, "tab:red", "scar-containing")):
        avg = group_average(curves, segs) if segs else None
        if avg is None:
            continue
        ax.plot(stretch, avg[0], "-", color=col, lw=1.8, label=f"{name} ({len(segs)} segments), fibre")
        ax.plot(stretch, avg[1], ":", color=col, lw=1.8, label=f"{name}, cross-fibre")
    ax.set_xlabel("in-plane stretch")
    ax.set_ylabel("Cauchy stress (kPa)")
    ax.set_title("basal and mid segments, healthy vs scarred (Fig. 4.11)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, groups_path)


def plot_pv_klotz(curves: Mapping, series, klotz, path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.3))
    ax.plot(curves["path_volume_mL"], curves["path_kPa"], "-", color="tab:green", lw=2,
            label="model (unloaded reference, passive inflation)")
    v = np.asarray(series.volumes_mL, float)
    ok = np.isfinite(v)
    if np.any(ok):
        ax.plot(v[ok], series.pressures[ok], "o", color="k", ms=5, label="measured")
    ax.plot(curves["measured_model_volume_mL"], series.pressures, "x", color="tab:green", ms=6,
            label="model at the measured pressures")
    if klotz is not None:
        vv = np.linspace(klotz.v0_mL, max(np.nanmax(curves["path_volume_mL"]), klotz.edv_mL) * 1.02, 100)
        ax.plot(vv, klotz.pressure_kPa(vv), "--", color="tab:blue", lw=1.5,
                label=f"Klotz et al. 2006 (V0 = {klotz.v0_mL:.1f} mL)")
    ax.set_xlabel("cavity volume (mL)")
    ax.set_ylabel("cavity pressure (kPa)")
    ax.set_ylim(bottom=0.0, top=max(float(np.max(curves["path_kPa"])), float(np.max(series.pressures))) * 1.15)
    ax.set_title("pressure-volume relation (thesis Fig. 4.9)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_figure(fig, path)


def plot_unloading(rows: Sequence[Mapping], path) -> None:
    plt = pyplot()
    it = [r["iteration"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    axes[0].plot(it, [r["volume_mL"] for r in rows], "o-")
    axes[0].set_ylabel("reference cavity volume (mL)")
    axes[1].semilogy(it, [max(r["I_star"], 1e-300) for r in rows], "o-", color="tab:orange")
    axes[1].set_ylabel("I* after the fit")
    axes[2].semilogy(it, [max(r["reinflation_distance_mm"], 1e-300) for r in rows], "o-", color="tab:green",
                     label="re-inflated reference to image")
    if "D_max_mm" in rows[0]:
        axes[2].semilogy(it, [max(r["D_max_mm"], 1e-300) for r in rows], "s--", color="tab:red",
                         label="reference to true unloaded mesh")
    axes[2].set_ylabel("max vertex distance (mm)")
    axes[2].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel("Algorithm 2 iteration")
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    save_figure(fig, path)


def write_bullseyes(regions: Sequence[Mapping], out: Path, scar: Mapping[int, float] | None = None) -> list[Path]:
    """bullseye_<parameter>.png for the four parameters; scarred segments (fraction > 0) outlined."""
    paths = []
    marked = [s for s, f in (scar or {}).items() if f > 0]
    for n in PARAMETERS:
        values = {r["segment"]: r[n] for r in regions}
        fig = bullseye_figure(values, label=LABELS[n], title=f"segment averages of {n}", marked=marked,
                              cmap="magma")
        p = Path(out) / f"bullseye_{n}.png"
        save_figure(fig, p)
        paths.append(p)
    return paths


__all__ = ["plot_l_curve", "plot_strain_pressure", "plot_equibiaxial", "plot_pv_klotz", "plot_unloading",
           "write_bullseyes"]
