"""``cardiac-nlp lv synthetic --case stiffness`` and ``lv fit-stiffness``: files, JSON keys, one-line errors."""
import json

import pytest

from cardiac_nlp.cli.main import main


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A coarse-mesh homogeneous synthetic case written by the command itself."""
    from cardiac_nlp.geometry.ventricle import prolate_ellipsoid
    from cardiac_nlp.mesh.io import write_mesh

    root = tmp_path_factory.mktemp("stiffness")
    mesh = root / "coarse.vtu"
    write_mesh(mesh, prolate_ellipsoid("human", None, n_long=4, n_circ=12, n_trans=1).mesh)
    out = root / "syn"
    code = main(["lv", "synthetic", "--case", "stiffness", "--mesh", str(mesh), "--out", str(out), "--json",
                 "--quiet"])
    assert code == 0
    return root, out


def test_synthetic_writes_mesh_strains_volumes_truth(synthetic, capsys):
    root, out = synthetic
    for name in ("mesh.vtu", "strains.csv", "volumes.csv", "truth/truth.json", "truth/truth.npz",
                 "truth/reference.vtu", "run.log"):
        assert (out / name).exists(), name
    code, stdout, _ = run(["lv", "synthetic", "--case", "stiffness", "--mesh", str(root / "coarse.vtu"),
                           "--scar", "4,5", "--pressures", "0,0.5", "--out", str(root / "scar"), "--json"], capsys)
    assert code == 0
    info = json.loads(stdout)
    assert {"mesh", "strains", "volumes", "truth", "scar"} <= set(info)
    assert info["scar_segments"] == [4, 5] and info["image_to_truth_distance_mm"] == 0.0
    assert (root / "scar" / "scar.csv").read_text().startswith("segment,scar_fraction")


def test_fit_stiffness_on_the_image_mesh_writes_the_report(synthetic, capsys):
    root, syn = synthetic
    out = root / "fit"
    code, stdout, err = run(["lv", "fit-stiffness", "--mesh", str(syn / "mesh.vtu"), "--strains",
                             str(syn / "strains.csv"), "--volumes", str(syn / "volumes.csv"), "--fit", "a,af",
                             "--homogeneous", "--init", "a=1,af=2", "--truth", str(syn), "--out", str(out),
                             "--json"], capsys)
    assert code == 0, err
    res = json.loads(stdout)
    assert res["n_controls"] == 2 and res["unload"] is False and len(res["iterations"]) == 1
    assert len(res["regions"]) == 16 and {"a", "b", "a_f", "b_f", "name"} <= set(res["regions"][0])
    # without unloading the image mesh is not the stress-free reference: the estimate is biased
    assert res["D_max_mm"] == pytest.approx(json.loads((syn / "summary.json").read_text())
                                            ["image_to_truth_distance_mm"], rel=1e-6)
    assert 0 < res["eps_a"] < 0.5 and "segment_errors" in res and "table_4_1" in res
    for name in ("result.json", "stiffness.vtu", "stiffness.xdmf", "reference_mesh.vtu", "reference_mesh.xdmf",
                 "iterations.csv", "regions.csv", "starts.csv", "strain_pressure.png", "equibiaxial.png",
                 "pv_klotz.png", "unloading.png", "bullseye_a.png", "bullseye_b_f.png", "pv_curve.csv",
                 "reinflated.vtu"):
        assert (out / name).exists(), name


@pytest.mark.parametrize("extra, needle", [
    (["--init", "a=-1"], "init"),
    (["--fit", "a,c"], "'c'"),
    (["--init-grid", "b=1:2", "--fit", "a"], "init-grid"),
    (["--lam", "-1"], "--lam"),
    (["--truth", "/nonexistent/truth"], "truth"),
    (["--unload", "--unload-distance-tol", "0"], "distance_tol_mm"),
])
def test_fit_stiffness_bad_input_is_one_line_exit_2(synthetic, tmp_path, capsys, extra, needle):
    root, syn = synthetic
    out = tmp_path / "o"
    code, stdout, err = run(["lv", "fit-stiffness", "--mesh", str(syn / "mesh.vtu"), "--strains",
                             str(syn / "strains.csv"), "--volumes", str(syn / "volumes.csv"), "--out", str(out)]
                            + extra, capsys)
    assert code == 2 and stdout == ""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists()


@pytest.mark.parametrize("extra, needle", [
    (["--scar", "17"], "scar"),
    (["--pressures", "0.2,0.1"], "pressures"),
    (["--material", "a=0"], "material"),
    (["--scar-factors", "a=x"], "scar-factors"),
])
def test_synthetic_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, needle):
    out = tmp_path / "o"
    code, stdout, err = run(["lv", "synthetic", "--case", "stiffness", "--out", str(out)] + extra, capsys)
    assert code == 2 and stdout == ""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists()


@pytest.mark.slow
def test_fit_stiffness_picks_lam_at_the_l_corner(synthetic, capsys):
    """A scar case with one fitted field: lam from the L-curve of three fits (plus two refinements)."""
    root, _ = synthetic
    syn = root / "scar_lcurve"
    assert main(["lv", "synthetic", "--case", "stiffness", "--mesh", str(root / "coarse.vtu"), "--scar", "4,5",
                 "--pressures", "0,1,2", "--out", str(syn), "--quiet"]) == 0
    capsys.readouterr()
    out = root / "fit_lcurve"
    code, stdout, err = run(["lv", "fit-stiffness", "--mesh", str(syn / "mesh.vtu"), "--strains",
                             str(syn / "strains.csv"), "--volumes", str(syn / "volumes.csv"), "--fit", "a",
                             "--init", "a=1.5,b=5,af=1.5,bf=5", "--lam-grid", "1e-7,1e-4,1e-1", "--scar-fractions",
                             str(syn / "scar.csv"), "--truth", str(syn), "--out", str(out), "--json"], capsys)
    assert code == 0, err
    res = json.loads(stdout)
    lc = res["l_curve"]
    assert len(lc["points"]) == 5 and lc["lam"] == res["lam"]
    assert lc["lam"] in [p["lam"] for p in lc["points"]]
    for name in ("l_curve.png", "l_curve.csv", "equibiaxial_groups.png"):
        assert (out / name).exists(), name
