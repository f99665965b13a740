"""``cardiac-nlp check-data --kind KIND FILE`` (hidden): validate a data file and summarise it.

Used by the malformed-input corpus (``tests/malformed``) and handy before a long run.  A kind is one
entry of :data:`CHECKERS`: a function ``(path, args) -> dict`` that loads the file with the same loader the
real commands use (so the same one-line :class:`~cardiac_nlp.errors.InputError` comes out) and returns a
summary.  To support a new kind, add its checker function and one line to :data:`CHECKERS`.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable


def _check_shear(path: str, args: argparse.Namespace) -> dict:
    """Simple-shear CSV (see :mod:`cardiac_nlp.experiments.shear.data`)."""
    from cardiac_nlp.experiments.shear.data import load_shear_data

    data = load_shear_data(path, face_area_mm2=args.face_area)
    return {"kind": "shear", **data.summary()}


#: kind -> checker ``(path, args) -> summary dict``.
CHECKERS: dict[str, Callable[[str, argparse.Namespace], dict]] = {
    "shear": _check_shear,
}


def check_data(args: argparse.Namespace, ctx) -> dict:
    """Handler: run the checker of ``--kind`` on ``FILE``."""
    ctx.logger.info("checking %s data in %s", args.kind, args.file)
    return CHECKERS[args.kind](args.file, args)


def register(subparsers) -> None:
    """Add the hidden ``check-data`` command (no ``help=``, so it is not listed)."""
    parser = subparsers.add_parser(
        "check-data",
        description="Validate a data file with the loader the commands use and print a summary.  "
                    "Exit status 2 with a one-line message naming the file, line, column and fix if it "
                    "is malformed.")
    parser.add_argument("--kind", required=True, choices=sorted(CHECKERS), help="kind of data file")
    parser.add_argument("file", metavar="FILE",
                        help="the file to check ('builtin:dokos2002' = the packaged shear data)")
    parser.add_argument("--face-area", type=float, default=9.0, metavar="MM2",
                        help="shear: area of the sheared face in mm^2, for stress -> force (default: 9)")
    parser.set_defaults(handler=check_data)
