"""The ``cardiac-nlp lv`` command: mesh generation output and one-line errors."""
import json

import pytest

from cardiac_nlp.cli.main import main


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_lv_mesh_writes_fields_and_summary(tmp_path, capsys):
    out = tmp_path / "lv"
    code, stdout, _ = run(["lv", "mesh", "--out", str(out), "--json"], capsys)
    assert code == 0
    info = json.loads(stdout)
    assert 600 <= info["n_vertices"] <= 800  # the "small" preset (Paper III size)
    assert 100 <= info["cavity_volume_mL"] <= 150  # human-sized cavity at rest
    assert len(info["segment_volumes_mL"]) == 17 and min(info["segment_volumes_mL"]) > 0
    for name in ("lv.vtu", "lv.xdmf", "summary.json", "run.log"):
        assert (out / name).exists()


@pytest.mark.parametrize("argv, needle", [
    (["lv", "inflate", "--pressure", "-1"], "--pressure"),
    (["lv", "inflate", "--params", "{\"a\": -1}"], "a"),
    (["lv", "inflate", "--params", "nosuchset"], "nosuchset"),
    (["lv", "mesh", "--size", "gigantic"], "gigantic"),
    (["lv", "mesh", "--mesh", "/nonexistent/lv.msh"], "lv.msh"),
    (["lv", "mesh", "--markers", "endo=x"], "endo=x"),
])
def test_lv_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, needle):
    out = tmp_path / "o"
    code, stdout, err = run(argv + ["--out", str(out)], capsys)
    assert code == 2
    assert stdout == ""
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and needle in lines[0]
    assert not out.exists()
