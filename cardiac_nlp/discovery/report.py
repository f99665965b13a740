"""The discovery report: ``discovery.json``, ``report.md`` and figures in one folder.

* ``discovery.json`` -- :meth:`~cardiac_nlp.discovery.loop.DiscoveryResult.to_dict` (``steps`` with
  ``effect``, ``score``, ``misfit_before``, ``misfit_after``, ..., ``final_misfit``, every round's scores,
  refits and residual analysis);
* ``report.md`` -- what was added, where it acts, the misfit before/after per region, the parameters found,
  the candidates the data cannot tell apart and those they do not see;
* ``residual_maps.png`` -- region misfits (S_region / (n sigma^2), one common sigma: the final fit's) of the
  start and of every model the loop reached, one heat map each;
* ``scores.png`` -- the predicted misfit reduction of every candidate per round, with the significance
  threshold; plus the problem's own figures (``DiscoveryProblem.figures(result, folder)``, optional).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy import stats

from ..nlp.result import jsonable
from ..reports.figures import pyplot, save_figure
from ..runtime.checkpoint import atomic_write_text
from .loop import DiscoveryResult, Fit
from .residuals import ResidualAnalysis, analyse


def _common_sigma(result: DiscoveryResult) -> float:
    return float(result.final_analysis.sigma)


def _region_grid(analysis: ResidualAnalysis, sigma: float):
    """(row labels, column labels, values log10(S_region / (n sigma^2)), signed means) of a residual map."""
    by = analysis.by
    rows = list(dict.fromkeys(str(r.region.get(by[0], "all")) if by else "all" for r in analysis.regions))
    cols = list(dict.fromkeys("/".join(str(r.region[b]) for b in by[1:]) if len(by) > 1 else "all"
                              for r in analysis.regions))
    V = np.full((len(rows), len(cols)), np.nan)
    M = np.full((len(rows), len(cols)), np.nan)
    for r in analysis.regions:
        i = rows.index(str(r.region.get(by[0], "all")) if by else "all")
        j = cols.index("/".join(str(r.region[b]) for b in by[1:]) if len(by) > 1 else "all")
        V[i, j] = math.log10(max(r.misfit / (max(r.n, 1e-300) * sigma ** 2), 1e-3))
        M[i, j] = r.mean
    return rows, cols, V, M


def _fits(result: DiscoveryResult) -> list[tuple[str, Fit]]:
    out = [("start: " + result.initial.label, result.initial)]
    for r in result.rounds:
        if r.added is not None:
            out.append((f"+{r.added.candidate.name}: {r.added.fit.label}", r.added.fit))
    return out


def plot_residual_maps(result: DiscoveryResult, path: Path) -> Path:
    plt = pyplot()
    sigma = _common_sigma(result)
    fits = _fits(result)
    by = result.problem.region_by
    grids = [(title, _region_grid(analyse(f.residuals, f.n_params, by=by), sigma)) for title, f in fits]
    n = len(grids)
    ncols = min(n, 3)
    nrows = int(math.ceil(n / ncols))
    rows0, cols0 = grids[0][1][0], grids[0][1][1]
    fig, axes = plt.subplots(nrows, ncols, figsize=(1.2 + 0.9 * len(cols0) * ncols + 1.5,
                                                   0.9 + 0.32 * len(rows0) * nrows + 0.8), squeeze=False)
    vmax = max(2.0, max(float(np.nanmax(g[2])) for _, g in grids))
    im = None
    for k, (title, (rows, cols, V, _)) in enumerate(grids):
        ax = axes[k // ncols][k % ncols]
        im = ax.imshow(V, cmap="magma_r", vmin=-1.0, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(cols)))
        ax.set_xticklabels(cols, rotation=30, ha="right", fontsize=7)
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels(rows, fontsize=7)
        ax.set_title(title, fontsize=9)
        for i in range(V.shape[0]):
            for j in range(V.shape[1]):
                if np.isfinite(V[i, j]):
                    ax.text(j, i, f"{10 ** V[i, j]:.3g}", ha="center", va="center", fontsize=6,
                            color="white" if V[i, j] > 0.6 * vmax else "black")
    for k in range(n, nrows * ncols):
        axes[k // ncols][k % ncols].axis("off")
    fig.colorbar(im, ax=axes, shrink=0.8, label="log10 misfit / (n sigma^2)")
    fig.suptitle(f"residual maps: region misfit in units of the noise (sigma = {sigma:.3g} {result.problem.units}"
                 f", 1 = noise)", fontsize=10)
    save_figure(fig, path)
    return path


def plot_scores(result: DiscoveryResult, path: Path) -> Path:
    plt = pyplot()
    rounds = [r for r in result.rounds if r.scores]
    n = max(len(rounds), 1)
    tall = max(3.8, 1.2 + 0.16 * max((len(r.scores) for r in rounds), default=1))
    fig, axes = plt.subplots(1, n, figsize=(max(4.2 * n, 7.5), tall), squeeze=False)
    for ax, r in zip(axes[0], rounds):
        names = [s.name for s in r.scores]
        vals = [max(s.reduction, 0.0) for s in r.scores]
        colours = ["tab:red" if (r.added is not None and s.name == r.added.candidate.name)
                   else ("tab:orange" if s.significant else "tab:gray") for s in r.scores]
        y = np.arange(len(names))
        ax.barh(y, vals, color=colours)
        ax.set_yticks(y)
        ax.set_yticklabels(names, fontsize=7)
        ax.invert_yaxis()
        # reduction needed for significance (F / chi^2 at the Bonferroni level, k = 1)
        res = r.fit.residuals
        level = result.settings["alpha"] / max(len(r.scores), 1)
        if res.sigma is not None:
            need = stats.chi2.isf(level, 1) * res.sigma ** 2
        else:
            dof = max(res.n_effective - r.fit.n_params - 1, 1.0)
            fcrit = stats.f.isf(level, 1, dof)
            need = r.fit.misfit * fcrit / (dof + fcrit)
        ax.axvline(need, color="k", ls="--", lw=1, label="significance (k = 1)")
        ax.set_xscale("symlog", linthresh=max(need * 1e-2, 1e-12))
        ax.set_xlabel(f"predicted misfit reduction ({result.problem.units}^2)", fontsize=8)
        added = r.added.candidate.name if r.added is not None else "nothing"
        ax.set_title(f"round {r.index}: {r.fit.label} -> adds {added}", fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3, axis="x")
    fig.suptitle("score tests (adjoint gradient + Gauss-Newton curvature)\nred: added, orange: significant, "
                 "grey: not significant", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    return path


def _fmt(v, digits=4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "inf"
        return f"{v:.{digits}g}"
    return str(v)


def _flat(d: dict, prefix: str = "") -> dict:
    """Scalar entries of a nested dict as ``{"a.b": value}`` (lists and None left out)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float, str)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = v
    return out


def markdown(result: DiscoveryResult, figures: list[str]) -> str:
    d = result.to_dict()
    u = result.problem.units
    lines = [f"# Model discovery: {result.problem.title}", ""]
    lines += [f"Start: **{d['initial_model']}**, misfit S = {_fmt(d['initial_misfit'])} {u}^2. "
              f"Final: **{d['final_model']}**, misfit S = {_fmt(d['final_misfit'])} {u}^2 "
              f"(rms {_fmt(d['final_rms'])} {u}).", ""]
    fa = result.final_analysis
    lines += [f"Noise level sigma = {_fmt(fa.sigma)} {u} ({fa.sigma_source}); final runs test p = "
              f"{_fmt(fa.runs.p_value)}, chi-square p = {_fmt(fa.chi_square.p_value)}; significance level "
              f"alpha = {result.settings['alpha']} (Bonferroni over candidates and regions).", ""]
    if d["steps"]:
        lines += ["## Added effects", "",
                  "| step | effect | kind | where | score (pred. reduction) | rank | misfit before | misfit after "
                  "| drop | LR test p | BIC before -> after |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for k, s in enumerate(d["steps"]):
            lines.append(f"| {k + 1} | {s['effect']} | {s['kind']} | {s['where']} | {_fmt(s['score'])} | {s['rank']} | "
                         f"{_fmt(s['misfit_before'])} | {_fmt(s['misfit_after'])} | {100 * s['relative_drop']:.1f} % | "
                         f"{_fmt(s['test']['p_value'], 3)} | {_fmt(s['bic_before'])} -> {_fmt(s['bic_after'])} |")
        lines.append("")
        for k, s in enumerate(d["steps"]):
            lines.append(f"* step {k + 1}, **{s['effect']}**: {s['explanation']}.")
            if s["ambiguous_with"]:
                lines.append(f"  The data cannot tell it apart from {', '.join(s['ambiguous_with'])} (refits "
                             "within the noise of each other): the group is named, none is preferred by the data.")
            if s["group"]:
                lines.append(f"  Collinear group of the Gauss-Newton columns: {', '.join(s['group'])}.")
        lines.append("")
    else:
        lines += ["## Added effects", "", "None: no candidate explains more of the misfit than the noise can.", ""]
    lines += ["## Parameters found", "", "| parameter | value |", "|---|---|"]
    for k, v in d["final_params"].items():
        lines.append(f"| {k} | {_fmt(v, 6) if not isinstance(v, list) else ', '.join(_fmt(x) for x in v)} |")
    lines.append("")
    lines += ["## Rounds", ""]
    for r in result.rounds:
        lines += [f"### Round {r.index}: {r.fit.label} (S = {_fmt(r.fit.misfit)} {u}^2)", ""]
        desc = _flat(result.problem.describe_fit(r.fit))
        if desc:
            lines += ["Fit: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in desc.items()) + ".", ""]
        dis = r.analysis.disagreeing
        if dis:
            lines.append("Regions where model and data disagree beyond the noise: " +
                         "; ".join(f"{', '.join(f'{k} {v}' for k, v in g.region.items())} "
                                   f"(x{_fmt(g.ratio, 3)} noise, mean residual {_fmt(g.mean, 3)} {u})" for g in dis)
                         + ".")
        else:
            lines.append("No region disagrees with the data beyond the noise.")
        lines.append("")
        if r.scores:
            lines += ["| rank | candidate | kind | where | dS/dtheta at 0 | predicted reduction | p (adj.) | "
                      "visibility | group |", "|---|---|---|---|---|---|---|---|---|"]
            for s in r.scores:
                grad = ", ".join(_fmt(g, 3) for g in s.gradient[:3]) + (" ..." if s.gradient.size > 3 else "")
                vis = "unseen" if s.visibility == 0 else _fmt(s.visibility, 3)
                lines.append(f"| {s.rank} | {s.name}{' *' if s.significant else ''} | {s.candidate.kind} | "
                             f"{s.candidate.where} | {grad} | {_fmt(s.reduction)} | {_fmt(s.p_adjusted, 3)} | {vis} | "
                             f"{', '.join(s.group)} |")
            lines.append("")
            unseen = [s.name for s in r.scores if s.visibility == 0]
            absorbed = [s.name for s in r.scores if 0 < s.visibility < 1e-3]
            if unseen:
                lines.append(f"Not seen by these data at all (zero derivative): {', '.join(unseen)}.")
            if absorbed:
                lines.append(f"Absorbed by the current model (effect within 0.1 % of its own directions): "
                             f"{', '.join(absorbed)}.")
            groups = {tuple(s.group) for s in r.scores if s.group}
            for g in sorted(groups):
                lines.append(f"The data cannot tell apart: {', '.join(g)} (collinear Gauss-Newton columns).")
            pairs = sorted({tuple(sorted((s.name, o))) for s in r.scores for o in s.opposite})
            for a, b in pairs:
                lines.append(f"{a} and {b} act in opposite directions on the residuals: these data see only "
                             f"their difference (more {a} is less {b}).")
            lines.append("")
        for f in r.refits:
            if f.fit is None:
                lines.append(f"* refit +{f.candidate.name}: {f.message}")
            else:
                lines.append(f"* refit +{f.candidate.name}: S = {_fmt(f.fit.misfit)} {u}^2, {f.test.name} p = "
                             f"{_fmt(f.test.p_value, 3)}, BIC {_fmt(f.bic)}: {f.message}")
        if r.refits:
            lines.append("")
        if r.info.get("stopped"):
            lines += [f"Stopped: {r.info['stopped']}.", ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in figures] + [""]
    return "\n".join(lines)


def write_report(result: DiscoveryResult, folder) -> dict:
    """Write the report files into ``folder`` (an existing folder); returns their paths by name."""
    folder = Path(folder)
    figures = [plot_residual_maps(result, folder / "residual_maps.png"), plot_scores(result, folder / "scores.png")]
    extra = getattr(result.problem, "figures", None)
    if callable(extra):
        figures += list(extra(result, folder))
    data = result.to_dict()
    atomic_write_text(folder / "discovery.json", json.dumps(jsonable(data), indent=1))
    atomic_write_text(folder / "report.md", markdown(result, [str(p) for p in figures]))
    return {"json": str(folder / "discovery.json"), "markdown": str(folder / "report.md"),
            "figures": [str(p) for p in figures]}


__all__ = ["write_report", "markdown", "plot_residual_maps", "plot_scores"]
