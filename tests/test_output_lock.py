"""One run per output folder: the lock of ``--out`` seen by real processes.

Each CLI process below is a real ``python`` process running :func:`cardiac_nlp.cli.main.main` with one extra
command, ``hold``, whose handler writes into its output folder, says it is ready and then waits for a file
(or, with ``--units``, runs checkpointed units and can SIGKILL itself half way).  So the first run is
provably still running while the second one starts, and no test depends on timing.
"""
from __future__ import annotations

import errno
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import cardiac_nlp
from cardiac_nlp.errors import FolderInUseError, InputError
from cardiac_nlp.runtime import folder_lock
from cardiac_nlp.runtime.folder_lock import FolderLock, LockHolder, lock_path

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX processes and signals")

REPO = Path(cardiac_nlp.__file__).resolve().parent.parent

HOLD_CLI = textwrap.dedent("""
    import os, signal, sys, time, types
    from pathlib import Path
    from cardiac_nlp.cli import main as cli
    from cardiac_nlp.cli.context import add_output_options, run_settings

    def unit(k):
        if k == int(os.environ.get("HOLD_KILL_AT", "-1")):
            os.kill(os.getpid(), signal.SIGKILL)   # no cleanup, no finally blocks
        return {"k": k, "square": k * k}

    def hold(args, ctx):
        with ctx.output_dir(args.out, overwrite=args.overwrite, resume=args.resume) as out:
            (out / "result.txt").write_text(args.tag)
            if args.units:
                from cardiac_nlp.runtime import Checkpoint, map_units
                results = map_units(unit, range(args.units), checkpoint=Checkpoint(out, run_settings(args)))
                (out / "squares.txt").write_text(" ".join(str(r["square"]) for r in results))
            if args.ready:
                Path(args.ready).write_text(str(os.getpid()))
            while args.go and not Path(args.go).exists():
                time.sleep(0.02)
        return {"tag": args.tag}

    def register(subparsers):
        p = subparsers.add_parser("hold", help="write into --out and wait")
        p.add_argument("--tag", default="first")
        p.add_argument("--units", type=int, default=0)
        p.add_argument("--ready")
        p.add_argument("--go")
        add_output_options(p)
        p.set_defaults(handler=hold)

    module = types.ModuleType("cardiac_nlp.cli.cmd_hold")
    module.register = register
    sys.modules["cardiac_nlp.cli.cmd_hold"] = module
    cli.COMMAND_MODULES.append("cmd_hold")
    sys.exit(cli.main(sys.argv[1:]))
""")


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.update(extra)
    return env


@pytest.fixture
def cli(tmp_path):
    script = tmp_path / "hold_cli.py"
    script.write_text(HOLD_CLI)

    def command(*argv):
        return [sys.executable, str(script), *argv]
    return command


def _wait_for(path: Path, proc: subprocess.Popen, limit: float = 120.0) -> None:
    """Wait until ``proc`` created ``path`` (fails if the process ended first)."""
    deadline = time.monotonic() + limit
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the first run ended early ({proc.returncode}): {proc.stderr.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("the first run never became ready")
        time.sleep(0.02)


def _one_line(text: str) -> str:
    lines = text.splitlines()
    assert len(lines) == 1, text
    return lines[0]


def test_a_second_run_on_the_same_out_exits_2_at_once_naming_the_first(tmp_path, cli):
    ready, go = tmp_path / "ready", tmp_path / "go"
    first = subprocess.Popen(cli("hold", "--out", "cc", "--ready", str(ready), "--go", str(go)), cwd=tmp_path,
                             env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(ready, first)
        host = socket.gethostname()
        for extra in ([], ["--overwrite"], ["--resume"]):
            # `go` does not exist: a second run that waited for the first would hang until the timeout
            second = subprocess.run(cli("hold", "--out", "cc", "--tag", "second", *extra), cwd=tmp_path,
                                    env=_env(), capture_output=True, text=True, timeout=120)
            assert second.returncode == 2 and second.stdout == ""
            line = _one_line(second.stderr)
            assert line.startswith(f"cardiac-nlp: error: {tmp_path / 'cc'}: field 'out': another run is using "
                                   "this output folder")
            assert f"pid {first.pid} on host {host}, started " in line
            assert "hold --out cc --ready" in line and "fix: wait for it to finish, or choose another --out" in line
        # the same folder spelled differently is the same folder
        second = subprocess.run(cli("hold", "--out", str(tmp_path / "sub" / ".." / "cc")), cwd=tmp_path,
                                env=_env(), capture_output=True, text=True, timeout=120)
        assert second.returncode == 2 and f"pid {first.pid}" in second.stderr
        assert not (tmp_path / "sub").exists()
    finally:
        go.write_text("")
        out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert (tmp_path / "cc" / "result.txt").read_text() == "first"
    assert "finished" in (tmp_path / "cc" / "run.log").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cc", "go", "hold_cli.py", "ready"]  # no lock left
    again = subprocess.run(cli("hold", "--out", "cc"), cwd=tmp_path, env=_env(), capture_output=True,
                           text=True, timeout=120)
    assert again.returncode == 2 and "output folder already exists" in _one_line(again.stderr)


def test_a_killed_run_leaves_a_stale_lock_that_resume_takes_over(tmp_path, cli):
    killed = subprocess.run(cli("hold", "--out", "cc", "--units", "6"), cwd=tmp_path, env=_env(HOLD_KILL_AT="3"),
                            capture_output=True, text=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL
    lock = lock_path(tmp_path / "cc")
    stale = LockHolder.parse(lock.read_text())
    assert stale.host == socket.gethostname() and stale.pid != os.getpid()
    assert (tmp_path / ".cc.partial" / "checkpoints").is_dir() and not (tmp_path / "cc").exists()

    resumed = subprocess.run(cli("hold", "--out", "cc", "--units", "6", "--resume"),
                             cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    line = _one_line(resumed.stderr)
    assert "cardiac-nlp: warning: took over the output folder" in line and f"(pid {stale.pid} on host" in line
    assert (tmp_path / "cc" / "squares.txt").read_text() == "0 1 4 9 16 25"
    log = (tmp_path / "cc" / "run.log").read_text()
    assert "took over the output folder" in log and "resuming from the partial results" in log
    assert not lock.exists() and not (tmp_path / ".cc.partial").exists()


def test_a_killed_run_without_finished_units_is_taken_over_with_a_warning(tmp_path, cli):
    ready = tmp_path / "ready"
    first = subprocess.Popen(cli("hold", "--out", "cc", "--ready", str(ready), "--go", str(tmp_path / "never")),
                             cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(ready, first)
    first.send_signal(signal.SIGKILL)
    first.communicate(timeout=60)
    assert lock_path(tmp_path / "cc").exists() and (tmp_path / ".cc.partial").is_dir()
    second = subprocess.run(cli("hold", "--out", "cc", "--tag", "second"), cwd=tmp_path, env=_env(),
                            capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stderr
    line = _one_line(second.stderr)
    assert "warning: took over the output folder" in line and f"pid {first.pid} on host" in line
    assert (tmp_path / "cc" / "result.txt").read_text() == "second"
    assert f"from a run that is no longer running (pid {first.pid}" in (tmp_path / "cc" / "run.log").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cc", "hold_cli.py", "ready"]


def test_a_real_command_is_refused_while_another_process_holds_its_folder(tmp_path):
    """`cardiac-nlp shear fit` in a real process, against a lock this test process holds."""
    with FolderLock(tmp_path / "fit", command="cardiac-nlp shear fit --out fit"):
        proc = subprocess.run([sys.executable, "-m", "cardiac_nlp", "shear", "fit", "--model", "homogeneous",
                               "--out", "fit"], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 2 and proc.stdout == ""
        line = _one_line(proc.stderr)
        assert f"{tmp_path / 'fit'}: field 'out': another run is using this output folder (pid {os.getpid()}" \
               in line and ": cardiac-nlp shear fit --out fit)" in line
        assert sorted(p.name for p in tmp_path.iterdir()) == [".fit.lock"]
    assert list(tmp_path.iterdir()) == []


def test_a_problem_file_run_takes_the_lock_of_its_out_before_the_command_starts(tmp_path, monkeypatch, capfd):
    from cardiac_nlp.cli.main import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "job.toml").write_text('command = "lv mesh"\nout = "lv"\n')
    with FolderLock(tmp_path / "lv", command="cardiac-nlp lv mesh --out lv"):
        code = main(["run", "job.toml"])
        out, err = capfd.readouterr()
        assert code == 2 and out == ""
        assert _one_line(err).startswith(f"cardiac-nlp: error: {tmp_path / 'lv'}: field 'out': another run is "
                                         f"using this output folder (pid {os.getpid()} on host ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.toml"]


# -- the lock itself --------------------------------------------------------------------------------------

def test_lock_file_records_the_holder_and_is_removed_on_release(tmp_path):
    lock = FolderLock(tmp_path / "out", command="cardiac-nlp demo --out out")
    with lock:
        holder = LockHolder.parse(lock.path.read_text())
        assert (holder.pid, holder.host, holder.command) == (os.getpid(), socket.gethostname(),
                                                             "cardiac-nlp demo --out out")
        text = holder.describe()
        assert text.startswith(f"pid {os.getpid()} on host ") and " ago: cardiac-nlp demo --out out" in text
        with pytest.raises(FolderInUseError) as err:
            FolderLock(tmp_path / "out").acquire()  # a second lock, even in the same process
        assert err.value.holder == holder
    assert not lock.path.exists()
    with FolderLock(tmp_path / "out"):
        pass


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, timeout=60)
    return int(proc.stdout)


def test_without_flock_a_dead_holder_on_this_host_is_stale_and_another_host_is_not(tmp_path, monkeypatch):
    def no_flock(fd, operation):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(folder_lock.fcntl, "flock", no_flock)
    target = tmp_path / "out"
    with FolderLock(target) as lock:
        with pytest.raises(FolderInUseError, match=f"pid {os.getpid()}"):
            FolderLock(target).acquire()
        assert lock.taken_over is None
    assert not lock_path(target).exists()

    dead = LockHolder(pid=_dead_pid(), host=socket.gethostname(), started="2020-01-02T03:04:05+00:00")
    lock_path(target).write_text(dead.dumps())
    with FolderLock(target) as lock:
        assert lock.taken_over == dead
    far = LockHolder(pid=_dead_pid(), host=socket.gethostname() + "-elsewhere", started="2020-01-02T03:04:05+00:00")
    lock_path(target).write_text(far.dumps())
    with pytest.raises(FolderInUseError) as err:
        FolderLock(target).acquire()
    assert "-elsewhere" in str(err.value) and f"delete {lock_path(target)}" in str(err.value)


def test_a_recycled_pid_does_not_keep_a_stale_lock_alive(tmp_path):
    me = LockHolder.this_process()
    assert not me.is_gone()
    if me.process_start is None:
        pytest.skip("no /proc: process start times unknown")
    recycled = LockHolder(pid=me.pid, host=me.host, started=me.started, process_start=str(int(me.process_start) - 1))
    assert recycled.is_gone()


def test_a_lock_beside_a_file_is_a_clean_input_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(InputError) as err:
        FolderLock(blocker / "out").acquire()
    message = str(err.value)
    assert message.startswith(f"{blocker / 'out'}: field 'out': cannot create the lock file .out.lock (")
    assert message.endswith("-- fix: choose a writable --out") and "\n" not in message
