"""``cardiac-nlp benchmark land2015 --problem 1|2|3 [--refine 1,2,3]``: Land et al. (2015) benchmarks.

Problem 1 (beam) returns ``point`` (deformed position of (10, 0.5, 1)), ``dofs`` and ``newton_iterations``;
with several ``--refine`` levels it also lists every mesh (``runs``) and the deflection per level.  Problems 2
and 3 (LV ellipsoid) pass through the dict of :mod:`cardiac_nlp.benchmarks.land2015_ventricle`
(``endo_apex``, ``epi_apex``, ``cavity_volume_mm3``, ``dofs``).
"""
from __future__ import annotations

from cardiac_nlp.cli.cmd_verify import int_list
from cardiac_nlp.cli.context import positive_int
from cardiac_nlp.errors import InputError


def level_list(text: str) -> list[int]:
    """argparse ``type``: comma-separated refinement levels >= 0 ("0,1,2")."""
    return int_list(text, minimum=0)


def benchmark_land2015(args, ctx) -> dict:
    from cardiac_nlp.benchmarks.land2015 import run_land2015
    from cardiac_nlp.geometry.ventricle import LAND_LEVELS

    levels = args.refine or []
    if args.problem == 1 and min(levels, default=1) < 1:
        raise InputError(f"problem 1 has no mesh level {min(levels)}", field="refine",
                         fix="give --refine K >= 1 ((10K) x K x K boxes), e.g. --refine 1,2,3")
    bad = [k for k in levels if args.problem != 1 and k not in LAND_LEVELS]
    if bad:
        raise InputError(f"problem {args.problem} has no ellipsoid level {bad[0]}", field="refine",
                         fix=f"give --refine levels from {min(LAND_LEVELS)} to {max(LAND_LEVELS)}, "
                             "e.g. --refine 0,1,2")
    kw = {}
    if args.problem == 1:
        kw["increments"] = args.increments
    elif args.mesher != "structured":
        kw["mesher"] = args.mesher
    ctx.logger.info("Land 2015 problem %d, refinement %s", args.problem, args.refine)
    return run_land2015(args.problem, args.refine, **kw)


def register(subparsers) -> None:
    parser = subparsers.add_parser("benchmark", help="community benchmarks (Land et al. 2015)",
                                   description="Run published cardiac mechanics benchmarks.")
    sub = parser.add_subparsers(title="subcommands", metavar="SUBCOMMAND")
    land = sub.add_parser("land2015", help="Land et al. 2015: 1 beam, 2 LV inflation, 3 LV contraction",
                          description="Land et al. (2015) cardiac mechanics benchmark.  Problem 1: Guccione "
                                      "beam [0,10]x[0,1]x[0,1] mm clamped at x = 0 under 0.004 kPa follower "
                                      "pressure on z = 0; reports the deformed position of (10, 0.5, 1) "
                                      "(reference solutions: z ~ 4.1-4.2 mm).  Problems 2 and 3: LV "
                                      "ellipsoid inflation to 10 kPa and active contraction (reference apex "
                                      "positions in the paper).")
    land.add_argument("--problem", type=int, choices=[1, 2, 3], default=1, help="problem number (default 1)")
    land.add_argument("--refine", type=level_list, default=None, metavar="K1,K2,...",
                      help="mesh levels; problem 1: (10k) x k x k boxes, k >= 1 (default 1); problems 2 and 3: "
                           "ellipsoid levels 0-4, from 134 to 8,701 vertices (default 0); several levels give "
                           "a refinement study")
    land.add_argument("--increments", type=positive_int, default=4, metavar="M",
                      help="problem 1: load increments of the pressure continuation (default 4)")
    land.add_argument("--mesher", choices=["structured", "gmsh"], default="structured",
                      help="problems 2 and 3: the structured ellipsoid mesh (default) or the graded gmsh mesh; "
                           "--refine picks the level of either")
    land.set_defaults(handler=benchmark_land2015)
