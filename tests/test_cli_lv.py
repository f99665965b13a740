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
    assert info["facet_markers"] == {"base": 10, "endo": 30, "epi": 40}
    for name in ("lv.vtu", "lv.xdmf", "lv.h5", "lv.msh", "summary.json", "run.log"):
        assert (out / name).exists()


def test_lv_mesh_repairs_inverted_cells_only_with_fix_orientation(tmp_path, capsys):
    from cardiac_nlp.experiments.lv.model import load_geometry
    from cardiac_nlp.mesh.io import write_mesh

    mesh = load_geometry(resolution=(6, 12, 1)).mesh
    write_mesh(tmp_path / "good.msh", mesh)
    inverted = mesh.copy()
    inverted.cells[:5] = inverted.cells[:5][:, [1, 0, 2, 3]]
    write_mesh(tmp_path / "inverted.msh", inverted)
    code, stdout, err = run(["lv", "mesh", "--mesh", str(tmp_path / "inverted.msh"), "--out", str(tmp_path / "a")],
                            capsys)
    assert code == 2 and stdout == "" and not (tmp_path / "a").exists()
    line = err.strip()
    assert "5 inverted tetrahedra" in line and "pass --fix-orientation" in line and "fix_orientation" not in line
    code, stdout, err = run(["lv", "mesh", "--mesh", str(tmp_path / "inverted.msh"), "--fix-orientation",
                             "--out", str(tmp_path / "a"), "--json"], capsys)
    assert code == 0, err
    repaired = json.loads(stdout)
    code, stdout, _ = run(["lv", "mesh", "--mesh", str(tmp_path / "good.msh"), "--out", str(tmp_path / "b"),
                           "--json"], capsys)
    assert code == 0
    reference = json.loads(stdout)
    assert repaired["cavity_volume_mL"] == pytest.approx(reference["cavity_volume_mL"], rel=1e-12)
    assert repaired["segment_volumes_mL"] == pytest.approx(reference["segment_volumes_mL"], rel=1e-12)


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
