#!/usr/bin/env python
"""Land et al. (2015) refinement studies against dofs: the beam (Problem 1) and the ventricle inflation
(Problem 2) on the structured ellipsoid mesh and on the graded gmsh mesh.

Each run is stored in ``--json`` as soon as it finishes (rerunning skips the finished ones), then the table is
printed -- dofs, endocardial and epicardial apex z (mm), cavity volume (mm^3), Newton iterations, seconds --
with the change from the finest run of each mesher, and a figure (``--figure``) of the three quantities
against dofs for both meshers, with the fenicsx-pulse value on its gmsh mesh (36,367 dofs: -26.571 / -28.240
mm, 10,656 mm^3) for reference.

    python scripts/land_refinement.py --json land_refinement.json --figure land_refinement.png
    python scripts/land_refinement.py --problem 2 --meshers gmsh --levels 0,1,2
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cardiac_nlp.benchmarks.land2015 import run_problem1  # noqa: E402
from cardiac_nlp.benchmarks.land2015_ventricle import run_problem2  # noqa: E402

PULSE_GMSH = {"dofs": 36367, "endo_apex_z": -26.571, "epi_apex_z": -28.240, "cavity_volume_mm3": 10656.0}


def _key(problem, mesher, level):
    return f"p{problem}-{mesher}-{level}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", type=int, choices=[1, 2], nargs="*", default=[1, 2])
    ap.add_argument("--meshers", default="structured,gmsh")
    ap.add_argument("--levels", default="0,1,2,3,4", help="ventricle levels (default 0-4)")
    ap.add_argument("--beam-levels", default="1,2,3,4", help="beam refinements k (default 1-4)")
    ap.add_argument("--json", default="land_refinement.json")
    ap.add_argument("--figure", default=None)
    args = ap.parse_args(argv)
    store = Path(args.json)
    done = json.loads(store.read_text()) if store.exists() else {}

    def save():
        store.write_text(json.dumps(done, indent=1))

    if 1 in args.problem:
        for k in [int(v) for v in args.beam_levels.split(",") if v]:
            key = _key(1, "box", k)
            if key not in done:
                done[key] = run_problem1(k)
                save()
            r = done[key]
            print(f"beam k={k}: dofs {r['dofs']:>7}  z {r['deflection_z']:.5f}  it {r['newton_iterations']}  "
                  f"{r['seconds']:.1f} s", flush=True)
    if 2 in args.problem:
        for mesher in args.meshers.split(","):
            for lvl in [int(v) for v in args.levels.split(",") if v]:
                key = _key(2, mesher, lvl)
                if key not in done:
                    t0 = time.perf_counter()
                    done[key] = run_problem2(lvl, mesher=mesher)
                    done[key]["wall_s"] = time.perf_counter() - t0
                    save()
                r = done[key]
                if r.get("endo_apex"):
                    print(f"{mesher:>10} level {lvl}: dofs {r['dofs']:>7}  endo z {r['endo_apex'][2]:9.4f}  epi z "
                          f"{r['epi_apex'][2]:9.4f}  V {r['cavity_volume_mm3']:9.1f}  it {r['newton_iterations']:>3}  "
                          f"{r['seconds']:.0f} s", flush=True)
                else:
                    print(f"{mesher:>10} level {lvl}: failed ({r.get('error')})", flush=True)
    if args.figure:
        figure(done, args.figure)
    return 0


def figure(done: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    quantities = [("endo_apex_z", "endocardial apex z (mm)"), ("epi_apex_z", "epicardial apex z (mm)"),
                  ("cavity_volume_mm3", "cavity volume (mm$^3$)")]
    for mesher, style in (("structured", "o-"), ("gmsh", "s-")):
        runs = sorted((r for k, r in done.items() if k.startswith(f"p2-{mesher}-") and r.get("endo_apex")),
                      key=lambda r: r["dofs"])
        if not runs:
            continue
        dofs = [r["dofs"] for r in runs]
        vals = {"endo_apex_z": [r["endo_apex"][2] for r in runs], "epi_apex_z": [r["epi_apex"][2] for r in runs],
                "cavity_volume_mm3": [r["cavity_volume_mm3"] for r in runs]}
        for ax, (q, label) in zip(axes, quantities):
            ax.semilogx(dofs, vals[q], style, label=f"cardiac-nlp, {mesher} mesh")
    for ax, (q, label) in zip(axes, quantities):
        ax.semilogx([PULSE_GMSH["dofs"]], [PULSE_GMSH[q]], "k*", ms=11, label="fenicsx-pulse, gmsh mesh")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("dofs (P2-P1)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Land et al. (2015) Problem 2 (inflation to 10 kPa): refinement against dofs")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


if __name__ == "__main__":
    sys.exit(main())
