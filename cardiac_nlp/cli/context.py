"""What a command handler receives: the :class:`RunContext` and the option groups that configure it.

A handler is ``handler(args, ctx) -> dict`` (see :mod:`cardiac_nlp.cli.main`).  ``ctx`` gives it

* ``ctx.json``, ``ctx.quiet``, ``ctx.debug`` -- the global flags;
* ``ctx.logger`` -- the ``cardiac_nlp`` logger (stderr at ``--log-level``; also ``run.log`` in the output
  folder while one is open).  Modules should log through ``logging.getLogger(__name__)``;
* ``ctx.progress(iterable_or_total, desc)`` -- a tqdm bar on stderr, silent under ``--quiet`` and under
  ``--json`` when stderr is not a terminal;
* ``ctx.output_dir(path, overwrite=False, resume=False)`` -- an :class:`OutputStaging` context manager::

      with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
          ckpt = Checkpoint(out, run_settings(args))      # resumable units of work
          ...write files into `out`...
      return {"out": str(args.out), ...}

  Results are written into a hidden sibling folder ``.<name>.partial`` and renamed to ``<name>`` only when
  the block succeeds, so ``<name>`` is always a complete result and a failed run leaves no output folder.
  If the block fails after units of work were checkpointed, the hidden folder is kept and ``--resume``
  continues from it; otherwise it is deleted.  ``--resume`` on a finished folder re-opens a copy of it
  (its checkpoints make the rerun cheap) and swaps it in on success.

  One run at a time: the folder and its hidden folder are guarded by an exclusive lock,
  ``<parent>/.<name>.lock`` (:mod:`cardiac_nlp.runtime.folder_lock`; it records pid, host, start time and
  command line).  A second run on the same folder -- with ``--overwrite`` or ``--resume`` too -- fails with
  :class:`~cardiac_nlp.errors.FolderInUseError` (exit 2, one line naming the other run); the lock of a
  killed run is stale and the next run takes it over with a warning.  For a command declared with
  :func:`add_output_options` the CLI takes the lock of ``--out`` and checks the folder before the handler
  starts (:meth:`RunContext.claim_output`), so a clash is reported at once, before any work; ``output_dir``
  then holds that lock, and otherwise takes its own for the block.

Shared option groups keep the commands consistent: :func:`add_output_options` (``--out``, ``--overwrite``,
``--resume``) and :func:`add_parallel_options` (``--workers``, ``--scheduler``); :func:`run_settings` gives
the settings that determine a run's results (for the checkpoint fingerprint).
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from cardiac_nlp.errors import InputError, MeshError
from cardiac_nlp.runtime.folder_lock import FolderLock

LOGGER_NAME = "cardiac_nlp"
LOG_FILENAME = "run.log"
LOG_LEVELS = ("debug", "info", "warning", "error")

#: Argument names that never change a run's results (excluded by :func:`run_settings`).
NON_RESULT_OPTIONS = frozenset({"handler", "json", "quiet", "debug", "log_level", "out", "overwrite", "resume",
                                "workers", "scheduler"})


# ----------------------------------------------------------------------------------------------------------
# Logging
# ----------------------------------------------------------------------------------------------------------

class _StderrHandler(logging.Handler):
    """Writes ``cardiac-nlp: <level>: <message>`` to the *current* ``sys.stderr``, around tqdm bars."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = f"cardiac-nlp: {record.levelname.lower()}: {self.format(record)}"
            from tqdm import tqdm
            tqdm.write(message, file=sys.stderr)
        except Exception:  # pragma: no cover - logging must never raise
            self.handleError(record)


def _level_number(name: str) -> int:
    return logging.getLevelName(name.upper())


def configure_logging(level: str) -> logging.Logger:
    """(Re)configure the ``cardiac_nlp`` logger to print records of ``level`` and above on stderr."""
    logger = logging.getLogger(LOGGER_NAME)
    for handler in list(logger.handlers):
        if getattr(handler, "_cardiac_nlp_cli", None) == "stderr":
            logger.removeHandler(handler)
            handler.close()
    handler = _StderrHandler(level=_level_number(level))
    handler.setFormatter(logging.Formatter("%(message)s"))
    handler._cardiac_nlp_cli = "stderr"  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.propagate = False
    _update_logger_level(logger)
    logging.captureWarnings(True)
    warnings_logger = logging.getLogger("py.warnings")
    for old in list(warnings_logger.handlers):
        if getattr(old, "_cardiac_nlp_cli", None) == "stderr":
            warnings_logger.removeHandler(old)
    warnings_logger.addHandler(handler)
    warnings_logger.propagate = False
    return logger


def _update_logger_level(logger: logging.Logger) -> None:
    """Logger level = the lowest level of the CLI's own handlers (foreign handlers, e.g. pytest's, ignored)."""
    levels = [h.level or logging.DEBUG for h in logger.handlers if getattr(h, "_cardiac_nlp_cli", False)]
    logger.setLevel(min(levels) if levels else logging.WARNING)


# ----------------------------------------------------------------------------------------------------------
# Atomic output folder
# ----------------------------------------------------------------------------------------------------------

class OutputStaging:
    """Context manager that stages an output folder and publishes it atomically on success.

    ``with OutputStaging(target) as work:`` yields the hidden work folder ``<parent>/.<name>.partial``;
    on success it is renamed to ``target`` (replacing a previous result when ``overwrite``).  See the
    module docstring for the failure and ``resume`` rules.  ``kept`` tells, after a failure, whether the
    work folder was kept for ``--resume``.
    """

    def __init__(self, target: str | os.PathLike, *, overwrite: bool = False, resume: bool = False,
                 logger: logging.Logger | None = None, file_log_level: int = logging.INFO,
                 header: str | None = None, lock: FolderLock | None = None):
        self.target = output_target(target)
        self.staging = self.target.parent / f".{self.target.name}.partial"
        self.overwrite = overwrite
        self.resume = resume
        self.kept = False
        self._logger = logger or logging.getLogger(LOGGER_NAME)
        self._file_log_level = file_log_level
        self._header = header
        self._file_handler: logging.FileHandler | None = None
        self._created_parents: list[Path] = []
        #: the folder's lock: held by the caller when given (it releases it), else taken here for the block
        self._lock = lock
        self._own_lock = lock is None

    # -- entering -------------------------------------------------------------------------------------------

    def _check_target(self) -> None:
        from cardiac_nlp.runtime.checkpoint import has_checkpoint

        where = str(self.target)
        if self.target.exists() and not self.target.is_dir():
            raise InputError("exists and is not a folder", source=where, field="out",
                             fix="choose another --out")
        if self.staging.exists() and not self.resume:
            if has_checkpoint(self.staging) and not self.overwrite:
                raise InputError(f"an interrupted run left partial results in {self.staging}", source=where,
                                 field="out", fix="pass --resume to continue it, or --overwrite to discard it")
        if self.target.exists() and not (self.resume or self.overwrite):
            raise InputError("output folder already exists", source=where, field="out",
                             fix="pass --overwrite to replace it, --resume to continue it, or choose another "
                                 "--out")
        if self.target.exists() and self.overwrite and not self.resume and any(self.target.iterdir()) \
                and not (self.target / LOG_FILENAME).is_file():
            raise InputError(f"refusing to overwrite a folder that is not a cardiac-nlp output (no "
                             f"{LOG_FILENAME})", source=where, field="out", fix="choose another --out")

    def __enter__(self) -> Path:
        from cardiac_nlp.runtime.checkpoint import has_checkpoint

        self._created_parents = make_parents(self.target)
        try:
            if self._own_lock:
                self._lock = FolderLock(self.target, command=self._header)
            self._lock.acquire()
            self._check_target()
            note = None
            if self.resume and self.staging.is_dir() and has_checkpoint(self.staging):
                note = f"resuming from the partial results in {self.staging}"
            else:
                if self.staging.exists():
                    shutil.rmtree(self.staging)
                if self.resume and self.target.is_dir():
                    note = f"resuming from the finished results in {self.target}"
                    shutil.copytree(self.target, self.staging, symlinks=True)
                else:
                    if self.resume:
                        note = f"nothing to resume in {self.target}; starting afresh"
                    self.staging.mkdir()
            self._attach_log()
            if note:
                self._logger.info(note)
        except PermissionError as exc:
            self._leave_unpublished()
            raise InputError(f"permission denied ({exc.filename})", source=str(self.target), field="out",
                             fix="choose a writable --out") from None
        except BaseException:
            self._leave_unpublished()
            raise
        stale, self._lock.taken_over = self._lock.taken_over, None  # reported once, here
        if stale is not None:
            self._logger.warning("took over the output folder %s from a run that is no longer running (%s)",
                                 self.target, stale.describe())
        return self.staging

    def _leave_unpublished(self) -> None:
        """Undo a failed entry: detach run.log, drop an own lock and the parent folders created for the output."""
        self._detach_log()
        self._release_own_lock()
        remove_parents(self._created_parents)

    def _release_own_lock(self) -> None:
        if self._own_lock and self._lock is not None:
            self._lock.release()
            self._lock = None

    def _attach_log(self) -> None:
        handler = logging.FileHandler(self.staging / LOG_FILENAME, mode="a", encoding="utf-8")
        handler.setLevel(self._file_log_level)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        handler._cardiac_nlp_cli = "file"  # type: ignore[attr-defined]
        self._logger.addHandler(handler)
        _update_logger_level(self._logger)
        self._file_handler = handler
        if self._header:
            self._log_to_file(logging.INFO, self._header)

    def _log_to_file(self, level: int, message: str) -> None:
        if self._file_handler is not None:
            self._file_handler.handle(logging.makeLogRecord(
                {"name": LOGGER_NAME, "levelno": level, "levelname": logging.getLevelName(level),
                 "msg": message}))

    def _detach_log(self) -> None:
        if self._file_handler is not None:
            self._logger.removeHandler(self._file_handler)
            self._file_handler.close()
            self._file_handler = None
            _update_logger_level(self._logger)

    # -- leaving --------------------------------------------------------------------------------------------

    def __exit__(self, exc_type, exc, tb) -> bool:
        from cardiac_nlp.runtime.checkpoint import fsync_dir, has_checkpoint

        try:
            if exc_type is None:
                self._log_to_file(logging.INFO, "finished")
                self._detach_log()
                self._publish()
                fsync_dir(self.target.parent)
                return False
            self._log_to_file(logging.ERROR, f"failed: {exc_type.__name__}: {exc}")
            self._detach_log()
            if has_checkpoint(self.staging):
                self.kept = True
            else:
                shutil.rmtree(self.staging, ignore_errors=True)
                self._release_own_lock()  # the lock file sits in the parent folder
                remove_parents(self._created_parents)
            return False
        finally:
            self._release_own_lock()

    def _publish(self) -> None:
        if self.target.exists():
            trash = self.target.parent / f".{self.target.name}.old-{os.getpid()}"
            os.replace(self.target, trash)
            try:
                os.replace(self.staging, self.target)
            except BaseException:
                os.replace(trash, self.target)  # put the previous result back
                raise
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(self.staging, self.target)


def output_target(path: str | os.PathLike | None) -> Path:
    """The absolute path of an output folder (InputError when none is given)."""
    if path is None or str(path).strip() == "":
        raise InputError("no output folder given", field="out", fix="pass --out FOLDER")
    return Path(os.path.abspath(os.fspath(path)))


def make_parents(target: Path) -> list[Path]:
    """Create the missing parent folders of ``target``; returns them, outermost first."""
    missing = []
    parent = target.parent
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    created: list[Path] = []
    for folder in reversed(missing):
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            remove_parents(created)
            raise InputError(f"cannot create the folder ({exc.strerror})", source=str(folder), field="out",
                             fix="choose a writable --out") from None
        created.append(folder)
    return created


def remove_parents(created: list[Path]) -> None:
    """Remove the folders :func:`make_parents` created, innermost first, as long as they are empty."""
    for folder in reversed(created):
        try:
            folder.rmdir()
        except OSError:
            break
    created.clear()


# ----------------------------------------------------------------------------------------------------------
# The context
# ----------------------------------------------------------------------------------------------------------

class RunContext:
    """Services and global flags handed to every command handler (see the module docstring)."""

    def __init__(self, *, json: bool = False, quiet: bool = False, debug: bool = False,
                 log_level: str | None = None, argv: list[str] | None = None,
                 logger: logging.Logger | None = None):
        self.json = json
        self.quiet = quiet
        self.debug = debug
        self.log_level = log_level or ("debug" if debug else "error" if quiet else "warning")
        self.argv = list(argv or [])
        self.logger = logger or logging.getLogger(LOGGER_NAME)
        #: Output stagings opened by the handler, in order (the CLI reads ``kept`` to print resume hints).
        self.stagings: list[OutputStaging] = []
        #: Output folders locked for the whole run: target -> (lock, parent folders created for it)
        self._claims: dict[Path, tuple[FolderLock, list[Path]]] = {}

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: list[str] | None = None) -> "RunContext":
        """Build the context from parsed global flags and configure logging accordingly."""
        ctx = cls(json=bool(getattr(args, "json", False)), quiet=bool(getattr(args, "quiet", False)),
                  debug=bool(getattr(args, "debug", False)), log_level=getattr(args, "log_level", None),
                  argv=argv)
        ctx.logger = configure_logging(ctx.log_level)
        return ctx

    @property
    def progress_enabled(self) -> bool:
        """Progress bars are shown unless ``--quiet``, or ``--json`` with stderr not a terminal."""
        if self.quiet:
            return False
        if self.json:
            try:
                return sys.stderr.isatty()
            except (AttributeError, ValueError):
                return False
        return True

    def progress(self, iterable_or_total: Iterable | int | None = None, desc: str | None = None,
                 **tqdm_kwargs: Any):
        """A tqdm progress bar on stderr over an iterable, or with ``total`` steps when given an int."""
        from tqdm import tqdm

        if isinstance(iterable_or_total, int) and not isinstance(iterable_or_total, bool):
            tqdm_kwargs.setdefault("total", iterable_or_total)
            iterable = None
        else:
            iterable = iterable_or_total
        tqdm_kwargs.setdefault("file", sys.stderr)
        tqdm_kwargs.setdefault("leave", False)
        tqdm_kwargs.setdefault("dynamic_ncols", True)
        return tqdm(iterable, desc=desc, disable=not self.progress_enabled, **tqdm_kwargs)

    @property
    def command_line(self) -> str | None:
        """``cardiac-nlp <argv>`` of this run (recorded in ``run.log`` and in the folder lock)."""
        return "cardiac-nlp " + " ".join(self.argv) if self.argv else None

    def output_dir(self, path: str | os.PathLike, overwrite: bool = False,
                   resume: bool = False) -> OutputStaging:
        """A staging context manager for the output folder ``path`` (writes ``run.log`` inside it).

        It holds the folder's lock while it is open -- the lock :meth:`claim_output` took when the command
        started, or else its own."""
        file_level = logging.DEBUG if self.log_level == "debug" else logging.INFO
        claim = self._claims.get(output_target(path))
        staging = OutputStaging(path, overwrite=overwrite, resume=resume, logger=self.logger,
                                file_log_level=file_level, header=self.command_line,
                                lock=claim[0] if claim else None)
        self.stagings.append(staging)
        return staging

    def claim_output(self, path: str | os.PathLike, *, overwrite: bool = False, resume: bool = False) -> None:
        """Lock the output folder ``path`` for this run now and check that it can be written (exists, partial
        results), so that a clash with another run or an existing folder is reported before any work.
        :meth:`output_dir` on the same path uses this lock; :meth:`close` releases it."""
        target = output_target(path)
        if target in self._claims:
            return
        created = make_parents(target)
        lock = FolderLock(target, command=self.command_line)
        try:
            lock.acquire()
            OutputStaging(target, overwrite=overwrite, resume=resume)._check_target()
        except BaseException:
            lock.release()
            remove_parents(created)
            raise
        self._claims[target] = (lock, created)

    def claim_command_output(self, args: argparse.Namespace) -> None:
        """:meth:`claim_output` of the ``--out`` folder of a command declared with :func:`add_output_options`
        (``cardiac_nlp.cli.main`` calls it before the handler)."""
        if not getattr(args, "_output_folder", False):
            return
        out = getattr(args, "out", None)
        if out is None or str(out).strip() == "":
            return  # the handler reports the missing folder
        self.claim_output(out, overwrite=bool(getattr(args, "overwrite", False)),
                          resume=bool(getattr(args, "resume", False)))

    def close(self) -> None:
        """Release the claimed output folders (and remove the parent folders created for an output that was
        never written)."""
        while self._claims:
            target, (lock, created) = self._claims.popitem()
            lock.release()
            if not target.exists():
                remove_parents(created)

    @property
    def kept_partial_dirs(self) -> list[Path]:
        """Work folders kept after a failure (resumable with ``--resume``)."""
        return [s.staging for s in self.stagings if s.kept]


# ----------------------------------------------------------------------------------------------------------
# Shared option groups
# ----------------------------------------------------------------------------------------------------------

def positive_int(text: str) -> int:
    """argparse ``type`` for integers >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse ``type`` for finite numbers > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def facet_markers(text: str | None) -> dict | None:
    """``--markers endo=30,epi=40,base=10`` -> {"endo": 30, ...}; a malformed item is an InputError whose fix
    is stated as the option."""
    from cardiac_nlp.experiments.lv.model import parse_markers

    try:
        return parse_markers(text)
    except InputError as exc:
        raise InputError(exc.problem, field="markers", fix="write e.g. --markers endo=30,epi=40,base=10") from None


def add_geometry_options(parser: argparse.ArgumentParser, *, mesh_help: str, mesh_required: bool = False,
                         generated: bool = True, geometry: str | None = "human", size: str | None = "small",
                         resolution: bool = False, alpha_endo: float | None = 60.0, alpha_epi: float | None = -60.0,
                         alpha_note: tuple[str, str] = ("", "")) -> None:
    """The LV geometry group of a command: ``--mesh``, ``--markers``, ``--fix-orientation``, the generated
    ellipsoid (``--geometry``, ``--size``, optionally ``--resolution``; unless ``generated`` is False) and the
    rule-based fibre angles (``alpha_note``: text after each angle's default).  A default of None means "the
    experiment's own" (said in the help)."""
    g = parser.add_argument_group("geometry")
    g.add_argument("--mesh", metavar="FILE", required=mesh_required, help=mesh_help)
    g.add_argument("--markers", metavar="endo=T,epi=T,base=T",
                   help="facet tags of an imported mesh when the file has no marker names")
    g.add_argument("--fix-orientation", action="store_true",
                   help="repair inverted tetrahedra of an imported mesh (swap two vertices of each)")
    if generated:
        g.add_argument("--geometry", default=geometry,
                       help=f"generated geometry: human or land2015 (default {geometry or 'human'})")
        size_default = f"default {size}" if size else "default: the case's"
        g.add_argument("--size", default=size, help="generated mesh size: small (~700 vertices), medium (~2,700), "
                                                    f"large (~10,000) ({size_default})")
        if resolution:
            g.add_argument("--resolution", metavar="NL,NC,NT", default=None,
                           help="generated mesh rings apex-base, vertices per ring, wall layers (overrides --size)")
    for name, value, wall, note in (("--alpha-endo", alpha_endo, "endocardium", alpha_note[0]),
                                    ("--alpha-epi", alpha_epi, "epicardium", alpha_note[1])):
        default = f"default {value:g}" if value is not None else "default: the case's"
        g.add_argument(name, type=float, default=value,
                       help=f"rule-based fibre helix angle at the {wall} (deg, {default}{note})")


#: the command line's wording of the mesh repairs that :func:`cardiac_nlp.mesh.io.read_mesh` takes as keywords
CLI_REMEDIES = {
    "marker_names": "name the facet groups in the file (gmsh physical names), or pass "
                    "--markers endo=T,epi=T,base=T with the file's facet tags",
    "fix_orientation": "re-mesh, or pass --fix-orientation to swap two vertices of each inverted cell",
}


def cli_mesh_error(exc: MeshError) -> MeshError:
    """``exc`` with its fix in command-line terms (``--markers``, ``--fix-orientation``)."""
    fix = CLI_REMEDIES.get(exc.remedy)
    if fix is None:
        return exc
    return MeshError(exc.problem, source=exc.source, field=exc.field, fix=fix, remedy=exc.remedy)


def add_output_options(parser: argparse.ArgumentParser, *, default: str | None = None) -> None:
    """Add ``--out`` (required unless ``default``), ``--overwrite`` and ``--resume`` to ``parser``."""
    group = parser.add_argument_group("output")
    group.add_argument("--out", metavar="FOLDER", default=default, required=default is None,
                       help="folder for the results (created atomically: it appears only when the run "
                            "succeeds)" + (f"; default: {default}" if default else ""))
    mode = group.add_mutually_exclusive_group()
    mode.add_argument("--overwrite", action="store_true",
                      help="replace an existing output folder (only after the new run succeeds)")
    mode.add_argument("--resume", action="store_true",
                      help="continue an interrupted run from its checkpoints (same settings required)")
    parser.set_defaults(_output_folder=True)  # the CLI locks --out before the handler runs


def add_parallel_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--workers`` and ``--scheduler`` (see :func:`cardiac_nlp.runtime.parallel.map_units`)."""
    group = parser.add_argument_group("parallel execution")
    group.add_argument("--workers", type=positive_int, default=None, metavar="N",
                       help="run independent units on a local dask cluster of N processes "
                            "(default: serial); results are identical to a serial run")
    group.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="use a running dask scheduler instead, e.g. tcp://10.0.0.5:8786")


def run_settings(args: argparse.Namespace, exclude: Iterable[str] = ()) -> dict[str, Any]:
    """The options that determine a run's results: ``vars(args)`` minus output/runtime/global options.

    Pass it as the ``config`` of a :class:`~cardiac_nlp.runtime.checkpoint.Checkpoint`, so that ``--resume``
    refuses to continue a run made with other settings; ``exclude`` drops further non-result options.
    """
    skip = NON_RESULT_OPTIONS | set(exclude)
    return {k: v for k, v in vars(args).items()
            if k not in skip and not k.startswith("_") and not callable(v)}
