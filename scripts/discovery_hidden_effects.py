"""Hidden-effect study of the discovery loop: data made with an effect, fitted by a model without it.

For every case: which effects the loop adds, the rank and score of the true effect in the round that adds
it, the scores of the others, and the misfit before and after.  Shear cases take seconds (homogeneous
cube); each LV case a few minutes on one core (coarse ellipsoid, 86 vertices).

    python scripts/discovery_hidden_effects.py [--only shear|lv] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np


def shear_cases():
    from cardiac_nlp.experiments.parameter_sets import get_parameter_set
    from cardiac_nlp.experiments.shear.data import load_builtin_dokos
    from cardiac_nlp.experiments.shear.discovery import ShearDiscovery
    from cardiac_nlp.experiments.shear.model import HomogeneousShearModel
    from cardiac_nlp.experiments.shear.synthetic import synthetic_data

    ho = get_parameter_set("ho2009", "ho")
    ti = get_parameter_set("ho2009", "ho-ti")
    shears = np.linspace(0.0, 0.5, 21)[1:]
    ortho = synthetic_data(HomogeneousShearModel("ho"), ho, shears=shears)
    yield "shear: orthotropic data, TI fit", {"sheet", "fibre-sheet"}, ShearDiscovery(ortho, law="ho-ti")
    noisy = synthetic_data(HomogeneousShearModel("ho"), ho, shears=shears, noise=0.02, seed=3)
    yield ("shear: orthotropic data + 2 % noise, TI fit", {"sheet", "fibre-sheet"},
           ShearDiscovery(noisy, law="ho-ti", noise_model="relative"))
    for seed in range(3):
        neg = synthetic_data(HomogeneousShearModel("ho-ti"), ti, shears=shears, noise=0.03, seed=seed)
        yield f"shear: negative control (TI data + 3 % noise, seed {seed})", set(), \
            ShearDiscovery(neg, law="ho-ti", noise_model="relative")
    yield "shear: Dokos et al. 2002 data, TI start", None, ShearDiscovery(load_builtin_dokos(), law="ho-ti")


def lv_cases():
    from cardiac_nlp.experiments.lv.discovery import (LVDiscovery, loaded_reference_measurements,
                                                      synthetic_measurements)
    from cardiac_nlp.experiments.lv.model import load_geometry

    g = load_geometry(None, geometry="human", size=None, resolution=(4, 12, 1))
    P = [0.5, 1.0, 1.5]
    noise = dict(noise=0.002, seed=1)
    yield "lv: scar in segments 3, 4", {"scar:3", "scar:4"}, LVDiscovery(
        g, synthetic_measurements(g, P, scar={3: 4.0, 4: 4.0}, **noise))
    yield "lv: basal spring 10x", {"basal-spring"}, LVDiscovery(
        g, synthetic_measurements(g, P, log_spring=math.log(10.0), **noise))
    yield "lv: fibre helix angle +20 deg", {"fibre-angle"}, LVDiscovery(
        g, synthetic_measurements(g, P, fibre_offset_deg=20.0, **noise))
    image, meas = loaded_reference_measurements(g, 0.5, P, **noise)
    yield "lv: image geometry loaded by 0.5 kPa", {"loaded-reference"}, LVDiscovery(image, meas)
    yield "lv: atrial tension 3 kPa at the last point", {"atrial-tension"}, LVDiscovery(
        g, synthetic_measurements(g, P, Ta_kPa=3.0, **noise))
    yield "lv: negative control (0.5 % noise)", set(), LVDiscovery(
        g, synthetic_measurements(g, P, noise=0.005, seed=4))


def run_case(name, truth, problem, max_steps):
    from cardiac_nlp.discovery.loop import discover

    t0 = time.perf_counter()
    res = discover(problem, max_steps=max_steps, confirm=2)
    row = {"case": name, "added": res.added, "initial_misfit": res.initial.misfit, "final_misfit": res.final.misfit,
           "drop": 1.0 - res.final.misfit / res.initial.misfit if res.initial.misfit > 0 else 0.0,
           "seconds": time.perf_counter() - t0, "steps": []}
    for r in res.rounds:
        if r.added is None:
            continue
        sc = {s.name: s for s in r.scores}
        row["steps"].append({"effect": r.added.candidate.name, "rank": sc[r.added.candidate.name].rank,
                             "score": sc[r.added.candidate.name].reduction,
                             "others": {s.name: s.reduction for s in r.scores[:6]
                                        if s.name != r.added.candidate.name},
                             "misfit_before": r.fit.misfit, "misfit_after": r.added.fit.misfit})
    row["true"] = None if truth is None else sorted(truth)
    row["named_true"] = None if truth is None else set(res.added) == set(truth)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=("shear", "lv"), default=None)
    ap.add_argument("--json", default=None, help="write the rows as JSON")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(f"load: {os.getloadavg()}")
    rows = []
    groups = [("shear", shear_cases, 4), ("lv", lv_cases, 3)]
    for kind, cases, steps in groups:
        if args.only and args.only != kind:
            continue
        for name, truth, problem in cases():
            row = run_case(name, truth, problem, steps)
            rows.append(row)
            print(f"{name}: adds {row['added'] or 'nothing'} (true: {row['true']}), misfit "
                  f"{row['initial_misfit']:.4g} -> {row['final_misfit']:.4g} ({100 * row['drop']:.1f} %), "
                  f"{row['seconds']:.0f} s")
            for s in row["steps"]:
                others = ", ".join(f"{k} {v:.3g}" for k, v in s["others"].items())
                print(f"    + {s['effect']} rank {s['rank']} score {s['score']:.4g} "
                      f"({s['misfit_before']:.4g} -> {s['misfit_after']:.4g}); others: {others}")
    print(f"load: {os.getloadavg()}")
    if args.json:
        from cardiac_nlp.nlp.result import jsonable
        with open(args.json, "w") as fh:
            json.dump(jsonable(rows), fh, indent=1)


if __name__ == "__main__":
    main()
