"""Runtime services: atomic writes, the checkpoint store, interrupted + resumed runs, dask vs serial."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cardiac_nlp.errors import InputError
from cardiac_nlp.runtime import Checkpoint, atomic_write_json, atomic_write_text, has_checkpoint, map_units

N_UNITS = 8


def unit_work(seed: int) -> dict:
    """A deterministic unit with arrays, floats, tuples and nesting (module level: picklable for dask)."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((6, 6))
    return {"seed": seed, "eigenvalues": np.linalg.eigvalsh(a @ a.T), "total": float(a.sum()),
            "pair": (seed, np.int64(seed * seed)), "nested": {"ints": np.arange(seed, dtype=np.int32),
                                                              "label": f"u{seed}"}}


def assert_same(results_a, results_b):
    assert len(results_a) == len(results_b)
    for a, b in zip(results_a, results_b):
        assert a.keys() == b.keys()
        assert a["seed"] == b["seed"] and a["total"] == b["total"] and a["pair"] == b["pair"]
        assert isinstance(b["pair"], tuple)
        assert np.array_equal(a["eigenvalues"], b["eigenvalues"])
        assert a["eigenvalues"].dtype == b["eigenvalues"].dtype
        assert np.array_equal(a["nested"]["ints"], b["nested"]["ints"])
        assert b["nested"]["ints"].dtype == np.int32 and b["nested"]["label"] == a["nested"]["label"]


@pytest.fixture(scope="module")
def serial_results():
    return map_units(unit_work, range(N_UNITS))


# -- atomic writes ------------------------------------------------------------------------------------------

def test_atomic_write_keeps_old_content_when_the_rename_fails(tmp_path, monkeypatch):
    target = tmp_path / "result.json"
    atomic_write_json(target, {"v": 1})

    def broken_replace(src, dst):
        raise OSError("disk yanked")
    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk yanked"):
        atomic_write_json(target, {"v": 2})
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]  # no temp file left


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX permissions")
def test_atomic_writes_get_the_permissions_of_a_plain_write(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    atomic_write_json(tmp_path / "result.json", {"a": 1})
    assert (tmp_path / "result.json").stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


def test_atomic_write_text_creates_parents_and_replaces(tmp_path):
    target = tmp_path / "a" / "b.txt"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    assert target.read_text() == "two"


# -- checkpoint store ---------------------------------------------------------------------------------------

def test_checkpoint_round_trips_results_exactly(tmp_path):
    ckpt = Checkpoint(tmp_path, {"gauss_points": 40})
    result = unit_work(3)
    ckpt.save("3", result)
    ckpt.save("meta", {"none": None, "flag": True, "x": 0.1 + 0.2, "list": [1, (2, 3)]})
    assert "3" in ckpt and "4" not in ckpt
    assert sorted(ckpt.completed()) == ["3", "meta"]
    reopened = Checkpoint(tmp_path, {"gauss_points": 40})
    assert_same([result], [reopened.load("3")])
    assert reopened.load("meta") == {"none": None, "flag": True, "x": 0.1 + 0.2, "list": [1, (2, 3)]}
    assert has_checkpoint(tmp_path)
    with pytest.raises(KeyError):
        reopened.load("4")


def test_checkpoint_refuses_other_settings(tmp_path):
    Checkpoint(tmp_path, {"gauss_points": 40, "starts": 8}).save("0", 1.0)
    Checkpoint(tmp_path, {"starts": 8, "gauss_points": 40})  # key order does not matter
    with pytest.raises(InputError, match=r"different settings \(gauss_points: 40 -> 9\)") as info:
        Checkpoint(tmp_path, {"gauss_points": 9, "starts": 8})
    assert "--overwrite" in str(info.value) and "\n" not in str(info.value)


def test_checkpoint_ignores_a_unit_whose_json_was_never_committed(tmp_path):
    ckpt = Checkpoint(tmp_path, {})
    ckpt.save("0", unit_work(0))
    (ckpt.path / "unit-1.npz").write_bytes(b"torn")  # arrays written, process died before the JSON
    assert "1" not in ckpt and ckpt.completed() == ["0"]


def test_unsafe_unit_ids_are_stored_under_safe_names(tmp_path):
    ckpt = Checkpoint(tmp_path, {})
    ckpt.save("start 3/with spaces", [1, 2])
    assert ckpt.load("start 3/with spaces") == [1, 2]
    assert all("/" not in p.name and " " not in p.name for p in ckpt.path.iterdir())


# -- interrupted and resumed runs ---------------------------------------------------------------------------

_calls: list[int] = []


def interrupted_at_5(seed: int) -> dict:
    _calls.append(seed)
    if seed == 5 and os.environ.get("CARDIAC_NLP_TEST_INTERRUPT") == "1":
        raise KeyboardInterrupt
    return unit_work(seed)


def test_keyboard_interrupt_then_resume_gives_identical_results(tmp_path, monkeypatch, serial_results):
    settings = {"units": N_UNITS}
    monkeypatch.setenv("CARDIAC_NLP_TEST_INTERRUPT", "1")
    _calls.clear()
    with pytest.raises(KeyboardInterrupt):
        map_units(interrupted_at_5, range(N_UNITS), checkpoint=Checkpoint(tmp_path, settings))
    assert sorted(Checkpoint(tmp_path, settings).completed()) == ["0", "1", "2", "3", "4"]
    monkeypatch.setenv("CARDIAC_NLP_TEST_INTERRUPT", "0")
    _calls.clear()
    resumed = map_units(interrupted_at_5, range(N_UNITS), checkpoint=Checkpoint(tmp_path, settings))
    assert _calls == [5, 6, 7]  # only the unfinished units ran
    assert_same(serial_results, resumed)


KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, sys.argv[2])
    from test_runtime import unit_work
    from cardiac_nlp.runtime import Checkpoint, map_units

    def killer(seed):
        if seed == 4 and not os.path.exists(sys.argv[3]):
            os.kill(os.getpid(), signal.SIGKILL)   # no cleanup, no finally blocks
        return unit_work(seed)

    map_units(killer, range(int(sys.argv[4])), checkpoint=Checkpoint(sys.argv[1], {"units": 8}))
    print("done")
""")


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_killed_process_then_resume_gives_identical_results(tmp_path, serial_results):
    script = tmp_path / "killed_run.py"
    script.write_text(KILLED_RUN)
    out, marker = tmp_path / "out", tmp_path / "go-on"
    argv = [sys.executable, str(script), str(out), os.path.dirname(__file__), str(marker), str(N_UNITS)]
    first = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert first.returncode == -9, first.stderr
    assert sorted(Checkpoint(out, {"units": 8}).completed()) == ["0", "1", "2", "3"]
    marker.write_text("")
    second = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0 and second.stdout.strip() == "done", second.stderr
    resumed = map_units(unit_work, range(N_UNITS), checkpoint=Checkpoint(out, {"units": 8}))
    assert_same(serial_results, resumed)


# -- backends -----------------------------------------------------------------------------------------------

def test_map_units_validates_arguments():
    with pytest.raises(InputError, match="--workers must be a positive integer"):
        map_units(unit_work, [1], workers=0)
    with pytest.raises(ValueError, match="unique"):
        map_units(unit_work, [1, 2], ids=["a", "a"])
    assert map_units(unit_work, []) == []


def test_progress_counts_every_unit_including_resumed_ones(tmp_path):
    ckpt = Checkpoint(tmp_path, {})
    ckpt.save("0", unit_work(0))
    events = []

    class Bar:
        def __init__(self, total, desc):
            events.append(("total", total, desc))

        def update(self, n=1):
            events.append(("update", n))

        def close(self):
            events.append(("close",))
    map_units(unit_work, range(3), checkpoint=ckpt, progress=Bar, desc="starts")
    assert events[0] == ("total", 3, "starts") and events[-1] == ("close",)
    assert sum(e[1] for e in events if e[0] == "update") == 3


def test_dask_with_two_workers_equals_serial_and_resumes(tmp_path, serial_results):
    pytest.importorskip("distributed")
    ckpt = Checkpoint(tmp_path, {"units": N_UNITS})
    for seed in (0, 3):  # pretend an earlier run finished two units
        ckpt.save(str(seed), serial_results[seed])
    parallel = map_units(unit_work, range(N_UNITS), workers=2, checkpoint=ckpt)
    assert_same(serial_results, parallel)
    assert sorted(ckpt.completed(), key=int) == [str(i) for i in range(N_UNITS)]
    assert_same(serial_results, [ckpt.load(str(i)) for i in range(N_UNITS)])
