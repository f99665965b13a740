"""The ``cardiac-nlp`` command line: parser assembly, command plugins, output and the error policy.

Plugin contract for commands
============================

Every command lives in its own module ``cardiac_nlp/cli/cmd_<name>.py`` listed in :data:`COMMAND_MODULES`.
The module exposes::

    def register(subparsers) -> None:
        parser = subparsers.add_parser("shear", help="one line for the command list",
                                       description="paragraphs for 'cardiac-nlp shear --help'")
        sub = parser.add_subparsers(title="subcommands", metavar="SUBCOMMAND")   # optional nesting
        fit = sub.add_parser("fit", help="...", description="...")
        fit.add_argument("--gauss-points", type=int, default=40, help="...")
        add_output_options(fit)            # --out/--overwrite/--resume   (cardiac_nlp.cli.context)
        add_parallel_options(fit)          # --workers/--scheduler
        fit.set_defaults(handler=fit_handler)

    def fit_handler(args, ctx) -> dict:    # ctx: cardiac_nlp.cli.context.RunContext
        ...
        return {"objective": 0.12, "out": args.out}

Rules:

* ``register`` must be cheap: import numpy/solvers inside the handler, not at module top level, so that
  ``cardiac-nlp --help`` stays fast.  Leave a command without ``help=`` to hide it from the command list.
* Every parser created through ``subparsers`` (at any depth) automatically carries the global options
  ``--json``, ``--quiet``, ``--debug`` and ``--log-level``; do not add them yourself.
* The handler returns a JSON-able dict (numpy scalars/arrays, tuples and paths are converted).  With
  ``--json`` it is printed as JSON on stdout and nothing else reaches stdout (even output of C libraries
  is diverted to stderr while the handler runs); otherwise a short human summary is printed
  (``key: value`` lines; a list of dicts becomes a table).  Handlers must not print results themselves.
* Errors: raise :class:`~cardiac_nlp.errors.InputError` for every user mistake (its message is one line
  naming the source, the field and the fix, in command-line terms: options, not keyword arguments) and
  :class:`~cardiac_nlp.errors.SolverError` when numerics fail.  Write outputs through
  ``ctx.output_dir(...)`` so a failure leaves no partial output folder.  The ``--out`` folder of a command
  with :func:`~cardiac_nlp.cli.context.add_output_options` is locked for the whole run before the handler
  starts (a second run on it exits 2 at once).
* Every option of a leaf command is automatically available to ``cardiac-nlp run`` problem files
  (``--gauss-points 40`` <-> ``gauss-points = 40``), so keep option names stable and give them a ``type``.
* A module in :data:`COMMAND_MODULES` that fails to import shows up as "(unavailable: ...)" and exits 1
  with the import error when invoked; the other commands keep working.

Error policy and exit status
============================

====  ===========================================================================================
 0    success
 1    unexpected internal error: one line plus a hint to rerun with ``--debug`` (full traceback)
 2    bad input or usage: exactly one line ``cardiac-nlp: error: <message>`` on stderr; InputError,
      argparse usage errors, and missing/unreadable files, TOML/JSON syntax and encoding errors
 3    solver failure (SolverError, ConvergenceError): one line
130   interrupted (Ctrl-C): one line telling how to continue with ``--resume``
====  ===========================================================================================

``--debug`` prints the traceback before the error line in every case.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import sys
import traceback
from collections.abc import Mapping
from typing import Any

from cardiac_nlp.cli.context import LOG_LEVELS, RunContext
from cardiac_nlp.errors import CardiacNLPError, InputError, SolverError

PROG = "cardiac-nlp"

#: Command modules of ``cardiac_nlp.cli``, imported in this order (their commands are listed in this order).
COMMAND_MODULES = ["cmd_verify", "cmd_benchmark", "cmd_shear", "cmd_lv", "cmd_discover", "cmd_run", "cmd_demo",
                   "cmd_data"]

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_SOLVER, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

#: Global options and their values when not given.
GLOBAL_DEFAULTS = {"json": False, "quiet": False, "debug": False, "log_level": None}

DESCRIPTION = """\
cardiac-nlp personalises models of cardiac mechanics from measurements: it solves incompressible
hyperelasticity on Taylor-Hood tetrahedra, computes adjoint gradients and fits material parameters
with IPOPT (full-space and reduced-space formulations).  Units: mm, kPa, mN, mL.
"""

EPILOG = """\
examples:
  cardiac-nlp demo --out cardiac-nlp-demo     quick tour: a small fit, its report and figures
  cardiac-nlp run shear-dokos                 run the declarative problem models/shear-dokos.toml
  cardiac-nlp run --list                      list the declarative problems available
  cardiac-nlp COMMAND --help                  options of one command

output:
  Results go to the folder given by --out.  It appears only when the run succeeds (work happens in a
  hidden .NAME.partial folder next to it); an interrupted run keeps its finished units there and
  continues with --resume.  Each output folder holds a run.log.  One run at a time per folder: a second
  run on the same --out exits 2 at once, naming the first (pid, host, start time).

exit status:
  0 success, 1 internal error (rerun with --debug), 2 bad input or usage, 3 solver failure,
  130 interrupted (rerun with --resume)
"""


class UsageError(Exception):
    """A command-line usage error (raised by :class:`CommandParser` instead of exiting)."""

    def __init__(self, message: str, prog: str):
        super().__init__(message)
        self.message = message
        self.prog = prog


class _HelpFormatter(argparse.HelpFormatter):
    """Wraps description/epilog paragraphs (blank-line separated) but keeps indented blocks verbatim."""

    def __init__(self, prog: str):
        super().__init__(prog, max_help_position=32, width=min(110, max(60, _terminal_width())))

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        import textwrap

        paragraphs = []
        for block in text.strip("\n").split("\n\n"):
            lines = block.split("\n")
            if any(line.startswith(" ") for line in lines[1:]) or lines[0].startswith(" "):
                paragraphs.append("\n".join(indent + line for line in lines))
            else:
                paragraphs.append(textwrap.fill(" ".join(block.split()), width, initial_indent=indent,
                                                subsequent_indent=indent))
        return "\n\n".join(paragraphs)


def _terminal_width() -> int:
    try:
        return os.get_terminal_size().columns
    except OSError:
        return 100


class CommandParser(argparse.ArgumentParser):
    """ArgumentParser of every ``cardiac-nlp`` (sub)command.

    It adds the global options to itself (so they work before or after the command words), raises
    :class:`UsageError` instead of printing usage and exiting, and -- being the ``parser_class`` inherited
    by ``add_subparsers`` -- makes every nested parser behave the same.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)
        if kwargs.get("add_help", True):
            _add_global_options(self)
        self.set_defaults(_cli_parser=self)

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(message, self.prog)


def _add_global_options(parser: argparse.ArgumentParser) -> None:
    # default=SUPPRESS: a flag given before the command word is not reset by the command's parser.
    group = parser.add_argument_group("global options")
    group.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                       help="print the result as JSON on stdout (nothing else goes to stdout)")
    group.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="no progress bars, only errors on stderr")
    group.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show tracebacks and debug messages")
    group.add_argument("--log-level", choices=LOG_LEVELS, type=str.lower, default=argparse.SUPPRESS,
                       metavar="LEVEL", help=f"stderr log level: {', '.join(LOG_LEVELS)} (default: warning)")


# ----------------------------------------------------------------------------------------------------------
# Parser assembly
# ----------------------------------------------------------------------------------------------------------

def _command_name(module_name: str) -> str:
    return module_name.rsplit(".", 1)[-1].removeprefix("cmd_").replace("_", "-")


def _register_unavailable(subparsers, module_name: str, exc: BaseException) -> None:
    """A stand-in command that reports why the module could not be loaded."""
    name = _command_name(module_name)
    if name in subparsers.choices:
        return
    reason = f"{type(exc).__name__}: {exc}".replace("\n", " ")

    def unavailable(args, ctx):
        raise RuntimeError(f"command '{name}' is unavailable ({reason})") from exc

    parser = subparsers.add_parser(name, help=f"(unavailable: {reason})")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    parser.set_defaults(handler=unavailable)


def _load_commands(subparsers, module_names: list[str]) -> None:
    for name in module_names:
        module_name = name if "." in name else f"{__package__}.{name}"
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:  # a broken command module must not break the other commands
            _register_unavailable(subparsers, module_name, exc)
            continue
        register = getattr(module, "register", None)
        if not callable(register):
            _register_unavailable(subparsers, module_name, AttributeError("no register(subparsers)"))
            continue
        try:
            register(subparsers)
        except Exception as exc:
            _register_unavailable(subparsers, module_name, exc)


def build_parser(command_modules: list[str] | None = None) -> CommandParser:
    """The root parser with every available command registered."""
    from cardiac_nlp import __version__

    parser = CommandParser(prog=PROG, description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND", dest="_command")
    _load_commands(subparsers, COMMAND_MODULES if command_modules is None else command_modules)
    return parser


def subcommand_parser(parser: argparse.ArgumentParser, words: list[str]) -> argparse.ArgumentParser:
    """The parser of the (sub)command named by ``words`` (e.g. ``["shear", "fit"]``); KeyError if none."""
    current = parser
    for word in words:
        actions = [a for a in current._actions if isinstance(a, argparse._SubParsersAction)]
        if not actions or word not in actions[0].choices:
            raise KeyError(word)
        current = actions[0].choices[word]
    return current


def subcommand_names(parser: argparse.ArgumentParser) -> list[str]:
    """Names of the direct subcommands of ``parser`` that are listed in its help."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            listed = {a.dest for a in action._choices_actions}
            return [name for name in action.choices if name in listed]
    return []


# ----------------------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------------------

def to_jsonable(value: Any) -> Any:
    """Plain JSON data from a handler result (numpy -> lists/numbers, paths -> str, NaN/inf -> null)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return to_jsonable(tolist())
    return str(value)


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return str(value)


def _table(rows: list[Mapping], indent: str = "  ") -> list[str]:
    columns: list[str] = []
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    cells = [[_cell(row.get(c)) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    numeric = [all(_is_number(row.get(c)) for row in rows) for c in columns]

    def line(values: list[str]) -> str:
        parts = [v.rjust(w) if num else v.ljust(w) for v, w, num in zip(values, widths, numeric)]
        return (indent + "  ".join(parts)).rstrip()
    return [line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells]


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) or value is None


def format_summary(result: Mapping, prefix: str = "") -> list[str]:
    """Human-readable lines for a handler result: ``key: value``, nested keys dotted, lists as tables."""
    lines: list[str] = []
    for key, value in result.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            lines.extend(format_summary(value, prefix=f"{name}."))
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            lines.append(f"{name}:")
            lines.extend(_table(value))
        elif isinstance(value, list):
            lines.append(f"{name}: " + (", ".join(_cell(v) for v in value) if value else "(none)"))
        else:
            lines.append(f"{name}: {_cell(value)}")
    return lines


def _print_result(result: Mapping, ctx: RunContext) -> None:
    data = to_jsonable(result)
    try:
        if ctx.json:
            sys.stdout.write(json.dumps(data, indent=2) + "\n")
        elif data:
            sys.stdout.write("\n".join(format_summary(data)) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. `cardiac-nlp ... | head -1`: the reader left, which is fine
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


@contextlib.contextmanager
def _stdout_diverted_to_stderr():
    """Send everything written to stdout -- by Python or by C libraries -- to stderr for the duration."""
    sys.stdout.flush()
    try:
        out_fd, err_fd = sys.stdout.fileno(), sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        out_fd = err_fd = None
    saved_fd = None
    if out_fd is not None:
        saved_fd = os.dup(out_fd)
        os.dup2(err_fd, out_fd)
    saved_stdout, sys.stdout = sys.stdout, sys.stderr
    try:
        yield
    finally:
        sys.stdout = saved_stdout
        if saved_fd is not None:
            _flush_c_stdio()
            os.dup2(saved_fd, out_fd)
            os.close(saved_fd)


def _flush_c_stdio() -> None:
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)
    except Exception:  # pragma: no cover - platform without a C runtime handle
        pass


# ----------------------------------------------------------------------------------------------------------
# Error policy
# ----------------------------------------------------------------------------------------------------------

def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _error_line(message: str, label: str = "error") -> None:
    sys.stdout.flush()
    sys.stderr.write(f"{PROG}: {label}: {_one_line(message)}\n")
    sys.stderr.flush()


def as_input_error(exc: BaseException) -> InputError | None:
    """The user-facing :class:`InputError` equivalent of an OS/parse error, or None if it is not one."""
    import tomllib

    if isinstance(exc, InputError):
        return exc
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
                        FileExistsError)):
        what = (exc.strerror or type(exc).__name__).lower()
        return InputError(what, source=exc.filename or None)
    if isinstance(exc, tomllib.TOMLDecodeError):
        return InputError(f"invalid TOML: {exc}")
    if isinstance(exc, json.JSONDecodeError):
        return InputError(f"invalid JSON: {exc}")
    if isinstance(exc, UnicodeDecodeError):
        return InputError(f"not UTF-8 text ({exc.reason} at byte {exc.start})")
    return None


def _resume_hint(ctx: RunContext) -> str:
    kept = ctx.kept_partial_dirs
    return f"; finished units are kept in {kept[-1]} -- rerun with --resume to continue" if kept else ""


def run_handler(handler, args: argparse.Namespace, ctx: RunContext) -> int:
    """Call ``handler(args, ctx)``, print its result and map exceptions to exit codes."""
    try:
        ctx.claim_command_output(args)
        diverted = _stdout_diverted_to_stderr() if ctx.json else contextlib.nullcontext()
        with diverted:
            result = handler(args, ctx)
        if result is None:
            result = {}
        if not isinstance(result, Mapping):
            raise TypeError(f"command handler returned {type(result).__name__}, expected a dict")
        _print_result(result, ctx)
        return EXIT_OK
    except KeyboardInterrupt:
        if ctx.debug:
            traceback.print_exc()
        kept = ctx.kept_partial_dirs
        if kept:
            _error_line(f"finished units are saved in {kept[-1]}; rerun the same command with --resume "
                        "to continue", label="interrupted")
        else:
            _error_line("no unit of work had finished; rerun the command (add --resume to continue a "
                        "checkpointed run)", label="interrupted")
        return EXIT_INTERRUPTED
    except SolverError as exc:
        if ctx.debug:
            traceback.print_exc()
        _error_line(f"solver failed: {exc}{_resume_hint(ctx)}")
        return EXIT_SOLVER
    except Exception as exc:  # noqa: BLE001 - this is the top-level error policy
        if ctx.debug:
            traceback.print_exc()
        user_error = as_input_error(exc)
        if user_error is not None:
            _error_line(str(user_error))
            return EXIT_INPUT
        if isinstance(exc, CardiacNLPError):
            _error_line(f"{exc}{_resume_hint(ctx)}")
            return EXIT_INTERNAL
        hint = "" if ctx.debug else " (rerun with --debug for the traceback)"
        _error_line(f"internal error: {type(exc).__name__}: {exc}{_resume_hint(ctx)}{hint}")
        return EXIT_INTERNAL
    finally:
        ctx.close()


def parse_command_line(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """Parse ``argv`` (raises :class:`UsageError`) and fill in the defaults of the global options."""
    args = parser.parse_args(argv)
    for key, default in GLOBAL_DEFAULTS.items():
        if not hasattr(args, key):
            setattr(args, key, default)
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``cardiac-nlp``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser()
        args = parse_command_line(parser, argv)
    except KeyboardInterrupt:
        _error_line("nothing was started", label="interrupted")
        return EXIT_INTERRUPTED
    except UsageError as exc:
        _error_line(f"{exc.message} -- see '{exc.prog} --help'")
        return EXIT_INPUT
    except SystemExit as exc:  # --help, --version
        return exc.code if isinstance(exc.code, int) else EXIT_OK
    handler = getattr(args, "handler", None)
    if handler is None:
        command_parser = getattr(args, "_cli_parser", parser)
        if command_parser is parser:
            parser.print_help()
            return EXIT_OK
        choices = ", ".join(subcommand_names(command_parser))
        _error_line(f"missing subcommand -- choose one of: {choices} (see '{command_parser.prog} --help')")
        return EXIT_INPUT
    ctx = RunContext.from_args(args, argv)
    return run_handler(handler, args, ctx)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
