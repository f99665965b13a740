"""``cardiac-nlp run PROBLEM [--set KEY=VALUE ...]``: run a declarative TOML problem file.

A problem file names a command and gives its options; keys are the command's long option names without
the leading dashes (dashes or underscores), positionals by their name::

    description = "Fit the Holzapfel-Ogden law to the Dokos et al. (2002) shear data"
    command = "shear fit"
    data = "builtin:dokos2002"
    gauss-points = 40
    out = "results/shear-dokos"

The file is turned into the equivalent command line (``cardiac-nlp shear fit --data builtin:dokos2002
--gauss-points 40 --out results/shear-dokos``) and parsed by the command's own parser, so the command's
argparse definitions are the single source of truth for names, types, choices and defaults.  Before
that, every key is checked against the command's options (unknown keys, a string where a number is
expected, a list for a single value, ...); every problem is a one-line
:class:`~cardiac_nlp.errors.InputError` naming the TOML file and the key.

``PROBLEM`` is a path to a ``.toml`` file, or a bare name looked up as ``./models/<name>.toml`` and then in
the packaged ``cardiac_nlp/data/models/<name>.toml``.  See ``models/README.md`` for the format.
"""
from __future__ import annotations

import argparse
import difflib
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cardiac_nlp.cli.context import positive_int
from cardiac_nlp.errors import InputError

#: Packaged problem files, used when ``./models/<name>.toml`` does not exist.
PACKAGED_MODELS_DIR = Path(__file__).resolve().parent.parent / "data" / "models"
#: Top-level keys of a problem file that are not command options.
RESERVED_KEYS = ("command", "description")
#: Options that belong on the command line, not in a problem file.
_GLOBAL_DESTS = {"json", "quiet", "debug", "log_level", "help", "version"}
_INT_TYPES = (int, positive_int)
_FLAG_ACTIONS = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction)


# ----------------------------------------------------------------------------------------------------------
# Finding and reading problem files
# ----------------------------------------------------------------------------------------------------------

def model_dirs() -> list[Path]:
    """Folders searched for bare problem names, in order: ``./models`` then the packaged models."""
    return [Path.cwd() / "models", PACKAGED_MODELS_DIR]


def resolve_model(spec: str) -> Path:
    """The problem file named by ``spec``: a path, or a bare name looked up in :func:`model_dirs`."""
    if spec.endswith(".toml") or os.sep in spec or "/" in spec:
        path = Path(spec)
        if not path.is_file():
            what = "is a folder, not a TOML file" if path.is_dir() else "problem file not found"
            raise InputError(what, source=spec, fix="give the path of a .toml problem file, or a bare name "
                                                    "from 'cardiac-nlp run --list'")
        return path
    for folder in model_dirs():
        candidate = folder / f"{spec}.toml"
        if candidate.is_file():
            return candidate
    names = sorted({m["name"] for m in list_models()})
    close = difflib.get_close_matches(spec, names, n=1)
    fix = f"did you mean '{close[0]}'?" if close else (
        f"available: {', '.join(names)}" if names else f"create models/{spec}.toml")
    raise InputError(f"no problem named '{spec}' in ./models or the packaged models", source=spec, fix=fix)


def list_models() -> list[dict[str, str]]:
    """Problem files found in :func:`model_dirs` (a local file hides a packaged one of the same name)."""
    found: dict[str, dict[str, str]] = {}
    for folder in model_dirs():
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.toml")):
            if path.stem in found:
                continue
            try:
                doc = tomllib.loads(path.read_text(encoding="utf-8"))
                command, description = str(doc.get("command", "?")), str(doc.get("description", ""))
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
                command, description = "?", "(unreadable)"
            found[path.stem] = {"name": path.stem, "command": command, "description": description,
                                "path": str(path)}
    return list(found.values())


def read_problem(path: Path) -> tuple[list[str], dict[str, Any]]:
    """``(command words, options)`` of a problem file; option keys as written in the file."""
    source = str(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", source=source, fix="save the problem file as UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"invalid TOML: {exc}", source=source,
                         fix="see models/README.md for the format") from None
    command = doc.get("command")
    if command is None:
        raise InputError("missing the 'command' key", source=source, field="command",
                         fix='add a line such as command = "shear fit"')
    if not isinstance(command, str) or not command.split():
        raise InputError(f"'command' must be a non-empty string, got {command!r}", source=source,
                         field="command", fix='write e.g. command = "shear fit"')
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise InputError("'description' must be a string", source=source, field="description")
    options: dict[str, Any] = {}
    for key, value in doc.items():
        if key in RESERVED_KEYS:
            continue
        _add_option(options, key, value, source)
    return command.split(), options


def _normal(key: str) -> str:
    return key.replace("_", "-")


def _add_option(options: dict[str, Any], key: str, value: Any, source: str) -> None:
    """Add ``key = value`` to ``options`` (keyed as written; dashes and underscores are the same key)."""
    if any(_normal(k) == _normal(key) for k in options):
        raise InputError("the option is given twice (with dashes and with underscores)", source=source,
                         field=key, fix="keep one of them")
    if isinstance(value, Mapping):
        raise InputError("tables are not allowed: option values are numbers, strings, booleans or arrays",
                         source=source, field=key, fix=f"write '{key} = value' at the top level")
    options[key] = value


def _drop_key(options: dict[str, Any], key: str) -> None:
    """Remove ``key`` from ``options`` however its dashes/underscores were written."""
    for existing in [k for k in options if _normal(k) == _normal(key)]:
        del options[existing]


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` from ``--set``: VALUE is read as a TOML value if it is one, else as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError(f"expected KEY=VALUE, got {text!r}", source="--set",
                         fix="write e.g. --set gauss-points=40")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


# ----------------------------------------------------------------------------------------------------------
# Problem file -> command line
# ----------------------------------------------------------------------------------------------------------

def _option_index(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Problem-file key -> action of ``parser`` (long options without dashes, positionals by name)."""
    index: dict[str, argparse.Action] = {}
    for action in parser._actions:
        if action.dest in _GLOBAL_DESTS or action.dest == argparse.SUPPRESS:
            continue
        if isinstance(action, argparse._SubParsersAction):
            continue
        if action.option_strings:
            for option in action.option_strings:
                if option.startswith("--"):
                    index[option[2:]] = action
            index.setdefault(action.dest.replace("_", "-"), action)
        else:
            index[action.dest.replace("_", "-")] = action
    return index


def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array"}.get(type(value), type(value).__name__)


def _scalar_text(value: Any, action: argparse.Action, source: str, key: str) -> str:
    """The command-line text of one value, after checking its TOML type against the option's type."""
    if isinstance(value, (list, dict)):
        raise InputError(f"expected a single value, got {_type_name(value)}", source=source, field=key)
    if isinstance(value, bool):
        raise InputError(f"expected a value, got the boolean {str(value).lower()}", source=source, field=key,
                         fix=f"'{key}' takes a value, not true/false")
    if action.type in _INT_TYPES and not isinstance(value, int):
        raise InputError(f"expected an integer, got {_type_name(value)} {value!r}", source=source, field=key,
                         fix=f"write {key} = 40 (no quotes)")
    if action.type is float and not isinstance(value, (int, float)):
        raise InputError(f"expected a number, got {_type_name(value)} {value!r}", source=source, field=key,
                         fix=f"write {key} = 1.5 (no quotes)")
    if action.type in (None, str, Path) and not isinstance(value, (str, int, float)):
        raise InputError(f"expected a string, got {_type_name(value)}", source=source, field=key)
    if hasattr(value, "isoformat"):  # TOML dates/times
        return value.isoformat()
    return repr(value) if isinstance(value, float) else str(value)


def _option_argv(key: str, value: Any, action: argparse.Action, source: str) -> list[str]:
    flag = next((o for o in action.option_strings if o.startswith("--")), action.option_strings[0])
    if isinstance(action, argparse.BooleanOptionalAction):
        if not isinstance(value, bool):
            raise InputError(f"expected true or false, got {_type_name(value)}", source=source, field=key)
        return [flag if value else "--no-" + flag[2:]]
    if isinstance(action, _FLAG_ACTIONS):
        if not isinstance(value, bool):
            raise InputError(f"expected true or false, got {_type_name(value)} {value!r}", source=source,
                             field=key, fix=f"write {key} = true")
        return [flag] if value else []
    if isinstance(action, argparse._CountAction):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InputError(f"expected a count (integer >= 0), got {value!r}", source=source, field=key)
        return [flag] * value
    multi = action.nargs in ("+", "*") or (isinstance(action.nargs, int) and action.nargs > 1)
    if isinstance(action, argparse._AppendAction):
        values = value if isinstance(value, list) else [value]
        return [part for v in values for part in (flag, _scalar_text(v, action, source, key))]
    if multi:
        values = value if isinstance(value, list) else [value]
        return [flag, *(_scalar_text(v, action, source, key) for v in values)]
    return [flag, _scalar_text(value, action, source, key)]


def problem_argv(parser: argparse.ArgumentParser, words: list[str], options: Mapping[str, Any],
                 source: str) -> list[str]:
    """The command line equivalent to a problem file for the command ``words`` with ``parser``."""
    index = _option_index(parser)
    command = " ".join(words)
    argv = list(words)
    positionals: list[tuple[int, list[str]]] = []
    order = {id(a): i for i, a in enumerate(parser._actions)}
    for key, value in options.items():
        action = index.get(_normal(key))
        if action is None:
            if _normal(key) in {"json", "quiet", "debug", "log-level"}:
                raise InputError("global options belong on the command line, not in a problem file",
                                 source=source, field=key,
                                 fix=f"drop it and pass --{_normal(key)} to 'cardiac-nlp run'")
            close = difflib.get_close_matches(_normal(key), list(index), n=1)
            fix = f"did you mean '{close[0]}'?" if close else \
                f"valid keys for '{command}': {', '.join(sorted(index)) or '(none)'}"
            raise InputError(f"unknown option for command '{command}'", source=source, field=key, fix=fix)
        if action.option_strings:
            argv.extend(_option_argv(key, value, action, source))
        else:
            values = value if isinstance(value, list) else [value]
            if not (action.nargs in ("+", "*") or isinstance(action.nargs, int)) and isinstance(value, list):
                raise InputError(f"expected a single value, got {_type_name(value)}", source=source, field=key)
            positionals.append((order[id(action)],
                                [_scalar_text(v, action, source, key) for v in values]))
    tail = [text for _, texts in sorted(positionals) for text in texts]
    if any(t.startswith("-") for t in tail):
        argv.append("--")
    return argv + tail


def _usage_to_input_error(message: str, parser: argparse.ArgumentParser, source: str, command: str) -> InputError:
    """Turn an argparse message about the generated command line into one naming the problem-file key."""
    index = _option_index(parser)
    by_flag = {o: k for k, a in index.items() for o in a.option_strings}
    by_metavar = {str(a.metavar or a.dest): k for k, a in index.items() if not a.option_strings}
    fix = f"see 'cardiac-nlp {command} --help'"
    if message.startswith("the following arguments are required:"):
        missing = [m.strip() for m in message.split(":", 1)[1].split(",")]
        keys = [by_flag.get(m.split("/")[-1], by_metavar.get(m, m.lstrip("-"))) for m in missing]
        return InputError(f"missing required key(s) {', '.join(keys)} for command '{command}'", source=source,
                          field=keys[0], fix=fix)
    if message.startswith("argument "):
        head, _, problem = message[len("argument "):].partition(": ")
        names = head.split("/")
        key = next((by_flag[n] for n in names if n in by_flag), by_metavar.get(head, head.lstrip("-")))
        return InputError(problem or message, source=source, field=key, fix=fix)
    return InputError(message, source=source, fix=fix)


# ----------------------------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------------------------

def run_problem(args: argparse.Namespace, ctx) -> dict:
    """Handler of ``cardiac-nlp run``."""
    from cardiac_nlp.cli.main import UsageError, build_parser, parse_command_line, subcommand_names, \
        subcommand_parser

    if args.list:
        return {"models": [{k: m[k] for k in ("name", "command", "description")} for m in list_models()]}
    if not args.problem:
        raise InputError("no problem file given", field="PROBLEM",
                         fix="cardiac-nlp run models/NAME.toml, or a name from 'cardiac-nlp run --list'")
    path = resolve_model(args.problem)
    source = str(path)
    words, options = read_problem(path)
    for text in args.overrides:
        key, value = parse_override(text)
        if _normal(key) in RESERVED_KEYS:
            raise InputError(f"'{key}' cannot be overridden", source="--set", field=key,
                             fix="edit the problem file or write another one")
        _drop_key(options, key)
        _add_option(options, key, value, f"{source} (--set)")
    for flag in ("overwrite", "resume"):
        if getattr(args, flag):
            _drop_key(options, flag)
            options[flag] = True

    root = build_parser()
    command = " ".join(words)
    if words[0] == "run":
        raise InputError("a problem file cannot run 'run'", source=source, field="command",
                         fix='name the command to run, e.g. command = "shear fit"')
    try:
        target = subcommand_parser(root, words)
    except KeyError as exc:
        known = subcommand_names(root)
        raise InputError(f"unknown command '{command}' ('{exc.args[0]}' is not a command here)", source=source,
                         field="command", fix=f"use one of: {', '.join(known)}") from None
    if target.get_default("handler") is None:
        raise InputError(f"'{command}' needs a subcommand: {', '.join(subcommand_names(target))}",
                         source=source, field="command", fix=f'write e.g. command = "{command} ..."')
    for flag in ("overwrite", "resume"):
        if getattr(args, flag) and flag not in _option_index(target):
            raise InputError(f"--{flag} does not apply: '{command}' has no --{flag} option", source=source,
                             field="command", fix=f"drop --{flag}")
    argv = problem_argv(target, words, options, source)
    try:
        sub_args = parse_command_line(root, argv)
    except UsageError as exc:
        raise _usage_to_input_error(exc.message, target, source, command) from None
    ctx.logger.info("problem %s -> cardiac-nlp %s", source, " ".join(argv))
    ctx.argv = [*argv]
    ctx.claim_command_output(sub_args)
    return sub_args.handler(sub_args, ctx)


def register(subparsers) -> None:
    """Add ``cardiac-nlp run``."""
    parser = subparsers.add_parser(
        "run", help="run a declarative problem file (models/NAME.toml)",
        description="Run the command described by a TOML problem file.  The file names the command "
                    "(command = \"shear fit\") and sets its options: every command-line option has a "
                    "key of the same name (dashes or underscores, no leading --), positional arguments "
                    "by their name.  Relative paths are relative to the current folder, as on the "
                    "command line.  See models/README.md.",
        epilog="examples:\n"
               "  cardiac-nlp run shear-dokos\n"
               "  cardiac-nlp run models/shear-dokos.toml --set gauss-points=9 --set out=quick\n"
               "  cardiac-nlp run shear-dokos --resume\n"
               "  cardiac-nlp run --list")
    parser.add_argument("problem", nargs="?", metavar="PROBLEM",
                        help="a .toml problem file, or a bare NAME looked up as ./models/NAME.toml and then "
                             "among the packaged problems")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one option of the problem (VALUE read as TOML: 40, 1e-6, true, "
                             "[1, 2], or a bare string); repeatable")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--overwrite", action="store_true", help="same as --set overwrite=true")
    mode.add_argument("--resume", action="store_true", help="same as --set resume=true")
    parser.add_argument("--list", action="store_true", help="list the problems found and exit")
    parser.set_defaults(handler=run_problem)
