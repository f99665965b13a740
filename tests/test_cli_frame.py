"""The CLI frame: plugin loading, exit codes, one-line errors, --json purity, atomic output folders, resume."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from cardiac_nlp.cli import main as cli
from cardiac_nlp.cli.context import add_output_options, run_settings
from cardiac_nlp.errors import InputError, SolverError

# ----------------------------------------------------------------------------------------------------------
# A fake command plugin following the contract, injected as cardiac_nlp.cli.cmd_fake
# ----------------------------------------------------------------------------------------------------------


def _ok(args, ctx):
    return {"answer": np.float64(0.125), "count": np.int64(3), "path": Path("a/b"),
            "rows": [{"mode": "FS", "err": 0.5}, {"mode": "SN", "err": 1e-3}], "tags": ["x", "y"]}


def _raise(exc):
    def handler(args, ctx):
        raise exc
    return handler


def _noisy(args, ctx):
    print("python noise")
    os.write(sys.stdout.fileno(), b"c-level noise\n")
    return {"clean": True}


def _write(args, ctx):
    with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
        (out / "result.txt").write_text(f"level={args.level}\n")
        ctx.logger.info("wrote the result")
        if args.fail:
            raise InputError("bad level", field="level")
    return {"out": args.out, "level": args.level}


def _unit(seed):
    if seed == int(os.environ.get("FAKE_INTERRUPT_AT", "-1")):
        raise KeyboardInterrupt
    return {"seed": seed, "value": np.sqrt(np.arange(seed + 1.0))}


def _units(args, ctx):
    from cardiac_nlp.runtime import Checkpoint, map_units

    with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
        ckpt = Checkpoint(out, run_settings(args))
        results = map_units(_unit, range(args.starts), checkpoint=ckpt, progress=ctx.progress)
        (out / "sums.json").write_text(json.dumps([float(r["value"].sum()) for r in results]))
    return {"starts": args.starts, "sums": [float(r["value"].sum()) for r in results]}


def _register(subparsers):
    parser = subparsers.add_parser("fake", help="test command", description="A fake command.")
    sub = parser.add_subparsers(title="subcommands", metavar="SUBCOMMAND")
    sub.add_parser("ok", help="returns a dict").set_defaults(handler=_ok)
    sub.add_parser("input-error", help="x").set_defaults(handler=_raise(InputError("bad thing",
                                                                                     source="f.csv", fix="do it")))
    sub.add_parser("solver", help="x").set_defaults(handler=_raise(SolverError("Newton diverged\nat step 3")))
    sub.add_parser("crash", help="x").set_defaults(handler=_raise(ZeroDivisionError("oops")))
    sub.add_parser("interrupt", help="x").set_defaults(handler=_raise(KeyboardInterrupt()))
    sub.add_parser("missing-file", help="x").set_defaults(
        handler=_raise(FileNotFoundError(2, "No such file or directory", "mesh.xdmf")))
    sub.add_parser("noisy", help="x").set_defaults(handler=_noisy)
    write = sub.add_parser("write", help="x")
    write.add_argument("--level", type=int, default=1)
    write.add_argument("--fail", action="store_true")
    add_output_options(write)
    write.set_defaults(handler=_write)
    units = sub.add_parser("units", help="x")
    units.add_argument("--starts", type=int, default=5)
    add_output_options(units)
    units.set_defaults(handler=_units)


def _broken_register(subparsers):
    raise RuntimeError("half-written plugin")


@pytest.fixture(autouse=True)
def fake_plugins(monkeypatch, tmp_path):
    fake = types.ModuleType("cardiac_nlp.cli.cmd_fake")
    fake.register = _register
    broken = types.ModuleType("cardiac_nlp.cli.cmd_broken")
    broken.register = _broken_register
    monkeypatch.setitem(sys.modules, "cardiac_nlp.cli.cmd_fake", fake)
    monkeypatch.setitem(sys.modules, "cardiac_nlp.cli.cmd_broken", broken)
    monkeypatch.setattr(cli, "COMMAND_MODULES",
                        [*cli.COMMAND_MODULES, "cmd_fake", "cmd_broken"])
    monkeypatch.chdir(tmp_path)


def run(capfd, *argv):
    code = cli.main(list(argv))
    out, err = capfd.readouterr()
    return code, out, err


def one_line(err):
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


# ----------------------------------------------------------------------------------------------------------


def test_help_documents_commands_and_exit_status(capfd):
    code, out, _ = run(capfd, "--help")
    assert code == 0
    for text in ("commands:", "fake", "run", "exit status:", "--json", "--resume"):
        assert text in out
    assert "check-data" not in out  # hidden internal command
    assert "broken" in out and "unavailable" in out
    code, out, _ = run(capfd, "fake", "write", "--help")
    assert code == 0 and "--out FOLDER" in out and "global options" in out


def test_bare_command_prints_help(capfd):
    code, out, _ = run(capfd)
    assert code == 0 and "usage: cardiac-nlp" in out


def test_usage_errors_are_one_line_exit_2(capfd):
    for argv in (["--bogus"], ["nonexistent"], ["fake", "write"], ["fake", "write", "--out", "x", "--level", "hi"],
                 ["fake"]):
        code, out, err = run(capfd, *argv)
        assert code == 2 and out == ""
        assert one_line(err).startswith("cardiac-nlp: error: ")
    assert not any(Path.cwd().iterdir())


def test_error_policy_exit_codes(capfd):
    code, _, err = run(capfd, "fake", "input-error")
    assert code == 2 and one_line(err) == "cardiac-nlp: error: f.csv: bad thing -- fix: do it"
    code, _, err = run(capfd, "fake", "missing-file")
    assert code == 2 and "mesh.xdmf: no such file or directory" in one_line(err)
    code, _, err = run(capfd, "fake", "solver")
    assert code == 3 and one_line(err) == "cardiac-nlp: error: solver failed: Newton diverged at step 3"
    code, _, err = run(capfd, "fake", "crash")
    assert code == 1 and "ZeroDivisionError: oops" in one_line(err) and "--debug" in err
    code, _, err = run(capfd, "fake", "interrupt")
    assert code == 130 and "--resume" in one_line(err)
    code, _, err = run(capfd, "broken")
    assert code == 1 and "half-written plugin" in one_line(err)


def test_debug_shows_the_traceback(capfd):
    code, _, err = run(capfd, "fake", "input-error", "--debug")
    assert code == 2 and "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1] == "cardiac-nlp: error: f.csv: bad thing -- fix: do it"


def test_global_flags_before_or_after_the_command(capfd):
    for argv in (["--json", "fake", "ok"], ["fake", "--json", "ok"], ["fake", "ok", "--json"]):
        code, out, err = run(capfd, *argv)
        assert code == 0 and err == ""
        assert json.loads(out) == {"answer": 0.125, "count": 3, "path": "a/b", "tags": ["x", "y"],
                                   "rows": [{"mode": "FS", "err": 0.5}, {"mode": "SN", "err": 0.001}]}


def test_human_summary_is_key_value_with_tables(capfd):
    code, out, _ = run(capfd, "fake", "ok")
    assert code == 0
    lines = out.splitlines()
    assert lines[0] == "answer: 0.125" and "count: 3" in lines and "tags: x, y" in lines
    table = lines[lines.index("rows:") + 1:]
    assert table[0].split() == ["mode", "err"] and table[2].split() == ["FS", "0.5"]


def test_json_stdout_is_pure_even_with_noisy_handlers(capfd):
    code, out, err = run(capfd, "--json", "fake", "noisy")
    assert code == 0
    assert json.loads(out) == {"clean": True}
    assert "python noise" in err and "c-level noise" in err


def test_output_folder_is_published_atomically_with_run_log(capfd):
    code, out, err = run(capfd, "fake", "write", "--out", "res/a", "--level", "4", "--log-level", "info")
    assert code == 0
    assert Path("res/a/result.txt").read_text() == "level=4\n"
    log = Path("res/a/run.log").read_text()
    assert "cardiac-nlp fake write --out res/a" in log and "wrote the result" in log
    assert sorted(p.name for p in Path("res").iterdir()) == ["a"]
    code, _, err = run(capfd, "fake", "write", "--out", "res/a")
    assert code == 2 and "already exists" in one_line(err) and "--overwrite" in err
    code, _, _ = run(capfd, "fake", "write", "--out", "res/a", "--level", "7", "--overwrite")
    assert code == 0 and Path("res/a/result.txt").read_text() == "level=7\n"
    assert sorted(p.name for p in Path("res").iterdir()) == ["a"]


def test_failing_handler_leaves_nothing_behind(capfd):
    code, _, err = run(capfd, "fake", "write", "--out", "deep/nested/out", "--fail")
    assert code == 2 and "bad level" in one_line(err)
    assert list(Path.cwd().iterdir()) == []  # neither the folder, nor .out.partial, nor created parents
    run(capfd, "fake", "write", "--out", "keep")
    code, _, _ = run(capfd, "fake", "write", "--out", "keep", "--level", "9", "--overwrite", "--fail")
    assert code == 2 and Path("keep/result.txt").read_text() == "level=1\n"  # old result untouched
    assert sorted(p.name for p in Path.cwd().iterdir()) == ["keep"]


def test_overwrite_refuses_folders_that_are_not_outputs(capfd):
    Path("mine").mkdir()
    Path("mine/thesis.tex").write_text("precious")
    code, _, err = run(capfd, "fake", "write", "--out", "mine", "--overwrite")
    assert code == 2 and "not a cardiac-nlp output" in one_line(err)
    assert Path("mine/thesis.tex").read_text() == "precious"


def test_interrupted_run_resumes_to_identical_results(capfd, monkeypatch):
    code, out, _ = run(capfd, "--json", "fake", "units", "--out", "clean", "--starts", "6")
    assert code == 0
    expected = json.loads(out)
    monkeypatch.setenv("FAKE_INTERRUPT_AT", "3")
    code, _, err = run(capfd, "fake", "units", "--out", "r", "--starts", "6", "--quiet")
    assert code == 130 and "--resume" in one_line(err) and ".r.partial" in err
    assert not Path("r").exists() and Path(".r.partial/checkpoints").is_dir()
    monkeypatch.delenv("FAKE_INTERRUPT_AT")
    code, _, err = run(capfd, "fake", "units", "--out", "r", "--starts", "6")
    assert code == 2 and "--resume" in one_line(err)  # refuses to discard finished units silently
    code, _, err = run(capfd, "fake", "units", "--out", "r", "--starts", "7", "--resume")
    assert code == 2 and "different settings" in one_line(err)  # and refuses to mix settings
    assert Path(".r.partial/checkpoints").is_dir()
    code, out, _ = run(capfd, "--json", "fake", "units", "--out", "r", "--starts", "6", "--resume")
    assert code == 0 and json.loads(out) == expected
    assert not Path(".r.partial").exists()
    assert json.loads(Path("r/sums.json").read_text()) == expected["sums"]
    assert "resuming" in Path("r/run.log").read_text()
    code, out, _ = run(capfd, "--json", "fake", "units", "--out", "r", "--starts", "6", "--resume")
    assert code == 0 and json.loads(out) == expected  # resuming a finished run is a cheap rerun


def test_problem_file_runs_a_command_with_the_same_options(capfd):
    Path("models").mkdir()
    Path("models/job.toml").write_text('command = "fake write"\nlevel = 5\nout = "from-toml"\n')
    code, _, err = run(capfd, "run", "job")
    assert code == 0, err
    assert Path("from-toml/result.txt").read_text() == "level=5\n"
    assert "cardiac-nlp fake write --level 5 --out from-toml" in Path("from-toml/run.log").read_text()
    code, _, _ = run(capfd, "run", "models/job.toml", "--set", "level=6", "--overwrite")
    assert code == 0 and Path("from-toml/result.txt").read_text() == "level=6\n"
    code, _, err = run(capfd, "run", "job", "--set", "level=high")
    assert code == 2 and "field 'level': expected an integer" in one_line(err)


def test_entry_points_run_in_a_real_process(tmp_path):
    """`python -m cardiac_nlp` and the console script give the same one-line errors as main()."""
    commands = [[sys.executable, "-m", "cardiac_nlp"]]
    script = Path(sys.executable).with_name("cardiac-nlp")
    if script.exists():
        commands.append([str(script)])
    for command in commands:
        proc = subprocess.run([*command, "check-data", "--kind", "shear", "missing.csv"], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and proc.stdout == ""
        assert one_line(proc.stderr).startswith("cardiac-nlp: error: missing.csv: file not found")
        proc = subprocess.run([*command, "--json", "check-data", "--kind", "shear", "builtin:dokos2002"],
                              cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0 and json.loads(proc.stdout)["points"] == 90
